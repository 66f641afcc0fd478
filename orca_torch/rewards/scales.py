"""One small object per reward scale: what it shapes, the factor it applies, the state it keeps.

A :class:`~orca_torch.rewards.SequenceReward` pools its per-demo rewards and then hands
them to its scale (``module.scaling``), the object :func:`make_scale` builds from the
``scale=`` argument (the one place the scales are defined):

* :class:`NoScale` (``None``, the generic module's default): the raw rewards. The module
  adds nothing it is not asked for; the method's recommended scale is
  :func:`~orca_torch.rewards.spec.default_scale` (``"progress"`` for ORCA,
  ``"first_episode"`` for the others), which :class:`~orca_torch.rewards.ORCAReward` and
  the CLI's ``--scale auto`` use;
* :class:`ConstantScale` (a number): a constant factor;
* :class:`FirstEpisodeScale` (``"first_episode"``, the paper's choice): the first
  trajectory the module rewards fixes the factor ``target_return / |its summed reward|``
  (computed in log space, so rewards of 1e-180 give a finite factor), kept for every later
  call and in the ``state_dict`` (:meth:`~orca_torch.rewards.SequenceReward.reset_scale`
  forgets it);
* :class:`BoundedScale` (``"bounded"``, ORCA only): the per-subgoal geometric mean
  ``r_t ** (1 / N)``, no factor;
* :class:`CalibratedScale` (``"calibrated"``, ORCA only): ORCA at the temperature
  ``N_d s_d / 5`` set by each demo's own cost unit ``s_d`` (``tau`` cancels), times a
  first-episode factor fixed as for ``"first_episode"`` (below);
* :class:`ProgressScale` (``"progress"``, ORCA only): ``0.9`` times ORCA at
  ``N_d s_d / 10`` plus ``0.1`` times the mean in-order quality of the subgoals reached so
  far, times a first-episode factor (below).

The bounded form maps ``r_t`` to ``r_t ** (1 / N)``, the geometric mean over the N
subgoals of the in-order match probabilities, in ``[0, 1]``. It is monotone per step,
so at every step it orders trajectories as ORCA does, but it is concave: summed over
time it rewards being *near* the last subgoal for many steps more, relative to being
there exactly for a few, so trajectory rankings by return can change. With several
demos each uses its own N, which makes demos of different lengths comparable.

The calibrated and progress forms measure costs in each demo's own unit ``s_d``: the
median cost between two of its frames (:func:`~orca_torch.functional.demo_cost_scale`,
with the module's metric and context; kept in the ``demo_cost_scale`` buffer, so in the
``state_dict``, and recomputed by :meth:`~orca_torch.rewards.SequenceReward.set_demos`
only). With the hard recursion ``-tau log r_t = D_t`` is the smallest summed cost of
matching the ``N_d`` subgoals in order with the last one at step t, and
``mu_t = D_t / (N_d s_d)`` is that cost per subgoal in the demo's unit. The shapes, both in
``[0, 1]`` (1 only for a perfect match):

* ``"calibrated"``: ``exp(-5 mu_t)``
  (:func:`~orca_torch.functional.calibrated_log_rewards`), ORCA itself at the
  temperature ``N_d s_d / 5``: a typical mismatch on every subgoal is paid ``e^-5`` on
  every task and demo length, where a fixed ``tau`` is as sharp as ``k = N_d s_d / tau``
  (so its sharpness, and how far an in-order trajectory's reward rises above a random
  policy's, changes with the demo's length and spread). ``"bounded"`` is ``k = 1``; a
  larger k ranks trajectories that complete the demo in order further above those
  that stop short and widens the range from a random to a good trajectory;
* ``"progress"``: ``0.9 exp(-10 mu_t) + 0.1 mean_j exp(-4 c_j / s_d)``
  (:func:`~orca_torch.functional.orca_progress_rewards`), where ``c_j`` is what
  covering subgoal j adds to the cheapest in-order cover of the subgoals before it (the
  last: the current frame's cost to the last subgoal). The mean is a progress in
  ``[0, 1]`` that does not vanish before the end, which keeps the ranking of the sharper
  first term with a narrower range.

Each is then multiplied by ``target_return / |summed shaped reward|`` of the first
trajectory the module rewards (whatever the call: in training, the first stored
episode), fixed then, kept in ``log_scale`` / ``scale_fixed`` for every later call and
in the ``state_dict``, and forgotten by
:meth:`~orca_torch.rewards.SequenceReward.reset_scale` only, as for ``"first_episode"``:
the factor gives early rewards a usable size, and the shape bounds
how far rewards can grow past the first episode's (by the range above; raw ORCA's have
no such bound and grow many times over as the learner improves). Nothing else depends on the
learner, so rewards stored early and late in a run are on one scale. With a smooth
recursion the smooth log rewards (coverage) are rescaled the same way. Several demos
are pooled on the shaped rewards (``pool="trajectory"``: the demo whose shaped rewards
sum highest). ``benchmarks/quality.py`` compares the shapes' ranking, growth and spread
(its results: README's reward-quality table and ``benchmarks/results/quality.md``).

The module calls one method of its scale per step: :meth:`RewardScale.rewards` turns the
per-demo rewards (or the costs) into the scaled, pooled, checked rewards, and
:meth:`RewardScale.apply` (the module's ``apply_scale``) applies the factor and the checks
to rewards already pooled. The streaming transform calls :meth:`RewardScale.stream_step`
on each step: the same shaping, pooling, factor and checks for one step's log rewards. The
scale reads and writes the module through its public attributes only, the ones
:class:`ScaledModule` lists; the module passes itself in.

The state lives in the module's buffers under flat names, so that saved ``state_dict``\\ s
keep their keys: every module has ``log_scale`` (float64, the log of a first-episode
factor) and ``scale_fixed`` (bool); the demo-unit scales add ``demo_cost_scale`` ``(D,)``.
Only the scale object reads or writes them.
"""

