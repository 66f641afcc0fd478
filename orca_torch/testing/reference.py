"""Slow, obviously-correct loop references of ORCA and the cost, written from ORCA_SPEC.md."""

from __future__ import annotations

import math

import numpy as np


def orca_reference(cost: np.ndarray, tau: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    """ORCA in probability space, a Python double loop over (t, j) in float64.

    Returns ``(rewards (T,), cov (T, N))`` exactly as the spec's recursion defines them.
    """
    cost = np.asarray(cost, dtype=np.float64)
    T, N = cost.shape
    P = np.exp(-cost / tau)
    cov = np.zeros((T, N))
    for t in range(T):
        for j in range(N):
            if N == 1:
                cov[t, j] = P[t, 0]
            elif j == 0:
                cov[t, j] = P[t, 0] if t == 0 else max(cov[t - 1, 0], P[t, 0])
            elif j == N - 1:
                cov[t, j] = cov[t, j - 1] * P[t, j]
            elif t == 0:
                cov[t, j] = cov[t, j - 1] * P[t, j]
            else:
                cov[t, j] = max(cov[t - 1, j], cov[t, j - 1] * P[t, j])
    return cov[:, N - 1].copy(), cov


def orca_log_reference(cost: np.ndarray, tau: float = 1.0, smooth: float = 0.0) -> np.ndarray:
    """The same recursion in log space with Python floats (no underflow); ``(T, N)``.

    With ``smooth > 0`` every ``max(a, b)`` becomes ``smooth * log(exp(a/smooth) +
    exp(b/smooth))``.
    """
    cost = np.asarray(cost, dtype=np.float64)
    T, N = cost.shape
    lp = -cost / tau

    def mx(a: float, b: float) -> float:
        if smooth == 0.0:
            return max(a, b)
        m = max(a, b)
        if m == -math.inf:
            return m
        return m + smooth * math.log(math.exp((a - m) / smooth) + math.exp((b - m) / smooth))

    L = np.full((T, N), -math.inf)
    for t in range(T):
        for j in range(N):
            up = L[t - 1, j] if t > 0 else -math.inf
            if N == 1:
                L[t, j] = lp[t, 0]
            elif j == 0:
                L[t, j] = mx(up, lp[t, 0])
            elif j == N - 1:
                L[t, j] = L[t, j - 1] + lp[t, j]
            else:
                L[t, j] = mx(up, L[t, j - 1] + lp[t, j])
    return L


def cost_reference(
    x: np.ndarray, y: np.ndarray, metric: str, context: int = 1, causal: bool = False
) -> np.ndarray:
    """``(T, F) x (N, F) -> (T, N)`` cost with TemporalOT's context window, by loops."""
    x = np.asarray(x, dtype=np.float64)
    y = np.asarray(y, dtype=np.float64)
    T, N = len(x), len(y)

    def d(a: np.ndarray, b: np.ndarray) -> float:
        if metric == "cosine":
            na, nb = np.linalg.norm(a), np.linalg.norm(b)
            if na == 0 or nb == 0:
                return 1.0
            return 1.0 - float(a @ b) / (na * nb)
        e = float(np.sqrt(((a - b) ** 2).sum()))
        return e if metric == "euclidean" else e * e

    C = np.zeros((T, N))
    for t in range(T):
        for j in range(N):
            total = 0.0
            for k in range(context):
                if causal:
                    tt, jj = max(t - k, 0), max(j - k, 0)
                else:
                    tt, jj = min(t + k, T - 1), min(j + k, N - 1)
                total += d(x[tt], y[jj])
            C[t, j] = total / context
    return C
