"""TorchRL transforms: streaming ORCA rewards in an env, and trajectory relabelling.

* :class:`ORCARewardTransform` is an env transform (for ``TransformedEnv``): it computes the
  ORCA reward one step at a time with :func:`~orca_torch.functional.orca_stream_step`, its
  per-env state kept in the tensordict (declared in the specs, like ``RewardSum`` and
  ``StepCounter``), so it works with batched envs and partial resets.
* :class:`TrajectoryRewardTransform` relabels whole trajectories with any
  :class:`~orca_torch.SequenceReward` (including non-causal OT, TemporalOT, DTW and
  trajectory-level demo pooling) when a replay buffer stores them (the inverse pass of
  ``extend``) or as a collector post-processing step, like ``Reward2GoTransform``.
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Sequence
from typing import Any

import torch
from tensordict import NestedKey, TensorDictBase
from tensordict.utils import unravel_key
from torch import Tensor, nn
from torchrl.data import Composite, Unbounded
from torchrl.envs import EnvBase
from torchrl.envs.transforms import Compose, Transform

from orca_torch.functional import cost_matrix, is_causal, orca_stream_step, value_checks_enabled
from orca_torch.functional.cost import context_average
from orca_torch.functional.utils import describe
from orca_torch.rewards import (
    ORCAReward,
    RewardSchedule,
    SequenceReward,
    segment_trajectories,
)
from orca_torch.rewards.spec import NAMED_SCALES, check_scale, streams

__all__ = ["ORCARewardTransform", "TrajectoryRewardTransform"]


def _tuple(key: NestedKey) -> tuple[str, ...]:
    key = unravel_key(key)
    return key if isinstance(key, tuple) else (key,)


def _next(key: NestedKey) -> tuple[str, ...]:
    return ("next", *_tuple(key))


# ------------------------------------------------------------------------------ streaming

# ORCARewardTransform's deprecated argument names and their new ones: ``reward_scale`` read
# as the scale strategy, ``progress`` as the ``"progress"`` scale. Both still work and warn.
_RENAMED = {"reward_scale": "factor", "progress": "write_progress"}

# the reward's settings a shared ``reward_module`` holds, with the transform's defaults
_MODULE_SETTINGS = (
    ("demos", None), ("encoder", None), ("metric", "cosine"), ("context", 1),
    ("causal_context", False), ("tau", None), ("smooth", None), ("scale", None),
    ("demo_key", None),
)


def _renamed(values: dict[str, Any], **former: Any) -> dict[str, Any]:
    """``values`` (by new name) with each deprecated name of :data:`_RENAMED` given in
    ``former`` (not None) in place of its new name, each warning with a
    ``DeprecationWarning`` at the transform's caller."""
    values = dict(values)
    for old, value in former.items():
        if value is not None:
            new = _RENAMED[old]
            warnings.warn(f"ORCARewardTransform({old}=) is now {new}=", DeprecationWarning,
                          stacklevel=3)
            values[new] = value
    return values


def _log_factor(factor: Any) -> float:
    """The log of the transform's constant ``factor``, which must be a finite number > 0."""
    if isinstance(factor, bool) or not (
            isinstance(factor, (int, float)) and factor > 0 and math.isfinite(factor)):
        raise ValueError(f"factor must be a finite number > 0, got {factor!r}.")
    return math.log(factor)


def _check_streams(scale: Any, *, of_module: bool = False) -> None:
    """Raises ``ValueError`` unless ``scale`` rewards one step at a time
    (:func:`~orca_torch.rewards.spec.streams`): the transform's own ``scale=`` argument
    (which must be a valid scale), or with ``of_module`` its reward module's scale."""
    try:
        ok = streams(check_scale(scale))
    except ValueError:
        ok = False
    if ok:
        return
    if of_module:
        raise ValueError(
            f"reward_module.scale={scale!r} cannot stream: it is fixed by a "
            f"whole first episode. Build the module with scale=None, 'bounded' or a "
            f"number (e.g. ORCAReward(..., scale=None)), or relabel whole trajectories "
            f"with TrajectoryRewardTransform."
        )
    raise ValueError(
        f"ORCARewardTransform supports scale=None, a number or "
        f"{' or '.join(repr(n) for n in NAMED_SCALES if streams(n))}, got {scale!r}: the "
        f"first-episode, calibrated and progress scales need whole episodes. For the "
        f"paper's, fit it offline (ORCAReward(..., scale='first_episode')) and pass "
        f"factor=module.scale_factor; or relabel whole episodes with "
        f"TrajectoryRewardTransform."
    )


def _refuse_settings_beside(settings: dict[str, Any]) -> None:
    """Raises ``ValueError`` when a reward setting of :data:`_MODULE_SETTINGS` is given
    (not its default) beside a ``reward_module``: the module's settings are the reward's,
    and a second, different value here would be ignored (streaming would then differ from
    the module offline)."""
    given = [
        name for name, default in _MODULE_SETTINGS
        if not (settings[name] is default
                or (isinstance(settings[name], (str, int, float)) and settings[name] == default))
    ]
    if given:
        raise ValueError(
            f"ORCARewardTransform(reward_module=...) takes the reward's settings from "
            f"the module; {sorted(given)} were given too. Set them on the module "
            f"(e.g. ORCAReward(demos, scale=..., tau=...)) and pass only "
            f"reward_module (and the transform's own keys, write_progress, factor)."
        )


