"""The command line: the flags generated from the config, short errors with exit 2,
scales and options as the runs see them, protocol sweeps, reports and plots."""

from __future__ import annotations

import json
import re
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from tensordict import TensorDict

pytest.importorskip("metaworld")

from orca_torch.training import TrainConfig  # noqa: E402
from orca_torch.training.config import add_config_arguments, config_from_args  # noqa: E402
from tests._tiny import run_main as _main  # noqa: E402
from tests._tiny import tiny_config  # noqa: E402

_cfg = tiny_config


# ------------------------------------------------------------------------------ the CLI
def _cli(*args, check=False):
    return subprocess.run([sys.executable, "-m", "orca_torch", *args], capture_output=True,
                          text=True, check=check)


def test_train_flags_are_generated_from_the_config():
    import argparse
    import dataclasses

    out = _cli("train", "--help", check=True).stdout
    for flag in ("--reward", "--demo", "--misaligned", "--agent", "--resume", "--num-envs",
                 "--scale", "--agent-opt", "--no-progress", "--logger", "--num-demos"):
        assert flag in out, flag
    p = argparse.ArgumentParser()
    add_config_arguments(p)
    names = {a.dest for a in p._actions} - {"help"}
    assert names == {f.name for f in dataclasses.fields(TrainConfig)}
    cfg, given = config_from_args(p.parse_args(["--steps", "7", "--agent-opt", "hidden=64",
                                                "--no-progress", "--scale", "bounded"]))
    assert (cfg.steps, cfg.agent_options, cfg.progress_bar, cfg.scale) == (7, {"hidden": 64},
                                                                        False, "bounded")
    assert given == {"steps", "agent_options", "progress_bar", "scale"}
    assert cfg.eval_every == TrainConfig().eval_every  # defaults come from the dataclass


@pytest.mark.parametrize(
    "args, message",
    [
        (["--steps", "0"], "--steps must be an integer > 0"),
        (["--eval-every", "-5"], "--eval-every must be an integer > 0"),
        (["--seed", "-1"], "--seed must be an integer >= 0"),
        (["--num-envs", "0"], "--num-envs must be an integer > 0"),
        (["--scale", "-2"], "--scale must be a finite number > 0"),
        (["--scale", "big"], "--scale must be auto, first_episode, bounded, none or a number"),
        (["--misaligned", "fast:9"], "LEVEL must be an integer 1-5"),
        (["--misaligned", "quick:2"], "--misaligned must be SPEED:LEVEL"),
        (["--agent-opt", "widht=3"], "has no option 'widht'"),
        (["--agent-opt", "hidden=abc"], "--agent-opt hidden must be an integer"),
        (["--agent-opt", "hidden"], "expected KEY=VALUE"),
        (["--reward", "orcaa"], "unknown reward 'orcaa'"),
        (["--task", "nope-v3"], "unknown task 'nope-v3'"),
        (["--steps", "ten"], "invalid int value"),
        (["--scale", "bounded", "--reward", "temporal_ot"], "scale='bounded' is ORCA's"),
        (["--reward", "env", "--tau", "3"], "--tau and --scale set the sequence rewards"),
        (["--reward", "ot", "--tau", "3"], "no reward of 'ot' has a temperature"),
        (["--reward", "orca", "--tau", "3"], "--tau 3 would change nothing: --scale auto gives "
                                             "progress"),
        (["--reward", "temporal_ot:500,orca", "--scale", "calibrated", "--tau", "3"],
         "--tau 3 would change nothing"),
        (["--agent-opt", "gamma=2"], "gamma must be in [0, 1]"),
        (["--agent-opt", "lr=-1"], "lr must be a finite number > 0"),
        (["--reward", "gaifo", "--gaifo-opt", "reward=bogus"], "reward must be one of"),
        (["--reward", "gaifo", "--agent", "drqv2"], "needs a one-step agent"),
        (["--steps", "1000"], "--steps 1000 ends inside the agent's random warm-up of 2000 "
                              "steps (random actions, no update), so the run would train "
                              "nothing: pass --steps 2000 or more, or shorten the warm-up with "
                              "--agent-opt random_steps=N (N <= 1000)"),
        (["--steps", "300", "--fast", "--agent-opt", "random_steps=400"],
         "random warm-up of 400 steps"),
        (["--misaligned", "fast"], "--misaligned fast has no level: write SPEED:LEVEL with "
                                   "LEVEL 1-5 (1 the mildest), e.g. --misaligned fast:2"),
        (["--checkpoint-minutes", "-1"], "--checkpoint-minutes must be a finite number >= 0"),
    ],
)
def test_cli_errors_are_short_and_exit_2(args, message, tmp_path, capsys):
    code, err = _main(capsys, "train", *args, "--out", str(tmp_path))
    assert code == 2, err
    assert message in err
    assert "Traceback" not in err and len(err.strip().splitlines()) <= 2
    assert not (tmp_path / "config.json").exists()  # refused before any setup


