"""Reward modules over tensors and TensorDict batches, checked against the functional core."""

from __future__ import annotations

import copy
import io
import math
import warnings

import pytest
import torch
from tensordict import TensorDict

from orca_torch import ORCAReward, SequenceReward
from orca_torch.functional import (
    cost_matrix,
    get_reward_fn,
    orca_coverage,
    orca_rewards,
    reward_fn_names,
)
from orca_torch.rewards import RewardSanityError, RewardSchedule, parse_reward_schedule

DEVICES = ["cpu"] + (["cuda"] if torch.cuda.is_available() else [])


def _demos(seed=0):
    g = torch.Generator().manual_seed(seed)
    return [torch.rand(7, 3, generator=g), torch.rand(4, 3, generator=g)]


def test_single_demo_matches_functional():
    demo = torch.rand(6, 4)
    x = torch.rand(3, 9, 4)
    m = ORCAReward(demo, tau=0.5, scale=None)
    expected = orca_rewards(cost_matrix(x, demo), tau=0.5)
    torch.testing.assert_close(m(x), expected)
    torch.testing.assert_close(m(x[0]), expected[0])  # unbatched (T, F)


@pytest.mark.parametrize("method", reward_fn_names())
def test_every_method_pools_like_a_loop(method):
    demos = _demos()
    x = torch.rand(3, 6, 3, dtype=torch.float64)
    m = SequenceReward(method, demos, metric="euclidean")
    fn = get_reward_fn(method)
    r = m(x)
    for b in range(3):
        per_demo = [fn(cost_matrix(x[b], d.double(), metric="euclidean")) for d in demos]
        best = max(range(2), key=lambda i: float(per_demo[i].sum()))
        torch.testing.assert_close(r[b], per_demo[best], rtol=1e-5, atol=1e-8)


def test_step_pooling_is_max_over_demos():
    demos = _demos()
    x = torch.rand(2, 5, 3)
    r = ORCAReward(demos, pool="step", metric="euclidean", scale=None)(x)
    per = torch.stack([orca_rewards(cost_matrix(x, d, metric="euclidean")) for d in demos])
    torch.testing.assert_close(r, per.max(0).values)


@pytest.mark.parametrize("method", ["orca", "temporal_ot", "dtw"])
def test_padding_changes_nothing(method):
    demos = _demos(1)
    x = torch.rand(3, 8, 3)
    lengths = torch.tensor([8, 3, 5])
    m = SequenceReward(method, demos, metric="euclidean")
    x_pad = x.clone()
    x_pad[1, 3:] = 1e6  # garbage in the padding
    r = m(x_pad, lengths=lengths)
    for b, n in enumerate(lengths.tolist()):
        torch.testing.assert_close(r[b, :n], m(x[b : b + 1, :n])[0])
        assert (r[b, n:] == 0).all()
    mask = torch.arange(8) < lengths[:, None]
    torch.testing.assert_close(m(x_pad, mask=mask), r)


def test_tensordict_padded_and_flat():
    demos = _demos(2)
    m = ORCAReward(demos, metric="euclidean", tau=0.5, scale=None)
    x = torch.rand(2, 6, 3)
    mask = torch.tensor([[1] * 6, [1] * 4 + [0] * 2]).bool()
    env_r = torch.randn(2, 6, 1)
    td = TensorDict(
        {"next": {"observation": x, "reward": env_r.clone()}, "collector": {"mask": mask}},
        [2, 6],
    )
    out = m(td)
    assert out is td
    assert td["next", "reward"].shape == (2, 6, 1)
    torch.testing.assert_close(td["next", "reward"][..., 0], m(x, mask=mask))
    torch.testing.assert_close(td["next", "env_reward"], env_r)
    m(td)  # relabelling again keeps the environment's reward
    torch.testing.assert_close(td["next", "env_reward"], env_r)

    # flat: two trajectories one after the other (trajectory-mode replay writes)
    flat = TensorDict(
        {
            "next": {"observation": torch.cat([x[0], x[1, :4]]), "reward": torch.zeros(10, 1)},
            "collector": {"traj_ids": torch.tensor([5] * 6 + [9] * 4)},
        },
        [10],
    )
    m(flat)
    torch.testing.assert_close(flat["next", "reward"][:6, 0], m(x[:1])[0])
    torch.testing.assert_close(flat["next", "reward"][6:, 0], m(x[1:, :4])[0])
    # delimited by done alone
    flat2 = TensorDict(
        {
            "next": {
                "observation": flat["next", "observation"],
                "done": (torch.arange(10) == 5)[:, None] | (torch.arange(10) == 9)[:, None],
            }
        },
        [10],
    )
    m(flat2)
    torch.testing.assert_close(flat2["next", "reward"], flat["next", "reward"])


