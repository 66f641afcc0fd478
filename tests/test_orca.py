"""ORCA core: exactness against the float64 loop reference, batching, ragged demos,
streaming, log space, smooth variant and gradients."""

from __future__ import annotations

import math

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
from tests.reference import orca_log_reference, orca_reference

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


def test_value_checks_can_be_disabled():
    cost = _cost(3, 4, seed=19)
    with value_checks(False):
        r = orca_rewards(cost)
    torch.testing.assert_close(r, orca_rewards(cost))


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


def test_native_multithreaded_batches_match_torch():
    # >= 2**16 cost entries: the native kernel splits the blocks of 32 problems over threads
    if not _native.available():
        pytest.skip(f"native kernel unavailable: {_native.unavailable_reason()}")
    cost = _cost(101, 30, 25, seed=21, dtype=torch.float32)
    lengths = torch.randint(1, 26, (101,), generator=torch.Generator().manual_seed(0))
    for kw in ({}, {"demo_lengths": lengths}):
        a = orca_rewards(cost, log=True, backend="native", **kw)
        b = orca_rewards(cost, log=True, backend="torch", **kw)
        torch.testing.assert_close(a, b, atol=1e-4, rtol=1e-4)