def test_auto_scale_is_progress_for_orca_and_first_episode_for_the_others():
    from orca_torch.rewards.spec import RewardSpec, resolve_scale

    def scales_of(reward, scale):
        return RewardSpec.parse(reward, scale).module_scales

    assert TrainConfig().scale == "auto"
    assert resolve_scale("auto", "orca") == "progress"
    assert resolve_scale("auto", "temporal_ot") == "first_episode"
    assert resolve_scale("bounded", "orca") == "bounded"
    assert resolve_scale("none", "orca") is None and resolve_scale("2.5", "dtw") == 2.5
    assert resolve_scale("auto", "env") is None and resolve_scale("calibrated", "gaifo") is None
    assert scales_of("temporal_ot:500000,orca", "auto") == ("first_episode", "progress")
    # the same choice spelled two ways (the old default, first_episode) for TemporalOT only
    assert scales_of("temporal_ot", "auto") == scales_of("temporal_ot", "first_episode")
    assert scales_of("orca", "auto") != scales_of("orca", "first_episode")
    with pytest.raises(ValueError, match="--scale must be auto"):
        resolve_scale("biggest", "orca")
    TrainConfig(reward="orca", tau=3.0, scale="first_episode").validate()  # tau is used there
    TrainConfig(reward="orca", tau=3.0, scale="none").validate()


def test_default_rewards_get_their_auto_scale(tmp_path):
    from orca_torch.training.loop import build_reward

    demos = [TensorDict({"state": torch.rand(30, 39)}, [30])]
    tot = build_reward(_cfg(tmp_path, reward="temporal_ot"), demos)
    orca = build_reward(_cfg(tmp_path, reward="orca"), demos)
    assert (tot.scale, orca.scale) == ("first_episode", "progress")
    sched = build_reward(_cfg(tmp_path, reward="temporal_ot:1000,orca"), demos)
    assert [m.scale for m in sched.stages] == ["first_episode", "progress"]
    assert build_reward(_cfg(tmp_path, reward="orca", scale="first_episode"), demos).scale == (
        "first_episode")


def test_protocol_gaifo_options_reach_only_the_gaifo_runs(tmp_path):
    from orca_torch.training.protocol import protocol_configs

    configs = protocol_configs(str(tmp_path), tasks=["door-close-v3"], rewards=["orca", "gaifo"],
                               seeds=[0, 1], gaifo_options={"grad_penalty": 10.0})
    assert {(c.reward, c.seed): c.gaifo_options for c in configs} == {
        ("orca", 0): {}, ("orca", 1): {}, ("gaifo", 0): {"grad_penalty": 10.0},
        ("gaifo", 1): {"grad_penalty": 10.0}}


def test_options_compare_as_the_settings_they_give():
    from orca_torch.agents import FAST_SAC, SACConfig
    from orca_torch.training.config import same_setting

    def same(name, ctx_a, a, ctx_b, b):
        return same_setting(name, {**ctx_a, name: a}, {**ctx_b, name: b})

    fast, full = {"agent": "sac", "fast": True}, {"agent": "sac", "fast": False}
    assert same("agent_options", fast, {}, fast, {"update_every": FAST_SAC.update_every})
    assert not same("agent_options", fast, {}, fast, {"update_every": 2})
    assert same("agent_options", full, {}, full, {"update_every": SACConfig().update_every})
    # each side over its own defaults (a different ``fast`` is a difference of its own)
    assert not same("agent_options", fast, {}, full, {"update_every": 1})
    drq = {"agent": "drqv2", "fast": False}
    assert same("agent_options", drq, {"batch_size": 512}, drq, {})
    assert same("gaifo_options", fast, {"grad_penalty": 0.0}, fast, {})
    assert not same("gaifo_options", fast, {"grad_penalty": 1.0}, fast, {})
    assert not same("agent_options", fast, {"nope": 1}, fast, {})  # does not parse
    # other fields: scales as the reward sees them, the rest as they are
    tot, orca = {"reward": "temporal_ot"}, {"reward": "orca"}
    assert same("scale", tot, "auto", tot, "first_episode")
    assert not same("scale", orca, "auto", orca, "first_episode")
    assert not same("seed", fast, 0, fast, 1) and same("seed", fast, 3, fast, 3)


def test_resume_compares_scales_as_the_reward_sees_them(tmp_path):
    """A run saved with the old default (first_episode) resumes under --scale auto where that
    is the same reward (TemporalOT) and is refused where it is not (ORCA)."""
    import dataclasses
    import json

    from orca_torch.training.loop import resolve_config

    for reward, clash in (("temporal_ot", False), ("orca", True), ("env", False)):
        run = tmp_path / reward
        run.mkdir()
        saved = _cfg(run, reward=reward, scale="first_episode")
        (run / "config.json").write_text(json.dumps(dataclasses.asdict(saved)))
        given = _cfg(run, reward=reward)  # scale auto
        if clash:
            with pytest.raises(ValueError, match="scale: saved 'first_episode', given 'auto'"):
                resolve_config(given, resume=True, explicit={"scale"})
        else:
            assert resolve_config(given, resume=True, explicit={"scale"}).scale == (
                "first_episode")


def test_resume_with_contradicting_flags_is_a_usage_error(straight_run, capsys):
    out, _ = straight_run
    code, err = _main(capsys, "train", "--resume", "--out", str(out), "--seed", "3")
    assert code == 2 and "seed: saved 0, given 3" in err, err
    code, err = _main(capsys, "train", "--resume", "--out", str(out), "--tau", "-1")
    assert code == 2 and "--tau must be a finite number > 0" in err
    # --steps against the saved run's warm-up (125 steps), not the default agent's (2000)
    code, err = _main(capsys, "train", "--resume", "--out", str(out), "--steps", "100")
    assert code == 2 and "--steps 100 ends inside the agent's random warm-up of 125" in err, err


