"""The contract every registered reward function keeps, checked for each of
``reward_fn_names()``: empty input and a wrong number of lengths answer the same way,
a ragged batch (padded, with lengths) equals each problem computed unpadded, and a batch
equals its problems computed one at a time.

The convention (see ``orca_torch.functional._checks``): an empty *batch* dim (B = 0
rollouts, D = 0 demos) gives an empty result of the usual shape; an empty *frame* dim
(T = 0 learner frames, N = 0 demo frames) is a ValueError saying so; lengths that do not
match the problems (3 lengths for 2 demos) are a ValueError naming the expected shape. None
of these is an IndexError or a RuntimeError from deep inside.
"""

from __future__ import annotations

import re

import pytest
import torch

from orca_torch.functional import (
    cost_matrix,
    get_reward_fn,
    pool_demos,
    reward_fn_names,
    stretched_identity_band,
)


@pytest.mark.parametrize("name", reward_fn_names())
@pytest.mark.parametrize("batch", [(0,), (0, 3), (2, 0), ()])
def test_reward_fns_empty_batch_gives_empty_result(name, batch):
    fn = get_reward_fn(name)
    c = torch.rand(*batch, 5, 4)
    r, a = fn(c, return_assignment=True)
    assert r.shape == (*batch, 5) and a.shape == (*batch, 5, 4)
    assert r.dtype == c.dtype
    if c.numel():  # the non-empty case of the same call, as a control
        assert torch.isfinite(r).all()
    # lengths for an empty batch are fine too
    r = fn(c, demo_lengths=torch.full(batch, 2, dtype=torch.long))
    assert r.shape == (*batch, 5)


@pytest.mark.parametrize("name", reward_fn_names())
@pytest.mark.parametrize("shape", [(0, 4), (5, 0), (2, 0, 4), (0, 0)])
def test_reward_fns_empty_frames_are_a_clear_error(name, shape):
    with pytest.raises(ValueError, match=r"at least one learner frame and one demo frame.*"
                                         r"Drop empty"):
        get_reward_fn(name)(torch.rand(*shape))


@pytest.mark.parametrize("name", reward_fn_names())
@pytest.mark.parametrize("arg,lengths,batch", [
    ("demo_lengths", torch.tensor([1, 2, 3]), (2,)),  # 3 lengths for 2 demos
    ("demo_lengths", [1, 2, 3], (2,)),
    ("learner_lengths", torch.tensor([2, 2]), (3,)),
    ("demo_lengths", torch.tensor([1, 2]), ()),        # an unbatched cost takes one length
    ("learner_lengths", torch.tensor([[1, 2], [2, 1]]), (2,)),
])
def test_wrong_number_of_lengths_is_a_clear_error(name, arg, lengths, batch):
    dims = re.escape(str(tuple(batch)))
    with pytest.raises(ValueError, match=rf"{arg} of shape .* does not broadcast to the "
                                         rf"cost's leading dims {dims}"):
        get_reward_fn(name)(torch.rand(*batch, 5, 4), **{arg: lengths})


# ------------------------------------------------------------------------- cost_matrix
@pytest.mark.parametrize("metric", ["cosine", "euclidean", "sqeuclidean"])
@pytest.mark.parametrize("xs,ys,want", [
    ((0, 5, 3), (4, 3), (0, 5, 4)),
    ((0, 5, 3), (2, 4, 3), (0, 2, 5, 4)),
    ((2, 5, 3), (0, 4, 3), (2, 0, 5, 4)),
    ((5, 3), (0, 4, 3), (0, 5, 4)),
])
def test_cost_matrix_empty_batch_gives_empty_result(metric, xs, ys, want):
    c = cost_matrix(torch.rand(xs), torch.rand(ys), metric=metric, context=2)
    assert c.shape == want and c.dtype == torch.float32


def test_cost_matrix_empty_batch_keeps_gradients_working():
    x = torch.rand(0, 5, 3, requires_grad=True)
    y = torch.rand(4, 3, requires_grad=True)
    cost_matrix(x, y).sum().backward()
    assert x.grad.shape == x.shape and torch.equal(y.grad, torch.zeros_like(y))


@pytest.mark.parametrize("xs,ys,what", [
    ((2, 0, 3), (4, 3), "x has no frames"), ((0, 3), (4, 3), "x has no frames"),
    ((2, 5, 3), (0, 3), "y has no frames"), ((2, 5, 3), (2, 0, 3), "y has no frames"),
    ((2, 5, 0), (4, 0), "x has 0 features"),
])
def test_cost_matrix_empty_frames_are_a_clear_error(xs, ys, what):
    with pytest.raises(ValueError, match=what):
        cost_matrix(torch.rand(xs), torch.rand(ys))


