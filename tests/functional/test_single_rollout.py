"""ORCA's forward of one rollout (the anti-diagonal kernels, hard and smooth): the same values
as the kernels give that rollout inside a batch, bit for bit (and, hard, as the torch column
scan), and the float64 loop's to rounding, on random shapes, lengths, dtypes, exact zeros
and non-finite costs."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from orca_torch.functional import _native, orca_rewards, value_checks
from orca_torch.testing.reference import orca_log_reference

pytestmark = pytest.mark.skipif(not _native.available(), reason="native kernels unavailable")


def _bits(x):
    """The bit patterns of a float tensor (NaN payloads and the sign of zero included)."""
    return x.contiguous().view(torch.int32 if x.dtype is torch.float32 else torch.int64).tolist()


def _batched(cost, **kw):
    """The rollout's rewards computed inside a batch of 3 (the lane kernel)."""
    other = torch.rand((2, *cost.shape[-2:]), dtype=cost.dtype)
    batch = torch.cat([cost.reshape(1, *cost.shape[-2:]), other])
    lens = {k: torch.cat([v.reshape(1), torch.full((2,), int(v.reshape(-1)[0]))])
            for k, v in kw.items() if k.endswith("lengths")}
    rest = {k: v for k, v in kw.items() if not k.endswith("lengths")}
    return orca_rewards(batch, **lens, **rest)[:1]


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_one_rollout_equals_the_lane_kernel_and_the_loop(dtype):
    rng = np.random.default_rng(0)
    for _ in range(40):
        T, N = int(rng.integers(1, 40)), int(rng.integers(1, 40))
        gamma, tau = float(rng.choice([0.05, 0.1, 1.0])), float(rng.choice([0.5, 1.0, 3.0]))
        cost = torch.from_numpy(rng.random((1, T, N)) * 3).to(dtype)
        for log in (True, False):
            one = orca_rewards(cost, smooth=gamma, tau=tau, log=log)
            assert one.shape == (1, T)
            assert torch.equal(one, _batched(cost, smooth=gamma, tau=tau, log=log))
        ref = orca_log_reference(cost[0].double().numpy(), tau, smooth=gamma)[:, -1]
        tol = 1e-9 if dtype is torch.float64 else 2e-4 * max(1.0, float(np.abs(ref).max()))
        np.testing.assert_allclose(orca_rewards(cost, smooth=gamma, tau=tau, log=True)[0]
                                   .double().numpy(), ref, rtol=0, atol=tol)


def test_one_rollout_with_lengths_and_any_leading_ones():
    rng = np.random.default_rng(1)
    for _ in range(20):
        T, N = int(rng.integers(2, 30)), int(rng.integers(2, 30))
        tl, nl = int(rng.integers(1, T + 1)), int(rng.integers(1, N + 1))
        cost = torch.rand(1, T, N)
        kw = dict(smooth=0.1, log=True, learner_lengths=torch.tensor([tl]),
                  demo_lengths=torch.tensor([nl]))
        one = orca_rewards(cost, **kw)
        assert torch.equal(one, _batched(cost, **kw))
        assert torch.isneginf(one[0, tl:]).all()
        ref = orca_log_reference(cost[0, :tl, :nl].double().numpy(), 1.0, smooth=0.1)[:, -1]
        np.testing.assert_allclose(one[0, :tl].double().numpy(), ref, rtol=0, atol=2e-4)
    cost = torch.rand(1, 1, 7, 5)
    assert torch.equal(orca_rewards(cost, smooth=0.1)[0, 0], orca_rewards(cost[0, 0], smooth=0.1))


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
def test_non_finite_costs_of_one_rollout_act_as_in_a_batch(bad):
    cost = torch.rand(1, 9, 6)
    cost[0, 4, 2] = bad
    with value_checks(False):
        one = orca_rewards(cost, smooth=0.1, log=True)
        assert torch.equal(one.isnan(), _batched(cost, smooth=0.1, log=True).isnan())
        np.testing.assert_array_equal(one.numpy(), _batched(cost, smooth=0.1, log=True).numpy())
    with pytest.raises(ValueError, match="Costs must be finite"):  # the checks: one rule
        orca_rewards(cost, smooth=0.1, log=True)