def test_cli_failures_exit_1_and_debug_shows_the_traceback(tmp_path, capsys):
    code, err = _main(capsys, "train", "--resume", "--out", str(tmp_path / "nothing"))
    assert code == 1 and "no run to resume" in err
    assert "Traceback" not in err and len(err.strip().splitlines()) <= 2
    with pytest.raises(FileNotFoundError, match="no run to resume"):  # --debug: the real error
        _main(capsys, "--debug", "train", "--resume", "--out", str(tmp_path / "nothing"))
    res = _cli("train", "--steps", "0")  # and the same through the installed entry point
    assert res.returncode == 2 and "--steps must be an integer > 0" in res.stderr


@pytest.mark.parametrize(
    "args, message",
    [
        (["demos", "collect", "--task", "nope-v3"], "--task: unknown task 'nope-v3'"),
        (["demos", "collect", "--task", "door-close-v3", "--seeds", "-1"], "--seeds must be"),
        (["demos", "misalign", "x.pt", "--level", "9"], "--level must be 1-5"),
        (["demos", "show", "x.pt", "--frames", "0"], "--frames must be >= 1"),
        (["plot", "/no/such/run"], "is not a directory"),
        (["protocol", "--seeds", "0"], "--seeds takes S (seeds 0..S-1)"),
        (["protocol", "--seeds", "4-3"], "which is empty"),
        (["protocol", "--seeds", "1,1"], "each seed >= 0 and once"),
        (["protocol", "--seeds", "x"], "got 'x'"),
        (["protocol", "--rewards", "nope"], "unknown reward 'nope'"),
        (["protocol", "--agent-opt", "update_every=0"], "update_every must be >= 1"),
        (["protocol", "--agent-opt", "updat=2"], "has no option 'updat'"),
        (["protocol", "--agent-opt", "update_every"], "expected KEY=VALUE"),
        (["protocol", "--gaifo-opt", "grad_penalty=1"], "--gaifo-opt is for gaifo runs"),
        (["protocol", "--rewards", "gaifo", "--gaifo-opt", "nope=1"], "no option 'nope'"),
    ],
)
def test_other_commands_refuse_bad_arguments_with_exit_2(args, message, capsys):
    code, err = _main(capsys, *args)
    assert code == 2 and message in err, err
    assert "Traceback" not in err and len(err.strip().splitlines()) <= 2


def test_protocol_seeds_ranges_and_demo_seed_reach_the_configs():
    from orca_torch.cli import build_parser
    from orca_torch.training.protocol import protocol_configs

    parser = build_parser(["protocol"])

    def seeds(text):
        return parser.parse_args(["protocol", "--out", "/tmp/x", "--seeds", text]).seeds

    assert seeds("3") == [0, 1, 2] and seeds("3-4") == [3, 4] and seeds("0,2") == [0, 2]
    cfgs = protocol_configs("/tmp/x", tasks=["door-close-v3"], rewards=["orca"],
                            seeds=seeds("3-4"), demo_seed=1003)
    assert [(c.seed, c.demo_seed) for c in cfgs] == [(3, 1003), (4, 1003)]
    assert cfgs[0].out.endswith("door-close-v3/orca/seed3")


def test_protocol_agent_options_reach_every_run(tmp_path, capsys):
    """--agent-opt sets the agent of each run; a sweep asking other options does not count
    the finished runs (their config differs)."""
    tiny = ["--tasks", "door-close-v3", "--rewards", "env", "--seeds", "1", "--steps", "125",
            "--eval-every", "125", "--eval-episodes", "1", "--jobs", "1",
            "--agent-opt", "random_steps=100", "--agent-opt", "hidden=16",
            "--agent-opt", "batch_size=16"]
    code, err = _main(capsys, "protocol", "--out", str(tmp_path), *tiny,
                      "--agent-opt", "update_every=3")
    assert code == 0, err
    run = tmp_path / "door-close-v3" / "env" / "seed0"
    saved = json.loads((run / "config.json").read_text())["agent_options"]
    assert saved == {"random_steps": 100, "hidden": 16, "batch_size": 16, "update_every": 3}
    result = json.loads((run / "result.json").read_text())
    assert result["config"]["agent_options"]["update_every"] == 3
    from orca_torch.cli import main

    assert main(["protocol", "--out", str(tmp_path), *tiny, "--agent-opt", "update_every=3",
                 "--table-only"]) == 0
    counted = capsys.readouterr().out
    assert re.search(r"\| door-close-v3 \| env \| 0 \| -?\d+\.\d\d \|", counted)
    assert "no finished runs" not in counted
    assert main(["protocol", "--out", str(tmp_path), *tiny, "--table-only"]) == 0
    other = capsys.readouterr().out
    assert "no finished runs made with this sweep's config (1 result.json made with" in other
    assert "| door-close-v3 | env | 0 | not counted (made with another agent_options" in other
    # options equal to the defaults are no other config: update_every=1 is the fast SAC's
    assert main(["protocol", "--out", str(tmp_path), *tiny, "--agent-opt", "update_every=3",
                 "--agent-opt", "alpha_init=0.1", "--table-only"]) == 0
    assert "no finished runs" not in capsys.readouterr().out
    # an unfinished run started with other options says so
    (run / "result.json").unlink()
    assert main(["protocol", "--out", str(tmp_path), *tiny, "--table-only"]) == 0
    assert "| 0 | not counted (started with another agent_options" in capsys.readouterr().out


