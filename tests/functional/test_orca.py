"""ORCA core: exactness against the float64 loop reference, batching, ragged demos,
streaming, log space, smooth variant and gradients."""

from __future__ import annotations

import math
import warnings

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from orca_torch.functional import (
    _native,
    orca_coverage,
    orca_rewards,
    orca_stream_init,
    orca_stream_step,
    value_checks,
)
from orca_torch.testing.reference import orca_log_reference, orca_reference

DEVICES = ["cpu"] + (["cuda"] if torch.cuda.is_available() else [])
# the native kernel only runs on CPU; "auto" picks it there, "torch" forces the fallback
BACKENDS = ["torch", "native"] if _native.available() else ["torch"]

SHAPES = [
    (1, 1), (1, 5), (5, 1), (2, 2), (1, 2), (2, 1), (3, 7), (7, 3), (12, 12), (40, 9), (9, 40)
]
TAUS = [0.3, 1.0, 4.0]


def _cost(*shape, seed=0, dtype=torch.float64, device="cpu", scale=2.0):
    g = torch.Generator().manual_seed(seed)
    return (torch.rand(*shape, generator=g, dtype=torch.float64) * scale).to(dtype).to(device)


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("shape", SHAPES)
@pytest.mark.parametrize("tau", TAUS)
def test_matches_float64_loop_reference(shape, tau, backend):
    cost = _cost(*shape, seed=hash((shape, tau)) % 1000)
    ref, ref_cov = orca_reference(cost.numpy(), tau)
    got = orca_rewards(cost, tau=tau, backend=backend)
    assert got.dtype == torch.float64
    assert np.abs(got.numpy() - ref).max() <= 1e-10
    got_cov = orca_coverage(cost, tau=tau).exp()
    assert np.abs(got_cov.numpy() - ref_cov).max() <= 1e-10


@pytest.mark.parametrize("backend", BACKENDS)
def test_many_random_shapes_against_reference(backend):
    rng = np.random.default_rng(1)
    for _ in range(40):
        T, N = (int(v) for v in rng.integers(1, 25, size=2))
        tau = float(rng.choice([0.1, 0.5, 1.0, 3.0]))
        cost = torch.from_numpy(rng.random((T, N)) * 3)
        ref, _ = orca_reference(cost.numpy(), tau)
        got = orca_rewards(cost, tau=tau, backend=backend).numpy()
        assert np.abs(got - ref).max() <= 1e-10, (T, N, tau)


def test_boundary_rules_by_hand():
    # N = 1: the reward is P[t, 0], not accumulated
    c = torch.tensor([[0.0], [1.0], [0.5]], dtype=torch.float64)
    assert torch.allclose(orca_rewards(c), torch.exp(-c[:, 0]))
    # N = 2: cov[t, 0] accumulates, the last column does not
    c = torch.tensor([[0.0, 5.0], [3.0, 0.0], [4.0, 4.0]], dtype=torch.float64)
    c0 = torch.exp(-c[:, 0]).cummax(0).values
    assert torch.allclose(orca_rewards(c), c0 * torch.exp(-c[:, 1]))
    # first row is a product of the probabilities
    c = torch.tensor([[0.1, 0.2, 0.3]], dtype=torch.float64)
    assert torch.allclose(orca_rewards(c), torch.exp(-c.sum(-1)))


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_batched_equals_per_sample(backend, dtype):
    cost = _cost(3, 4, 11, 6, seed=3, dtype=dtype)
    got = orca_rewards(cost, tau=0.7, backend=backend)
    assert got.shape == (3, 4, 11) and got.dtype == dtype
    for b in range(3):
        for d in range(4):
            one = orca_rewards(cost[b, d], tau=0.7, backend="torch")
            torch.testing.assert_close(got[b, d], one)


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("backend", BACKENDS)
def test_ragged_demos_equal_unpadded(device, backend):
    if device != "cpu" and backend == "native":
        pytest.skip("the native kernel is CPU only")
    B, D, T, N = 2, 4, 9, 7
    lengths = torch.tensor([7, 1, 2, 5], device=device)
    cost = _cost(B, D, T, N, seed=4, device=device)
    # whatever the padding holds must not matter
    cols = torch.arange(N, device=device)
    padded = cost.masked_fill(cols >= lengths[:, None, None], math.nan)
    got = orca_rewards(padded, demo_lengths=lengths, backend=backend)
    got_cov = orca_coverage(padded, demo_lengths=lengths)
    for b in range(B):
        for d in range(D):
            n = int(lengths[d])
            want = orca_rewards(cost[b, d, :, :n])
            torch.testing.assert_close(got[b, d], want)
            torch.testing.assert_close(got_cov[b, d, :, :n], orca_coverage(cost[b, d, :, :n]))
            assert torch.isneginf(got_cov[b, d, :, n:]).all()


@pytest.mark.parametrize("backend", BACKENDS)
def test_learner_lengths_mask_padded_steps(backend):
    cost = _cost(3, 10, 5, seed=5)
    t_len = torch.tensor([10, 4, 1])
    padded = cost.masked_fill(torch.arange(10)[None, :, None] >= t_len[:, None, None], math.nan)
    got = orca_rewards(padded, learner_lengths=t_len, backend=backend)
    full = orca_rewards(cost)
    for b, n in enumerate(t_len.tolist()):
        torch.testing.assert_close(got[b, :n], full[b, :n])
        assert (got[b, n:] == 0).all()
    logs = orca_rewards(padded, learner_lengths=t_len, log=True, backend=backend)
    assert torch.isneginf(logs[1, 4:]).all()


