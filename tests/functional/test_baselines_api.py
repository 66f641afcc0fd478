"""Bad-input errors, the registry and the paper's failure modes for the baselines."""

from __future__ import annotations

import pytest
import torch

from orca_torch.functional import get_reward_fn, reward_fn_defaults, reward_fn_names
from orca_torch.functional.dtw import dtw_rewards
from orca_torch.functional.ot import ot_rewards
from orca_torch.functional.simple import even_rewards, final_frame_rewards, threshold_rewards
from orca_torch.functional.temporal_ot import temporal_ot_rewards

ALL = [ot_rewards, temporal_ot_rewards, dtw_rewards, threshold_rewards, final_frame_rewards,
       even_rewards]
IDS = ["ot", "temporal_ot", "dtw", "threshold", "final_frame", "even"]


@pytest.mark.parametrize("fn", ALL, ids=IDS)
def test_bad_inputs(fn):
    with pytest.raises(ValueError, match="at least 2 dims"):
        fn(torch.rand(5))
    with pytest.raises(ValueError, match="at least one learner frame"):
        fn(torch.rand(0, 4))
    with pytest.raises(ValueError, match="at least one learner frame"):
        fn(torch.rand(3, 0))
    with pytest.raises(TypeError, match="floating-point"):
        fn(torch.ones(3, 4, dtype=torch.long))
    with pytest.raises(TypeError, match="torch.Tensor"):
        fn([[0.0, 1.0]])
    for bad in (float("nan"), float("inf"), float("-inf")):
        c = torch.rand(2, 6, 5)
        c[1, 2, 3] = bad
        with pytest.raises(ValueError, match="cost contains (NaN|inf)"):
            fn(c)
    with pytest.raises(ValueError, match=r"demo_lengths must lie in \[1, N=5\]"):
        fn(torch.rand(2, 6, 5), demo_lengths=torch.tensor([6, 2]))
    with pytest.raises(ValueError, match=r"learner_lengths must lie in \[1, T=6\]"):
        fn(torch.rand(2, 6, 5), learner_lengths=torch.tensor([0, 2]))
    with pytest.raises(ValueError, match="does not broadcast"):
        fn(torch.rand(2, 6, 5), demo_lengths=torch.tensor([1, 2, 3]))
    with pytest.raises(TypeError, match="must hold integers"):
        fn(torch.rand(2, 6, 5), demo_lengths=torch.tensor([1.0, 2.0]))
    if torch.cuda.is_available():
        with pytest.raises(ValueError, match="is on"):
            fn(torch.rand(2, 6, 5, device="cuda"), demo_lengths=torch.tensor([1, 2]))


def test_bad_hyperparameters():
    c = torch.rand(4, 3)
    for fn in (ot_rewards, temporal_ot_rewards):
        for reg in (0.0, -1.0, float("nan")):
            with pytest.raises(ValueError, match="reg must be a finite number > 0"):
                fn(c, reg=reg)
        with pytest.raises(ValueError, match="iters must be >= 1"):
            fn(c, iters=0)
    for fn in (temporal_ot_rewards, even_rewards):
        with pytest.raises(ValueError, match="mask_k must be >= 0"):
            fn(c, mask_k=-1)
        with pytest.raises(TypeError, match="mask_k must be an int"):
            fn(c, mask_k=2.5)
    with pytest.raises(ValueError, match="tau must be a finite number > 0"):
        threshold_rewards(c, tau=0.0)
    with pytest.raises(ValueError, match="threshold must be a probability"):
        threshold_rewards(c, threshold=1.5)
    with pytest.raises(ValueError, match="tol must be a finite number > 0"):
        ot_rewards(c, tol=-1.0)


def test_registry_names_defaults_and_typos():
    assert {"orca", "ot", "temporal_ot", "dtw", "threshold", "final_frame", "even"} <= set(
        reward_fn_names())
    assert reward_fn_defaults("temporal_ot") == {"mask_k": 10, "reg": 0.01, "iters": 100}
    assert reward_fn_defaults("ot") == {"reg": 0.01, "iters": 1000, "tol": 1e-9}
    assert reward_fn_defaults("threshold") == {"threshold": 0.9, "tau": 1.0}
    assert reward_fn_defaults("even") == {"mask_k": 10}
    c = torch.rand(2, 9, 7, dtype=torch.float64)
    torch.testing.assert_close(get_reward_fn("temporal_ot", mask_k=2)(c),
                               temporal_ot_rewards(c, mask_k=2))
    r, a = get_reward_fn("dtw")(c, return_assignment=True)
    torch.testing.assert_close(r, dtw_rewards(c))
    with pytest.raises(ValueError, match="has no option"):
        get_reward_fn("ot", regg=0.1)


# --- the paper's failure modes, on small synthetic trajectories -------------------------

def _traj_cost(learner: torch.Tensor, demo: torch.Tensor) -> torch.Tensor:
    return torch.cdist(learner[:, None].double(), demo[:, None].double())  # (T, N)


DEMO = torch.linspace(0.0, 1.0, 10)  # 10 subgoals along a line, in order


def test_ot_gives_the_reversed_trajectory_as_much_reward_as_in_order():
    forward = torch.linspace(0.0, 1.0, 20)
    reverse = forward.flip(0)
    r_fwd = ot_rewards(_traj_cost(forward, DEMO)).sum()
    r_rev = ot_rewards(_traj_cost(reverse, DEMO)).sum()
    torch.testing.assert_close(r_rev, r_fwd, atol=1e-6, rtol=1e-6)  # order is invisible to OT


def test_dtw_rewards_stopping_short_and_orca_ranks_both_failures_below_in_order():
    orca_mod = pytest.importorskip("orca_torch.functional.orca")
    forward = torch.linspace(0.0, 1.0, 20)
    # Stops at 60% of the way and stays there: DTW maps the unreached subgoals onto the last
    # few learner frames, so for 16 of the 20 steps it pays as well as the in-order rollout.
    short = torch.cat([torch.linspace(0.0, 0.6, 12), torch.full((8,), 0.6)])
    reverse = forward.flip(0)
    c_fwd, c_short, c_rev = (_traj_cost(x, DEMO) for x in (forward, short, reverse))
    d_short, d_fwd = dtw_rewards(c_short), dtw_rewards(c_fwd)
    assert d_short[:16].sum() > 1.2 * d_fwd[:16].sum()  # rewards < 0: within 20%
    assert ot_rewards(c_rev).sum() >= 1.01 * ot_rewards(c_fwd).sum()  # OT: reversed ~ fwd
    orca = orca_mod.orca_rewards
    o_fwd, o_short, o_rev = (orca(c).sum() for c in (c_fwd, c_short, c_rev))
    assert o_fwd > 1.3 * o_short and o_fwd > 5 * o_rev
