"""One small object per reward scale: what it shapes, the factor it applies, the state it keeps.

A :class:`~orca_torch.rewards.SequenceReward` pools its per-demo rewards and then hands
them to its scale (``module.scaling``), the object :func:`make_scale` builds from the
``scale=`` argument:

* :class:`NoScale` (``None``): the rewards as they are;
* :class:`ConstantScale` (a number): times that number;
* :class:`BoundedScale` (``"bounded"``): ORCA's per-subgoal geometric mean, no factor;
* :class:`FirstEpisodeScale` (``"first_episode"``): times ``target_return / |sum|`` of the
  first trajectory rewarded, fixed then;
* :class:`CalibratedScale` (``"calibrated"``) and :class:`ProgressScale` (``"progress"``):
  ORCA shaped in each demo's own cost unit, then the first-episode factor.

The state lives in the module's buffers under flat names, so that saved ``state_dict``\\ s
keep their keys: every module has ``log_scale`` (float64, the log of a first-episode
factor) and ``scale_fixed`` (bool); the demo-unit scales add ``demo_cost_scale`` ``(D,)``.
Only the scale object reads or writes them; the module passes itself in.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING, Any

import torch
from torch import Tensor

from orca_torch.functional import (
    cost_matrix,
    demo_cost_scale,
    orca_coverage,
    orca_progress_rewards,
)
from orca_torch.rewards.spec import SCALES, check_scale

if TYPE_CHECKING:  # pragma: no cover
    from orca_torch.rewards.sequence import SequenceReward

__all__ = [
    "BoundedScale",
    "CalibratedScale",
    "ConstantScale",
    "FirstEpisodeScale",
    "NoScale",
    "ProgressScale",
    "RewardSanityError",
    "RewardScale",
    "make_scale",
]


class RewardSanityError(RuntimeError):
    """Rewards (or the value estimates trained on them) left a sane range.

    Raised instead of clipping: the message names the value, the limit and the knob to turn
    (``tau``, ``scale``, ``reward_limit``).
    """


class RewardScale:
    """The base scale: no shaping, no factor (``scale=None``).

    Attributes:
        value: the ``scale=`` argument this object stands for (None, a float or a name).
        log_shape: how :func:`~orca_torch.functional.shaping.pool_scaled_log_rewards`
            shapes log rewards before pooling (None: as they are).
        from_coverage: the rewards are shaped from ORCA's coverage
            (:func:`~orca_torch.functional.orca_progress_rewards`), not from its log rewards.
        buffers: the buffers this scale adds to the module (beside ``log_scale`` and
            ``scale_fixed``, which every module has).
    """

    value: str | float | None = None
    log_shape: str | None = None
    from_coverage: bool = False
    buffers: tuple[str, ...] = ()

    def __repr__(self) -> str:
        return f"{type(self).__name__}({self.value!r})"

    # ------------------------------------------------------------------ module state
    def attach(self, module: SequenceReward) -> None:
        """Registers the buffers this scale keeps (empty until :meth:`set_demos`)."""
        for name in self.buffers:
            if name not in module._buffers:
                module.register_buffer(name, torch.empty(0))

    def set_demos(self, module: SequenceReward, feats: list[Tensor]) -> None:
        """Called with each demo's features ``(N_d, F)`` whenever the demos change: keeps
        ``demo_cost_scale`` current wherever the module holds it (a demo-unit scale's buffer
        stays when the module's scale is swapped for another)."""
        if "demo_cost_scale" in module._buffers:
            module.demo_cost_scale = demo_units(module, feats)

    def reset(self, module: SequenceReward) -> None:
        """Forgets what the first trajectory fixed (nothing for a scale without a factor)."""
        module.log_scale.zero_()
        module.scale_fixed.fill_(False)

    # ------------------------------------------------------------------ the factor
    def factor(self, module: SequenceReward) -> float | None:
        """The factor applied to the pooled rewards; None while it is not fixed yet."""
        return 1.0

    def log_factor(self, module: SequenceReward, pooled: Tensor, valid: Tensor,
                   log: bool) -> Tensor | None:
        """The log of the factor for rewards ``pooled`` ``(M, T)`` (None: no factor),
        fixing it from the first row when this scale is fixed by a first trajectory."""
        return None

    def limit_advice(self) -> str:
        """What to change when a scaled reward passed ``reward_limit``."""
        return "Lower the scale, or raise reward_limit."


class NoScale(RewardScale):
    """``scale=None``: the method's rewards as they are."""


class ConstantScale(RewardScale):
    """A number: the rewards times it."""

    def __init__(self, value: float) -> None:
        self.value = float(value)

    def factor(self, module: SequenceReward) -> float | None:
        return self.value

    def log_factor(self, module, pooled, valid, log):
        return torch.tensor(math.log(self.value), dtype=torch.float64)


class BoundedScale(RewardScale):
    """``"bounded"``: ORCA's log rewards over each demo's length (the per-subgoal geometric
    mean of probabilities), in (0, 1]; no factor."""

    value = "bounded"
    log_shape = "bounded"

    def factor(self, module: SequenceReward) -> float | None:
        return None  # a shape, not a factor


class FirstEpisodeScale(RewardScale):
    """``"first_episode"``: ``target_return / |summed reward|`` of the first trajectory the
    module rewards, fixed then (in ``log_scale``/``scale_fixed``) until :meth:`reset`."""

    value = "first_episode"

    def factor(self, module: SequenceReward) -> float | None:
        if not bool(module.scale_fixed):
            return None
        log_factor = float(module.log_scale)
        return math.exp(log_factor) if log_factor < 709.0 else math.inf

    def log_factor(self, module, pooled, valid, log):
        if not bool(module.scale_fixed) and pooled.shape[0]:
            self._fix(module, pooled, valid, log)
        return module.log_scale.to(pooled.device)

    def _fix(self, module: SequenceReward, pooled: Tensor, valid: Tensor, log: bool) -> None:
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

    def shaped_rewards(self, module: SequenceReward, cost: Tensor, demo_lengths: Tensor | None,
                       learner_lengths: Tensor | None) -> Tensor:
        """The progress rewards ``(B, D, T)`` in ``[0, 1]`` from the costs ``(B, D, T, N)``,
        through ORCA's log coverage at the module's ``tau`` and ``smooth``."""
        tau, smooth = module._orca_options()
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


def demo_units(module: SequenceReward, feats: list[Tensor]) -> Tensor:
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