def test_lengths_broadcast_over_leading_dims():
    cost = _cost(2, 3, 6, 5, seed=6)
    lengths = torch.tensor([5, 3, 2])  # (D,) broadcasts over B
    got = orca_rewards(cost, demo_lengths=lengths)
    for d, n in enumerate(lengths.tolist()):
        torch.testing.assert_close(got[:, d], orca_rewards(cost[:, d, :, :n]))
    # a Python int and a list work too
    torch.testing.assert_close(orca_rewards(cost, demo_lengths=3), orca_rewards(cost[..., :3]))
    torch.testing.assert_close(orca_rewards(cost, demo_lengths=[5, 3, 2]), got)


@pytest.mark.parametrize("smooth", [0.0, 0.2])
@pytest.mark.parametrize("shape", [(1, 1), (4, 1), (6, 2), (3, 8), (17, 5)])
def test_streaming_equals_offline(shape, smooth):
    cost = _cost(2, 3, *shape, seed=7)
    T = shape[0]
    state, rewards = None, []
    for t in range(T):
        r, state = orca_stream_step(state, cost[..., t, :], tau=0.5, smooth=smooth)
        assert state.shape == (2, 3, shape[1] - 1)
        rewards.append(r)
    offline = orca_rewards(cost, tau=0.5, smooth=smooth)
    torch.testing.assert_close(torch.stack(rewards, -1), offline, rtol=1e-12, atol=1e-14)


def test_streaming_ragged_and_float32_and_reset():
    lengths = torch.tensor([6, 2, 1])
    cost = _cost(3, 12, 6, seed=8, dtype=torch.float32)
    state, logs = None, []
    for t in range(12):
        r, state = orca_stream_step(state, cost[:, t], tau=0.2, demo_lengths=lengths, log=True)
        assert r.dtype == torch.float32
        logs.append(r)
    offline = orca_rewards(cost.double(), tau=0.2, demo_lengths=lengths, log=True)
    torch.testing.assert_close(torch.stack(logs, -1).double(), offline, rtol=1e-6, atol=1e-5)
    # a reset of env 1 only: its state restarts, the others carry on
    fresh = orca_stream_init((3,), 6)
    state[1] = fresh[1]
    r, _ = orca_stream_step(state, cost[:, 0], tau=0.2, demo_lengths=lengths, log=True)
    torch.testing.assert_close(r[1].double(), offline[1, 0], rtol=1e-6, atol=1e-5)


def test_log_space_is_finite_where_probabilities_underflow():
    cost = _cost(200, 200, seed=9)
    logr = orca_rewards(cost, tau=0.05, log=True)
    assert torch.isfinite(logr).all()
    L_ref = orca_log_reference(cost.numpy(), 0.05)
    assert np.abs(logr.numpy() - L_ref[:, -1]).max() <= 1e-8
    # in probability space the same rewards underflow to exactly 0
    assert (orca_rewards(cost, tau=0.05) == 0).all()
    # float32 stays finite as well
    assert torch.isfinite(orca_rewards(cost.float(), tau=0.05, log=True)).all()


def test_log_equals_log_of_reference_where_no_underflow():
    cost = _cost(15, 10, seed=10)
    ref, _ = orca_reference(cost.numpy(), 1.0)
    np.testing.assert_allclose(orca_rewards(cost, log=True).numpy(), np.log(ref), rtol=1e-12)


@pytest.mark.parametrize("shape", [(1, 1), (3, 1), (1, 4), (5, 4), (9, 13)])
def test_smooth_matches_loop_reference(shape):
    cost = _cost(*shape, seed=11)
    L_ref = orca_log_reference(cost.numpy(), 0.5, smooth=0.3)
    got = orca_coverage(cost, tau=0.5, smooth=0.3).numpy()
    assert np.abs(got - L_ref).max() <= 1e-10
    got_r = orca_rewards(cost, tau=0.5, smooth=0.3, log=True).numpy()
    assert np.abs(got_r - L_ref[:, -1]).max() <= 1e-10


def test_smooth_tends_to_hard_and_bounds_it_from_above():
    cost = _cost(20, 15, seed=12)
    hard = orca_rewards(cost, log=True)
    previous_gap = math.inf
    for gamma in [1.0, 0.1, 0.01, 0.001]:
        soft = orca_rewards(cost, smooth=gamma, log=True)
        gap = (soft - hard).abs().max().item()
        assert (soft >= hard - 1e-12).all()
        assert gap < previous_gap
        previous_gap = gap
    assert previous_gap < 0.02


def test_smooth_gradcheck():
    cost = _cost(2, 5, 4, seed=13).requires_grad_()
    assert torch.autograd.gradcheck(
        lambda c: orca_rewards(c, tau=0.7, smooth=0.25, log=True), (cost,)
    )
    assert torch.autograd.gradcheck(lambda c: orca_rewards(c, tau=0.7, smooth=0.25), (cost,))
    lengths = torch.tensor([4, 2])
    assert torch.autograd.gradcheck(
        lambda c: orca_rewards(c, smooth=0.4, demo_lengths=lengths, log=True), (cost,)
    )


