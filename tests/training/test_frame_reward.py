"""The reward from frames (``--reward-input pixels``): one render a step for the agent's and
the reward's frames, the frames never stored, the config's rules, and the pixel path of
training end to end at tiny size (random-weight ResNet-50, DrQ-v2, resume)."""

from __future__ import annotations

import dataclasses
import json
import re
import warnings

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from tensordict import TensorDict

from orca_torch.tasks._gym import render_size, resize_frame
from orca_torch.tasks._render import rendering_available
from orca_torch.training import TrainConfig
from orca_torch.training.config import config_differences

pytest.importorskip("metaworld")
_RENDER_OK, _RENDER_WHY = rendering_available()
needs_gl = pytest.mark.skipif(not _RENDER_OK, reason=f"no offscreen GL backend: {_RENDER_WHY}")


def test_resize_frame_is_the_encoders_filter_and_keeps_a_frame_of_its_size():
    rng = np.random.default_rng(0)
    frame = rng.integers(0, 256, (48, 48, 3), dtype=np.uint8)
    assert resize_frame(frame, 48) is frame
    small = resize_frame(frame, 20)
    assert small.shape == (20, 20, 3) and small.dtype == np.uint8
    x = torch.from_numpy(frame).permute(2, 0, 1)[None].double()
    want = torch.nn.functional.interpolate(x, size=(20, 20), mode="bilinear", antialias=True)
    got = torch.from_numpy(small).permute(2, 0, 1)[None].double()
    assert (got - want).abs().max() <= 0.5 + 1e-3  # rounded to the nearest integer
    assert render_size(True, 84, 224) == 224 and render_size(False, 84, 64) == 64
    assert render_size(True, 84, None) == 84 and render_size(False, 84, None) is None


def _resized_reference(frame: np.ndarray, size: int) -> np.ndarray:
    x = torch.from_numpy(frame).permute(2, 0, 1)[None].float()
    if x.shape[-2:] != (size, size):
        x = torch.nn.functional.interpolate(x, size=(size, size), mode="bilinear",
                                            antialias=True, align_corners=False)
    return x[0].permute(1, 2, 0).round().clamp(0, 255).to(torch.uint8).numpy()


def test_a_non_square_frame_is_resized_to_a_square_even_with_one_side_right():
    rng = np.random.default_rng(1)
    for shape in ((48, 64, 3), (64, 48, 3), (48, 20, 3)):
        frame = rng.integers(0, 256, shape, dtype=np.uint8)
        out = resize_frame(frame, 48)
        assert out.shape == (48, 48, 3), shape
        np.testing.assert_array_equal(out, _resized_reference(frame, 48))


@settings(max_examples=100, deadline=None)
@given(H=st.integers(1, 20), W=st.integers(1, 20), C=st.integers(1, 4),
       size=st.sampled_from([8, 12]), seed=st.integers(0, 2**31 - 1))
def test_resize_frame_of_any_size_and_channel_count_is_the_reference(H, W, C, size, seed):
    frame = np.random.default_rng(seed).integers(0, 256, (H, W, C), dtype=np.uint8)
    out = resize_frame(frame, size)
    assert out.dtype == np.uint8 and out.shape == (size, size, C)
    np.testing.assert_array_equal(out, _resized_reference(frame, size))
    view = np.ascontiguousarray(frame[::-1])[::-1]  # a strided view of the same frame
    np.testing.assert_array_equal(resize_frame(view, size), out)


@pytest.mark.parametrize("frame", [
    np.zeros((8, 6, 3), dtype=np.float32),  # floats in [0, 1] would be cast to 0 or 1
    np.zeros((8, 6), dtype=np.uint8),
    np.zeros((2, 8, 6, 3), dtype=np.uint8),
    np.zeros((0, 6, 3), dtype=np.uint8),
])
def test_resize_frame_refuses_anything_but_one_uint8_frame_naming_its_shape(frame):
    with pytest.raises(ValueError, match=re.escape(f"shape {frame.shape}, dtype {frame.dtype}")):
        resize_frame(frame, 4)