@pytest.mark.parametrize("kw,match", [
    ({"y_lengths": torch.tensor([1, 2, 3])}, r"y_lengths of shape \(3,\)"),
    ({"x_lengths": [4, 2, 1]}, r"x_lengths of shape \(3,\)"),
])
def test_cost_matrix_wrong_number_of_lengths(kw, match):
    with pytest.raises(ValueError, match=match + r" does not broadcast to the cost's leading "
                                                 r"dims \(2,\) \(3 lengths for 2 problems\)"):
        cost_matrix(torch.rand(2, 5, 3), torch.rand(2, 4, 3), **kw)


def test_cost_matrix_unbatched_takes_exactly_one_length():
    x, y = torch.rand(5, 3, dtype=torch.float64), torch.rand(4, 3, dtype=torch.float64)
    # an int, a 0-dim or a one-element tensor all mean the same
    want = cost_matrix(x, y, x_lengths=3, y_lengths=2)
    for xl, yl in [(torch.tensor(3), torch.tensor([2])), ([3], (2,))]:
        torch.testing.assert_close(cost_matrix(x, y, x_lengths=xl, y_lengths=yl), want,
                                   equal_nan=True)
    assert torch.isnan(want[3:]).all() and torch.isfinite(want[:3, :2]).all()
    # used to be a RuntimeError from a reshape deep inside
    with pytest.raises(ValueError, match=r"y_lengths of shape \(2,\).*does not broadcast"):
        cost_matrix(x, y, y_lengths=torch.tensor([2, 3]))
    with pytest.raises(ValueError, match=r"x_lengths of shape \(2,\).*does not broadcast"):
        cost_matrix(x, y, x_lengths=[1, 2])


# ------------------------------------------------------------------------ pool_demos
@pytest.mark.parametrize("mode", ["trajectory", "step"])
@pytest.mark.parametrize("log", [False, True])
def test_pool_empty_batch_gives_empty_result(mode, log):
    r = torch.rand(0, 3, 5)
    pooled, idx = pool_demos(r, mode=mode, log=log)
    assert pooled.shape == (0, 5) and idx.shape == ((0,) if mode == "trajectory" else (0, 5))
    pooled, _ = pool_demos(r, mode=mode, log=log,
                           learner_mask=torch.ones(0, 5, dtype=torch.bool))
    assert pooled.shape == (0, 5)


@pytest.mark.parametrize("shape", [(2, 0, 5), (2, 3, 0), (0,), (0, 5)])
def test_pool_no_demo_or_no_step_is_a_clear_error(shape):
    with pytest.raises(ValueError, match=r"D >= 1 demos and T >= 1 steps.*Drop empty"):
        pool_demos(torch.rand(shape))


# ----------------------------------------------------------------------------- band
def test_band_sizes_and_lengths():
    with pytest.raises(ValueError, match="T must be >= 1"):
        stretched_identity_band(0, 4)
    with pytest.raises(ValueError, match="N must be >= 1"):
        stretched_identity_band(4, 0)
    with pytest.raises(ValueError, match=r"_lengths of shape \(\d,\).*does not broadcast"):
        stretched_identity_band(4, 4, learner_lengths=[4, 2], demo_lengths=[1, 2, 3])
    assert stretched_identity_band(4, 3, learner_lengths=[4, 2], demo_lengths=3).shape == (
        2, 4, 3)


@pytest.mark.parametrize("name", reward_fn_names())
def test_ragged_equals_unpadded_and_batch_equals_one_at_a_time(name):
    """Padding beyond the lengths (filled with garbage) changes nothing, and each problem
    of a batch gets what it gets alone."""
    g = torch.Generator().manual_seed(7)
    fn = get_reward_fn(name)
    T, N = 9, 7
    cost = torch.rand(4, T, N, generator=g, dtype=torch.float64) * 2
    demo_lengths = torch.tensor([7, 3, 1, 5])
    learner_lengths = torch.tensor([9, 4, 6, 1])
    padded = cost.clone()
    for i in range(4):
        padded[i, :, demo_lengths[i]:] = 1e3  # garbage where no demo frame is
        padded[i, learner_lengths[i]:] = 1e3  # and where no learner frame is
    batched = fn(padded, demo_lengths=demo_lengths, learner_lengths=learner_lengths)
    for i in range(4):
        t, n = int(learner_lengths[i]), int(demo_lengths[i])
        alone = fn(cost[i, :t, :n])
        torch.testing.assert_close(batched[i, :t], alone, rtol=1e-6, atol=1e-9,
                                   msg=lambda m, i=i: f"{name}, problem {i}: {m}")
