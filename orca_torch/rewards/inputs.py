"""Inputs of the reward modules: demos as tensors, trajectories from TensorDict batches.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import torch
from tensordict import NestedKey, TensorDictBase
from torch import Tensor

from orca_torch.functional.utils import describe


# ------------------------------------------------------------------------------ helpers
def demo_tensors(demos: Any, demo_key: NestedKey, what: str = "(N, ...)") -> list[Tensor]:
    """The demos as a list of tensors: one tensor, a non-empty list of them, or Demo
    TensorDicts read at ``demo_key`` (for the reward modules, learned ones included).

    Raises:
        TypeError: not a tensor, TensorDict or non-empty list of them.
        KeyError: a TensorDict without ``demo_key``.
    """
    if isinstance(demos, (Tensor, TensorDictBase)):
        demos = [demos]
    if not isinstance(demos, Sequence) or isinstance(demos, str) or len(demos) == 0:
        raise TypeError(
            f"demos must be a tensor {what} or a non-empty list of them (or Demo "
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
        out.append(d)
    return out


def as_demo_list(demos: Any, demo_key: NestedKey) -> list[Tensor]:
    out = demo_tensors(demos, demo_key)
    for i, d in enumerate(out):
        if d.dim() < 2:
            raise ValueError(
                f"demo {i} must have shape (N, F) (features) or (N, H, W, C) / (N, C, H, W) "
                f"(frames), got {describe(d)}."
            )
        if d.shape[0] == 0:
            raise ValueError(f"demo {i} is empty: it has no frames ({describe(d)}).")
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


def padded_lengths(mask: Tensor | None, lengths: Any, B: int, T: int,
                   device: torch.device | str) -> Tensor:
    """``(B,)`` long valid steps per row of a padded ``(B, T)`` batch, from a prefix ``mask``
    or from ``lengths`` (at most one of them; neither: every row is full), checked."""
    if mask is not None and lengths is not None:
        raise ValueError("give mask or lengths, not both.")
    if mask is not None:
        mask = _check_mask(mask, (B, T)).to(device)
        lengths = mask.sum(-1)
        if not bool((mask == (torch.arange(T, device=device) < lengths[:, None])).all()):
            raise ValueError(
                "mask must mark a prefix of each row (padding at the end); for other "
                "layouts pass a TensorDict with trajectory ids."
            )
    if lengths is None:
        return torch.full((B,), T, dtype=torch.long, device=device)
    lengths = torch.as_tensor(lengths, device=device)
    if lengths.is_floating_point() or lengths.dtype == torch.bool:
        raise TypeError(f"lengths must be integers, got {describe(lengths)}.")
    if lengths.numel() != B:
        raise ValueError(
            f"lengths must have one entry per trajectory ({B}), got {describe(lengths)}."
        )
    lengths = lengths.long().reshape(B)
    if bool((lengths < 1).any()):
        raise _no_valid_step_error()
    if bool((lengths > T).any()):
        raise ValueError(f"lengths must be <= T={T}, got {lengths.tolist()}.")
    return lengths


def step_lengths(lengths: Tensor | None, B: int, T: int,
                 device: torch.device) -> tuple[Tensor | None, Tensor, Tensor]:
    """The valid steps of ``B`` rows of ``T``: ``(lengths, valid, row_lengths)``, where
    ``lengths`` is on ``device`` and None when no row is padded (so that the core skips its
    ragged code paths), ``valid`` ``(B, T)`` is True at valid steps, and ``row_lengths``
    ``(B,)`` is every row's length."""
    if lengths is not None:
        lengths = lengths.to(device)
        if bool((lengths == T).all()):
            lengths = None
    full = torch.full((B,), T, dtype=torch.long, device=device)
    valid = torch.arange(T, device=device) < (full if lengths is None else lengths)[:, None]
    return lengths, valid, full if lengths is None else lengths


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


# ------------------------------------------------------------------ TensorDict batches
def check_frames(frames: Tensor, lead: int, frame_shape: tuple[int, ...], where: str) -> None:
    """Raises unless ``frames`` has ``lead`` batch dims and then frames shaped like the
    demos' (``frame_shape``)."""
    if frames.dim() - lead != len(frame_shape):
        raise ValueError(
            f"{where} frames have shape {tuple(frames.shape[lead:])} per step but the demos "
            f"{frame_shape} ({describe(frames)}): learner and demo frames must be "
            f"alike (features vs frames) so that one encoder embeds both."
        )