def test_damaged_demo_file_fails_with_exit_1_naming_it(tmp_path, capsys):
    bad = tmp_path / "demo.pt"
    bad.write_bytes(b"not a demo")
    code, err = _main(capsys, "demos", "show", str(bad))
    assert code == 1 and "demo.pt" in err and "damaged" in err
    assert len(err.strip().splitlines()) <= 2


def test_report_of_a_damaged_result_fails_with_exit_1_and_a_bad_folder_with_exit_2(
        tmp_path, capsys):
    """--report: a truncated result.json is a failure (1), not a usage error; a folder that
    is no run folder is a usage error (2) that names it."""
    run = tmp_path / "door-close-v3" / "orca" / "seed0"
    run.mkdir(parents=True)
    (run / "result.json").write_text('{"step": 1')
    code, err = _main(capsys, "protocol", "--report", str(tmp_path))
    assert code == 1 and "result.json is damaged" in err
    run.rename(run.parent / "seed0_old")
    code, err = _main(capsys, "protocol", "--report", str(tmp_path))
    assert code == 2 and "seed0_old is not a run folder" in err


def test_tiny_protocol_through_a_local_ray_instance(tmp_path):
    """Two runs of a few hundred steps as Ray tasks; result files, then the report from
    them alone; a second call skips the finished runs."""
    pytest.importorskip("ray")
    from orca_torch.training.protocol import protocol_configs, protocol_report, run_protocol

    configs = protocol_configs(str(tmp_path), tasks=["door-close-v3"], rewards=["orca", "env"],
                               seeds=[0], steps=125, eval_every=125, eval_episodes=1,
                               agent_options={"random_steps": 125, "hidden": 16,
                                              "batch_size": 16})
    table = run_protocol(configs, str(tmp_path), launcher="ray", jobs=2)
    for reward in ("orca", "env"):
        result = json.loads((tmp_path / "door-close-v3" / reward / "seed0" /
                             "result.json").read_text())
        assert result["step"] == 125 and result["config"]["reward"] == reward
    assert "| door-close-v3 |" in table and "IQM" in table
    assert (tmp_path / "table.md").read_text().strip() == table.strip()
    assert protocol_report(configs, str(tmp_path), plots=False) == table  # files alone
    mtime = (tmp_path / "door-close-v3" / "orca" / "seed0" / "result.json").stat().st_mtime
    run_protocol(configs, str(tmp_path), launcher="serial")  # finished runs are skipped
    assert (tmp_path / "door-close-v3" / "orca" / "seed0" / "result.json").stat().st_mtime == mtime
    # the small files can be exported and reported from alone
    from orca_torch.training.protocol import (
        export_results,
        read_result_tree,
        report_results,
        tree_report,
    )

    copied = export_results(configs, tmp_path / "docs", label=None)
    assert sorted(p.name for p in copied[0].iterdir()) == ["config.json", "log.csv",
                                                           "result.json"]
    docs = tmp_path / "docs"
    assert report_results(read_result_tree(docs), docs, labels=["orca", "env"],
                          run_dirs=copied, plots=False) == table
    assert "| door-close-v3 | orca | 0 |" in table  # the per-run rows
    assert "| door-close-v3 |" in tree_report(docs, plots=False)
    # a finished run made with another config is reported, never reused silently
    from dataclasses import replace

    from orca_torch.training.protocol import run_one

    other = run_one(replace(configs[0], scale="bounded"))
    assert "made with another config (scale: 'auto' there, 'bounded' asked)" in (
        other["error"])


