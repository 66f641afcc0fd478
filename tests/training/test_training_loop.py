"""The training loop end to end on door-close-v3 (a few hundred steps of a tiny state SAC):
the buffer holds the module's rewards, exact resume, schedules, GAIfO and the env oracle,
pixel buffers (benchmarks/reward_ranking.py on such a run: benchmarks/tests/)."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch
from tensordict import TensorDict

pytest.importorskip("metaworld")

from orca_torch.rewards import RewardSchedule, SequenceReward  # noqa: E402
from orca_torch.training import TrainConfig, train  # noqa: E402
from orca_torch.training.build import rebuild_reward  # noqa: E402
from orca_torch.training.checkpoint import load_checkpoint_file  # noqa: E402
from orca_torch.training.logs import MACHINE_FIELDS, read_log  # noqa: E402
from orca_torch.training.resume import restore_reward_state  # noqa: E402
from tests._tiny import run_main as _main  # noqa: E402
from tests._tiny import tiny_config  # noqa: E402

_cfg = tiny_config


def test_smoke_losses_finite_and_evaluated(straight_run):
    out, result = straight_run
    assert result["step"] == 500
    for key in ("loss_actor", "loss_qvalue", "loss_alpha", "q_abs", "q_abs_max"):
        assert torch.isfinite(torch.tensor(result[key])), key
    rows = read_log(out / "log.csv")
    assert [int(r["step"]) for r in rows] == [250, 500]
    assert 0.0 <= result["success_rate"] <= 1.0
    assert (out / "episodes" / "eval_00000500.pt").exists()
    saved = json.loads((out / "result.json").read_text())
    assert saved["step"] == 500 and saved["config"]["task"] == "door-close-v3"
    assert float(rows[-1]["reward_scale"]) > 0  # the first episode's factor is logged


def _storage(ck):
    """The stored transitions of a checkpointed replay buffer, as a TensorDict, and their
    number."""

    flat = ck["rb"]["_storage"]["_storage"]
    n = ck["rb"]["_storage"]["_len"]
    td = TensorDict({k: v[:n] for k, v in flat.items()}, [n]).unflatten_keys(".")
    return td, n


def _stored_episodes(storage, n):
    """Split the stored flat transitions at done: (first flat index, length) per episode."""
    done = storage["next", "done"][:n].reshape(-1)
    ends = (torch.nonzero(done).reshape(-1) + 1).tolist()
    starts = [0] + ends[:-1]
    return list(zip(starts, [e - s for s, e in zip(starts, ends, strict=True)], strict=True))


def test_buffer_holds_the_modules_rewards(straight_run):
    """The rewards a run writes into its replay buffer equal those of the reward module (as
    saved, with the checkpoint's fixed scale) on the same stored episodes."""
    out, _ = straight_run
    ck = load_checkpoint_file(out / "checkpoint.pt")
    storage, n = _storage(ck)
    module = rebuild_reward(out)  # from its config, demos and reward.pt
    assert isinstance(module, SequenceReward) and module.method == "orca"
    restore_reward_state(module, ck)  # the entries the run changed (its scale)
    assert bool(module.scale_fixed)
    reward, env_reward = storage["next", "reward"][:n], storage["next", "env_reward"][:n]
    assert not torch.allclose(reward, env_reward)
    episodes = _stored_episodes(storage, n)
    assert len(episodes) == 4 and all(length == 125 for _, length in episodes)
    for i, (start, length) in enumerate(episodes):
        obs = storage["observation"][start : start + length]
        nxt = storage["next", "observation"][start : start + length]
        expected = module(nxt[None], initial=obs[:1])[0]
        torch.testing.assert_close(reward[start : start + length, 0], expected)
        if i == 0:  # the paper's scale: the first episode sums to 10
            assert float(expected.sum()) == pytest.approx(10.0, rel=1e-5)


def _same_checkpoints(run_a, run_b):
    """The two runs' checkpoints, after checking that their agents and rewards are equal."""
    a = load_checkpoint_file(run_a / "checkpoint.pt")
    b = load_checkpoint_file(run_b / "checkpoint.pt")
    for part in ("agent", "reward"):
        for key, value in a[part].items():
            assert torch.equal(value, b[part][key]), (part, key)
    return a, b


def test_resume_continues_exactly(straight_run, tmp_path):
    out, _ = straight_run
    train(_cfg(tmp_path), stop_after_segments=1)
    assert not (tmp_path / "result.json").exists()  # not finished yet
    train(_cfg(tmp_path), resume=True)
    a, b = _same_checkpoints(out, tmp_path)
    rows_a = [{k: v for k, v in r.items() if k not in MACHINE_FIELDS}
              for r in read_log(out / "log.csv")]
    rows_b = [{k: v for k, v in r.items() if k not in MACHINE_FIELDS}
              for r in read_log(tmp_path / "log.csv")]
    assert rows_a == rows_b  # every logged value but the wall time
    # resuming with settings that contradict the saved run is refused, naming them
    with pytest.raises(ValueError, match=r"task: saved 'door-close-v3', given 'button-press-v3'"):
        train(_cfg(tmp_path, task="button-press-v3"), resume=True)
    with pytest.raises(ValueError, match=r"reward: saved 'orca', given 'temporal_ot'"):
        train(_cfg(tmp_path, reward="temporal_ot"), resume=True, explicit={"reward", "out"})
    # ... but flags that do not change what the run computes may change, and a longer run
    # keeps its buffer (the checkpoint's capacity, not one sized from the new --steps)
    longer = train(_cfg(tmp_path, steps=625, task="button-press-v3"), resume=True,
                   explicit={"steps", "out"})
    assert longer["step"] == 625
    assert json.loads((tmp_path / "config.json").read_text())["steps"] == 625  # persisted
    ck = load_checkpoint_file(tmp_path / "checkpoint.pt")
    assert ck["state"]["capacity"] == a["state"]["capacity"] == 625


def test_a_fresh_run_into_a_used_directory_is_refused(straight_run):
    out, _ = straight_run
    with pytest.raises(FileExistsError, match="holds another run.*--resume.*--overwrite"):
        train(_cfg(out))
    with pytest.raises(FileExistsError, match="finished at step 500.*--resume and a larger "
                                              "--steps"):
        train(_cfg(out))


def test_resume_errors_say_what_to_do(tmp_path, capsys):
    """A run killed before its first checkpoint: a new run there is refused and --resume
    finds nothing; both say what to do instead of sending the user to the other."""
    import dataclasses

    run = tmp_path / "killed"
    run.mkdir()
    (run / "config.json").write_text(json.dumps(dataclasses.asdict(_cfg(run))))
    with pytest.raises(FileExistsError) as err:
        train(_cfg(run))
    assert "left no checkpoint" in str(err.value) and "--overwrite" in str(err.value)
    assert "resume it with --resume" not in str(err.value)
    code, err = _main(capsys, "train", "--resume", "--out", str(run))
    assert code == 1, err
    assert "left no checkpoint yet" in err and "start it again with --overwrite" in err
    assert "point --out at the run you meant" in err
    assert "every 250 steps or 10 minutes" in err and len(err.strip().splitlines()) <= 2
    code, err = _main(capsys, "train", "--resume", "--out", str(tmp_path / "nothing"))
    assert code == 1 and "point --out at the run's directory, or drop --resume" in err


def test_a_run_stopped_before_its_first_segment_ends_resumes_exactly(straight_run, tmp_path,
                                                                     monkeypatch):
    """A run writes a checkpoint before its first step: one stopped at its first batch (here
    Ctrl-C) resumes with --resume and ends exactly as the uninterrupted run."""
    from orca_torch.training import loop

    def interrupted(run, batch):
        raise KeyboardInterrupt

    monkeypatch.setattr(loop, "collect", interrupted)
    with pytest.raises(KeyboardInterrupt):
        train(_cfg(tmp_path))
    ck = load_checkpoint_file(tmp_path / "checkpoint.pt")
    assert (ck["state"]["step"], ck["state"]["segment"], ck["rb"]["_storage"]["_len"]) == (
        0, 0, 0)
    monkeypatch.undo()
    train(_cfg(tmp_path), resume=True)
    out, _ = straight_run
    _same_checkpoints(out, tmp_path)
    rows = [[{k: v for k, v in r.items() if k not in MACHINE_FIELDS}
             for r in read_log(run / "log.csv")] for run in (out, tmp_path)]
    assert rows[0] == rows[1]


def test_kill_pid_of_a_run_closes_it_and_says_how_to_resume(tmp_path):
    """``kill PID`` (SIGTERM) of ``orca-torch train`` after its first checkpoint (written
    before the first step) exits 143 through Python: its lock is released, no "leaked
    semaphore" warning (multiprocessing's resource tracker gives one for a process killed
    outright) and the last line says how to go on."""
    import os
    import signal
    import subprocess
    import sys
    import time

    root = Path(__file__).resolve().parents[2]
    env = {**os.environ, "PYTHONPATH": str(root) + os.pathsep + os.environ.get("PYTHONPATH", "")}
    run = tmp_path / "run"
    proc = subprocess.Popen(
        [sys.executable, "-m", "orca_torch", "train", "--task", "door-close-v3", "--fast",
         "--steps", "5000", "--eval-episodes", "1", "--threads", "1", "--agent-opt",
         "random_steps=125", "--agent-opt", "hidden=32", "--agent-opt", "batch_size=32",
         "--out", str(run)], cwd=tmp_path, env=env, stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 240
        while not (run / "checkpoint.pt").exists():
            assert proc.poll() is None, proc.stderr.read()
            assert time.monotonic() < deadline, "no checkpoint in 240 s"
            time.sleep(0.05)
        proc.send_signal(signal.SIGTERM)
        _, err = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == 128 + signal.SIGTERM, err
    assert "leaked semaphore" not in err, err
    assert not (run / "run.lock").exists()
    assert err.rstrip().endswith(f"go on from there with 'orca-torch train --resume --out "
                                 f"{run}'."), err[-2000:]


def test_a_stopped_train_says_what_its_directory_allows(tmp_path):
    from orca_torch.training.cli import _stopped_message

    cfg = _cfg(tmp_path / "run")
    assert "start it again with the same command" in _stopped_message(cfg)
    (tmp_path / "run").mkdir()
    (tmp_path / "run" / "config.json").write_text("{}")
    assert "nothing to resume" in _stopped_message(cfg) and "--overwrite" in (
        _stopped_message(cfg))
    (tmp_path / "run" / "checkpoint.pt").write_bytes(b"")
    assert f"'orca-torch train --resume --out {tmp_path / 'run'}'" in _stopped_message(cfg)


def test_an_empty_on_disk_buffer_is_checkpointed_without_a_dump(tmp_path):
    """The first checkpoint of a pixel run (DrQ-v2's on-disk buffer, still empty: torchrl
    cannot dump one) names no buffer folder, and loads back into an empty buffer."""
    import time
    from types import SimpleNamespace

    from orca_torch.agents.drqv2 import DrQv2Config
    from orca_torch.training.loop import build_replay_buffer
    from orca_torch.training.resume import load_checkpoint, save_checkpoint
    from orca_torch.training.state import RunState

    agent = SimpleNamespace(config=DrQv2Config(buffer_size=50, batch_size=4), n_step=3,
                            uses_pixels=True, state_dict=dict, optim_state_dict=dict,
                            load_state_dict=lambda sd: None,
                            load_optim_state_dict=lambda sd: None)
    cfg = TrainConfig(agent="drqv2", steps=40)
    rb, _ = build_replay_buffer(cfg, agent, None, None, tmp_path, horizon=6)
    run = SimpleNamespace(cfg=cfg, run_dir=tmp_path, rb=rb, agent=agent, reward=None, gaifo=None,
                          state=RunState(t0=time.time()), train_stats={})
    save_checkpoint(run)
    ck = load_checkpoint_file(tmp_path / "checkpoint.pt")
    assert ck["rb_dir"] is None and not list(tmp_path.glob("buffer-*.ckpt"))
    again, _ = build_replay_buffer(cfg, agent, None, None, tmp_path, horizon=6)
    resumed = SimpleNamespace(**{**vars(run), "rb": again, "state": RunState()})
    load_checkpoint(resumed, ck)
    assert len(again) == 0 and resumed.state.step == 0
    T = 6
    done = torch.zeros(T, 1, dtype=torch.bool)
    done[-1] = True
    again.extend(TensorDict({
        "pixels": torch.zeros(T, 8, 8, 9, dtype=torch.uint8),
        "next": {"pixels": torch.zeros(T, 8, 8, 9, dtype=torch.uint8),
                 "reward": torch.randn(T, 1), "done": done, "terminated": done.clone()},
    }, [T]))
    assert len(again) == T  # the resumed buffer fills on disk
    assert any((tmp_path / "buffer").iterdir())


def test_a_checkpoint_by_wall_time_inside_a_segment_resumes_exactly(straight_run, tmp_path):
    """--checkpoint-minutes (here: after every episode) writes checkpoints inside a segment;
    a run stopped at one (step 375, one episode into its second segment) and resumed ends
    exactly as the uninterrupted run (checkpoints by steps only) does."""
    out, _ = straight_run
    train(_cfg(tmp_path, checkpoint_minutes=1e-9), stop_after_checkpoints=3)  # 125, 250, 375
    ck = load_checkpoint_file(tmp_path / "checkpoint.pt")
    assert (ck["state"]["step"], ck["state"]["segment"], ck["state"]["segment_batches"]) == (
        375, 1, 1)
    assert not (tmp_path / "result.json").exists()
    train(_cfg(tmp_path), resume=True)  # the default checkpoint_minutes: a resumable change
    a, b = _same_checkpoints(out, tmp_path)
    sa, n = _storage(a)
    sb, _ = _storage(b)
    for key in ("observation", "action", ("next", "reward")):
        assert torch.equal(sa[key][:n], sb[key][:n]), key
    rows_a = [{k: v for k, v in r.items() if k not in MACHINE_FIELDS}
              for r in read_log(out / "log.csv")]
    rows_b = [{k: v for k, v in r.items() if k not in MACHINE_FIELDS}
              for r in read_log(tmp_path / "log.csv")]
    assert rows_a == rows_b


def test_checkpoint_minutes_does_not_make_another_run(tmp_path):
    """checkpoint_minutes changes no result: a resume may change it, and a sweep counts a
    finished run saved without it (an earlier version) or with another value as its own."""
    import dataclasses

    from orca_torch.training.config import RESUMABLE_CHANGES, config_differences
    from orca_torch.training.loop import resolve_config

    assert "checkpoint_minutes" in RESUMABLE_CHANGES
    cfg = _cfg(tmp_path)
    saved = dataclasses.asdict(cfg)
    del saved["checkpoint_minutes"]
    other = dataclasses.replace(cfg, checkpoint_minutes=0.5)
    assert config_differences(saved, dataclasses.asdict(other)) == {}
    (tmp_path / "config.json").write_text(json.dumps(saved))
    again = resolve_config(dataclasses.replace(cfg, checkpoint_minutes=3.0), True,
                           {"checkpoint_minutes"})
    assert again.checkpoint_minutes == 3.0


def test_configs_differ_only_in_the_fields_that_change_what_a_run_computes():
    import dataclasses

    from orca_torch.training.config import RUN_INDEPENDENT, config_differences

    a = dataclasses.asdict(TrainConfig(seed=1, steps=5000))
    other = {"progress_bar": False, "threads": 3, "logger": "tensorboard",
             "checkpoint_minutes": 0.5, "out": "elsewhere", "device": "cuda:0"}
    assert set(other) == RUN_INDEPENDENT
    for name, value in other.items():
        b = {**a, name: value}
        assert config_differences(a, b) == {}, name  # the same run
        assert config_differences(a, b, names=[name]) == {name: (a[name], value)}  # if asked
    assert config_differences(a, {**a, **other, "seed": 2}) == {"seed": (1, 2)}
    assert config_differences(a, {**a, "steps": 9000}) == {"steps": (5000, 9000)}
    # names= is the fields to compare: none asked, none differ (a resume that changes only
    # resumable fields compares nothing)
    assert config_differences(a, {**a, "seed": 2, "steps": 9000}, names=[]) == {}
    assert config_differences(a, {**a, "seed": 2, "steps": 9000}, names={"seed"}) == {
        "seed": (1, 2)}


def test_options_given_again_on_resume_are_merged_with_the_saved_ones(tmp_path):
    import dataclasses

    from orca_torch.training.loop import resolve_config

    saved = _cfg(tmp_path)  # agent options random_steps=125, hidden=32, batch_size=32
    (tmp_path / "config.json").write_text(json.dumps(dataclasses.asdict(saved)))
    again = resolve_config(_cfg(tmp_path, agent_options={"hidden": 32}), True,
                           {"out", "agent_options"})  # --agent-opt hidden=32 once more
    assert again.agent_options == saved.agent_options
    again = resolve_config(_cfg(tmp_path, agent_options={"hidden": 32}, gaifo_options={}),
                           True, {"out", "agent_options", "gaifo_options", "steps"})
    assert again.agent_options == saved.agent_options and again.steps == saved.steps
    with pytest.raises(ValueError, match=r"agent_options: saved .*'hidden': 32.*given "
                                         r".*'hidden': 64"):
        resolve_config(_cfg(tmp_path, agent_options={"hidden": 64}), True,
                       {"out", "agent_options"})


def test_a_level_less_misalignment_is_refused_but_saved_ones_still_resume(tmp_path):
    import dataclasses

    from orca_torch.training.config import parse_misaligned, same_setting
    from orca_torch.training.loop import resolve_config

    with pytest.raises(ValueError, match="has no level: write SPEED:LEVEL"):
        parse_misaligned("slow")
    assert parse_misaligned("slow", saved=True) == ("slow", 1)  # what earlier versions did
    assert parse_misaligned("mixed:3") == ("mixed", 3)
    assert same_setting("misaligned", {"misaligned": "fast"}, {"misaligned": "fast:1"})
    assert not same_setting("misaligned", {"misaligned": "fast"}, {"misaligned": "fast:2"})
    saved = dataclasses.asdict(_cfg(tmp_path))
    saved["misaligned"] = "fast"  # a run saved by an earlier version
    (tmp_path / "config.json").write_text(json.dumps(saved))
    assert resolve_config(_cfg(tmp_path), True, {"out"}).misaligned == "fast"
    assert resolve_config(_cfg(tmp_path, misaligned="fast:1"), True,
                          {"out", "misaligned"}).misaligned == "fast"


def test_reward_schedule_in_training(tmp_path):
    result = train(_cfg(tmp_path, reward="temporal_ot:250,orca"))
    rows = read_log(tmp_path / "log.csv")
    assert [r["reward_method"] for r in rows] == ["temporal_ot", "orca"]
    module = rebuild_reward(tmp_path)
    assert isinstance(module, RewardSchedule)
    restore_reward_state(module, load_checkpoint_file(tmp_path / "checkpoint.pt"))
    ck = load_checkpoint_file(tmp_path / "checkpoint.pt")
    assert int(ck["reward"]["active_index"]) == 1
    assert bool(ck["reward"]["stages.0.scale_fixed"]) and bool(ck["reward"]["stages.1.scale_fixed"])
    assert torch.isfinite(torch.tensor(result["loss_qvalue"]))


@pytest.mark.parametrize("reward", ["env", "gaifo"])
def test_env_oracle_and_gaifo_runs(tmp_path, reward):
    result = train(_cfg(tmp_path, reward=reward, steps=375, eval_every=375,
                        checkpoint_every=375))
    assert torch.isfinite(torch.tensor(result["loss_qvalue"]))
    assert not (tmp_path / "reward.pt").exists()  # no sequence reward
    ck = load_checkpoint_file(tmp_path / "checkpoint.pt")
    storage, n = _storage(ck)
    if reward == "env":  # the stored reward is the task's own
        assert "env_reward" not in storage["next"].keys()
    else:  # GAIfO rewards sampled batches: storage keeps the env's reward untouched
        assert ck["gaifo"] is not None
        assert 0.0 <= result["disc_accuracy"] <= 1.0
        assert storage["next", "reward"][:n].abs().sum() > 0




def test_pixel_buffers_resume_into_their_own_scratch_folder(tmp_path):
    """DrQ-v2's on-disk buffer: a resumed run builds its storage in the same run directory
    and refills it from the checkpoint's dump."""
    from types import SimpleNamespace

    from orca_torch.agents.drqv2 import DrQv2Config
    from orca_torch.training.checkpoint import dump_replay_buffer, load_replay_buffer
    from orca_torch.training.loop import build_replay_buffer

    agent = SimpleNamespace(config=DrQv2Config(buffer_size=50, batch_size=4), n_step=3,
                            uses_pixels=True)
    cfg = TrainConfig(agent="drqv2", steps=40)
    T = 6
    done = torch.zeros(T, 1, dtype=torch.bool)
    done[-1] = True
    episode = TensorDict({
        "pixels": torch.randint(0, 255, (T, 8, 8, 9), dtype=torch.uint8),
        "next": {"pixels": torch.randint(0, 255, (T, 8, 8, 9), dtype=torch.uint8),
                 "reward": torch.randn(T, 1), "done": done, "terminated": done.clone()},
    }, [T])
    rb, _ = build_replay_buffer(cfg, agent, None, None, tmp_path, horizon=T)
    rb.extend(episode)
    dump_replay_buffer(rb, tmp_path / "buffer-0000000006.ckpt")
    again, _ = build_replay_buffer(cfg, agent, None, None, tmp_path, horizon=T, capacity=46)
    load_replay_buffer(again, tmp_path / "buffer-0000000006.ckpt")  # same scratch folder
    assert len(again) == T
    torch.testing.assert_close(again[:]["next", "reward"], rb[:]["next", "reward"])


@pytest.mark.parametrize("rule", ["fall", "horizon"])
def test_a_humanoid_run_follows_its_episode_rule(tmp_path, rule):
    """--episode-end reaches the training envs: with ``horizon`` each collected episode is
    the whole horizon (so steps = episodes x horizon), with ``fall`` random-action episodes
    end at the fall, long before it."""
    from orca_torch.tasks import task_spec
    from orca_torch.training import train

    horizon = task_spec("humanoid-bow").horizon
    cfg = tiny_config(tmp_path, task="humanoid-bow", episode_end=rule, misaligned=None,
                      steps=2 * horizon, eval_every=2 * horizon, checkpoint_every=2 * horizon,
                      agent_options={"random_steps": 2 * horizon, "hidden": 32,
                                     "batch_size": 32})
    result = train(cfg)
    if rule == "horizon":
        assert result["episodes"] == 2 and result["step"] == 2 * horizon
    else:
        assert result["episodes"] >= 4 and result["step"] >= 2 * horizon


def test_a_humanoid_run_of_whole_episodes_checkpoints_by_wall_time_and_resumes_exactly(
        tmp_path):
    """Under --episode-end horizon a Humanoid episode always lasts the horizon, so its run
    may checkpoint inside a segment as Metaworld's do: stopped at such a checkpoint and
    resumed, it ends exactly as the uninterrupted run."""
    from orca_torch.tasks import task_spec

    h = task_spec("humanoid-bow").horizon

    def cfg(out, **kw):
        return tiny_config(out, task="humanoid-bow", episode_end="horizon", misaligned=None,
                           steps=4 * h, eval_every=2 * h, checkpoint_every=2 * h,
                           agent_options={"random_steps": h, "hidden": 32, "batch_size": 32},
                           **kw)

    straight, stopped = tmp_path / "straight", tmp_path / "stopped"
    train(cfg(straight, checkpoint_minutes=0.0))
    train(cfg(stopped, checkpoint_minutes=1e-9), stop_after_checkpoints=3)
    ck = load_checkpoint_file(stopped / "checkpoint.pt")
    assert (ck["state"]["step"], ck["state"]["segment"], ck["state"]["segment_batches"]) == (
        3 * h, 1, 1)
    train(cfg(stopped), resume=True)
    a, b = _same_checkpoints(straight, stopped)
    sa, n = _storage(a)
    sb, _ = _storage(b)
    for key in ("observation", "action", ("next", "reward")):
        assert torch.equal(sa[key][:n], sb[key][:n]), key
    rows = [[{k: v for k, v in r.items() if k not in MACHINE_FIELDS}
             for r in read_log(d / "log.csv")] for d in (straight, stopped)]
    assert rows[0] == rows[1]