def check_learner_frames(x: Tensor, frame_shape: tuple[int, ...]) -> None:
    """Raises unless ``x`` is a batch ``(B, T, *frame_shape)`` of learner frames with
    ``T >= 1`` steps."""
    if x.dim() != len(frame_shape) + 2:
        raise ValueError(
            f"x must have shape (B, T, *{frame_shape}) like the demo frames, got "
            f"{describe(x)}."
        )
    check_frames(x, 2, frame_shape, "learner")
    if x.shape[1] == 0:
        raise ValueError(
            f"x has T = 0 steps per trajectory ({describe(x)}): every trajectory needs at "
            f"least one step (an empty batch is B = 0, which gives empty rewards)."
        )


def gather_trajectories(
    td: TensorDictBase,
    keys: Any,
    frame_shape: tuple[int, ...],
    with_initial: bool,
    segments: tuple[Tensor, Tensor, Tensor] | None = None,
) -> tuple[Tensor, Tensor, Tensor, Tensor | None]:
    """The trajectories of a TensorDict batch, padded: ``(steps, lengths, index, initial)``.

    Args:
        td: a batch ``[B, T]`` or ``[M]`` (see :func:`segment_trajectories`).
        keys: a reward module's ``tensor_keys`` (``in_key``, ``initial_key``, ``mask_key``,
            ``traj_key``, ``done_key``).
        frame_shape: the shape of one demo frame (the frames at ``in_key`` must match it).
        with_initial: also gather each trajectory's reset frame, read at ``initial_key`` at
            its first step.
        segments: the output of :func:`segment_trajectories` when already computed.

    Returns:
        ``steps`` ``(S, T, *frame_shape)`` (padding repeats a frame), ``lengths`` ``(S,)``,
        ``index`` ``(S, T)`` into the flattened batch (-1 on padding) and ``initial``
        ``(S, *frame_shape)`` or None.
    """
    present = td.keys(include_nested=True)
    if keys.in_key not in present:
        raise _key_error(td, [keys.in_key], "learner frames at in_key")
    frames = td.get(keys.in_key)
    bd = td.batch_dims
    check_frames(frames, bd, frame_shape, f"the TensorDict's {keys.in_key!r}")
    if segments is None:
        segments = segment_trajectories(
            td, mask_key=keys.mask_key, traj_key=keys.traj_key, done_key=keys.done_key
        )
    index, lengths, _ = segments
    flat = frames.reshape(-1, *frames.shape[bd:])
    index = index.to(flat.device)
    steps = flat[index.clamp(min=0)]  # (S, T, ...), padding repeats frame 0
    initial = None
    if with_initial:
        if keys.initial_key is None or keys.initial_key not in present:
            raise _key_error(
                td,
                [keys.initial_key],
                "reset frames (the frame each step starts from) that trajectory_features "
                "needs, at initial_key",
            )
        start = td.get(keys.initial_key)
        start = start.reshape(-1, *start.shape[bd:])
        initial = start[index[:, 0].to(start.device)]
    return steps, lengths, index, initial


def write_trajectory_rewards(td: TensorDictBase, rewards: Tensor, index: Tensor,
                             out_key: NestedKey, env_reward_key: NestedKey | None) -> None:
    """Writes per-trajectory rewards ``(S, T)`` at the flat positions ``index`` of ``td``
    (0 elsewhere) at ``out_key``, first keeping the environment's reward found there at
    ``env_reward_key`` (once; None: not kept)."""
    present = td.keys(include_nested=True)
    old = td.get(out_key) if out_key in present else None
    if old is not None and env_reward_key is not None and env_reward_key not in present:
        td.set(env_reward_key, old)
    M = td.numel()
    dtype = old.dtype if old is not None and old.dtype.is_floating_point else torch.float32
    device = td.device if td.device is not None else rewards.device
    flat = torch.zeros(M, dtype=dtype, device=device)
    valid = index >= 0
    flat[index[valid].to(device)] = rewards[valid].to(device=device, dtype=dtype)
    tail = tuple(old.shape[td.batch_dims :]) if old is not None else (1,)
    if math.prod(tail) != 1:
        tail = (1,)
    td.set(out_key, flat.reshape(*td.batch_size, *tail))
