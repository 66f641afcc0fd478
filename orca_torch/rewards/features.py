"""Features of the reward modules: the per-frame encoder, then the optional
``trajectory_features`` of whole trajectories (reset frame first), for demos and learners.
"""

from __future__ import annotations

import inspect
from collections.abc import Callable
from typing import Any

import torch
from torch import Tensor, nn

from orca_torch.functional.utils import describe, pad_sequences

TrajectoryFn = Callable[..., Tensor]


def resolve_encoder(encoder: nn.Module | None, frame_shape: tuple[int, ...]) -> nn.Module:
    """The module's encoder: ``encoder``, or by default the identity for features and
    :class:`~orca_torch.encoders.ResNetEncoder` for frames (``frame_shape`` of 3 dims or
    more); a TorchScript module is wrapped in :class:`~orca_torch.encoders.ScriptedEncoder`."""
    if encoder is None:
        if len(frame_shape) >= 3:
            from orca_torch.encoders import ResNetEncoder

            encoder = ResNetEncoder()
        else:
            encoder = nn.Identity()
    if not isinstance(encoder, nn.Module):
        raise TypeError(f"encoder must be an nn.Module, got {type(encoder).__name__}.")
    if isinstance(encoder, torch.jit.ScriptModule):  # frames as float (M, 3, H, W) [0, 1]
        from orca_torch.encoders import ScriptedEncoder

        encoder = ScriptedEncoder(encoder)
    return encoder


def accepts_lengths(fn: Any) -> bool:
    """Whether ``trajectory_features`` takes ``lengths=`` (by its signature: a user's
    callable, not a registered method)."""
    target = fn.forward if isinstance(fn, nn.Module) else fn
    try:
        params = inspect.signature(target).parameters
    except (TypeError, ValueError):
        return False
    return "lengths" in params or any(
        p.kind is inspect.Parameter.VAR_KEYWORD for p in params.values()
    )


def encode_frames(encoder: nn.Module, frames: Tensor) -> Tensor:
    """``encoder`` on frames ``(M, ...)``: floating features ``(M, F)``."""
    M = frames.shape[0]
    feats = encoder(frames)
    if not isinstance(feats, Tensor):
        raise TypeError(f"the encoder must return a tensor, got {type(feats).__name__}.")
    feats = feats.reshape(M, -1) if feats.dim() != 2 else feats
    if not feats.dtype.is_floating_point:
        feats = feats.float()
    return feats


def trajectory_features_of(fn: TrajectoryFn, takes_lengths: bool, feats: Tensor,
                           lengths: Tensor) -> Tensor:
    """``fn`` (``trajectory_features``) on ``(S, T+1, F0)`` with ``lengths`` ``(S,)``,
    checked to give ``(S, T+1, F)`` floating features."""
    out = fn(feats, lengths=lengths) if takes_lengths else fn(feats)
    if not isinstance(out, Tensor) or out.dim() != 3 or tuple(out.shape[:2]) != tuple(
        feats.shape[:2]
    ):
        got = describe(out) if isinstance(out, Tensor) else type(out).__name__
        raise ValueError(
            f"trajectory_features must map (S, T+1, F0) = {tuple(feats.shape)} to "
            f"(S, T+1, F), got {got}."
        )
    return out if out.dtype.is_floating_point else out.float()


def demo_features(demos: list[Tensor], encode: Callable[[Tensor], Tensor],
                  fn: TrajectoryFn | None, takes_lengths: bool,
                  ) -> tuple[list[Tensor], Tensor, Tensor]:
    """Each demo's features ``(N_d, F)`` (``encode``, the module's per-frame encoder, then
    ``fn`` on the whole demo, whose frame 0 is its reset frame), and them padded
    ``(D, N, F)`` with their lengths ``(D,)``."""
    feats = []
    for d in demos:
        f = encode(d)  # (N, F0)
        if fn is not None:
            lengths = torch.tensor([f.shape[0]], device=f.device)
            f = trajectory_features_of(fn, takes_lengths, f[None], lengths)[0]
        feats.append(f)
    F = feats[0].shape[-1]
    if any(f.shape[-1] != F for f in feats):
        raise ValueError("the encoder gave demos different feature dims.")
    padded, lengths = pad_sequences(feats)  # (D, N, F), (D,)
    return feats, padded, lengths


def learner_features(frames: Tensor, lengths: Tensor, initial: Tensor | None,
                     encode: Callable[[Tensor], Tensor], fn: TrajectoryFn | None,
                     takes_lengths: bool, initial_key: Any) -> Tensor:
    """Learner features ``(B, T, F)`` from frames ``(B, T, ...)`` padded after ``lengths``
    ``(B,)``: ``encode`` (the module's per-frame encoder) on the valid frames (0 on
    padding), then ``fn`` on each row's reset
    frame ``initial`` ``(B, ...)`` followed by its frames, frame 0 dropped (``initial`` is
    needed with ``fn``, read at ``initial_key`` from a TensorDict, and ignored without)."""
    B, T = frames.shape[:2]
    if fn is not None:
        if initial is None:
            raise ValueError(
                "this module has trajectory_features, which need each trajectory's reset "
                "frame: pass initial=... (B, ...) with a tensor input, or a TensorDict "
                f"holding the reset frame at initial_key={initial_key!r}."
            )
        if tuple(initial.shape) != (B, *frames.shape[2:]):
            raise ValueError(
                f"initial must hold one reset frame per trajectory, shape "
                f"{(B, *frames.shape[2:])}, got {describe(initial)}."
            )
        frames = torch.cat([initial[:, None].to(frames.device, frames.dtype), frames], 1)
        lengths = lengths + 1
    Tf = frames.shape[1]
    valid = torch.arange(Tf, device=frames.device) < lengths.to(frames.device)[:, None]
    if bool(valid.all()):
        flat = encode(frames.reshape(B * Tf, *frames.shape[2:]))  # (B * Tf, F)
        enc = flat.reshape(B, Tf, flat.shape[-1])
    else:
        flat = encode(frames[valid])
        enc = flat.new_zeros(B, Tf, flat.shape[-1])
        enc[valid.to(flat.device)] = flat
    if fn is None:
        return enc
    return trajectory_features_of(fn, takes_lengths, enc, lengths.to(enc.device))[:, 1:]
