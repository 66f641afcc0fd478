"""TorchRL transforms on a tiny point env: specs, streaming == offline, resets, relabelling."""

from __future__ import annotations

import io
import math
import pickle
import warnings

import pytest
import torch
from tensordict import TensorDict
from torchrl.collectors import Collector
from torchrl.data import Bounded, Composite, LazyTensorStorage, TensorDictReplayBuffer, Unbounded
from torchrl.envs import Compose, EnvBase, MultiStepTransform, SerialEnv, TransformedEnv
from torchrl.envs.utils import check_env_specs

from orca_torch import ORCAReward, SequenceReward
from orca_torch.functional import cost_matrix, orca_coverage
from orca_torch.transforms import ORCARewardTransform, TrajectoryRewardTransform

DEVICES = ["cpu"] + (["cuda"] if torch.cuda.is_available() else [])
DEMO = torch.linspace(0, 1, 6)[:, None].repeat(1, 2)  # (N=6, F=2): a straight line


class PointEnv(EnvBase):
    """A point moving by 0.2 * action; episodes end after ``horizon`` steps."""

    def __init__(self, horizon=8, batch_size=(), device="cpu"):
        super().__init__(batch_size=batch_size, device=device)
        self.horizon = horizon
        B = self.batch_size
        self.observation_spec = Composite(
            observation=Unbounded((*B, 2)), t=Unbounded((*B, 1), dtype=torch.int64), shape=B
        )
        self.action_spec = Bounded(-1, 1, (*B, 2))
        self.reward_spec = Unbounded((*B, 1))

    def _reset(self, td):
        B = self.batch_size
        return TensorDict(
            observation=torch.zeros(*B, 2, device=self.device),
            t=torch.zeros(*B, 1, dtype=torch.int64, device=self.device),
            batch_size=B,
            device=self.device,
        )

    def _step(self, td):
        obs = td["observation"] + 0.2 * td["action"]
        t = td["t"] + 1
        done = t >= self.horizon
        return TensorDict(
            observation=obs,
            t=t,
            reward=-obs.norm(dim=-1, keepdim=True),
            done=done,
            terminated=done,
            batch_size=self.batch_size,
            device=self.device,
        )

    def _set_seed(self, seed):
        torch.manual_seed(seed)


def _offline(transform, rollout):
    """The offline module's rewards on a rollout (relabelled copy)."""
    return transform.reward_module(rollout.clone())["next", "reward"]


@pytest.mark.parametrize("context,causal", [(1, False), (3, True)])
@pytest.mark.parametrize("batch", [(), (3,)])
def test_specs_and_streaming_equals_offline(context, causal, batch):
    torch.manual_seed(0)
    t = ORCARewardTransform(
        [DEMO, DEMO[::2]],
        metric="euclidean",
        tau=0.3,
        write_progress=True,
        context=context,
        causal_context=causal,
    )
    env = TransformedEnv(PointEnv(batch_size=batch), t)
    check_env_specs(env)
    td = env.rollout(12, break_when_any_done=False)  # auto-resets at step 8
    torch.testing.assert_close(td["next", "reward"], _offline(t, td), rtol=1e-4, atol=0)
    assert td["next", "reward"].shape == (*batch, 12, 1)
    assert "env_reward" in td["next"].keys()


def test_progress_is_the_expected_number_of_covered_subgoals():
    torch.manual_seed(1)
    t = ORCARewardTransform(DEMO, metric="euclidean", tau=0.3, write_progress=True)
    env = TransformedEnv(PointEnv(horizon=20), t)
    td = env.rollout(10, policy=lambda td: td.set("action", torch.ones(2)))
    cov = orca_coverage(
        cost_matrix(td["next", "observation"], DEMO, metric="euclidean"), tau=0.3
    ).exp()
    expected = cov[:, :-1].sum(-1) + cov[:, -1]
    torch.testing.assert_close(
        td["next", "orca", "progress"][:, 0], expected.float(), rtol=1e-4, atol=1e-6
    )
    assert float(td["next", "orca", "progress"][-1]) > 1.0  # moving along the demo covers subgoals


