"""Metaworld tasks: the task table, make_env, scripted expert demos and state features."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from orca_torch.tasks import (
    METAWORLD_TASKS,
    collect_demo,
    demo_meta,
    make_env,
    metaworld_feature_scale,
    metaworld_reward_features,
)
from orca_torch.tasks._render import rendering_available
from orca_torch.tasks.metaworld import (
    expert_policy,
    get_task,
    make_gym_env,
    success_hold_steps,
)

PAPER_TASKS = {
    "easy": {"button-press-v3", "door-close-v3"},
    "medium": {"door-open-v3", "window-open-v3", "lever-pull-v3", "hand-insert-v3",
               "door-unlock-v3"},
    "hard": {"push-v3", "basketball-v3", "stick-push-v3"},
}
DEMO_TASKS = ["button-press-v3", "door-open-v3", "lever-pull-v3", "push-v3"]

_RENDER_OK, _RENDER_WHY = rendering_available()
needs_gl = pytest.mark.skipif(not _RENDER_OK, reason=f"no offscreen GL backend: {_RENDER_WHY}")


@pytest.fixture(scope="module")
def demos():
    return {task: collect_demo(task, seed=0, pixels=False) for task in DEMO_TASKS}


def test_task_table_matches_the_paper():
    grouped: dict[str, set] = {}
    for name, task in METAWORLD_TASKS.items():
        assert task.name == name
        grouped.setdefault(task.difficulty, set()).add(name)
        assert 125 <= task.horizon <= 175
        assert task.camera in {"corner", "corner2", "corner3", "corner4"}
    assert grouped == PAPER_TASKS


def test_unknown_task_names_are_explained():
    with pytest.raises(ValueError, match=r"unknown task 'door-open-v2'.*renamed it 'door-open-v3'"):
        make_env("door-open-v2")
    with pytest.raises(ValueError, match=r"unknown Metaworld task 'reach'.*expected one of"):
        get_task("reach")
    with pytest.raises(TypeError, match="task must be a task name"):
        make_env(3)


@pytest.mark.parametrize("kwargs, message", [
    (dict(size=4), "size must be an int >= 8"),
    (dict(action_repeat=0), "action_repeat must be an int >= 1"),
])
def test_bad_env_arguments(kwargs, message):
    with pytest.raises(ValueError, match=message):
        make_env("button-press-v3", **kwargs)


def test_make_env_specs_time_feature_and_horizon():
    from torchrl.envs.utils import check_env_specs

    env = make_env("door-open-v3", seed=0)
    check_env_specs(env, seed=0)
    horizon = METAWORLD_TASKS["door-open-v3"].horizon
    roll = env.rollout(horizon + 10, break_when_any_done=True)
    assert roll.batch_size[0] == horizon  # truncated exactly at the task's horizon
    assert roll["next", "truncated"][-1].item() and not roll["next", "done"][:-1].any()
    obs = roll["next", "observation"]
    assert obs.shape == (horizon, 40) and obs.dtype == torch.float32
    expected = torch.arange(1, horizon + 1, dtype=torch.float32) / horizon
    torch.testing.assert_close(obs[:, -1], expected)
    assert roll["observation"][0, -1] == 0
    assert roll["next", "success"].dtype == torch.bool
    assert roll["next", "success"].shape == (horizon, 1)


def test_time_feature_can_be_dropped():
    env = make_env("door-open-v3", seed=0, time_feature=False)
    assert env.observation_spec["observation"].shape == (39,)


def test_resets_randomise_the_object():
    env = make_env("push-v3", seed=3)
    starts = torch.stack([env.reset()["observation"][4:7] for _ in range(4)])
    assert torch.cdist(starts, starts).max() > 1e-3


def test_seed_makes_the_scene_repeatable():
    first = make_env("push-v3", seed=5).reset()["observation"]
    again = make_env("push-v3", seed=5).reset()["observation"]
    torch.testing.assert_close(first, again)


def test_observation_layout_is_as_documented():
    # action_repeat=1: entries 18:36 repeat the state one *env* step earlier
    env = make_gym_env("push-v3", seed=0, time_feature=False, action_repeat=1)
    env.reset()
    raw = env.unwrapped
    previous = None
    for _ in range(3):
        obs, *_ = env.step(np.array([0.5, 0.2, 0.1, 1.0], dtype=np.float32))
        state = obs["observation"]
        np.testing.assert_allclose(state[0:3], raw.get_endeff_pos(), atol=1e-6)
        np.testing.assert_allclose(state[4:7], raw._get_pos_objects()[:3], atol=1e-6)
        np.testing.assert_allclose(state[7:11], raw._get_quat_objects()[:4], atol=1e-6)
        np.testing.assert_allclose(state[36:39], raw._target_pos, atol=1e-6)
        if previous is not None:
            np.testing.assert_allclose(state[18:36], previous[0:18], atol=1e-6)
        previous = state


def test_success_is_read_into_the_torchrl_env():
    env = make_env("button-press-v3", seed=0)
    policy = expert_policy("button-press-v3")

    def act(td):
        state = td["observation"][:39].double().numpy()
        td["action"] = torch.as_tensor(np.clip(policy.get_action(state), -1, 1)).float()
        return td

    roll = env.rollout(60, act, break_when_any_done=True)
    assert roll["next", "success"].any()
    assert not roll["next", "success"][0].item()


@pytest.mark.parametrize("task", DEMO_TASKS)
def test_expert_demos_succeed_and_hold(demos, task):
    demo = demos[task]
    spec = METAWORLD_TASKS[task]
    n = demo.batch_size[0]
    hold = success_hold_steps(spec.horizon)
    assert 20 < n <= spec.horizon + 1
    assert demo["success"][-hold:].all() and not demo["success"][0]
    assert demo["state"].shape == (n, 39) and demo["action"].shape == (n, 4)
    assert "pixels" not in demo.keys()
    assert demo["action"].abs().max() <= 1
    torch.testing.assert_close(demo["index"], torch.arange(n))
    meta = demo_meta(demo)
    assert meta["task"] == task and meta["seed"] == 0 and meta["kind"] == "expert"
    assert meta["horizon"] == spec.horizon and meta["action_repeat"] == 2
    assert meta["fps"] == pytest.approx(40.0)


def test_lever_pull_expert_holds_still_after_success(demos):
    demo = demos["lever-pull-v3"]
    first = int(demo["success"].float().argmax())
    assert METAWORLD_TASKS["lever-pull-v3"].zero_action_after_success
    assert (demo["action"][first:] == 0).all()
    assert demo["action"][:first].abs().sum() > 0
    assert (demos["door-open-v3"]["action"][:-1].abs().sum(-1) > 0).all()


def test_demo_is_deterministic_by_seed(demos):
    again = collect_demo("button-press-v3", seed=0, pixels=False)
    torch.testing.assert_close(again["state"], demos["button-press-v3"]["state"])
    other = collect_demo("button-press-v3", seed=1, pixels=False)
    assert (other["state"][0, 4:7] - again["state"][0, 4:7]).abs().max() > 1e-3


def test_full_episode_runs_to_the_horizon():
    demo = collect_demo("button-press-v3", seed=0, pixels=False, full_episode=True)
    assert demo.batch_size[0] == METAWORLD_TASKS["button-press-v3"].horizon + 1


def test_collect_argument_errors():
    with pytest.raises(ValueError, match="max_attempts must be an int >= 1"):
        collect_demo("button-press-v3", seed=0, pixels=False, max_attempts=0)
    with pytest.raises(TypeError, match="seed must be an int"):
        collect_demo("button-press-v3", seed="0", pixels=False)


def _coverage(learner, demo):
    """Mean over demo frames of the distance to the nearest learner frame."""
    return torch.cdist(demo, learner).min(dim=1).values.mean()


def _random_states(task, seed, steps):
    env = make_gym_env(task, seed=seed, time_feature=False)
    rng = np.random.default_rng(seed)
    obs, _ = env.reset()
    states = [obs["observation"]]
    for _ in range(steps - 1):
        obs, *_ = env.step(rng.uniform(-1, 1, 4).astype(np.float32))
        states.append(obs["observation"])
    return torch.from_numpy(np.stack(states))


@pytest.mark.parametrize("task", ["door-open-v3", "push-v3"])
def test_features_match_another_seeds_expert_better_than_random(demos, task):
    reference = demos[task]["state"]
    other = collect_demo(task, seed=1, pixels=False)["state"]
    rand = _random_states(task, seed=1, steps=reference.shape[0])
    q = metaworld_reward_features(reference)
    expert = _coverage(metaworld_reward_features(other, reference), q)
    random = _coverage(metaworld_reward_features(rand, reference), q)
    assert expert < 0.5 * random


def test_features_ignore_where_the_scene_was_placed(demos):
    states = demos["push-v3"]["state"].clone()
    shifted = states.clone()
    offset = torch.tensor([0.05, -0.03, 0.0])
    shifted[:, 0:3] += offset  # hand and object moved together
    shifted[:, 4:7] += offset
    torch.testing.assert_close(
        metaworld_reward_features(shifted, states), metaworld_reward_features(states)
    )
    feats = metaworld_reward_features(states)
    assert feats.shape == (states.shape[0], 6)
    torch.testing.assert_close(feats[0, 3:], torch.zeros(3))  # no displacement at reset


def test_feature_scale_is_one_number_for_all_dims(demos):
    states = demos["door-open-v3"]["state"]
    scale = metaworld_feature_scale(states)
    assert scale.ndim == 0 and scale > 0
    raw = metaworld_reward_features(states, scale=1.0)
    torch.testing.assert_close(metaworld_reward_features(states), raw / scale)
    # batched demos pool into one scale; time-feature columns are ignored
    batched = torch.stack([states, states])
    torch.testing.assert_close(metaworld_feature_scale(batched), scale)
    with_time = torch.cat([states, torch.rand(states.shape[0], 1)], dim=-1)
    torch.testing.assert_close(metaworld_reward_features(with_time), raw / scale)


def test_feature_errors():
    with pytest.raises(ValueError, match=r"states must have shape \(..., T, S\) with S >= 39"):
        metaworld_reward_features(torch.zeros(5, 10))
    with pytest.raises(TypeError, match="states must be a torch.Tensor"):
        metaworld_reward_features(np.zeros((5, 39)))


@pytest.mark.render
@needs_gl
def test_pixels_env_renders_a_few_frames():
    from torchrl.envs.utils import check_env_specs

    env = make_env("button-press-v3", seed=0, pixels=True, size=32)
    check_env_specs(env, seed=0)
    roll = env.rollout(2)
    assert roll["pixels"].shape == (2, 32, 32, 3) and roll["pixels"].dtype == torch.uint8
    assert roll["pixels"].float().std() > 1  # an actual picture, not a blank buffer


@pytest.mark.render
@needs_gl
def test_pixel_demo_is_rendered_the_right_way_up(tmp_path):
    from orca_torch.tasks._render import camera_is_upside_down
    from orca_torch.tasks.demo import save_demo

    demo = collect_demo("button-press-v3", seed=0, pixels=True, size=24)
    n = demo.batch_size[0]
    assert demo["pixels"].shape == (n, 24, 24, 3) and demo["pixels"].dtype == torch.uint8
    assert demo_meta(demo)["camera"] == "corner"
    env = make_gym_env("button-press-v3", pixels=True, size=24, seed=0)
    obs, _ = env.reset()
    assert camera_is_upside_down(env.unwrapped.model, env.unwrapped.data, "corner")
    # Metaworld's corner camera is declared upside down: frames come back turned by 180
    raw = env.env.render()
    np.testing.assert_array_equal(obs["pixels"], raw[::-1, ::-1])
    assert not np.array_equal(raw, raw[::-1, ::-1])
    save_demo(demo, tmp_path / "d.pt")
    assert (tmp_path / "d.preview.gif").stat().st_size > 0


def test_missing_gl_backend_names_the_system_packages(monkeypatch):
    from orca_torch.tasks import _render

    monkeypatch.setenv("MUJOCO_GL", "egl")
    monkeypatch.setitem(_render._PROBED, "egl", "RuntimeError: cannot load libEGL")
    with pytest.raises(RuntimeError, match=r"apt-get install -y libegl1 libgl1-mesa-dri"):
        _render.ensure_rendering()
    ok, why = _render.rendering_available()
    assert not ok and "cannot load libEGL" in why
    with pytest.raises(RuntimeError, match="MUJOCO_GL='egl' failed"):
        make_env("button-press-v3", pixels=True, size=16)