@pytest.mark.render
@needs_gl
def test_one_render_a_step_serves_the_agents_and_the_rewards_frames():
    from orca_torch.tasks.metaworld import make_gym_env

    env = make_gym_env("door-close-v3", pixels=True, size=24, reward_size=40, seed=0)
    calls = []
    inner_render = env.render_frame

    def counted():
        frame = inner_render()
        calls.append(frame)
        return frame

    env.render_frame = counted
    obs, _ = env.reset()
    for _ in range(2):
        obs, *_ = env.step(np.zeros(env.action_space.shape, dtype=np.float32))
    assert len(calls) == 3  # reset + 2 steps, one render each
    assert calls[-1].shape == (40, 40, 3)  # rendered at the larger size
    np.testing.assert_array_equal(obs["reward_pixels"], calls[-1])
    np.testing.assert_array_equal(obs["pixels"], resize_frame(calls[-1], 24))
    assert env.observation_space["pixels"].shape == (24, 24, 3)
    assert env.observation_space["reward_pixels"].shape == (40, 40, 3)
    env.close()


def test_the_reward_frames_are_read_by_the_reward_and_never_stored():
    from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer

    from orca_torch import SequenceReward
    from orca_torch.transforms import TrajectoryRewardTransform

    torch.manual_seed(0)
    T = 6
    demo = torch.randint(0, 256, (5, 8, 8, 3), dtype=torch.uint8)
    class Enc(torch.nn.Module):  # frames (M, 8, 8, 3) uint8 -> (M, 4)
        def __init__(self):
            super().__init__()
            self.lin = torch.nn.Linear(8 * 8 * 3, 4)

        def forward(self, x):
            return self.lin(x.flatten(1).float() / 255)

    enc = Enc()
    module = SequenceReward("orca", demo, encoder=enc, metric="cosine", scale=None,
                            in_key=("next", "reward_pixels"), demo_key="pixels")
    frames = torch.randint(0, 256, (T, 8, 8, 3), dtype=torch.uint8)
    done = torch.zeros(T, 1, dtype=torch.bool)
    done[-1] = True
    td = TensorDict({"observation": torch.randn(T, 3), "reward_pixels": frames,
                     "next": {"reward_pixels": frames, "observation": torch.randn(T, 3),
                              "reward": torch.zeros(T, 1), "done": done}}, [T])
    t = TrajectoryRewardTransform(module, exclude_keys=("reward_pixels",
                                                        ("next", "reward_pixels")))
    rb = TensorDictReplayBuffer(storage=LazyTensorStorage(20), transform=t)
    rb.extend(td)
    stored = rb.storage[: len(rb)]
    assert "reward_pixels" not in stored.keys() and ("next", "reward_pixels") not in stored.keys(
        True)
    with torch.no_grad():
        want = module(td.clone()).get(("next", "reward"))
    torch.testing.assert_close(stored.get(("next", "reward")), want)
    assert "reward_pixels" in td.keys()  # the caller's batch is left as it was


@pytest.mark.parametrize("overrides, message", [
    ({"reward_input": "pixels"}, "needs a frame encoder: --encoder FILE"),
    ({"reward_input": "pixels", "encoder_weights": "/no/such.pth"},
     "--encoder '/no/such.pth': no such file"),
    ({"reward_input": "pixels", "encoder": "/no/such.pt"}, "--encoder '/no/such.pt': no such"),
    ({"reward_input": "pixels", "encoder": "resnet50:random", "encoder_weights": "random"},
     "--encoder and --encoder-weights both name"),
    ({"reward_input": "pixels", "encoder_weights": "random", "reward": "gaifo"},
     "--reward gaifo learns its own features"),
    ({"reward_input": "pixels", "encoder_weights": "random", "reward": "env"},
     "--reward env is the task's own reward"),
    ({"encoder_weights": "random"}, "--encoder is the frame encoder's"),
    ({"encoder": "resnet50"}, "--encoder is the frame encoder's"),
    ({"reward_input": "frames"}, "--reward-input must be 'state' or 'pixels'"),
    ({"reward_input": "pixels", "encoder_weights": "random", "reward_size": 4},
     "--reward-size must be an integer >= 8"),
    ({"metric": "l1"}, "--metric: unknown metric 'l1'"),
])
def test_frame_reward_config_errors_say_what_to_pass(overrides, message):
    with pytest.raises(ValueError, match=message.replace("(", r"\(").replace(")", r"\)")):
        TrainConfig(steps=5000, **overrides).validate()