def test_the_kernel_refuses_lengths_outside_the_cost():
    cost, out = torch.rand(1, 4, 3), torch.empty(1, 4)
    fn = _native._load().orca_smooth_fwd_wave_f32_small
    for T, N, tl, nl in [(4, 3, 5, 3), (4, 3, 4, 0), (4, 3, 0, 3)]:
        assert fn(cost.data_ptr(), T, N, tl, nl, 1.0, 0.1, out.data_ptr(), 0) == 3


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_hard_forward_of_one_rollout_equals_the_batch_and_the_torch_scan(dtype):
    rng = np.random.default_rng(2)
    for _ in range(40):
        T, N = int(rng.integers(1, 40)), int(rng.integers(1, 40))
        cost = torch.from_numpy(rng.random((1, T, N)) * 3).to(dtype)
        cost[cost < 0.3] = 0.0  # exact zeros: -0.0 log probabilities, ties
        tl, nl = int(rng.integers(1, T + 1)), int(rng.integers(1, N + 1))
        for kw in ({}, {"learner_lengths": torch.tensor([tl]),
                        "demo_lengths": torch.tensor([nl])}):
            one = orca_rewards(cost, log=True, **kw)
            assert torch.equal(one, _batched(cost, log=True, **kw))
            assert torch.equal(one, orca_rewards(cost, log=True, backend="torch", **kw))
            assert torch.equal(orca_rewards(cost, **kw), _batched(cost, **kw))
        ref = orca_log_reference(cost[0].double().numpy(), 1.0)[:, -1]
        np.testing.assert_allclose(orca_rewards(cost, log=True)[0].double().numpy(), ref,
                                   rtol=0, atol=1e-4 if dtype is torch.float32 else 1e-10)


def test_hard_forward_of_one_rollout_with_an_infinite_cost_is_the_batchs():
    cost = torch.rand(1, 9, 6)
    cost[0, 3, 1] = math.inf  # probability 0 through the recursion
    with value_checks(False):
        one = orca_rewards(cost, log=True)
        assert torch.equal(one, _batched(cost, log=True))
        cost[0, 3, 1] = math.nan
        assert torch.isnan(orca_rewards(cost, log=True)).all()


def test_a_demo_much_longer_than_the_rollout_goes_to_the_batched_kernels():
    for T, N in [(2, 400), (1, 3000)]:
        cost = torch.rand(1, T, N)
        for smooth in (0.0, 0.1):
            one = orca_rewards(cost, smooth=smooth, log=True)
            assert torch.equal(one, _batched(cost, smooth=smooth, log=True))


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_hard_forward_of_long_rollouts_equals_the_batch_and_the_torch_scan(dtype):
    """Rollouts of 16 rows and more: float32 on AVX2 takes the strip kernel (32 rows a
    strip), so partial strips, one column, demos longer and shorter than a strip, ties."""
    rng = np.random.default_rng(3)
    shapes = [(16, 2), (31, 5), (32, 33), (33, 64), (125, 50), (64, 1), (150, 120), (40, 300)]
    shapes += [(int(rng.integers(16, 160)), int(rng.integers(1, 130))) for _ in range(20)]
    for T, N in shapes:
        cost = torch.from_numpy(rng.random((1, T, N)) * 3).to(dtype)
        if rng.random() < 0.5:
            cost = cost.round()  # integer costs: many ties, exact zeros
        tau = float(rng.choice([0.37, 1.0]))
        tl, nl = int(rng.integers(16, T + 1)), int(rng.integers(1, N + 1))
        for kw in ({}, {"learner_lengths": torch.tensor([tl]),
                        "demo_lengths": torch.tensor([nl])}):
            one = orca_rewards(cost, tau=tau, log=True, **kw)
            # bit for bit, the sign of zero too (torch.equal has -0.0 == 0.0)
            assert _bits(one) == _bits(_batched(cost, tau=tau, log=True, **kw)), (T, N, kw)
            assert _bits(one) == _bits(orca_rewards(cost, tau=tau, log=True, backend="torch",
                                                    **kw)), (T, N, kw)
        ref = orca_log_reference(cost[0].double().numpy(), tau)[:, -1]
        np.testing.assert_allclose(orca_rewards(cost, tau=tau, log=True)[0].double().numpy(),
                                   ref, rtol=0, atol=1e-4 * max(1.0, float(np.abs(ref).max()))
                                   if dtype is torch.float32 else 1e-9)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_smooth_forward_of_long_rollouts_equals_the_lane_kernel_and_the_loop(dtype):
    """Long rollouts through the smooth diagonal kernel: a demo of one or two frames, demos
    longer and shorter than the rollout, exact zeros."""
    rng = np.random.default_rng(4)
    shapes = [(32, 2), (33, 5), (64, 1), (125, 50), (40, 200), (97, 31)]
    shapes += [(int(rng.integers(32, 150)), int(rng.integers(1, 100))) for _ in range(12)]
    for T, N in shapes:
        cost = torch.from_numpy(rng.random((1, T, N)) * 3).to(dtype)
        cost[cost < 0.2] = 0.0
        gamma, tau = float(rng.choice([0.05, 0.1, 1.0])), float(rng.choice([0.5, 1.0]))
        tl, nl = int(rng.integers(32, T + 1)), int(rng.integers(1, N + 1))
        for kw in ({}, {"learner_lengths": torch.tensor([tl]),
                        "demo_lengths": torch.tensor([nl])}):
            one = orca_rewards(cost, smooth=gamma, tau=tau, log=True, **kw)
            assert _bits(one) == _bits(_batched(cost, smooth=gamma, tau=tau, log=True, **kw)), (
                T, N, kw)
        ref = orca_log_reference(cost[0].double().numpy(), tau, smooth=gamma)[:, -1]
        tol = 1e-9 if dtype is torch.float64 else 2e-4 * max(1.0, float(np.abs(ref).max()))
        np.testing.assert_allclose(orca_rewards(cost, smooth=gamma, tau=tau, log=True)[0]
                                   .double().numpy(), ref, rtol=0, atol=tol)


