"""TemporalOT fast paths: band-only iterations (taken when the band holds under 1/8 of the entries)
equal the dense masked Sinkhorn and the float64 loop reference."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from orca_torch.functional import stretched_identity_band, temporal_ot_rewards
from orca_torch.testing import baselines as ref

# (T, N, mask_k): every case has a band under 1/8 dense and no empty column (T >= N)
CASES = [(60, 60, 2), (90, 45, 1), (41, 40, 1), (200, 120, 5), (70, 33, 0)]


@pytest.mark.parametrize("T,N,k", CASES)
def test_banded_path_is_taken_and_matches_the_loop_reference(T, N, k):
    band = stretched_identity_band(T, N, k)
    assert 8 * int(band.sum()) < T * N  # the cases really exercise the band-only path
    g = torch.Generator().manual_seed(T * N + k)
    cost = torch.rand(3, T, N, generator=g, dtype=torch.float64) * 2
    got = temporal_ot_rewards(cost, mask_k=k)
    dense, _ = temporal_ot_rewards(cost, mask_k=k, return_assignment=True)  # dense path
    torch.testing.assert_close(got, dense, rtol=1e-12, atol=1e-15)
    for b in range(3):
        want, _ = ref.temporal_ot(cost[b].numpy(), mask_k=k)
        assert np.abs(got[b].numpy() - want).max() <= 1e-6


def test_banded_path_float32_and_leading_dims():
    g = torch.Generator().manual_seed(7)
    cost = torch.rand(2, 3, 64, 48, generator=g) * 2
    got = temporal_ot_rewards(cost, mask_k=2)
    assert got.shape == (2, 3, 64) and got.dtype == torch.float32
    dense, _ = temporal_ot_rewards(cost, mask_k=2, return_assignment=True)
    torch.testing.assert_close(got, dense, rtol=1e-5, atol=1e-7)


def test_cpu_chunks_of_problems_change_nothing():
    # 2**21 bytes / (64 * 64 * 8) = 64 problems per chunk: 70 problems cross a boundary
    g = torch.Generator().manual_seed(3)
    cost = torch.rand(70, 64, 64, generator=g, dtype=torch.float64) * 2
    batched = temporal_ot_rewards(cost)
    one_by_one = torch.cat([temporal_ot_rewards(cost[i : i + 1]) for i in range(70)])
    torch.testing.assert_close(batched, one_by_one, rtol=1e-12, atol=1e-15)
    _, plan = temporal_ot_rewards(cost, return_assignment=True)
    assert plan.shape == (70, 64, 64)
    torch.testing.assert_close(plan[69], temporal_ot_rewards(cost[69], return_assignment=True)[1])
