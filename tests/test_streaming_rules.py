"""The streaming path obeys the module's rules: ORCARewardTransform gives the offline
module's rewards (scale, pooling, causal context, float32 and float64 observations), applies
its checks (reward_limit / on_limit, NaN, inf), passes check_env_specs, refuses what it cannot
stream (a replay buffer, a trajectory-pooled module, settings given twice), and
orca_stream_step refuses states that no step returns."""

from __future__ import annotations

import math
import warnings

import pytest
import torch
from tensordict import TensorDict
from torchrl.data import Bounded, Composite, LazyTensorStorage, TensorDictReplayBuffer, Unbounded
from torchrl.envs import EnvBase, TransformedEnv
from torchrl.envs.utils import check_env_specs

from orca_torch import ORCAReward, RewardSanityError
from orca_torch.functional import orca_rewards, orca_stream_init, orca_stream_step, value_checks
from orca_torch.transforms import ORCARewardTransform

# ragged demos: a line of 6 frames, its every other frame (3) and a short detour (4)
LINE = torch.linspace(0, 1, 6)[:, None].repeat(1, 2)
DEMOS = [LINE, LINE[::2], torch.tensor([[0.0, 0.0], [0.3, 0.1], [0.5, 0.5], [0.6, 0.9]])]


class PointEnv(EnvBase):
    """A point moving by 0.2 * action, observations in ``dtype``; episodes of ``horizon``."""

    def __init__(self, horizon=7, batch_size=(), dtype=torch.float32):
        super().__init__(batch_size=batch_size)
        self.horizon, self.dtype = horizon, dtype
        B = self.batch_size
        self.observation_spec = Composite(
            observation=Unbounded((*B, 2), dtype=dtype),
            t=Unbounded((*B, 1), dtype=torch.int64),
            shape=B,
        )
        self.action_spec = Bounded(-1, 1, (*B, 2), dtype=dtype)
        self.reward_spec = Unbounded((*B, 1))

    def _reset(self, td):
        B = self.batch_size
        return TensorDict(
            observation=torch.zeros(*B, 2, dtype=self.dtype),
            t=torch.zeros(*B, 1, dtype=torch.int64),
            batch_size=B,
        )

    def _step(self, td):
        obs = td["observation"] + 0.2 * td["action"].to(self.dtype)
        t = td["t"] + 1
        done = t >= self.horizon
        return TensorDict(
            observation=obs,
            t=t,
            reward=-obs.norm(dim=-1, keepdim=True).float(),
            done=done,
            terminated=done,
            batch_size=self.batch_size,
        )

    def _set_seed(self, seed):
        torch.manual_seed(seed)


def _offline(module, rollout):
    return module(rollout.clone())["next", "reward"]


# ------------------------------------------------------------------ streaming == offline
@pytest.mark.parametrize("scale", [None, "bounded", 2.5])
def test_streaming_equals_offline_on_ragged_demos(scale):
    """Every scale that streams, with and without a causal context, float32 and float64
    observations, batched envs resetting mid-rollout: the rewards of the offline module
    (pool='step') on the same rollout, and the specs hold."""
    for context, dtype in [(1, torch.float32), (3, torch.float32), (1, torch.float64),
                           (3, torch.float64), (2, torch.float64)]:
        # the transform builds the module, or shares one: the same rewards
        for shared in (False, True):
            options = dict(metric="euclidean", tau=0.3, context=context,
                           causal_context=context > 1, scale=scale)
            if shared:
                module = ORCAReward(DEMOS, pool="step", **options)
                t = ORCARewardTransform(reward_module=module)
            else:
                t = ORCARewardTransform(DEMOS, **options)
                module = t.reward_module
            env = TransformedEnv(PointEnv(batch_size=(2,), dtype=dtype), t)
            check_env_specs(env)
            torch.manual_seed(0)
            td = env.rollout(11, break_when_any_done=False)  # auto-resets at step 7
            streamed = td["next", "reward"]
            torch.testing.assert_close(streamed, _offline(module, td), rtol=1e-5, atol=0)


