"""Bad input to the ORCA core gives clear errors, one test per case."""

from __future__ import annotations

import math

import pytest
import torch

from orca_torch.functional import orca_coverage, orca_rewards, orca_stream_step


def test_cost_must_be_a_tensor():
    with pytest.raises(TypeError, match="cost must be a torch.Tensor, got list"):
        orca_rewards([[0.1, 0.2]])


def test_cost_needs_two_dims():
    with pytest.raises(ValueError, match=r"at least 2 dims \(\.\.\., T, N\).*shape \(5,\)"):
        orca_rewards(torch.rand(5))


@pytest.mark.parametrize("shape", [(0, 4), (3, 0), (2, 0, 4)])
def test_empty_T_or_N(shape):
    with pytest.raises(ValueError, match="at least one learner frame and one demo frame"):
        orca_rewards(torch.rand(*shape))


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
@pytest.mark.parametrize("backend", ["torch", "auto"])
def test_nonfinite_cost(bad, backend):
    cost = torch.rand(2, 5, 4)
    cost[1, 3, 2] = bad
    what = "NaN" if math.isnan(bad) else "inf"
    with pytest.raises(ValueError, match=rf"cost contains {what} \(first at index \(1, 3, 2\)"):
        orca_rewards(cost, backend=backend)
    with pytest.raises(ValueError, match=f"contains {what}"):
        orca_coverage(cost)


def test_nonfinite_cost_in_last_column_and_first_row():
    for idx in [(0, 0), (4, 3), (0, 3)]:
        cost = torch.rand(5, 4)
        cost[idx] = math.nan
        with pytest.raises(ValueError, match="contains NaN"):
            orca_rewards(cost)


def test_overflow_is_reported():
    cost = torch.full((3, 4), 3e38)
    with pytest.raises(ValueError, match="too large"):
        orca_rewards(cost, tau=1e-3)


@pytest.mark.parametrize("tau", [0.0, -1.0, math.inf, math.nan])
def test_bad_tau(tau):
    with pytest.raises(ValueError, match="tau must be a finite number > 0"):
        orca_rewards(torch.rand(3, 4), tau=tau)


def test_tau_type():
    with pytest.raises(TypeError, match="tau must be a number, got str"):
        orca_rewards(torch.rand(3, 4), tau="1")


def test_negative_smooth():
    with pytest.raises(ValueError, match="smooth must be a finite number >= 0"):
        orca_rewards(torch.rand(3, 4), smooth=-0.1)


@pytest.mark.parametrize("lengths", [torch.tensor([0, 2]), torch.tensor([5, 2])])
def test_demo_lengths_out_of_range(lengths):
    with pytest.raises(ValueError, match=r"demo_lengths must lie in \[1, N=4\]"):
        orca_rewards(torch.rand(2, 3, 4), demo_lengths=lengths)


def test_demo_lengths_wrong_shape():
    with pytest.raises(ValueError, match=r"demo_lengths of shape \(3,\) does not broadcast"):
        orca_rewards(torch.rand(2, 3, 4), demo_lengths=torch.tensor([1, 2, 3]))


def test_demo_lengths_float():
    with pytest.raises(TypeError, match="demo_lengths must hold integers"):
        orca_rewards(torch.rand(2, 3, 4), demo_lengths=torch.tensor([1.0, 2.0]))


def test_learner_lengths_out_of_range():
    with pytest.raises(ValueError, match=r"learner_lengths must lie in \[1, T=3\]"):
        orca_rewards(torch.rand(2, 3, 4), learner_lengths=torch.tensor([4, 1]))


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs two devices")
def test_lengths_on_another_device():
    with pytest.raises(ValueError, match="move it with"):
        orca_rewards(torch.rand(2, 3, 4, device="cuda"), demo_lengths=torch.tensor([1, 2]))


def test_lengths_on_another_device_meta():
    # the meta device stands in for a second device on a CPU-only machine
    with pytest.raises(ValueError, match="demo_lengths is on meta but the cost is on cpu"):
        orca_rewards(torch.rand(2, 3, 4), demo_lengths=torch.tensor([1, 2], device="meta"))


@pytest.mark.parametrize("dtype", [torch.int64, torch.int32, torch.bool, torch.complex64])
def test_non_floating_cost(dtype):
    with pytest.raises(TypeError, match=r"cost must be a floating-point tensor.*\.float\(\)"):
        orca_rewards(torch.ones(3, 4, dtype=dtype))


def test_unknown_backend():
    with pytest.raises(ValueError, match="backend must be one of"):
        orca_rewards(torch.rand(3, 4), backend="cuda")


def test_stream_state_shape_and_cost():
    _, state = orca_stream_step(None, torch.rand(2, 5))
    with pytest.raises(ValueError, match=r"state must have shape \(2, 4\)"):
        orca_stream_step(state[:, :3], torch.rand(2, 5))
    with pytest.raises(ValueError, match=r"cost_t must have shape \(\.\.\., N\)"):
        orca_stream_step(None, torch.rand(2, 0))
    bad = torch.rand(2, 5)
    bad[0, 1] = math.nan
    with pytest.raises(ValueError, match="cost_t contains NaN"):
        orca_stream_step(None, bad)
