"""Triton kernels for ORCA (hard and smooth, forward and backward), for CUDA tensors.

One program handles a block of ``BLOCK_B`` problems with all their ``T`` learner steps in
registers, a ``(BLOCK_B, T_PAD)`` tile, and walks the N demo columns; each column is one
``tl.associative_scan`` over learner time, the column scan of the torch path::

    L[:, j] = cummax_t(L[:, j-1] + logP[:, j])     (hard; max is exact, so the same bits)
    L[:, j] = gamma * logcumsumexp_t((L[:, j-1] + logP[:, j]) / gamma)       (smooth)

so every cost entry is read once and a call is one kernel launch, not ``2 (N - 1)``.

Backward, hard: the forward stores one byte per cell, whether the new input won the
cumulative max there (``v == L``, i.e. ``v >= `` the running max: ties go to the later
index, as in ``torch.cummax``); the backward walks the columns in reverse and gives each
winning input the gradient of its run of steps (a segmented scan, in reversed time).
Backward, smooth: the forward keeps every ``CK``-th column of L (``CK ~ sqrt(N)``); the
backward recomputes one segment of columns at a time into a scratch buffer and runs the
reverse linear recurrence of ``logcumsumexp``'s gradient as an associative scan. Saved
memory: one byte per cell (hard), about ``2 / sqrt(N)`` of the cost (smooth).

The lengths are clamped to ``[1, T]`` and ``[1, N]`` inside the kernels, so no length,
whatever the value checks, makes a kernel touch memory outside its buffers. With the value
checks off, a problem whose valid costs hold a NaN or ``-inf`` gets NaN rewards (that problem
only), as on the other backends; a ``+inf`` cost is a probability 0.

CPU tensors run in Triton's interpreter when ``TRITON_INTERPRET=1`` is set before triton is
imported (slow: the tests use tiny shapes). Learner lengths up to ``MAX_T`` steps.
"""

from __future__ import annotations

import math
import os

import torch
from torch import Tensor

MAX_T = 8192

# triton decides between compiling and interpreting when a kernel is decorated, i.e. when
# this module is imported: the mode is fixed then
_INTERPRET = os.environ.get("TRITON_INTERPRET") == "1"

try:  # pragma: no cover - depends on the environment
    import triton
    import triton.language as tl

    _IMPORT_ERROR = None
except Exception as err:  # noqa: BLE001
    triton = None
    tl = None
    _IMPORT_ERROR = f"triton does not import ({type(err).__name__}: {err})"


def available() -> bool:
    """Whether the kernels can run here: triton imports, and CUDA is present or the
    interpreter is on (``TRITON_INTERPRET=1``)."""
    return unavailable_reason() is None


def unavailable_reason() -> str | None:
    if _IMPORT_ERROR is not None:
        return _IMPORT_ERROR
    if not torch.cuda.is_available() and not _INTERPRET:
        return "no CUDA device (and TRITON_INTERPRET was not 1 when triton was imported)"
    return None


def interpreted() -> bool:
    """Whether the kernels run in Triton's CPU interpreter (CPU tensors)."""
    return _INTERPRET