def test_check_env_specs_passes():
    for dtype in (torch.float32, torch.float64):
        for context in (1, 3):
            t = ORCARewardTransform(DEMOS, metric="euclidean", context=context,
                                    causal_context=context > 1, write_progress=True)
            check_env_specs(TransformedEnv(PointEnv(batch_size=(3,), dtype=dtype), t))


# ------------------------------------------------------------------ the module's checks
def _stream(module, steps=6):
    env = TransformedEnv(PointEnv(horizon=20), ORCARewardTransform(reward_module=module))
    return env.rollout(steps, policy=lambda td: td.set("action", torch.ones(2)))


def test_streaming_applies_the_modules_reward_limit_as_offline():
    module = ORCAReward(DEMOS, metric="euclidean", tau=1.0, scale=1e12, pool="step")
    with pytest.raises(RewardSanityError, match="beyond reward_limit=10000"):
        _stream(module)
    # the same module offline raises too, on the rewards streaming was refused
    quiet = ORCAReward(DEMOS, metric="euclidean", tau=1.0, scale=1e12, pool="step",
                       reward_limit=None)
    td = _stream(quiet)
    assert float(td["next", "reward"].max()) > 1e4  # what the limit stopped
    with pytest.raises(RewardSanityError, match="beyond reward_limit=10000"):
        _offline(module, td)
    # a limit of the module's own choosing
    loose = ORCAReward(DEMOS, metric="euclidean", tau=1.0, scale=1e12, pool="step",
                       reward_limit=1e13)
    torch.testing.assert_close(_stream(loose)["next", "reward"], td["next", "reward"])


def test_streaming_on_limit_warn_warns_and_keeps_the_rewards():
    module = ORCAReward(DEMOS, metric="euclidean", tau=1.0, scale=1e12, pool="step",
                        on_limit="warn")
    with pytest.warns(RuntimeWarning, match="beyond reward_limit"):
        td = _stream(module)
    with pytest.warns(RuntimeWarning, match="beyond reward_limit"):
        offline = _offline(module, td)
    torch.testing.assert_close(td["next", "reward"], offline, rtol=1e-5, atol=0)


def test_streaming_infinite_reward_raises_even_with_on_limit_warn():
    # 1e300 times a reward near 1 is beyond float32: inf, which always raises
    module = ORCAReward(DEMOS, metric="euclidean", tau=10.0, scale=1e300, pool="step",
                        on_limit="warn")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        with pytest.raises(RewardSanityError, match=r"reached inf"):
            _stream(module)


def test_nan_observation_with_value_checks_off_raises_as_offline():
    """With the per-step cost check off, the NaN reward meets the module's own check, as
    the same rollout does offline: never a reward (NaN or a number)."""
    module = ORCAReward(DEMOS, metric="euclidean", tau=0.3, scale=None, pool="step")

    def policy(td):
        return td.set("action", torch.full((2,), math.nan if int(td["t"]) == 2 else 1.0))

    env = TransformedEnv(PointEnv(horizon=20), ORCARewardTransform(reward_module=module))
    with value_checks(False):
        with pytest.raises(RewardSanityError, match="hold NaN"):
            env.rollout(5, policy=policy)
        x = torch.linspace(0, 1, 5)[:, None].repeat(1, 2)
        x[2] = math.nan
        with pytest.raises(RewardSanityError, match="hold NaN"):
            module(x[None])