def test_reports_list_every_run_with_its_largest_q_and_stopped_runs(tmp_path):
    """Per-run rows come from the small files alone: the largest |Q|, the training return's
    growth past the first episode (10), runs that stopped with an error (exported too, with
    or without an evaluation), and finished runs of another config (neither counted nor
    exported)."""
    import dataclasses

    from orca_torch.training.logs import LOG_FIELDS
    from orca_torch.training.protocol import export_results, protocol_report, tree_report

    def run(seed, qs, trains, *, error=None, scale="calibrated", result_cfg=None,
            successes=None):
        cfg = TrainConfig(task="door-close-v3", reward="orca", seed=seed, scale=scale,
                          out=str(tmp_path / "sweep" / "door-close-v3" / "orca" / f"seed{seed}"))
        d = Path(cfg.out)
        d.mkdir(parents=True)
        rows = [",".join(LOG_FIELDS)]
        for i, (q, tr) in enumerate(zip(qs, trains, strict=True)):
            row = {k: "" for k in LOG_FIELDS}
            row.update(step=str(5000 * (i + 1)), norm_return=str(0.1 * (i + 1)),
                       q_abs_max=str(q), train_reward=str(tr))
            if successes is not None:
                row["success_rate"] = str(successes[i])
            rows.append(",".join(row[k] for k in LOG_FIELDS))
        if qs:
            (d / "log.csv").write_text("\n".join(rows) + "\n")
        (d / "config.json").write_text(json.dumps(dataclasses.asdict(cfg)))
        if error:
            (d / "error.txt").write_text(error + "\n")
        if not error or result_cfg is not None:
            (d / "result.json").write_text(json.dumps({
                "step": 5000 * len(qs), "norm_return": 0.1 * len(qs), "success_rate": 1.0,
                "q_abs_max": qs[-1], "config": dataclasses.asdict(result_cfg or cfg)}))
        return cfg

    cfgs = [run(0, [2.0, 55.0, 9.0], [10.0, 30.0, -40.0]),
            run(1, [3.0, 8.0], [10.0, 25.0]),
            run(2, [4.0, 1.5e4], [10.0, 1e3], error="RewardSanityError: reward 1.04e4",
                successes=[0.0, 0.5]),
            run(3, [], [], error="RewardSanityError: at once"),
            run(4, [1.0], [0.5], scale="bounded")]
    old = TrainConfig(task="door-close-v3", reward="orca", seed=5, scale="first_episode",
                      out=str(tmp_path / "sweep" / "door-close-v3" / "orca" / "seed5"))
    cfgs.append(run(5, [7.0], [10.0], error="ValueError: made with another config",
                    result_cfg=old))
    run(6, [1.0], [1.0], error="x")  # not in the sweep: not exported
    text = protocol_report(cfgs, str(tmp_path / "sweep"), plots=False)
    assert "Runs of different lengths (5000, 10000, 15000 steps)" in text
    assert ("| door-close-v3 | orca | 5 | not counted (made with another scale; its final "
            "0.10)") in text
    copied = export_results(cfgs, tmp_path / "docs", label="calibrated")
    assert [p.name for p in copied] == ["seed0", "seed1", "seed2", "seed3", "seed4"]
    assert sorted(p.name for p in copied[2].iterdir()) == ["config.json", "error.txt",
                                                           "log.csv"]
    text = tree_report(tmp_path / "docs", plots=False)
    # max over the run; the logs hold no success rates, so no last-3 means
    assert "| door-close-v3 | calibrated | 0 | 0.30 | 1.00 | - | 55 | 4x |" in text
    assert "| door-close-v3 | calibrated | 1 | 0.20 | 1.00 | - | 8 | 2.5x |" in text
    # a stopped run counts with its last evaluation (none: 0)
    assert ("| door-close-v3 | calibrated | 2 | 0.20, counted: stopped (RewardSanityError) "
            "after step 10000, its last evaluation | 0.50 | - | 1.5e+04 | 100x |") in text
    assert ("| door-close-v3 | calibrated | 3 | 0.00, counted: stopped (RewardSanityError) "
            "before its first evaluation, as 0 | 0.00 | - | nan | - |") in text
    # bounded: no factor
    assert "| door-close-v3 | calibrated | 4 | 0.10 | 1.00 | - | 1 | - |" in text
    # the statistics: finished runs and the two a sanity check stopped (0.3, 0.2, 0.2, 0, 0.1)
    assert "| door-close-v3 | 0.16 [0.08, 0.24] · IQM 0.17 [0.03, 0.27] (5) |" in text
    # exported again after the run stopped: its old result is removed, not paired with it
    (Path(cfgs[1].out) / "result.json").unlink()
    (Path(cfgs[1].out) / "error.txt").write_text("RuntimeError: later\n")
    export_results(cfgs, tmp_path / "docs", label="calibrated")
    assert sorted(p.name for p in copied[1].iterdir()) == ["config.json", "error.txt",
                                                           "log.csv"]


def test_report_of_a_sweep_in_progress_aggregates_over_the_shared_tasks(tmp_path):
    """Labels that cover different tasks (a sweep half done) get their per-task rows, and the
    aggregate is over the tasks every label has, said so."""
    from orca_torch.training.protocol import report_results

    def res(x):
        return {"norm_return": x, "success_rate": 1.0, "step": 100, "q_abs_max": 1.0}

    results = {"env": {"a": {0: res(1.0)}, "b": {0: res(0.5)}},
               "orca": {"a": {0: res(0.2), 1: res(0.4)}}}
    text = report_results(results, tmp_path, plots=True)
    one = "0.50 [0.50, 0.50] · IQM 0.50 [0.50, 0.50] (1)"
    assert f"| b | {one} | - |" in text  # orca has no b
    assert ("| **tasks every label has (a)** | 1.00 [1.00, 1.00] · IQM 1.00 "
            "[1.00, 1.00] (1) | 0.30 [0.20, 0.40]") in text  # orca's aggregate over a only
    full = report_results({"env": results["env"]}, tmp_path / "full", plots=False)
    assert "| **all tasks** | 0.75 [0.75, 0.75] · IQM 0.75" in full


def test_curve_labels_tell_settings_apart_and_skip_empty_logs(tmp_path):

    pytest.importorskip("matplotlib")
    from orca_torch.training.curves import plot_curves
    from orca_torch.training.curves import run_label as _label

    def run(name, *, rows=1, **kw):
        return _logged_run(tmp_path / name, rows, **kw)

    auto, progress = run("auto"), run("progress", scale="progress")
    first, tau = run("first", scale="first_episode"), run("tau", scale="first_episode", tau=3.0)
    assert _label(auto) == _label(progress)  # auto is progress for ORCA
    assert len({_label(auto), _label(first), _label(tau)}) == 3
    assert "tau 3" in _label(tau) and "scale first_episode" in _label(first)
    empty = run("empty", rows=0)
    out = plot_curves([auto, progress, first, tau, empty], tmp_path / "c.png",
                      labels={first: "paper"})
    assert out.stat().st_size > 0
    with pytest.raises(FileNotFoundError, match="no log.csv with an evaluation"):
        plot_curves([empty], tmp_path / "d.png")