def test_metric_auto_is_euclidean_on_states_and_cosine_on_frames_and_old_configs_agree():
    assert TrainConfig().cost_metric == "euclidean"
    assert TrainConfig(reward_input="pixels").cost_metric == "cosine"
    assert TrainConfig(metric="sqeuclidean", reward_input="pixels").cost_metric == "sqeuclidean"
    new = dataclasses.asdict(TrainConfig())
    # a config saved before these fields existed: metric "euclidean", no reward input
    old = {k: v for k, v in new.items()
           if k not in ("reward_input", "reward_size", "encoder_weights")}
    old["metric"] = "euclidean"
    assert config_differences(old, new) == {}
    pixels = dataclasses.asdict(TrainConfig(reward_input="pixels", encoder_weights="random"))
    assert set(config_differences(old, pixels)) == {"metric", "reward_input", "encoder_weights"}


@pytest.mark.render
@needs_gl
def test_pixel_drqv2_trains_on_the_frame_reward_and_resumes(tmp_path):
    """DrQ-v2 from 24x24 pixels with ORCA on 24x24 frames through a random-weight ResNet-50:
    the demo is collected with frames, the buffer holds no reward frames, and a run stopped
    after its first segment resumes to the end."""
    from orca_torch.training import train
    from orca_torch.training.loop import setup
    from tests._tiny import tiny_config

    cfg = tiny_config(tmp_path / "run", agent="drqv2", fast=False, pixel_size=24,
                      reward_input="pixels", reward_size=24, encoder_weights="random",
                      steps=250, eval_every=250, checkpoint_every=125, checkpoint_minutes=0.0,
                      device="cpu",
                      agent_options={"random_steps": 125, "hidden": 16, "batch_size": 8,
                                     "feature_dim": 8, "channels": 4, "buffer_size": 400})
    with pytest.warns(UserWarning, match="encoder resnet50:random"):
        first = train(cfg, overwrite=True, stop_after_segments=1)
    assert first["step"] == 125 and not (tmp_path / "run" / "result.json").exists()
    result = train(cfg, resume=True)
    assert result["step"] == 250 and np.isfinite(result["norm_return"])
    saved = json.loads((tmp_path / "run" / "config.json").read_text())
    assert saved["reward_input"] == "pixels" and saved["encoder_weights"] == "random"
    run = setup(cfg, resume=True)
    stored = run.rb.storage[: len(run.rb)]
    assert "pixels" in stored.keys() and "reward_pixels" not in stored.keys()
    assert run.reward.in_key == ("next", "reward_pixels") and run.reward.metric == "cosine"
    assert all(p.device.type == "cpu" for p in run.reward.parameters())


@pytest.mark.render
@needs_gl
def test_no_shadows_renders_other_frames_and_demos_record_it():
    from orca_torch.tasks import collect_demo, demo_meta
    from orca_torch.tasks.metaworld import make_gym_env

    frames = {}
    for shadows in (True, False):
        env = make_gym_env("door-close-v3", pixels=True, size=32, seed=0, shadows=shadows)
        obs, _ = env.reset()
        frames[shadows] = obs["pixels"].astype(int)
        env.close()
    assert np.abs(frames[True] - frames[False]).mean() > 0.5  # the shadows are gone
    demo = collect_demo("door-close-v3", seed=0, pixels=True, size=16, shadows=False)
    assert demo_meta(demo)["shadows"] is False
    with pytest.raises(ValueError, match="shadows=False is for the Metaworld tasks"):
        from orca_torch.tasks import make_env

        make_env("humanoid-bow", shadows=False)


