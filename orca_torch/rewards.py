"""Reward modules: demos as buffers, an encoder, and a method of the functional core.

``SequenceReward(method, demos)`` rewards whole learner trajectories for following the demos
(any method of :func:`orca_torch.functional.reward_fn_names`); ``ORCAReward(demos)`` and one
shortcut per baseline fix the method. The module holds the demo embeddings (padded, with
their lengths) as buffers, so ``.to(device)``, ``state_dict()`` and ``torch.save`` work, and
it calls the pure functions of :mod:`orca_torch.functional` for the maths.

Input is a tensor ``(B, T, ...)`` of frames or features, or a TensorDict with batch dims
``[B, T]`` (padded, with a mask such as ``("collector", "mask")``) or flat ``[M]``
(trajectories delimited by ``("collector", "traj_ids")`` or ``("next", "done")``); the
rewards come back as ``(B, T)`` or are written into the TensorDict.

Example:
    >>> import torch
    >>> from orca_torch import ORCAReward
    >>> demo = torch.linspace(0, 1, 5)[:, None].repeat(1, 2)  # (N=5, F=2) states
    >>> reward = ORCAReward(demo, metric="euclidean", tau=0.1)
    >>> rollouts = torch.stack([demo, demo.flip(0)])  # in order, and reversed
    >>> r = reward(rollouts)  # (B=2, T=5)
    >>> bool(r[0].sum() > r[1].sum())
    True
"""

from __future__ import annotations

import inspect
import math
import warnings
from collections.abc import Sequence
from typing import Any

import torch
from tensordict import NestedKey, TensorDictBase
from tensordict.utils import unravel_key
from torch import Tensor, nn

from orca_torch.functional import cost_matrix, get_reward_fn, pool_demos, reward_fn_names
from orca_torch.functional.utils import describe

__all__ = [
    "SequenceReward",
    "ORCAReward",
    "OTReward",
    "TemporalOTReward",
    "DTWReward",
    "ThresholdReward",
    "FinalFrameReward",
    "EvenReward",
]

SCALES = (None, "first_batch", "bounded")


# ------------------------------------------------------------------------------ helpers
def _as_demo_list(demos: Any, demo_key: NestedKey) -> list[Tensor]:
    if isinstance(demos, (Tensor, TensorDictBase)):
        demos = [demos]
    if not isinstance(demos, Sequence) or isinstance(demos, str) or len(demos) == 0:
        raise TypeError(
            f"demos must be a tensor (N, ...) or a non-empty list of them (or Demo "
            f"TensorDicts), got {type(demos).__name__}."
        )
    out = []
    for i, d in enumerate(demos):
        if isinstance(d, TensorDictBase):
            if demo_key not in d.keys(include_nested=True):
                raise KeyError(
                    f"demo {i} has no key {demo_key!r} (it has {sorted(map(str, d.keys()))}); "
                    f"choose the entry with demo_key=..."
                )
            d = d.get(demo_key)
        if not isinstance(d, Tensor):
            raise TypeError(f"demo {i} must be a torch.Tensor, got {type(d).__name__}.")
        if d.dim() < 2:
            raise ValueError(
                f"demo {i} must have shape (N, F) (features) or (N, H, W, C) / (N, C, H, W) "
                f"(frames), got {describe(d)}."
            )
        if d.shape[0] == 0:
            raise ValueError(f"demo {i} is empty: it has no frames ({describe(d)}).")
        out.append(d)
    shapes = {tuple(d.shape[1:]) for d in out}
    if len(shapes) > 1:
        raise ValueError(
            f"all demos must have the same frame shape, got {sorted(shapes)}; demos may "
            f"differ in length only."
        )
    return out


def _key_error(td: TensorDictBase, keys: Sequence[NestedKey], what: str) -> KeyError:
    have = sorted(str(k) for k in td.keys(include_nested=True, leaves_only=True))
    return KeyError(f"the TensorDict has no {what} {list(keys)}; its keys are {have}.")


