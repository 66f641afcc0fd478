"""TemporalOT rewards (Fu et al., NeurIPS 2024; the paper's TemporalOT baseline), batched."""

from __future__ import annotations

import torch
from torch import Tensor

from orca_torch.functional import _native
from orca_torch.functional._checks import (
    check_int,
    check_positive_scalar,
    refuse_forward_ad,
    split_grad_scalar,
)
from orca_torch.functional._sinkhorn import (
    neg_inverse,
    sinkhorn,
    sinkhorn_potentials,
    uniform_marginals,
)
from orca_torch.functional.registry import register_reward_fn
from orca_torch.functional.simple import problem_band
from orca_torch.functional.utils import check_problem_finite, prepare_problem

__all__ = ["temporal_ot_rewards"]


def temporal_ot_rewards(
    cost: Tensor,
    *,
    mask_k: int = 10,
    reg: float | Tensor = 0.01,
    iters: int = 100,
    demo_lengths: Tensor | None = None,
    learner_lengths: Tensor | None = None,
    return_assignment: bool = False,
) -> Tensor | tuple[Tensor, Tensor]:
    """TemporalOT rewards: ``r_t = -sum_j plan[t, j] C[t, j]`` (plan not row-normalised).

    The plan is masked entropic OT between uniform marginals: log kernel ``-C / reg`` on
    the band of :func:`~orca_torch.functional.simple.stretched_identity_band` (half-width
    ``mask_k``), ``-1e6`` off it, and exactly ``iters`` log-domain Sinkhorn iterations
    (each a v update then a u update, from u = v = 0), as in the reference.

    The ``-1e6`` entries are handled exactly but without the float32 cancellation they
    would cause (``-1e6 + v`` with ``v ~ 1e6``): off-band entries of a column that has some
    band entries contribute ``e^-1e6`` relative to them, i.e. nothing, so they are ``-inf``
    here; a column with no band entry at all (possible when T < N) is a constant ``-1e6``,
    which its potential absorbs, so it is ``0`` here. The reference also stops early when the
    column-marginal error is below 1e-9 at iterations 0, 10, ...; its plan then differs from
    the fixed-iteration one by less than that error.

    On CPU without gradients the iterations run on the band only in a C kernel (in float64
    whatever the cost's dtype; :mod:`orca_torch.functional._native`), when every valid
    column has a band entry. Gradients (a cost or ``reg`` that requires grad) go *through
    the Sinkhorn iterations* (the plan is not held fixed), so they equal finite differences
    of the computed rewards; that path is the dense torch one.

    The cost is used as given: the reference feeds TemporalOT the context-smoothed cost
    (``cost_matrix(..., context=3)``).

    Args:
        cost: ``(..., T, N)`` cost (empty leading dims give empty results).
        mask_k: half-width of the band, >= 0 (default 10).
        reg: entropic regularisation > 0 (default 0.01), a number or a one-element tensor
            (differentiated if it requires grad).
        iters: number of Sinkhorn iterations, >= 1 (default 100).
        demo_lengths: optional int lengths broadcastable to the leading dims (the band and
            the marginals are those of each problem's m x n matrix).
        learner_lengths: optional int lengths (padded steps get 0).
        return_assignment: also return the transport plan ``(..., T, N)``.

    Returns:
        Rewards ``(..., T)`` in the cost's dtype.

    Example:
        >>> c = torch.tensor([[0.0, 1.0], [1.0, 0.0]])
        >>> temporal_ot_rewards(c, mask_k=0).round(decimals=6).tolist()  # plan diag(1/2, 1/2)
        [-0.0, -0.0]
    """
    mask_k = check_int(mask_k, "mask_k", minimum=0)
    refuse_forward_ad("temporal_ot_rewards", "its Sinkhorn iterations update their potentials in "
                      "place", cost, reg)
    reg_value, reg_t = split_grad_scalar(reg, "reg")
    reg = check_positive_scalar(reg_value, "reg")
    iters = check_int(iters, "iters", minimum=1)
    p = prepare_problem(cost, demo_lengths, learner_lengths)
    c = p.cost
    B, T, N = p.shape
    if B == 0:
        empty = c.new_zeros((0, T))
        return p.finish(empty) if not return_assignment else (p.finish(empty), p.finish(c))
    a, b = uniform_marginals(B, T, N, p.n, p.m, c.dtype, c.device)
    band = problem_band(p, mask_k)  # (B or 1, T, N); False on padding
    grad = torch.is_grad_enabled() and (c.requires_grad or reg_t is not None)
    empty_col = ~band.any(-2, keepdim=True)  # (B or 1, 1, N)
    if not return_assignment and not grad:
        rewards = _native_band(c, band, empty_col, p.n, reg, iters)
        if rewards is not None:
            rewards = check_problem_finite(p, rewards, ("reg", reg))
            return p.finish(rewards)
    if (
        not return_assignment
        and not grad
        and band.shape[0] == 1
        and 8 * int(band.sum()) < T * N
        and not bool(empty_col.any())
    ):
        # the band holds under 1/8 of the entries (large N): iterate on it alone
        rewards = _banded_rewards(c, band[0], a, b, reg, iters)
        rewards = check_problem_finite(p, rewards, ("reg", reg))
        return p.finish(rewards)
    off_band = torch.where(empty_col, 0.0, float("-inf")).to(c.dtype)
    # On CPU, problems go through the 100 iterations in chunks whose kernels fit in a
    # core's L2 cache (taken as 2 MiB): each iteration then reads them from the cache, not
    # from memory.
    chunk = B if c.device.type != "cpu" else max(1, (1 << 21) // (T * N * c.element_size()))
    rewards, plans = [], []
    for s in range(0, B, chunk):
        rows = slice(s, s + chunk)
        cs = c[rows]
        bs = band if band.shape[0] == 1 else band[rows]
        os = off_band if off_band.shape[0] == 1 else off_band[rows]
        if grad:
            logk = torch.where(bs, cs * neg_inverse(reg, reg_t, cs), os)
            f, g = sinkhorn_potentials(logk, a[rows], b[rows], iters=iters)
            plan = (logk + f[:, :, None] + g[:, None, :]).exp()
            rewards.append(-(plan * cs).sum(-1))
            plans.append(plan)
            continue
        logk = torch.where(bs, cs * (-1.0 / reg), os)
        K, u, v = sinkhorn(logk, a[rows], b[rows], iters=iters)
        Kc = torch.mul(K, cs, out=logk)
        rewards.append(-u * torch.bmm(Kc, v[:, :, None])[:, :, 0])
        if return_assignment:
            plans.append(K * u[:, :, None] * v[:, None, :])
    rewards = torch.cat(rewards) if len(rewards) > 1 else rewards[0]
    rewards = check_problem_finite(p, rewards, ("reg", reg))
    if not return_assignment:
        return p.finish(rewards)
    plan = torch.cat(plans) if len(plans) > 1 else plans[0]
    return p.finish(rewards), p.finish(plan)


def _native_band(
    c: Tensor, band: Tensor, empty_col: Tensor, n: Tensor | None, reg: float, iters: int
) -> Tensor | None:
    """Rewards by the C band kernel, or None where it does not apply (not CPU, no kernel,
    tracing, or a valid column without a band entry: the reference spreads such a column
    over every row, which the band-only iterations do not do)."""
    if (
        c.device.type != "cpu"
        or c.dtype not in (torch.float32, torch.float64)
        or torch.compiler.is_compiling()
        or not _native.available()
    ):
        return None
    N = c.shape[-1]
    if n is None:
        if bool(empty_col.any()):
            return None
    else:
        valid_col = torch.arange(N) < n[:, None]  # (B, N)
        if bool((empty_col[:, 0] & valid_col).any()):
            return None
    width = band.sum(-1)  # (B or 1, T)
    start = band.to(torch.int8).argmax(-1)  # first band column of each row (0 if none)
    return _native.temporal_ot_band(
        c.resolve_neg().contiguous(), start.contiguous(), width.contiguous(),
        band.shape[0] != 1, reg, iters
    )


def _band_windows(band: Tensor) -> tuple[Tensor, Tensor, int]:
    """Each row's band as a window of columns: ``(start (T,), valid (T, W), W)``.

    Every row of the stretched-identity band is one contiguous run of columns (and every
    column one contiguous run of rows), so row ``t`` covers columns ``start[t] + w`` for the
    valid ``w < W``. ``start`` is shifted by ``W - 1`` into a vector padded with ``W - 1``
    zeros on each side, so windows never leave it.
    """
    width = band.sum(-1)  # (T,)
    W = int(width.max())
    first = band.to(torch.int8).argmax(-1)  # first band column of each row
    slot = torch.arange(W, device=band.device)
    return first + (W - 1), slot < width[:, None], W


def _windows(x: Tensor, start: Tensor, W: int) -> Tensor:
    """``(B, L) -> (B, len(start), W)``: ``x_pad[:, start[t] : start[t] + W]`` for every t."""
    padded = torch.nn.functional.pad(x, (W - 1, W - 1))
    return torch.index_select(padded.unfold(1, W, 1), 1, start)


def _banded_rewards(c: Tensor, band: Tensor, a: Tensor, b: Tensor, reg: float, iters: int):
    """TemporalOT rewards on the band only; the same iterations as :func:`sinkhorn`.

    The kernel is kept twice, as row windows ``(B, T, W)`` and as column windows
    ``(B, N, H)`` (the band read by columns), so both matrix-vector products of an
    iteration are a product and a sum over windows of a vector: ``O(T * W)`` instead of
    ``O(T * N)`` work per iteration. Entries off the band are exactly 0 here (clamped to
    ``e^-80`` in the dense path: a relative difference below 1e-30).
    """
    from orca_torch.functional._sinkhorn import CLAMP, TINY

    tiny, floor = TINY[c.dtype], CLAMP[c.dtype]
    r_start, r_ok, W = _band_windows(band)  # rows: columns r_start[t] - (W-1) + w
    c_start, c_ok, H = _band_windows(band.T)  # columns: rows c_start[j] - (H-1) + h
    c_row = _windows_2d(c, r_start, W)  # (B, T, W)
    c_col = _windows_2d(c.transpose(1, 2), c_start, H)  # (B, N, H)
    ninf = torch.tensor(float("-inf"), dtype=c.dtype, device=c.device)
    logk_row = torch.where(r_ok, c_row * (-1.0 / reg), ninf)
    logk_col = torch.where(c_ok, c_col * (-1.0 / reg), ninf)
    loga, logb = a.log(), b.log()
    # iteration 0 in log space (every row and column is valid here)
    g = logb - torch.logsumexp(logk_col, dim=-1)  # (B, N)
    f = loga - torch.logsumexp(logk_row + _windows(g, r_start, W), dim=-1)  # (B, T)

    def kernels(f: Tensor, g: Tensor) -> tuple[Tensor, Tensor]:
        k_row = (logk_row + f[:, :, None] + _windows(g, r_start, W)).clamp_(min=floor).exp_()
        k_col = (logk_col + _windows(f, c_start, H) + g[:, :, None]).clamp_(min=floor).exp_()
        return k_row.mul_(r_ok), k_col.mul_(c_ok)

    k_row, k_col = kernels(f, g)
    u, v = torch.ones_like(a), torch.ones_like(b)
    for it in range(1, iters):
        v = b / torch.linalg.vecdot(k_col, _windows(u, c_start, H)).clamp_(min=tiny)
        u = a / torch.linalg.vecdot(k_row, _windows(v, r_start, W)).clamp_(min=tiny)
        if it % 10 == 0 and it + 1 < iters:  # absorb u, v into the potentials
            f = f + u.log()
            g = g + v.log()
            k_row, k_col = kernels(f, g)
            u, v = torch.ones_like(u), torch.ones_like(v)
    return -u * torch.linalg.vecdot(k_row * c_row, _windows(v, r_start, W))


def _windows_2d(c: Tensor, start: Tensor, W: int) -> Tensor:
    """``(B, T, N) -> (B, T, W)``: row t's entries at columns ``start[t] - (W-1) + w``."""
    padded = torch.nn.functional.pad(c, (W - 1, W - 1))
    rows = torch.arange(c.shape[1], device=c.device)
    return padded.unfold(2, W, 1)[:, rows, start]


register_reward_fn(
    "temporal_ot",
    temporal_ot_rewards,
    options=("mask_k", "reg", "iters"),
    causal=False,
)
