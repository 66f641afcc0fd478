"""Humanoid pose-sequence tasks: demos reach their poses in order; the env tracks it."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from orca_torch.tasks import HUMANOID_TASKS, collect_demo, make_env, pose_progress
from orca_torch.tasks._render import rendering_available
from orca_torch.tasks.humanoid import (
    JOINTS,
    _PoseSuccess,
    get_pose_task,
    humanoid_reward_features,
    make_gym_env,
)

_RENDER_OK, _RENDER_WHY = rendering_available()


@pytest.fixture(scope="module")
def demos():
    return {name: collect_demo(name, pixels=False) for name in HUMANOID_TASKS}


def test_at_least_four_tasks_with_valid_joints():
    assert len(HUMANOID_TASKS) >= 4
    for task in HUMANOID_TASKS.values():
        assert len(task.poses) >= 2
        for pose in task.poses:
            assert set(pose) <= set(JOINTS)


@pytest.mark.parametrize("name", list(HUMANOID_TASKS))
def test_demo_reaches_every_pose_in_order(demos, name):
    task = HUMANOID_TASKS[name]
    demo = demos[name]
    states = demo["state"]
    assert states.shape == (demo.batch_size[0], 22)
    joints = states[:, task.joint_index()]
    goals = task.goal_matrix()
    # first frame within tolerance of each goal, searched after the previous one
    t = 0
    for goal in goals:
        hits = ((joints[t:] - goal).abs().amax(-1) <= task.tolerance).nonzero()
        assert len(hits), f"{name}: pose {goal.tolist()} never reached"
        t = t + int(hits[0])
    np.testing.assert_allclose(joints[-1], goals[-1], atol=1e-6)  # ends exactly on it
    reached, success = pose_progress(states, name)
    assert reached[-1] == len(goals) and success[-1] and not success[0]
    assert torch.equal(demo["success"], success)
    assert demo.batch_size[0] <= task.horizon


def test_out_of_order_does_not_succeed(demos):
    demo = demos["humanoid-reach-left-right"]
    backwards = demo["state"].flip(0)
    reached, success = pose_progress(backwards, "humanoid-reach-left-right")
    assert not success.any() and reached.max() < 2


def test_streaming_tracker_matches_offline(demos):
    for name, demo in demos.items():
        tracker = _PoseSuccess(get_pose_task(name))
        streamed = [tracker.update(s) for s in demo["state"].numpy()]
        assert streamed == pose_progress(demo["state"], name)[1].tolist()


def test_make_env_state_prefix_and_specs():
    from torchrl.envs.utils import check_env_specs

    env = make_env("humanoid-arms-up-down", seed=0)
    check_env_specs(env, seed=0)
    td = env.reset()
    assert td["observation"].shape == (349,) and td["observation"][-1] == 0
    gym_env = make_gym_env("humanoid-arms-up-down", seed=0)
    obs, info = gym_env.reset(seed=0)
    np.testing.assert_allclose(obs["observation"][:22], gym_env.unwrapped.data.qpos[2:], atol=1e-6)
    assert info["success"] is False and info["poses_reached"] == 0


def test_features_and_errors():
    states = torch.randn(7, 22)
    feats = humanoid_reward_features(states, "humanoid-bow")
    torch.testing.assert_close(feats, states[:, [5 + JOINTS.index("abdomen_y")]])
    assert humanoid_reward_features(states).shape == (7, 17)
    with pytest.raises(ValueError, match=r"unknown Humanoid task 'humanoid-dance'"):
        get_pose_task("humanoid-dance")
    with pytest.raises(ValueError, match=r"unknown task 'humanoid-dance'.*expected one of"):
        make_env("humanoid-dance")
    with pytest.raises(ValueError, match=r"states must have shape \(T, S\) with S >= 22"):
        pose_progress(torch.zeros(4, 10), "humanoid-bow")


@pytest.mark.render
@pytest.mark.skipif(not _RENDER_OK, reason=f"no offscreen GL backend: {_RENDER_WHY}")
def test_humanoid_frames_render():
    env = make_env("humanoid-bow", seed=0, pixels=True, size=32)
    roll = env.rollout(2)
    assert roll["pixels"].shape == (2, 32, 32, 3) and roll["pixels"].dtype == torch.uint8
    assert roll["pixels"].float().std() > 1


def _episode_length(env, seed: int = 0) -> int:
    torch.manual_seed(seed)
    td = env.rollout(1000, break_when_any_done=True)  # random actions until it ends
    return td.shape[0]


@pytest.mark.parametrize("name", ["humanoid-arms-up-down", "humanoid-wave-right"])
def test_the_episode_rule_is_a_fact_of_the_task_and_an_env_option(name):
    """A fall ends an episode under the task's rule (Humanoid-v5's, the default) and with
    ends_on_fall=True; with ends_on_fall=False every episode runs to the horizon, so the
    spec then says its episodes have a fixed length."""
    from orca_torch.tasks import task_spec

    horizon = HUMANOID_TASKS[name].horizon
    assert HUMANOID_TASKS[name].ends_on_fall is True
    default = _episode_length(make_env(name, seed=0))
    falls = _episode_length(make_env(name, seed=0, ends_on_fall=True))
    assert default == falls < horizon  # random actions fall long before the horizon
    assert _episode_length(make_env(name, seed=0, ends_on_fall=False)) == horizon
    assert task_spec(name).ends_on_fall is True and not task_spec(name).fixed_length
    spec = task_spec(name, ends_on_fall=False)
    assert spec.ends_on_fall is False and spec.fixed_length and spec.horizon == horizon


def test_a_fall_rule_on_a_metaworld_task_is_refused_by_the_env_the_spec_and_the_config(
        tmp_path):
    from orca_torch.tasks import task_spec
    from orca_torch.training.config import TrainConfig, prepare_config
    from orca_torch.training.resume import timed_checkpoints

    with pytest.raises(ValueError, match="Metaworld task: nothing in it falls"):
        make_env("door-close-v3", ends_on_fall=True)
    with pytest.raises(ValueError, match="Metaworld task: nothing in it falls"):
        task_spec("door-close-v3", ends_on_fall=True)
    assert task_spec("door-close-v3", ends_on_fall=False).fixed_length
    with pytest.raises(ValueError, match="--episode-end fall: 'door-close-v3' is a Metaworld"):
        TrainConfig(task="door-close-v3", episode_end="fall", out=str(tmp_path)).validate()
    with pytest.raises(ValueError, match="--episode-end must be one of"):
        TrainConfig(episode_end="never", out=str(tmp_path)).validate()
    # the rule decides whether a Humanoid run may checkpoint by wall time
    humanoid = dict(task="humanoid-bow", steps=200_000, out=str(tmp_path))
    assert not timed_checkpoints(prepare_config(TrainConfig(**humanoid)))
    cfg = prepare_config(TrainConfig(**humanoid, episode_end="horizon"))
    assert cfg.ends_on_fall is False and timed_checkpoints(cfg)


def test_a_resume_checks_the_episode_rule_against_the_saved_run_s_task(tmp_path):
    """--episode-end given again on a resume is checked against the saved run's task (not
    the default task the command line did not name), and configs compare by the rule each
    task takes: on Metaworld 'task' and 'horizon' are one run; on Humanoid 'task' is the
    fall rule."""
    import json

    from orca_torch.training.config import TrainConfig, config_differences, prepare_config

    saved = TrainConfig(task="humanoid-bow", episode_end="fall", steps=200_000,
                        out=str(tmp_path))
    (tmp_path / "config.json").write_text(saved.to_json())
    given = TrainConfig(episode_end="fall", out=str(tmp_path))  # no --task
    cfg = prepare_config(given, resume=True, explicit={"episode_end", "out"})
    assert cfg.task == "humanoid-bow" and cfg.ends_on_fall is True
    bad = json.loads(saved.to_json()) | {"episode_end": "sometimes"}
    (tmp_path / "config.json").write_text(json.dumps(bad))
    with pytest.raises(ValueError, match="--episode-end must be one of"):
        prepare_config(TrainConfig(out=str(tmp_path)), resume=True, explicit={"out"})

    def differ(a: dict, b: dict) -> bool:
        return "episode_end" in config_differences(a, b, ["episode_end"])

    mw = {"task": "door-close-v3"}
    assert not differ(mw | {"episode_end": "task"}, mw | {"episode_end": "horizon"})
    assert not differ(mw, mw | {"episode_end": "horizon"})  # a config saved without it
    assert differ(mw | {"episode_end": "task"}, mw | {"episode_end": "fall"})
    hu = {"task": "humanoid-bow"}
    assert not differ(hu | {"episode_end": "task"}, hu | {"episode_end": "fall"})
    assert differ(hu | {"episode_end": "task"}, hu | {"episode_end": "horizon"})