# ------------------------------------------------------------------ what cannot stream
def test_replay_buffer_is_refused_naming_trajectory_reward_transform():
    t = ORCARewardTransform(DEMOS, metric="euclidean")
    rb = TensorDictReplayBuffer(storage=LazyTensorStorage(100), transform=t, batch_size=4)
    batch = TensorDict(
        observation=torch.rand(8, 2),
        next=TensorDict(observation=torch.rand(8, 2), reward=torch.zeros(8, 1),
                        done=torch.zeros(8, 1, dtype=torch.bool), batch_size=[8]),
        batch_size=[8],
    )
    with pytest.raises(ValueError, match=r"replay buffer.*TrajectoryRewardTransform"):
        rb.extend(batch)
    # appended after the data is stored: refused at sampling
    rb2 = TensorDictReplayBuffer(storage=LazyTensorStorage(100), batch_size=4)
    rb2.extend(batch)
    rb2.append_transform(ORCARewardTransform(DEMOS, metric="euclidean"))
    with pytest.raises(ValueError, match=r"replay buffer.*TrajectoryRewardTransform"):
        rb2.sample()
    # standalone (no container) forward stays the offline reward of whole rollouts
    env = TransformedEnv(PointEnv(), ORCARewardTransform(DEMOS, metric="euclidean"))
    td = env.rollout(5)
    alone = ORCARewardTransform(reward_module=env.transform.reward_module)
    torch.testing.assert_close(alone(td.clone())["next", "reward"], td["next", "reward"],
                               rtol=1e-5, atol=0)


def test_bounded_streams_per_step_pooling_and_refuses_a_trajectory_pooled_module():
    """Bounded with ragged demos: the stream is the max over demos of r_d ** (1 / n_d) at
    each step (each demo with its own length; a float64 reference from orca_rewards). A
    module pooling whole trajectories, which a stream cannot follow, is refused."""
    t = ORCARewardTransform(DEMOS, metric="euclidean", tau=0.3, scale="bounded")
    env = TransformedEnv(PointEnv(horizon=20, dtype=torch.float64), t)
    td = env.rollout(8, policy=lambda td: td.set("action", torch.ones(2, dtype=torch.float64)))
    x = td["next", "observation"]  # (T, 2)
    expected = torch.stack([
        orca_rewards(torch.cdist(x, d.double()), tau=0.3, log=True) / len(d) for d in DEMOS
    ]).max(0).values.exp()
    torch.testing.assert_close(td["next", "reward"][:, 0], expected.float(), rtol=1e-6, atol=0)
    module = ORCAReward(DEMOS, metric="euclidean", tau=0.3, scale="bounded")  # 'trajectory'
    assert not torch.allclose(_offline(module, td), td["next", "reward"], rtol=1e-2)
    with pytest.raises(ValueError, match=r"pool='trajectory'.*pool='step'"):
        ORCARewardTransform(reward_module=module)
    # one demo: nothing to pool, the same rewards either way
    one = ORCAReward(DEMOS[0], metric="euclidean", scale="bounded")
    env = TransformedEnv(PointEnv(), ORCARewardTransform(reward_module=one))
    td = env.rollout(6)
    torch.testing.assert_close(td["next", "reward"], _offline(one, td), rtol=1e-5, atol=0)


def test_settings_given_beside_a_reward_module_are_refused():
    module = ORCAReward(DEMOS, metric="euclidean", scale=None, pool="step")
    for extra in ({"scale": "bounded"}, {"tau": 0.5}, {"context": 3, "causal_context": True},
                  {"metric": "sqeuclidean"}, {"demos": DEMOS}):
        with pytest.raises(ValueError, match="takes the reward's settings from the module"):
            ORCARewardTransform(reward_module=module, **extra)
    ORCARewardTransform(reward_module=module, factor=2.0, write_progress=True)  # its own


# ------------------------------------------------------------------ orca_stream_step states
def test_stream_step_refuses_states_no_step_returns():
    cost = torch.rand(3, 5)
    for bad, what in [(5.0, "5.0"), (math.inf, "inf"), (math.nan, "nan"), (1e-9, "1e-09")]:
        state = orca_stream_init((3,), 5)
        state[1, 2] = bad
        with pytest.raises(ValueError, match=rf"state holds {what} at index \(1, 2\)"):
            orca_stream_step(state, cost)
    with pytest.raises(TypeError, match="floating log coverage"):
        orca_stream_step(torch.zeros(3, 4, dtype=torch.int64), cost)
    with pytest.raises(TypeError, match="floating log coverage"):
        orca_stream_step(torch.zeros(3, 4, dtype=torch.bool), cost)
    with pytest.raises(ValueError, match="must have shape"):
        orca_stream_step(torch.zeros(3, 5, dtype=torch.float64), cost)
    # valid states: -inf (fresh), 0 (all covered), any float dtype
    for state in (orca_stream_init((3,), 5), torch.zeros(3, 4), torch.full((3, 4), -2.0)):
        r, _ = orca_stream_step(state, cost)
        assert ((r >= 0) & (r <= 1)).all()
    # with the value checks off only the structure is checked
    with value_checks(False):
        orca_stream_step(torch.full((3, 4), 5.0, dtype=torch.float64), cost)
        with pytest.raises(TypeError):
            orca_stream_step(torch.zeros(3, 4, dtype=torch.int64), cost)