def _logged_run(d: Path, rows: int = 1, **kw) -> Path:
    """A run directory with a config and ``rows`` evaluations in its log (no training)."""
    import dataclasses

    from orca_torch.training.logs import LOG_FIELDS

    d.mkdir(parents=True)
    cfg = TrainConfig(task="door-close-v3", reward="orca", **kw)
    (d / "config.json").write_text(json.dumps(dataclasses.asdict(cfg)))
    lines = [",".join(LOG_FIELDS)] + [",".join(
        {"step": str(5000 * (i + 1)), "norm_return": "0.5", "norm_se": "0.1",
         "success_rate": "1.0"}.get(k, "") for k in LOG_FIELDS) for i in range(rows)]
    (d / "log.csv").write_text("\n".join(lines) + "\n")
    return d


def test_plot_names_its_file_after_the_runs_and_shows_a_single_evaluation(tmp_path, capsys):
    pytest.importorskip("matplotlib")
    from orca_torch.cli import main
    from orca_torch.plot import curves_figure

    a = _logged_run(tmp_path / "runs" / "door-close-v3-orca-s0")
    b = _logged_run(tmp_path / "runs" / "door-close-v3-orca-s1", rows=3)
    plots = tmp_path / "runs" / "plots"
    assert main(["plot", str(a)]) == 0
    assert capsys.readouterr().out.strip() == f"wrote {plots / 'curves_door-close-v3-orca-s0.png'}"
    assert main(["plot", str(b)]) == 0  # another run: another file, the first one stays
    assert capsys.readouterr().out.strip() == f"wrote {plots / 'curves_door-close-v3-orca-s1.png'}"
    assert sorted(p.name for p in plots.iterdir()) == ["curves_door-close-v3-orca-s0.png",
                                                        "curves_door-close-v3-orca-s1.png"]
    assert main(["plot", str(a), str(b), "--out", str(tmp_path / "mine")]) == 0
    both = tmp_path / "mine" / "curves_door-close-v3-orca-s0+door-close-v3-orca-s1.png"
    assert capsys.readouterr().out.strip() == f"wrote {both}" and both.stat().st_size > 0
    # one evaluation is a point (a marker with its error bar), not an empty axis
    fig = curves_figure([a])
    line = fig.axes[0].lines[0]
    assert line.get_marker() == "o" and len(line.get_xdata()) == 1



def test_an_episode_plot_is_named_after_the_run_below_the_folder_given(straight_run, tmp_path,
                                                                        capsys):
    """A run's episode plot is named after its folders below the one given to plot (a
    sweep's task_reward_seed), never after the folders above it (issue 42)."""
    pytest.importorskip("matplotlib")
    import shutil

    from orca_torch.cli import main

    out, _ = straight_run
    sweep = tmp_path / "user" / "runs" / "sweep"
    shutil.copytree(out, sweep / "door-close-v3" / "orca" / "seed0")
    assert main(["plot", str(sweep), "--out", str(tmp_path / "plots")]) == 0
    text = capsys.readouterr().out
    assert f"wrote {tmp_path / 'plots' / 'episode_door-close-v3_orca_seed0.png'}" in text, text
    assert main(["plot", str(sweep / "door-close-v3" / "orca" / "seed0"), "--out",
                 str(tmp_path / "one")]) == 0
    assert f"wrote {tmp_path / 'one' / 'episode_seed0.png'}" in capsys.readouterr().out


def test_train_runs_one_torch_thread_on_a_cpu_unless_told():
    """On a loaded machine two threads made updates ten times slower (issue 42): a CPU run
    uses one unless --threads says otherwise; on CUDA torch keeps its default."""
    import argparse

    assert TrainConfig(device="cpu").torch_threads == 1
    assert TrainConfig(device="cpu", threads=2).torch_threads == 2
    p = argparse.ArgumentParser()
    add_config_arguments(p)
    assert config_from_args(p.parse_args(["--device", "cpu"]))[0].torch_threads == 1


def test_train_says_what_the_paper_defaults_cost_on_a_cpu(monkeypatch):
    """The default run is the paper's 1M-step, 2x1024 SAC: on a CPU the plan line says how
    long that takes and which setting README's CPU runs use; --fast runs get an estimate
    from the measured per-step costs (on CUDA: none)."""
    from orca_torch.training import cli as train_cli

    monkeypatch.setattr(train_cli, "torch_cuda", lambda: False)
    text = train_cli.plan(TrainConfig(reward="gaifo"))
    assert "1,000,000 steps, sac hidden 1024, batch 512, an update every 2 steps" in text
    assert "about 44 h" in text and "--fast --steps 50000" in text
    fast = train_cli.plan(TrainConfig(fast=True, steps=50_000))
    assert "50,000 steps, sac hidden 256" in fast
    # 50k env steps at 2.65 ms, 48k updates at 15 ms, 6 evaluations of 10 x 125 steps
    assert "about 15 min on a quiet 2-core CPU" in fast and "12 min of updates" in fast
    frames = train_cli.plan(TrainConfig(fast=True, steps=50_000, reward_input="pixels",
                                        encoder="resnet50:random", reward_size=64,
                                        shadows=False, lite_render=True))
    assert "of env steps and renders" in frames
    monkeypatch.setattr(train_cli, "torch_cuda", lambda: True)
    assert "\n" not in train_cli.plan(TrainConfig(reward="gaifo"))
    assert "\n" not in train_cli.plan(TrainConfig(fast=True, steps=50_000))


