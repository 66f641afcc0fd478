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
10-50x slower path below about -87, and an entry of ``K`` under ``e^-80`` carries under
1e-33 of a row's mass.
"""

from __future__ import annotations

import torch
from torch import Tensor

_CLAMP = {torch.float32: -80.0, torch.float64: -700.0}
_TINY = {torch.float32: 1e-30, torch.float64: 1e-300}


def _exp_into(out: Tensor, logk: Tensor, f: Tensor, g: Tensor) -> Tensor:
    torch.add(logk, f[:, :, None], out=out)
    out.add_(g[:, None, :])
    out.clamp_(min=_CLAMP[out.dtype])
    return out.exp_()


def sinkhorn(
    logk: Tensor,
    a: Tensor,
    b: Tensor,
    *,
    iters: int,
    tol: float | None = None,
    absorb_every: int = 10,
) -> tuple[Tensor, Tensor, Tensor]:
    """Log-domain-equivalent Sinkhorn, batched over problems.

    Args:
        logk: ``(B, T, N)`` log kernel (``-C / reg``, masked entries ``-inf``); finite
            wherever ``a_i b_j > 0``. Overwritten? No: read only.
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
    tiny = _TINY[logk.dtype]
    loga, logb = a.log(), b.log()
    # Iteration 0 in log space, from u = 0 on the valid rows (padded rows and columns get
    # -inf potentials, so they take part in no sum).
    tmp = torch.add(logk, torch.where(a > 0, 0.0, float("-inf"))[:, :, None])
    ninf = torch.tensor(float("-inf"), dtype=logk.dtype, device=logk.device)
    # where(): a padded row or column may be all -inf, and -inf - (-inf) is NaN.
    g = torch.where(b > 0, logb - torch.logsumexp(tmp, dim=-2), ninf)
    torch.add(logk, g[:, None, :], out=tmp)
    f = torch.where(a > 0, loga - torch.logsumexp(tmp, dim=-1), ninf)
    K = _exp_into(tmp, logk, f, g)
    del tmp
    u = torch.ones_like(a)
    v = torch.ones_like(b)
    done = None
    if tol is not None:
        done = _converged(K, u, v, b, tol)
    for it in range(1, iters):
        if done is not None and bool(done.all()):
            break
        v_new = b / torch.bmm(u[:, None, :], K)[:, 0].clamp_(min=tiny)
        u_new = a / torch.bmm(K, v_new[:, :, None])[:, :, 0].clamp_(min=tiny)
        if done is None:
            u, v = u_new, v_new
        else:
            u = torch.where(done[:, None], u, u_new)
            v = torch.where(done[:, None], v, v_new)
        if it % absorb_every == 0 and it + 1 < iters:
            f = f + u.log()
            g = g + v.log()
            _exp_into(K, logk, f, g)
            u = torch.ones_like(u)
            v = torch.ones_like(v)
        if done is not None and it % 10 == 0:
            done = done | _converged(K, u, v, b, tol)
    return K, u, v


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
