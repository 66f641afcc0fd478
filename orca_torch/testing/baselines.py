"""Slow float64 loop references of the baselines, written from ORCA_SPEC.md ("Baselines").

One (T, N) problem at a time, plain Python/numpy loops, no vectorisation tricks: these are
what the batched torch functions are checked against.
"""

from __future__ import annotations

import math

import numpy as np


def band(T: int, N: int, k: int) -> np.ndarray:
    """Stretched identity: column j owns T//N rows, the last T%N columns one more; +-k."""
    owner = []
    q, r = T // N, T % N
    for j in range(N):
        owner += [j] * (q + (1 if j >= N - r else 0))
    assert len(owner) == T
    out = np.zeros((T, N))
    for t in range(T):
        for j in range(max(0, owner[t] - k), min(N, owner[t] + k + 1)):
            out[t, j] = 1.0
    return out


def _lse(x: np.ndarray, axis: int) -> np.ndarray:
    mx = np.max(x, axis=axis, keepdims=True)
    mx = np.where(np.isfinite(mx), mx, 0.0)
    return np.log(np.sum(np.exp(x - mx), axis=axis)) + np.squeeze(mx, axis)


def log_sinkhorn(
    logk: np.ndarray, iters: int, tol: float | None = None, dtype=np.float64
) -> np.ndarray:
    """Log-domain Sinkhorn with uniform marginals: per iteration v, then u.

    Starts at u = v = 0. After iteration i (0-based), when ``tol`` is given and i % 10 == 0,
    stops if the L2 norm of the column-marginal error of exp(logk + u + v) is < tol.
    """
    logk = logk.astype(dtype)
    T, N = logk.shape
    loga, logb = np.full(T, -math.log(T), dtype), np.full(N, -math.log(N), dtype)
    u, v = np.zeros(T, dtype), np.zeros(N, dtype)
    for i in range(iters):
        v = logb - _lse(logk + u[:, None], 0)
        u = loga - _lse(logk + v[None, :], 1)
        if tol is not None and i % 10 == 0:
            plan = np.exp(logk + u[:, None] + v[None, :])
            if np.linalg.norm(plan.sum(0) - np.exp(logb)) < tol:
                break
    return np.exp(logk + u[:, None] + v[None, :])


def ot(cost: np.ndarray, reg: float = 0.01, iters: int = 1000, tol: float | None = 1e-9):
    plan = log_sinkhorn(-cost / reg, iters, tol)
    plan = plan / plan.sum(1, keepdims=True)
    return -(plan * cost).sum(1), plan


def temporal_ot(cost: np.ndarray, mask_k: int = 10, reg: float = 0.01, iters: int = 100):
    T, N = cost.shape
    mask = band(T, N, mask_k)
    logk = -cost / reg * mask + (-1e6) * (1 - mask)
    plan = log_sinkhorn(logk, iters)
    return -(plan * cost).sum(1), plan


def dtw(cost: np.ndarray, dtype=np.float64):
    """Classic DTW, steps (1,1), (1,0), (0,1); backtrack preferring diagonal, up, left."""
    cost = cost.astype(dtype)
    T, N = cost.shape
    D = np.full((T + 1, N + 1), np.inf, dtype)
    D[0, 0] = 0.0
    for i in range(1, T + 1):
        for j in range(1, N + 1):
            D[i, j] = cost[i - 1, j - 1] + min(D[i - 1, j - 1], D[i - 1, j], D[i, j - 1])
    i, j = T - 1, N - 1
    path = np.zeros((T, N))
    path[i, j] = 1
    while (i, j) != (0, 0):
        if i == 0:
            j -= 1
        elif j == 0:
            i -= 1
        else:
            cand = [D[i, j], D[i, j + 1], D[i + 1, j]]  # diag, up, left (D is 1-based)
            best = int(np.argmin(cand))  # first minimum: diagonal, then up, then left
            if best == 0:
                i, j = i - 1, j - 1
            elif best == 1:
                i -= 1
            else:
                j -= 1
        path[i, j] = 1
    path = path / path.sum(1, keepdims=True)
    return -(path * cost).sum(1), path


def threshold(cost: np.ndarray, thr: float = 0.9, tau: float = 1.0):
    T, N = cost.shape
    P = np.exp(-cost / tau)
    s = 0
    r = np.zeros(T)
    assign = np.zeros((T, N))
    for t in range(T):
        r[t] = (P[t, s] + s) / N
        assign[t, s] = 1
        if P[t, s] > thr:
            s = min(s + 1, N - 1)
    return r, assign


def final_frame(cost: np.ndarray):
    assign = np.zeros_like(cost, dtype=np.float64)
    assign[:, -1] = 1
    return -cost[:, -1].astype(np.float64), assign


def even(cost: np.ndarray, mask_k: int = 10):
    T, N = cost.shape
    b = band(T, N, mask_k)
    b = b / b.sum(1, keepdims=True)
    return -(b * cost).sum(1), b