def _block(T: int) -> tuple[int, int]:
    t_pad = max(16, 1 << (max(T, 1) - 1).bit_length())
    return max(1, min(64, 2048 // t_pad)), t_pad


if triton is not None:

    @triton.jit
    def _max_fn(a, b):
        return tl.maximum(a, b)

    @triton.jit
    def _lae_fn(a, b):
        hi = tl.maximum(a, b)
        lo = tl.minimum(a, b)
        # lo = -inf (a probability 0): exp(-inf) = 0, also when hi is -inf (lo - hi: NaN)
        e = tl.where(lo > float("-inf"), tl.exp(lo - hi), 0.0)
        w = 1.0 + e
        return hi + (tl.log(w) - ((w - 1.0) - e) / w)  # log1p(e), corrected for rounding

    @triton.jit
    def _segsum_fn(a, fa, b, fb):
        return tl.where(fb != 0, b, a + b), fa | fb

    @triton.jit
    def _affine_fn(c1, g1, c2, g2):
        return c1 * c2, c2 * g1 + g2

    @triton.jit
    def _lengths(n_ptr, t_ptr, rows, row_ok, T, N, HAS_N: tl.constexpr, HAS_T: tl.constexpr):
        if HAS_N:
            n = tl.load(n_ptr + rows, mask=row_ok, other=1)
            n = tl.minimum(tl.maximum(n, 1), N)
        else:
            n = tl.zeros_like(rows).to(tl.int64) + N
        if HAS_T:
            m = tl.load(t_ptr + rows, mask=row_ok, other=1)
            m = tl.minimum(tl.maximum(m, 1), T)
        else:
            m = tl.zeros_like(rows).to(tl.int64) + T
        return n, m

    @triton.jit
    def _column(L, lp, j, SMOOTH: tl.constexpr, gamma, inv_gamma):
        """The column j of L from column j-1 (the torch path's scan)."""
        v = tl.where(j == 0, lp, L + lp)
        if SMOOTH:
            new = tl.associative_scan(v * inv_gamma, 1, _lae_fn) * gamma
        else:
            new = tl.associative_scan(v, 1, _max_fn)
        return v, new

    @triton.jit
    def _fwd_kernel(
        cost_ptr, n_ptr, t_ptr, out_ptr, flags_ptr, ckpt_ptr, par_ptr,
        M, T, N, n_ck,
        HAS_N: tl.constexpr, HAS_T: tl.constexpr, SMOOTH: tl.constexpr,
        SAVE: tl.constexpr, CK: tl.constexpr, BLOCK_B: tl.constexpr, T_PAD: tl.constexpr,
    ):
        scale, gamma, inv_gamma = tl.load(par_ptr), tl.load(par_ptr + 1), tl.load(par_ptr + 2)
        pid = tl.program_id(0)
        rows = pid * BLOCK_B + tl.arange(0, BLOCK_B)
        steps = tl.arange(0, T_PAD)
        row_ok = rows < M
        n, m = _lengths(n_ptr, t_ptr, rows, row_ok, T, N, HAS_N, HAS_T)
        valid = row_ok[:, None] & (steps[None, :] < m[:, None])  # (BLOCK_B, T_PAD)
        rows64 = rows.to(tl.int64)
        cell = rows64[:, None] * T * N + steps[None, :].to(tl.int64) * N  # (b, t, 0)
        L = tl.zeros((BLOCK_B, T_PAD), dtype=out_ptr.dtype.element_ty)
        out = tl.zeros((BLOCK_B, T_PAD), dtype=out_ptr.dtype.element_ty)
        poison = tl.zeros((BLOCK_B,), dtype=tl.int32)  # a valid log probability NaN or +inf
        for j in range(0, N):
            c = tl.load(cost_ptr + cell + j, mask=valid & (j < n[:, None]), other=0.0)
            lp = c.to(out_ptr.dtype.element_ty) * scale
            poison = tl.maximum(poison, tl.max(((lp != lp) | (lp == float("inf"))).to(tl.int32),
                                               axis=1))
            v, new = _column(L, lp, j, SMOOTH, gamma, inv_gamma)
            last = (j == n - 1)[:, None]
            out = tl.where(last, tl.where((n == 1)[:, None], lp, L + lp), out)
            acc = (j <= n - 2)[:, None]
            if SAVE:
                if SMOOTH:
                    if (j % CK) == CK - 1:
                        ck = (rows64[:, None] * n_ck + j // CK) * T_PAD + steps[None, :]
                        tl.store(ckpt_ptr + ck, new, mask=row_ok[:, None])
                else:
                    tl.store(flags_ptr + cell + j, (v == new).to(tl.int8),
                             mask=valid & (j < n[:, None]))
            L = tl.where(acc, new, L)
        out = tl.where(valid, out, float("-inf"))
        # NaN rewards for a problem with a NaN or -inf cost, and for that problem only
        out = tl.where((poison > 0)[:, None] & valid, float("nan"), out)
        tl.store(out_ptr + rows64[:, None] * T + steps[None, :], out,
                 mask=row_ok[:, None] & (steps[None, :] < T))

    @triton.jit
    def _bwd_hard_kernel(
        g_ptr, n_ptr, t_ptr, flags_ptr, grad_ptr, par_ptr, M, T, N,
        HAS_N: tl.constexpr, HAS_T: tl.constexpr, BLOCK_B: tl.constexpr, T_PAD: tl.constexpr,
    ):
        scale = tl.load(par_ptr)
        pid = tl.program_id(0)
        rows = pid * BLOCK_B + tl.arange(0, BLOCK_B)
        rev = tl.arange(0, T_PAD)
        steps = T_PAD - 1 - rev  # the tile runs backwards in time
        row_ok = rows < M
        n, m = _lengths(n_ptr, t_ptr, rows, row_ok, T, N, HAS_N, HAS_T)
        valid = row_ok[:, None] & (steps[None, :] < m[:, None])
        rows64 = rows.to(tl.int64)
        cell = rows64[:, None] * T * N + steps[None, :].to(tl.int64) * N
        in_t = row_ok[:, None] & (steps[None, :] < T)
        g = tl.load(g_ptr + rows64[:, None] * T + steps[None, :], mask=valid, other=0.0)
        dv = tl.zeros((BLOCK_B, T_PAD), dtype=g.dtype)
        # the run of a winning step ends before the next winning step (or at the end)
        later_ok = valid & ((steps[None, :] + 1) < m[:, None])
        for jj in range(0, N):
            j = N - 1 - jj
            acc = (j <= n - 2)[:, None]
            G = dv + tl.where((j == n - 2)[:, None], g, 0.0)
            won = tl.load(flags_ptr + cell + j, mask=valid & acc, other=0)
            stop = tl.load(flags_ptr + cell + N + j, mask=later_ok & acc, other=1)
            R, _ = tl.associative_scan((G, stop.to(tl.int32)), 1, _segsum_fn)
            dv = tl.where(acc & (won != 0), R, 0.0)
            val = tl.where((j == n - 1)[:, None], g, dv) * scale
            tl.store(grad_ptr + cell + j, val, mask=in_t)

    @triton.jit
    def _bwd_smooth_kernel(
        cost_ptr, g_ptr, n_ptr, t_ptr, ckpt_ptr, scratch_ptr, grad_ptr, par_ptr,
        M, T, N, n_ck,
        HAS_N: tl.constexpr, HAS_T: tl.constexpr, CK: tl.constexpr,
        BLOCK_B: tl.constexpr, T_PAD: tl.constexpr,
    ):
        scale, gamma, inv_gamma = tl.load(par_ptr), tl.load(par_ptr + 1), tl.load(par_ptr + 2)
        pid = tl.program_id(0)
        rows = pid * BLOCK_B + tl.arange(0, BLOCK_B)
        fwd_steps = tl.arange(0, T_PAD)
        row_ok = rows < M
        n, m = _lengths(n_ptr, t_ptr, rows, row_ok, T, N, HAS_N, HAS_T)
        rows64 = rows.to(tl.int64)
        dt = grad_ptr.dtype.element_ty
        # recomputation runs forwards in time, the gradient scan backwards
        f_valid = row_ok[:, None] & (fwd_steps[None, :] < m[:, None])
        f_cell = rows64[:, None] * T * N + fwd_steps[None, :].to(tl.int64) * N
        steps = T_PAD - 1 - fwd_steps
        valid = row_ok[:, None] & (steps[None, :] < m[:, None])
        cell = rows64[:, None] * T * N + steps[None, :].to(tl.int64) * N
        in_t = row_ok[:, None] & (steps[None, :] < T)
        g = tl.load(g_ptr + rows64[:, None] * T + steps[None, :], mask=valid, other=0.0)
        sc = (rows64[:, None] * CK) * T_PAD  # this block's scratch rows, (b, k, t)
        dv = tl.zeros((BLOCK_B, T_PAD), dtype=dt)
        n_seg = (N + CK - 1) // CK
        for ss in range(0, n_seg):
            s = n_seg - 1 - ss
            j0 = s * CK
            # recompute columns j0 .. j0 + CK - 1 of L (forward time) into the scratch
            if s > 0:
                L = tl.load(ckpt_ptr + (rows64[:, None] * n_ck + s - 1) * T_PAD
                            + fwd_steps[None, :], mask=row_ok[:, None], other=0.0)
            else:
                L = tl.zeros((BLOCK_B, T_PAD), dtype=dt)
            for k in range(0, CK):
                j = j0 + k
                c = tl.load(cost_ptr + f_cell + j, mask=f_valid & (j < n[:, None]), other=0.0)
                lp = c.to(dt) * scale
                _, L = _column(L, lp, j, True, gamma, inv_gamma)
                tl.store(scratch_ptr + sc + k * T_PAD + fwd_steps[None, :], L,
                         mask=row_ok[:, None])
            tl.debug_barrier()
            for kk in range(0, CK):
                k = CK - 1 - kk
                j = j0 + k
                if j < N:
                    acc = (j <= n - 2)[:, None]
                    G = dv + tl.where((j == n - 2)[:, None], g, 0.0)
                    rd = scratch_ptr + sc + k * T_PAD
                    U = tl.load(rd + steps[None, :], mask=row_ok[:, None], other=0.0) * inv_gamma
                    U_next = tl.load(rd + steps[None, :] + 1,
                                     mask=row_ok[:, None] & (steps[None, :] + 1 < T_PAD),
                                     other=0.0) * inv_gamma
                    if k > 0:
                        prev = tl.load(rd - T_PAD + steps[None, :], mask=row_ok[:, None],
                                       other=0.0)
                    elif s > 0:
                        prev = tl.load(ckpt_ptr + (rows64[:, None] * n_ck + s - 1) * T_PAD
                                       + steps[None, :], mask=row_ok[:, None], other=0.0)
                    else:
                        prev = tl.zeros((BLOCK_B, T_PAD), dtype=dt)
                    c = tl.load(cost_ptr + cell + j, mask=valid & (j < n[:, None]), other=0.0)
                    lp = c.to(dt) * scale
                    u = tl.where(j == 0, lp, prev + lp) * inv_gamma
                    # A_t = G_t + exp(U_t - U_{t+1}) A_{t+1}: a linear recurrence in reverse
                    coef = tl.where(steps[None, :] + 1 < T_PAD, tl.exp(U - U_next), 0.0)
                    _, A = tl.associative_scan((coef, G), 1, _affine_fn)
                    d = tl.where(acc, tl.exp(u - U) * A, 0.0)
                    val = tl.where((j == n - 1)[:, None], g, d) * scale
                    tl.store(grad_ptr + cell + j, val, mask=in_t)
                    dv = d
            tl.debug_barrier()


def _prep(cost: Tensor, n: Tensor | None, t: Tensor | None):
    *lead, T, N = cost.shape
    M = math.prod(lead)
    cd = torch.float64 if cost.dtype == torch.float64 else torch.float32
    c = cost.reshape(M, T, N).to(cd).contiguous()
    nl = None if n is None else n.reshape(M).to(torch.int64).contiguous()
    tl_ = None if t is None else t.reshape(M).to(torch.int64).contiguous()
    return c, nl, tl_, M, T, N


def _check_T(T: int) -> None:
    if T > MAX_T:
        raise ValueError(
            f"backend='triton' keeps all T learner steps of a problem in registers and takes "
            f"T <= {MAX_T}, got T={T}; use backend='torch' (or split the trajectories)."
        )


def _ck(N: int) -> int:
    return max(1, math.isqrt(max(N - 1, 0)) + 1)


def _params(like: Tensor, tau: float, gamma: float) -> Tensor:
    """``[-1 / tau, gamma, 1 / gamma]`` in the compute dtype (Triton would take Python
    floats as float32 arguments, which would round -1 / tau for float64 costs)."""
    g = gamma if gamma > 0 else 1.0
    return torch.tensor([-1.0 / tau, g, 1.0 / g], dtype=like.dtype, device=like.device)


def _forward(c, nl, tl_, M, T, N, tau, gamma, save):
    _check_T(T)
    bb, t_pad = _block(T)
    smooth = gamma > 0
    out = torch.empty((M, T), dtype=c.dtype, device=c.device)
    flags = ckpt = None
    CK = _ck(N) if smooth else 1
    n_ck = (N + CK - 1) // CK
    if save and not smooth:
        flags = torch.empty((M, T, N), dtype=torch.int8, device=c.device)
    if save and smooth:
        ckpt = torch.empty((M, n_ck, t_pad), dtype=c.dtype, device=c.device)
    dummy = out
    grid = (triton.cdiv(M, bb),)
    _fwd_kernel[grid](
        c, nl if nl is not None else dummy, tl_ if tl_ is not None else dummy, out,
        flags if flags is not None else dummy, ckpt if ckpt is not None else dummy,
        _params(c, tau, gamma), M, T, N, n_ck,
        HAS_N=nl is not None, HAS_T=tl_ is not None, SMOOTH=smooth, SAVE=save, CK=CK,
        BLOCK_B=bb, T_PAD=t_pad,
    )
    return out, flags, ckpt


class _TritonORCA(torch.autograd.Function):
    @staticmethod
    def forward(ctx, c, tau_t, nl, tl_, tau, gamma):
        M, T, N = c.shape
        out, flags, ckpt = _forward(c, nl, tl_, M, T, N, tau, gamma, save=True)
        ctx.tau, ctx.gamma = tau, gamma
        ctx.save_for_backward(c, flags, ckpt, nl, tl_)
        return out

    @staticmethod
    def backward(ctx, g):
        c, flags, ckpt, nl, tl_ = ctx.saved_tensors
        M, T, N = c.shape
        g = g.contiguous()
        bb, t_pad = _block(T)
        grad = torch.empty_like(c)
        dummy = grad
        grid = (triton.cdiv(M, bb),)
        if ctx.gamma == 0:
            _bwd_hard_kernel[grid](
                g, nl if nl is not None else dummy, tl_ if tl_ is not None else dummy, flags,
                grad, _params(c, ctx.tau, 0.0), M, T, N, HAS_N=nl is not None,
                HAS_T=tl_ is not None,
                BLOCK_B=bb, T_PAD=t_pad,
            )
        else:
            CK = _ck(N)
            scratch = torch.empty((grid[0] * bb, CK, t_pad), dtype=c.dtype, device=c.device)
            _bwd_smooth_kernel[grid](
                c, g, nl if nl is not None else dummy, tl_ if tl_ is not None else dummy,
                ckpt, scratch, grad, _params(c, ctx.tau, ctx.gamma), M, T, N,
                (N + CK - 1) // CK, HAS_N=nl is not None, HAS_T=tl_ is not None, CK=CK,
                BLOCK_B=bb, T_PAD=t_pad,
            )
        grad_tau = None
        if ctx.needs_input_grad[1]:
            grad_tau = -(grad.double() * c.double()).sum() / ctx.tau
        return grad, grad_tau, None, None, None, None


def orca_rewards(
    cost: Tensor, tau: float, tau_t: Tensor | None, n: Tensor | None, t: Tensor | None,
    smooth: float, log: bool,
) -> Tensor:
    """Rewards (log rewards) ``(M, T)`` in the compute dtype; gradients when needed."""
    c, nl, tl_, M, T, N = _prep(cost, n, t)
    grad = torch.is_grad_enabled() and (c.requires_grad or tau_t is not None)
    if grad:
        logr = _TritonORCA.apply(c, tau_t, nl, tl_, tau, smooth)
    else:
        logr, _, _ = _forward(c, nl, tl_, M, T, N, tau, smooth, save=False)
    if log:
        return logr
    return logr.exp()