from __future__ import annotations

import math
import warnings
from typing import Any, Protocol

import torch
from torch import Tensor

from orca_torch.functional import (
    cost_matrix,
    demo_cost_scale,
    is_log_space,
    orca_coverage,
    orca_progress_rewards,
    pool_demos,
)
from orca_torch.functional.shaping import pool_scaled_log_rewards
from orca_torch.rewards.spec import SCALES, check_scale

__all__ = [
    "BoundedScale",
    "CalibratedScale",
    "ConstantScale",
    "FirstEpisodeScale",
    "NoScale",
    "ProgressScale",
    "RewardSanityError",
    "RewardScale",
    "ScaledModule",
    "make_scale",
]


class RewardSanityError(RuntimeError):
    """Rewards (or the value estimates trained on them) left a sane range.

    Raised instead of clipping: the message names the value, the limit and the knob to turn
    (``tau``, ``scale``, ``reward_limit``).
    """


class ScaledModule(Protocol):
    """What a scale reads and writes of its module (a
    :class:`~orca_torch.rewards.SequenceReward`), and nothing else.

    Attributes:
        method, metric, context, causal_context, pool, target_return, reward_limit,
            on_limit: the module's settings.
        method_options: the method's options (``tau`` and ``smooth`` for ORCA).
        demo_features, demo_lengths: the demos ``(D, N, F)`` and their lengths ``(D,)``.
        log_scale, scale_fixed: the first-episode factor's buffers.

    A demo-unit scale also registers, reads and sets the ``demo_cost_scale`` buffer
    (``register_buffer``, ``get_buffer``: the ``nn.Module`` API).
    """

    method: str
    metric: str
    context: int
    causal_context: bool
    pool: str
    target_return: float
    reward_limit: float | None
    on_limit: str
    demo_features: Tensor
    demo_lengths: Tensor
    log_scale: Tensor
    scale_fixed: Tensor

    @property
    def method_options(self) -> dict[str, Any]: ...

    def register_buffer(self, name: str, tensor: Tensor | None) -> None: ...

    def get_buffer(self, target: str) -> Tensor: ...