def test_partial_resets_serial_env():
    torch.manual_seed(2)
    base = SerialEnv(2, [lambda: PointEnv(horizon=3), lambda: PointEnv(horizon=5)])
    t = ORCARewardTransform(DEMO, metric="euclidean", tau=0.5, context=2, causal_context=True)
    env = TransformedEnv(base, t)
    check_env_specs(env)
    td = env.rollout(11, break_when_any_done=False)  # the envs reset at different steps
    torch.testing.assert_close(td["next", "reward"], _offline(t, td), rtol=1e-4, atol=0)
    # an explicit partial reset restarts env 0 only
    state = td[:, -1]["next"].clone()
    reset = env.reset(state.set("_reset", torch.tensor([[True], [False]])))
    assert (reset["orca", "step"][0] == 0).all() and torch.isinf(reset["orca", "log_cov"][0]).all()
    torch.testing.assert_close(reset["orca", "log_cov"][1], state["orca", "log_cov"][1])
    torch.testing.assert_close(reset["orca", "step"][1], state["orca", "step"][1])


def test_bounded_and_reward_scale():
    torch.manual_seed(3)
    raw = TransformedEnv(PointEnv(), ORCARewardTransform(DEMO, metric="euclidean"))
    torch.manual_seed(3)
    td_raw = raw.rollout(6)
    torch.manual_seed(3)
    b = TransformedEnv(
        PointEnv(), ORCARewardTransform(DEMO, metric="euclidean", scale="bounded", factor=2.0)
    )
    torch.manual_seed(3)
    td_b = b.rollout(6)
    torch.testing.assert_close(
        td_b["next", "reward"], 2.0 * td_raw["next", "reward"] ** (1 / 6), rtol=1e-4, atol=0
    )


def test_transform_state_dict_round_trip():
    t = ORCARewardTransform([DEMO, DEMO[:3]], metric="euclidean", tau=0.4)
    buf = io.BytesIO()
    torch.save(t.state_dict(), buf)
    buf.seek(0)
    t2 = ORCARewardTransform([torch.zeros(6, 2), torch.zeros(3, 2)], metric="euclidean", tau=0.4)
    t2.load_state_dict(torch.load(buf))
    torch.manual_seed(4)
    td = TransformedEnv(PointEnv(), t).rollout(5)
    torch.manual_seed(4)
    td2 = TransformedEnv(PointEnv(), t2).rollout(5)
    torch.testing.assert_close(td["next", "reward"], td2["next", "reward"])


@pytest.mark.parametrize("device", DEVICES)
def test_transform_devices(device):
    torch.manual_seed(5)
    t = ORCARewardTransform(DEMO, metric="euclidean").to(device)
    env = TransformedEnv(PointEnv(device=device), t)
    td = env.rollout(5)
    assert td["next", "reward"].device.type == device
    torch.testing.assert_close(td["next", "reward"], _offline(t, td), rtol=1e-4, atol=0)


def test_only_causal_settings_stream():
    with pytest.raises(ValueError, match="needs a causal cost: context=3"):
        ORCARewardTransform(DEMO, context=3)
    with pytest.raises(ValueError, match="calibrated and progress scales need whole episodes"):
        ORCARewardTransform(DEMO, scale="first_batch")
    with pytest.raises(ValueError, match="streams ORCA only"):
        ORCARewardTransform(reward_module=SequenceReward("dtw", DEMO))
    for scale in ("first_episode", "calibrated", "progress"):  # ORCAReward's default included
        with pytest.raises(ValueError, match=f"scale='{scale}' cannot stream"):
            ORCARewardTransform(reward_module=ORCAReward(DEMO, scale=scale))
    with pytest.raises(ValueError, match="scale='progress' cannot stream"):
        ORCARewardTransform(reward_module=ORCAReward(DEMO))


def test_missing_observation_key():
    env = TransformedEnv(PointEnv(), ORCARewardTransform(DEMO, in_key="pixels"))
    td = env.reset()
    with pytest.raises(KeyError, match="'pixels'"):
        env.rand_step(td)