def test_rows_with_several_episodes_are_split_at_done():
    demo = torch.rand(5, 2)
    m = ORCAReward(demo, metric="euclidean", scale=None)
    x = torch.rand(1, 8, 2)
    done = torch.zeros(1, 8, 1, dtype=torch.bool)
    done[0, 2] = True
    td = TensorDict({"next": {"observation": x, "done": done}}, [1, 8])
    m(td)
    torch.testing.assert_close(td["next", "reward"][0, :3, 0], m(x[:, :3])[0])
    torch.testing.assert_close(td["next", "reward"][0, 3:, 0], m(x[:, 3:])[0])


def test_return_info():
    demos = _demos(3)
    x = torch.rand(2, 5, 3)
    r, info = ORCAReward(demos, tau=0.7, scale=None)(x, return_info=True)
    assert info["cost"].shape == (2, 2, 5, 7)
    k = info["demo_index"]
    assert k.shape == (2,)
    for b in range(2):
        d = demos[int(k[b])]
        cov = orca_coverage(cost_matrix(x[b], d), tau=0.7).exp()
        n = d.shape[0]
        torch.testing.assert_close(info["assignment"][b, int(k[b]), :, :n], cov)
        torch.testing.assert_close(r[b], cov[:, n - 1])


@pytest.mark.parametrize("pool", ["trajectory", "step"])
def test_demo_index_has_the_pool_s_shape_with_one_demo_as_with_several(pool):
    x = torch.rand(2, 5, 3)
    want = (2,) if pool == "trajectory" else (2, 5)
    for method in reward_fn_names():
        for scale in (None, "auto"):
            kw = dict(metric="euclidean", pool=pool)
            if scale is None:
                kw["scale"] = None
            one = SequenceReward(method, _demos()[0], **kw)
            several = SequenceReward(method, _demos(), **kw)
            _, info_one = one(x, return_info=True)
            _, info_several = several(x, return_info=True)
            assert info_one["demo_index"].shape == want, (method, scale)
            assert info_several["demo_index"].shape == want, (method, scale)
            assert not bool(info_one["demo_index"].any())  # the one demo, index 0


def test_a_reward_exactly_at_reward_limit_is_accepted_and_one_beyond_it_is_not():
    demo, x = torch.rand(5, 2), torch.rand(2, 6, 2) * 2
    for method in ("dtw", "orca"):
        free = SequenceReward(method, demo, metric="euclidean", scale=3.0, reward_limit=None)
        r = free(x)
        top = float(r.abs().max())
        at = SequenceReward(method, demo, metric="euclidean", scale=3.0, reward_limit=top)
        torch.testing.assert_close(at(x), r, rtol=0, atol=0)
        below = SequenceReward(method, demo, metric="euclidean", scale=3.0,
                               reward_limit=math.nextafter(top, 0.0))
        with pytest.raises(RewardSanityError, match="beyond reward_limit"):
            below(x)


def test_first_episode_scale_from_tiny_rewards():
    # log rewards ~ -2000 per step: 0 in float32 and float64 alike
    demo = torch.zeros(20, 2)
    far = torch.full((3, 10, 2), 10.0)
    far[1:] += torch.rand(2, 10, 2)  # later trajectories differ from the first
    m = ORCAReward(demo, metric="euclidean", tau=0.1, scale="first_episode", reward_limit=None)
    assert float(orca_rewards(cost_matrix(far, demo, metric="euclidean"), tau=0.1).max()) == 0.0
    r = m(far)
    assert torch.isfinite(r).all()
    # the first trajectory (not the batch mean) sums to target_return
    torch.testing.assert_close(r[0].sum(), torch.tensor(10.0))
    assert float(r[1].sum()) != pytest.approx(10.0)
    assert bool(m.scale_fixed) and float(m.log_scale) > 700 and math.isinf(m.scale_factor)
    # the scale stays fixed and travels in the state_dict
    m2 = ORCAReward(demo, metric="euclidean", tau=0.1, scale="first_episode")
    m2.load_state_dict(m.state_dict())
    torch.testing.assert_close(m2(far), r)
    torch.testing.assert_close(m(far[1:]), r[1:])  # later calls keep the first factor
    m.reset_scale()
    assert not bool(m.scale_fixed)