def test_no_shadows_is_refused_where_nothing_renders_and_a_demo_of_other_light_too(tmp_path):
    from orca_torch.tasks.demo import make_demo, save_demo
    from orca_torch.training.build import build_demos

    with pytest.raises(ValueError, match="--no-shadows changes how frames are rendered"):
        TrainConfig(shadows=False, steps=5000).validate()
    demo = make_demo(None, success=torch.zeros(4, dtype=torch.bool),
                     pixels=torch.zeros(4, 8, 8, 3, dtype=torch.uint8),
                     meta={"task": "door-close-v3", "shadows": True})
    path = save_demo(demo, tmp_path / "d.pt")
    cfg = TrainConfig(reward_input="pixels", encoder_weights="random", shadows=False,
                      demos=[str(path)], steps=5000)
    with pytest.raises(ValueError, match="rendered with shadows and this run renders without"):
        build_demos(cfg)


def test_plot_says_why_a_frame_reward_run_has_no_episode_plot(tmp_path, capsys):
    pytest.importorskip("matplotlib")
    from orca_torch.cli import main
    from orca_torch.training.logs import LOG_FIELDS

    run = tmp_path / "runs" / "pix"
    (run / "episodes").mkdir(parents=True)
    cfg = TrainConfig(reward_input="pixels", encoder_weights="random")
    (run / "config.json").write_text(json.dumps(dataclasses.asdict(cfg)))
    row = {"step": "5000", "norm_return": "0.5", "norm_se": "0.1", "success_rate": "1.0"}
    (run / "log.csv").write_text(",".join(LOG_FIELDS) + "\n"
                                 + ",".join(row.get(k, "") for k in LOG_FIELDS) + "\n")
    (run / "episodes" / "eval_00005000.pt").write_bytes(b"x")
    (run / "reward.pt").write_bytes(b"x")  # never read: the plot is skipped, said so
    assert main(["plot", str(run)]) == 0
    assert "no episode plot for" in capsys.readouterr().out


def test_an_old_run_config_resumes_through_the_renamed_field(tmp_path):
    from orca_torch.training.loop import resolve_config

    run = tmp_path / "run"
    run.mkdir()
    cfg = TrainConfig(steps=5000, out=str(run))
    old = dataclasses.asdict(cfg)
    old["progress"] = old.pop("progress_bar")  # saved before the rename, without new fields
    for name in ("reward_input", "reward_size", "encoder_weights", "shadows"):
        old.pop(name)
    old["metric"] = "euclidean"
    (run / "config.json").write_text(json.dumps(old))
    resumed = resolve_config(TrainConfig(steps=6000, out=str(run)), resume=True,
                             explicit={"steps"})
    assert resumed.steps == 6000 and resumed.progress_bar is True


def test_frame_settings_of_a_state_run_are_no_setting():
    a = dataclasses.asdict(TrainConfig())
    b = dataclasses.asdict(TrainConfig(reward_size=96))
    assert config_differences(a, b) == {}
    p = dataclasses.asdict(TrainConfig(reward_input="pixels", reward_size=96))
    q = dataclasses.asdict(TrainConfig(reward_input="pixels"))
    assert set(config_differences(p, q)) == {"reward_size"}


@pytest.mark.render
@needs_gl
def test_a_pixel_agent_sees_the_same_frames_in_training_and_evaluation():
    from orca_torch.training.build import make_one_env

    cfg = TrainConfig(agent="drqv2", pixel_size=16, reward_input="pixels", reward_size=40,
                      encoder_weights="random")
    frames = []
    for reward_frames in (True, False):  # a training env, an evaluation env
        env = make_one_env(cfg, 0, True, reward_frames=reward_frames)
        frames.append(env.reset()["pixels"])
        env.close()
    assert frames[0].shape[-3:-1] == (16, 16)
    assert torch.equal(frames[0], frames[1])