def test_feature_mismatch_in_env():
    env = TransformedEnv(PointEnv(), ORCARewardTransform(torch.rand(4, 3)))
    with pytest.raises(ValueError, match="encodes to 2 features but the demos to 3"):
        env.rand_step(env.reset())


# ------------------------------------------------------------------------------ relabelling
def _rollouts(n=3, horizon=6, seed=6):
    torch.manual_seed(seed)
    return TransformedEnv(
        PointEnv(horizon=horizon, batch_size=(n,)), ORCARewardTransform(DEMO, metric="euclidean")
    ).rollout(horizon)


def test_replay_buffer_relabels_while_the_batch_is_untouched():
    td = _rollouts()
    before = td.clone()
    module = SequenceReward("temporal_ot", [DEMO, DEMO[::2]], metric="euclidean", context=3)
    rb = TensorDictReplayBuffer(
        storage=LazyTensorStorage(100, ndim=2), transform=TrajectoryRewardTransform(module)
    )
    rb.extend(td)
    assert (td == before).all()  # the caller's batch is untouched
    stored = rb[:]
    torch.testing.assert_close(stored["next", "reward"], module(td.clone())["next", "reward"])
    torch.testing.assert_close(stored["next", "env_reward"], td["next", "env_reward"])  # kept
    sample = rb.sample(4)  # sampling passes the stored rewards through
    assert torch.isin(sample["next", "reward"], stored["next", "reward"]).all()


def test_flat_trajectory_batches_and_partial_ones_refused():
    td = _rollouts()
    module = ORCAReward(DEMO, metric="euclidean", tau=0.3, scale=None)
    t = TrajectoryRewardTransform(module)
    flat = td.reshape(-1)
    flat.set(("collector", "traj_ids"), torch.arange(3).repeat_interleave(6))
    out = t.inv(flat)
    for i in range(3):
        torch.testing.assert_close(
            out["next", "reward"][6 * i : 6 * i + 6],
            module(td[i : i + 1].clone())["next", "reward"][0],
        )
    with pytest.raises(
        ValueError, match=r"3 partial trajectories.*replay_write_mode='trajectory'.*trajs_per_batch"
    ):
        t.inv(td[:, :4])
    with pytest.raises(ValueError, match=r"started before the batch"):
        t.inv(td[:, 2:].set("is_init", torch.zeros(3, 4, 1, dtype=torch.bool)))
    with pytest.raises(ValueError, match="not an env transform"):
        TransformedEnv(PointEnv(), t)


def test_compose_with_multistep_sees_relabelled_rewards():
    td = _rollouts(n=2, horizon=6)
    module = ORCAReward(DEMO, metric="euclidean", tau=0.3, scale=None)
    relabelled = module(td.clone())["next", "reward"]
    gamma, n = 0.9, 3
    rb = TensorDictReplayBuffer(
        storage=LazyTensorStorage(100, ndim=2),
        transform=Compose(MultiStepTransform(n, gamma), TrajectoryRewardTransform(module)),
    )
    rb.extend(td)
    stored = rb[:]
    T_out = stored.shape[-1]
    r = relabelled[..., 0]
    expected = torch.stack(
        [sum(gamma**k * r[:, t + k] for k in range(n) if t + k < 6) for t in range(T_out)], -1
    )
    torch.testing.assert_close(stored["next", "reward"][..., 0], expected, rtol=1e-5, atol=1e-7)
    torch.testing.assert_close(stored["next", "original_reward"], relabelled[:, :T_out])


def _n_step_reference(r, next_obs, terminated, n, gamma):
    """A loop over the steps of one episode: (returns, next obs, terminated, steps)."""
    L = r.shape[0]
    out = []
    for t in range(L):
        k = min(n, L - t)
        ret = sum(gamma**j * float(r[t + j]) for j in range(k))
        out.append((ret, next_obs[t + k - 1], bool(terminated[t + k - 1]), k))
    return out