def test_exploding_rewards_raise_or_warn_and_are_never_clipped():
    demo = torch.zeros(20, 2)
    far, near = torch.full((1, 10, 2), 10.0), torch.zeros(1, 10, 2)
    m = ORCAReward(demo, metric="euclidean", tau=0.1, scale="first_episode")
    m(far)  # fixes a factor of ~1e870 (in log space)
    with pytest.raises(RewardSanityError, match=r"reward_limit=10000.*raise tau.*bounded"):
        m(near)  # a perfect trajectory is astronomically better
    w = ORCAReward(demo, metric="euclidean", tau=1.0, scale=1e6, on_limit="warn")
    with pytest.warns(RuntimeWarning, match=r"reached 1e\+06.*reward_limit=10000"):
        r = w(near)
    assert float(r.max()) == pytest.approx(1e6)  # not clipped
    # a reward beyond float32 is inf in the returned dtype: an error even without a limit
    huge = ORCAReward(demo, metric="euclidean", tau=1.0, scale=1e39, reward_limit=None)
    with pytest.raises(RewardSanityError, match="inf"):
        huge(near)
    # a first episode summing to exactly 0 gives no factor (threshold: P underflows to 0)
    zero = SequenceReward("threshold", demo, metric="euclidean", tau=0.01, scale="first_episode")
    with pytest.raises(RewardSanityError, match=r"sum to 0.*raise tau"):
        zero(far)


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


def test_numeric_scale_and_first_episode_for_baselines():
    x = torch.rand(4, 6, 3)
    raw = SequenceReward("ot", _demos(), metric="euclidean")(x)
    torch.testing.assert_close(SequenceReward("ot", _demos(), metric="euclidean", scale=2.5)(x),
                               raw * 2.5)
    m = SequenceReward("ot", _demos(), metric="euclidean", scale="first_episode")
    r = m(x)
    torch.testing.assert_close(r, raw * (10.0 / raw[0].sum().abs()))
    for bad in (0.0, -1.0, float("nan"), "first_batch", True):
        with pytest.raises(ValueError, match="scale"):
            SequenceReward("ot", _demos(), scale=bad)


class _Relative(torch.nn.Module):
    """Trajectory features: displacement since the reset frame, divided by a buffer."""

    def __init__(self, spread: float):
        super().__init__()
        self.register_buffer("spread", torch.tensor(spread))
        self.seen_lengths = None

    def forward(self, x, lengths=None):
        self.seen_lengths = lengths
        return (x - x[:, :1]) / self.spread


def test_trajectory_features_see_the_reset_frame_first():
    g = torch.Generator().manual_seed(0)
    demo = torch.rand(7, 3, generator=g)
    feats = _Relative(2.0)
    m = ORCAReward(demo, trajectory_features=feats, metric="euclidean", tau=0.5, scale=None)
    # the demo's features are computed over all its frames, frame 0 its reset frame
    torch.testing.assert_close(m.demo_features[0], (demo - demo[:1]) / 2.0)
    x, x0 = torch.rand(3, 5, 3, generator=g), torch.rand(3, 3, generator=g)
    r = m(x, initial=x0)
    expected = orca_rewards(cost_matrix((x - x0[:, None]) / 2.0, m.demo_features[0],
                                        metric="euclidean"), tau=0.5)
    torch.testing.assert_close(r, expected)
    # a shifted scene (learner and reset frame moved together) gets the same rewards
    torch.testing.assert_close(m(x + 5.0, initial=x0 + 5.0), r)
    # ragged: lengths reach the features with the reset frame counted
    lengths = torch.tensor([5, 2, 4])
    rr = m(x, initial=x0, lengths=lengths)
    assert feats.seen_lengths.tolist() == [6, 3, 5]
    for b, n in enumerate(lengths.tolist()):
        torch.testing.assert_close(rr[b, :n], m(x[b : b + 1, :n], initial=x0[b : b + 1])[0])
    with pytest.raises(ValueError, match="reset frame: pass initial="):
        m(x)
    # the features' state is part of the module's
    assert "trajectory_features.spread" in m.state_dict()