def _has_buffer(module: ScaledModule, name: str) -> bool:
    try:
        module.get_buffer(name)
    except AttributeError:
        return False
    return True


def _tau(module: ScaledModule) -> float:
    return float(module.method_options["tau"])


class RewardScale:
    """The base scale: no shaping, no factor (``scale=None``).

    Attributes:
        value: the ``scale=`` argument this object stands for (None, a float or a name).
        log_shape: how :func:`~orca_torch.functional.shaping.pool_scaled_log_rewards`
            shapes log rewards before pooling (None: as they are).
        from_coverage: the rewards are shaped from ORCA's coverage
            (:func:`~orca_torch.functional.orca_progress_rewards`), not from its log rewards
            (so :meth:`rewards` does not need the method's rewards).
        buffers: the buffers this scale adds to the module (beside ``log_scale`` and
            ``scale_fixed``, which every module has).
    """

    value: str | float | None = None
    log_shape: str | None = None
    from_coverage: bool = False
    buffers: tuple[str, ...] = ()

    def __repr__(self) -> str:
        return f"{type(self).__name__}({self.value!r})"

    @property
    def needs_method_rewards(self) -> bool:
        """Whether :meth:`rewards` reads the method's per-demo rewards (else the costs only)."""
        return not self.from_coverage

    # ------------------------------------------------------------------ module state
    def attach(self, module: ScaledModule) -> None:
        """Registers the buffers this scale keeps (empty until :meth:`set_demos`)."""
        for name in self.buffers:
            if not _has_buffer(module, name):
                module.register_buffer(name, torch.empty(0))

    def set_demos(self, module: ScaledModule, feats: list[Tensor]) -> None:
        """Called with each demo's features ``(N_d, F)`` whenever the demos change: keeps
        ``demo_cost_scale`` current wherever the module holds it (a demo-unit scale's buffer
        stays when the module's scale is swapped for another)."""
        if _has_buffer(module, "demo_cost_scale"):
            module.demo_cost_scale = demo_units(module, feats)

    def take_over(self, module: ScaledModule) -> None:
        """Readies this scale to replace the module's current one (``module.scale = ...``):
        its buffers, what the current demos give it, and no factor yet (one fixed under
        another scale is not this one's)."""
        self.attach(module)
        n = module.demo_lengths.tolist()
        self.set_demos(module, [module.demo_features[i, :k] for i, k in enumerate(n)])
        self.reset(module)

    def reset(self, module: ScaledModule) -> None:
        """Forgets what the first trajectory fixed (nothing for a scale without a factor)."""
        module.log_scale.zero_()
        module.scale_fixed.fill_(False)

    # ------------------------------------------------------------------ the rewards
    def rewards(self, module: ScaledModule, cost: Tensor, method_rewards: Tensor | None, *,
                demo_lengths: Tensor | None, learner_lengths: Tensor | None, valid: Tensor,
                learner_mask: Tensor | None) -> tuple[Tensor, Tensor]:
        """The module's rewards ``(B, T)`` and the demo each step follows.

        Args:
            module: the module this scale belongs to.
            cost: ``(B, D, T, N)`` the learner's costs against the demos.
            method_rewards: ``(B, D, T)`` the method's rewards against every demo (log
                rewards for a log-space method); None when :attr:`needs_method_rewards`
                is False.
            demo_lengths: ``(1, D)`` the demos' lengths, None when none is padded.
            learner_lengths: ``(B, 1)`` the valid learner steps, None when none is padded.
            valid: ``(B, T)`` bool, True at valid learner steps.
            learner_mask: ``valid`` when some learner step is padded, else None.

        Returns:
            ``(rewards, demo_index)``: the rewards shaped, pooled over demos, times the
            factor (:meth:`apply`), 0 on padding; the demo chosen, ``(B,)`` for
            ``pool="trajectory"`` and ``(B, T)`` for ``"step"``.
        """
        pooled, index, log = self.pool(module, cost, method_rewards,
                                       demo_lengths=demo_lengths,
                                       learner_lengths=learner_lengths, learner_mask=learner_mask)
        return self.apply(module, pooled, valid, log), index

    def pool(self, module: ScaledModule, cost: Tensor, method_rewards: Tensor | None, *,
             demo_lengths: Tensor | None, learner_lengths: Tensor | None,
             learner_mask: Tensor | None) -> tuple[Tensor, Tensor, bool]:
        """The per-demo rewards shaped and pooled over demos: ``(pooled, demo_index, log)``
        (``log``: the pooled rewards are log rewards). A log-space method's log rewards go
        through :func:`~orca_torch.functional.shaping.pool_scaled_log_rewards` with
        :attr:`log_shape`, the others are pooled as they are."""
        if is_log_space(module.method):
            pooled, index = pool_scaled_log_rewards(
                method_rewards, scale=self.log_shape, demo_lengths=module.demo_lengths[None],
                cost_scale=self._cost_unit(module), tau=_tau(module), pool=module.pool,
                learner_mask=learner_mask,
            )  # (B, T)
            return pooled, index, True
        return (*pool_rewards(module, method_rewards, learner_mask), False)

    def _cost_unit(self, module: ScaledModule) -> Tensor | None:
        """The demos' cost unit ``(1, D)`` the log shape needs (None: it needs none)."""
        return None

    def stream_step(self, module: ScaledModule, log_rewards: Tensor, *,
                    extra_log_factor: float = 0.0) -> Tensor:
        """The rewards ``(M, 1)`` of one streamed step from ORCA's log rewards ``(M, D)``
        against each demo: shaped by :attr:`log_shape` and pooled per step (the max over
        demos), times ``exp(extra_log_factor)`` (a caller's own constant factor), then
        :meth:`apply`. Only a scale that :func:`~orca_torch.rewards.spec.streams` has a
        one-step form; the caller checks that (its message names its remedy)."""
        pooled, _ = pool_scaled_log_rewards(
            log_rewards[:, :, None], scale=self.log_shape, demo_lengths=module.demo_lengths,
            pool="step",
        )  # (M, 1)
        if extra_log_factor != 0.0:
            pooled = pooled + extra_log_factor
        valid = torch.ones(pooled.shape, dtype=torch.bool, device=pooled.device)
        return self.apply(module, pooled, valid, True)

    def apply(self, module: ScaledModule, pooled: Tensor, valid: Tensor, log: bool) -> Tensor:
        """Pooled rewards ``(M, T)`` (log rewards when ``log``) times the factor (fixing a
        first-episode factor on the first call), 0 where ``valid`` is False, checked by
        :meth:`check`."""
        dtype = pooled.dtype
        log_factor = self.log_factor(module, pooled, valid, log)
        # float64 exp: float32 exp is slow below -87 where ORCA's log rewards often are
        if log:
            logs = pooled.double() if log_factor is None else pooled.double() + log_factor
            out = logs.exp()
        else:
            out = pooled.double() if log_factor is None else pooled.double() * log_factor.exp()
        out = out.masked_fill(~valid, 0.0).to(dtype)  # checked in the returned dtype:
        self.check(module, out)  # a float64 value beyond float32 is inf here
        return out

    def check(self, module: ScaledModule, out: Tensor) -> None:
        """Raises :class:`RewardSanityError` on NaN or inf rewards, and on a reward beyond
        the module's ``reward_limit`` (or warns, with ``on_limit="warn"``)."""
        if out.numel() == 0:
            return
        detached = out.detach()
        if bool(torch.isnan(detached).any()):
            raise RewardSanityError(
                f"the {module.method!r} rewards hold NaN (scale={self.value!r}"
                f"{self._factor_text(module)}): check the learner and demo features for "
                f"NaN/inf."
            )
        top = float(detached.abs().max())
        limit = math.inf if module.reward_limit is None else module.reward_limit
        if top <= limit and math.isfinite(top):
            return
        shown = "inf (beyond float64)" if math.isinf(top) else f"{top:.4g}"
        msg = (
            f"a scaled {module.method!r} reward reached {shown}, beyond reward_limit="
            f"{module.reward_limit if module.reward_limit is None else format(limit, 'g')} "
            f"(scale={self.value!r}{self._factor_text(module)}). "
        )
        msg += self.limit_advice()
        if module.on_limit == "raise" or math.isinf(top):
            raise RewardSanityError(msg)
        # stacklevel: the module's forward (check < apply < rewards < compute < forward), or
        # the streaming transform's caller (check < apply < stream_step < _step < caller)
        warnings.warn(msg, RuntimeWarning, stacklevel=5)

    def _factor_text(self, module: ScaledModule) -> str:
        f = self.factor(module)
        return "" if f is None or self.value is None else f", factor {f:.4g}"

    # ------------------------------------------------------------------ the factor
    def factor(self, module: ScaledModule) -> float | None:
        """The factor applied to the pooled rewards; None while it is not fixed yet."""
        return 1.0

    def log_factor(self, module: ScaledModule, pooled: Tensor, valid: Tensor,
                   log: bool) -> Tensor | None:
        """The log of the factor for rewards ``pooled`` ``(M, T)`` (None: no factor),
        fixing it from the first row when this scale is fixed by a first trajectory."""
        return None

    def limit_advice(self) -> str:
        """What to change when a scaled reward passed ``reward_limit``."""
        return "Lower the scale, or raise reward_limit."