def _check_streamable(module: Any) -> None:
    """Raises unless ``module`` is an ORCA reward that can be computed one step at a time:
    a causal cost, a scale that streams, frames encoded one at a time, and several demos
    pooled per step."""
    if not isinstance(module, SequenceReward):
        raise TypeError(
            f"reward_module must be a SequenceReward, got {type(module).__name__}."
        )
    if module.method != "orca" or not is_causal(module.method):
        raise ValueError(
            f"ORCARewardTransform streams ORCA only, got method {module.method!r}."
        )
    if module.context > 1 and not module.causal_context:
        raise ValueError(
            f"ORCARewardTransform needs a causal cost: context={module.context} "
            f"averages over *future* frames, which a step-by-step env cannot see. Use "
            f"context=1 or causal_context=True, or relabel whole trajectories with "
            f"TrajectoryRewardTransform(SequenceReward(..., context={module.context}))."
        )
    _check_streams(module.scale, of_module=True)
    if module.uses_trajectory_features:
        raise ValueError(
            "ORCARewardTransform encodes one frame at a time, but reward_module has "
            "trajectory_features (features of whole trajectories from their reset frame): "
            "relabel whole trajectories with TrajectoryRewardTransform instead."
        )
    if module.pool != "step" and module.num_demos > 1:
        raise ValueError(
            f"reward_module pools its {module.num_demos} demos with "
            f"pool={module.pool!r} (the demo whose rewards sum highest over the "
            f"whole trajectory), which a step-by-step env cannot know: streaming would "
            f"pool per step and differ from the module. Build the module with "
            f"pool='step', or relabel whole trajectories with "
            f"TrajectoryRewardTransform(module)."
        )