def test_a_demo_file_of_another_camera_is_refused_and_other_sizes_are_resized(tmp_path):
    from orca_torch.tasks.demo import make_demo, save_demo
    from orca_torch.tasks.metaworld import get_task
    from orca_torch.training.build import build_demos

    def demo_file(name, **meta):
        demo = make_demo(None, success=torch.zeros(5, dtype=torch.bool),
                         pixels=torch.randint(0, 256, (5, 12, 12, 3), dtype=torch.uint8),
                         meta={"task": "door-close-v3", **meta})
        return str(save_demo(demo, tmp_path / name))

    cfg = dict(reward_input="pixels", encoder_weights="random", reward_size=8, steps=5000)
    with pytest.raises(ValueError, match="rendered from camera 'topview'"):
        build_demos(TrainConfig(demos=[demo_file("a.pt", camera="topview")], **cfg))
    right = get_task("door-close-v3").camera
    (demo,) = build_demos(TrainConfig(demos=[demo_file("b.pt", camera=right)], **cfg))
    assert demo.get("pixels").shape == (5, 8, 8, 3)


@needs_gl
def test_the_lite_render_draws_the_same_scene_cheaper_and_leaves_the_simulation_as_it_was():
    from orca_torch.tasks import collect_demo, demo_meta
    from orca_torch.tasks._render import simplify_meshes
    from orca_torch.tasks.metaworld import make_gym_env

    frames, states = {}, {}
    for simple in (False, True):
        env = make_gym_env("door-close-v3", pixels=True, size=64, seed=3, shadows=False,
                           lite_render=simple)
        obs, _ = env.reset()
        seen = [obs["pixels"].astype(int)]
        traj = [obs["observation"]]
        for step in range(3):
            obs, *_ = env.step(np.full(4, 0.5 * (-1) ** step, dtype=np.float32))
            seen.append(obs["pixels"].astype(int))
            traj.append(obs["observation"])
        model = env.unwrapped.model
        faces = int(model.mesh_facenum.sum())
        assert model.vis.quality.offsamples == (0 if simple else 4)  # no antialiasing
        frames[simple], states[simple] = (np.stack(seen), faces), np.stack(traj)
        env.close()
    assert np.array_equal(states[True], states[False])  # the same physics, bit for bit
    (full, full_faces), (lite, lite_faces) = frames[False], frames[True]
    assert lite_faces < 0.2 * full_faces
    diff = np.abs(full - lite)
    # the same scene: pixels apart at objects' edges (no antialiasing), nowhere else
    assert 0 < diff.mean() < 8.0 and (diff > 60).mean() < 0.05
    # only the triangle lists change: the vertices stay, and a scripted expert's whole
    # episode (its gripper meets the door) is the same bit for bit
    from orca_torch.tasks.metaworld import expert_policy, get_task

    def expert_states(simple: bool) -> np.ndarray:
        env = make_gym_env("door-close-v3", seed=3, time_feature=False)
        model = env.unwrapped.model
        if simple:
            verts, counts = model.mesh_vert.copy(), model.mesh_facenum.copy()
            before, after = simplify_meshes(model, max_faces=800)
            assert after < before and np.array_equal(model.mesh_vert, verts)
            changed = model.mesh_facenum != counts
            assert changed.any() and (model.mesh_facenum[changed] <= 800).all()
            assert int(counts[changed].sum()) == before
            assert int(model.mesh_facenum[changed].sum()) == after
        policy = expert_policy(get_task("door-close-v3"))
        obs, _ = env.reset()
        out = [obs["observation"]]
        for _ in range(get_task("door-close-v3").horizon):
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                action = policy.get_action(obs["observation"].astype(np.float64))
            obs, _, _, _, info = env.step(np.clip(action, -1, 1).astype(np.float32))
            out.append(obs["observation"])
        env.close()
        assert info["success"]
        return np.stack(out)

    assert np.array_equal(expert_states(True), expert_states(False))
    demo = collect_demo("door-close-v3", seed=0, pixels=True, size=16, shadows=False,
                        lite_render=True)
    assert demo_meta(demo)["lite_render"] is True
    with pytest.raises(ValueError, match="lite_render=True is for the Metaworld tasks"):
        from orca_torch.tasks import make_env

        make_env("humanoid-bow", lite_render=True)