# ---------------------------------------------------------------- smooth gradient of one rollout
def _smooth_grad_loop(cost: np.ndarray, tau: float, gamma: float, g: np.ndarray) -> np.ndarray:
    """d sum_t g[t] log r_t / d cost, by a float64 Python loop: ORCA_SPEC's recursion in log
    space with max -> gamma-log-sum-exp, run forward, then its adjoint backwards."""
    T, N = cost.shape
    lp = -cost / tau
    L = np.full((T, N), -math.inf)
    wa = np.zeros((T, N))  # d L[t, j] / d (the term from row t-1), and wb for the other
    wb = np.zeros((T, N))
    for t in range(T):
        for j in range(N):
            up = L[t - 1, j] if t > 0 else -math.inf
            if N == 1:
                L[t, j], wb[t, j] = lp[t, 0], 1.0
            elif j == N - 1:
                L[t, j], wb[t, j] = L[t, j - 1] + lp[t, j], 1.0
            else:
                new = lp[t, 0] if j == 0 else L[t, j - 1] + lp[t, j]
                m = max(up, new)
                ea, eb = math.exp((up - m) / gamma), math.exp((new - m) / gamma)
                L[t, j] = m + gamma * math.log(ea + eb)
                wa[t, j], wb[t, j] = ea / (ea + eb), eb / (ea + eb)
    G = np.zeros((T, N))  # d loss / d L
    dlp = np.zeros((T, N))
    for t in reversed(range(T)):
        for j in reversed(range(N)):
            G[t, j] += g[t] if j == N - 1 else 0.0
            if t > 0 and N > 1 and j < N - 1:
                G[t - 1, j] += G[t, j] * wa[t, j]
            dlp[t, j] += G[t, j] * wb[t, j]
            if j > 0:
                G[t, j - 1] += G[t, j] * wb[t, j]
    return -dlp / tau


def test_the_smooth_gradient_loop_is_the_finite_differences_of_the_loop():
    rng = np.random.default_rng(5)
    for T, N in [(5, 4), (3, 1), (4, 2), (1, 3)]:
        cost, g = rng.random((T, N)) * 2, rng.standard_normal(T)
        def loss(c, g=g):
            return float(g @ orca_log_reference(c, 0.7, smooth=0.3)[:, -1])
        fd = np.zeros_like(cost)
        for idx in np.ndindex(T, N):
            e = np.zeros_like(cost)
            e[idx] = 1e-6
            fd[idx] = (loss(cost + e) - loss(cost - e)) / 2e-6
        np.testing.assert_allclose(_smooth_grad_loop(cost, 0.7, 0.3, g), fd, atol=1e-6)


