"""Tests that would miss a bug: exact values where they are known.

The threshold rule at the boundary (strict ``>``), and the gradients of ``cost_matrix``
against their closed forms and ``torch.autograd.gradcheck`` in float64.
"""

from __future__ import annotations

import math

import pytest
import torch

from orca_torch.functional import cost_matrix, threshold_rewards
from orca_torch.testing import baselines as ref

# ------------------------------------------------------------- threshold: strictly above


def test_threshold_probability_exactly_at_threshold_does_not_advance():
    # P = exp(-0 / tau) = 1 exactly: with threshold 1 the rule P > 1 never fires
    c = torch.zeros(4, 3, dtype=torch.float64)
    r, a = threshold_rewards(c, threshold=1.0, return_assignment=True)
    assert a.argmax(-1).tolist() == [0, 0, 0, 0]
    assert r.tolist() == [1 / 3] * 4
    # the loop reference agrees
    want_r, want_a = ref.threshold(c.numpy(), 1.0, 1.0)
    assert a.numpy().tolist() == want_a.tolist()


def test_threshold_just_above_and_below_the_boundary():
    # P = exp(-C): C = -log(0.5) is the boundary for threshold 0.5
    boundary = -math.log(0.5)
    below = math.nextafter(boundary, 0.0)  # P a hair above 0.5: advances
    above = math.nextafter(boundary, 1.0)  # P a hair below 0.5: stays
    c = torch.tensor([[below, 9.0], [9.0, above], [9.0, 9.0]], dtype=torch.float64)
    _, a = threshold_rewards(c, threshold=0.5, return_assignment=True)
    assert a.argmax(-1).tolist() == [0, 1, 1]
    c[0, 0] = above
    _, a = threshold_rewards(c, threshold=0.5, return_assignment=True)
    assert a.argmax(-1).tolist() == [0, 0, 0]


def test_threshold_rewards_exact_values_along_a_path():
    # s: 0 -> 1 -> 2 (last, stays); r_t = (P[t, s_t] + s_t) / n
    c = torch.tensor([[0.0, 1.0, 1.0], [1.0, 0.05, 1.0], [1.0, 1.0, 2.0], [1.0, 1.0, 0.0]],
                     dtype=torch.float64)
    r = threshold_rewards(c, threshold=0.9)
    want = [(1.0 + 0) / 3, (math.exp(-0.05) + 1) / 3, (math.exp(-2.0) + 2) / 3, 1.0]
    torch.testing.assert_close(r, torch.tensor(want, dtype=torch.float64), atol=1e-15, rtol=0)


# ----------------------------------------------------------- cost_matrix: exact gradients


def _grad(metric, x, y, **kw):
    x = torch.tensor(x, dtype=torch.float64, requires_grad=True)
    y = torch.tensor(y, dtype=torch.float64, requires_grad=True)
    cost_matrix(x, y, metric=metric, **kw).sum().backward()
    return x.grad, y.grad


def test_euclidean_gradient_is_the_unit_difference():
    # d = |x - y| = |(3, 4)| = 5: dd/dx = (x - y) / d, dd/dy = -(x - y) / d
    gx, gy = _grad("euclidean", [[4.0, 6.0]], [[1.0, 2.0]])
    torch.testing.assert_close(gx, torch.tensor([[0.6, 0.8]], dtype=torch.float64))
    torch.testing.assert_close(gy, torch.tensor([[-0.6, -0.8]], dtype=torch.float64))


def test_sqeuclidean_gradient_is_twice_the_difference():
    gx, gy = _grad("sqeuclidean", [[4.0, 6.0]], [[1.0, 2.0]])
    torch.testing.assert_close(gx, torch.tensor([[6.0, 8.0]], dtype=torch.float64))
    torch.testing.assert_close(gy, torch.tensor([[-6.0, -8.0]], dtype=torch.float64))


def test_cosine_gradient_closed_form():
    # x = (3, 4), y = (1, 0): cos = 0.6, d = 0.4;
    # dd/dx = -(y/|y| - cos x/|x|) / |x| = (-0.128, 0.096), dd/dy = (0, -0.8)
    gx, gy = _grad("cosine", [[3.0, 4.0]], [[1.0, 0.0]])
    torch.testing.assert_close(gx, torch.tensor([[-0.128, 0.096]], dtype=torch.float64))
    torch.testing.assert_close(gy, torch.tensor([[0.0, -0.8]], dtype=torch.float64))


@pytest.mark.parametrize("scale", [1e30, 1e-30])
def test_cosine_gradient_at_huge_and_tiny_norms_in_float32(scale):
    # d is scale-invariant, so dd/dx scales as 1 / scale
    x = (torch.tensor([[3.0, 4.0]]) * scale).requires_grad_()
    c = cost_matrix(x, torch.tensor([[1.0, 0.0]]))
    c.sum().backward()
    assert c.item() == pytest.approx(0.4, abs=1e-6)
    torch.testing.assert_close(x.grad * scale, torch.tensor([[-0.128, 0.096]]), atol=1e-6,
                               rtol=1e-5)


def test_context_gradient_splits_over_the_window():
    # K = 2, forward: C[0, 0] = (d(x0, y0) + d(x1, y0)) / 2 and C[1, 0] = d(x1, y0)
    gx, _ = _grad("euclidean", [[4.0, 6.0], [1.0, 6.0]], [[1.0, 2.0]], context=2)
    want = torch.tensor([[0.5 * 0.6, 0.5 * 0.8], [0.0 + 1.5 * 0.0, 1.5 * 1.0]],
                        dtype=torch.float64)
    torch.testing.assert_close(gx, want)


@pytest.mark.parametrize("metric", ["cosine", "euclidean", "sqeuclidean"])
@pytest.mark.parametrize("F,context,causal", [
    (3, 1, False), (3, 2, False), (3, 3, True),
    (65, 2, False),  # the matmul expansion (F > 64)
])
def test_cost_matrix_gradcheck(metric, F, context, causal):
    g = torch.Generator().manual_seed(F + context)
    x = torch.randn(2, 4, F, generator=g, dtype=torch.float64, requires_grad=True)
    y = torch.randn(2, 3, F, generator=g, dtype=torch.float64, requires_grad=True)
    if F > 8:  # fewer frames: gradcheck's cost grows with the number of inputs
        x, y = x[:, :2].detach().requires_grad_(), y[:1].detach().requires_grad_()
    xl, yl = torch.tensor([x.shape[1], 1]), torch.tensor([y.shape[1], 1])[: y.shape[0]]

    def f(a, b):  # padded entries are NaN: compare the valid ones only
        c = cost_matrix(a, b, metric=metric, context=context, causal=causal,
                        x_lengths=xl, y_lengths=yl)
        return c.nan_to_num(0.0)

    assert torch.autograd.gradcheck(f, (x, y))