@needs_gl
@pytest.mark.parametrize("other_event", ["made", "closed", "collected", "dropped"])
def test_an_env_renders_its_own_frames_while_another_env_is_made_or_closed(other_event):
    """MuJoCo's EGL contexts release the thread's current context whenever one is made or
    freed, gymnasium's renderer makes its own current only in rare cases, and a MuJoCo
    render context deletes its GL objects in whatever context is current: an env must still
    render its scene, not another context's or black, while a second rendering env (a
    pixel agent's evaluation env, a finished run's leftover) is made, closed, collected."""
    import gc

    from orca_torch.tasks import make_env

    def make(seed):
        return make_env("door-close-v3", seed=seed, reward_size=32, shadows=False,
                        lite_render=True)

    actions = torch.rand(5, 4, generator=torch.Generator().manual_seed(0)) * 2 - 1

    def episode(env, between=lambda i: None):
        td = env.reset()
        frames = [td["reward_pixels"].clone()]
        for i, action in enumerate(actions):
            between(i)
            td = env.step(td.set("action", action))
            frames.append(td["next", "reward_pixels"].clone())
            td = td["next"]
        return frames

    alone_env = make(0)
    alone = episode(alone_env)
    alone_env.close()
    others = []

    def between(i):
        if i == 1 and other_event == "dropped":  # a gym env, never closed
            from orca_torch.tasks.metaworld import make_gym_env

            others.append(make_gym_env("door-close-v3", seed=7, reward_size=32,
                                       shadows=False, lite_render=True))
            others[0].reset()
        elif i == 1:
            others.append(make(7))
            others[0].reset()
        if i == 2 and other_event in ("closed", "collected"):
            others[0].close()
        if i == 3 and other_event in ("collected", "dropped"):
            others.clear()
            gc.collect()

    env = make(0)
    beside = episode(env, between)
    env.close()
    if other_event == "made":
        others[0].close()
    assert all(frame.float().mean() > 10 for frame in beside), "black frames"
    for t, (a, b) in enumerate(zip(alone, beside, strict=True)):
        assert torch.equal(a, b), f"frame {t} differs from the env rendered alone"


def test_a_demo_of_other_meshes_is_refused_and_lite_render_needs_frames(tmp_path):
    from orca_torch.tasks.demo import make_demo, save_demo
    from orca_torch.training.build import build_demos

    with pytest.raises(ValueError, match="--lite-render changes how frames are rendered"):
        TrainConfig(lite_render=True, steps=5000).validate()
    demo = make_demo(None, success=torch.zeros(4, dtype=torch.bool),
                     pixels=torch.zeros(4, 8, 8, 3, dtype=torch.uint8),
                     meta={"task": "door-close-v3", "shadows": False})
    path = save_demo(demo, tmp_path / "d.pt")
    cfg = TrainConfig(reward_input="pixels", encoder="resnet50:random", shadows=False,
                      lite_render=True, demos=[str(path)], steps=5000)
    with pytest.raises(ValueError, match="rendered without --lite-render and this run renders "
                                         "with.*Drop --lite-render"):
        build_demos(cfg)


