"""DTW's C kernel (CPU, no gradients) equals the torch wavefront bit for bit, ties included,
and the float64 loop reference."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from orca_torch.functional import _native, dtw_rewards
from orca_torch.testing import baselines as ref

pytestmark = pytest.mark.skipif(not _native.available(), reason="native kernel unavailable")


def _torch_path(cost, **kw):
    rewards, _ = dtw_rewards(cost, return_assignment=True, **kw)  # the assignment forces torch
    return rewards


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_native_equals_torch_wavefront_on_random_ragged_batches(dtype):
    rng = np.random.default_rng(0)
    for _ in range(12):
        B = int(rng.integers(1, 9))
        T, N = (int(v) for v in rng.integers(1, 25, size=2))
        # integer costs: many ties, so the tie-breaking order is exercised
        cost = torch.from_numpy(rng.integers(0, 3, size=(B, T, N))).to(dtype)
        n = torch.from_numpy(rng.integers(1, N + 1, size=B))
        m = torch.from_numpy(rng.integers(1, T + 1, size=B))
        for kw in ({}, {"demo_lengths": n}, {"learner_lengths": m},
                   {"demo_lengths": n, "learner_lengths": m}):
            assert torch.equal(dtw_rewards(cost, **kw), _torch_path(cost, **kw)), (B, T, N, kw)


def test_native_matches_loop_reference_and_keeps_leading_dims():
    g = torch.Generator().manual_seed(1)
    cost = torch.rand(2, 3, 17, 11, generator=g, dtype=torch.float64)
    got = dtw_rewards(cost)
    assert got.shape == (2, 3, 17)
    for b in range(2):
        for d in range(3):
            want, _ = ref.dtw(cost[b, d].numpy())
            assert np.abs(got[b, d].numpy() - want).max() <= 1e-12


def test_gradients_still_flow_through_the_torch_path():
    cost = torch.rand(2, 6, 5, dtype=torch.float64, requires_grad=True)
    dtw_rewards(cost).sum().backward()
    assert cost.grad is not None and cost.grad.abs().sum() > 0


def test_native_multithreaded_batches_match_torch(monkeypatch):
    # threads take problems from a shared counter
    monkeypatch.setattr(_native, "THREAD_MIN_WORK", 0)
    threads = torch.get_num_threads()
    torch.set_num_threads(max(threads, 3))
    try:
        cost = torch.randint(0, 3, (90, 30, 25), generator=torch.Generator().manual_seed(2))
        cost = cost.double()
        assert torch.equal(dtw_rewards(cost), _torch_path(cost))
        from orca_torch.functional import temporal_ot_rewards

        c = cost[:20, :, :] + torch.rand(20, 30, 25, dtype=torch.float64)
        dense = temporal_ot_rewards(c, return_assignment=True)[0]
        torch.testing.assert_close(temporal_ot_rewards(c), dense, rtol=0, atol=1e-12)
    finally:
        torch.set_num_threads(threads)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_gradients_are_exactly_minus_the_weighted_path(dtype):
    """r_t = -sum_j path[t, j] C[t, j] with the path piecewise constant in C, so the gradient
    of sum_t w_t r_t is -w_t path[t, j], exactly (ties included: the path is the one the
    forward chose), also on padded problems (0 on the padding), up to the rounding of the
    row normalisation."""
    g = torch.Generator().manual_seed(3)
    for ties in (False, True):
        if ties:
            cost = torch.randint(0, 3, (4, 9, 7), generator=g).to(dtype)
        else:
            cost = torch.rand(4, 9, 7, generator=g).to(dtype)
        n, m = torch.tensor([7, 3, 1, 5]), torch.tensor([9, 4, 2, 9])
        for kw in ({}, {"demo_lengths": n, "learner_lengths": m}):
            _, path = dtw_rewards(cost, return_assignment=True, **kw)
            w = torch.rand(4, 9, generator=g).to(dtype)
            c = cost.clone().requires_grad_()
            (dtw_rewards(c, **kw) * w).sum().backward()
            eps = torch.finfo(dtype).eps  # w / count vs w * (1 / count): an ulp or two
            torch.testing.assert_close(c.grad, -w[..., None] * path, rtol=4 * eps, atol=0)
            assert ((c.grad != 0) == (path != 0)).all()  # exactly the path's cells
            assert path.sum(-1)[:, :1].eq(1).all()  # a real path, row-normalised


def test_forward_mode_tangent_equals_reverse_mode_projection():
    import torch.autograd.forward_ad as fwad

    from orca_torch.functional import dtw_rewards

    g = torch.Generator().manual_seed(5)
    cost = torch.rand(3, 8, 6, generator=g, dtype=torch.float64)
    direction = torch.randn(cost.shape, generator=g, dtype=torch.float64)
    weights = torch.randn(3, 8, generator=g, dtype=torch.float64)
    with fwad.dual_level():
        tangent = fwad.unpack_dual(dtw_rewards(fwad.make_dual(cost, direction))).tangent
    assert tangent is not None  # (the native kernel carries none: the torch path runs)
    x = cost.clone().requires_grad_()
    (grad,) = torch.autograd.grad((dtw_rewards(x) * weights).sum(), x)
    torch.testing.assert_close((tangent * weights).sum(), (grad * direction).sum(),
                               rtol=1e-12, atol=1e-12)