def _check_mask(mask: Tensor, shape: tuple[int, int]) -> Tensor:
    if not isinstance(mask, Tensor) or mask.dtype != torch.bool:
        got = describe(mask) if isinstance(mask, Tensor) else type(mask).__name__
        raise TypeError(f"mask must be a bool tensor of shape {shape}, got {got}.")
    if mask.dim() == 3 and mask.shape[-1] == 1:
        mask = mask[..., 0]
    if tuple(mask.shape) != tuple(shape):
        raise ValueError(f"mask must have shape {shape} (B, T), got {describe(mask)}.")
    return mask


def _no_valid_step_error() -> ValueError:
    return ValueError(
        "the mask has a trajectory with no valid step (or no True entry at all): every "
        "trajectory needs at least one valid step; drop empty rows before computing rewards."
    )


def segment_trajectories(
    td: TensorDictBase,
    *,
    mask_key: NestedKey | None = ("collector", "mask"),
    traj_key: NestedKey | None = ("collector", "traj_ids"),
    done_key: NestedKey | None = ("next", "done"),
) -> tuple[Tensor, Tensor, Tensor]:
    """Finds the trajectories of a TensorDict batch.

    A trajectory is a maximal run of consecutive valid steps (``mask_key`` True where the
    entry exists) along the last batch dim, within one row, with one trajectory id
    (``traj_key``, where it exists) and not crossing a done step (``done_key``).

    Args:
        td: batch dims ``[B, T]`` (rows of padded or consecutive steps) or ``[M]`` (flat,
            trajectories one after another; needs ``traj_key`` or ``done_key``).

    Returns:
        ``(index, lengths, last)``: ``index`` ``(S, T_max)`` int64 positions of the steps of
        each of the S trajectories in the flattened batch (``-1`` on padding),
        ``lengths`` ``(S,)``, and ``last`` ``(S,)`` the flat position of each one's last step.
    """
    if td.batch_dims not in (1, 2):
        raise ValueError(
            f"the TensorDict must have batch dims [B, T] (padded trajectories) or [M] (flat, "
            f"with {traj_key!r} or {done_key!r}), got batch size {tuple(td.batch_size)}."
        )
    shape = tuple(td.batch_size)
    M = math.prod(shape)
    T = shape[-1]
    keys = td.keys(include_nested=True)
    device = td.device if td.device is not None else torch.device("cpu")
    valid = torch.ones(shape, dtype=torch.bool)
    if mask_key is not None and mask_key in keys:
        valid = td.get(mask_key)
        valid = valid.reshape(shape) if valid.numel() == M else valid
        if valid.dtype != torch.bool or tuple(valid.shape) != shape:
            raise ValueError(f"{mask_key!r} must be bool of shape {shape}, got {describe(valid)}.")
    valid = valid.reshape(-1).cpu()
    tid = td.get(traj_key).reshape(-1).cpu() if traj_key is not None and traj_key in keys else None
    done = td.get(done_key).reshape(-1).cpu() if done_key is not None and done_key in keys else None
    if done is not None and done.numel() != M:
        raise ValueError(
            f"{done_key!r} must have one entry per step, got {describe(td.get(done_key))}."
        )
    if len(shape) == 1 and tid is None and done is None:
        raise _key_error(
            td, [traj_key, done_key], "trajectory delimiter: a flat batch needs one of"
        )
    pos = torch.nonzero(valid).reshape(-1)
    if pos.numel() == 0:
        raise _no_valid_step_error()
    if len(shape) == 2 and not bool(valid.reshape(shape).any(-1).all()):
        raise _no_valid_step_error()
    start = torch.ones_like(pos, dtype=torch.bool)
    if pos.numel() > 1:
        prev, cur = pos[:-1], pos[1:]
        b = cur != prev + 1
        b |= (cur // T) != (prev // T)
        if tid is not None:
            b |= tid[cur] != tid[prev]
        if done is not None:
            b |= done[prev].bool()
        start[1:] = b
    seg = torch.cumsum(start.long(), 0) - 1
    S = int(seg[-1]) + 1
    lengths = torch.bincount(seg, minlength=S)
    first = torch.nonzero(start).reshape(-1)
    offset = torch.arange(pos.numel()) - first[seg]
    index = torch.full((S, int(lengths.max())), -1, dtype=torch.long)
    index[seg, offset] = pos
    last = pos[first + lengths - 1]
    return index.to(device), lengths.to(device), last.to(device)


# ------------------------------------------------------------------------------ module
class SequenceReward(nn.Module):
    """Rewards learner trajectories for following one or several demonstrations.

    For learner features ``x`` ``(B, T, F)`` and demo features ``y`` ``(D, N, F)`` the
    module computes the cost ``C = cost_matrix(x, y)`` ``(B, D, T, N)``, the method's rewards
    against every demo ``(B, D, T)``, pools them over demos and optionally rescales them.

    Args:
        method: a name from :func:`orca_torch.functional.reward_fn_names` (``"orca"``,
            ``"ot"``, ``"temporal_ot"``, ``"dtw"``, ``"threshold"``, ``"final_frame"``,
            ``"even"``).
        demos: one tensor ``(N, ...)`` or a list of them (lengths may differ): features or
            states ``(N, F)``, or frames ``(N, H, W, 3)`` uint8 / ``(N, 3, H, W)``. Demo
            TensorDicts (:mod:`orca_torch.tasks.demo`) are read at ``demo_key``.
        encoder: an ``nn.Module`` mapping frames ``(M, ...)`` to features ``(M, F)``,
            applied to demos once (without gradients) and to learner frames on every call.
            None: identity for features, :class:`~orca_torch.encoders.ResNetEncoder` (the
            paper's, needs torchvision) for frames.
        metric: ``"cosine"`` (the paper's, for image features), ``"euclidean"`` or
            ``"sqeuclidean"`` (for state features).
        context: TemporalOT's context window K (1 = none).
        causal_context: average the context window over past frames instead of future
            ones, so that ``r_t`` depends on frames ``<= t`` (needed for streaming).
        pool: with several demos, ``"trajectory"`` keeps per rollout the demo with the
            largest summed reward (the reference), ``"step"`` the max over demos per step.
        scale: None (raw rewards); ``"first_batch"`` (the paper's): the first call fixes a
            factor so that the mean absolute summed reward of its trajectories is
            ``target_return``, kept for every later call (and in the ``state_dict``);
            ``"bounded"``: ORCA's per-subgoal geometric mean ``exp(log r_t / N)`` (see below).
        target_return: the summed reward of a first-batch trajectory under ``"first_batch"``.
        reward_cap: under ``"first_batch"``, scaled rewards beyond ``+-reward_cap`` are
            clipped to it with a ``RuntimeWarning`` (a later trajectory can be many orders
            of magnitude better than the first, whose ORCA rewards may be 1e-180).
        in_key, out_key: TensorDict keys of the learner frames and of the rewards written.
            The reward at step t is computed from the frame reached by that step, so the
            default ``in_key`` is ``("next", "observation")``.
        env_reward_key: where the environment's reward found at ``out_key`` is kept (once:
            relabelling again does not overwrite it); None drops it.
        mask_key, traj_key, done_key: delimit trajectories in TensorDict batches (see
            :func:`segment_trajectories`).
        demo_key: the entry of Demo TensorDicts to use (default ``"pixels"`` when
            ``in_key`` ends with ``"pixels"``, else ``"state"``).
        **method_config: the method's options (``tau``, ``smooth``, ``reg``, ``mask_k``...),
            checked by :func:`~orca_torch.functional.get_reward_fn`.

    The bounded form (``scale="bounded"``, ORCA only) maps ``r_t`` to ``r_t ** (1 / N)``,
    the geometric mean over the N subgoals of the in-order match probabilities, in
    ``[0, 1]`` whatever the first batch was. It is monotone per step, so at every step it
    orders trajectories as ORCA does, but it is concave: summed over time it rewards being
    *near* the last subgoal for many steps more, relative to being there exactly for a few,
    so trajectory rankings by return can change (a long close-but-imperfect hold can
    overtake a short perfect finish), and differences between poor trajectories, which raw
    ORCA squashes to ~0, stay visible. With several demos each uses its own N, which makes
    demos of different lengths comparable before pooling.

    Example:
        >>> demo = torch.eye(4)  # (N=4, F=4)
        >>> m = SequenceReward("orca", demo, tau=0.1, scale="first_batch")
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
        metric: str = "cosine",
        context: int = 1,
        causal_context: bool = False,
        pool: str = "trajectory",
        scale: str | None = None,
        target_return: float = 10.0,
        reward_cap: float = 1e3,
        in_key: NestedKey = ("next", "observation"),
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
        if scale not in SCALES:
            raise ValueError(f"scale must be one of {list(SCALES)}, got {scale!r}.")
        if pool not in ("trajectory", "step"):
            raise ValueError(f"pool must be 'trajectory' or 'step', got {pool!r}.")
        if not (isinstance(context, int) and context >= 1):
            raise ValueError(f"context must be an int >= 1, got {context!r}.")
        self.method = method
        self.method_config = dict(method_config)
        probe = get_reward_fn(method, **method_config)  # checks the option names
        self._log_method = "log" in inspect.signature(probe).parameters
        if scale == "bounded" and not self._log_method:
            raise ValueError(
                f"scale='bounded' is ORCA's per-subgoal geometric mean of probabilities; "
                f"method {method!r} gives no log-probability rewards. Use scale=None or "
                f"'first_batch'."
            )
        self._fn = get_reward_fn(
            method, **method_config, **({"log": True} if self._log_method else {})
        )
        self.metric = metric
        self.context = context
        self.causal_context = bool(causal_context)
        self.pool = pool
        self.scale = scale
        self.target_return = float(target_return)
        self.reward_cap = float(reward_cap)
        self.in_key = unravel_key(in_key)
        self.out_key = unravel_key(out_key)
        self.env_reward_key = None if env_reward_key is None else unravel_key(env_reward_key)
        self.mask_key, self.traj_key, self.done_key = mask_key, traj_key, done_key
        if demo_key is None:
            last = self.in_key[-1] if isinstance(self.in_key, tuple) else self.in_key
            demo_key = "pixels" if last == "pixels" else "state"
        self.demo_key = demo_key
        demo_list = _as_demo_list(demos, demo_key)
        self.frame_shape = tuple(demo_list[0].shape[1:])
        if encoder is None:
            if len(self.frame_shape) >= 3:
                from orca_torch.encoders import ResNetEncoder

                encoder = ResNetEncoder()
            else:
                encoder = nn.Identity()
        if not isinstance(encoder, nn.Module):
            raise TypeError(f"encoder must be an nn.Module, got {type(encoder).__name__}.")
        self.encoder = encoder
        self.register_buffer("demo_features", torch.empty(0))
        self.register_buffer("demo_lengths", torch.empty(0, dtype=torch.long))
        self.register_buffer("log_scale", torch.zeros((), dtype=torch.float64))
        self.register_buffer("scale_fixed", torch.zeros((), dtype=torch.bool))
        self.set_demos(demo_list)

    # -------------------------------------------------------------------------- demos
    @torch.no_grad()
    def set_demos(self, demos: Tensor | Sequence[Tensor]) -> None:
        """Encodes ``demos`` and stores them (padded) with their lengths; e.g. after
        fine-tuning the encoder, call it again with the raw demos."""
        demo_list = _as_demo_list(demos, self.demo_key)
        feats = [self._encode(d) for d in demo_list]
        F = feats[0].shape[-1]
        if any(f.shape[-1] != F for f in feats):
            raise ValueError("the encoder gave demos different feature dims.")
        N = max(f.shape[0] for f in feats)
        padded = feats[0].new_zeros(len(feats), N, F)  # (D, N, F)
        for i, f in enumerate(feats):
            padded[i, : f.shape[0]] = f
        device = self.log_scale.device
        self.demo_features = padded.to(device)
        self.demo_lengths = torch.tensor(
            [f.shape[0] for f in feats], dtype=torch.long, device=device
        )
        self.frame_shape = tuple(demo_list[0].shape[1:])

    @property
    def num_demos(self) -> int:
        return self.demo_features.shape[0]

    @property
    def feature_dim(self) -> int:
        return self.demo_features.shape[-1]

    def _encode(self, frames: Tensor) -> Tensor:
        """``(M, *frame_shape) -> (M, F)`` floating features."""
        M = frames.shape[0]
        feats = self.encoder(frames)
        if not isinstance(feats, Tensor):
            raise TypeError(f"the encoder must return a tensor, got {type(feats).__name__}.")
        feats = feats.reshape(M, -1) if feats.dim() != 2 else feats
        if not feats.dtype.is_floating_point:
            feats = feats.float()
        return feats

    def reset_scale(self) -> None:
        """Forgets the first-batch scale; the next call fixes it again."""
        self.log_scale.zero_()
        self.scale_fixed.fill_(False)

    # -------------------------------------------------------------------------- core
    def _check_frames(self, frames: Tensor, lead: int, where: str) -> None:
        if frames.dim() - lead != len(self.frame_shape):
            raise ValueError(
                f"{where} frames have shape {tuple(frames.shape[lead:])} per step but the demos "
                f"{self.frame_shape} ({describe(frames)}): learner and demo frames must be "
                f"alike (features vs frames) so that one encoder embeds both."
            )

    def compute(
        self, features: Tensor, lengths: Tensor | None = None, *, return_info: bool = False
    ) -> Tensor | tuple[Tensor, dict[str, Tensor]]:
        """Rewards ``(B, T)`` from learner features ``(B, T, F)`` (padding after ``lengths``).

        Padded steps get reward 0. With ``return_info`` also a dict: ``cost``
        ``(B, D, T, N)``, ``assignment`` ``(B, D, T, N)`` (ORCA's coverage, the OT plan,
        the DTW path...), ``demo_index`` (``(B,)`` for trajectory pooling, ``(B, T)`` per
        step), ``demo_rewards`` ``(B, D, T)`` before pooling and scaling (log rewards for
        ORCA), and ``lengths``.
        """
        if features.shape[-1] != self.feature_dim:
            raise ValueError(
                f"learner features have {features.shape[-1]} dims but the demo features "
                f"{self.feature_dim} (learner {describe(features)}, demos "
                f"{describe(self.demo_features)}): encode both with the same encoder."
            )
        B, T = features.shape[:2]
        device = self.demo_features.device
        features = features.to(device)
        if lengths is not None:
            lengths = lengths.to(device)
            if bool((lengths == T).all()):
                lengths = None  # no padding: skip the ragged code paths of the core
        full = torch.full((B,), T, dtype=torch.long, device=device)
        valid = torch.arange(T, device=device) < (full if lengths is None else lengths)[:, None]
        N = self.demo_features.shape[1]
        demo_lengths = None if bool((self.demo_lengths == N).all()) else self.demo_lengths
        cost = cost_matrix(
            features,
            self.demo_features,
            metric=self.metric,
            context=self.context,
            causal=self.causal_context,
            x_lengths=lengths,
            y_lengths=demo_lengths,
        )  # (B, D, T, N)
        out = self._fn(
            cost,
            demo_lengths=None if demo_lengths is None else demo_lengths[None],
            learner_lengths=None if lengths is None else lengths[:, None],
            return_assignment=return_info,
        )
        r, assignment = out if return_info else (out, None)  # (B, D, T)
        log = self._log_method
        per_demo = r
        if self.scale == "bounded":
            r = r / self.demo_lengths.to(r.dtype)[None, :, None]
        if lengths is not None:
            r = r.masked_fill(~valid[:, None], -math.inf if log else 0.0)
        if r.shape[1] == 1:
            pooled = r[:, 0]
            index = torch.zeros(
                r.shape[0:1] if self.pool == "trajectory" else (B, T),
                dtype=torch.long,
                device=device,
            )
        else:
            pooled, index = pool_demos(
                r, mode=self.pool, learner_mask=None if lengths is None else valid, log=log
            )  # (B, T)
        rewards = self._apply_scale(pooled, valid, log)
        if not return_info:
            return rewards
        info = {
            "cost": cost,
            "assignment": assignment,
            "demo_index": index,
            "demo_rewards": per_demo,
            "lengths": full if lengths is None else lengths,
        }
        return rewards, info

    def _apply_scale(self, pooled: Tensor, valid: Tensor, log: bool) -> Tensor:
        dtype = pooled.dtype
        if self.scale != "first_batch":
            # float64 exp: float32 exp is slow below -87 where ORCA's log rewards often are
            out = pooled.double().exp().to(dtype) if log else pooled
            return out.masked_fill(~valid, 0.0)
        if not bool(self.scale_fixed):
            with torch.no_grad():
                if log:
                    per_traj = torch.logsumexp(pooled.double(), dim=-1)  # log |sum_t r_t|
                    log_mean = torch.logsumexp(per_traj, 0) - math.log(per_traj.numel())
                else:
                    log_mean = pooled.double().masked_fill(~valid, 0).sum(-1).abs().mean().log()
                if bool(torch.isfinite(log_mean)):
                    self.log_scale.fill_(math.log(self.target_return) - float(log_mean))
                    self.scale_fixed.fill_(True)
                else:
                    warnings.warn(
                        "scale='first_batch': the first batch's summed rewards are 0 (or not "
                        "finite), so no scale can be fixed from it; rewards are left unscaled "
                        "and the next batch is tried.",
                        RuntimeWarning,
                        stacklevel=3,
                    )
        log_scale = self.log_scale.to(pooled.device)
        cap = self.reward_cap
        if log:
            logs = pooled.double() + log_scale
            over = logs > math.log(cap)
            out = logs.clamp(max=math.log(cap)).exp()
        else:
            out = pooled.double() * log_scale.exp()
            over = out.abs() > cap
            out = out.clamp(-cap, cap)
        if bool((over & valid).any()):
            if log:
                top = f"10^{float((logs.masked_fill(~valid, -math.inf)).max()) / math.log(10):.4g}"
            else:
                top = f"{float((pooled.double() * log_scale.exp()).abs().max()):.4g}"
            warnings.warn(
                f"scaled rewards exceed reward_cap={cap:g} (up to {top}) and were clipped: "
                f"the trajectories are much better than those of the first batch that "
                f"fixed the scale. Call reset_scale() to refit it, or use scale='bounded'.",
                RuntimeWarning,
                stacklevel=3,
            )
        return out.to(dtype).masked_fill(~valid, 0.0)

    # -------------------------------------------------------------------------- forward
    def forward(
        self,
        x: Tensor | TensorDictBase,
        *,
        mask: Tensor | None = None,
        lengths: Tensor | None = None,
        return_info: bool = False,
    ):
        """Rewards for trajectories of frames or features.

        Args:
            x: a tensor ``(B, T, ...)`` (or ``(T, ...)``) of frames/features shaped like the
                demo frames, or a TensorDict (see the class docstring): its frames are read
                at ``in_key`` and the rewards written at ``out_key`` with a trailing dim 1.
            mask: for a tensor, ``(B, T)`` bool, True at valid steps (a prefix of each row).
            lengths: for a tensor, ``(B,)`` valid steps per row (instead of ``mask``).
            return_info: also return the dict of :meth:`compute` (for a TensorDict, its
                ``"index"`` entry maps each trajectory's steps to the flattened batch).

        Returns:
            Rewards ``(B, T)`` (0 on padding), or the TensorDict (the same object, updated
            in place); with ``return_info`` a tuple ``(result, info)``.
        """
        if isinstance(x, TensorDictBase):
            return self._forward_td(x, return_info)
        if not isinstance(x, Tensor):
            raise TypeError(f"x must be a tensor or a TensorDict, got {type(x).__name__}.")
        nf = len(self.frame_shape)
        if x.dim() == nf + 1:
            m = None if mask is None else mask[None]
            lg = None if lengths is None else torch.as_tensor(lengths).reshape(1)
            out = self.forward(x[None], mask=m, lengths=lg, return_info=return_info)
            return (out[0][0], out[1]) if return_info else out[0]
        if x.dim() != nf + 2:
            raise ValueError(
                f"x must have shape (B, T, *{self.frame_shape}) like the demo frames, got "
                f"{describe(x)}."
            )
        self._check_frames(x, 2, "learner")
        B, T = x.shape[:2]
        if mask is not None and lengths is not None:
            raise ValueError("give mask or lengths, not both.")
        if mask is not None:
            mask = _check_mask(mask, (B, T)).to(x.device)
            lengths = mask.sum(-1)
            if not bool((mask == (torch.arange(T, device=x.device) < lengths[:, None])).all()):
                raise ValueError(
                    "mask must mark a prefix of each row (padding at the end); for other "
                    "layouts pass a TensorDict with trajectory ids."
                )
        if lengths is not None:
            lengths = torch.as_tensor(lengths, device=x.device).long().reshape(B)
            if bool((lengths < 1).any()):
                raise _no_valid_step_error()
            if bool((lengths > T).any()):
                raise ValueError(f"lengths must be <= T={T}, got {lengths.tolist()}.")
            valid = torch.arange(T, device=x.device) < lengths[:, None]
            enc = self._encode(x[valid])
            feats = enc.new_zeros(B, T, enc.shape[-1])
            feats[valid.to(enc.device)] = enc
        else:
            feats = self._encode(x.reshape(B * T, *x.shape[2:])).reshape(B, T, -1)
        out = self.compute(feats, lengths, return_info=return_info)
        if return_info:
            return out[0].to(x.device), out[1]
        return out.to(x.device)

    def _forward_td(self, td: TensorDictBase, return_info: bool, segments=None):
        if self.in_key not in td.keys(include_nested=True):
            raise _key_error(td, [self.in_key], "learner frames at in_key")
        frames = td.get(self.in_key)
        bd = td.batch_dims
        self._check_frames(frames, bd, f"the TensorDict's {self.in_key!r}")
        if segments is None:
            segments = segment_trajectories(
                td, mask_key=self.mask_key, traj_key=self.traj_key, done_key=self.done_key
            )
        index, lengths, _ = segments
        flat = frames.reshape(-1, *frames.shape[bd:])
        index = index.to(flat.device)
        valid = index >= 0  # (S, T)
        enc = self._encode(flat[index[valid]])
        feats = enc.new_zeros(*index.shape, enc.shape[-1])
        feats[valid.to(enc.device)] = enc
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
        keys = td.keys(include_nested=True)
        old = td.get(self.out_key) if self.out_key in keys else None
        if old is not None and self.env_reward_key is not None and self.env_reward_key not in keys:
            td.set(self.env_reward_key, old)
        M = td.numel()
        dtype = old.dtype if old is not None and old.dtype.is_floating_point else torch.float32
        device = td.device if td.device is not None else rewards.device
        flat = torch.zeros(M, dtype=dtype, device=device)
        valid = index >= 0
        flat[index[valid].to(device)] = rewards[valid].to(device=device, dtype=dtype)
        tail = tuple(old.shape[td.batch_dims :]) if old is not None else (1,)
        if math.prod(tail) != 1:
            tail = (1,)
        td.set(self.out_key, flat.reshape(*td.batch_size, *tail))

    def extra_repr(self) -> str:
        cfg = ", ".join(f"{k}={v!r}" for k, v in self.method_config.items())
        return (
            f"method={self.method!r}{', ' + cfg if cfg else ''}, demos={self.num_demos} "
            f"(lengths {self.demo_lengths.tolist()}), features={self.feature_dim}, "
            f"metric={self.metric!r}, context={self.context}, pool={self.pool!r}, "
            f"scale={self.scale!r}"
        )


# ------------------------------------------------------------------------------ shortcuts
class ORCAReward(SequenceReward):
    """ORCA rewards (ordered coverage): :class:`SequenceReward` with ``method="orca"``.

    Args:
        demos: as in :class:`SequenceReward`.
        tau: temperature of ``P = exp(-C / tau)``.
        smooth: 0 for the exact recursion, ``gamma > 0`` for the differentiable soft max.
        **kwargs: the other arguments of :class:`SequenceReward`.

    Example:
        >>> m = ORCAReward(torch.eye(3), tau=0.1, scale="bounded")
        >>> m(torch.eye(3)[None]).shape
        torch.Size([1, 3])
    """

    def __init__(self, demos, *, tau: float = 1.0, smooth: float = 0.0, **kwargs: Any) -> None:
        super().__init__("orca", demos, tau=tau, smooth=smooth, **kwargs)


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
