"""OT, TemporalOT and DTW against float64 loop references; batching, ragged, POT."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from orca_torch.functional import _native
from orca_torch.functional.dtw import dtw_rewards
from orca_torch.functional.ot import ot_rewards
from orca_torch.functional.temporal_ot import temporal_ot_rewards
from orca_torch.testing import baselines as ref

SHAPES = [(1, 1), (1, 5), (5, 1), (2, 2), (3, 7), (7, 3), (6, 40), (30, 100), (64, 64), (90, 25)]
DEVICES = ["cpu", pytest.param("cuda", marks=pytest.mark.skipif(
    not torch.cuda.is_available(), reason="no CUDA device"))]
FNS = {
    "ot": (ot_rewards, ref.ot),
    "temporal_ot": (temporal_ot_rewards, ref.temporal_ot),
    "dtw": (dtw_rewards, ref.dtw),
}


def _costs(B, T, N, seed=0):
    g = torch.Generator().manual_seed(seed + 1000 * T + N)
    return 2.0 * torch.rand(B, T, N, generator=g, dtype=torch.float64)  # cosine range


@pytest.mark.parametrize("name", list(FNS))
@pytest.mark.parametrize("T,N", SHAPES)
def test_float64_matches_loop_reference(name, T, N):
    fn, loop = FNS[name]
    c = _costs(2, T, N)
    r, a = fn(c, return_assignment=True)
    for b in range(2):
        want_r, want_a = loop(c[b].numpy())
        np.testing.assert_allclose(r[b].numpy(), want_r, atol=1e-6, rtol=0)
        np.testing.assert_allclose(a[b].numpy(), want_a, atol=1e-6, rtol=0)


@pytest.mark.parametrize("name", ["ot", "temporal_ot"])
@pytest.mark.parametrize("T,N", [(3, 7), (30, 100), (90, 25)])
def test_float32_close_to_float64_reference(name, T, N):
    fn, loop = FNS[name]
    c = _costs(2, T, N, seed=5)
    r = fn(c.float())
    assert r.dtype == torch.float32
    for b in range(2):
        np.testing.assert_allclose(r[b].double().numpy(), loop(c[b].numpy())[0], atol=2e-5)


def test_dtw_float32_path_identical_to_float32_loop_with_ties():
    g = torch.Generator().manual_seed(1)
    c = torch.randint(0, 3, (6, 20, 15), generator=g).float()  # many exact ties
    c[:, :, 5:9] = c[:, :, 5:6]  # a paused demo: repeated frames
    _, a = dtw_rewards(c, return_assignment=True)
    for b in range(6):
        np.testing.assert_array_equal(a[b].numpy() > 0, ref.dtw(c[b].numpy(), np.float32)[1] > 0)


@pytest.mark.parametrize("T,N", [(5, 1), (7, 3), (30, 100), (90, 25)])
def test_ot_matches_pot_sinkhorn_log(T, N):
    ot = pytest.importorskip("ot")
    c = _costs(2, T, N, seed=2)
    _, a = ot_rewards(c, return_assignment=True)
    for b in range(2):
        plan = ot.sinkhorn(np.full(T, 1 / T), np.full(N, 1 / N), c[b].numpy(), 0.01,
                           method="sinkhorn_log", warn=False)
        np.testing.assert_allclose(a[b].numpy(), plan / plan.sum(1, keepdims=True), atol=1e-6)


def test_ot_fixed_iterations_when_tol_is_none():
    c = _costs(1, 12, 9)[0]
    got = ot_rewards(c, iters=37, tol=None)
    np.testing.assert_allclose(got.numpy(), ref.ot(c.numpy(), iters=37, tol=None)[0], atol=1e-9)


def test_temporal_ot_matches_pot_batch_solver_on_transposed_problem():
    """POT's batched log Sinkhorn can reproduce the reference (u first, so transpose)."""
    pytest.importorskip("ot")
    from ot.batch import solve_batch

    T, N, k = 40, 30, 4
    c = _costs(3, T, N, seed=4)
    band = torch.from_numpy(ref.band(T, N, k)).bool()
    big = torch.where(band, c, 1e6 * 0.01).transpose(1, 2)  # -1e6 in log space
    res = solve_batch(big, reg=0.01, max_iter=100, tol=0.0, method="log_sinkhorn",
                      grad="detach")
    plan = res.plan.transpose(1, 2)
    _, a = temporal_ot_rewards(c, mask_k=k, return_assignment=True)
    torch.testing.assert_close(a, plan, atol=1e-6, rtol=0)