def test_trajectory_features_from_a_tensordict_read_the_root_observation():
    g = torch.Generator().manual_seed(1)
    demo = torch.rand(6, 2, generator=g)
    m = ORCAReward(demo, trajectory_features=lambda x: x - x[:, :1], metric="euclidean", scale=None)
    obs = torch.rand(2, 5, 2, generator=g)  # the frame each step starts from
    nxt = torch.cat([obs[:, 1:], torch.rand(2, 1, 2, generator=g)], 1)  # the frame reached
    td = TensorDict({"observation": obs, "next": {"observation": nxt}}, [2, 5])
    m(td)
    torch.testing.assert_close(td["next", "reward"][..., 0], m(nxt, initial=obs[:, 0]))
    with pytest.raises(KeyError, match="reset frames"):
        m(TensorDict({"next": {"observation": nxt}}, [2, 5]))


def test_reward_schedule_switches_and_keeps_every_scale():
    demo = torch.rand(6, 2)
    x = torch.rand(2, 6, 2)
    tot = SequenceReward("temporal_ot", demo, metric="euclidean", scale="first_episode")
    orca = ORCAReward(demo, metric="euclidean", scale="first_episode")
    s = RewardSchedule.from_spec(
        "temporal_ot:300,orca", {"temporal_ot": tot, "orca": orca}.__getitem__
    )
    assert [m.method for m in s.stages] == ["temporal_ot", "orca"]
    s.set_step(299)
    torch.testing.assert_close(s(x), tot(x))
    s.set_step(300)
    assert s.active is orca and s.method == "orca"
    torch.testing.assert_close(s(x)[0].sum(), torch.tensor(10.0))
    state = s.state_dict()
    assert int(state["active_index"]) == 1 and int(state["step"]) == 300
    assert bool(state["stages.0.scale_fixed"]) and bool(state["stages.1.scale_fixed"])
    fresh = RewardSchedule([(SequenceReward("temporal_ot", demo, metric="euclidean",
                                            scale="first_episode"), 300),
                            (ORCAReward(demo, metric="euclidean", scale="first_episode"), None)])
    fresh.load_state_dict(state)
    assert fresh.active.method == "orca"
    torch.testing.assert_close(fresh(x), s(x))
    with pytest.raises(ValueError, match="needs a step count"):
        parse_reward_schedule("temporal_ot,orca")
    with pytest.raises(ValueError, match="drop its ':5'"):
        parse_reward_schedule("orca:5")
    with pytest.raises(ValueError, match="same out_key"):
        RewardSchedule([(tot, 3), (ORCAReward(demo, out_key="r"), None)])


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


def test_bounded_is_per_subgoal_geometric_mean():
    demos = _demos(4)
    x = torch.rand(2, 6, 3) * 3
    m = ORCAReward(demos, metric="euclidean", scale="bounded", pool="step")
    r = m(x)
    per = torch.stack(
        [orca_rewards(cost_matrix(x, d, metric="euclidean"), log=True) / d.shape[0] for d in demos]
    )
    torch.testing.assert_close(r, per.max(0).values.exp())
    assert (r > 0).all() and (r <= 1).all()


def test_gradients_reach_a_trainable_encoder():
    torch.manual_seed(0)
    enc = torch.nn.Linear(3, 4)
    m = ORCAReward(_demos(), encoder=enc, smooth=0.1, metric="euclidean", scale="bounded")
    m(torch.rand(2, 5, 3)).sum().backward()
    assert enc.weight.grad is not None
    assert torch.isfinite(enc.weight.grad).all() and enc.weight.grad.abs().sum() > 0


