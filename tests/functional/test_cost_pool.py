"""cost_matrix against a loop reference; pool_demos; the registry."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from orca_torch.functional import (
    cost_matrix,
    get_reward_fn,
    orca_rewards,
    pool_demos,
    reward_fn_defaults,
    reward_fn_names,
)
from orca_torch.testing.reference import cost_reference

METRICS = ["cosine", "euclidean", "sqeuclidean"]


def _feats(*shape, seed=0):
    g = torch.Generator().manual_seed(seed)
    return torch.randn(*shape, generator=g, dtype=torch.float64)


@pytest.mark.parametrize("metric", METRICS)
@pytest.mark.parametrize("context,causal", [(1, False), (3, False), (3, True), (5, False)])
@pytest.mark.parametrize("F", [3, 100])  # direct differences and the matmul expansion
def test_cost_matches_loop_reference(metric, context, causal, F):
    x, y = _feats(2, 6, F, seed=1), _feats(3, 4, F, seed=2) + 0.5
    got = cost_matrix(x, y, metric=metric, context=context, causal=causal)
    assert got.shape == (2, 3, 6, 4) and got.dtype == torch.float64
    for b in range(2):
        for d in range(3):
            ref = cost_reference(x[b].numpy(), y[d].numpy(), metric, context, causal)
            np.testing.assert_allclose(got[b, d].numpy(), ref, atol=1e-9, rtol=1e-9)


def test_cost_drops_missing_batch_dims_and_float32():
    x, y = _feats(5, 3).float(), _feats(4, 3).float()
    assert cost_matrix(x, y).shape == (5, 4)
    assert cost_matrix(x[None], y).shape == (1, 5, 4)
    assert cost_matrix(x, y[None]).shape == (1, 5, 4)
    assert cost_matrix(x, y).dtype == torch.float32


@pytest.mark.parametrize("context,causal", [(1, False), (3, False), (3, True)])
def test_cost_ragged_equals_unpadded_and_pads_with_nan(context, causal):
    x, y = _feats(3, 7, 4, seed=3), _feats(2, 6, 4, seed=4)
    x_len, y_len = torch.tensor([7, 3, 1]), torch.tensor([6, 2])
    got = cost_matrix(x, y, metric="euclidean", context=context, causal=causal,
                      x_lengths=x_len, y_lengths=y_len)
    for b, tl in enumerate(x_len.tolist()):
        for d, nl in enumerate(y_len.tolist()):
            want = cost_matrix(x[b, :tl], y[d, :nl], metric="euclidean", context=context,
                               causal=causal)
            torch.testing.assert_close(got[b, d, :tl, :nl], want)
            assert torch.isnan(got[b, d, tl:]).all() and torch.isnan(got[b, d, :, nl:]).all()
    # the padded cost is only usable with its lengths: without them ORCA refuses it
    with pytest.raises(ValueError, match="contains NaN"):
        orca_rewards(got)
    r = orca_rewards(got, demo_lengths=y_len[None], learner_lengths=x_len[:, None])
    assert torch.isfinite(r).all()


def test_causal_context_depends_on_the_past_only():
    x, y = _feats(10, 3, seed=5), _feats(6, 3, seed=6)
    a = cost_matrix(x, y, context=3, causal=True)
    x2 = x.clone()
    x2[7:] += 10.0
    b = cost_matrix(x2, y, context=3, causal=True)
    torch.testing.assert_close(a[:7], b[:7])
    assert not torch.allclose(cost_matrix(x, y, context=3)[:7], cost_matrix(x2, y, context=3)[:7])


def test_cosine_of_zero_vector_is_one_and_has_the_convention_gradient():
    x = torch.zeros(2, 4, dtype=torch.float64, requires_grad=True)
    y = _feats(3, 4, seed=7)
    c = cost_matrix(x, y, metric="cosine")
    assert torch.equal(c.detach(), torch.ones(2, 3, dtype=torch.float64))
    c.sum().backward()
    # x / |x| is taken as x at x = 0, so d(1 - x.y_j / |y_j|)/dx = -sum_j y_j / |y_j|
    want = -(y / y.norm(dim=-1, keepdim=True)).sum(0)
    torch.testing.assert_close(x.grad, want.expand(2, 4))
    yz = torch.zeros(3, 4, dtype=torch.float64)
    assert torch.equal(cost_matrix(_feats(2, 4), yz), torch.ones(2, 3, dtype=torch.float64))


@pytest.mark.parametrize("metric", METRICS)
def test_chunking_changes_nothing_and_gradients_flow(metric):
    x = _feats(3, 9, 130, seed=8).requires_grad_()
    y = _feats(2, 5, 130, seed=9).requires_grad_()
    whole = cost_matrix(x, y, metric=metric, context=3)
    chunked = cost_matrix(x, y, metric=metric, context=3, chunk_frames=4)
    torch.testing.assert_close(whole, chunked)
    grads = [torch.autograd.grad(orca_rewards(c, smooth=0.1, log=True).sum(), (x, y))
             for c in (whole, chunked)]
    for a, b in zip(*grads, strict=True):
        torch.testing.assert_close(a, b, atol=1e-12, rtol=1e-10)
        assert a.abs().sum() > 0


@pytest.mark.parametrize("F", [3, 100])  # direct differences and the matmul expansion
def test_euclidean_gradient_at_identical_frames_is_the_exact_subgradient(F):
    y = _feats(4, F, seed=10)
    x = y.clone().requires_grad_()
    cost_matrix(x, y, metric="euclidean").sum().backward()
    # d|x_i - y_j|/dx_i = (x_i - y_j) / |x_i - y_j|, and 0 at the identical pair j = i
    diff = y[:, None] - y[None]  # (i, j, F)
    dist = diff.norm(dim=-1, keepdim=True)
    want = torch.where(dist > 0, diff / dist.clamp(min=1e-300), 0.0).sum(1)
    tol = 1e-12 if F <= 64 else 1e-7  # the matmul expansion cancels digits
    torch.testing.assert_close(x.grad, want, atol=tol, rtol=tol)


def test_cost_errors():
    with pytest.raises(ValueError, match="same feature dim"):
        cost_matrix(torch.rand(3, 4), torch.rand(2, 5))
    with pytest.raises(ValueError, match="x must have shape"):
        cost_matrix(torch.rand(4), torch.rand(2, 4))
    with pytest.raises(ValueError, match="metric must be one of"):
        cost_matrix(torch.rand(3, 4), torch.rand(2, 4), metric="l1")
    with pytest.raises(TypeError, match="floating-point"):
        cost_matrix(torch.ones(3, 4, dtype=torch.long), torch.rand(2, 4))
    with pytest.raises(ValueError, match="y has no frames"):
        cost_matrix(torch.rand(3, 4), torch.rand(0, 4))
    with pytest.raises(ValueError, match="context must be >= 1"):
        cost_matrix(torch.rand(3, 4), torch.rand(2, 4), context=0)
    with pytest.raises(ValueError, match=r"y_lengths must lie in \[1, N=2\]"):
        cost_matrix(torch.rand(3, 4), torch.rand(1, 2, 4), y_lengths=torch.tensor([3]))


# ------------------------------------------------------------------------------ pooling
def test_pool_trajectory_keeps_best_summed_demo():
    r = torch.rand(4, 3, 6, dtype=torch.float64)
    pooled, idx = pool_demos(r)
    want = r.sum(-1).argmax(-1)
    assert torch.equal(idx, want)
    for b in range(4):
        torch.testing.assert_close(pooled[b], r[b, want[b]])


def test_pool_step_takes_per_step_max():
    r = torch.rand(2, 3, 5)
    pooled, idx = pool_demos(r, mode="step")
    torch.testing.assert_close(pooled, r.max(-2).values)
    assert idx.shape == (2, 5)


def test_pool_mask_and_log_mode():
    r = torch.rand(2, 3, 5, dtype=torch.float64) + 0.01
    mask = torch.tensor([[True] * 5, [True, True, False, False, False]])
    r2 = r.clone()
    r2[1, :, 2:] = torch.tensor([100.0, 0.0, 0.0])[:, None]  # huge but masked
    pooled, idx = pool_demos(r2, learner_mask=mask)
    assert torch.equal(idx[1], r[1, :, :2].sum(-1).argmax())
    assert (pooled[1, 2:] == 0).all()
    lp, lidx = pool_demos(r2.log(), learner_mask=mask, log=True)
    assert torch.equal(lidx, idx)
    torch.testing.assert_close(lp[mask].exp(), pooled[mask])
    assert torch.isneginf(lp[1, 2:]).all()


def test_pool_log_mode_chooses_right_demo_where_rewards_underflow():
    logr = torch.tensor([[[-900.0, -800.0], [-760.0, -990.0]]], dtype=torch.float64)
    assert (logr.exp() == 0).all()
    _, idx = pool_demos(logr, log=True)
    assert idx.item() == 1


def test_pool_errors():
    with pytest.raises(ValueError, match="no valid step"):
        pool_demos(torch.rand(2, 3, 4), learner_mask=torch.tensor([[True] * 4, [False] * 4]))
    with pytest.raises(ValueError, match="mode must be one of"):
        pool_demos(torch.rand(2, 3, 4), mode="mean")
    with pytest.raises(TypeError, match="bool tensor"):
        pool_demos(torch.rand(2, 3, 4), learner_mask=torch.ones(2, 4))
    with pytest.raises(ValueError, match="does not broadcast"):
        pool_demos(torch.rand(2, 3, 4), learner_mask=torch.ones(3, 4, dtype=torch.bool))
    with pytest.raises(ValueError, match="NaN"):
        pool_demos(torch.tensor([[[math.nan, 1.0]]]))
    with pytest.raises(ValueError, match="D >= 1"):
        pool_demos(torch.rand(2, 0, 4))


# ----------------------------------------------------------------------------- registry
def test_registry_binds_defaults_and_rejects_typos():
    assert "orca" in reward_fn_names()
    assert reward_fn_defaults("orca")["tau"] == 1.0
    cost = torch.rand(2, 6, 4)
    fn = get_reward_fn("orca", tau=0.3)
    torch.testing.assert_close(fn(cost), orca_rewards(cost, tau=0.3))
    with pytest.raises(ValueError, match="has no option"):
        get_reward_fn("orca", temperature=0.3)
    with pytest.raises(ValueError, match="unknown reward method"):
        get_reward_fn("orcaa")
