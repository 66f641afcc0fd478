"""Cost matrices between learner frames and demo frames.

``cost_matrix(x, y)`` compares every learner frame ``x[b, t]`` with every demo frame
``y[d, j]`` and returns ``(B, D, T, N)``. It is computed in chunks of rollouts, and within
them of learner frames, so that the temporaries stay bounded for large feature dims (e.g.
100352-dim ResNet50 layer-4 features) and large batches; when the result itself cannot fit
in the memory left on the device it fails at once with a ``MemoryError`` that says how much
it needs and how to chunk. It is differentiable with respect to both inputs.

Exact at every feature width and every spread of scales: every metric is computed from
the differences ``x_f - y_f`` (by the C kernel of ``_csrc/dist_kernel.c`` on CPU, else by
``torch.cdist``'s direct mode in float64), never from the expansion
``|x|^2 + |y|^2 - 2 x.y``, which cancels the digits of near matches (it lost 6-23% of them
in float32 for F > 64, and all of them once one frame was far larger than the rest). Each
entry is within float32 rounding of a float64 reference: ``|got - ref| <= 16 eps |ref|``
(``eps = 2**-23``), which ``tests/test_cost_exactness.py`` checks for every metric, F up to
2048, float32 and float64, with and without the context window, and spreads of 1e5 between
frames and 1e±20 (float64: 1e±150) between frames or features. Pairs that could over- or
underflow are summed in double (float64: after a power-of-two scaling of the pair). The
cosine distance is ``|x/|x| - y/|y||^2 / 2``, equal to ``1 - cos`` but without its
cancellation for near-parallel vectors; each vector is normalised after scaling it by a
power of two (exact), so it is scale-invariant and right for huge (1e30) and tiny (1e-30)
norms alike. Gradients are computed from differences too.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor
from torch.autograd.function import once_differentiable

from orca_torch.functional import _checks, _native
from orca_torch.functional.utils import available_memory as _available_bytes

__all__ = ["cost_matrix", "context_average", "METRICS"]

METRICS = ("cosine", "euclidean", "sqeuclidean")

# Temporaries of one chunk hold at most about this many elements (x 4 bytes in float32).
_CHUNK_ELEMENTS = 1 << 24
# Results (with their temporaries) under this many bytes skip the free-memory look-up.
_MEMORY_CHECK_BYTES = 64 << 20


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


def _pow2(e: Tensor, dtype: torch.dtype) -> Tensor:
    """``2 ** e`` for an integer tensor ``e`` (exact where representable)."""
    return torch.ldexp(torch.ones_like(e, dtype=dtype), e)


def _abs_max(v: Tensor) -> Tensor:
    """``max |v|`` over the last dim, keepdim, without a copy of ``v``."""
    return torch.maximum(v.amax(-1, keepdim=True), -v.amin(-1, keepdim=True))


def _max_exponent(amax: Tensor) -> Tensor:
    """The integer e with ``amax = m * 2**e``, m in [0.5, 1) (0 for 0, inf and NaN)."""
    return torch.frexp(amax).exponent


def _host_range(t: Tensor) -> tuple[float, float] | None:
    """``(min, max)`` of ``t`` as floats when reading them costs nothing, else None.

    Only CPU tensors outside ``torch.compile`` are read; elsewhere (CUDA, compiled code)
    the answer is None, so the caller takes its exact path without a device sync or a
    graph break. The fast paths chosen from it give bitwise the same result.
    """
    if t.device.type != "cpu" or torch.compiler.is_compiling() or t.numel() == 0:
        return None
    lo, hi = torch.aminmax(t.detach())
    return float(lo), float(hi)


# Inside these bounds a float32 norm or distance is computed as is with no overflow and no
# underflow that matters (|v|^2 stays within 2^-80 .. 2^80); outside them the inputs are
# rescaled by a power of two first.
_SAFE_LOW, _SAFE_HIGH = 2.0**-40, 2.0**40


def _scale_factors(v: Tensor) -> tuple[Tensor, Tensor] | None:
    """Two ``(R, 1)`` powers of two whose product brings each row's largest entry into
    [0.5, 1), or None when every norm is known (on CPU, for free) to be in the safe range,
    where scaling would change no bit. Scaling by them, one after the other, is exact (two
    factors: ``2**-e`` alone overflows for subnormal rows, e down to -148 in float32)."""
    n = torch.linalg.vector_norm(v, dim=-1, keepdim=True)
    known = _host_range(n)
    if known is not None and _SAFE_LOW < known[0] and known[1] < _SAFE_HIGH:
        return None
    with torch.no_grad():
        e = _max_exponent(_abs_max(v))
        h = torch.div(e, 2, rounding_mode="floor")
        return _pow2(-h, v.dtype), _pow2(h - e, v.dtype)


def _unit_rows(v: Tensor) -> Tensor:
    """``v / |v|`` along the last dim, exact for any norm; zero rows stay zero.

    F.normalize's ``|v|^2`` overflows beyond about 1e19 and underflows under about 1e-19
    in float32, which made the cosine distance of such vectors wrong. Rows whose norm is
    out of the safe range are first scaled by a power of two that brings their largest
    entry into [0.5, 1) (:func:`_scale_factors`): exact in floating point, so the norm of
    the scaled row is right, and since normalisation is invariant to that scale, treating
    it as a constant gives the exact gradient. A zero row maps to zero (cosine distance 1
    to everything) with the finite gradient of ``u / 1``.
    """
    s = _scale_factors(v)
    u = v if s is None else v * s[0] * s[1]
    n = torch.linalg.vector_norm(u, dim=-1, keepdim=True)
    return u / torch.where(n > 0, n, torch.ones_like(n))


def _euclid_exponent(
    x: Tensor, valid_x: Tensor | None, y: Tensor, dtype: torch.dtype, squared: bool
) -> Tensor | None:
    """The common power of two ``2**e`` that Euclidean inputs are divided by, or None.

    ``e`` brings the largest valid entry of x and y (``y``'s padding is already 0) into
    [0.5, 1), clipped so that the factor that restores the result (``2**e``, or
    ``2**(2e)`` when squared) is a normal number of ``dtype``: distances that need a larger
    factor overflow or underflow in ``dtype`` anyway. None when no scaling is needed: a
    power of two changes no bit unless something over- or underflows, so it is skipped
    when the values are known (on CPU, for free) to be in range.
    """
    limit = 1022 if dtype == torch.float64 else 126  # 2**limit is a normal number
    if squared:
        limit //= 2
    with torch.no_grad():
        x, y = x.detach(), y.detach()
        on_host = x.device.type == "cpu" and not torch.compiler.is_compiling()
        if valid_x is None:
            ax = torch.aminmax(x) if on_host else _abs_max(x.reshape(1, -1))[0, 0]
        else:
            ax = _abs_max(x)[..., 0].masked_fill(~valid_x, 0.0).amax()  # (B, T) -> ()
        if on_host:
            ax = [float(v) for v in (ax if isinstance(ax, tuple) else (ax,))]
            m = max(max(abs(v) for v in ax), *(abs(float(v)) for v in torch.aminmax(y)))
            if not math.isfinite(m) or m == 0.0 or 2.0**-30 <= m <= 2.0**30:
                return None  # NaN / inf are reported downstream; scaling cannot help
            e = min(max(math.frexp(m)[1], -limit), limit)
            return torch.tensor(e, dtype=torch.int32, device=x.device)
        amax = torch.maximum(ax.to(dtype), _abs_max(y.reshape(1, -1))[0, 0].to(dtype))
        return _max_exponent(amax).clamp(-limit, limit)


class _CosineRows:
    """One side of a native cosine distance, rows ``(R, F)``, without gradients: ``scaled``,
    the rows after their power-of-two rescale into the safe range (``factors``, or None),
    which the C kernel normalises itself."""

    def __init__(self, v: Tensor):
        with torch.no_grad():
            v = v.detach()
            self.factors = _scale_factors(v)
            s = self.factors
            self.scaled = (v if s is None else v * s[0] * s[1]).contiguous()

    def unit64(self) -> tuple[Tensor, Tensor]:
        """``(unit rows, 1 / |v|)`` in float64; a zero row: ``(0, 1)`` (the gradient
        convention of ``u / 1``)."""
        v = self.scaled.double()
        n = torch.linalg.vector_norm(v, dim=-1)
        zero = n == 0
        inv = torch.where(zero, 1.0, 1.0 / torch.where(zero, 1.0, n))
        u = v * torch.where(zero, 0.0, inv)[:, None]
        if self.factors is not None:
            inv = inv * (self.factors[0].double() * self.factors[1].double())[:, 0]
        return u, inv


class _NativeCosine(torch.autograd.Function):
    """Cosine distances ``(R, C)`` as ``|u - v|^2 / 2`` of the unit rows, by the C kernel.

    A zero vector is at distance exactly 1. The backward, from differences in float64:
    with ``C = |u - v|^2 / 2`` and ``u = x / |x|``, ``dC/dx = ((u - v) - u C) / |x|``
    (for a zero x, the ``u / 1`` convention: ``-v``), summed over the pairs; it keeps its
    digits for near-parallel vectors, where ``-(v - cos u) / |x|`` cancels.
    """

    @staticmethod
    def forward(ctx, x, y, ys):
        xs = _CosineRows(x)
        # float32 unit rows round (eps per entry): close pairs are recomputed in double
        recheck = _COSINE_RECHECK if x.dtype == torch.float32 else 0.0
        out = _native.euclid(xs.scaled, ys.scaled, mode="cosine", recheck=recheck)
        ctx.rows = (xs, ys)
        ctx.save_for_backward(out)
        return out

    @staticmethod
    @once_differentiable
    def backward(ctx, g):
        (out,) = ctx.saved_tensors
        xs, ys = ctx.rows
        g64 = g.double()
        (ux, inv_x), (uy, inv_y) = xs.unit64(), ys.unit64()
        gu, gv = _native.euclid_backward(ux, uy, g64.contiguous())  # sum g (u - v), sum g (v - u)
        gc = g64 * out.double()
        gx = (gu - ux * gc.sum(1)[:, None]) * inv_x[:, None]
        gy = (gv - uy * gc.sum(0)[:, None]) * inv_y[:, None]
        return gx.to(g.dtype), gy.to(g.dtype), None


class _NativeEuclid(torch.autograd.Function):
    """Squared distances (or distances with ``root``) by the C kernel, from differences;
    the backward, ``sum_c w (x_r - y_c)``, is also computed from differences (the
    expansion's gradient cancels as its value does)."""

    @staticmethod
    def forward(ctx, x, y, root):
        out = _native.euclid(x, y, mode="root" if root else "squared",
                             recheck=_EUCLID_RECHECK[x.dtype])
        ctx.root = root
        ctx.save_for_backward(x, y, out if root else None)
        return out

    @staticmethod
    @once_differentiable
    def backward(ctx, g):
        x, y, out = ctx.saved_tensors
        if ctx.root:  # d|x - y| = (x - y) / |x - y|: the subgradient 0 at identical frames
            w = torch.where(out > 0, g / torch.where(out > 0, out, 1.0), 0.0)
        else:
            w = 2.0 * g
        gx, gy = _native.euclid_backward(x, y, w.contiguous())
        return gx, gy, None


# float32 cosine: pairs of unit rows closer than this (|u - v|^2, i.e. cosine distances
# under 2^-13) are recomputed in float64: the rounding of the float32 unit rows (eps per
# entry) costs about eps / |u - v| relative (measured 6 eps at 2^-14, 2 eps at 2^-8)
_COSINE_RECHECK = 2.0**-12
# Euclidean: sums below this may have lost digits to squares that underflowed
_EUCLID_RECHECK = {torch.float32: 2.0**-80, torch.float64: 2.0**-900}


def _native_ok(t: Tensor) -> bool:
    return (
        t.device.type == "cpu" and t.dtype in (torch.float32, torch.float64)
        and not torch.compiler.is_compiling() and _native.available()
    )


def _pair_distance(xc: Tensor, y: object, metric: str, e: Tensor | None) -> Tensor:
    """``(R, F) x prepared demo rows -> (R, D * N)`` base distances of R learner frames.

    Every metric is computed from differences, never from the expansion
    ``|x|^2 + |y|^2 - 2 x.y`` (which cancels the digits of near matches): by the C kernel on
    CPU (:func:`orca_torch.functional._native.euclid`), else by ``torch.cdist``'s direct
    mode in float64. The cosine distance is ``|x/|x| - y/|y||^2 / 2``, equal to
    ``1 - cos`` and exact for near-parallel vectors, where ``1 - cos`` itself cancels.
    ``y`` is what :func:`_prepare_demo` returned; ``e`` the common power of two of the
    float64 fallback.
    """
    if metric == "cosine":
        flat_y, rows_y = y
        if rows_y is not None:
            return _NativeCosine.apply(xc.resolve_neg().contiguous(), flat_y, rows_y)
        # fallback: unit rows in float64 (the demo's were prepared so), then differences
        ux, uy = _unit_rows(xc.double()), flat_y
        sq = torch.cdist(ux, uy, compute_mode="donot_use_mm_for_euclid_dist").square()
        d = (sq * 0.5).clamp(0.0, 2.0)
        zero = (ux.detach().abs().amax(-1) == 0)[:, None] | (uy.detach().abs().amax(-1) == 0)
        # a zero vector is at distance exactly 1, with the gradient of 1 - u.v at u = 0
        d = torch.where(zero, d - d.detach() + 1.0, d)
        return d.to(xc.dtype)
    root = metric == "euclidean"
    if _native_ok(xc):
        return _NativeEuclid.apply(xc.resolve_neg().contiguous(), y, root)
    if xc.dtype != torch.float64:
        # float32 values square within float64's range: no scaling, no cancellation
        d = torch.cdist(xc.double(), y.double(), compute_mode="donot_use_mm_for_euclid_dist")
        return (d if root else d.square()).to(xc.dtype)
    restore = None
    if e is not None:
        xc = xc * _pow2(-e, xc.dtype)
        restore = _pow2(e if root else 2 * e, xc.dtype)
    d = torch.cdist(xc, y, compute_mode="donot_use_mm_for_euclid_dist")
    d = d if root else d.square()
    return d if restore is None else d * restore


def _prepare_demo(
    yb: Tensor, xb: Tensor, valid_x: Tensor | None, metric: str, dtype: torch.dtype
) -> tuple[object, Tensor | None]:
    """The demo rows ``(D * N, F)`` as :func:`_pair_distance` takes them, and the common
    power of two of the float64 fallback (None: not needed)."""
    flat = yb.reshape(-1, yb.shape[-1])
    native = _native_ok(flat)
    if metric == "cosine":
        if native:
            return (flat.resolve_neg().contiguous(), _CosineRows(flat.resolve_neg())), None
        return (_unit_rows(flat.double()), None), None
    if native or dtype != torch.float64:
        return flat.resolve_neg().contiguous(), None
    e = _euclid_exponent(xb, valid_x, yb, dtype, metric == "sqeuclidean")
    return (flat if e is None else flat * _pow2(-e, dtype)), e


def _gib(n: float) -> str:
    return f"{n / 2**30:.1f} GiB" if n >= 2**27 else f"{n / 2**20:.1f} MiB"


def _check_memory(
    B: int, D: int, T: int, N: int, rollouts_per_chunk: int, dtype: torch.dtype,
    device: torch.device,
) -> None:
    """Fails fast when the ``(B, D, T, N)`` result and one chunk's temporaries do not fit."""
    item = torch.finfo(dtype).bits // 8
    per_rollout = D * T * N * item

    def need(b: int) -> int:
        # one chunk holds the distances, the context gathers and the padding mask: a few
        # copies of its (b, D, T, N) block
        return b * per_rollout + 6 * min(b, rollouts_per_chunk) * per_rollout

    if need(B) <= _MEMORY_CHECK_BYTES or torch.compiler.is_compiling():
        return  # (a compiled graph cannot read the free memory; it is traced once anyway)
    available = _available_bytes(device)
    if available is None or need(B) <= available:
        return
    budget = available // 2  # leave room for what the caller does with the result
    fit = budget // (7 * per_rollout)  # need(b) for b <= rollouts_per_chunk
    if fit > rollouts_per_chunk:
        fit = (budget - 6 * rollouts_per_chunk * per_rollout) // per_rollout
    if fit < 1:
        raise MemoryError(
            f"cost_matrix would return a (B, D, T, N) = {(B, D, T, N)} {dtype} tensor of "
            f"{_gib(B * per_rollout)}, and even one rollout against the {D} demos needs "
            f"about {_gib(need(1))}, but only about {_gib(available)} are available on "
            f"{device}. Split the demos (e.g. `for yd in y.split(1)`: one demo at a time) "
            f"or use fewer learner or demo frames."
        )
    raise MemoryError(
        f"cost_matrix would return a (B, D, T, N) = {(B, D, T, N)} {dtype} tensor of "
        f"{_gib(B * per_rollout)} and needs about {_gib(need(B))} with its temporaries, "
        f"but only about {_gib(available)} are available on {device}. Compute it in chunks "
        f"of rollouts and reduce each chunk before the next, e.g. "
        f"`for xb in x.split({fit}): r = orca_rewards(cost_matrix(xb, y, ...))` "
        f"({fit} rollouts need about {_gib(need(fit))}), or use fewer demos or frames."
    )


def context_average(
    d: Tensor, K: int, causal: bool, x_len: Tensor | None, y_len: Tensor | None
) -> Tensor:
    """The context average of distances ``d`` ``(B, T, D, N)`` (``B`` rollouts of ``T``
    frames against ``D`` demos of ``N``): ``C[t, j] = mean_k d[t + k, j + k]`` over
    ``k < K`` with each index clipped to its rollout's or demo's last valid frame
    (``x_len`` ``(B,)``, ``y_len`` ``(D,)``; None: all valid), or with ``causal``
    ``mean_k d[t - k, j - k]`` clipped at 0. ``K == 1`` returns ``d`` itself. Used by
    :func:`cost_matrix` (``context=K``) and by the streaming transform on its window."""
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

    ``d`` is the cosine distance ``1 - cos(x, y)`` in [0, 2] (scale-invariant, exact for
    any norm; a zero vector has cosine similarity 0 with everything, hence distance 1, and
    the finite gradient ``-y / |y|``), the Euclidean distance or its square. With
    ``context = K`` (TemporalOT's smoothing) the cost is a window average::

        C[t, j] = 1/K sum_{k<K} d(x[min(t+k, T-1)], y[min(j+k, N-1)])      (forward)
        C[t, j] = 1/K sum_{k<K} d(x[max(t-k, 0)],   y[max(j-k, 0)])        (causal=True)

    where ``T - 1`` and ``N - 1`` are each trajectory's and each demo's own last frame when
    lengths are given. The forward window is the reference's; the causal one makes ``C[t]``
    depend on learner frames ``<= t`` only, as a streaming reward needs.

    Args:
        x: learner features ``(B, T, F)`` or ``(T, F)``; B = 0 gives an empty result,
            T = 0 (no frames) is an error.
        y: demo features ``(D, N, F)`` or ``(N, F)``; ragged demos padded at the end.
        metric: ``"cosine"`` (default), ``"euclidean"`` or ``"sqeuclidean"``.
        context: window length K >= 1 (1 = no smoothing; the reference uses 3).
        causal: average over past frames instead of future ones.
        x_lengths: ``(B,)`` valid learner frames per rollout (one int for ``(T, F)``
            input), or None; integers only.
        y_lengths: ``(D,)`` valid demo frames per demo (one int for ``(N, F)`` input), or
            None; integers only.
        chunk_frames: learner frames per distance chunk (default: chosen so that a
            chunk's temporaries hold about 16M elements). Rollouts are chunked too, so
            that the temporaries beside the result stay about 16M elements.

    Returns:
        ``(B, D, T, N)``, without the B or D dim where ``x`` or ``y`` had none; float64 if
        either input is float64, else float32. Padded entries (beyond ``x_lengths`` or
        ``y_lengths``) are NaN, so that a padded cost used without its lengths fails loudly
        in the reward functions instead of giving wrong numbers.

    Raises:
        MemoryError: before any work, when the result and one chunk's temporaries need
            more memory than the device has left; the message gives the size and a
            number of rollouts per call that fits.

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
    if not isinstance(causal, bool):
        raise TypeError(f"causal must be a bool, got {type(causal).__name__} ({causal!r}).")
    _checks.check_same_device(("x", x), ("y", y))
    if x.shape[-1] != y.shape[-1]:
        raise ValueError(
            f"x and y must have the same feature dim F, got x {_checks.describe(x)} and y "
            f"{_checks.describe(y)}: encode learner and demo frames with the same encoder."
        )
    x_batched, y_batched = x.dim() == 3, y.dim() == 3
    xb = x if x_batched else x[None]
    yb = y if y_batched else y[None]
    B, T, Fd = xb.shape
    D, N, _ = yb.shape
    # unbatched inputs take one length (an int or a one-element tensor)
    x_len = _checks.check_lengths(
        x_lengths, "x_lengths", batch_shape=torch.Size([B]), max_len=T, device=x.device,
        dim_name="T",
    )
    y_len = _checks.check_lengths(
        y_lengths, "y_lengths", batch_shape=torch.Size([D]), max_len=N, device=y.device
    )
    if chunk_frames is None:
        chunk_frames = max(1, _CHUNK_ELEMENTS // max(Fd, D * N, 1))
    else:
        chunk_frames = _checks.check_int(chunk_frames, "chunk_frames", minimum=1)
    dtype = torch.float64 if torch.float64 in (x.dtype, y.dtype) else torch.float32
    rollouts_per_chunk = max(1, _CHUNK_ELEMENTS // max(T * D * N, 1))
    _check_memory(B, D, T, N, rollouts_per_chunk, dtype, x.device)

    yb = yb.to(dtype)
    valid_x = None if x_len is None else torch.arange(T, device=x.device) < x_len[:, None]
    valid_y = None if y_len is None else torch.arange(N, device=y.device) < y_len[:, None]
    if valid_y is not None:  # padding must not leak into the demo mean or the scale
        yb = yb.masked_fill(~valid_y[..., None], 0.0)

    e = None
    if B == 0 or D == 0:
        y_prepared = yb
    else:
        y_prepared, e = _prepare_demo(yb, xb, valid_x, metric, dtype)

    def block(b0: int, b1: int) -> Tensor:
        """``(b1 - b0, D, T, N)``: the cost of rollouts b0..b1-1."""
        xs = xb[b0:b1].to(dtype)
        if valid_x is not None:
            # padded frames never reach a valid cost (the context window stops at each
            # rollout's last frame) and end up NaN; 1, not 0, keeps cosine on its fast path
            xs = xs.masked_fill(~valid_x[b0:b1, :, None], 1.0 if metric == "cosine" else 0.0)
        flat = xs.reshape(-1, Fd)
        parts = [
            _pair_distance(flat[r0 : r0 + chunk_frames], y_prepared, metric, e)
            for r0 in range(0, flat.shape[0], chunk_frames)
        ]
        d = torch.cat(parts, dim=0) if len(parts) > 1 else parts[0]  # (b*T, D*N)
        xl = None if x_len is None else x_len[b0:b1]
        d = context_average(d.reshape(b1 - b0, T, D, N), K, causal, xl, y_len)
        d = d.permute(0, 2, 1, 3)  # (b, D, T, N)
        if valid_x is None and valid_y is None:
            return d.contiguous()
        valid = torch.ones((1, 1, 1, 1), dtype=torch.bool, device=d.device)
        if valid_x is not None:
            valid = valid & valid_x[b0:b1, None, :, None]
        if valid_y is not None:
            valid = valid & valid_y[None, :, None, :]
        return d.masked_fill(~valid, math.nan).contiguous()

    if B == 0 or D == 0:
        cost = torch.empty((B, D, T, N), dtype=dtype, device=x.device)
        if x.requires_grad or y.requires_grad:  # keep the graph, so backward works
            cost = cost + 0.0 * (xb.sum() + yb.sum()).to(dtype)
    elif rollouts_per_chunk >= B:
        cost = block(0, B)
    else:
        # one (B, D, T, N) result, filled chunk by chunk: the temporaries stay those of
        # one chunk (slice assignment keeps the autograd graph)
        cost = torch.empty((B, D, T, N), dtype=dtype, device=x.device)
        for b0 in range(0, B, rollouts_per_chunk):
            b1 = min(B, b0 + rollouts_per_chunk)
            cost[b0:b1] = block(b0, b1)
    if not y_batched:
        cost = cost[:, 0]
    if not x_batched:
        cost = cost[0]
    return cost