def pool_rewards(module: ScaledModule, rewards: Tensor,
                 learner_mask: Tensor | None) -> tuple[Tensor, Tensor]:
    """Rewards ``(B, D, T)`` (not log rewards) pooled over demos with the module's ``pool``,
    0 where ``learner_mask`` is False: ``(pooled (B, T), demo_index)``."""
    if learner_mask is not None:
        rewards = rewards.masked_fill(~learner_mask[:, None], 0.0)
    if rewards.shape[1] == 1:
        B, _, T = rewards.shape
        index = torch.zeros(
            (B,) if module.pool == "trajectory" else (B, T),
            dtype=torch.long,
            device=rewards.device,
        )
        return rewards[:, 0], index
    return pool_demos(rewards, mode=module.pool, learner_mask=learner_mask, log=False)


class NoScale(RewardScale):
    """``scale=None``: the method's rewards as they are."""


class ConstantScale(RewardScale):
    """A number: the rewards times it."""

    def __init__(self, value: float) -> None:
        self.value = float(value)

    def factor(self, module: ScaledModule) -> float | None:
        return self.value

    def log_factor(self, module, pooled, valid, log):
        return torch.tensor(math.log(self.value), dtype=torch.float64)


class BoundedScale(RewardScale):
    """``"bounded"``: ORCA's log rewards over each demo's length (the per-subgoal geometric
    mean of probabilities), in (0, 1]; no factor."""

    value = "bounded"
    log_shape = "bounded"

    def factor(self, module: ScaledModule) -> float | None:
        return None  # a shape, not a factor