@pytest.mark.parametrize("name", list(FNS))
@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_batched_equals_per_sample_and_ragged_equals_unpadded(name, device, dtype):
    fn, _ = FNS[name]
    B, D, T, N = 2, 3, 23, 17
    c = _costs(B * D, T, N, seed=9).reshape(B, D, T, N).to(device, dtype)
    tol = dict(atol=1e-5, rtol=1e-4) if dtype == torch.float32 else dict(atol=1e-9, rtol=0)
    r, a = fn(c, return_assignment=True)
    assert r.shape == (B, D, T) and a.shape == (B, D, T, N) and r.dtype == dtype
    for b in range(B):
        for d in range(D):
            rb, ab = fn(c[b, d], return_assignment=True)
            torch.testing.assert_close(r[b, d], rb, **tol)
            torch.testing.assert_close(a[b, d], ab, **tol)
    n = torch.tensor([17, 5, 1], device=device)
    m = torch.tensor([[23, 9, 1], [4, 23, 12]], device=device)
    padded = c.clone()
    for b in range(B):
        for d in range(D):
            padded[b, d, m[b, d]:, :] = float("nan")
            padded[b, d, :, n[d]:] = float("inf")
    r, a = fn(padded, demo_lengths=n, learner_lengths=m, return_assignment=True)
    for b in range(B):
        for d in range(D):
            mm, nn = int(m[b, d]), int(n[d])
            rb, ab = fn(c[b, d, :mm, :nn], return_assignment=True)
            torch.testing.assert_close(r[b, d, :mm], rb, **tol)
            torch.testing.assert_close(a[b, d, :mm, :nn], ab, **tol)
            assert (r[b, d, mm:] == 0).all()
            assert (a[b, d, mm:].abs() < 1e-30).all() and (a[b, d, :, nn:].abs() < 1e-30).all()


# ------------------------------------------------------------------------------ gradients
@pytest.mark.parametrize("name", ["ot", "temporal_ot"])
@pytest.mark.parametrize("T,N", [(1, 1), (4, 1), (1, 3), (5, 3), (3, 6)])
def test_transport_gradients_equal_finite_differences(name, T, N):
    """Through the Sinkhorn iterations (not the plan held fixed): gradcheck in float64."""
    fn, _ = FNS[name]
    c = _costs(2, T, N, seed=11).requires_grad_()
    kw = {"reg": 0.3, "iters": 23}
    if name == "ot":
        kw["tol"] = None
    else:
        kw["mask_k"] = 1
    assert torch.autograd.gradcheck(lambda x: fn(x, **kw), (c,))
    # the plan as well
    assert torch.autograd.gradcheck(lambda x: fn(x, return_assignment=True, **kw)[1], (c,))


def test_ot_gradient_with_early_stopping_and_ragged_problems():
    c = _costs(3, 6, 5, seed=12).requires_grad_()
    n, m = torch.tensor([5, 2, 1]), torch.tensor([6, 3, 1])
    assert torch.autograd.gradcheck(
        lambda x: ot_rewards(x, reg=0.2, tol=1e-7, demo_lengths=n, learner_lengths=m), (c,)
    )
    assert torch.autograd.gradcheck(
        lambda x: temporal_ot_rewards(x, reg=0.3, iters=15, mask_k=2, demo_lengths=n,
                                      learner_lengths=m), (c,)
    )


