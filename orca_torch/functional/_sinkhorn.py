"""Batched entropic OT (Sinkhorn) shared by the OT and TemporalOT baselines.

The iterations are the reference's log-domain ones (per iteration: v, then u, from
u = v = 0) but run mostly in exp space, which is what makes them fast on a CPU:

* iteration 0 is done in log space (two logsumexp passes); its plan
  ``K = exp(logk + f + g)`` has rows summing to the row marginals and no column below
  ``b_j / T``, so it is well scaled even in float32 where ``exp(-C / 0.01)`` alone would
  underflow;
* the following iterations update multiplicative corrections ``u, v`` with two batched
  matrix-vector products (no exp, no cost-sized temporaries);
* every ``absorb_every`` iterations the corrections are folded back into the potentials
  (``f += log u``, ``g += log v``) and ``K`` is recomputed from ``logk`` with one clamped
  exp, so u and v never over- or underflow.

In exact arithmetic this is the same sequence of plans as the log-domain loop. Exponents
are clamped (-80 in float32, -700 in float64) before ``exp``: torch's float32 exp takes a
slow path below about -87 (subnormal results), and an entry of ``K`` under ``e^-80``
carries under 1e-33 of a row's mass.

Gradients (:func:`sinkhorn_potentials`) are those of the iterations themselves (reverse
mode through every v and u update, the plan *not* held fixed), so they equal finite
differences of the computed function. The backward keeps only the potentials at the start
of each ``absorb_every``-iteration epoch (``O(iters / absorb_every * (T + N))`` per
problem) and recomputes each epoch's ``K`` and corrections; the rank-one terms of an epoch
are summed by one batched matrix product.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import torch
from torch import Tensor

CLAMP = {torch.float32: -80.0, torch.float64: -700.0}
TINY = {torch.float32: 1e-30, torch.float64: 1e-300}


def _exp_into(out: Tensor, logk: Tensor, f: Tensor, g: Tensor) -> Tensor:
    torch.add(logk, f[:, :, None], out=out)
    out.add_(g[:, None, :])
    out.clamp_(min=CLAMP[out.dtype])
    return out.exp_()


@dataclass
class _Epoch:
    """Iterations between two absorptions: the potentials K was built from and the
    frozen-problem mask of each iteration (None: none frozen)."""

    f: Tensor
    g: Tensor
    done: list[Tensor | None] = field(default_factory=list)


def _iteration0(logk: Tensor, a: Tensor, b: Tensor) -> tuple[Tensor, Tensor]:
    """Iteration 0 in log space, from u = 0 on the valid rows (padded rows and columns get
    -inf potentials, so they take part in no sum)."""
    loga, logb = a.log(), b.log()
    tmp = torch.add(logk, torch.where(a > 0, 0.0, float("-inf"))[:, :, None])
    ninf = torch.tensor(float("-inf"), dtype=logk.dtype, device=logk.device)
    # where(): a padded row or column may be all -inf, and -inf - (-inf) is NaN.
    g = torch.where(b > 0, logb - torch.logsumexp(tmp, dim=-2), ninf)
    torch.add(logk, g[:, None, :], out=tmp)
    f = torch.where(a > 0, loga - torch.logsumexp(tmp, dim=-1), ninf)
    return f, g


def _step(K: Tensor, u: Tensor, a: Tensor, b: Tensor, tiny: float) -> tuple[Tensor, Tensor]:
    v_new = b / torch.bmm(u[:, None, :], K)[:, 0].clamp_(min=tiny)
    u_new = a / torch.bmm(K, v_new[:, :, None])[:, :, 0].clamp_(min=tiny)
    return u_new, v_new


def _run(
    logk: Tensor, a: Tensor, b: Tensor, iters: int, tol: float | None, absorb_every: int,
    record: bool,
) -> tuple[Tensor, Tensor, Tensor, list[_Epoch], Tensor, Tensor]:
    """The iterations; returns ``(K, u, v, epochs, f, g)`` (epochs only if ``record``)."""
    tiny = TINY[logk.dtype]
    f, g = _iteration0(logk, a, b)
    K = _exp_into(torch.empty_like(logk), logk, f, g)
    u = torch.ones_like(a)
    v = torch.ones_like(b)
    epochs = [_Epoch(f, g)] if record else []
    done = None
    if tol is not None:
        done = _converged(K, u, v, b, tol)
    for it in range(1, iters):
        if done is not None and bool(done.all()):
            break
        u_new, v_new = _step(K, u, a, b, tiny)
        if done is None:
            u, v = u_new, v_new
        else:
            u = torch.where(done[:, None], u, u_new)
            v = torch.where(done[:, None], v, v_new)
        if record:
            epochs[-1].done.append(done)
        absorbed = it % absorb_every == 0 and it + 1 < iters
        if absorbed:
            f = f + u.log()
            g = g + v.log()
            _exp_into(K, logk, f, g)
            u = torch.ones_like(u)
            v = torch.ones_like(v)
        if done is not None and it % 10 == 0:
            done = done | _converged(K, u, v, b, tol)
        if absorbed and record:
            epochs.append(_Epoch(f, g))
    return K, u, v, epochs, f, g


def sinkhorn(
    logk: Tensor,
    a: Tensor,
    b: Tensor,
    *,
    iters: int,
    tol: float | None = None,
    absorb_every: int = 10,
) -> tuple[Tensor, Tensor, Tensor]:
    """Log-domain-equivalent Sinkhorn, batched over problems (no gradients).

    Args:
        logk: ``(B, T, N)`` log kernel (``-C / reg``, masked entries ``-inf``); finite
            wherever ``a_i b_j > 0``. Read only.
        a: ``(B, T)`` row marginals (0 on padded rows).
        b: ``(B, N)`` column marginals (0 on padded columns).
        iters: number of (v, u) update pairs, >= 1.
        tol: when given, after iteration i (0-based) with i % 10 == 0 a problem whose
            column-marginal error ``||plan.sum(-2) - b||_2`` is below ``tol`` stops
            (its u, v are frozen: the result equals a per-problem run); the loop ends when
            all have stopped (one device sync per check).
        absorb_every: iterations between absorptions of u, v into K.

    Returns:
        ``(K, u, v)`` with the plan ``K * u[:, :, None] * v[:, None, :]``; ``K`` is a new
        ``(B, T, N)`` tensor the caller may reuse.
    """
    K, u, v, _, _, _ = _run(logk, a, b, iters, tol, absorb_every, record=False)
    return K, u, v


class _Potentials(torch.autograd.Function):
    @staticmethod
    def forward(ctx, logk, a, b, iters, tol, absorb_every):
        K, u, v, epochs, f_abs, g_abs = _run(logk, a, b, iters, tol, absorb_every, record=True)
        ctx.epochs = epochs
        ctx.save_for_backward(logk, a, b)
        return f_abs + u.log(), g_abs + v.log()

    @staticmethod
    def backward(ctx, df, dg):
        logk, a, b = ctx.saved_tensors
        dlogk = _potentials_backward(logk, a, b, ctx.epochs, df, dg)
        return dlogk, None, None, None, None, None


def _potentials_backward(
    logk: Tensor, a: Tensor, b: Tensor, epochs: list[_Epoch], df: Tensor | None,
    dg: Tensor | None,
) -> Tensor:
    """Reverse mode through the iterations of :func:`_run` (see the module docstring).

    With the potentials ``f_i, g_i`` after iteration i, ``g_i = log b - LSE_t(logk + f_{i-1})``
    and ``f_i = log a - LSE_j(logk + g_i)``; the softmax weights of the two LSEs are
    ``K u_{i-1} v_i / b`` and ``K u_i v_i / a`` in an epoch's exp-space terms.
    """
    tiny = TINY[logk.dtype]
    F = torch.zeros_like(a) if df is None else torch.nan_to_num(df, nan=0.0)
    G = torch.zeros_like(b) if dg is None else torch.nan_to_num(dg, nan=0.0)
    # padded rows/columns have -inf potentials: nothing flows through them
    F = torch.where(a > 0, F, 0.0)
    G = torch.where(b > 0, G, 0.0)
    inv_a = torch.where(a > 0, 1.0 / a, 0.0)
    inv_b = torch.where(b > 0, 1.0 / b, 0.0)
    dlogk = torch.zeros_like(logk)
    K = torch.empty_like(logk)
    for ep in reversed(epochs):
        _exp_into(K, logk, ep.f, ep.g)
        us, vs = [torch.ones_like(a)], [torch.ones_like(b)]
        for done in ep.done:  # recompute the epoch's corrections
            u_new, v_new = _step(K, us[-1], a, b, tiny)
            if done is not None:
                u_new = torch.where(done[:, None], us[-1], u_new)
                v_new = torch.where(done[:, None], vs[-1], v_new)
            us.append(u_new)
            vs.append(v_new)
        left, right = [], []  # dlogk -= K * sum_k left_k right_k^T
        for i in range(len(ep.done), 0, -1):
            done = ep.done[i - 1]
            live = None if done is None else ~done
            u_i, v_i, u_prev = us[i], vs[i], us[i - 1]
            # through f_i = log a - LSE_j(logk + g_i)
            x = F * u_i * inv_a
            if live is not None:
                x = x * live[:, None]
            G = G - v_i * torch.bmm(x[:, None, :], K)[:, 0]
            left.append(x)
            right.append(v_i)
            F = F if live is None else F * done[:, None]  # frozen problems keep theirs
            # through g_i = log b - LSE_t(logk + f_{i-1})
            y = G * v_i * inv_b
            if live is not None:
                y = y * live[:, None]
            F_new = -u_prev * torch.bmm(K, y[:, :, None])[:, :, 0]
            left.append(u_prev)
            right.append(y)
            if live is None:
                F, G = F_new, torch.zeros_like(G)
            else:
                F = torch.where(live[:, None], F_new, F)
                G = torch.where(live[:, None], 0.0, G)
        if left:
            L = torch.stack(left, dim=-1)  # (B, T, k)
            R = torch.stack(right, dim=-2)  # (B, k, N)
            dlogk.addcmul_(K, torch.bmm(L, R), value=-1.0)
    # iteration 0, in log space: f_1 = log a - LSE_j(logk + g_1), g_1 = log b - LSE_t(logk)
    f1, g1 = epochs[0].f, epochs[0].g
    ninf = torch.tensor(float("-inf"), dtype=logk.dtype, device=logk.device)
    lf = torch.where((a > 0)[:, :, None] & (b > 0)[:, None, :],
                     logk + g1[:, None, :] + f1[:, :, None], ninf)
    Sf = (lf - a.log()[:, :, None]).exp()  # row softmax (rows sum to 1)
    Sf = torch.nan_to_num(Sf, nan=0.0)
    dlogk.sub_(F[:, :, None] * Sf)
    G = G - (F[:, :, None] * Sf).sum(-2)
    lg = torch.where((a > 0)[:, :, None] & (b > 0)[:, None, :],
                     logk + g1[:, None, :], ninf)  # f_0 = 0 on the valid rows
    Sg = torch.nan_to_num((lg - b.log()[:, None, :]).exp(), nan=0.0)  # column softmax
    dlogk.sub_(G[:, None, :] * Sg)
    return dlogk


def sinkhorn_potentials(
    logk: Tensor, a: Tensor, b: Tensor, *, iters: int, tol: float | None = None,
    absorb_every: int = 10,
) -> tuple[Tensor, Tensor]:
    """The final potentials ``(f (B, T), g (B, N))`` of :func:`sinkhorn`, differentiable
    with respect to ``logk`` through the iterations; the plan is ``exp(logk + f + g)``."""
    return _Potentials.apply(logk, a, b, iters, tol, absorb_every)


def neg_inverse(value: float, tensor: Tensor | None, like: Tensor):
    """``-1 / value``: a Python float, or a tensor (for autograd) when ``tensor`` is given."""
    if tensor is None:
        return -1.0 / value
    return -1.0 / tensor.to(device=like.device, dtype=like.dtype)


def _converged(K: Tensor, u: Tensor, v: Tensor, b: Tensor, tol: float) -> Tensor:
    col = torch.bmm(u[:, None, :], K)[:, 0] * v  # (B, N) column sums of the plan
    return torch.linalg.vector_norm(col - b, dim=-1) < tol


def uniform_marginals(
    B: int, T: int, N: int, n: Tensor | None, m: Tensor | None, dtype, device
) -> tuple[Tensor, Tensor]:
    """Uniform ``(B, T)`` and ``(B, N)`` marginals over each problem's valid rows/columns."""
    def one(L: int, lengths: Tensor | None) -> Tensor:
        if lengths is None:
            return torch.full((B, L), 1.0 / L, dtype=dtype, device=device)
        idx = torch.arange(L, device=device)
        w = (1.0 / lengths.to(dtype))[:, None].expand(B, L)
        return torch.where(idx < lengths[:, None], w, 0.0)

    return one(T, m), one(N, n)