class ORCARewardTransform(Transform):
    """Streaming ORCA rewards inside a TorchRL env.

    At every step the transform encodes the observation reached (``("next", in_key)``),
    computes its cost against every demo frame and advances the ORCA coverage by one row
    (``O(N)`` per env and demo). The reward ``r_t = cov[t, N-1]`` is written at ``out_key``
    (the env's own reward moved to ``env_reward_key``); it equals the offline
    :class:`~orca_torch.ORCAReward` (``pool="step"``) with the same ``scale`` (None,
    ``"bounded"`` or a number; not ORCAReward's default ``"progress"``, which needs whole
    episodes) on the same rollout (see :meth:`forward`). The scale, the pooling over demos
    and the causal context window are computed by the same code as offline (the module's
    scale, :meth:`~orca_torch.rewards.scales.RewardScale.stream_step`, and
    ``cost_matrix``'s window average), and the module's checks apply to every step as to a
    whole episode: a reward beyond its ``reward_limit`` raises
    :class:`~orca_torch.rewards.RewardSanityError` (warns with ``on_limit="warn"``), a
    non-finite one always raises.

    The state lives in the tensordict under ``state_key`` and is declared in the
    observation and state specs: ``(state_key, "log_cov")`` ``(*batch, D, N-1)`` float64,
    the log coverage of the last row; ``(state_key, "step")`` ``(*batch, 1)``; with a causal
    context K > 1, ``(state_key, "dist")`` ``(*batch, K-1, D, N)`` float64 (whatever the
    observations' dtype), the last K-1 distance rows. Envs flagged by ``"_reset"`` start
    afresh, the others keep their state.

    Only causal settings can stream: ``context=1``, or ``causal_context=True`` (the window
    looks at the current and K-1 *past* frames). With several demos the rewards are pooled
    **per step** (max over demos at each step), not per trajectory as the reference does:
    the trajectory-level choice needs the whole episode; relabel with
    :class:`TrajectoryRewardTransform` for it (a ``reward_module`` with several demos and
    ``pool="trajectory"`` is refused). It is an env transform only: in a replay buffer
    (whose samples are steps of random episodes) it raises ``ValueError`` at the first
    ``extend`` or ``sample``; relabel stored episodes with :class:`TrajectoryRewardTransform`.

    Non-finite observations: padded demo frames are masked, never ``nan_to_num``'ed (that
    would make a NaN observation a perfect match, reward 1). An observation whose cost against
    the demos is NaN or inf raises a ``ValueError`` naming ``in_key`` and the env's batch
    index, mid-rollout: a broken env or encoder must not train on made-up rewards. With
    :func:`~orca_torch.functional.value_checks` off (no per-step cost check) the reward of
    such a step is NaN, which the module's own check refuses as offline
    (:class:`~orca_torch.rewards.RewardSanityError`): it is never a reward.

    Args:
        demos: as in :class:`~orca_torch.SequenceReward` (not with ``reward_module``).
        in_key: the observation encoded (read from the step's ``"next"`` entry).
        out_key: the reward key written (default ``"reward"``).
        env_reward_key: where the env's reward is kept; None drops it.
        encoder, metric, context, causal_context, demo_key: as in
            :class:`~orca_torch.SequenceReward` (not with ``reward_module``).
        tau, smooth: ORCA's temperature and soft-max temperature (None: the defaults of
            :func:`~orca_torch.functional.orca_rewards`).
        scale: None (raw ORCA rewards), ``"bounded"`` (``r_t ** (1/N)``, see
            :class:`~orca_torch.SequenceReward`) or a number > 0 (not with
            ``reward_module``). The paper's first-episode scale needs
            whole episodes: compute it offline and pass the factor as ``factor``.
        factor: a constant factor applied to the rewards (in log space), after the
            module's scale and before its ``reward_limit`` check.
        write_progress: also write ``progress_key``, the expected number of demo subgoals
            covered in order so far (``sum_j cov[t, j]``; the max over demos), an
            observation a policy can condition on (not the ``"progress"`` scale).
        progress_key: its key (default ``("orca", "progress")``).
        state_key: the root of the state entries (default ``"orca"``).
        reward_module: an existing :class:`~orca_torch.ORCAReward` to share (its demos,
            encoder and settings, which are then not given again); it must be causal,
            with a scale that streams, and with ``pool="step"`` when it has several demos.
            Its keys must be the transform's ``in_key``, ``out_key`` and
            ``env_reward_key`` under ``"next"`` (a ``ValueError`` says which differ).
        reward_scale, progress: deprecated names of ``factor`` and ``write_progress``,
            still accepted with a ``DeprecationWarning``.

    Attributes:
        reward_module: the reward computed (built from the arguments, or the one shared).
        log_factor: ``log(factor)`` (``log_reward_scale``, its deprecated name, reads it).
        write_progress: whether ``progress_key`` is written (``progress``, its deprecated
            name, reads it).
        in_key_obs, reward_key, env_reward_key, progress_key, state_key: the keys.
        tau, smooth: the module's ORCA options.

    Example:
        >>> t = ORCARewardTransform(demo, metric="euclidean", write_progress=True)  # doctest: +SKIP
        >>> env = TransformedEnv(base_env, t)  # doctest: +SKIP
        >>> rollout = env.rollout(100)  # doctest: +SKIP
    """

    def __init__(
        self,
        demos: Any = None,
        *,
        in_key: NestedKey = "observation",
        out_key: NestedKey = "reward",
        env_reward_key: NestedKey | None = "env_reward",
        encoder: nn.Module | None = None,
        metric: str = "cosine",
        context: int = 1,
        causal_context: bool = False,
        tau: float | None = None,
        smooth: float | None = None,
        scale: str | None = None,
        factor: float = 1.0,
        write_progress: bool = False,
        progress_key: NestedKey = ("orca", "progress"),
        state_key: str = "orca",
        demo_key: NestedKey | None = None,
        reward_module: SequenceReward | None = None,
        reward_scale: float | None = None,
        progress: bool | None = None,
    ) -> None:
        own = _renamed({"factor": factor, "write_progress": write_progress},
                       reward_scale=reward_scale, progress=progress)
        super().__init__(in_keys=[in_key], out_keys=[out_key])
        self.env_reward_key = None if env_reward_key is None else unravel_key(env_reward_key)
        _check_streams(scale)
        self.log_factor = _log_factor(own["factor"])
        settings = dict(encoder=encoder, metric=metric, context=context,
                        causal_context=causal_context, scale=scale, demo_key=demo_key)
        if reward_module is None:
            reward_module = self._build_module(demos, tau=tau, smooth=smooth, **settings)
        else:
            _refuse_settings_beside({**settings, "demos": demos, "tau": tau, "smooth": smooth})
        _check_streamable(reward_module)
        self.reward_module = reward_module
        self._check_keys_agree()
        options = reward_module.method_options
        self.tau, self.smooth = float(options["tau"]), float(options["smooth"])
        self.write_progress = bool(own["write_progress"])
        self.progress_key = unravel_key(progress_key)
        self.state_key = state_key

    def _build_module(self, demos: Any, *, tau: float | None, smooth: float | None,
                      **settings: Any) -> ORCAReward:
        """The transform's own ORCA reward (``pool="step"``), with its keys under ``"next"``
        (where :meth:`forward` reads and writes whole rollouts)."""
        if demos is None:
            raise TypeError("ORCARewardTransform needs demos (or a reward_module).")
        options = {k: v for k, v in (("tau", tau), ("smooth", smooth)) if v is not None}
        env_key = self.env_reward_key
        return ORCAReward(
            demos,
            **options,
            **settings,
            pool="step",
            in_key=_next(self.in_key_obs),
            out_key=_next(self.reward_key),
            env_reward_key=None if env_key is None else _next(env_key),
        )

    def _check_keys_agree(self) -> None:
        """Raises ``ValueError`` unless the reward module reads and writes, under
        ``"next"``, the entries this transform streams (``in_key``, ``out_key``,
        ``env_reward_key``): else :meth:`forward` and the streamed steps would reward
        different entries, in silence."""
        m = self.reward_module
        env_key = self.env_reward_key
        pairs = (("in_key", _next(self.in_key_obs), m.in_key),
                 ("out_key", _next(self.reward_key), m.out_key),
                 ("env_reward_key", None if env_key is None else _next(env_key),
                  m.env_reward_key))
        differ = [(name, mine, theirs) for name, mine, theirs in pairs
                  if mine != (None if theirs is None else _tuple(theirs))]
        if differ:
            told = ", ".join(f"{name}: the transform {mine!r}, the module {theirs!r}"
                             for name, mine, theirs in differ)
            raise ValueError(
                f"ORCARewardTransform streams other entries than its reward module reads and "
                f"writes ({told}): give the transform the module's keys without their "
                f"leading 'next' (e.g. in_key=...), or set the module's with "
                f"module.set_keys(...).")

    # -------------------------------------------------------------------------- attributes
    @property
    def in_key_obs(self) -> NestedKey:
        """The observation read from each step's ``"next"`` entry (``in_keys[0]``)."""
        return self.in_keys[0]

    @in_key_obs.setter
    def in_key_obs(self, key: NestedKey) -> None:
        self.in_keys = [key]

    @property
    def reward_key(self) -> NestedKey:
        """The reward key written (``out_keys[0]``)."""
        return self.out_keys[0]

    @reward_key.setter
    def reward_key(self, key: NestedKey) -> None:
        self.out_keys = [key]

    @property
    def log_reward_scale(self) -> float:
        """The deprecated name of :attr:`log_factor` (the log of ``factor``)."""
        return self.log_factor

    @log_reward_scale.setter
    def log_reward_scale(self, value: float) -> None:
        self.log_factor = value

    @property
    def progress(self) -> bool:
        """The deprecated name of :attr:`write_progress`."""
        return self.write_progress

    @progress.setter
    def progress(self, value: bool) -> None:
        self.write_progress = value

    def __setstate__(self, state: dict[str, Any]) -> None:
        # a pickled state may hold the factor's log and the progress flag under their
        # deprecated names, and copies of in_keys[0] / out_keys[0]: it loads all the same
        for old, new in (("log_reward_scale", "log_factor"), ("progress", "write_progress")):
            if old in state:
                state.setdefault(new, state.pop(old))
        state.pop("in_key_obs", None)
        state.pop("reward_key", None)
        super().__setstate__(state)

    # -------------------------------------------------------------------------- keys/specs
    @property
    def _K(self) -> int:
        return self.reward_module.context

    def _state_shapes(self) -> dict[tuple[str, ...], tuple[tuple[int, ...], torch.dtype]]:
        D, N = self.reward_module.demo_features.shape[:2]
        shapes = {
            (self.state_key, "log_cov"): ((D, N - 1), torch.float64),
            (self.state_key, "step"): ((1,), torch.int64),
        }
        if self._K > 1:
            # float64 whatever the observations' dtype (float32 distances are kept exactly)
            shapes[(self.state_key, "dist")] = ((self._K - 1, D, N), torch.float64)
        return shapes

    def _batch_and_device(self):
        parent = self.parent
        if parent is None:
            raise RuntimeError("ORCARewardTransform must be used inside a TransformedEnv.")
        return parent.batch_size, parent.device

    def _state_specs(self) -> Composite:
        batch, device = self._batch_and_device()
        spec = Composite(shape=batch, device=device)
        spec[self.state_key] = Composite(shape=batch, device=device)
        for key, (shape, dtype) in self._state_shapes().items():
            spec[key] = Unbounded(shape=(*batch, *shape), dtype=dtype, device=device)
        return spec

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        batch, device = self._batch_and_device()
        observation_spec.update(self._state_specs())
        if self.write_progress:
            observation_spec[self.progress_key] = Unbounded(
                shape=(*batch, 1), dtype=torch.float32, device=device
            )
        return observation_spec

    def transform_input_spec(self, input_spec: Composite) -> Composite:
        state_spec = input_spec["full_state_spec"]
        if state_spec is None:
            state_spec = Composite(shape=input_spec.shape, device=input_spec.device)
        state_spec.update(self._state_specs())
        input_spec["full_state_spec"] = state_spec
        return input_spec

    def transform_reward_spec(self, reward_spec: Composite) -> Composite:
        batch, device = self._batch_and_device()
        old = reward_spec[self.reward_key] if self.reward_key in reward_spec.keys(True) else None
        reward_spec[self.reward_key] = Unbounded(
            shape=(*batch, 1) if old is None else old.shape, dtype=torch.float32, device=device
        )
        return reward_spec

    def transform_output_spec(self, output_spec: Composite) -> Composite:
        # the env's reward is kept as an observation, not as a second reward key (which
        # would make env.reward_key ambiguous for losses and collectors)
        reward_spec = output_spec["full_reward_spec"]
        if self.env_reward_key is not None and self.reward_key in reward_spec.keys(True):
            output_spec["full_observation_spec"][self.env_reward_key] = reward_spec[
                self.reward_key
            ].clone()
        return super().transform_output_spec(output_spec)

    # -------------------------------------------------------------------------- reset/step
    def _initial(self, batch: torch.Size, device) -> dict[tuple[str, ...], Tensor]:
        out = {}
        for key, (shape, dtype) in self._state_shapes().items():
            fill = -math.inf if key[-1] == "log_cov" else 0
            out[key] = torch.full((*batch, *shape), fill, dtype=dtype, device=device)
        return out

    def _reset(
        self, tensordict: TensorDictBase | None, tensordict_reset: TensorDictBase
    ) -> TensorDictBase:
        batch = tensordict_reset.batch_size
        device = tensordict_reset.device
        init = self._initial(batch, device)
        reset = None
        if tensordict is not None:
            reset_key = (
                self.parent.reset_keys[0]
                if self.parent is not None and self.parent.reset_keys
                else "_reset"
            )
            reset = tensordict.get(reset_key, None)
        keys = tensordict.keys(True) if tensordict is not None else ()
        for key, value in init.items():
            old = tensordict.get(key) if key in keys else None
            if reset is not None and old is not None:
                r = reset.reshape(*batch, *([1] * (value.dim() - len(batch))))
                value = torch.where(r, value, old.to(value.device))
            tensordict_reset.set(key, value)
        extra = [self.progress_key] if self.write_progress else []
        if (
            self.env_reward_key is not None
            and self.parent is not None
            and self.reward_key in self.parent.full_reward_spec.keys(True)
        ):
            extra.append(self.env_reward_key)
        for key in extra:
            if key == self.progress_key:
                value = torch.zeros((*batch, 1), dtype=torch.float32, device=device)
            else:  # an observation: present at reset too, 0 there (as RewardSum's entries)
                value = self.parent.full_reward_spec[self.reward_key].zero()
            if reset is not None and key in keys:
                r = reset.reshape(*batch, *([1] * (value.dim() - len(batch))))
                value = torch.where(r, value, tensordict.get(key).to(value.device))
            tensordict_reset.set(key, value)
        return tensordict_reset

    def _reset_on_native_autoreset(self, tensordict, tensordict_reset):
        return self._reset(tensordict, tensordict_reset)

    @torch.no_grad()
    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        keys = next_tensordict.keys(True)
        if self.in_key_obs not in keys:
            have = sorted(str(k) for k in next_tensordict.keys(True, True))
            raise KeyError(
                f"ORCARewardTransform reads the observation {self.in_key_obs!r} of each step, "
                f"which is missing; the step's keys are {have}. Set in_key=..."
            )
        have = tensordict.keys(True)
        missing = [k for k in self._state_shapes() if k not in have]
        if missing:
            raise KeyError(
                f"the ORCA state {missing} is missing from the input tensordict: reset the env "
                f"(env.reset()) before stepping, and keep the state entries between steps."
            )
        m = self.reward_module
        batch = next_tensordict.batch_size
        obs = next_tensordict.get(self.in_key_obs)
        M = math.prod(batch)
        frames = obs.reshape(M, *obs.shape[len(batch) :])
        feats = m.encode(frames).to(m.demo_features.device)
        if feats.shape[-1] != m.feature_dim:
            raise ValueError(
                f"the observation {self.in_key_obs!r} encodes to {feats.shape[-1]} features but "
                f"the demos to {m.feature_dim} ({describe(obs)}): use the same encoder and "
                f"feature layout for both."
            )
        D, N = m.demo_features.shape[:2]
        lengths = m.demo_lengths
        d = cost_matrix(feats[:, None], m.demo_features, metric=m.metric, y_lengths=lengths)
        d = d[:, :, 0]  # (M, D, N), NaN at the padded demo columns
        # Padding is masked, never nan_to_num'ed: that would turn a NaN observation into a
        # perfect match (reward 1). A non-finite cost at a valid column raises here (value
        # checks on, the default), naming the env; with them off the reward is NaN, which
        # the module's own check refuses below (RewardSanityError, as offline).
        pad = torch.arange(N, device=d.device) >= lengths.to(d.device)[:, None]  # (D, N)
        d = d.masked_fill(pad, 0.0)
        if value_checks_enabled() and not bool(torch.isfinite(d).all()):
            bad = (~torch.isfinite(d)).flatten(1).any(1)  # (M,)
            envs = [tuple(i) for i in torch.nonzero(bad.reshape(batch)).tolist()]
            raise ValueError(
                f"ORCARewardTransform: the observation {self.in_key_obs!r} of env(s) at "
                f"batch index {envs[:5]}{' ...' if len(envs) > 5 else ''} gives a "
                f"non-finite cost against the demos (NaN or inf features, or features "
                f"too large for float32; {describe(obs)}). An ORCA reward needs finite "
                f"observations: fix the env or encoder, or end the episode before such "
                f"an observation is rewarded."
            )
        step = tensordict.get((self.state_key, "step")).reshape(M).to(d.device)
        K = self._K
        new = {}
        if K > 1:
            # the last K-1 distance rows, oldest first (kept in float64: exact for float32
            # and float64 distances alike); a fresh episode repeats its first frame, as the
            # offline causal window clamps t - k at 0
            hist = tensordict.get((self.state_key, "dist")).reshape(M, K - 1, D, N)
            hist = hist.to(device=d.device, dtype=d.dtype)
            hist = torch.where((step == 0)[:, None, None, None], d[:, None].expand_as(hist), hist)
            window = torch.cat([hist, d[:, None]], 1)  # (M, K, D, N): frames t-K+1 .. t
            # the offline cost's own causal window average (cost_matrix's), its last row
            cost = context_average(window, K, True, None, lengths)[:, -1]
            new[(self.state_key, "dist")] = (
                window[:, 1:].reshape(*batch, K - 1, D, N).to(torch.float64)
            )
        else:
            cost = d
        state = tensordict.get((self.state_key, "log_cov")).reshape(M, D, N - 1).to(d.device)
        logr, state = orca_stream_step(
            state, cost, tau=self.tau, demo_lengths=lengths, smooth=self.smooth, log=True
        )  # (M, D)
        # the module's own scale shapes and pools this one step as offline, then the
        # transform's factor and the module's checks (reward_limit / on_limit, NaN, inf)
        # apply; its scale may have been set since the transform was built
        _check_streams(m.scale, of_module=True)
        self._check_keys_agree()  # the module's keys may have been set since
        reward = m.scaling.stream_step(m, logr, extra_log_factor=self.log_factor)  # (M, 1)
        reward = reward.float().reshape(*batch, 1)
        new[(self.state_key, "log_cov")] = state.reshape(*batch, D, N - 1)
        new[(self.state_key, "step")] = (step + 1).reshape(*batch, 1)
        if self.env_reward_key is not None and self.reward_key in keys:
            next_tensordict.set(self.env_reward_key, next_tensordict.get(self.reward_key))
        out_device = next_tensordict.device if next_tensordict.device is not None else obs.device
        next_tensordict.set(self.reward_key, reward.to(out_device))
        for key, value in new.items():
            next_tensordict.set(key, value.to(out_device))
        if self.write_progress:
            cols = torch.arange(N - 1, device=state.device)
            acc = state.exp().masked_fill(cols >= (lengths - 1)[:, None], 0.0).sum(-1)  # (M, D)
            last = logr.double().exp()
            prog = (acc + last).max(-1).values.float().reshape(*batch, 1)
            next_tensordict.set(self.progress_key, prog.to(out_device))
        return next_tensordict

    REPLAY_BUFFER_ERR = (
        "ORCARewardTransform streams ORCA inside an env (TransformedEnv(env, transform)), one "
        "step after the other of each episode. In a replay buffer it would see sampled "
        "steps from random episodes and stitch them into a made-up trajectory. To reward "
        "stored episodes use TrajectoryRewardTransform(reward_module) there (it relabels "
        "whole trajectories at extend), e.g. TensorDictReplayBuffer(storage=..., "
        "transform=TrajectoryRewardTransform(transform.reward_module))."
    )

    def _outside_env(self) -> bool:
        """Whether the transform sits in a Compose that no env holds (a replay buffer's)."""
        ref = self.__dict__.get("_container")
        container = ref() if ref is not None else None
        if container is None:
            return False  # standalone: forward() rewards whole rollouts offline
        while isinstance(container, Compose):
            ref = container.__dict__.get("_container")
            container = ref() if ref is not None else None
        return not isinstance(container, EnvBase)

    def _inv_call(self, tensordict: TensorDictBase) -> TensorDictBase:
        if self._outside_env():  # a replay buffer's extend
            raise ValueError(self.REPLAY_BUFFER_ERR)
        return super()._inv_call(tensordict)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Offline: the same rewards for whole rollouts ``[B, T]`` with the shared module
        (reading ``("next", in_key)``, writing ``("next", out_key)``), times ``factor`` as
        each streamed step is. Refused in a replay
        buffer (use :class:`TrajectoryRewardTransform` there)."""
        if self._outside_env():  # a replay buffer's sample
            raise ValueError(self.REPLAY_BUFFER_ERR)
        m = self.reward_module
        out = m(tensordict)
        if self.log_factor != 0.0:  # the transform's own factor, as each streamed step's
            reward = out.get(m.out_key)
            scaled = (reward.double() * math.exp(self.log_factor)).to(reward.dtype)
            m.scaling.check(m, scaled)
            out.set(m.out_key, scaled)
        return out

    def __repr__(self) -> str:
        m = self.reward_module
        return (
            f"{type(self).__name__}(in_key={self.in_key_obs!r}, out_key={self.reward_key!r}, "
            f"demos={m.num_demos}, tau={self.tau}, context={m.context}, scale={m.scale!r}, "
            f"write_progress={self.write_progress})"
        )


# ------------------------------------------------------------------------------ relabelling
_PARTIAL_HINT = (
    "TrajectoryRewardTransform rewards whole trajectories, so every trajectory of the batch "
    "must be complete (from reset to done). Collect whole episodes, e.g. "
    "Collector(env, policy, ..., replay_buffer=rb, replay_write_mode='trajectory') (the "
    "buffer then receives complete trajectories only) or Collector(..., trajs_per_batch=n) "
    "for padded batches of n complete trajectories; or pass check_complete=False."
)


class TrajectoryRewardTransform(Transform):
    """Relabels complete trajectories with a reward module, optionally with n-step returns.

    An inverse-only transform, like TorchRL's ``Reward2GoTransform``: on a replay buffer
    (``TensorDictReplayBuffer(..., transform=TrajectoryRewardTransform(module))``) the
    rewards are computed when ``extend`` stores the data (the stored copy is relabelled;
    the caller's batch is left untouched) and sampling passes data through; as a collector
    post-processing step use ``Collector(..., postproc=transform.inv)``.

    Batches are padded ``[B, T]`` with a mask (``("collector", "mask")``), rows ``[B, T]``
    of consecutive steps, or flat ``[M]`` delimited by ``("collector", "traj_ids")`` or
    ``("next", "done")`` (the module's ``mask_key``, ``traj_key``, ``done_key``). Any
    method works, including non-causal OT, TemporalOT and DTW and trajectory-level demo
    pooling. With ``trajectory_features`` the module reads each trajectory's reset frame
    from its first step (``initial_key``, the root ``"observation"`` by default). Batches
    holding a partial trajectory (whose last step is not done, or whose first step is not
    an initial one where ``is_init_key`` is present) are refused.

    **n-step returns** (``n_steps > 1``, e.g. DrQ-v2's 3) are computed here, per trajectory,
    after relabelling: the stored transition at step t gets ``("next", reward)`` =
    ``sum_{j<k} gamma^j r_{t+j}`` with ``k = min(n_steps, L - t)`` steps left in its
    trajectory, every other ``"next"`` entry (observation, terminated, ...) from step
    ``t + k - 1`` except ``done`` and ``truncated``, which stay one-step so that they still
    mark where each stored episode ends, ``"steps_to_next_obs"`` = k, and the one-step
    reward kept at ``("next", "original_reward")``. A loss then bootstraps with
    ``(1 - terminated) * gamma^k * Q(next)``. Because every trajectory is complete, nothing
    is carried from one ``extend`` to the next: there is no state to checkpoint and the last
    steps of an episode are stored with it. (TorchRL's ``MultiStepTransform`` also works if
    composed *before* this transform, ``Compose(MultiStepTransform(...), this)``, since
    inverse transforms run last-to-first; it holds the last steps of each extend back until
    the next one and keeps the one-step done flags.)

    Args:
        reward_module: the :class:`~orca_torch.SequenceReward` (or
            :class:`~orca_torch.rewards.RewardSchedule`) computing the rewards, whose keys
            are used; None keeps the stored reward (e.g. the environment's) and only adds
            n-step returns.
        n_steps: the n-step look-ahead (1: none).
        gamma: the discount of the n-step sums (required when ``n_steps > 1``).
        reward_key: the reward entry when ``reward_module`` is None.
        check_complete: refuse batches with partial trajectories.
        is_init_key: the ``InitTracker`` key checked at trajectory starts where present.
        exclude_keys: entries read by the reward only, left out of what is stored once the
            batch is relabelled (e.g. the 224x224 frames of a frame reward beside an agent's
            84x84 pixels: 150 KB a step that sampling never needs).

    Attributes:
        last_returns: ``(S,)`` the summed one-step rewards of each trajectory of the latest
            ``extend`` (for logging), and ``last_lengths`` ``(S,)`` their lengths.

    Example:
        >>> from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
        >>> module = ORCAReward(demo, metric="euclidean")  # doctest: +SKIP
        >>> t = TrajectoryRewardTransform(module, n_steps=3, gamma=0.9)  # doctest: +SKIP
        >>> rb = TensorDictReplayBuffer(storage=LazyTensorStorage(10**4),  # doctest: +SKIP
        ...                             transform=t)
    """

    ENV_ERR = (
        "TrajectoryRewardTransform is an inverse transform for replay buffers and collector "
        "post-processing (postproc=transform.inv), not an env transform: rewards of whole "
        "trajectories are unknown while the episode runs. In an env, use ORCARewardTransform."
    )

    def __init__(
        self,
        reward_module: SequenceReward | RewardSchedule | None,
        *,
        n_steps: int = 1,
        gamma: float | None = None,
        reward_key: NestedKey = ("next", "reward"),
        check_complete: bool = True,
        is_init_key: NestedKey | None = "is_init",
        exclude_keys: Sequence[NestedKey] = (),
    ) -> None:
        if reward_module is not None and not isinstance(
            reward_module, (SequenceReward, RewardSchedule)
        ):
            raise TypeError(
                f"reward_module must be a SequenceReward, a RewardSchedule or None, got "
                f"{type(reward_module).__name__}."
            )
        if isinstance(n_steps, bool) or not isinstance(n_steps, int) or n_steps < 1:
            raise ValueError(f"n_steps must be an int >= 1, got {n_steps!r}.")
        if n_steps > 1:
            if gamma is None or not (isinstance(gamma, (int, float)) and 0 <= gamma <= 1):
                raise ValueError(
                    f"n_steps={n_steps} needs the discount gamma in [0, 1], got {gamma!r}."
                )
        out_key = reward_module.out_key if reward_module is not None else unravel_key(reward_key)
        in_keys_inv = [reward_module.in_key] if reward_module is not None else []
        super().__init__(
            in_keys=[], out_keys=[], in_keys_inv=in_keys_inv, out_keys_inv=[out_key]
        )
        self.reward_module = reward_module
        self.n_steps = n_steps
        self.gamma = None if gamma is None else float(gamma)
        self._reward_key = out_key
        self.check_complete = bool(check_complete)
        self.is_init_key = is_init_key
        self.exclude_keys = [unravel_key(k) for k in exclude_keys]
        self.last_returns: Tensor | None = None
        self.last_lengths: Tensor | None = None

    @property
    def reward_key(self) -> NestedKey:
        """The reward entry relabelled: the module's ``out_key`` as it is now (a later
        ``module.set_keys(out_key=...)`` is followed), else the ``reward_key`` given."""
        m = self.reward_module
        return self._reward_key if m is None else m.out_key

    def __setstate__(self, state: dict[str, Any]) -> None:
        # a state pickled before reward_key read the module: its copy is the given key
        if "reward_key" in state:
            state.setdefault("_reward_key", state.pop("reward_key"))
        super().__setstate__(state)

    def _keys(self) -> tuple[NestedKey | None, NestedKey | None, NestedKey | None]:
        m = self.reward_module
        if m is None:
            return ("collector", "mask"), ("collector", "traj_ids"), ("next", "done")
        return m.mask_key, m.traj_key, m.done_key

    def set_container(self, container) -> None:
        if isinstance(container, EnvBase) or getattr(container, "parent", None) is not None:
            raise ValueError(self.ENV_ERR)
        super().set_container(container)

    def _call(self, next_tensordict: TensorDictBase) -> TensorDictBase:
        raise ValueError(self.ENV_ERR)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        return tensordict  # sampling: the stored rewards are already relabelled

    def segments(self, td: TensorDictBase) -> tuple[Tensor, Tensor, Tensor]:
        """The batch's trajectories (:func:`~orca_torch.rewards.segment_trajectories`),
        checked to be complete unless ``check_complete`` is False."""
        mask_key, traj_key, done_key = self._keys()
        index, lengths, last = segment_trajectories(
            td, mask_key=mask_key, traj_key=traj_key, done_key=done_key
        )
        if not self.check_complete:
            return index, lengths, last
        keys = td.keys(True)
        if done_key not in keys:
            raise KeyError(
                f"TrajectoryRewardTransform checks that trajectories are complete with "
                f"{done_key!r}, which the batch lacks (keys: "
                f"{sorted(str(k) for k in td.keys(True, True))}); pass check_complete=False "
                f"if the batch is known to hold whole episodes."
            )
        done = td.get(done_key).reshape(-1).to(last.device)
        bad = ~done[last].bool()
        if bool(bad.any()):
            where = int(last[bad][0])
            n_bad = int(bad.sum())
            raise ValueError(
                f"the batch holds {n_bad} partial trajector{'y' if n_bad == 1 else 'ies'} "
                f"(the first ends at flat step {where} without {done_key!r}). " + _PARTIAL_HINT
            )
        if self.is_init_key is not None and self.is_init_key in keys:
            init = td.get(self.is_init_key).reshape(-1).to(index.device)
            first = index[:, 0]
            bad = ~init[first].bool()
            if bool(bad.any()):
                n_bad = int(bad.sum())
                raise ValueError(
                    f"the batch holds {n_bad} trajector{'y' if n_bad == 1 else 'ies'} "
                    f"that started before the batch (first step at flat position "
                    f"{int(first[bad][0])} has {self.is_init_key!r} False). " + _PARTIAL_HINT
                )
        return index, lengths, last

    def _inv_call(self, tensordict: TensorDictBase) -> TensorDictBase:
        if self.parent is not None:
            raise ValueError(self.ENV_ERR)
        if "steps_to_next_obs" in tensordict.keys():
            raise ValueError(
                "this batch already holds n-step returns ('steps_to_next_obs'): "
                "TrajectoryRewardTransform must see one-step trajectories. Let it compute the "
                "n-step returns (n_steps=..., gamma=...), or put MultiStepTransform *first* in "
                "the Compose so that it runs after the relabelling."
            )
        segments = self.segments(tensordict)
        if self.reward_module is not None:
            self.reward_module.reward_tensordict(tensordict, segments=segments)
        elif self.reward_key not in tensordict.keys(True):
            raise _missing_reward(tensordict, self.reward_key)
        index, lengths, _ = segments
        reward = tensordict.get(self.reward_key).reshape(-1)
        valid = index >= 0
        per_step = torch.where(valid, reward[index.clamp(min=0).to(reward.device)], 0.0)
        self.last_returns = per_step.sum(-1).detach()
        self.last_lengths = lengths
        if self.exclude_keys:  # before the n-step gathers, which would copy them
            tensordict = tensordict.exclude(*self.exclude_keys)
        if self.n_steps > 1:
            tensordict = self._n_step(tensordict, index, lengths, per_step)
        return tensordict

    def _n_step(
        self, td: TensorDictBase, index: Tensor, lengths: Tensor, per_step: Tensor
    ) -> TensorDictBase:
        n, gamma = self.n_steps, self.gamma
        S, T = index.shape
        device = per_step.device
        t = torch.arange(T, device=device)
        lengths = lengths.to(device)
        k = torch.minimum(torch.full_like(index, n), lengths[:, None] - t).clamp(min=1)  # (S, T)
        padded = torch.cat([per_step, per_step.new_zeros(S, n)], 1)  # zeros past the end
        ret = sum(gamma**j * padded[:, j : j + T] for j in range(n))  # (S, T)
        index = index.to(device)
        valid = index >= 0
        src = torch.gather(index, 1, (t + k - 1).clamp(max=T - 1))  # (S, T) flat positions
        dst, src = index[valid], src[valid]
        batch = td.batch_size
        M = td.numel()
        flat_next = td.get("next").reshape(M)
        reward_key = _tuple(self.reward_key)
        if reward_key[0] != "next":
            raise ValueError(f"n-step returns need a reward under 'next', got {self.reward_key!r}.")
        # done / truncated stay one-step: they keep marking where each stored episode ends
        # (for anything that segments the storage again); terminated moves with the next
        # state, since it decides whether the n-step target bootstraps
        skip = {reward_key[1:], ("done",), ("truncated",)}
        env_key = getattr(self.reward_module, "env_reward_key", None)
        if env_key is not None and _tuple(env_key)[0] == "next":
            skip.add(_tuple(env_key)[1:])
        for key in flat_next.keys(include_nested=True, leaves_only=True):
            key_t = _tuple(key)
            if key_t in skip or key_t == ("original_reward",):
                continue
            value = flat_next.get(key)
            moved = value.clone()
            moved[dst.to(value.device)] = value[src.to(value.device)]
            td.set(("next", *key_t), moved.reshape(*batch, *value.shape[1:]))
        old = td.get(self.reward_key)
        flat_r = old.reshape(M).clone()
        flat_r[dst.to(old.device)] = ret[valid].to(old.device, old.dtype)
        td.set(("next", "original_reward"), old.clone())
        td.set(self.reward_key, flat_r.reshape(old.shape))
        steps = torch.ones(M, dtype=torch.long, device=device)
        steps[dst] = k[valid]
        out_device = td.device if td.device is not None else device
        td.set("steps_to_next_obs", steps.reshape(*batch, 1).to(out_device))
        return td

    def __repr__(self) -> str:
        inner = "None" if self.reward_module is None else self.reward_module.extra_repr()
        return f"{type(self).__name__}({inner}, n_steps={self.n_steps}, gamma={self.gamma})"


def _missing_reward(td: TensorDictBase, key: NestedKey) -> KeyError:
    have = sorted(str(k) for k in td.keys(True, True))
    return KeyError(f"the batch has no reward at {key!r} to keep; its keys are {have}.")