@pytest.mark.parametrize("layout", ["rows", "flat"])
def test_n_step_returns_are_exact_per_episode(layout):
    n, gamma = 3, 0.9
    td = _rollouts(n=2, horizon=7)
    module = ORCAReward(DEMO, metric="euclidean", tau=0.3, scale=None)
    one_step = module(td.clone())["next", "reward"][..., 0]  # (2, 7)
    if layout == "flat":  # two episodes of different lengths, one after the other
        first, second = td[0], td[1, 2:].clone()  # (the second starts mid-rollout)
        data = torch.cat([first, second])
        data.set(("collector", "traj_ids"), torch.tensor([0] * 7 + [1] * 5))
        episodes = [(0, 7, first), (7, 5, second)]
        storage = LazyTensorStorage(100)
    else:
        data, storage = td, LazyTensorStorage(100, ndim=2)
        episodes = None
    t = TrajectoryRewardTransform(module, n_steps=n, gamma=gamma)
    rb = TensorDictReplayBuffer(storage=storage, transform=t)
    rb.extend(data)
    stored = rb[:]
    if layout == "rows":
        rows = [(stored[b], one_step[b], td[b]) for b in range(2)]
    else:
        rows = []
        for start, L, ep in episodes:
            r1 = module(ep[None].clone())["next", "reward"][0, :, 0]
            rows.append((stored[start : start + L], r1, ep))
    for got, r1, ep in rows:
        ref = _n_step_reference(r1, ep["next", "observation"], ep["next", "terminated"][..., 0],
                                n, gamma)
        torch.testing.assert_close(got["next", "reward"][..., 0],
                                   torch.tensor([x[0] for x in ref]), rtol=1e-5, atol=1e-7)
        torch.testing.assert_close(got["next", "observation"], torch.stack([x[1] for x in ref]))
        assert got["next", "terminated"][..., 0].tolist() == [x[2] for x in ref]
        # done stays one-step: it still marks the episode's end in the storage
        assert torch.equal(got["next", "done"], ep["next", "done"])
        assert got["steps_to_next_obs"][..., 0].tolist() == [x[3] for x in ref]
        torch.testing.assert_close(got["next", "original_reward"][..., 0], r1)
        torch.testing.assert_close(got["observation"], ep["observation"])  # roots untouched
    assert t.last_returns.shape == (2,)
    # a batch that already holds n-step returns is refused (wrong Compose order)
    with pytest.raises(ValueError, match="already holds n-step returns"):
        t.inv(stored.clone())


def test_n_step_without_a_reward_module_keeps_the_env_reward():
    td = _rollouts(n=2, horizon=5)
    env_r = td["next", "reward"][..., 0].clone()
    t = TrajectoryRewardTransform(None, n_steps=2, gamma=0.5)
    out = t.inv(td.clone())
    expected = env_r.clone()
    expected[:, :-1] += 0.5 * env_r[:, 1:]
    torch.testing.assert_close(out["next", "reward"][..., 0], expected)
    with pytest.raises(ValueError, match="needs the discount gamma"):
        TrajectoryRewardTransform(None, n_steps=3)
    with pytest.raises(ValueError, match="n_steps must be an int >= 1"):
        TrajectoryRewardTransform(None, n_steps=0)


def _one_episode(T=6, truncated=True):
    """One flat episode of ``T`` steps that ends by the time limit (truncated, not
    terminated) when ``truncated``, with frames a reward would read."""
    end = torch.zeros(T, 1, dtype=torch.bool)
    end[-1] = True
    frames = torch.randint(0, 256, (T, 4, 4, 3), dtype=torch.uint8)
    return TensorDict({
        "observation": torch.randn(T, 2), "reward_pixels": frames,
        "next": {"observation": torch.randn(T, 2), "reward": torch.arange(1.0, T + 1)[:, None],
                 "done": end.clone(), "truncated": end & truncated,
                 "terminated": end & (not truncated),
                 "reward_pixels": frames},
    }, [T])


def test_n_step_returns_keep_done_and_truncated_one_step():
    """truncated, as done, still marks where each stored episode ends; terminated moves
    with the next state (it decides whether the n-step target bootstraps)."""
    for truncated in (True, False):
        td = _one_episode(truncated=truncated)
        out = TrajectoryRewardTransform(None, n_steps=3, gamma=0.5).inv(td.clone())
        assert torch.equal(out["next", "done"], td["next", "done"])
        assert torch.equal(out["next", "truncated"], td["next", "truncated"])
        # (the terminal flag of step t + k - 1: the last step's for the last three)
        want = [False] * 3 + [not truncated] * 3
        assert out["next", "terminated"][:, 0].tolist() == want
        torch.testing.assert_close(out["next", "observation"],
                                   td["next", "observation"][[2, 3, 4, 5, 5, 5]])