@needs_gl
def test_encoder_train_then_a_run_on_its_frames(tmp_path, capsys):
    """``orca-torch encoder train`` (a tiny one), ``encoder show``, a run's checks against
    what the file records, then a short state-SAC run with the frame reward through it."""
    from orca_torch.cli import main
    from orca_torch.training import train
    from tests._tiny import tiny_config

    enc = tmp_path / "enc.pt"
    args = ["encoder", "train", "--task", "door-close-v3", "--out", str(enc), "--episodes",
            "2", "--steps", "3", "--size", "32", "--no-shadows", "--lite-render",
            "--no-progress"]
    assert main(args) == 0
    out = capsys.readouterr().out
    assert "rendering 2 episodes of a mixed random policy" in out and f"wrote {enc}" in out
    assert main(args) == 2 and "exists: pass --overwrite" in capsys.readouterr().err
    assert main(["encoder", "show", str(enc)]) == 0
    meta = json.loads(capsys.readouterr().out)
    assert meta["render"] == {"size": 32, "shadows": False, "lite_render": True}
    assert meta["data"]["episodes"] == 3 and len(meta["data"]["sha256"]) == 64
    cfg = tiny_config(tmp_path / "run", reward_input="pixels", encoder=str(enc), reward_size=32,
                      shadows=False, lite_render=True)
    cfg.validate()
    for change, flag in ((dict(reward_size=64), "--reward-size 32"),
                         (dict(shadows=True), "add --no-shadows"),
                         (dict(task="button-press-v3"), "trained on 'door-close-v3'")):
        with pytest.raises(ValueError, match=re.escape(flag)):
            dataclasses.replace(cfg, **change).validate()
    result = train(cfg)
    assert result["step"] == 500 and np.isfinite(result["norm_return"])


@needs_gl
def test_the_frame_reward_example_ranks_the_expert_above_its_reversal_and_random_play():
    """examples/frame_reward.py on the committed demo video and trained encoder: it runs as
    a user runs it and prints every episode's summed reward, the expert's the largest."""
    import os
    import subprocess
    import sys
    from pathlib import Path

    root = Path(__file__).resolve().parents[2]
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(
        [str(root), *filter(None, [os.environ.get("PYTHONPATH")])])}
    inputs = root / "docs" / "protocol-video" / "inputs"
    done = subprocess.run(
        [sys.executable, str(root / "examples" / "frame_reward.py"),
         "--video", str(inputs / "door-close-v3.mp4"),
         "--encoder", str(inputs / "encoders" / "door-close-v3.pt")],
        capture_output=True, text=True, timeout=600, cwd=root, env=env)
    assert done.returncode == 0, done.stderr[-3000:]
    sums = dict(re.findall(r"^(.+?)\s+summed ORCA reward\s+(\S+),", done.stdout, re.M))
    assert set(sums) == {"expert, another scene", "expert, reversed", "random policy 0",
                         "random policy 1"}, done.stdout
    sums = {k: float(v) for k, v in sums.items()}
    assert all(np.isfinite(list(sums.values())))
    assert sums["expert, another scene"] == max(sums.values()), sums


def _tiny_encoder_file(path, seed: int, size: int = 32):
    """A trained-encoder file for door-close-v3 frames at ``size`` px (no shadows, lite
    render), fitted for two steps on random frames: its weights, not its quality, matter."""
    from orca_torch.frame_cnn import train_frame_encoder
    from orca_torch.tasks.registry import task_camera

    g = torch.Generator().manual_seed(seed)
    episodes = [torch.randint(0, 256, (8, size, size, 3), generator=g, dtype=torch.uint8)
                for _ in range(3)]
    meta = {"task": "door-close-v3", "camera": task_camera("door-close-v3"),
            "render": {"size": size, "shadows": False, "lite_render": True}}
    enc = train_frame_encoder(episodes, size=size, steps=2, episodes_per_batch=2,
                              frames_per_episode=4, shift=0, seed=seed, meta=meta,
                              progress=False, channels=(4, 4, 8, 8), features=8)
    return enc.save(path)