def test_smooth_stream_takes_back_its_own_positive_states():
    """The soft max exceeds the hard one, so a smooth state may be above 0: the smooth
    step takes its own states back (only NaN and +inf are refused there)."""
    cost = torch.zeros(2, 5, dtype=torch.float64)
    state = None
    for _ in range(4):
        r, state = orca_stream_step(state, cost, smooth=0.5)
    assert float(state.max()) > 0
    orca_stream_step(state, cost, smooth=0.5)
    with pytest.raises(ValueError, match="state holds"):
        orca_stream_step(state, cost)  # the hard recursion never returns it
    state[0, 0] = math.nan
    with pytest.raises(ValueError, match="state holds nan"):
        orca_stream_step(state, cost, smooth=0.5)


def test_transform_refuses_a_made_up_state_in_the_tensordict():
    env = TransformedEnv(PointEnv(), ORCARewardTransform(DEMOS, metric="euclidean"))
    td = env.reset()
    td["orca", "log_cov"] = torch.full_like(td["orca", "log_cov"], 5.0)
    td = env.rand_action(td)
    with pytest.raises(ValueError, match="state holds 5.0"):
        env.step(td)


# ------------------------------------------------------------------ the one shared step
@pytest.mark.parametrize("scale", [None, "bounded", 3.0, "calibrated"])
@pytest.mark.parametrize("pool", ["step", "trajectory"])
def test_pool_scaled_log_rewards_is_the_modules_scale_and_pool(scale, pool):
    """The function the stream calls is the module's scale and pooling: applied to the
    module's own per-demo log rewards, with the module's factor and checks, it gives the
    module's rewards bit for bit (ragged demos, padded learner steps)."""
    from orca_torch.functional.shaping import pool_scaled_log_rewards

    torch.manual_seed(1)
    module = ORCAReward(DEMOS, metric="euclidean", tau=0.4, scale=scale, pool=pool)
    x = torch.rand(4, 7, 2)
    lengths = torch.tensor([7, 3, 5, 1])
    rewards, info = module(x, lengths=lengths, return_info=True)
    valid = torch.arange(7) < lengths[:, None]
    pooled, index = pool_scaled_log_rewards(
        info["demo_rewards"], scale=scale, demo_lengths=module.demo_lengths,
        cost_scale=getattr(module, "demo_cost_scale", None), tau=0.4, pool=pool,
        learner_mask=valid,
    )
    assert torch.equal(module.apply_scale(pooled, valid, True), rewards)
    assert torch.equal(index, info["demo_index"])


@pytest.mark.parametrize("scale", [None, "bounded", 3.0])
def test_a_scales_stream_step_is_one_step_of_the_module(scale):
    """RewardScale.stream_step, which the transform calls on each step, gives the module's
    rewards (pool="step") of that step from its per-demo log rewards, and a constant extra
    factor on top."""
    torch.manual_seed(2)
    module = ORCAReward(DEMOS, metric="euclidean", tau=0.4, scale=scale, pool="step")
    rewards, info = module(torch.rand(4, 7, 2), return_info=True)  # (4, 7), (4, D, 7)
    for t in range(7):
        step = module.scaling.stream_step(module, info["demo_rewards"][:, :, t])
        assert torch.equal(step, rewards[:, t : t + 1])
        doubled = module.scaling.stream_step(module, info["demo_rewards"][:, :, t],
                                             extra_log_factor=math.log(2.0))
        torch.testing.assert_close(doubled, 2.0 * step, rtol=1e-6, atol=0)