def test_the_plan_warns_of_a_one_point_curve():
    """--eval-every stays at 10000 for a 2500-step run: the plan line says the curve has one
    point and which --eval-every gives five (issue 42)."""
    from orca_torch.training import cli as train_cli

    short = train_cli.plan(TrainConfig(fast=True, steps=2500))
    assert ("note: --eval-every 10000 gives 1 evaluation in 2,500 steps (a curve of 1 point); "
            "pass e.g. --eval-every 500 for five.") in short
    assert "note:" not in train_cli.plan(TrainConfig(fast=True, steps=2500, eval_every=500))


def test_a_demo_study_exports_one_folder_per_demo_and_reports_demos_as_replicates(tmp_path):
    """--export-by demo: runs that differ by demo seed land in demo<k>/ folders, the report
    says its statistics are over demos, two runs of one demo are refused, and a tree that
    mixes seed and demo folders is refused rather than pooled."""
    import dataclasses
    import shutil

    from orca_torch.training.logs import LOG_FIELDS
    from orca_torch.training.protocol import export_results, read_result_tree, tree_report

    def run(demo, x, *, seed=0, reward="orca"):
        cfg = TrainConfig(task="door-close-v3", reward=reward, seed=seed, demo_seed=demo,
                          out=str(tmp_path / "runs" / f"d{demo}s{seed}{reward}"))
        d = Path(cfg.out)
        d.mkdir(parents=True)
        (d / "config.json").write_text(json.dumps(dataclasses.asdict(cfg)))
        row = {k: "" for k in LOG_FIELDS}
        row.update(step="100", norm_return=str(x), q_abs_max="1.0")
        (d / "log.csv").write_text(",".join(LOG_FIELDS) + "\n"
                                   + ",".join(row[k] for k in LOG_FIELDS) + "\n")
        (d / "result.json").write_text(json.dumps({
            "step": 100, "norm_return": x, "success_rate": x / 2, "q_abs_max": 1.0,
            "config": dataclasses.asdict(cfg)}))
        return cfg

    cfgs = [run(1000 + i, 0.1 * (i + 1)) for i in range(3)]
    cfgs += [run(1000 + i, 0.5, reward="temporal_ot") for i in range(3)]
    docs = tmp_path / "docs"
    copied = export_results(cfgs, docs, by="demo")
    assert [p.name for p in copied] == ["demo1000", "demo1001", "demo1002"] * 2
    tree = read_result_tree(docs)
    assert sorted(tree["orca"]["door-close-v3"]) == [1000, 1001, 1002]
    text = tree_report(docs, plots=False)
    assert text.startswith("Over demos: mean [95% CI] · IQM [95% CI] (demos)")
    assert "| door-close-v3 | 0.20 [0.10, 0.30] · IQM 0.20 [0.10, 0.30] (3) |" in text
    assert "| task | label | demo | final norm |" in text
    assert "| door-close-v3 | orca | 1001 | 0.20 | 0.10 |" in text
    # P(orca > temporal_ot): every orca run below every temporal_ot run
    assert "| orca | - | 0.00 [0.00, 0.00] |" in text
    with pytest.raises(ValueError, match="would both go to .*demo1000"):
        export_results([cfgs[0], run(1000, 0.3, seed=1)], tmp_path / "two", by="demo")
    # another run into a folder an earlier export filled, in a later call: refused
    with pytest.raises(ValueError, match="holds the run .*d1000s0orca, not .*d1000s2orca"):
        export_results([run(1000, 0.3, seed=2)], docs, by="demo")
    export_results(cfgs[:1], docs, by="demo")  # the same run again: replaced, as before
    # demos exported by seed: all would land in seed0
    with pytest.raises(ValueError, match="need --export-by demo"):
        export_results(cfgs[:3], tmp_path / "byseed", by="seed")
    # --num-demos 2 from demo seeds 1000 and 1001 share the demo of seed 1001
    two = [dataclasses.replace(c, num_demos=2) for c in cfgs[:2]]
    with pytest.raises(ValueError, match="demos overlap"):
        export_results(two, tmp_path / "overlap", by="demo")
    with pytest.raises(ValueError, match="by must be one of"):
        export_results(cfgs, docs, by="task")
    stray = docs / "door-close-v3" / "orca" / "seed_old"
    stray.mkdir()
    (stray / "result.json").write_text("{}")
    with pytest.raises(ValueError, match="seed_old is not a run folder"):
        tree_report(docs, plots=False)
    stray.rename(docs / "door-close-v3" / "orca" / "demo01001")  # not a plain integer
    with pytest.raises(ValueError, match="demo01001 is not a run folder"):
        read_result_tree(docs)
    shutil.rmtree(docs / "door-close-v3" / "orca" / "demo01001")
    export_results(cfgs[:1], docs, by="seed")  # now door-close-v3/orca/seed0 beside demo*
    with pytest.raises(ValueError, match="mixes seed<k> and demo<k> run folders"):
        tree_report(docs, plots=False)
    with pytest.raises(ValueError, match="mixes seed<k> and demo<k>"):
        read_result_tree(docs)