@pytest.mark.parametrize("name", ["ot", "temporal_ot"])
def test_transport_gradient_wrt_reg(name):
    fn, _ = FNS[name]
    c = _costs(2, 5, 4, seed=13)
    reg = torch.tensor(0.4, dtype=torch.float64, requires_grad=True)
    kw = {"iters": 30} if name == "temporal_ot" else {"iters": 30, "tol": None}
    assert torch.autograd.gradcheck(lambda r: fn(c, reg=r, **kw), (reg,))


@pytest.mark.parametrize("name", ["ot", "temporal_ot"])
def test_gradient_path_forward_equals_the_no_grad_path(name):
    fn, _ = FNS[name]
    c = _costs(3, 12, 9, seed=14)
    kw = {"iters": 100, "tol": None} if name == "ot" else {}
    want = fn(c, **kw)
    got = fn(c.clone().requires_grad_(), **kw)
    torch.testing.assert_close(got.detach(), want, rtol=1e-9, atol=1e-12)
    got.sum().backward()  # and float32 runs too
    c32 = c.float().requires_grad_()
    fn(c32, **kw).sum().backward()
    assert torch.isfinite(c32.grad).all()


@pytest.mark.parametrize("name", list(FNS))
def test_empty_batch_gives_empty_results(name):
    fn, _ = FNS[name]
    for batch in [(0,), (2, 0)]:
        c = torch.rand(*batch, 6, 4)
        r, a = fn(c, return_assignment=True)
        assert r.shape == (*batch, 6) and a.shape == (*batch, 6, 4)
        assert fn(c, demo_lengths=torch.full(batch, 2)).shape == (*batch, 6)


# ------------------------------------------------------------------ TemporalOT's C kernel
TOT_SHAPES = [(1, 1), (5, 1), (1, 5), (2, 2), (7, 3), (30, 7), (60, 60), (100, 100), (90, 25)]


@pytest.mark.skipif(not _native.available(), reason="native kernels unavailable")
@pytest.mark.parametrize("T,N", TOT_SHAPES)
def test_temporal_ot_c_kernel_is_used_and_matches_the_loop_reference(T, N, monkeypatch):
    c = _costs(3, T, N, seed=15)
    calls = []
    real = _native.temporal_ot_band
    monkeypatch.setattr(_native, "temporal_ot_band",
                        lambda *a, **k: calls.append(1) or real(*a, **k))
    got = temporal_ot_rewards(c)
    got32 = temporal_ot_rewards(c.float())
    assert len(calls) == 2  # T >= N: every column has a band entry
    for b in range(3):
        want, _ = ref.temporal_ot(c[b].numpy())
        np.testing.assert_allclose(got[b].numpy(), want, atol=1e-12, rtol=0)
        np.testing.assert_allclose(got32[b].double().numpy(), want, atol=1e-6, rtol=0)


@pytest.mark.skipif(not _native.available(), reason="native kernels unavailable")
def test_temporal_ot_c_kernel_on_ragged_problems_equals_unpadded():
    B, T, N = 5, 40, 30
    c = _costs(B, T, N, seed=16)
    n = torch.tensor([30, 20, 5, 1, 12])
    m = torch.tensor([40, 33, 9, 2, 12])  # every problem has m >= n: no empty column
    padded = c.clone()
    for b in range(B):
        padded[b, m[b]:] = float("nan")
        padded[b, :, n[b]:] = float("inf")
    got = temporal_ot_rewards(padded, demo_lengths=n, learner_lengths=m, mask_k=3)
    for b in range(B):
        mm, nn = int(m[b]), int(n[b])
        want = temporal_ot_rewards(c[b, :mm, :nn], mask_k=3, return_assignment=True)[0]
        torch.testing.assert_close(got[b, :mm], want, rtol=0, atol=1e-12)
        assert (got[b, mm:] == 0).all()