class FirstEpisodeScale(RewardScale):
    """``"first_episode"``: ``target_return / |summed reward|`` of the first trajectory the
    module rewards, fixed then (in ``log_scale``/``scale_fixed``) until :meth:`reset`."""

    value = "first_episode"

    def factor(self, module: ScaledModule) -> float | None:
        if not bool(module.scale_fixed):
            return None
        log_factor = float(module.log_scale)
        return math.exp(log_factor) if log_factor < 709.0 else math.inf

    def log_factor(self, module, pooled, valid, log):
        if not bool(module.scale_fixed) and pooled.shape[0]:
            self._fix(module, pooled, valid, log)
        return module.log_scale.to(pooled.device)

    def _fix(self, module: ScaledModule, pooled: Tensor, valid: Tensor, log: bool) -> None:
        with torch.no_grad():
            first = pooled[0].double()
            if log:
                log_sum = torch.logsumexp(first.masked_fill(~valid[0], -math.inf), 0)
            else:
                log_sum = first.masked_fill(~valid[0], 0.0).sum().abs().log()
            log_sum = float(log_sum)
        if not math.isfinite(log_sum):
            raise RewardSanityError(
                f"scale={self.value!r}: the first episode's {module.method!r} rewards sum to "
                f"{'0' if log_sum == -math.inf else log_sum}, so no factor "
                f"{module.target_return:g}/|sum| exists. The rewards underflow on these "
                f"features: raise tau (e.g. tau=10 for Metaworld state features), or use "
                f"scale='bounded' or a fixed number."
            )
        module.log_scale.fill_(math.log(module.target_return) - log_sum)
        module.scale_fixed.fill_(True)

    def limit_advice(self) -> str:
        return (
            "The first episode's rewards, which fixed the factor, were tiny next to these: "
            "raise tau so they underflow less, or use scale='progress', 'bounded' or a "
            "fixed number (or raise reward_limit)."
        )