@pytest.mark.parametrize("n_steps", [1, 3])
def test_excluded_keys_are_left_out_with_or_without_n_step_returns(n_steps):
    td = _one_episode()
    t = TrajectoryRewardTransform(None, n_steps=n_steps, gamma=0.5,
                                  exclude_keys=("reward_pixels", ("next", "reward_pixels")))
    out = t.inv(td.clone())
    assert "reward_pixels" not in out.keys()
    assert ("next", "reward_pixels") not in out.keys(True)
    assert ("next", "observation") in out.keys(True)  # the rest is stored
    rb = TensorDictReplayBuffer(storage=LazyTensorStorage(20), transform=t)
    rb.extend(td)
    assert ("next", "reward_pixels") not in rb[:].keys(True) and len(rb) == 6


def test_progress_with_ragged_demos_counts_each_demo_s_own_subgoals():
    """The expected number of covered subgoals of a demo shorter than the longest counts
    its own N_d columns (its padded ones, and its last one twice, are not subgoals)."""
    torch.manual_seed(1)
    short, far = DEMO[::2], DEMO + 3.0  # the learner walks along the short demo only
    t = ORCARewardTransform([far, short], metric="euclidean", tau=0.3, write_progress=True)
    env = TransformedEnv(PointEnv(horizon=20), t)
    td = env.rollout(6, policy=lambda td: td.set("action", torch.ones(2)))
    per_demo = []
    for demo in (far, short):
        cov = orca_coverage(cost_matrix(td["next", "observation"], demo, metric="euclidean"),
                            tau=0.3).exp()
        per_demo.append(cov[:, :-1].sum(-1) + cov[:, -1])
    expected = torch.stack(per_demo).max(0).values
    assert bool((per_demo[1] > per_demo[0]).all())  # the short demo's count is the one read
    torch.testing.assert_close(td["next", "orca", "progress"][:, 0], expected.float(),
                               rtol=1e-4, atol=1e-6)
    # the walk reaches the short demo's last subgoal (cov: the short demo's), so a count
    # of its last column twice, or of a padded one, would show
    assert float(expected.max()) > 1.0 and float(cov[:, -1].max()) > 0.3


def test_collector_trajectory_writes_and_postproc():
    torch.manual_seed(7)
    module = ORCAReward(DEMO, metric="euclidean", tau=0.3, scale=None)
    rb = TensorDictReplayBuffer(
        storage=LazyTensorStorage(1000), transform=TrajectoryRewardTransform(module)
    )
    env = PointEnv(horizon=5, batch_size=(2,))
    collector = Collector(
        env,
        None,
        frames_per_batch=8,
        total_frames=32,
        replay_buffer=rb,
        replay_write_mode="trajectory",
    )
    for _ in collector:
        pass
    collector.shutdown()
    data = rb[:]
    assert len(data) > 0 and len(data) % 5 == 0
    for start in range(0, len(data), 5):
        traj = data[start : start + 5]
        expected = module(traj["next", "observation"][None])[0]
        torch.testing.assert_close(traj["next", "reward"][:, 0], expected)
    # padded batches of complete trajectories as a post-processing step
    t = TrajectoryRewardTransform(module)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", FutureWarning)
        collector = Collector(
            PointEnv(horizon=4),
            None,
            frames_per_batch=4,
            total_frames=8,
            trajs_per_batch=2,
            postproc=t.inv,
        )
        batch = next(iter(collector))
    collector.shutdown()
    mask = batch["collector", "mask"]
    expected = module(batch["next", "observation"], mask=mask)
    torch.testing.assert_close(batch["next", "reward"][..., 0], expected)