def _one_and_batched_grads(cost, g, **kw):
    one = cost.clone().requires_grad_(True)
    r1 = orca_rewards(one, log=True, **kw)
    (r1 * g).sum().backward()
    other = torch.rand((2, *cost.shape[-2:]), dtype=cost.dtype)
    batch = torch.cat([cost.reshape(1, *cost.shape[-2:]), other]).requires_grad_(True)
    lens = {k: torch.cat([v.reshape(1), v.reshape(1).expand(2)])
            for k, v in kw.items() if k.endswith("lengths")}
    rest = {k: v for k, v in kw.items() if not k.endswith("lengths")}
    rb = orca_rewards(batch, log=True, **lens, **rest)
    (rb[:1] * g.reshape(1, -1)).sum().backward()
    return (r1, one.grad), (rb[:1], batch.grad[:1])


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_smooth_gradient_of_one_rollout_equals_the_lane_kernel_and_the_loop(dtype):
    """One rollout's smooth forward+backward (the anti-diagonal kernels keeping each cell's
    weight): the lane kernel's bits, the sign of zero included, on random shapes, lengths and
    upstream gradients with -0.0 entries; and the float64 loop's gradient to rounding."""
    rng = np.random.default_rng(6)
    shapes = [(int(rng.integers(1, 40)), int(rng.integers(2, 40))) for _ in range(40)]
    shapes += [(125, 50), (64, 2), (33, 97)]
    for k, (T, N) in enumerate(shapes):
        cost = torch.from_numpy(rng.random((1, T, N)) * 3).to(dtype)
        cost[cost < 0.2] = 0.0
        gamma, tau = float(rng.choice([0.05, 0.1, 1.0])), float(rng.choice([0.5, 1.0, 3.0]))
        g = torch.from_numpy(rng.standard_normal((1, T))).to(dtype)
        g[0, ::3] = -0.0
        kw = dict(smooth=gamma, tau=tau)
        if k % 2:
            kw.update(learner_lengths=torch.tensor([int(rng.integers(1, T + 1))]),
                      demo_lengths=torch.tensor([int(rng.integers(2, N + 1))]))
        # the case takes the one-rollout kernels (2-D saved weights), not the lane kernels
        _, saved, _ = _native.orca_smooth_wave(cost.reshape(1, T, N), tau, gamma,
                                               kw.get("demo_lengths"),
                                               kw.get("learner_lengths"), want_exp=False,
                                               keep=True)
        assert saved.dim() == 2
        (r1, g1), (rb, gb) = _one_and_batched_grads(cost, g, **kw)
        assert _bits(r1) == _bits(rb), (T, N)
        assert _bits(g1) == _bits(gb), (T, N, kw)
        tl = int(kw.get("learner_lengths", torch.tensor([T]))[0])
        nl = int(kw.get("demo_lengths", torch.tensor([N]))[0])
        ref = _smooth_grad_loop(cost[0, :tl, :nl].double().numpy(), tau, gamma,
                                g[0, :tl].double().numpy())
        tol = 1e-9 if dtype is torch.float64 else 1e-4 * max(1.0, float(np.abs(ref).max()))
        np.testing.assert_allclose(g1[0, :tl, :nl].double().numpy(), ref, rtol=0, atol=tol)
        assert (g1[0, tl:] == 0).all() and (g1[0, :tl, nl:] == 0).all()


def test_smooth_gradient_of_one_rollout_in_the_lane_kernels_cases():
    """What the one-rollout kernels hand to the lane kernels (a non-finite cost with the
    value checks off, a demo far longer than the rollout, a demo of one frame) gives the
    lane kernel's values."""
    g = torch.randn(1, 9)
    cost = torch.rand(1, 9, 6)
    cost[0, 4, 2] = math.inf
    with value_checks(False):
        (r1, g1), (rb, gb) = _one_and_batched_grads(cost, g, smooth=0.1)
        np.testing.assert_array_equal(r1.detach().numpy(), rb.detach().numpy())
        np.testing.assert_array_equal(g1.numpy(), gb.numpy())
    for shape in [(2, 400), (9, 1)]:
        cost = torch.rand(1, *shape)
        (r1, g1), (rb, gb) = _one_and_batched_grads(cost, torch.randn(1, shape[0]), smooth=0.1)
        assert _bits(r1) == _bits(rb) and _bits(g1) == _bits(gb)
        _, saved, _ = _native.orca_smooth_wave(cost, 1.0, 0.1, None, None, want_exp=False,
                                               keep=True)
        assert saved.dim() == 1  # the lane kernels' checkpoints


