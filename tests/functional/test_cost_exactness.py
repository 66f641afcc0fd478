"""cost_matrix is exact at every feature width and every spread of scales.

Each entry is checked against a float64 loop reference (one pair at a time, with
``math.dist``, which neither overflows nor underflows, and ``math.fsum``) within float32
rounding: ``|got - ref| <= 16 * eps32 * |ref|`` with ``eps32 = 2**-23`` (1.9e-6 relative),
for float32 and float64 alike, and exactly 0 where the reference is 0. Gradients are checked
against the closed forms, summed pair by pair in float64, within ``64 * eps32`` of the sum of
the magnitudes of their terms (the accuracy of a float32 sum of those terms).

The matrix expansion ``|x|^2 + |y|^2 - 2 x.y`` used for F > 64 lost 6% of a near match at
F = 65, 8% at F = 512 and 23% at F = 2048, and one demo frame 1e5 times larger than the
rest made the other frames' costs exactly 0; ``1 - x.y`` of unit rows loses the cosine
distance of near-parallel vectors in the same way at any F.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from orca_torch.functional import _native, cost_matrix

EPS32 = 2.0**-23
TOL = 16 * EPS32
GRAD_TOL = 64 * EPS32
METRICS = ["euclidean", "sqeuclidean", "cosine"]
WIDTHS = [8, 64, 65, 512, 2048]
DTYPES = [torch.float32, torch.float64]
SPREADS = ["plain", "near", "one_huge", "frame_scales", "feature_scales"]
B, T, D, N = 2, 5, 2, 6


def _scales(metric: str, dtype: torch.dtype) -> tuple[float, float]:
    """The tiny and huge scales of a spread: as far apart as the result stays a normal
    number of the dtype (a squared distance squares the scale)."""
    if dtype == torch.float32:
        return (1e-10, 1e10) if metric == "sqeuclidean" else (1e-20, 1e20)
    return (1e-140, 1e140) if metric == "sqeuclidean" else (1e-150, 1e150)


def _inputs(spread: str, metric: str, F: int, dtype: torch.dtype, seed: int = 0):
    """``x (B, T, F)``, ``y (D, N, F)`` in ``dtype``; every learner frame but the first of
    each rollout is a near copy of some demo frame (relative noise 1e-3 or 1e-6, one exact
    copy), so that most rows hold a near match."""
    g = torch.Generator().manual_seed(seed + 7 * F)
    y = torch.randn(D, N, F, generator=g, dtype=torch.float64)
    x = torch.randn(B, T, F, generator=g, dtype=torch.float64)
    if spread == "plain":
        return x.to(dtype), y.to(dtype)
    pick = torch.randint(0, D * N, (B, T), generator=g)
    noise = torch.tensor([1e-3, 1e-6, 0.0, 1e-3, 1e-6], dtype=torch.float64)[:T]
    near = y.reshape(D * N, F)[pick] * (1 + noise[None, :, None]
                                        * torch.randn(B, T, F, generator=g, dtype=torch.float64))
    x = torch.cat([x[:, :1], near[:, 1:]], dim=1)
    if spread == "one_huge":
        y[0, 2] *= 1e5
    elif spread == "frame_scales":  # frames of both scales in x and in y, near copies alike
        lo, hi = _scales(metric, dtype)
        sy = torch.tensor([lo, hi], dtype=torch.float64)[torch.arange(D * N) % 2].reshape(D, N, 1)
        y = y * sy
        x = torch.cat([x[:, :1] * hi, x[:, 1:] * sy.reshape(D * N)[pick][:, 1:, None]], dim=1)
    elif spread == "feature_scales":  # features of both scales within every frame
        lo, hi = _scales(metric, dtype)
        sf = torch.tensor([lo, hi], dtype=torch.float64)[torch.arange(F) % 2]
        x, y = x * sf, y * sf
    return x.to(dtype), y.to(dtype)


def _pair(u: list[float], v: list[float], metric: str) -> float:
    """The float64 distance of one pair (u, v: the inputs' values, exactly)."""
    if metric == "euclidean":
        return math.dist(u, v)
    if metric == "sqeuclidean":
        return math.dist(u, v) ** 2
    nu, nv = math.hypot(*u), math.hypot(*v)  # (hypot scales: no over- or underflow)
    if nu == 0.0 or nv == 0.0:
        return 1.0
    # 1 - cos = |u/|u| - v/|v||^2 / 2: no cancellation for near-parallel vectors
    return math.fsum((a / nu - b / nv) ** 2 for a, b in zip(u, v, strict=True)) / 2


def _reference(x: torch.Tensor, y: torch.Tensor, metric: str, context: int) -> np.ndarray:
    """``(B, D, T, N)`` float64: the base distance of every pair, then the forward window
    ``C[t, j] = mean_k d(x[min(t+k, T-1)], y[min(j+k, N-1)])``."""
    xs, ys = x.double().tolist(), y.double().tolist()
    out = np.zeros((B, D, T, N))
    for b in range(B):
        for d in range(D):
            base = np.array([[_pair(xs[b][t], ys[d][j], metric) for j in range(N)]
                             for t in range(T)])
            for t in range(T):
                for j in range(N):
                    out[b, d, t, j] = math.fsum(
                        base[min(t + k, T - 1), min(j + k, N - 1)] for k in range(context)
                    ) / context
    return out


def _assert_within(got: torch.Tensor, ref: np.ndarray) -> None:
    got = got.detach().double().numpy()
    assert np.isfinite(ref).all()
    err = np.abs(got - ref)
    bad = ~(err <= TOL * np.abs(ref))  # (also catches NaN, and demands 0 where ref is 0)
    if bad.any():
        i = tuple(int(v[0]) for v in np.nonzero(bad))
        worst = np.nanmax(np.where(ref > 0, err / np.where(ref > 0, ref, 1), np.inf))
        raise AssertionError(
            f"{bad.sum()} of {bad.size} entries off by more than {TOL:.2e} relative "
            f"(worst {worst:.2e}); first at {i}: got {got[i]!r}, want {ref[i]!r}"
        )


@pytest.mark.parametrize("context", [1, 3])
@pytest.mark.parametrize("spread", SPREADS)
@pytest.mark.parametrize("dtype", DTYPES, ids=["f32", "f64"])
@pytest.mark.parametrize("F", WIDTHS)
@pytest.mark.parametrize("metric", METRICS)
def test_cost_is_exact_against_the_float64_loop(metric, F, dtype, spread, context):
    x, y = _inputs(spread, metric, F, dtype)
    ref = _reference(x, y, metric, context)
    got = cost_matrix(x, y, metric=metric, context=context)
    assert got.dtype == dtype
    _assert_within(got, ref)
    # the graph-building path computes the same values
    got_grad = cost_matrix(x.clone().requires_grad_(), y.clone().requires_grad_(),
                           metric=metric, context=context)
    assert torch.equal(got_grad.detach(), got)


def test_the_reproducer_of_the_issue():
    # near-matching frames at F = 2048: the diagonal was 0.035-0.047 against a true 0.045
    g = torch.Generator().manual_seed(0)
    y = torch.randn(5, 2048, generator=g)
    x = (y + 1e-3 * torch.randn(5, 2048, generator=g))[None]
    got = cost_matrix(x, y, metric="euclidean")[0]
    want = torch.cdist(x[0].double(), y.double(), compute_mode="donot_use_mm_for_euclid_dist")
    assert ((got.double() - want).abs() <= TOL * want).all()
    # one demo frame 1e5 times larger: the other frames' costs stay right (they were 0)
    y2 = y.clone()
    y2[0] *= 1e5
    got = cost_matrix(x, y2, metric="euclidean")[0]
    want = torch.cdist(x[0].double(), y2.double(), compute_mode="donot_use_mm_for_euclid_dist")
    assert ((got.double() - want).abs() <= TOL * want).all()
    assert got[1:, 1:].diagonal().min() > 0.04


def _grad_reference(x, y, metric, context, G):
    """Gradients of ``sum(G * C)`` by the closed forms, and the sums of their terms'
    magnitudes (for the tolerance), pair by pair in float64."""
    X, Y, Gn = x.double().numpy(), y.double().numpy(), G.double().numpy()
    gx, gy = np.zeros_like(X), np.zeros_like(Y)
    ax, ay = np.zeros_like(X), np.zeros_like(Y)
    for b in range(B):
        for d in range(D):
            for t in range(T):
                for j in range(N):
                    for k in range(context):
                        tt, jj = min(t + k, T - 1), min(j + k, N - 1)
                        w = Gn[b, d, t, j] / context
                        u, v = X[b, tt], Y[d, jj]
                        if metric == "sqeuclidean":
                            tx = 2 * (u - v)
                            ty = -tx
                        elif metric == "euclidean":
                            dist = math.dist(u.tolist(), v.tolist())
                            tx = (u - v) / dist if dist > 0 else np.zeros_like(u)
                            ty = -tx
                        else:
                            nu, nv = math.hypot(*u.tolist()), math.hypot(*v.tolist())
                            uu, vv = u / nu, v / nv
                            c = float(np.sum((uu - vv) ** 2)) / 2
                            tx = ((uu - vv) - uu * c) / nu  # = -(v/|v| - cos u/|u|) / |u|
                            ty = ((vv - uu) - vv * c) / nv
                        gx[b, tt] += w * tx
                        gy[d, jj] += w * ty
                        ax[b, tt] += np.abs(w * tx)
                        ay[d, jj] += np.abs(w * ty)
    return gx, gy, ax, ay


@pytest.mark.parametrize("context", [1, 3])
@pytest.mark.parametrize("spread", ["plain", "near", "one_huge"])
@pytest.mark.parametrize("dtype", DTYPES, ids=["f32", "f64"])
@pytest.mark.parametrize("F", [8, 65, 512])
@pytest.mark.parametrize("metric", METRICS)
def test_gradients_are_exact_against_the_closed_forms(metric, F, dtype, spread, context):
    x, y = _inputs(spread, metric, F, dtype, seed=1)
    if spread != "plain":
        x[:, 3] = y.reshape(D * N, F)[0]  # no exact copy: its Euclidean subgradient is 0
    x.requires_grad_()
    y.requires_grad_()
    G = torch.randn(B, D, T, N, generator=torch.Generator().manual_seed(F), dtype=dtype)
    c = cost_matrix(x, y, metric=metric, context=context)
    gx, gy = torch.autograd.grad((c * G).sum(), (x, y))
    rx, ry, ax, ay = _grad_reference(x.detach(), y.detach(), metric, context, G)
    for got, ref, mag in ((gx, rx, ax), (gy, ry, ay)):
        err = np.abs(got.double().numpy() - ref)
        assert (err <= GRAD_TOL * mag + 1e-300).all(), (err / (mag + 1e-300)).max()


@pytest.mark.skipif(not _native.available(), reason="the native kernels are unavailable")
@pytest.mark.parametrize("metric", METRICS)
def test_the_torch_fallback_is_exact_too(metric, monkeypatch):
    # CUDA tensors, torch.compile and a missing compiler take torch.cdist's direct mode
    from orca_torch.functional import cost as cost_module

    x, y = _inputs("frame_scales", metric, 65, torch.float32)
    want = _reference(x, y, metric, 3)
    monkeypatch.setattr(cost_module, "_native_ok", lambda t: False)
    _assert_within(cost_matrix(x, y, metric=metric, context=3), want)
