"""SequenceReward: demos as buffers, features, a method of the functional core, pooling
and scale; ORCAReward and one shortcut per baseline.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any

import torch
from tensordict import NestedKey, TensorDict, TensorDictBase
from torch import Tensor, nn

from orca_torch.functional import (
    cost_matrix,
    reward_fn_defaults,
    reward_fn_names,
)
from orca_torch.rewards.checks import (
    check_features,
    check_options,
    check_saved_state,
    json_tensor,
    method_fn,
)
from orca_torch.rewards.features import (
    accepts_lengths,
    demo_features,
    encode_frames,
    learner_features,
    resolve_encoder,
)
from orca_torch.rewards.inputs import (
    as_demo_list,
    check_learner_frames,
    gather_trajectories,
    padded_lengths,
    step_lengths,
    write_trajectory_rewards,
)
from orca_torch.rewards.keys import TensorKeys
from orca_torch.rewards.scales import RewardSanityError, RewardScale, make_scale
from orca_torch.rewards.spec import DEFAULT_TARGET_RETURN, check_scale_for, default_scale

__all__ = [
    "RewardSanityError", "SequenceReward", "ORCAReward", "OTReward", "TemporalOTReward",
    "DTWReward", "ThresholdReward", "FinalFrameReward", "EvenReward",
]

class SequenceReward(TensorKeys, nn.Module):
    """Rewards learner trajectories for following one or several demonstrations.

    For learner features ``x`` ``(B, T, F)`` and demo features ``y`` ``(D, N, F)`` the
    module computes the cost ``C = cost_matrix(x, y)`` ``(B, D, T, N)``, the method's rewards
    against every demo ``(B, D, T)``, pools them over demos and scales them.

    Features are made in two stages, both optional: the per-frame ``encoder`` (a ResNet, a
    state selection), then ``trajectory_features``, a function of a *whole* trajectory that
    sees the reset frame first. The latter is what relative features need, such as
    Metaworld's hand minus object and object displacement since reset
    (:class:`orca_torch.tasks.MetaworldFeatures`): the module applies it to the learner's
    reset frame followed by the T frames reached by its steps, then drops frame 0, and to
    all of a demo's frames (a demo's frame 0 is its reset frame).

    Args:
        method: a name from :func:`orca_torch.functional.reward_fn_names` (``"orca"``,
            ``"ot"``, ``"temporal_ot"``, ``"dtw"``, ``"threshold"``, ``"final_frame"``,
            ``"even"``).
        demos: one tensor ``(N, ...)`` or a list of them (lengths may differ): features or
            states ``(N, F)``, or frames ``(N, H, W, 3)`` uint8 / ``(N, 3, H, W)``. Demo
            TensorDicts (:mod:`orca_torch.tasks.demo`) are read at ``demo_key``.
        encoder: an ``nn.Module`` mapping frames ``(M, ...)`` to features ``(M, F)``,
            applied to demos once (without gradients) and to learner frames on every call
            (:func:`~orca_torch.encoder_files.load_encoder` loads one from a file or a name; a
            TorchScript module is wrapped in :class:`~orca_torch.encoders.ScriptedEncoder`,
            which gives it float ``(M, 3, H, W)`` frames in [0, 1]). None: identity for
            features, :class:`~orca_torch.encoders.ResNetEncoder` (the paper's, the
            package's own ResNet-50: no torchvision needed) for frames.
        trajectory_features: a callable or ``nn.Module`` mapping a batch of whole
            trajectories ``(S, T+1, F0)`` (reset frame first, after the encoder) to
            ``(S, T+1, F)``; it may take ``lengths=`` (``(S,)`` valid frames, reset frame
            included, padding after them). Held as a submodule when it is one, so its state
            (e.g. the demos' spread) is in the ``state_dict``. None: no second stage.
        metric: ``"cosine"`` (the paper's, for image features), ``"euclidean"`` or
            ``"sqeuclidean"`` (for state features).
        context: TemporalOT's context window K (1 = none).
        causal_context: average the context window over past frames instead of future
            ones, so that ``r_t`` depends on frames ``<= t`` (needed for streaming).
        pool: with several demos, ``"trajectory"`` keeps per rollout the demo with the
            largest summed reward (the reference), ``"step"`` the max over demos per step.
        scale: how rewards are scaled: None (the default here: the raw rewards), a number
            (a constant factor), ``"first_episode"`` (the paper's choice: the factor
            ``target_return / |summed reward|`` of the first trajectory rewarded, fixed then),
            or for ORCA only ``"bounded"``, ``"calibrated"`` or ``"progress"``. The method's
            recommended scale is :func:`~orca_torch.rewards.spec.default_scale`, which
            :class:`ORCAReward` and the CLI's ``--scale auto`` use. Each value is one
            :class:`~orca_torch.rewards.scales.RewardScale` object (``module.scaling``),
            which does the shaping and holds the factor's state; :mod:`orca_torch.rewards.scales`
            defines each (the one place this is defined).
        target_return: the summed reward of the first episode under ``"first_episode"``,
            ``"calibrated"`` and ``"progress"``.
        reward_limit: the largest |scaled reward| accepted; beyond it the module acts as
            ``on_limit`` says. None: no limit. Non-finite rewards always raise.
        on_limit: ``"raise"`` (:class:`RewardSanityError`, the default; what training
            uses) or ``"warn"`` (a ``RuntimeWarning``). Rewards are never clipped.
        in_key, initial_key, out_key, env_reward_key, mask_key, traj_key, done_key,
            demo_key: the TensorDict keys it reads and writes (``module.tensor_keys``, see
            :class:`~orca_torch.rewards.keys.AcceptedKeys` for each and its default).
        **method_config: the method's options (``tau``, ``smooth``, ``reg``, ``mask_k``...),
            checked by :func:`~orca_torch.functional.get_reward_fn`.

    Example:
        >>> demo = torch.eye(4)  # (N=4, F=4)
        >>> m = SequenceReward("orca", demo, tau=0.1, scale="first_episode")
        >>> r = m(torch.eye(4)[None])  # (B=1, T=4)
        >>> round(float(r.sum()), 4)
        10.0
    """

    def __init__(
        self,
        method: str,
        demos: Tensor | Sequence[Tensor] | TensorDictBase,
        *,
        encoder: nn.Module | None = None,
        trajectory_features: Callable[..., Tensor] | nn.Module | None = None,
        metric: str = "cosine",
        context: int = 1,
        causal_context: bool = False,
        pool: str = "trajectory",
        scale: str | float | None = None,
        target_return: float = DEFAULT_TARGET_RETURN,
        reward_limit: float | None = 1e4,
        on_limit: str = "raise",
        in_key: NestedKey = ("next", "observation"),
        initial_key: NestedKey | None = None,
        out_key: NestedKey = ("next", "reward"),
        env_reward_key: NestedKey | None = ("next", "env_reward"),
        mask_key: NestedKey | None = ("collector", "mask"),
        traj_key: NestedKey | None = ("collector", "traj_ids"),
        done_key: NestedKey | None = ("next", "done"),
        demo_key: NestedKey | None = None,
        **method_config: Any,
    ) -> None:
        super().__init__()
        if method not in reward_fn_names():
            raise ValueError(
                f"unknown reward method {method!r}; expected one of {reward_fn_names()}."
            )
        scaling = make_scale(scale)  # checks it
        check_options(pool=pool, context=context, on_limit=on_limit, reward_limit=reward_limit,
                      target_return=target_return, trajectory_features=trajectory_features)
        self.method = method
        self.method_config = dict(method_config)  # the options given
        self._fn, self._log_method = method_fn(method, method_config, scaling.value)
        self.metric = metric
        self.context = context
        self.causal_context = bool(causal_context)
        self.pool = pool
        self.scaling: RewardScale = scaling  # the scale's rule (``scale`` names it)
        self.target_return = float(target_return)
        self.reward_limit = None if reward_limit is None else float(reward_limit)
        self.on_limit = on_limit
        self._init_keys(
            in_key=in_key, initial_key=initial_key, out_key=out_key,
            env_reward_key=env_reward_key, mask_key=mask_key, traj_key=traj_key,
            done_key=done_key, demo_key=demo_key,
        )
        demo_list = as_demo_list(demos, self.demo_key)
        self.frame_shape = tuple(demo_list[0].shape[1:])
        self.encoder = resolve_encoder(encoder, self.frame_shape)
        if isinstance(trajectory_features, nn.Module):
            self.trajectory_features = trajectory_features
        else:
            self._trajectory_fn = trajectory_features
        self._features_take_lengths = trajectory_features is not None and accepts_lengths(
            trajectory_features
        )
        self.register_buffer("demo_features", torch.empty(0))
        self.register_buffer("demo_lengths", torch.empty(0, dtype=torch.long))
        self.register_buffer("log_scale", torch.zeros((), dtype=torch.float64))
        self.register_buffer("scale_fixed", torch.zeros((), dtype=torch.bool))
        scaling.attach(self)  # its own buffers (demo_cost_scale), so state_dict keys are flat
        self.set_demos(demo_list)

    @property
    def scale(self) -> str | float | None:
        """The scale (None, a float or a name); setting it swaps the scale's rule and keeps
        what the current demos give it (e.g. ``module.scale = None`` for raw rewards)."""
        return self.scaling.value

    @scale.setter
    def scale(self, value: str | float | None) -> None:
        scaling = make_scale(value)
        check_scale_for(self.method, scaling.value, log_method=self._log_method)
        if scaling.value != self.scaling.value:
            scaling.take_over(self)
            self.scaling = scaling

    def get_extra_state(self) -> Tensor:
        """What a ``state_dict`` records beside the buffers (as ``_extra_state``, a uint8
        tensor of JSON, so that every entry stays a tensor): the method and the scale its
        factor and buffers belong to, checked when it is loaded."""
        return json_tensor({"method": self.method, "scale": self.scale})

    def set_extra_state(self, state: Tensor | None) -> None:
        """(Checked in :meth:`_load_from_state_dict`, before any buffer is loaded.)"""

    def _load_from_state_dict(self, state_dict, prefix, *args, **kwargs):
        # refuse a state_dict of another method or scale before anything is loaded: its
        # factor (and a demo-unit scale's buffers) mean something else here. One saved
        # before this was recorded has no "_extra_state": taken as it is.
        check_saved_state(state_dict.setdefault(prefix + "_extra_state", None), self)
        super()._load_from_state_dict(state_dict, prefix, *args, **kwargs)

    def __setstate__(self, state: dict[str, Any]) -> None:
        # a module pickled before the scale objects and tensor_keys kept its scale and keys
        # as plain attributes
        old = state.pop("scale", None)
        old_keys = self._pop_pickled_keys(state)
        super().__setstate__(state)
        if "scaling" not in self.__dict__:
            self.scaling = make_scale(old)
        if "tensor_keys" not in self.__dict__:
            self.tensor_keys = self._AcceptedKeys(**old_keys)

    @property
    def method_options(self) -> dict[str, Any]:
        """Every option of the method: its registered defaults with the ones given over them."""
        return {**reward_fn_defaults(self.method), **self.method_config}

    @property
    def _features_fn(self) -> Callable[..., Tensor] | None:
        mod = self._modules.get("trajectory_features")
        return mod if mod is not None else self.__dict__.get("_trajectory_fn")

    @property
    def uses_trajectory_features(self) -> bool:
        """Whether rewards need each trajectory's reset frame (``trajectory_features``)."""
        return self._features_fn is not None

    # -------------------------------------------------------------------------- demos
    @torch.no_grad()
    def set_demos(self, demos: Tensor | Sequence[Tensor]) -> None:
        """Embeds ``demos`` and stores them (padded) with their lengths; e.g. after
        fine-tuning the encoder, call it again with the raw demos."""
        demo_list = as_demo_list(demos, self.demo_key)
        feats, padded, lengths = demo_features(
            demo_list, self.encode, self._features_fn, self._features_take_lengths)
        device = self.log_scale.device  # where the module lives
        self.demo_features = padded.to(device)
        self.demo_lengths = lengths.to(device)
        self.frame_shape = tuple(demo_list[0].shape[1:])
        self.scaling.set_demos(self, feats)

    @property
    def num_demos(self) -> int:
        return self.demo_features.shape[0]

    @property
    def feature_dim(self) -> int:
        return self.demo_features.shape[-1]

    def encode(self, frames: Tensor) -> Tensor:
        """The per-frame encoder: ``(M, *frame_shape) -> (M, F)`` floating features."""
        return encode_frames(self.encoder, frames)

    def features(self, frames: Tensor, lengths: Tensor, initial: Tensor | None = None) -> Tensor:
        """Learner features ``(B, T, F)`` from frames ``(B, T, ...)`` padded after ``lengths``.

        Args:
            frames: the frames reached by each step.
            lengths: ``(B,)`` valid steps per row.
            initial: ``(B, ...)`` each row's reset frame; required with
                ``trajectory_features``, ignored without.
        """
        return learner_features(frames, lengths, initial, self.encode, self._features_fn,
                                self._features_take_lengths, self.initial_key)

    def reset_scale(self) -> None:
        """Forgets the first-episode scale; the next call fixes it again."""
        self.scaling.reset(self)

    @property
    def scale_factor(self) -> float | None:
        """The factor applied to rewards (None while a first-episode factor is not fixed
        yet, and for ``"bounded"``, which is not a factor; for ``"calibrated"`` and
        ``"progress"`` the factor applied to the shaped rewards)."""
        return self.scaling.factor(self)

    # -------------------------------------------------------------------------- core
    def compute(
        self, features: Tensor, lengths: Tensor | None = None, *, return_info: bool = False
    ) -> Tensor | tuple[Tensor, dict[str, Tensor]]:
        """Rewards ``(B, T)`` from learner features ``(B, T, F)`` (padding after ``lengths``).

        Padded steps get reward 0. With ``return_info`` also a TensorDict of batch size
        ``(B,)`` (index it by rollout, move it with ``.to``): ``cost``
        ``(B, D, T, N)``, ``assignment`` ``(B, D, T, N)`` (ORCA's coverage, the OT plan,
        the DTW path...), ``demo_index`` (``(B,)`` for trajectory pooling, ``(B, T)`` per
        step), ``demo_rewards`` ``(B, D, T)`` before pooling and scaling (log rewards for
        ORCA), and ``lengths``.
        """
        check_features(features, self.demo_features)
        B, T = features.shape[:2]
        device = self.demo_features.device
        features = features.to(device)
        lengths, valid, row_lengths = step_lengths(lengths, B, T, device)
        N = self.demo_features.shape[1]
        demo_lengths = None if bool((self.demo_lengths == N).all()) else self.demo_lengths
        cost = cost_matrix(features, self.demo_features, metric=self.metric, context=self.context,
                           causal=self.causal_context, x_lengths=lengths,
                           y_lengths=demo_lengths)  # (B, D, T, N)
        d_lengths = None if demo_lengths is None else demo_lengths[None]
        l_lengths = None if lengths is None else lengths[:, None]
        r = assignment = None
        if return_info or self.scaling.needs_method_rewards:
            out = self._fn(cost, demo_lengths=d_lengths, learner_lengths=l_lengths,
                           return_assignment=return_info)
            r, assignment = out if return_info else (out, None)  # (B, D, T)
        rewards, index = self.scaling.rewards(
            self, cost, r, demo_lengths=d_lengths, learner_lengths=l_lengths, valid=valid,
            learner_mask=None if lengths is None else valid,
        )
        if not return_info:
            return rewards
        info = TensorDict({
            "cost": cost,
            "assignment": assignment,
            "demo_index": index,
            "demo_rewards": r,
            "lengths": row_lengths,
        }, batch_size=[rewards.shape[0]])
        return rewards, info

    def apply_scale(self, pooled: Tensor, valid: Tensor, log: bool) -> Tensor:
        """Pooled rewards ``(M, T)`` (log rewards when ``log``) times the module's factor
        (fixing a first-episode factor on the first call), 0 where ``valid`` is False,
        checked against ``reward_limit`` / ``on_limit`` and for NaN/inf. The last step of
        :meth:`compute` (:meth:`RewardScale.apply`), which
        :meth:`RewardScale.stream_step` applies to each streamed step too."""
        return self.scaling.apply(self, pooled, valid, log)

    # -------------------------------------------------------------------------- forward
    def forward(
        self,
        x: Tensor | TensorDictBase,
        *,
        mask: Tensor | None = None,
        lengths: Tensor | None = None,
        initial: Tensor | None = None,
        return_info: bool = False,
    ):
        """Rewards for trajectories of frames or features.

        Args:
            x: a tensor ``(B, T, ...)`` (or ``(T, ...)``) of the frames reached by each
                step, shaped like the demo frames, or a TensorDict (see
                :meth:`reward_tensordict`).
            mask: for a tensor, ``(B, T)`` bool, True at valid steps (a prefix of each row).
            lengths: for a tensor, ``(B,)`` valid steps per row (instead of ``mask``).
            initial: for a tensor, ``(B, ...)`` (or ``(...)``) the reset frame of each
                trajectory; needed with ``trajectory_features``.
            return_info: also return the dict of :meth:`compute`.

        Returns:
            Rewards ``(B, T)`` (0 on padding), or the TensorDict (the same object, updated
            in place); with ``return_info`` a tuple ``(result, info)``.
        """
        if isinstance(x, TensorDictBase):
            return self.reward_tensordict(x, return_info=return_info)
        if not isinstance(x, Tensor):
            raise TypeError(f"x must be a tensor or a TensorDict, got {type(x).__name__}.")
        nf = len(self.frame_shape)
        if x.dim() == nf + 1:
            m = None if mask is None else mask[None]
            lg = None if lengths is None else torch.as_tensor(lengths).reshape(1)
            ini = None if initial is None else initial[None]
            out = self.forward(x[None], mask=m, lengths=lg, initial=ini, return_info=return_info)
            return (out[0][0], out[1]) if return_info else out[0]
        check_learner_frames(x, self.frame_shape)
        B, T = x.shape[:2]
        given = mask is not None or lengths is not None
        lengths = padded_lengths(mask, lengths, B, T, x.device)
        feats = self.features(x, lengths, initial)
        out = self.compute(feats, lengths if given else None, return_info=return_info)
        if return_info:
            return out[0].to(x.device), out[1]
        return out.to(x.device)

    def reward_tensordict(
        self,
        td: TensorDictBase,
        *,
        segments: tuple[Tensor, Tensor, Tensor] | None = None,
        return_info: bool = False,
    ):
        """Rewards the trajectories of a TensorDict batch and writes them at ``out_key``.

        Batches are padded ``[B, T]`` with a mask (``mask_key``), rows ``[B, T]`` of
        consecutive steps, or flat ``[M]`` delimited by ``traj_key`` or ``done_key`` (see
        :func:`segment_trajectories`). Frames are read at ``in_key``; with
        ``trajectory_features`` each trajectory's reset frame is read at ``initial_key`` at
        its first step. The environment's reward found at ``out_key`` is kept at
        ``env_reward_key``.

        Args:
            td: the batch (updated in place).
            segments: the output of :func:`segment_trajectories` when already computed.
            return_info: also return the dict of :meth:`compute`, with ``"index"`` mapping
                each trajectory's steps to the flattened batch.

        Returns:
            ``td``, or ``(td, info)``.
        """
        steps, lengths, index, initial = gather_trajectories(
            td, self.tensor_keys, self.frame_shape, self.uses_trajectory_features, segments)
        feats = self.features(steps, lengths.to(steps.device), initial)
        out = self.compute(feats, lengths, return_info=return_info)
        rewards, info = out if return_info else (out, None)
        self.write_rewards(td, rewards, index)
        if return_info:
            info["index"] = index
            return td, info
        return td

    def write_rewards(self, td: TensorDictBase, rewards: Tensor, index: Tensor) -> None:
        """Writes per-trajectory rewards ``(S, T)`` at the flat positions ``index`` of
        ``td`` (0 elsewhere), keeping the environment's reward at ``env_reward_key``."""
        write_trajectory_rewards(td, rewards, index, self.out_key, self.env_reward_key)

    def extra_repr(self) -> str:
        cfg = ", ".join(f"{k}={v!r}" for k, v in self.method_config.items())
        feats = ", trajectory_features" if self.uses_trajectory_features else ""
        return (
            f"method={self.method!r}{', ' + cfg if cfg else ''}, demos={self.num_demos} "
            f"(lengths {self.demo_lengths.tolist()}), features={self.feature_dim}{feats}, "
            f"metric={self.metric!r}, context={self.context}, pool={self.pool!r}, "
            f"scale={self.scale!r}"
        )


# ------------------------------------------------------------------------------ shortcuts
class ORCAReward(SequenceReward):
    """ORCA rewards (ordered coverage): :class:`SequenceReward` with ``method="orca"``.

    Its default scale is ``"progress"``: ORCA at a temperature set by each demo's own cost
    unit plus a dense in-order progress term, times the first-episode factor (see
    :mod:`orca_torch.rewards.scales`). It is the default because in the tuning runs of
    README's "Choosing ORCA's scale" it learned as well as the best scale tried, with the
    smallest Q values of the scaled forms, and of the forms with a bounded range it ranks
    trajectories best on the reward-quality suite (the figures are in that section). With
    it, ``tau`` cancels in the hard recursion (it sets the smooth one's sharpness only);
    ``scale=None`` gives the raw rewards at ``tau``, and ``scale="first_episode"`` is the
    paper's choice (``10 / |first episode's summed reward|``).

    Args:
        demos: as in :class:`SequenceReward`.
        scale: as in :class:`SequenceReward` (default ``"progress"``,
            :data:`~orca_torch.rewards.spec.DEFAULT_SCALE`).
        **kwargs: the other arguments of :class:`SequenceReward` and ORCA's options:
            ``tau``, the temperature of ``P = exp(-C / tau)``, and ``smooth``, 0 for the
            exact recursion or ``gamma > 0`` for the differentiable soft max (defaults: those
            of :func:`~orca_torch.functional.orca_rewards`).

    Example:
        >>> m = ORCAReward(torch.eye(3), tau=0.1, scale="bounded")
        >>> m(torch.eye(3)[None]).shape
        torch.Size([1, 3])
    """

    def __init__(self, demos, *, scale: str | float | None = default_scale("orca"),
                 **kwargs: Any) -> None:
        super().__init__("orca", demos, scale=scale, **kwargs)


def _shortcut(name: str, method: str, doc: str, **defaults: Any) -> type:
    def __init__(self, demos, **kwargs: Any) -> None:
        SequenceReward.__init__(self, method, demos, **{**defaults, **kwargs})

    return type(
        name, (SequenceReward,), {"__init__": __init__, "__doc__": doc, "__module__": __name__}
    )


OTReward = _shortcut(
    "OTReward", "ot", "Entropic OT rewards: :class:`SequenceReward` with ``method='ot'``."
)
TemporalOTReward = _shortcut(
    "TemporalOTReward",
    "temporal_ot",
    "TemporalOT rewards (masked Sinkhorn, context 3 by default): ``method='temporal_ot'``.",
    context=3,
)
DTWReward = _shortcut("DTWReward", "dtw", "DTW rewards: ``method='dtw'``.")
ThresholdReward = _shortcut(
    "ThresholdReward", "threshold", "Threshold rewards: ``method='threshold'``."
)
FinalFrameReward = _shortcut(
    "FinalFrameReward", "final_frame", "Final-frame rewards: ``method='final_frame'``."
)
EvenReward = _shortcut("EvenReward", "even", "Even (band without OT) rewards: ``method='even'``.")
