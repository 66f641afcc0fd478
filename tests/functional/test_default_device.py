"""The native kernels write CPU buffers made for them, whatever the default device is: under
``torch.set_default_device`` (a torch function mode) a bare ``torch.empty`` would be a meta or
CUDA tensor, and a kernel writing through its pointer would crash the process."""

from __future__ import annotations

import math

import pytest
import torch

from orca_torch.functional import (
    _native,
    cost_matrix,
    dtw_rewards,
    orca_rewards,
    temporal_ot_rewards,
)

pytestmark = pytest.mark.skipif(not _native.available(), reason="native kernels unavailable")


def _calls(cost, x, y):
    g = cost.clone().requires_grad_(True)
    return {
        "hard": lambda: orca_rewards(cost),
        "hard log": lambda: orca_rewards(cost, log=True),
        "smooth": lambda: orca_rewards(cost, smooth=0.2),
        "hard grad": lambda: torch.autograd.grad(orca_rewards(g, log=True).sum(), g)[0],
        "smooth grad": lambda: torch.autograd.grad(
            orca_rewards(g, smooth=0.2, log=True).sum(), g)[0],
        "lengths": lambda: orca_rewards(cost, demo_lengths=torch.tensor(3, device="cpu"),
                                        smooth=0.2),
        "dtw": lambda: dtw_rewards(cost),
        "temporal_ot": lambda: temporal_ot_rewards(cost),
        "cost_matrix": lambda: cost_matrix(x, y),
    }


@pytest.mark.parametrize("lead", [(), (1,), (3,)])
def test_results_are_the_cpu_ones_under_a_meta_default_device(lead):
    cost = torch.rand(*lead, 7, 5)
    x, y = torch.rand(*lead, 7, 3), torch.rand(5, 3)
    want = {k: f() for k, f in _calls(cost, x, y).items()}
    with torch.device("meta"):
        got = {k: f() for k, f in _calls(cost, x, y).items()}
    for k in want:
        assert got[k].device.type == "cpu", k
        torch.testing.assert_close(got[k], want[k], msg=k)


@pytest.mark.parametrize("shape", [(5, 4), (2, 3, 5, 4)])
@pytest.mark.parametrize("smooth", [0.0, 0.3])
def test_a_non_finite_cost_with_lengths_and_a_gradient_names_its_index(shape, smooth):
    cost = torch.rand(*shape)
    cost[(0,) * (len(shape) - 2) + (0, 3)] = math.inf
    with pytest.raises(ValueError, match=r"cost contains inf \(first at index \((0, )*3\)"):
        orca_rewards(cost.requires_grad_(), demo_lengths=torch.tensor(4), smooth=smooth)