@pytest.mark.parametrize("label", ["../../x", "/abs/x", "x/y", "..", " orca", ".hidden"])
def test_an_export_label_is_one_folder_name_and_is_refused_before_any_write(tmp_path, label):
    import dataclasses

    from orca_torch.training.protocol import export_results

    cfg = TrainConfig(task="door-close-v3", reward="orca", seed=0, out=str(tmp_path / "r"))
    run = Path(cfg.out)
    run.mkdir()
    (run / "config.json").write_text(json.dumps(dataclasses.asdict(cfg)))
    (run / "result.json").write_text(json.dumps({"step": 1, "norm_return": 0.5,
                                                 "success_rate": 0.5,
                                                 "config": dataclasses.asdict(cfg)}))
    dest = tmp_path / "deep" / "docs"
    with pytest.raises(ValueError, match="the export label .* must be a plain name"):
        export_results([cfg], dest, label=label)
    assert not (tmp_path / "deep").exists() and not (tmp_path / "x").exists()
    assert export_results([cfg], dest, label="ok") == [dest / "door-close-v3" / "ok" / "seed0"]


def test_an_empty_out_or_a_reward_with_spaces_is_a_usage_error(tmp_path, capsys):
    code, err = _main(capsys, "train", "--task", "door-close-v3", "--out", "")
    assert code == 2 and "--out must name the run's directory, got ''" in err
    code, err = _main(capsys, "train", "--task", "door-close-v3", "--reward", " orca ")
    assert code == 2 and "has no spaces" in err


def test_an_export_into_the_sweep_itself_or_over_other_files_loses_nothing(tmp_path):
    import dataclasses

    from orca_torch.training.protocol import export_results, protocol_configs

    cfgs = protocol_configs(str(tmp_path / "runs"), tasks=["door-close-v3"], rewards=["orca"],
                            seeds=[0])
    run = Path(cfgs[0].out)
    run.mkdir(parents=True)
    for name in ("config.json", "log.csv", "checkpoint.pt"):
        (run / name).write_text(json.dumps(dataclasses.asdict(cfgs[0])) if name ==
                                "config.json" else "x")
    (run / "error.txt").write_text("RewardSanityError: x\n")
    before = sorted(p.name for p in run.iterdir())
    export_results(cfgs, tmp_path / "runs")  # --export = --out: nothing to copy
    assert sorted(p.name for p in run.iterdir()) == before
    with pytest.raises(ValueError, match="lies inside the run"):
        export_results(cfgs, run / "docs")
    docs = tmp_path / "docs"
    (target,) = export_results(cfgs, docs)
    (target / "notes.md").write_text("mine")
    export_results(cfgs, docs)  # again: the user's file beside the run's stays
    assert (target / "notes.md").read_text() == "mine"
    assert sorted(p.name for p in target.iterdir()) == ["config.json", "error.txt", "log.csv",
                                                        "notes.md"]


def test_a_run_s_config_is_checked_and_resolved_once_and_parses_each_string_once(
        tmp_path, monkeypatch):
    """prepare_config validates, resolves and keeps what it parsed: the agent options and
    --misaligned are parsed once per value for the run, a change that touches them parses
    them again, and a replace that does not touch them keeps them."""
    import orca_torch.training.config as config
    from orca_torch.training.config import prepare_config

    calls = {"agent": 0, "misaligned": 0}
    parse_agent, parse_mis = config.parse_agent_options, config.parse_misaligned

    def count_agent(*a, **k):
        calls["agent"] += 1
        return parse_agent(*a, **k)

    def count_mis(*a, **k):
        calls["misaligned"] += 1
        return parse_mis(*a, **k)

    monkeypatch.setattr(config, "parse_agent_options", count_agent)
    monkeypatch.setattr(config, "parse_misaligned", count_mis)
    tiny = _cfg(tmp_path).agent_options
    cfg = prepare_config(_cfg(tmp_path, agent_options={**tiny, "hidden": 32},
                              misaligned="fast:2"))
    assert calls["agent"] == 1
    for _ in range(3):
        assert cfg.agent_settings().hidden == 32 and cfg.misalignment == ("fast", 2)
    # validate() checks the text once; the run reads the parsed value once
    assert calls == {"agent": 1, "misaligned": 2}
    other = cfg.replace(seed=5)
    assert other.agent_settings() is cfg.agent_settings() and calls["agent"] == 1
    changed = cfg.replace(agent_options={**tiny, "hidden": 64}, misaligned="slow:1")
    assert changed.agent_settings().hidden == 64 and changed.misalignment == ("slow", 1)
    assert calls == {"agent": 2, "misaligned": 3}
    assert cfg.agent_settings().hidden == 32  # the original keeps its own
    assert prepare_config(_cfg(tmp_path, misaligned=None)).misalignment is None