@needs_gl
def test_a_frame_reward_run_keeps_its_encoder_file_by_reference_and_its_demo_once(tmp_path):
    """The run folder of a frame reward with an encoder file: ``reward.pt`` names the file
    and its SHA-256 instead of copying its weights, and holds the encoded demo; the
    checkpoint holds neither, only what the run changes (and the encoder's reference). A
    resume from it ends as the run without a stop does, and an encoder file changed since
    the start is refused."""
    import hashlib

    from orca_torch.training import train
    from orca_torch.training.checkpoint import load_checkpoint_file
    from orca_torch.training.resume import EncoderChangedError
    from tests._tiny import tiny_config

    enc_path = _tiny_encoder_file(tmp_path / "enc.pt", seed=0)
    common = dict(reward_input="pixels", reward_size=32, shadows=False, lite_render=True,
                  encoder=str(enc_path), steps=250, eval_every=250, checkpoint_every=125,
                  checkpoint_minutes=0.0, device="cpu")
    straight = train(tiny_config(tmp_path / "straight", **common))
    run = tmp_path / "run"
    cfg = tiny_config(run, **common)
    assert train(cfg, stop_after_segments=1)["step"] == 125
    payload = torch.load(run / "reward.pt", weights_only=True)
    digest = hashlib.sha256(enc_path.read_bytes()).hexdigest()
    assert payload["encoder"]["sha256"] == digest and payload["encoder"]["kind"] == "trained"
    assert not [k for k in payload["state_dict"] if ".cnn." in k or k.startswith("encoder.")]
    assert payload["state_dict"]["demo_features"].numel() > 0
    ck = load_checkpoint_file(run / "checkpoint.pt")
    assert "demo_features" in ck["reward_fixed"] and any(
        k.startswith("encoder.") for k in ck["reward_fixed"])
    assert not set(ck["reward"]) & set(ck["reward_fixed"]) and "log_scale" in ck["reward"]
    assert ck["reward_encoder"]["sha256"] == digest
    resumed = train(cfg, resume=True)
    for key in ("step", "norm_return", "train_reward", "loss_actor", "loss_qvalue",
                "reward_scale"):
        assert resumed[key] == straight[key], key
    # an encoder file replaced by another since the run started
    cfg2 = tiny_config(tmp_path / "run2", **common)
    train(cfg2, stop_after_segments=1)
    _tiny_encoder_file(enc_path, seed=1)
    with pytest.raises(EncoderChangedError, match="the encoder file changed"):
        train(cfg2, resume=True)


@needs_gl
def test_encoder_train_explores_under_the_runs_episode_rule(tmp_path, capsys):
    """A Humanoid encoder's exploration episodes end as the runs' do (--episode-end): to the
    horizon under ``horizon``, at the fall under the task's rule; the file records the rule;
    a fall rule on a Metaworld task is a usage error."""
    from orca_torch.cli import main
    from orca_torch.tasks import task_spec
    from orca_torch.tasks.frames import explore_frames

    horizon = task_spec("humanoid-bow").horizon
    whole = explore_frames("humanoid-bow", seeds=[3], size=32, ends_on_fall=False)
    fallen = explore_frames("humanoid-bow", seeds=[3], size=32)
    assert whole[0].shape[0] == horizon + 1 and fallen[0].shape[0] < horizon // 2
    assert torch.equal(whole[0][:5], fallen[0][:5])  # the same scene and actions until then
    enc = tmp_path / "enc.pt"
    assert main(["encoder", "train", "--task", "humanoid-bow", "--out", str(enc),
                 "--episodes", "1", "--steps", "2", "--size", "32", "--episode-end",
                 "horizon", "--no-progress"]) == 0
    assert f"{horizon + 1} explored" in capsys.readouterr().out
    assert main(["encoder", "show", str(enc)]) == 0
    assert json.loads(capsys.readouterr().out)["data"]["episode_end"] == "horizon"
    code = main(["encoder", "train", "--task", "door-close-v3", "--out", str(tmp_path / "m.pt"),
                 "--episode-end", "fall", "--no-progress"])
    err = capsys.readouterr().err
    assert code == 2 and "--episode-end fall: 'door-close-v3' is a Metaworld task" in err, err
