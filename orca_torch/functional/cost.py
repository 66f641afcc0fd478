"""Cost matrices between learner frames and demo frames.

``cost_matrix(x, y)`` compares every learner frame ``x[b, t]`` with every demo frame
``y[d, j]`` and returns ``(B, D, T, N)``. It is computed in chunks of learner frames so that
the temporaries stay bounded for large feature dims (e.g. 100352-dim ResNet50 layer-4
features) and large batches, and it is differentiable with respect to both inputs.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import Tensor

from orca_torch.functional import _checks

__all__ = ["cost_matrix", "METRICS"]

METRICS = ("cosine", "euclidean", "sqeuclidean")

# Temporaries of one chunk hold at most about this many elements (x 4 bytes in float32).
_CHUNK_ELEMENTS = 1 << 24
# Below this feature dim, Euclidean distances are computed from differences (exact);
# above it, from the matmul expansion |x|^2 + |y|^2 - 2 x.y after centring on the demo mean.
_DIRECT_MAX_FEATURES = 64


def _check_features(x: object, name: str, allowed_dims: tuple[int, int]) -> Tensor:
    x = _checks.check_float(_checks.check_tensor(x, name), name)
    if x.dim() not in allowed_dims:
        lead = "B, T" if name == "x" else "D, N"
        raise ValueError(
            f"{name} must have shape ({lead}, F) or ({lead.split(', ')[1]}, F), got "
            f"{_checks.describe(x)}."
        )
    if x.shape[-2] == 0:
        raise ValueError(f"{name} has no frames ({_checks.describe(x)}).")
    if x.shape[-1] == 0:
        raise ValueError(f"{name} has 0 features ({_checks.describe(x)}).")
    return x


def _pair_distance(xc: Tensor, y: Tensor, metric: str, y_mean: Tensor | None) -> Tensor:
    """``(R, F) x (D, N, F) -> (R, D, N)`` base distances of R learner frames."""
    if metric == "cosine":
        # F.normalize maps a zero vector to 0, so its cosine similarity with anything is 0
        # and its cosine distance is 1 (never NaN).
        xn = F.normalize(xc, dim=-1, eps=1e-12)
        return 1.0 - torch.einsum("rf,dnf->rdn", xn, y)
    R, Fd = xc.shape
    D, N, _ = y.shape
    if Fd <= _DIRECT_MAX_FEATURES:
        d = torch.cdist(
            xc[None], y.reshape(1, D * N, Fd), compute_mode="donot_use_mm_for_euclid_dist"
        ).reshape(R, D, N)
        return d.square() if metric == "sqeuclidean" else d
    xm = xc - y_mean
    ym = y - y_mean
    sq = (
        xm.square().sum(-1)[:, None, None]
        + ym.square().sum(-1)[None]
        - 2.0 * torch.einsum("rf,dnf->rdn", xm, ym)
    ).clamp(min=0.0)
    if metric == "sqeuclidean":
        return sq
    # sqrt has an infinite slope at 0: keep the gradient finite at identical frames
    return torch.where(sq > 0, sq.clamp(min=1e-30).sqrt(), torch.zeros_like(sq))


def _context_average(
    d: Tensor, K: int, causal: bool, x_len: Tensor | None, y_len: Tensor | None
) -> Tensor:
    """``(B, T, D, N)``: ``C[t, j] = mean_k d[clip(t +- k), clip(j +- k)]``."""
    if K == 1:
        return d
    B, T, D, N = d.shape
    t_idx = torch.arange(T, device=d.device)
    j_idx = torch.arange(N, device=d.device)
    if x_len is None:
        x_len = torch.full((B,), T, device=d.device)
    if y_len is None:
        y_len = torch.full((D,), N, device=d.device)
    t_last, j_last = (x_len - 1)[:, None], (y_len - 1)[:, None]
    out = torch.zeros_like(d)
    for k in range(K):
        if causal:
            rows = (t_idx - k).clamp(min=0).expand(B, T)
            cols = (j_idx - k).clamp(min=0).expand(D, N)
        else:
            rows = torch.minimum(t_idx + k, t_last)  # (B, T): each rollout's own last frame
            cols = torch.minimum(j_idx + k, j_last)  # (D, N): each demo's own last frame
        g = torch.gather(d, 1, rows[:, :, None, None].expand(B, T, D, N))
        out = out + torch.gather(g, 3, cols[None, None, :, :].expand(B, T, D, N))
    return out / K


def cost_matrix(
    x: Tensor,
    y: Tensor,
    *,
    metric: str = "cosine",
    context: int = 1,
    causal: bool = False,
    x_lengths: Tensor | None = None,
    y_lengths: Tensor | None = None,
    chunk_frames: int | None = None,
) -> Tensor:
    """Cost between every learner frame and every demo frame.

    ``d`` is the cosine distance ``1 - cos(x, y)`` (a zero vector has cosine similarity 0
    with everything, hence distance 1), the Euclidean distance or its square. With
    ``context = K`` (TemporalOT's smoothing) the cost is a window average::

        C[t, j] = 1/K sum_{k<K} d(x[min(t+k, T-1)], y[min(j+k, N-1)])      (forward)
        C[t, j] = 1/K sum_{k<K} d(x[max(t-k, 0)],   y[max(j-k, 0)])        (causal=True)

    where ``T - 1`` and ``N - 1`` are each trajectory's and each demo's own last frame when
    lengths are given. The forward window is the reference's; the causal one makes ``C[t]``
    depend on learner frames ``<= t`` only, as a streaming reward needs.

    Args:
        x: learner features ``(B, T, F)`` or ``(T, F)``.
        y: demo features ``(D, N, F)`` or ``(N, F)``; ragged demos padded at the end.
        metric: ``"cosine"`` (default), ``"euclidean"`` or ``"sqeuclidean"``.
        context: window length K >= 1 (1 = no smoothing; the reference uses 3).
        causal: average over past frames instead of future ones.
        x_lengths: ``(B,)`` valid learner frames per rollout, or None.
        y_lengths: ``(D,)`` valid demo frames per demo, or None.
        chunk_frames: learner frames per chunk (default: chosen so that a chunk's
            temporaries hold about 16M elements).

    Returns:
        ``(B, D, T, N)``, without the B or D dim where ``x`` or ``y`` had none; float64 if
        either input is float64, else float32. Padded entries (beyond ``x_lengths`` or
        ``y_lengths``) are NaN, so that a padded cost used without its lengths fails loudly
        in the reward functions instead of giving wrong numbers.

    Example:
        >>> import torch
        >>> from orca_torch.functional import cost_matrix
        >>> x, y = torch.randn(2, 5, 3), torch.randn(4, 3)
        >>> cost_matrix(x, y, metric="euclidean").shape
        torch.Size([2, 5, 4])
    """
    x = _check_features(x, "x", (2, 3))
    y = _check_features(y, "y", (2, 3))
    _checks.check_choice(metric, "metric", METRICS)
    K = _checks.check_int(context, "context", minimum=1)
    _checks.check_same_device(("x", x), ("y", y))
    if x.shape[-1] != y.shape[-1]:
        raise ValueError(
            f"x and y must have the same feature dim F, got x {_checks.describe(x)} and y "
            f"{_checks.describe(y)}: encode learner and demo frames with the same encoder."
        )
    x_batched, y_batched = x.dim() == 3, y.dim() == 3
    xb = x if x_batched else x[None]
    yb = y if y_batched else y[None]
    if not x_batched and x_lengths is not None:
        x_lengths = torch.as_tensor(x_lengths, device=x.device).reshape(1)
    if not y_batched and y_lengths is not None:
        y_lengths = torch.as_tensor(y_lengths, device=y.device).reshape(1)
    B, T, Fd = xb.shape
    D, N, _ = yb.shape
    x_len = _checks.check_lengths(
        x_lengths, "x_lengths", batch_shape=torch.Size([B]), max_len=T, device=x.device,
        dim_name="T",
    )
    y_len = _checks.check_lengths(
        y_lengths, "y_lengths", batch_shape=torch.Size([D]), max_len=N, device=y.device
    )
    dtype = torch.float64 if torch.float64 in (x.dtype, y.dtype) else torch.float32
    xb, yb = xb.to(dtype), yb.to(dtype)
    if y_len is not None:  # padding must not leak into the demo mean or the features
        valid_y = torch.arange(N, device=y.device)[None, :] < y_len[:, None]
        yb = yb.masked_fill(~valid_y[..., None], 0.0)
    else:
        valid_y = None
    if x_len is not None:
        valid_x = torch.arange(T, device=x.device)[None, :] < x_len[:, None]
        xb = xb.masked_fill(~valid_x[..., None], 0.0)
    else:
        valid_x = None

    y_mean = None
    if metric == "cosine":
        y_prepared = F.normalize(yb, dim=-1, eps=1e-12)
    else:
        y_prepared = yb
        if Fd > _DIRECT_MAX_FEATURES:
            count = y_len.sum() if y_len is not None else torch.tensor(D * N, device=y.device)
            y_mean = yb.sum(dim=(0, 1)) / count.clamp(min=1)
    if chunk_frames is None:
        chunk_frames = max(1, _CHUNK_ELEMENTS // max(Fd, D * N))
    else:
        chunk_frames = _checks.check_int(chunk_frames, "chunk_frames", minimum=1)
    flat = xb.reshape(B * T, Fd)
    parts = [
        _pair_distance(flat[r0 : r0 + chunk_frames], y_prepared, metric, y_mean)
        for r0 in range(0, B * T, chunk_frames)
    ]
    d = torch.cat(parts, dim=0) if len(parts) > 1 else parts[0]  # (B*T, D, N)
    d = _context_average(d.reshape(B, T, D, N), K, causal, x_len, y_len)
    cost = d.permute(0, 2, 1, 3).contiguous()  # (B, D, T, N)
    if valid_x is not None or valid_y is not None:
        valid = torch.ones((B, D, T, N), dtype=torch.bool, device=cost.device)
        if valid_x is not None:
            valid &= valid_x[:, None, :, None]
        if valid_y is not None:
            valid &= valid_y[None, :, None, :]
        cost = cost.masked_fill(~valid, math.nan)
    if not y_batched:
        cost = cost[:, 0]
    if not x_batched:
        cost = cost[0]
    return cost
