"""Dynamic time warping rewards (the paper's DTW baseline), batched."""

from __future__ import annotations

import math

import torch
from torch import Tensor

from orca_torch.functional import _native
from orca_torch.functional._checks import transformed, value_checks_enabled
from orca_torch.functional.registry import register_reward_fn
from orca_torch.functional.utils import (
    check_problem_finite,
    lengths_or_full,
    nan_poisoned,
    poisoned_problems,
    prepare_problem,
)

__all__ = ["dtw_rewards"]


def _accumulate(ct: Tensor) -> Tensor:
    """DTW accumulated cost by anti-diagonal wavefront.

    Args:
        ct: cost laid out ``(T, N, B)`` (problems innermost, so that each cell of a
            diagonal is one contiguous run of B values), contiguous.

    Returns:
        ``D`` of shape ``(T + 1, N + 1, B)``: ``D[0, 0] = 0``, the rest of row and column 0
        inf, and ``D[i + 1, j + 1] = C[i, j] + min(D[i, j], D[i, j + 1], D[i + 1, j])``,
        the very same float operations as the loop reference (so the same result).
    """
    T, N, B = ct.shape
    D = torch.full((T + 1, N + 1, B), float("inf"), dtype=ct.dtype, device=ct.device)
    D[0, 0] = 0.0
    tmp = torch.empty((min(T, N), B), dtype=ct.dtype, device=ct.device)
    row, step = (N + 1) * B, N * B  # D strides: next row; next cell along an anti-diagonal
    base = ct.storage_offset()  # as_strided offsets are absolute (ct may be a view)
    for d in range(T + N - 1):  # cells (i, j) with i + j = d, i increasing
        lo, hi = max(0, d - N + 1), min(d, T - 1)
        L = hi - lo + 1
        off = (lo + 1) * row + (d - lo + 1) * B  # D[lo + 1, d - lo + 1]
        diag = D.as_strided((L, B), (step, 1), off - row - B)
        up = D.as_strided((L, B), (step, 1), off - row)
        left = D.as_strided((L, B), (step, 1), off - B)
        cd = ct.as_strided((L, B), ((N - 1) * B, 1), base + (lo * N + d - lo) * B)
        t = tmp[:L]
        torch.minimum(diag, up, out=t)
        torch.minimum(t, left, out=t)
        torch.add(cd, t, out=D.as_strided((L, B), (step, 1), off))
    return D


def _backtrack(D: Tensor, m: Tensor, n: Tensor) -> Tensor:
    """Optimal paths, vectorised over problems.

    From each problem's last cell ``(m-1, n-1)`` step to the predecessor with the smallest
    accumulated cost, preferring diagonal, then up (i-1), then left (j-1) on ties (the
    first minimum, as in the reference); at ``(0, 0)`` the path stays put.

    Returns:
        ``(T + N - 1, B)`` flat positions in ``D`` of the path cells, last cell first
        (repeats of ``(0, 0)`` pad the shorter paths).
    """
    T1, N1, B = D.shape
    dev = D.device
    b = torch.arange(B, device=dev)
    row = N1 * B
    pos = (m * N1 + n) * B + b  # D[m, n] is cell (m - 1, n - 1)
    floor = (N1 + 1) * B + b  # cell (0, 0); below it the path would leave the grid
    offs = torch.tensor([row + B, row, B], device=dev)  # diagonal, up, left
    steps = T1 + N1 - 3
    out = torch.empty((steps + 1, B), dtype=torch.long, device=dev)
    out[0] = pos
    Dflat = D.view(-1)
    # (B, 3) rather than (3, B): argmin over a contiguous last dim is much faster on CPU.
    cand = torch.empty((B, 3), dtype=torch.long, device=dev)
    vals = torch.empty((B, 3), dtype=D.dtype, device=dev)
    # At i = 0 the path goes left and at j = 0 up, as in the reference: the infinite border
    # alone would not do it where the costs are +inf too (their ties go to the diagonal).
    for s in range(steps):
        torch.sub(out[s, :, None], offs, out=cand)
        torch.take(Dflat, cand, out=vals)
        best = cand.gather(1, vals.argmin(1, keepdim=True))[:, 0]  # first minimum wins
        cell = out[s] // B  # i1 * N1 + j1: D row i1 = i + 1, column j1 = j + 1
        best = torch.where(cell < 2 * N1, cand[:, 2], torch.where(cell % N1 == 1, cand[:, 1], best))
        torch.maximum(best, floor, out=out[s + 1])
        if s % 32 == 31 and s + 1 < steps and bool((out[s + 1] == floor).all()):
            out[s + 2 :] = floor  # every path has reached (0, 0): one sync per 32 steps
            break
    return out