def test_hard_gradients_equal_finite_differences():
    cost = _cost(6, 5, seed=14).requires_grad_()
    r = orca_rewards(cost, tau=0.5, log=True)  # grad -> torch path automatically
    (grad,) = torch.autograd.grad(r.sum(), cost)
    eps = 1e-6
    fd = torch.zeros_like(cost)
    with torch.no_grad():
        for t in range(6):
            for j in range(5):
                e = torch.zeros_like(cost)
                e[t, j] = eps
                up = orca_rewards(cost + e, tau=0.5, log=True).sum()
                dn = orca_rewards(cost - e, tau=0.5, log=True).sum()
                fd[t, j] = (up - dn) / (2 * eps)
    torch.testing.assert_close(grad, fd, atol=1e-6, rtol=1e-6)
    assert grad.abs().sum() > 0


def test_half_and_bfloat16_are_computed_in_float32():
    cost = _cost(4, 9, 6, seed=15, dtype=torch.float32)
    for dtype in (torch.float16, torch.bfloat16):
        half = cost.to(dtype)
        want = orca_rewards(half.float(), log=True)
        # log rewards come back in float32 (float16 ends at -65504), probabilities in kind
        got = orca_rewards(half, log=True)
        assert got.dtype == torch.float32
        torch.testing.assert_close(got, want, atol=0, rtol=0)
        probs = orca_rewards(half)
        assert probs.dtype == dtype
        torch.testing.assert_close(probs.float(), want.exp(), atol=1e-3, rtol=1e-2)
        assert orca_coverage(half).dtype == torch.float32


def test_float16_log_rewards_below_its_range_stay_finite():
    # 60 demo frames at cost 20 / tau 0.01: log rewards near -1.2e5, under float16's -65504
    cost = torch.full((3, 60), 20.0, dtype=torch.float16)
    logr = orca_rewards(cost, tau=0.01, log=True)
    assert logr.dtype == torch.float32 and torch.isfinite(logr).all()
    assert float(logr.min()) < -65504
    torch.testing.assert_close(logr, orca_rewards(cost.float(), tau=0.01, log=True))
    r, _ = orca_stream_step(None, cost[0], tau=0.01, log=True)
    assert r.dtype == torch.float32 and float(r) < -65504


def test_return_assignment_gives_coverage():
    cost = _cost(2, 7, 4, seed=16)
    r, cov = orca_rewards(cost, return_assignment=True)
    assert cov.shape == (2, 7, 4)
    torch.testing.assert_close(cov[..., -1], r)
    torch.testing.assert_close(cov, orca_coverage(cost).exp())


@pytest.mark.parametrize("device", DEVICES)
def test_auto_backend_handles_grad_and_smooth(device):
    cost = _cost(3, 8, 5, seed=17, device=device)
    a = orca_rewards(cost)
    b = orca_rewards(cost, backend="torch")
    torch.testing.assert_close(a, b)
    c = cost.clone().requires_grad_()
    orca_rewards(c).sum().backward()
    assert c.grad is not None and torch.isfinite(c.grad).all()
    if device == "cpu" and _native.available():
        # the native kernels run smooth and gradients too
        torch.testing.assert_close(
            orca_rewards(cost, smooth=0.1, backend="native"),
            orca_rewards(cost, smooth=0.1, backend="torch"),
        )
    if device == "cpu":
        with pytest.raises(ValueError, match="backend='triton' cannot be used because"):
            with pytest.MonkeyPatch.context() as mp:
                mp.delenv("TRITON_INTERPRET", raising=False)
                orca_rewards(cost, backend="triton")
        with pytest.raises(ValueError, match="backend must be one of"):
            orca_rewards(cost, backend="cuda")


def test_native_and_torch_agree_on_random_ragged_batches():
    if not _native.available():
        pytest.skip(f"native kernel unavailable: {_native.unavailable_reason()}")
    rng = np.random.default_rng(18)
    for dtype in (torch.float32, torch.float64):
        for _ in range(10):
            M = int(rng.integers(1, 70))  # crosses the 16/32-lane block size
            T, N = (int(v) for v in rng.integers(1, 30, size=2))
            cost = torch.from_numpy(rng.random((M, T, N)) * 2).to(dtype)
            n = torch.from_numpy(rng.integers(1, N + 1, size=M))
            t = torch.from_numpy(rng.integers(1, T + 1, size=M))
            for kw in ({}, {"demo_lengths": n}, {"learner_lengths": t},
                       {"demo_lengths": n, "learner_lengths": t}):
                a = orca_rewards(cost, tau=0.4, log=True, backend="native", **kw)
                b = orca_rewards(cost, tau=0.4, log=True, backend="torch", **kw)
                tol = 0 if dtype == torch.float64 else 1e-4
                torch.testing.assert_close(a, b, atol=tol, rtol=tol)


@pytest.mark.parametrize("backend", BACKENDS)
def test_value_checks_can_be_disabled(backend):
    cost = _cost(2, 6, 4, seed=19)
    cost[1, 2, 1] = math.nan  # an accumulated column: every later reward of problem 1 uses it
    with pytest.raises(ValueError, match="cost contains NaN"):
        orca_rewards(cost, backend=backend)
    with value_checks(False):  # no scan, no error: but never a number made from a NaN
        r = orca_rewards(cost, backend=backend)
    assert torch.isnan(r[1, 2:]).all()
    # the length bounds stay checked: kernels index memory with them
    with value_checks(False), pytest.raises(ValueError, match=r"demo_lengths must lie in"):
        orca_rewards(cost, demo_lengths=torch.tensor([4, 5]), backend=backend)


