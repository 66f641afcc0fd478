"""Tests a hand mutation test showed missing: each fails when the line it guards is flipped.

* the calibrated and progress scales at tau other than 1, against a float64 reference made
  from ORCA_SPEC.md and SequenceReward's formulas (tau must cancel exactly);
* an infinite reward with ``on_limit="warn"`` still raises (non-finite always raises);
* a schedule of three stages: the active stage switches at both bounds, a state_dict round
  trip keeps the step and the stage, a state whose stage contradicts its step is refused;
* the performance profile counts ``score > tau`` (strictly) at thresholds equal to scores,
  and its default thresholds on all-positive scores start at 0.
"""

from __future__ import annotations

import math
import warnings

import numpy as np
import pytest
import torch

from orca_torch import ORCAReward, SequenceReward
from orca_torch.rewards import RewardSanityError, RewardSchedule
from orca_torch.training.stats import default_taus, performance_profile


# ------------------------------------------------------------------ float64 references
def _euclid(x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    """(T, F), (N, F) -> (T, N) Euclidean distances, float64, from differences."""
    return (x.double()[:, None, :] - y.double()[None, :, :]).pow(2).sum(-1).sqrt()


def _log_coverage(cost: torch.Tensor, tau: float) -> torch.Tensor:
    """The spec's ordered coverage in log space, a plain loop: (T, N) -> (T, N).

    cov[t, 0] = max(cov[t-1, 0], P[t, 0]); cov[t, j] = max(cov[t-1, j], cov[t, j-1] P[t, j])
    for 1 <= j <= N-2; the last column is not accumulated: cov[t, N-1] = cov[t, N-2] P."""
    T, N = cost.shape
    logp = -cost / tau
    L = torch.full((T, N), -math.inf, dtype=torch.float64)
    for t in range(T):
        for j in range(N):
            if N == 1:
                L[t, 0] = logp[t, 0]
                continue
            here = logp[t, 0] if j == 0 else L[t, j - 1] + logp[t, j]
            if j == N - 1 or t == 0:
                L[t, j] = here
            else:
                L[t, j] = max(float(L[t - 1, j]), float(here))
    return L


def _cost_unit(demo: torch.Tensor) -> float:
    """The demo's median cost between two different frames (torch's lower median)."""
    c = _euclid(demo, demo)
    n = c.shape[0]
    off = sorted(float(c[i, j]) for i in range(n) for j in range(n) if i != j)
    return off[(len(off) - 1) // 2]


def _reference(scale: str, x: torch.Tensor, demo: torch.Tensor, tau: float) -> torch.Tensor:
    """SequenceReward(scale=...)'s rewards (B, T) from its docstring's formulas: the shape in
    the demo's own cost unit s, times 10 / |summed shape of the first trajectory|."""
    N, s = demo.shape[0], _cost_unit(demo)
    shaped = []
    for xb in x:
        L = _log_coverage(_euclid(xb, demo), tau)  # at tau: tau * L = -(in-order cost)
        mu = -tau * L[:, N - 1] / (N * s)  # the cost per subgoal, in the demo's unit
        if scale == "calibrated":
            shaped.append(torch.exp(-5.0 * mu))
        else:  # progress: 0.9 exp(-10 mu) + 0.1 mean_j exp(4 tau / s (L_j - L_{j-1}))
            prev = torch.cat([torch.zeros(L.shape[0], 1, dtype=L.dtype), L[:, :-1]], 1)
            q = torch.exp(4.0 * tau / s * (L - prev))
            shaped.append(0.9 * torch.exp(-10.0 * mu) + 0.1 * q.mean(-1))
    shaped = torch.stack(shaped)
    return shaped * (10.0 / shaped[0].sum())


# ------------------------------------------------------------------ calibrated / progress
@pytest.mark.parametrize("scale", ["calibrated", "progress"])
def test_demo_unit_scales_at_tau_other_than_one_match_the_reference(scale):
    torch.manual_seed(0)
    demo = torch.rand(6, 3, dtype=torch.float64)
    # in order with noise, reversed, and stopped half way: rewards of every size
    x = torch.stack([demo + 0.05 * torch.randn(6, 3, dtype=torch.float64),
                     demo.flip(0), demo[[0, 1, 2, 2, 2, 2]]])
    out = {}
    for tau in (3.0, 0.3, 1.0):
        module = ORCAReward(demo, metric="euclidean", tau=tau, scale=scale)
        out[tau] = module(x)
        ref = _reference(scale, x, demo, tau)
        torch.testing.assert_close(out[tau], ref, rtol=1e-10, atol=1e-12)
    # tau cancels: the same rewards at every tau (the reference is computed at each tau)
    torch.testing.assert_close(out[3.0], out[0.3], rtol=1e-10, atol=1e-12)
    # and the shape is not flat: it ranks the in-order walk first
    assert out[3.0][0].sum() > out[3.0][1].sum() and out[3.0][0].sum() > out[3.0][2].sum()


# ------------------------------------------------------------------ limits
def test_an_infinite_reward_raises_even_with_on_limit_warn():
    demo = torch.rand(5, 2)
    x = demo[None]  # a perfect match: rewards near 1, times 1e300 -> inf in float32
    module = ORCAReward(demo, metric="euclidean", tau=1.0, scale=1e300, on_limit="warn")
    with warnings.catch_warnings():
        warnings.simplefilter("error", RuntimeWarning)  # a warning instead fails too
        with pytest.raises(RewardSanityError, match=r"reached inf \(beyond float64\)"):
            module(x)
    # a finite reward beyond the limit only warns with on_limit="warn" and is returned
    finite = ORCAReward(demo, metric="euclidean", tau=1.0, scale=1e6, on_limit="warn")
    with pytest.warns(RuntimeWarning, match="beyond reward_limit=10000"):
        r = finite(x)
    assert torch.isfinite(r).all() and float(r.max()) > 1e4
    # and raises with the default on_limit="raise"
    with pytest.raises(RewardSanityError, match="beyond reward_limit=10000"):
        ORCAReward(demo, metric="euclidean", tau=1.0, scale=1e6)(x)


# ------------------------------------------------------------------ a schedule of three
def _three_stages():
    demo = torch.linspace(0, 1, 6)[:, None].repeat(1, 2)
    return RewardSchedule([
        (SequenceReward("temporal_ot", demo, metric="euclidean"), 10),
        (ORCAReward(demo, metric="euclidean", tau=0.5, scale=None), 5),
        (SequenceReward("dtw", demo, metric="euclidean"), None),
    ])


def test_three_stage_schedule_switches_at_both_bounds_and_round_trips():
    s = _three_stages()
    assert s.bounds == [10, 15, math.inf]
    x = torch.rand(2, 7, 2)
    expected = {0: 0, 9: 0, 10: 1, 14: 1, 15: 2, 10**9: 2}
    for step, index in expected.items():
        assert s.index_at(step) == index, step
        s.set_step(step)
        assert int(s.active_index) == index and s.active is s.stages[index]
        assert s.method == ["temporal_ot", "orca", "dtw"][index]
        torch.testing.assert_close(s(x), s.stages[index](x))  # the active stage rewards
    for step in (12, 15):
        s.set_step(step)
        state = s.state_dict()
        fresh = _three_stages()
        fresh.load_state_dict(state)
        assert int(fresh.step) == step and int(fresh.active_index) == s.index_at(step)
        assert fresh.active.method == s.active.method
        torch.testing.assert_close(fresh(x), s(x))


def test_schedule_refuses_a_state_whose_stage_contradicts_its_step():
    s = _three_stages()
    s.set_step(12)
    state = s.state_dict()
    state["active_index"] = torch.tensor(2)  # step 12 is stage 1's
    fresh = _three_stages()
    with pytest.raises(RuntimeError, match=r"step 12 with active stage 2.*uses stage 1"):
        fresh.load_state_dict(state)
    assert int(fresh.step) == 0 and int(fresh.active_index) == 0  # nothing was loaded
    # a state saved by a schedule with other step counts
    demo = torch.linspace(0, 1, 6)[:, None].repeat(1, 2)
    longer = RewardSchedule([
        (SequenceReward("temporal_ot", demo, metric="euclidean"), 20),
        (ORCAReward(demo, metric="euclidean", tau=0.5, scale=None), 5),
        (SequenceReward("dtw", demo, metric="euclidean"), None),
    ])
    longer.set_step(16)  # stage 0 there, stage 2 here
    with pytest.raises(RuntimeError, match="other step counts"):
        fresh.load_state_dict(longer.state_dict())
    state = s.state_dict()
    state["step"] = torch.tensor(-1)
    with pytest.raises(RuntimeError, match="count from 0"):
        fresh.load_state_dict(state)


# ------------------------------------------------------------------ performance profile
def test_performance_profile_is_strictly_above_at_thresholds_equal_to_scores():
    # the docstring: fraction(tau) = mean over tasks of the fraction of runs with score > tau
    scores = {"m": {"a": [0.2, 0.6], "b": [0.5, 0.9, 0.9]}}
    taus = [0.2, 0.5, 0.6, 0.9]
    p = performance_profile(scores, taus, n_resamples=50)["m"]
    # a: 0.6 > 0.2 (not 0.2 itself); b: all three > 0.2 ... at 0.9 nothing is above
    expected = [(1 / 2 + 3 / 3) / 2, (1 / 2 + 2 / 3) / 2, (0 / 2 + 2 / 3) / 2, 0.0]
    np.testing.assert_allclose(p.fraction, expected, rtol=0, atol=1e-15)
    np.testing.assert_array_equal(p.taus, taus)
    below = performance_profile(scores, [0.2 - 1e-12], n_resamples=50)["m"]
    assert float(below.fraction[0]) == 1.0


def test_default_taus_on_all_positive_scores_start_at_zero():
    scores = {"m": {"a": [2.0, 3.0], "b": [5.0]}, "n": {"a": [4.0], "b": [2.5, 3.5]}}
    taus = default_taus(scores)
    # from min(0, lowest score) = 0 (not the lowest score, 2) to the highest score, 5
    np.testing.assert_array_equal(taus, np.linspace(0.0, 5.0, 101))
    assert taus[0] == 0.0 and taus[-1] == 5.0 and len(taus) == 101
    np.testing.assert_array_equal(default_taus(scores, num=11), np.linspace(0.0, 5.0, 11))
    profiles = performance_profile(scores, n_resamples=50)
    for p in profiles.values():
        np.testing.assert_array_equal(p.taus, taus)
        assert p.fraction[0] == 1.0 and p.fraction[-1] == 0.0  # all > 0, none > the max
    # at tau = 2.0 (taus[40]) the profile of "m" counts a's 3.0 and b's 5.0: (1/2 + 1) / 2
    assert taus[40] == 2.0 and profiles["m"].fraction[40] == 0.75
    # all scores 0: the range cannot be empty, it is [0, 1]
    np.testing.assert_array_equal(default_taus({"m": {"a": [0.0, 0.0]}}), np.linspace(0, 1, 101))