def test_collector_rollout_batches_with_partial_trajectories_are_refused():
    module = ORCAReward(DEMO, metric="euclidean", scale=None)
    collector = Collector(
        PointEnv(horizon=5),
        None,
        frames_per_batch=7,
        total_frames=7,
        postproc=TrajectoryRewardTransform(module).inv,
    )
    with pytest.raises(ValueError, match="partial trajector"):
        next(iter(collector))
    collector.shutdown()


def _point_env():
    return PointEnv(horizon=4)


def _orca_point_env():
    return TransformedEnv(
        PointEnv(horizon=4), ORCARewardTransform(DEMO, metric="euclidean", tau=0.5)
    )


def test_parallel_env():
    from torchrl.envs import ParallelEnv

    torch.manual_seed(8)
    t = ORCARewardTransform(DEMO, metric="euclidean", tau=0.5, write_progress=True)
    env = TransformedEnv(ParallelEnv(2, _point_env, mp_start_method="fork"), t)
    try:
        td = env.rollout(7, break_when_any_done=False)
        torch.testing.assert_close(td["next", "reward"], _offline(t, td), rtol=1e-4, atol=0)
    finally:
        env.close()
    # the transform inside the workers: its state travels through the specs
    env = ParallelEnv(2, _orca_point_env, mp_start_method="fork")
    try:
        td = env.rollout(7, break_when_any_done=False)
        torch.testing.assert_close(td["next", "reward"], _offline(t, td), rtol=1e-4, atol=0)
    finally:
        env.close()


def test_metaworld_smoke():
    pytest.importorskip("metaworld")
    from orca_torch.encoders import StateEncoder
    from orca_torch.tasks import collect_demo, make_env

    demo = collect_demo("button-press-v3", seed=0, pixels=False)
    t = ORCARewardTransform(
        demo["state"],
        encoder=StateEncoder(dims=[0, 1, 2, 4, 5, 6]),
        metric="euclidean",
        tau=0.1,
        write_progress=True,
        scale="bounded",
    )
    env = TransformedEnv(make_env("button-press-v3", seed=1, time_feature=False), t)
    check_env_specs(env)
    td = env.rollout(20)
    r = td["next", "reward"]
    assert (r > 0).all() and (r <= 1).all()  # raw ORCA would be 0 in float32 here
    torch.testing.assert_close(r, _offline(t, td), rtol=1e-4, atol=0)


def test_the_former_keyword_names_still_work_and_say_the_new_ones():
    with pytest.warns(DeprecationWarning, match=r"reward_scale=\) is now factor="):
        old = ORCARewardTransform(DEMO, metric="euclidean", reward_scale=2.0)
    with pytest.warns(DeprecationWarning, match=r"progress=\) is now write_progress="):
        old_p = ORCARewardTransform(DEMO, metric="euclidean", progress=True)
    new = ORCARewardTransform(DEMO, metric="euclidean", factor=2.0)
    assert old.log_reward_scale == new.log_reward_scale and old_p.progress
    assert old.log_factor == new.log_factor == math.log(2.0) and old_p.write_progress
    old_p.progress = False  # the former attribute names write the new ones too
    assert not old_p.write_progress
    with pytest.raises(ValueError, match="factor must be a finite number > 0"):
        ORCARewardTransform(DEMO, metric="euclidean", factor=-1.0)


def test_a_transform_pickled_under_the_former_attribute_names_loads():
    """A pickle whose state holds log_reward_scale / progress (and copies of the keys)
    loads into log_factor / write_progress and streams the same rewards."""
    t = ORCARewardTransform([DEMO, DEMO[::2]], metric="euclidean", tau=0.3, factor=2.0,
                            write_progress=True)
    state = t.__getstate__()
    state["log_reward_scale"], state["progress"] = state.pop("log_factor"), state.pop(
        "write_progress")
    state["in_key_obs"], state["reward_key"] = t.in_key_obs, t.reward_key
    old = ORCARewardTransform.__new__(ORCARewardTransform)
    old.__setstate__(state)
    old = pickle.loads(pickle.dumps(old))
    assert old.log_factor == math.log(2.0) and old.write_progress is True
    assert "in_key_obs" not in old.__dict__ and old.in_key_obs == "observation"
    torch.manual_seed(4)
    td = TransformedEnv(PointEnv(), t).rollout(5)
    torch.manual_seed(4)
    td_old = TransformedEnv(PointEnv(), old).rollout(5)
    assert torch.equal(td["next", "reward"], td_old["next", "reward"])
    assert torch.equal(td["next", "orca", "progress"], td_old["next", "orca", "progress"])


