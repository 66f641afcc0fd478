"""Memory, for cost_matrix: a call too large for the machine fails at once with a message
saying how much it needs and how to chunk; one that fits is chunked over rollouts so that
only its (B, D, T, N) result is full-size, with the same values and gradients."""

from __future__ import annotations

import re

import pytest
import torch

import orca_torch.functional.cost as cost_mod
from orca_torch.functional import cost_matrix


def test_a_result_larger_than_the_machine_fails_fast_with_the_size_and_a_fix():
    # an expanded view: no memory behind the input, a ~15 PiB result
    x = torch.zeros(1, 1000, 8).expand(2**22, 1000, 8)
    y = torch.zeros(1000, 8)
    with pytest.raises(MemoryError) as info:
        cost_matrix(x, y)
    msg = str(info.value)
    assert "(B, D, T, N) = (4194304, 1, 1000, 1000) torch.float32" in msg
    assert "15625.0 GiB" in msg and "available on cpu" in msg
    assert re.search(r"for xb in x\.split\(\d+\)", msg)


@pytest.fixture
def small_machine(monkeypatch):
    """Pretend that only 4 MiB are free, and check every call (not only large ones)."""
    monkeypatch.setattr(cost_mod, "_available_bytes", lambda device: 4 << 20)
    monkeypatch.setattr(cost_mod, "_MEMORY_CHECK_BYTES", 0)


def test_the_suggested_chunk_fits(small_machine):
    x, y = torch.rand(64, 50, 3), torch.rand(2, 40, 3)  # result 64 * 2 * 50 * 40 * 4 = 1 MiB
    cost_matrix(x[:8], y)  # fits
    x = torch.rand(400, 50, 3)  # 6.1 MiB: does not
    with pytest.raises(MemoryError, match=r"6\.1 MiB.*about 4\.0 MiB are available") as info:
        cost_matrix(x, y)
    fit = int(re.search(r"x\.split\((\d+)\)", str(info.value)).group(1))
    assert 1 <= fit < 400
    parts = [cost_matrix(xb, y) for xb in x.split(fit)]  # the fix works as written
    assert torch.cat(parts).shape == (400, 2, 50, 40)


def test_even_one_rollout_too_large_says_to_split_the_demos(small_machine):
    x, y = torch.rand(2, 100, 3), torch.rand(30, 100, 3)  # one rollout: 1.1 MiB x 7
    with pytest.raises(MemoryError, match=r"even one rollout against the 30 demos.*y\.split"):
        cost_matrix(x, y)


@pytest.mark.parametrize("metric", ["cosine", "euclidean", "sqeuclidean"])
@pytest.mark.parametrize("F", [3, 80])
def test_chunking_over_rollouts_changes_no_value_or_gradient(monkeypatch, metric, F):
    g = torch.Generator().manual_seed(0)
    x = torch.randn(7, 6, F, generator=g, dtype=torch.float64, requires_grad=True)
    y = torch.randn(3, 5, F, generator=g, dtype=torch.float64, requires_grad=True)
    kw = dict(metric=metric, context=3, x_lengths=torch.tensor([6, 2, 1, 6, 5, 3, 4]),
              y_lengths=torch.tensor([5, 1, 3]))
    w = torch.rand(7, 3, 6, 5, generator=g, dtype=torch.float64)

    def run():
        c = cost_matrix(x, y, **kw)
        gx, gy = torch.autograd.grad((c.nan_to_num() * w).sum(), (x, y))
        return c, gx, gy

    whole = run()
    # two rollouts per chunk (7 = 2 + 2 + 2 + 1), and a chunk of frames smaller than T
    monkeypatch.setattr(cost_mod, "_CHUNK_ELEMENTS", 2 * 3 * 6 * 5)
    chunked = run()
    assert chunked[0].grad_fn is not None
    for a, b in zip(whole, chunked, strict=True):
        torch.testing.assert_close(a, b, equal_nan=True, atol=1e-12, rtol=0)
    assert torch.isnan(whole[0][2, :, 1:]).all() and torch.isnan(whole[0][:, 1, :, 1:]).all()