def test_state_dict_and_torch_save_round_trip():
    m = ORCAReward(_demos(), tau=0.3, metric="euclidean", scale="first_episode")
    x = torch.rand(2, 5, 3)
    r = m(x)
    buf = io.BytesIO()
    torch.save(m, buf)
    buf.seek(0)
    m2 = torch.load(buf, weights_only=False)
    torch.testing.assert_close(m2(x), r)
    assert set(m.state_dict()) >= {"demo_features", "demo_lengths", "log_scale", "scale_fixed"}
    torch.testing.assert_close(m.state_dict()["demo_lengths"], torch.tensor([7, 4]))


def test_demo_tensordicts():
    from orca_torch.tasks import make_demo

    states = torch.rand(5, 3)
    demo = make_demo(states, success=torch.zeros(5, dtype=torch.bool))
    x = torch.rand(1, 4, 3)
    torch.testing.assert_close(ORCAReward(demo)(x), ORCAReward(states)(x))


@pytest.mark.parametrize("device", DEVICES)
def test_devices(device):
    m = ORCAReward(_demos(), metric="euclidean").to(device)
    x = torch.rand(2, 5, 3)
    r = m(x.to(device))
    assert r.device.type == device
    torch.testing.assert_close(
        r.cpu(), ORCAReward(_demos(), metric="euclidean")(x), rtol=1e-4, atol=1e-6
    )


# ------------------------------------------------------------------------------ bad input
def test_feature_dims_must_match():
    m = ORCAReward(torch.rand(5, 3))
    with pytest.raises(ValueError, match=r"learner features have 4 dims but the demo features 3"):
        m(torch.rand(2, 6, 4))


def test_empty_demo():
    with pytest.raises(ValueError, match=r"demo 1 is empty"):
        ORCAReward([torch.rand(5, 3), torch.rand(0, 3)])


def test_missing_tensordict_key():
    m = ORCAReward(torch.rand(5, 3))
    td = TensorDict({"observation": torch.rand(2, 4, 3)}, [2, 4])
    with pytest.raises(KeyError, match=r"\('next', 'observation'\)"):
        m(td)
    flat = TensorDict({"next": {"observation": torch.rand(4, 3)}}, [4])
    with pytest.raises(KeyError, match=r"traj_ids.*done"):
        m(flat)


def test_mask_with_no_valid_step():
    m = ORCAReward(torch.rand(5, 3))
    mask = torch.tensor([[True, True], [False, False]])
    with pytest.raises(ValueError, match="no valid step"):
        m(torch.rand(2, 2, 3), mask=mask)
    td = TensorDict(
        {"next": {"observation": torch.rand(2, 2, 3)}, "collector": {"mask": mask}}, [2, 2]
    )
    with pytest.raises(ValueError, match="no valid step"):
        m(td)


def test_bad_options():
    with pytest.raises(ValueError, match="unknown reward method 'nope'"):
        SequenceReward("nope", torch.rand(3, 2))
    with pytest.raises(ValueError, match="scale='bounded' is ORCA's"):
        SequenceReward("dtw", torch.rand(3, 2), scale="bounded")
    with pytest.raises(ValueError, match="has no option"):
        ORCAReward(torch.rand(3, 2), reg=0.1)
    with pytest.raises(ValueError, match="same frame shape"):
        ORCAReward([torch.rand(3, 2), torch.rand(3, 4)])
    with pytest.raises(ValueError, match="prefix"):
        ORCAReward(torch.rand(3, 2))(torch.rand(1, 3, 2), mask=torch.tensor([[True, False, True]]))


@pytest.mark.parametrize("method", reward_fn_names())
def test_empty_batches_give_empty_rewards_and_empty_trajectories_a_clear_error(method):
    m = SequenceReward(method, _demos(), metric="euclidean", scale="first_episode")
    r = m(torch.rand(0, 4, 3))
    assert r.shape == (0, 4)
    assert not bool(m.scale_fixed)  # nothing to fix the first-episode scale from
    with pytest.raises(ValueError, match="T = 0 steps"):
        m(torch.rand(2, 0, 3))


