"""Threshold, final-frame, even and the stretched-identity band against loop references."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from orca_torch.functional.simple import (
    even_rewards,
    final_frame_rewards,
    stretched_identity_band,
    threshold_rewards,
)
from orca_torch.testing import baselines as ref

SHAPES = [(1, 1), (1, 5), (5, 1), (2, 2), (3, 7), (7, 3), (12, 5), (5, 12), (30, 100), (40, 9)]
DEVICES = ["cpu", pytest.param("cuda", marks=pytest.mark.skipif(
    not torch.cuda.is_available(), reason="no CUDA device"))]


@pytest.mark.parametrize("T,N", SHAPES)
@pytest.mark.parametrize("k", [0, 1, 3, 10])
def test_band_matches_loop(T, N, k):
    got = stretched_identity_band(T, N, k).double().numpy()
    np.testing.assert_array_equal(got, ref.band(T, N, k))


def test_band_t_lt_n_quirk_only_last_columns_own_rows():
    b = stretched_identity_band(3, 10, 0)
    assert b.nonzero().tolist() == [[0, 7], [1, 8], [2, 9]]


def test_band_ragged_equals_unpadded():
    m = torch.tensor([3, 7, 12, 1])
    n = torch.tensor([9, 2, 12, 5])
    b = stretched_identity_band(12, 12, 2, learner_lengths=m, demo_lengths=n)
    for i in range(4):
        want = np.zeros((12, 12))
        want[: m[i], : n[i]] = ref.band(int(m[i]), int(n[i]), 2)
        np.testing.assert_array_equal(b[i].double().numpy(), want)


CASES = [
    (threshold_rewards, lambda c: ref.threshold(c, 0.9, 1.0), {}),
    (threshold_rewards, lambda c: ref.threshold(c, 0.5, 0.7), {"threshold": 0.5, "tau": 0.7}),
    (final_frame_rewards, ref.final_frame, {}),
    (even_rewards, lambda c: ref.even(c, 10), {}),
    (even_rewards, lambda c: ref.even(c, 2), {"mask_k": 2}),
]
IDS = ["threshold", "threshold-cfg", "final_frame", "even", "even-k2"]


def _costs(T, N, seed=0, low=0.0, high=0.3):
    g = torch.Generator().manual_seed(seed + 97 * T + N)
    return low + (high - low) * torch.rand(T, N, generator=g, dtype=torch.float64)


@pytest.mark.parametrize("fn,loop,cfg", CASES, ids=IDS)
@pytest.mark.parametrize("T,N", SHAPES)
def test_matches_loop_reference(fn, loop, cfg, T, N):
    # small costs so that the threshold tracker actually advances
    c = _costs(T, N)
    r, a = fn(c, return_assignment=True, **cfg)
    want_r, want_a = loop(c.numpy())
    np.testing.assert_allclose(r.numpy(), want_r, atol=1e-12, rtol=0)
    np.testing.assert_allclose(a.numpy(), want_a, atol=1e-12, rtol=0)


def test_threshold_advances_through_subgoals():
    c = torch.full((6, 3), 5.0)
    c[0, 0] = c[1, 1] = c[2, 2] = 0.0
    r = threshold_rewards(c)
    # s: 0 -> 1 -> 2 then stuck at the last subgoal (whose cost is high again)
    np.testing.assert_allclose(r.numpy(), [1 / 3, 2 / 3, 1.0] + [(np.exp(-5) + 2) / 3] * 3)


@pytest.mark.parametrize("fn,loop,cfg", CASES, ids=IDS)
@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_batched_equals_per_sample_and_ragged_equals_unpadded(fn, loop, cfg, device, dtype):
    B, D, T, N = 2, 3, 11, 8
    g = torch.Generator().manual_seed(3)
    c = (0.3 * torch.rand(B, D, T, N, generator=g, dtype=torch.float64)).to(device, dtype)
    r, a = fn(c, return_assignment=True, **cfg)
    assert r.shape == (B, D, T) and a.shape == (B, D, T, N) and r.dtype == dtype
    for b in range(B):
        for d in range(D):
            rb, ab = fn(c[b, d], return_assignment=True, **cfg)
            torch.testing.assert_close(r[b, d], rb, atol=0, rtol=0)
            torch.testing.assert_close(a[b, d], ab, atol=0, rtol=0)
    n = torch.tensor([8, 3, 1], device=device)  # per demo, broadcast over B
    m = torch.tensor([[11, 4, 1], [7, 11, 2]], device=device)
    padded = c.clone()
    for b in range(B):
        for d in range(D):
            padded[b, d, m[b, d]:, :] = float("nan")
            padded[b, d, :, n[d]:] = float("nan")
    r, a = fn(padded, demo_lengths=n, learner_lengths=m, return_assignment=True, **cfg)
    for b in range(B):
        for d in range(D):
            mm, nn = int(m[b, d]), int(n[d])
            rb, ab = fn(c[b, d, :mm, :nn], return_assignment=True, **cfg)
            torch.testing.assert_close(r[b, d, :mm], rb, atol=1e-6, rtol=1e-6)
            assert (r[b, d, mm:] == 0).all()
            torch.testing.assert_close(a[b, d, :mm, :nn], ab, atol=1e-6, rtol=1e-6)
            assert (a[b, d, mm:] == 0).all() and (a[b, d, :, nn:] == 0).all()