# ------------------------------------------------------------------ in-order beats the rest
def _line_demo(N: int) -> torch.Tensor:
    return torch.linspace(0.0, 1.0, N, dtype=torch.float64)[:, None] * N  # unit spacing


@settings(max_examples=60, deadline=None)
@given(
    N=st.integers(3, 10),
    repeats=st.lists(st.integers(1, 5), min_size=10, max_size=10),
)
def test_in_order_beats_reversed_and_stopped_halfway(N, repeats):
    demo = _line_demo(N)  # (N, 1)
    # the learner visits every subgoal in order, each for 1-5 frames: any speed profile
    idx = [j for j in range(N) for _ in range(repeats[j])]
    in_order = demo[idx]
    reversed_ = demo[idx[::-1]]
    half = [min(i, (N - 1) // 2) for i in idx]
    stopped = demo[half]
    def total(x):
        cost = torch.cdist(x, demo)
        return orca_rewards(cost, tau=0.2).sum().item()
    good = total(in_order)
    assert good > total(reversed_)
    assert good > total(stopped)


def test_torch_compile_fullgraph_matches_eager():
    # value checks read tensor values (a graph break), so compiled pipelines turn them off
    cost = _cost(3, 6, 4, seed=20, dtype=torch.float32)

    def f(c):
        return orca_rewards(c, tau=0.5, log=True), orca_rewards(c, smooth=0.1, log=True)

    with value_checks(False):
        compiled = torch.compile(f, fullgraph=True)
        hard, soft = compiled(cost)
    want_hard, want_soft = f(cost)
    torch.testing.assert_close(hard, want_hard)
    torch.testing.assert_close(soft, want_soft)


def test_native_multithreaded_batches_match_torch(monkeypatch):
    """Every kernel with threads taking blocks / problems from a shared counter."""
    if not _native.available():
        pytest.skip(f"native kernel unavailable: {_native.unavailable_reason()}")
    monkeypatch.setattr(_native, "THREAD_MIN_WORK", 0)
    threads = torch.get_num_threads()
    torch.set_num_threads(max(threads, 3))
    try:
        cost = _cost(101, 30, 25, seed=21, dtype=torch.float32)  # 3 lane blocks + 5 rows
        lengths = torch.randint(1, 26, (101,), generator=torch.Generator().manual_seed(0))
        g = torch.randint(-2, 3, (101, 30), generator=torch.Generator().manual_seed(1)).float()
        for kw in ({}, {"demo_lengths": lengths}):
            ra, ga = _grads(cost, "native", g, log=True, **kw)
            rb, gb = _grads(cost, "torch", g, log=True, **kw)
            assert torch.equal(ra, rb) and torch.equal(ga, gb)
            ra, ga = _grads(cost, "native", g, log=True, smooth=0.2, **kw)
            rb, gb = _grads(cost, "torch", g, log=True, smooth=0.2, **kw)
            torch.testing.assert_close(ra, rb, rtol=1e-5, atol=1e-4)
            torch.testing.assert_close(ga, gb, rtol=1e-4, atol=1e-4)
    finally:
        torch.set_num_threads(threads)


# ------------------------------------------------------------------ native gradients
def _grads(cost, backend, g, **kw):
    c = cost.clone().requires_grad_()
    r = orca_rewards(c, backend=backend, **kw)
    r.backward(g)
    return r.detach(), c.grad


NATIVE = pytest.mark.skipif(not _native.available(), reason="native kernels unavailable")


@NATIVE
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("ties", [False, True])
def test_native_hard_gradient_equals_torch_autograd_of_the_scan(dtype, ties):
    """Bit for bit, on random and on heavily tied costs (integer costs: many equal
    entries), with integer upstream gradients (so that no sum is rounded), across the
    single-rollout rows kernel and the 16/32-lane blocks (M = 1 .. 70), ragged."""
    rng = np.random.default_rng(30 + ties)
    for M in (1, 3, 16, 31, 32, 33, 70):
        T, N = (int(v) for v in rng.integers(1, 20, size=2))
        raw = rng.integers(0, 3, size=(M, T, N)) if ties else rng.random((M, T, N)) * 2
        cost = torch.from_numpy(raw).to(dtype)
        n = torch.from_numpy(rng.integers(1, N + 1, size=M))
        t = torch.from_numpy(rng.integers(1, T + 1, size=M))
        for kw in ({}, {"demo_lengths": n, "learner_lengths": t}):
            g = torch.from_numpy(rng.integers(-2, 3, size=(M, T))).to(dtype)
            ra, ga = _grads(cost, "native", g, tau=0.5, log=True, **kw)
            rb, gb = _grads(cost, "torch", g, tau=0.5, log=True, **kw)
            assert torch.equal(ra, rb), (M, T, N, kw)
            assert torch.equal(ga, gb), (M, T, N, kw)
            # probability rewards: the same up to the rounding of exp's gradient
            g2 = torch.from_numpy(rng.random((M, T))).to(dtype)
            _, ga = _grads(cost, "native", g2, tau=0.5, **kw)
            _, gb = _grads(cost, "torch", g2, tau=0.5, **kw)
            torch.testing.assert_close(ga, gb, rtol=1e-6, atol=1e-12)


@NATIVE
def test_native_hard_gradient_breaks_ties_like_torch_cummax_by_hand():
    # two equal costs in column 0: cummax keeps the later one, so r_1 depends on c[1, 0]
    cost = torch.zeros(2, 2, dtype=torch.float64)
    _, g = _grads(cost, "native", torch.ones(2, dtype=torch.float64), log=True)
    assert torch.equal(g, -torch.ones(2, 2, dtype=torch.float64))  # not [[-2, -1], [0, -1]]
    # and a strict maximum does carry over: r_1 = lp[0, 0] + lp[1, 1]
    cost = torch.tensor([[0.0, 1.0], [3.0, 1.0]], dtype=torch.float64)
    _, g = _grads(cost, "native", torch.ones(2, dtype=torch.float64), log=True)
    assert torch.equal(g, -torch.tensor([[2.0, 1.0], [0.0, 1.0]], dtype=torch.float64))


@NATIVE
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_native_smooth_forward_and_backward_match_torch(dtype):
    rng = np.random.default_rng(31)
    for M in (1, 5, 8, 33, 64, 70):  # narrow blocks below 64 (f32) / 32 (f64), wide above
        T, N = (int(v) for v in rng.integers(1, 16, size=2))
        cost = torch.from_numpy(rng.random((M, T, N)) * 2).to(dtype)
        n = torch.from_numpy(rng.integers(1, N + 1, size=M))
        t = torch.from_numpy(rng.integers(1, T + 1, size=M))
        for kw in ({}, {"demo_lengths": n, "learner_lengths": t}):
            for gamma in (0.05, 1.0):
                g = torch.from_numpy(rng.random((M, T))).to(dtype)
                ra, ga = _grads(cost, "native", g, tau=0.7, smooth=gamma, log=True, **kw)
                # the reference: torch's scan in float64
                rb, gb = _grads(cost.double(), "torch", g.double(), tau=0.7, smooth=gamma,
                                log=True, **kw)
                tol = 1e-5 if dtype == torch.float32 else 1e-12
                ok = torch.isfinite(rb)
                err = (ra.double() - rb)[ok].abs().max() / (rb[ok].abs().max() + 1e-30)
                assert err < tol, (M, T, N, kw, gamma)
                gerr = (ga.double() - gb).abs().max() / (gb.abs().max() + 1e-30)
                assert gerr < tol, (M, T, N, kw, gamma)


@NATIVE
def test_native_smooth_matches_loop_reference():
    for shape in [(1, 1), (3, 1), (1, 4), (5, 4), (9, 13), (30, 7)]:
        cost = _cost(2, *shape, seed=32)
        got = orca_rewards(cost, tau=0.5, smooth=0.3, log=True, backend="native")
        for b in range(2):
            want = orca_log_reference(cost[b].numpy(), 0.5, smooth=0.3)[:, -1]
            assert np.abs(got[b].numpy() - want).max() <= 1e-10


@NATIVE
@pytest.mark.parametrize("smooth", [0.0, 0.2])
def test_native_gradcheck(smooth):
    cost = _cost(3, 6, 5, seed=33).requires_grad_()
    lengths = torch.tensor([5, 2, 1])
    f = lambda c: orca_rewards(c, tau=0.7, smooth=smooth, log=True, backend="native",  # noqa: E731
                               demo_lengths=lengths)
    assert torch.autograd.gradcheck(f, (cost,))


@NATIVE
@pytest.mark.parametrize("smooth", [0.0, 0.25])
def test_native_backward_keeps_at_most_one_byte_per_cell(smooth):
    """What autograd keeps for the backward: the cost (smooth) and at most one byte per cost
    entry (hard: the choices, a bit per cell in full lane blocks; smooth: checkpoints)."""
    for M, T, N in [(1, 125, 50), (37, 100, 100), (64, 60, 40)]:
        cost = torch.rand(M, T, N, requires_grad=True)
        saved: list[torch.Tensor] = []
        with torch.autograd.graph.saved_tensors_hooks(lambda x, s=saved: s.append(x) or x,
                                                      lambda x: x):
            r = orca_rewards(cost, smooth=smooth, log=True, backend="native")
        extra = sum(
            x.untyped_storage().nbytes() for x in saved
            if x.untyped_storage().data_ptr() != cost.untyped_storage().data_ptr()
        )
        assert extra <= M * T * N, (M, T, N, extra)
        r.sum().backward()  # and the backward runs from just that
        assert torch.isfinite(cost.grad).all()


# ------------------------------------------------------------------ tau, streaming, empty
@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("smooth", [0.0, 0.3])
def test_tau_that_requires_grad_gets_its_gradient(backend, smooth):
    cost = _cost(2, 5, 4, seed=34)
    tau = torch.tensor(0.7, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(
        lambda tt: orca_rewards(cost, tau=tt, smooth=smooth, log=True, backend=backend), (tau,)
    )
    r = orca_rewards(cost, tau=tau, smooth=smooth, backend=backend).sum()
    (g,) = torch.autograd.grad(r, tau)
    assert g.abs() > 0
    # streaming too, without torch's "Converting a tensor with requires_grad=True to a
    # scalar" warning (the state's check reads a detached maximum; issue 42)
    state, total = None, 0.0
    with warnings.catch_warnings():
        warnings.filterwarnings("error", message="Converting a tensor with requires_grad")
        for t in range(5):
            r_t, state = orca_stream_step(state, cost[:, t], tau=tau, smooth=smooth, log=True)
            total = total + r_t.sum()
    (gs,) = torch.autograd.grad(total, tau)
    (go,) = torch.autograd.grad(
        orca_rewards(cost, tau=tau, smooth=smooth, log=True, backend="torch").sum(), tau
    )
    torch.testing.assert_close(gs, go)


@pytest.mark.parametrize("smooth", [0.0, 0.3])
def test_streaming_gradients_are_finite_from_the_first_step_and_equal_offline(smooth):
    cost = _cost(2, 6, 5, seed=35)
    c = cost.clone().requires_grad_()
    state, rs = None, []
    for t in range(6):
        r, state = orca_stream_step(state, c[:, t], smooth=smooth, tau=0.5, log=True)
        rs.append(r)
    (g_first,) = torch.autograd.grad(rs[0].sum(), c, retain_graph=True)
    assert torch.isfinite(g_first).all()
    (g,) = torch.autograd.grad(torch.stack(rs, -1).sum(), c)
    c2 = cost.clone().requires_grad_()
    orca_rewards(c2, smooth=smooth, tau=0.5, log=True, backend="torch").sum().backward()
    torch.testing.assert_close(g, c2.grad)


def test_streaming_with_a_tiny_tau_works_in_log_space():
    cost = _cost(3, 8, 6, seed=36)
    tau = 1e-4  # log rewards near -1e4: the probabilities are 0 in any float dtype
    state, logs, probs = None, [], []
    for t in range(8):
        p, _ = orca_stream_step(state, cost[:, t], tau=tau)  # from the same state
        r, state = orca_stream_step(state, cost[:, t], tau=tau, log=True)
        logs.append(r)
        probs.append(p)
    logs = torch.stack(logs, -1)
    assert torch.isfinite(logs).all() and float(logs.max()) < -100
    torch.testing.assert_close(logs, orca_rewards(cost, tau=tau, log=True), rtol=1e-12, atol=0)
    assert (torch.stack(probs, -1) == 0).all()  # exp(-hundreds): 0, as the true value rounds


@pytest.mark.parametrize("batch", [(0,), (0, 3), (2, 0)])
@pytest.mark.parametrize("backend", BACKENDS)
def test_empty_batches_give_empty_results(batch, backend):
    cost = torch.rand(*batch, 5, 4)
    assert orca_rewards(cost, backend=backend).shape == (*batch, 5)
    r, cov = orca_rewards(cost, backend=backend, return_assignment=True,
                          demo_lengths=torch.full(batch, 2))
    assert r.shape == (*batch, 5) and cov.shape == (*batch, 5, 4)
    assert orca_coverage(cost).shape == (*batch, 5, 4)
    r_t, state = orca_stream_step(None, cost[..., 0, :])
    assert r_t.shape == batch and state.shape == (*batch, 3)
    c = cost.clone().requires_grad_()
    orca_rewards(c, backend=backend, smooth=0.1).sum().backward()
    assert c.grad.shape == cost.shape


def test_empty_frame_dims_and_wrong_length_counts_are_clear_errors():
    for fn in (orca_rewards, orca_coverage):
        with pytest.raises(ValueError, match="at least one learner frame and one demo frame"):
            fn(torch.rand(2, 0, 4))
        with pytest.raises(ValueError, match=r"demo_lengths of shape \(3,\).*does not broadcast"):
            fn(torch.rand(2, 5, 4), demo_lengths=torch.tensor([1, 2, 3]))
    with pytest.raises(ValueError, match="N >= 1 demo frames"):
        orca_stream_step(None, torch.rand(3, 0))
    with pytest.raises(ValueError, match=r"demo_lengths of shape \(3,\).*does not broadcast"):
        orca_stream_step(None, torch.rand(2, 4), demo_lengths=torch.tensor([1, 2, 3]))


# ------------------------------------------------------------------ coverage on padded rows
@pytest.mark.parametrize("backend", BACKENDS)
def test_coverage_with_learner_lengths_masks_padded_rows(backend):
    cost = _cost(3, 9, 5, seed=37)
    t_len = torch.tensor([9, 4, 1])
    n_len = torch.tensor([5, 3, 2])
    padded = cost.masked_fill(torch.arange(9)[None, :, None] >= t_len[:, None, None], math.nan)
    r, cov = orca_rewards(padded, learner_lengths=t_len, demo_lengths=n_len,
                          return_assignment=True, backend=backend)
    L = orca_coverage(padded, learner_lengths=t_len, demo_lengths=n_len)
    for b in range(3):
        m, n = int(t_len[b]), int(n_len[b])
        assert (cov[b, m:] == 0).all() and torch.isneginf(L[b, m:]).all()
        want = orca_coverage(cost[b, :m, :n])
        torch.testing.assert_close(L[b, :m, :n], want)
        torch.testing.assert_close(cov[b, :m, :n], want.exp())
        assert (cov[b, :, n:] == 0).all() and torch.isneginf(L[b, :, n:]).all()
        torch.testing.assert_close(cov[b, :m, n - 1], r[b, :m])


# ------------------------------------------------------------------ memory guard (13.5)
def test_torch_path_splits_itself_or_fails_fast_when_memory_is_short(monkeypatch):
    from orca_torch.functional import orca as orca_mod

    cost = _cost(40, 30, 20, seed=38, dtype=torch.float32)  # 24000 cells: ~1 MB on this path
    want_r = orca_rewards(cost, backend="torch", log=True)
    want_cov = orca_coverage(cost)
    monkeypatch.setattr(orca_mod, "_GUARD_FROM", 0)
    monkeypatch.setattr(orca_mod, "_available_memory", lambda device: 300_000)
    calls = []
    real = orca_mod._torch_log_rewards
    monkeypatch.setattr(orca_mod, "_torch_log_rewards",
                        lambda lp, n, s: calls.append(lp.shape[0]) or real(lp, n, s))
    got = orca_rewards(cost, backend="torch", log=True)
    assert len(calls) > 1 and max(calls) < 40  # it ran in chunks of problems
    torch.testing.assert_close(got, want_r, rtol=0, atol=0)
    torch.testing.assert_close(orca_coverage(cost), want_cov, rtol=0, atol=0)
    # gradients cannot be chunked inside: a clear error saying how much and how to split
    with pytest.raises(MemoryError, match=r"GiB.*split the 40 problems.*chunks of at most \d+"):
        orca_rewards(cost.clone().requires_grad_(), backend="torch")
    # a result that itself does not fit cannot be chunked either
    monkeypatch.setattr(orca_mod, "_available_memory", lambda device: 1000)
    with pytest.raises(MemoryError, match="the ORCA coverage matrix"):
        orca_coverage(cost)


@pytest.mark.skipif(not _native.available(), reason="native kernels unavailable")
@pytest.mark.parametrize("M", [8, 32, 40, 64, 70])
def test_padded_steps_get_the_same_zero_gradient_in_any_block(M):
    """The smooth backward's gradient at padded learner steps is -0.0, as the torch path
    gives, whichever problems share the lane block (rows past the block's longest problem
    and rows between a problem's own length and it alike)."""
    torch.manual_seed(0)
    T, N = 5, 4
    c = torch.randn(M, T, N)
    ll = torch.full((M,), T)
    ll[: M // 4] = 2
    grads = {}
    for backend in ("native", "torch"):
        x = c.clone().requires_grad_(True)
        r = orca_rewards(x, smooth=0.5, log=True, learner_lengths=ll, backend=backend)
        (grads[backend],) = torch.autograd.grad(r.nan_to_num(0, 0, 0).sum(), x)
    pad = grads["native"][: M // 4, 2:]
    assert torch.signbit(pad).all() and (pad == 0).all()
    assert torch.equal(torch.signbit(grads["native"][: M // 4, 2:]),
                       torch.signbit(grads["torch"][: M // 4, 2:]))


# ----------------------------------------------------- every layout reaches the kernel dense
# one problem above the copy chunk (2**23 entries): the path that converted slices of a batch
@pytest.mark.parametrize("smooth", [0.0, 0.5])
@pytest.mark.parametrize("make", [
    lambda g: torch.rand(4000, 2100, generator=g).mul_(3).T,                      # transposed
    lambda g: torch.rand(4000, 2100, generator=g, dtype=torch.float64).mul_(3).T,  # float64
    lambda g: torch.rand(2100, 4000, generator=g).mul_(3).half(),                  # float16
    lambda g: torch.rand(2100, 8000, generator=g).mul_(3)[:, ::2],                 # strided
], ids=["transposed", "float64", "float16", "strided"])
def test_one_large_problem_of_any_layout_gets_the_rewards_of_its_dense_copy(make, smooth):
    g = torch.Generator().manual_seed(7)
    c = make(g)
    assert c.shape == (2100, 4000)
    assert not c.is_contiguous() or c.dtype == torch.float16
    dense = c.contiguous().to(torch.float64 if c.dtype == torch.float64 else torch.float32)
    kw = {"tau": 0.1, "log": True, "smooth": smooth}
    want = orca_rewards(dense, **kw)
    torch.testing.assert_close(orca_rewards(c, **kw), want, rtol=0, atol=0)
    n = torch.tensor(1500)  # and with lengths (the general path)
    torch.testing.assert_close(orca_rewards(c, demo_lengths=n, **kw),
                               orca_rewards(dense, demo_lengths=n, **kw), rtol=0, atol=0)


def test_an_expanded_view_too_large_to_copy_is_a_memory_error_not_a_crash():
    view = torch.zeros(1, 1, 1).expand(1, 2**20, 2**20)  # 4 TiB of entries in 4 bytes
    with pytest.raises(MemoryError, match=r"needs a contiguous torch.float32 copy of the cost "
                                          r"\(1 x 1048576 x 1048576 entries, 4096.00 GiB"):
        orca_rewards(view)
    small = torch.rand(1, 1, 7).expand(3, 50, 7)  # a small expanded view is copied
    torch.testing.assert_close(orca_rewards(small), orca_rewards(small.contiguous()))


@pytest.mark.parametrize("smooth", [1e-46, 1e-40, 5e-39])
def test_a_smooth_below_the_dtype_s_normal_range_is_a_clear_error(smooth):
    for cost in (torch.rand(2, 5, 4), torch.rand(1, 5, 4), torch.rand(5, 4)):
        with pytest.raises(ValueError, match=r"below torch.float32's smallest normal number"):
            orca_rewards(cost, smooth=smooth)
    # float64 holds it, and a smooth this small is the hard max
    c64 = torch.rand(3, 5, 4, dtype=torch.float64)
    torch.testing.assert_close(orca_rewards(c64, smooth=smooth, log=True),
                               orca_rewards(c64, log=True))
    with pytest.raises(ValueError, match="smallest normal"):
        orca_stream_step(None, c64[:, 0], smooth=1e-320)


# ----------------------------------------------------- forward-mode AD: a tangent or an error
def _tangent(fn, cost, direction):
    import torch.autograd.forward_ad as fwad

    with fwad.dual_level():
        return fwad.unpack_dual(fn(fwad.make_dual(cost, direction))).tangent


@pytest.mark.parametrize("log", [False, True])
def test_forward_mode_tangent_equals_reverse_mode_projection(log):
    g = torch.Generator().manual_seed(3)
    cost = torch.rand(3, 7, 5, generator=g, dtype=torch.float64)
    direction = torch.randn(cost.shape, generator=g, dtype=torch.float64)
    weights = torch.randn(3, 7, generator=g, dtype=torch.float64)
    tangent = _tangent(lambda c: orca_rewards(c, tau=0.5, log=log), cost, direction)
    assert tangent is not None
    x = cost.clone().requires_grad_()
    (grad,) = torch.autograd.grad((orca_rewards(x, tau=0.5, log=log) * weights).sum(), x)
    torch.testing.assert_close((tangent * weights).sum(), (grad * direction).sum(),
                               rtol=1e-10, atol=1e-12)
    with pytest.raises(ValueError, match="backend='native' cannot run under a forward-mode "
                                         "tangent"):
        _tangent(lambda c: orca_rewards(c, backend="native"), cost, direction)


def test_forward_mode_ad_is_refused_where_its_tangent_would_be_wrong():
    from orca_torch.functional import ot_rewards, temporal_ot_rewards

    cost = torch.rand(6, 5, dtype=torch.float64)
    direction = torch.randn_like(cost)
    for fn, what in ((lambda c: orca_rewards(c, smooth=0.1), "smooth ORCA"),
                     (ot_rewards, "ot_rewards"), (temporal_ot_rewards, "temporal_ot_rewards"),
                     (lambda c: orca_stream_step(None, c[0], smooth=0.1)[0],
                      "smooth orca_stream_step")):
        with pytest.raises(NotImplementedError, match=f"{what} does not support forward-mode"):
            _tangent(fn, cost, direction)


def test_a_tangent_on_tau_reaches_the_rewards_under_both_forward_mode_apis():
    import torch.autograd.forward_ad as fwad

    cost = torch.rand(12, 10, generator=torch.Generator().manual_seed(2), dtype=torch.float64)
    eps = 1e-6
    fd = (orca_rewards(cost, tau=0.1 + eps, log=True)
          - orca_rewards(cost, tau=0.1 - eps, log=True)) / (2 * eps)
    one = torch.tensor(1.0, dtype=torch.float64)
    with fwad.dual_level():
        tau = fwad.make_dual(torch.tensor(0.1, dtype=torch.float64), one)
        tangent = fwad.unpack_dual(orca_rewards(cost, tau=tau, log=True)).tangent
    torch.testing.assert_close(tangent, fd, rtol=1e-6, atol=1e-6)
    _, jvp = torch.func.jvp(lambda t: orca_rewards(cost, tau=t, log=True),
                            (torch.tensor(0.1, dtype=torch.float64),), (one,))
    torch.testing.assert_close(jvp, fd, rtol=1e-6, atol=1e-6)
    _, jvp_cost = torch.func.jvp(lambda c: orca_rewards(c, log=True), (cost,),
                                 (torch.ones_like(cost),))
    fd_cost = (orca_rewards(cost + eps, log=True) - orca_rewards(cost - eps, log=True)) / (2 * eps)
    torch.testing.assert_close(jvp_cost, fd_cost, rtol=1e-6, atol=1e-6)


def test_torch_func_vmap_and_grad_take_the_torch_path():
    batch = torch.rand(4, 9, 6, generator=torch.Generator().manual_seed(3), dtype=torch.float64)
    with value_checks(False):  # (data-dependent checks cannot run under vmap)
        mapped = torch.func.vmap(lambda c: orca_rewards(c, log=True))(batch)
    torch.testing.assert_close(mapped, orca_rewards(batch, log=True), rtol=0, atol=1e-12)
    grad = torch.func.grad(lambda c: orca_rewards(c, log=True).sum())(batch)
    x = batch.clone().requires_grad_()
    orca_rewards(x, log=True).sum().backward()
    torch.testing.assert_close(grad, x.grad, rtol=0, atol=1e-12)


def test_a_negative_view_is_read_with_its_sign():
    x = torch.rand(3, 20, 10, generator=torch.Generator().manual_seed(4))
    for view in (torch._neg_view(x), torch._neg_view(x[0])):
        assert view.is_neg() and view.is_contiguous()
        torch.testing.assert_close(orca_rewards(view, tau=0.5, log=True),
                                   orca_rewards(view.resolve_neg(), tau=0.5, log=True),
                                   rtol=0, atol=0)