class CalibratedScale(FirstEpisodeScale):
    """``"calibrated"``: ORCA's log rewards at a temperature set by each demo's own cost
    unit (``demo_cost_scale``, the median cost between two of its frames), then the
    first-episode factor."""

    value = "calibrated"
    log_shape = "calibrated"
    buffers = ("demo_cost_scale",)

    def _cost_unit(self, module: ScaledModule) -> Tensor | None:
        return module.demo_cost_scale[None]

    def limit_advice(self) -> str:
        return (
            "The first episode's rewards, which fixed the factor, were tiny next to these "
            "(tau cancels under this scale): use scale='bounded' (no factor) or a fixed "
            "number, or raise reward_limit."
        )


class ProgressScale(CalibratedScale):
    """``"progress"``: ORCA's coverage in each demo's cost unit plus a dense in-order
    progress term (:func:`~orca_torch.functional.orca_progress_rewards`), then the
    first-episode factor."""

    value = "progress"
    log_shape = None
    from_coverage = True

    def pool(self, module, cost, method_rewards, *, demo_lengths, learner_lengths,
             learner_mask):
        shaped = self.shaped_rewards(module, cost, demo_lengths, learner_lengths)  # in [0, 1]
        return (*pool_rewards(module, shaped, learner_mask), False)

    def shaped_rewards(self, module: ScaledModule, cost: Tensor, demo_lengths: Tensor | None,
                       learner_lengths: Tensor | None) -> Tensor:
        """The progress rewards ``(B, D, T)`` in ``[0, 1]`` from the costs ``(B, D, T, N)``,
        through ORCA's log coverage at the module's ``tau`` and ``smooth``."""
        tau, smooth = _tau(module), float(module.method_options["smooth"])
        log_cov = orca_coverage(cost, tau=tau, demo_lengths=demo_lengths,
                                learner_lengths=learner_lengths, smooth=smooth)
        return orca_progress_rewards(
            log_cov.double(), module.demo_cost_scale[None], tau=tau,
            demo_lengths=module.demo_lengths[None],
        ).to(log_cov.dtype)


_NAMED: dict[str, type[RewardScale]] = {
    "bounded": BoundedScale,
    "first_episode": FirstEpisodeScale,
    "calibrated": CalibratedScale,
    "progress": ProgressScale,
}
if set(_NAMED) != set(SCALES):  # pragma: no cover - a registry entry without its class
    raise ImportError(f"scales {sorted(set(SCALES) ^ set(_NAMED))} lack a RewardScale class.")


def demo_units(module: ScaledModule, feats: list[Tensor]) -> Tensor:
    """``(D,)`` float64: each demo's median cost between two of its frames, with the
    module's metric and context (the unit of the demo-unit scales)."""
    units = []
    for f in feats:
        c = cost_matrix(f.double(), f.double(), metric=module.metric,
                        context=module.context, causal=module.causal_context)  # (N, N)
        units.append(demo_cost_scale(c))
    return torch.stack(units).to(module.demo_features.device)


def make_scale(scale: Any) -> RewardScale:
    """The scale object for a module's ``scale=`` argument (checked by
    :func:`~orca_torch.rewards.spec.check_scale`)."""
    scale = check_scale(scale)
    if scale is None:
        return NoScale()
    if isinstance(scale, float):
        return ConstantScale(scale)
    return _NAMED[scale]()