def dtw_rewards(
    cost: Tensor,
    *,
    demo_lengths: Tensor | None = None,
    learner_lengths: Tensor | None = None,
    return_assignment: bool = False,
) -> Tensor | tuple[Tensor, Tensor]:
    """DTW rewards: ``r_t = -sum_j path[t, j] C[t, j]`` with the row-normalised DTW path.

    Accumulated cost with steps (1, 1), (1, 0), (0, 1)::

        D[0, 0] = C[0, 0],   D[i, j] = C[i, j] + min(D[i-1, j-1], D[i-1, j], D[i, j-1])

    then the optimal path is backtracked from ``(T-1, N-1)`` to ``(0, 0)`` choosing, on
    ties, the diagonal, then up (i-1), then left (j-1). The path indicator is normalised to
    sum 1 on each row. The accumulation runs as a wavefront over the T + N - 1
    anti-diagonals (each a vectorised step over all problems and cells of the diagonal),
    the backtracking as T + N - 2 vectorised gathers; on CPU without gradients the same
    float operations run in the C kernel of :mod:`orca_torch.functional._native`.

    Args:
        cost: ``(..., T, N)`` cost.
        demo_lengths: optional int lengths broadcastable to the leading dims; each path
            ends at ``(m-1, n-1)``.
        learner_lengths: optional int lengths (padded steps get 0).
        return_assignment: also return the row-normalised path ``(..., T, N)``.

    Returns:
        Rewards ``(..., T)`` in the cost's dtype.

    With the value checks off (:func:`~orca_torch.functional.value_checks`), the native and
    torch paths give the same: a problem with a NaN or ``-inf`` among its valid costs gets
    NaN rewards (and path) at its valid steps, and only that problem; a ``+inf`` cost is an
    infinitely bad match that the path avoids where it can (the rows where it cannot get
    ``-inf``); padding changes nothing.

    Example:
        >>> c = torch.tensor([[0.0, 1.0, 1.0], [1.0, 0.0, 0.0]])
        >>> dtw_rewards(c).tolist()  # path (0,0) (1,1) (1,2)
        [-0.0, -0.0]
        >>> dtw_rewards(c, return_assignment=True)[1].tolist()
        [[1.0, 0.0, 0.0], [0.0, 0.5, 0.5]]
    """
    p = prepare_problem(cost, demo_lengths, learner_lengths)
    c = p.cost
    B, T, N = p.shape
    if (
        not return_assignment
        and c.device.type == "cpu"
        and c.dtype in (torch.float32, torch.float64)
        and not (torch.is_grad_enabled() and c.requires_grad)
        and not torch.compiler.is_compiling()
        and _native.available()
        and not transformed()  # (forward-mode AD, torch.func: the torch path's gather)
    ):
        # the same accumulation and tie-breaking in C, one problem per loop iteration
        # (it gives NaN to a problem with a NaN or -inf cost itself)
        rewards = _native.dtw_rewards(c, p.n, p.m)
        check_problem_finite(p, rewards)
        return p.finish(rewards)
    # value checks off: a problem with a NaN or -inf cost gets NaN (the native kernel's rule)
    poisoned = None if value_checks_enabled() or B == 0 else poisoned_problems(p)
    n, m = lengths_or_full(p)
    # the path is piecewise constant in the cost: find it without autograd, then gather the
    # costs on it with autograd, so gradients reach the cells of the optimal path
    ct = c.detach().permute(1, 2, 0).contiguous()  # (T, N, B)
    D = _accumulate(ct)
    path = _backtrack(D, m, n)  # (S, B) positions in D
    cell = path // B
    i, j = cell // (N + 1) - 1, cell % (N + 1) - 1
    flat = (i * N + j).T  # (B, S) cell index in (T, N); (0, 0) repeats at the end
    first = torch.ones_like(path[:1], dtype=torch.bool)
    step_ok = torch.cat([first, path[1:] != path[:-1]]).T  # (B, S)
    # Rewards from the path cells only: no (B, T, N) indicator unless it is asked for.
    # (where, not a product: the repeats of (0, 0) must add nothing even if it costs +inf)
    rows = i.T
    sums = torch.zeros((B, T), dtype=c.dtype, device=c.device)
    on_path = c.view(B, T * N).gather(1, flat)
    sums.scatter_add_(1, rows, torch.where(step_ok, on_path, torch.zeros_like(on_path)))
    counts = torch.zeros_like(sums).scatter_add_(1, rows, step_ok.to(c.dtype))
    counts.clamp_(min=1.0)
    rewards = -sums / counts
    check_problem_finite(p, rewards)
    if poisoned is not None:
        rewards = nan_poisoned(p, rewards, poisoned)
    if not return_assignment:
        return p.finish(rewards)
    ind = torch.zeros((B, T * N), dtype=c.dtype, device=c.device).scatter_(1, flat, 1.0)
    ind = ind.view(B, T, N) / counts[:, :, None]
    if poisoned is not None:
        ind = ind.masked_fill(poisoned[:, None, None], math.nan)
    return p.finish(rewards), p.finish(ind)


register_reward_fn("dtw", dtw_rewards, causal=False)
