"""Batched baselines vs their per-rollout loop references, at the ORCA benchmark sizes.

Run with ``pytest benchmarks/test_baselines_bench.py --benchmark-json
benchmarks/results/baselines_cpu.json``; per-rollout time = time per call / rollouts
(``extra_info["rollouts"]``). CPU, float32, fresh inputs every round, one warm-up round.
"""

from __future__ import annotations

import pytest
import torch

from benchmarks.reference_baselines import run_loop
from orca_torch.functional import get_reward_fn

pytestmark = pytest.mark.benchmark

SIZES = [(1, 100, 100), (256, 100, 100), (1024, 100, 100), (256, 300, 100), (64, 500, 500)]
METHODS = ["temporal_ot", "dtw", "ot", "threshold", "final_frame", "even"]
# loop references are slow (TemporalOT 500x500 ~2 s per rollout): time a few rollouts
LOOP_SIZES = [(100, 100), (300, 100), (500, 500)]


def _cost(B, T, N, seed):
    g = torch.Generator().manual_seed(seed)
    return 2.0 * torch.rand(B, T, N, generator=g)  # cosine-distance range


@pytest.mark.parametrize("B,T,N", SIZES, ids=[f"{b}x{t}x{n}" for b, t, n in SIZES])
@pytest.mark.parametrize("method", METHODS)
def test_batched(benchmark, method, B, T, N):
    fn = get_reward_fn(method)
    seeds = iter(range(10**6))
    benchmark.extra_info.update(rollouts=B, T=T, N=N, impl="batched", method=method)
    rounds = 3 if B * T * N >= 256 * 300 * 100 or method in ("ot", "temporal_ot") else 10
    benchmark.pedantic(fn, setup=lambda: ((_cost(B, T, N, next(seeds)),), {}),
                       rounds=rounds, warmup_rounds=1)


@pytest.mark.parametrize("T,N", LOOP_SIZES, ids=[f"{t}x{n}" for t, n in LOOP_SIZES])
@pytest.mark.parametrize("method", METHODS)
def test_loop_reference(benchmark, method, T, N):
    R = 1 if (T, N) == (500, 500) and method in ("temporal_ot", "ot") else 2
    seeds = iter(range(10**6))
    benchmark.extra_info.update(rollouts=R, T=T, N=N, impl="loop", method=method)
    benchmark.pedantic(run_loop, setup=lambda: ((method, _cost(R, T, N, next(seeds)).numpy()), {}),
                       rounds=2, warmup_rounds=0)


def test_pot_solve_batch_temporal_ot(benchmark):
    """POT's batched log Sinkhorn (torch backend) at (256, 100, 100), 100 fixed iterations."""
    ot_batch = pytest.importorskip("ot.batch")
    from orca_torch.functional.simple import stretched_identity_band

    B, T, N = 256, 100, 100
    band = stretched_identity_band(T, N, 10)
    seeds = iter(range(10**6))

    def pot(c):
        big = torch.where(band, c, 1e4).transpose(1, 2)  # -1e6 in log space at reg 0.01
        return ot_batch.solve_batch(big, reg=0.01, max_iter=100, tol=0.0,
                                    method="log_sinkhorn", grad="detach").plan

    benchmark.extra_info.update(rollouts=B, T=T, N=N, impl="pot_solve_batch",
                                method="temporal_ot")
    benchmark.pedantic(pot, setup=lambda: ((_cost(B, T, N, next(seeds)),), {}),
                       rounds=2, warmup_rounds=1)