@pytest.mark.parametrize("scale", [None, "bounded"])
def test_forward_rewards_whole_rollouts_with_the_factor_as_streaming_does(scale):
    """``transform(rollout)`` (offline) gives the streamed rewards, the transform's own
    ``factor`` included."""
    torch.manual_seed(4)
    t = ORCARewardTransform(DEMO, metric="euclidean", tau=0.3, scale=scale, factor=2.5)
    td = TransformedEnv(PointEnv(), t).rollout(7)
    offline = t(td.exclude(("next", "reward")).clone())["next", "reward"]
    torch.testing.assert_close(offline, td["next", "reward"], rtol=1e-5, atol=0)
    torch.testing.assert_close(offline, 2.5 * _offline(t, td), rtol=1e-6, atol=0)


def test_a_bool_factor_is_refused():
    with pytest.raises(ValueError, match="factor must be a finite number > 0, got True"):
        ORCARewardTransform(DEMO, metric="euclidean", factor=True)


def test_the_repr_names_the_options_by_their_current_names():
    """The repr says ``write_progress`` (not its deprecated name ``progress``, which reads
    like the ``"progress"`` scale) and the scale, whichever name the option was given by."""
    text = repr(ORCARewardTransform(DEMO, metric="euclidean", tau=0.3, write_progress=True))
    assert text == ("ORCARewardTransform(in_key='observation', out_key='reward', demos=1, "
                    "tau=0.3, context=1, scale=None, write_progress=True)")
    with pytest.warns(DeprecationWarning):
        old = ORCARewardTransform(DEMO, metric="euclidean", scale="bounded", progress=True)
    assert repr(old).endswith(", scale='bounded', write_progress=True)") and (
        "progress=" not in repr(old).replace("write_progress=", ""))
    relabel = repr(TrajectoryRewardTransform(ORCAReward(DEMO, scale="progress")))
    assert relabel.startswith("TrajectoryRewardTransform(method='orca', ") and (
        relabel.endswith("scale='progress', n_steps=1, gamma=None)")), relabel


def test_a_shared_module_with_other_keys_than_the_transform_s_is_refused_naming_them():
    """Offline the module reads its own keys, streaming the transform's: a module whose
    keys differ would reward other entries in the two, so it is refused (at construction,
    and at a step when its keys were set since); the same keys given to both work."""
    module = ORCAReward(DEMO, metric="euclidean", scale=None, in_key=("next", "state"))
    with pytest.raises(ValueError, match=r"in_key: the transform \('next', 'observation'\), "
                                         r"the module \('next', 'state'\)"):
        ORCARewardTransform(reward_module=module)
    ORCARewardTransform(reward_module=module, in_key="state")  # the same entries: taken
    shared = ORCAReward(DEMO, metric="euclidean", scale=None)
    env = TransformedEnv(PointEnv(), ORCARewardTransform(reward_module=shared))
    td = env.reset()
    shared.set_keys(out_key=("next", "orca_reward"))
    with pytest.raises(ValueError, match="out_key"):
        env.rand_step(td)


def test_relabelling_follows_the_module_s_out_key_set_after_it_was_built():
    td = _rollouts()
    module = SequenceReward("orca", DEMO, metric="euclidean")
    transform = TrajectoryRewardTransform(module)
    module.set_keys(out_key=("next", "relabelled"))
    rb = TensorDictReplayBuffer(storage=LazyTensorStorage(100, ndim=2), transform=transform)
    rb.extend(td)
    stored = rb[:]
    assert transform.reward_key == ("next", "relabelled")
    torch.testing.assert_close(stored["next", "relabelled"],
                               module(td.clone())["next", "relabelled"])
    torch.testing.assert_close(transform.last_returns,
                               module(td.clone())["next", "relabelled"].sum((-2, -1)))