def test_one_rollout_smooth_checkpoints_are_few_and_small():
    """About sqrt(D) of the D anti-diagonals are kept, at most one byte per cost entry."""
    for T, N, elem in [(125, 50, 4), (1, 2, 8), (3, 200, 4), (500, 500, 8), (2, 2, 8)]:
        K, count = _native._wave_layout(T, N, T, N, elem)
        D = T + N - 2
        assert 1 <= K <= D and count == -(-D // K) - 1
        assert count * (N - 1) * elem <= T * N
        assert count <= math.isqrt(D) + 1

def test_the_one_rollout_smooth_backward_refuses_bad_arguments():
    lib = _native._load()
    cost, ck, gin, grad = torch.rand(4, 4), torch.rand(6, 3), torch.rand(4), torch.empty(4, 4)
    fn = lib.orca_smooth_bwd_wave_f32_small
    for T, N, tl, nl, K in [(4, 4, 5, 4, 2), (4, 4, 4, 1, 2), (4, 4, 0, 4, 2), (4, 4, 4, 5, 2),
                            (4, 4, 4, 4, 0)]:
        assert fn(cost.data_ptr(), T, N, tl, nl, 1.0, 0.1, ck.data_ptr(), K, gin.data_ptr(),
                  grad.data_ptr()) == 3
    assert fn(cost.data_ptr(), 4, 4, 4, 4, 1.0, 0.1, None, 2, gin.data_ptr(),
              grad.data_ptr()) == 3  # several segments and no checkpoints
    keep = lib.orca_smooth_fwd_wave_keep_f32_small
    assert keep(cost.data_ptr(), 4, 4, 4, 4, 1.0, 0.1, gin.data_ptr(), None, 2) == 3
    assert keep(cost.data_ptr(), 4, 4, 4, 4, 1.0, 0.1, gin.data_ptr(), ck.data_ptr(), 0) == 3


def _cpu_has(*flags: str) -> bool:
    """Whether /proc/cpuinfo lists every flag (False where there is no /proc/cpuinfo)."""
    try:
        text = open("/proc/cpuinfo").read()
    except OSError:
        return False
    have = next((line.split(":", 1)[1].split() for line in text.splitlines()
                 if line.startswith("flags")), [])
    return all(f in have for f in flags)


@pytest.mark.parametrize("march,flags", [("x86-64-v3", ("avx2", "fma")), ("x86-64", ())])
def test_one_rollout_smooth_in_other_builds_equals_their_lane_kernel(march, flags, tmp_path):
    """The float32 one-rollout smooth forward and gradient take the explicit-vector diagonals
    (sm_diags_v_) with AVX2 and FMA, 8 lanes without AVX-512, and the compiler's loop without
    AVX2: this module's bit-for-bit tests, rerun in a process built for each."""
    import os
    import platform
    import subprocess
    import sys

    # (an x86-64 -march: on another architecture the build itself would fail)
    if platform.machine().lower() not in ("x86_64", "amd64") or not _cpu_has(*flags):
        pytest.skip(f"this CPU cannot run a -march={march} build")
    tests = [f"{__file__}::{name}[dtype0]" for name in (
        "test_one_rollout_equals_the_lane_kernel_and_the_loop",
        "test_smooth_forward_of_long_rollouts_equals_the_lane_kernel_and_the_loop",
        "test_smooth_gradient_of_one_rollout_equals_the_lane_kernel_and_the_loop")]
    script = ("import sys, pytest\nfrom orca_torch.functional import _native\n"
              "print('BUILD', _native.info().build)\n"
              f"sys.exit(pytest.main(['-q', '-p', 'no:cacheprovider', *{tests!r}]))\n")
    env = dict(os.environ, ORCA_TORCH_MARCH=march, ORCA_TORCH_CACHE=str(tmp_path))
    proc = subprocess.run([sys.executable, "-c", script], env=env, capture_output=True,
                          text=True, timeout=600)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    assert f"-march={march} " in proc.stdout, proc.stdout[:500]  # not the portable fallback
    assert "3 passed" in proc.stdout