def test_nan_in_valid_data_raises_and_padding_is_masked_never_zeroed():
    """The relabel path (module and TrajectoryRewardTransform) never turns a NaN into a
    reward: NaN learner frames or demo frames raise; NaN in padding changes nothing."""
    from orca_torch.transforms import TrajectoryRewardTransform

    demo = torch.rand(5, 3)
    m = ORCAReward(demo, metric="euclidean", scale="first_episode")
    x = torch.rand(2, 4, 3)
    x[1, 2, 0] = float("nan")
    with pytest.raises(ValueError, match="NaN"):
        m(x)
    td = TensorDict({"next": {"observation": x, "done": torch.zeros(2, 4, 1, dtype=torch.bool)
                              .index_fill_(1, torch.tensor([3]), True)}}, [2, 4])
    with pytest.raises(ValueError, match="NaN"):
        TrajectoryRewardTransform(m).inv(td)
    assert not bool(m.scale_fixed)  # nothing was fixed from a bad batch
    bad_demo = ORCAReward(torch.cat([demo, torch.full((1, 3), float("nan"))]),
                          metric="euclidean")
    with pytest.raises(ValueError, match="NaN"):
        bad_demo(torch.rand(1, 4, 3))
    padded = x.clone()
    padded[1, 2:] = float("nan")  # NaN in the padding only
    r = m(padded, lengths=torch.tensor([4, 2]))
    torch.testing.assert_close(r[1, :2], m(padded[1:, :2])[0])
    assert (r[1, 2:] == 0).all()


def test_return_info_is_a_tensordict_of_the_rollouts():
    from tensordict import TensorDict

    from orca_torch import SequenceReward

    demo = torch.rand(7, 3)
    module = SequenceReward("orca", demo, metric="euclidean", scale=None)
    x = torch.rand(4, 9, 3)
    rewards, info = module(x, lengths=torch.tensor([9, 5, 9, 2]), return_info=True)
    assert isinstance(info, TensorDict) and info.batch_size == torch.Size([4])
    assert info["cost"].shape == (4, 1, 9, 7) and info["lengths"].tolist() == [9, 5, 9, 2]
    one = info[1]  # one rollout's everything
    torch.testing.assert_close(one["cost"], info["cost"][1], equal_nan=True)
    _, alone = module(x[1:2, :5], return_info=True)
    torch.testing.assert_close(alone["cost"][0, :, :5], one["cost"][:, :5])


# ------------------------------------------------------------------ tensor keys
def test_set_keys_sets_known_keys_and_refuses_others():
    demo = torch.rand(4, 3)
    m = SequenceReward("dtw", demo, metric="euclidean")
    assert m.set_keys(in_key=("next", "state"), out_key="r") is m
    assert m.in_key == ("next", "state") and m.tensor_keys.out_key == "r"
    # only the keys named change (the derived ones are derived at construction)
    assert m.initial_key == "observation" and m.demo_key == "state"
    m.in_key = ("next", "pixels")
    assert m.initial_key == "observation" and m.demo_key == "state"
    px = SequenceReward("dtw", demo, metric="euclidean", in_key=("next", "pixels"))
    assert px.initial_key == "pixels" and px.demo_key == "pixels"
    other = copy.copy(m)  # a shallow copy keeps its own keys
    other.set_keys(in_key="x")
    assert m.in_key == ("next", "pixels") and other.in_key == "x"
    keep = SequenceReward("dtw", demo, metric="euclidean", mask_key=("mask",), demo_key=["s"])
    assert keep.mask_key == ("mask",) and keep.demo_key == ["s"]  # kept as given
    with pytest.raises(ValueError, match="in_key.*out_key"):
        m.set_keys(in_keys="x")
    with pytest.raises(ValueError, match="cannot be None"):
        m.set_keys(out_key=None)
    m.set_keys(env_reward_key=None)
    assert m.env_reward_key is None


def test_keys_set_after_construction_are_the_ones_read_and_written():
    demo = torch.rand(5, 2)
    x = torch.rand(2, 5, 2)
    m = SequenceReward("dtw", demo, metric="euclidean")
    want = m(x)
    m.set_keys(in_key="feat", out_key="score", mask_key=None, traj_key=None, done_key=None)
    td = TensorDict({"feat": x}, batch_size=[2, 5])
    m(td)
    torch.testing.assert_close(td["score"][..., 0], want)
    with pytest.raises(KeyError, match="feat"):
        m(TensorDict({"other": x}, batch_size=[2, 5]))
