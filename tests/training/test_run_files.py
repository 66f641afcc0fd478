"""Run files are never damaged in silence, and a run directory has one writer.

Every file a run reads (log.csv, checkpoint.pt, config.json, result.json, expert.json, a
replay-buffer dump) is checked when read: a damaged one is an error naming it and saying
what to do. A run holds a lock on its directory for its lifetime, released by the kernel
when its process dies; a sweep's local workers die with the sweep."""

from __future__ import annotations

import contextlib
import importlib.util
import io
import json
import os
import re
import shutil
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest
import torch
from tensordict import TensorDict
from torchrl.data import LazyMemmapStorage, TensorDictReplayBuffer

from orca_torch.training.checkpoint import (
    BUFFER_MANIFEST,
    CHECKPOINT_KEYS,
    DamagedFileError,
    atomic_save,
    atomic_write_text,
    dump_replay_buffer,
    load_checkpoint_file,
    load_replay_buffer,
)
from orca_torch.training.logs import LOG_FIELDS, RunLogger, read_log
from orca_torch.training.state import RunState
from tests._launch_jobs import alive as _alive
from tests._tiny import tiny_config

ROOT = Path(__file__).resolve().parents[2]
TINY_FLAGS = ["--task", "door-close-v3", "--misaligned", "fast:2", "--steps", "500",
              "--eval-every", "250", "--eval-episodes", "1", "--checkpoint-every", "250",
              "--fast", "--threads", "1", "--no-progress", "--agent-opt", "random_steps=125",
              "--agent-opt", "hidden=32", "--agent-opt", "batch_size=32"]


_cfg = tiny_config


@pytest.fixture(scope="module")
def finished_run(tmp_path_factory):
    """A tiny finished run (500 steps, evaluations at 250 and 500); tests damage copies.
    It was stopped at its first checkpoint and resumed: that checkpoint (step 250) is kept
    beside the run, as ``checkpoint-250.pt`` in its parent folder."""
    pytest.importorskip("metaworld")
    from orca_torch.training import train

    out = tmp_path_factory.mktemp("finished") / "run"
    train(_cfg(out), stop_after_segments=1)
    shutil.copy(out / "checkpoint.pt", out.parent / "checkpoint-250.pt")
    train(_cfg(out), resume=True)
    return out


def _copy(run: Path, tmp_path: Path) -> Path:
    dest = tmp_path / "run"
    shutil.copytree(run, dest)
    return dest


def _re(path) -> str:
    return re.escape(str(path))


def _env() -> dict[str, str]:
    return {**os.environ, "PYTHONPATH": str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", "")}


# ---------------------------------------------------------------------------- log.csv
def _log(tmp_path: Path) -> Path:
    log = RunLogger(tmp_path)
    for step in (250, 500):
        log.write({"step": step, "episodes": step // 500, "reward_method": "orca",
                   "norm_return": 0.123456789, "success_rate": 0.5})
    return tmp_path / "log.csv"


_LOG_DAMAGE = {
    "empty": (lambda t: "", "empty"),
    "header cut": (lambda t: t[:30], r"last line is cut off.*truncated"),
    "header cut at a comma": (lambda t: t[:t.index("norm_return")], "last line is cut off"),
    "row cut in a number": (lambda t: t[:t.rindex("0.123") + 4], r"last line is cut off"),
    "unknown column": (lambda t: t.replace("episodes", "episodez", 1),
                       r"unknown columns \['episodez'\]"),
    "a value missing": (lambda t: t[:t.rindex(",")] + "\r\n",
                        rf"line 3 has {len(LOG_FIELDS) - 1} values for {len(LOG_FIELDS)} columns"),
    "not a number": (lambda t: t.replace("0.123456789", "0.12x", 1),
                     r"line 2: norm_return is '0.12x'"),
    "a cut step": (lambda t: t.replace("\r\n500,", "\r\n5e,", 1), r"line 3: step is '5e'"),
}


@pytest.mark.parametrize("damage", sorted(_LOG_DAMAGE))
def test_a_damaged_log_csv_is_an_error_naming_it(tmp_path, damage):
    path = _log(tmp_path)
    assert [r["step"] for r in read_log(path)] == ["250", "500"]
    cut, why = _LOG_DAMAGE[damage]
    path.write_bytes(cut(path.read_bytes().decode()).encode())
    with pytest.raises(DamagedFileError, match=rf"run log {_re(path)} is damaged: .*{why}.*Restore "
                                               r"a good copy.*--overwrite"):
        read_log(path)
    with pytest.raises(DamagedFileError, match=_re(path)):
        RunLogger(tmp_path)  # what a resume reads


def test_a_log_csv_of_garbage_bytes_is_an_error_naming_it(tmp_path):
    path = _log(tmp_path)
    path.write_bytes(b"\xff\xfe\x00garbage")
    with pytest.raises(DamagedFileError, match=rf"cannot read the run log {_re(path)}.*Restore"):
        read_log(path)


def test_a_log_that_lost_rows_after_the_checkpoint_is_not_rewritten_without_them(tmp_path):
    path = _log(tmp_path)
    text = path.read_text()
    path.write_text(text[: text.index("500,")].replace("\r\n", "\n"))  # whole rows gone
    logger = RunLogger(tmp_path)
    with pytest.raises(DamagedFileError, match=r"ends at step 250, but the checkpoint's last "
                                               r"evaluation was logged at step 500"):
        logger.truncate(500, last_logged=500)
    assert path.read_text() == text[: text.index("500,")].replace("\r\n", "\n")  # untouched
    RunLogger(tmp_path).truncate(300, last_logged=250)  # a consistent one is fine
    assert [r["step"] for r in read_log(path)] == ["250"]


def test_a_log_is_checked_against_the_checkpoint_s_last_evaluation(tmp_path):
    """The checkpoint holds its last evaluation's row: the log's row at that step must be
    it; a checkpoint written before any evaluation has no row in the log."""
    from orca_torch.training.logs import check_log

    path = _log(tmp_path)
    row = {"step": 500, "episodes": 1, "reward_method": "orca", "norm_return": 0.123456789,
           "success_rate": 0.5}
    check_log(path, 600, row)  # (and the rows after a checkpoint are for truncate to drop)
    check_log(path, 250, {**row, "step": 250, "episodes": 0})
    check_log(tmp_path / "none.csv", 100, {})  # no evaluation, no log yet: fine
    with pytest.raises(DamagedFileError, match=r"is not this run's: its row at step 500 .*"
                                               r"success_rate '0.5' there, '0.25' in the "
                                               r"checkpoint"):
        check_log(path, 500, {**row, "success_rate": 0.25})
    with pytest.raises(DamagedFileError, match=rf"run log {_re(path)} holds rows up to step "
                                               r"250, but the checkpoint \(step 300\) was "
                                               r"written before any evaluation"):
        check_log(path, 300, {})
    with pytest.raises(DamagedFileError, match=r"ends at step 500, but the checkpoint's last "
                                               r"evaluation was logged at step 750"):
        check_log(path, 800, {**row, "step": 750})
    logger = RunLogger(tmp_path)
    with pytest.raises(DamagedFileError, match="written before any evaluation"):
        logger.truncate(300, last_row={})
    logger.truncate(300, last_row={**row, "step": 250, "episodes": 0})
    assert [r["step"] for r in read_log(path)] == ["250"]


@pytest.mark.parametrize("damage", ["header cut", "last row gone", "deleted"])
def test_resume_of_a_finished_run_with_a_damaged_log_exits_1_naming_it(finished_run, tmp_path,
                                                                       damage, capsys):
    """It exited 0 with an empty log (a truncated header) or a shorter one."""
    from orca_torch.cli import main

    run = _copy(finished_run, tmp_path)
    log = run / "log.csv"
    text = log.read_text()
    if damage == "header cut":
        log.write_text(text[:25])
        why = "is damaged: its last line is cut off"
    elif damage == "last row gone":
        log.write_text(text[: text.index("\n500,") + 1])
        why = "ends at step 250, but the checkpoint's last evaluation was logged at step 500"
    else:
        log.unlink()
        why = "is missing, but the checkpoint's last evaluation was logged at step 500"
    before = log.read_bytes() if log.exists() else None
    capsys.readouterr()
    assert main(["train", "--out", str(run), "--resume", "--no-progress"]) == 1
    err = capsys.readouterr().err
    assert f"the run log {log} {why}" in err.replace("\n", " "), err
    assert (log.read_bytes() if log.exists() else None) == before  # not rewritten


# ---------------------------------------------------------------------------- JSON files
_JSON_DAMAGE = {
    "truncated": lambda t: t[: len(t) // 2],
    "empty": lambda t: "",
    "garbage": lambda t: "\x00\x01 not json",
    "not an object": lambda t: "[1, 2]",
}


@pytest.mark.parametrize("damage", sorted(_JSON_DAMAGE))
def test_a_damaged_config_json_stops_a_resume_naming_it(finished_run, tmp_path, damage):
    from orca_torch.training import train

    run = _copy(finished_run, tmp_path)
    path = run / "config.json"
    path.write_text(_JSON_DAMAGE[damage](path.read_text()))
    with pytest.raises(DamagedFileError, match=rf"run config {_re(path)} .*Restore a good copy, or "
                                               r"start the run afresh there with --overwrite"):
        train(_cfg(run), resume=True)


@pytest.mark.parametrize("edit, why", [
    ({"steps": "500"}, r"its 'steps' is '500', not an integer"),
    ({"fast": 1}, r"its 'fast' is 1, not true/false"),
    ({"agent_options": [1]}, r"its 'agent_options' is \[1\], not an object"),
    ({"task": None}, r"its 'task' is None, not a string"),
    ({"no_such": 1}, r"fields this version does not know: \['no_such'\]"),
])
def test_a_config_json_with_wrong_fields_stops_a_resume_naming_it(finished_run, tmp_path, edit,
                                                                  why):
    """Valid JSON, but not a run's config (it resumed as the default task, or failed later)."""
    from orca_torch.training import train

    run = _copy(finished_run, tmp_path)
    path = run / "config.json"
    data = {**json.loads(path.read_text()), **edit}
    path.write_text(json.dumps(data))
    with pytest.raises(DamagedFileError, match=rf"run config {_re(path)} .*{why}.*Restore"):
        train(_cfg(run), resume=True)
    data = {k: v for k, v in data.items() if k not in ("task", "reward", *edit)}
    path.write_text(json.dumps(data))
    with pytest.raises(DamagedFileError, match=r"lacks the fields \['task', 'reward'[\],]"):
        train(_cfg(run), resume=True)


@pytest.mark.parametrize("damage", ["truncated", "not an object", "no score"])
def test_a_damaged_expert_json_stops_a_resume_naming_it(finished_run, tmp_path, damage):
    from orca_torch.training import train

    run = _copy(finished_run, tmp_path)
    path = run / "expert.json"
    text = path.read_text()
    path.write_text({"truncated": text[:-10], "not an object": "3.5",
                     "no score": json.dumps({k: v for k, v in json.loads(text).items()
                                             if k != "cum_success"})}[damage])
    with pytest.raises(DamagedFileError, match=rf"expert score {_re(path)} .*Delete it: the run "
                                               r"then measures the expert's score again"):
        train(_cfg(run), resume=True)


@pytest.mark.parametrize("damage", ["truncated", "not an object", "no norm_return"])
def test_a_damaged_sweep_result_json_is_reported_naming_it(finished_run, tmp_path, damage):
    from orca_torch.training.protocol import protocol_report, run_one, tree_report

    root = tmp_path / "sweep"
    run = root / "door-close-v3" / "orca" / "seed0"
    shutil.copytree(finished_run, run)
    cfg = _cfg(run)
    path = run / "result.json"
    text = path.read_text()
    path.write_text({"truncated": text[: len(text) // 2], "not an object": '"done"',
                     "no norm_return": json.dumps({k: v for k, v in json.loads(text).items()
                                                   if k != "norm_return"})}[damage])
    message = rf"run result {_re(path)} .*Delete it to rerun that run"
    out = run_one(cfg)  # the sweep's step: reported in the run's error.txt, not raised
    assert "DamagedFileError" in out["error"] and str(path) in out["error"], out
    assert str(path) in (run / "error.txt").read_text()
    for report in (lambda: protocol_report([cfg], str(root), plots=False),
                   lambda: tree_report(root, plots=False)):
        with pytest.raises(DamagedFileError, match=message):
            report()


# ---------------------------------------------------------------------------- checkpoint.pt
def test_garbage_inside_a_checkpoint_is_refused_not_loaded_as_wrong_numbers(tmp_path):
    path = tmp_path / "checkpoint.pt"
    atomic_save({"x": torch.arange(100_000.0)}, path)
    data = bytearray(path.read_bytes())
    data[len(data) // 2: len(data) // 2 + 16] = b"\xff" * 16  # same size, bytes of a tensor
    path.write_bytes(bytes(data))
    with pytest.raises(DamagedFileError, match=rf"checkpoint {_re(path)} is damaged: its entry "
                                               r"'\S+' does not match the CRC-32.*Delete it"):
        load_checkpoint_file(path)


def test_a_checkpoint_of_another_kind_is_refused_naming_it(finished_run, tmp_path):
    from orca_torch.training import train

    run = _copy(finished_run, tmp_path)
    atomic_save({"agent": {}, "state": {}}, run / "checkpoint.pt")  # a torch file, not ours
    with pytest.raises(DamagedFileError, match=rf"checkpoint {_re(run / 'checkpoint.pt')} is not "
                                               r"one: it holds a dict without \['optim'"):
        train(_cfg(run), resume=True)
    atomic_save([1, 2], run / "checkpoint.pt")
    with pytest.raises(DamagedFileError, match="holds a list, where a dict with "
                                               + _re(list(CHECKPOINT_KEYS))):
        train(_cfg(run), resume=True)


# ---------------------------------------------------------------------------- resume, file by file
# Each run file a resume reads (config.json, checkpoint.pt, log.csv, reward.pt; the buffer
# dumps below) missing, empty, another run's, or one step behind the others: the resume is
# refused naming the file and changing nothing, or it repairs the file; it never goes on
# from a state the run did not save.
def _files(run: Path) -> dict[str, bytes]:
    return {str(p.relative_to(run)): p.read_bytes() for p in sorted(run.rglob("*"))
            if p.is_file() and p.name != "run.lock"}


def _edit_json(path: Path, **changes) -> None:
    path.write_text(json.dumps({**json.loads(path.read_text()), **changes}))


def _edit_checkpoint(path: Path, **config_changes) -> None:
    ck = load_checkpoint_file(path)
    atomic_save({**ck, "config": {**ck["config"], **config_changes}}, path)


def _edit_log_row(path: Path, step: int, **changes) -> None:
    import csv

    with path.open(newline="") as f:
        rows = list(csv.DictReader(f))
    for row in rows:
        if row["step"] == str(step):
            row.update(changes)
    buf = io.StringIO()
    writer = csv.DictWriter(buf, fieldnames=list(rows[0]))
    writer.writeheader()
    writer.writerows(rows)
    path.write_text(buf.getvalue())


def _drop_log_rows_after(path: Path, step: int) -> None:
    lines = path.read_text().splitlines(keepends=True)
    path.write_text("".join(lines[:1] + [x for x in lines[1:]
                                          if int(x.split(",", 1)[0]) <= step]))


_REFUSED = {
    ("config.json", "missing"): (lambda r: (r / "config.json").unlink(), FileNotFoundError,
                                 "has a checkpoint.pt but no config.json"),
    ("config.json", "empty"): (lambda r: (r / "config.json").write_text(""), DamagedFileError,
                               r"run config {config} is empty"),
    ("config.json", "another run's"): (
        lambda r: _edit_json(r / "config.json", seed=1), DamagedFileError,
        r"checkpoint {checkpoint} was saved by another run than the one {config} "
        r"describes \(seed: 0 in the checkpoint, 1 in config.json\)"),
    ("checkpoint.pt", "missing"): (
        lambda r: (r / "checkpoint.pt").unlink(), FileNotFoundError,
        r"{run} has lost its checkpoint \(no checkpoint.pt, though it wrote result.json, "
        r"log.csv\).*restore checkpoint.pt"),
    ("checkpoint.pt", "empty"): (lambda r: (r / "checkpoint.pt").write_bytes(b""),
                                 DamagedFileError, r"checkpoint {checkpoint} is damaged"),
    ("checkpoint.pt", "another run's"): (
        lambda r: _edit_checkpoint(r / "checkpoint.pt", seed=1), DamagedFileError,
        r"checkpoint {checkpoint} was saved by another run .*\(seed: 1 in the checkpoint, "
        r"0 in config.json\)"),
    ("log.csv", "missing"): (lambda r: (r / "log.csv").unlink(), DamagedFileError,
                             r"run log {log} is missing, but the checkpoint's last "
                             r"evaluation was logged at step 500"),
    ("log.csv", "empty"): (lambda r: (r / "log.csv").write_text(""), DamagedFileError,
                           r"run log {log} is damaged: it is empty"),
    ("log.csv", "another run's"): (
        lambda r: _edit_log_row(r / "log.csv", 500, norm_return="0.987654"),
        DamagedFileError, r"run log {log} is not this run's: its row at step 500 is not "
                          r"the checkpoint's last evaluation \(norm_return '0.987654' there"),
    ("log.csv", "one step behind"): (
        lambda r: _drop_log_rows_after(r / "log.csv", 250), DamagedFileError,
        r"run log {log} ends at step 250, but the checkpoint's last evaluation was logged "
        r"at step 500"),
}


@pytest.mark.parametrize("file, how", sorted(_REFUSED))
def test_a_resume_refuses_a_run_file_that_disagrees_naming_it_and_changes_nothing(
        finished_run, tmp_path, file, how):
    from orca_torch.training import train

    run = _copy(finished_run, tmp_path)
    edit, error, message = _REFUSED[(file, how)]
    edit(run)
    before = _files(run)
    names = {"run": _re(run), **{n.split(".")[0]: _re(run / n)
                                 for n in ("config.json", "checkpoint.pt", "log.csv")}}
    with pytest.raises(error, match=message.format(**names)):
        train(_cfg(run), resume=True, explicit={"out"})  # train --resume --out RUN
    assert _files(run) == before


def test_a_checkpoint_one_step_behind_resumes_from_itself_and_its_log_rows(finished_run,
                                                                          tmp_path):
    """The checkpoint of step 250 beside a log and result of step 500 (an older copy): the
    run goes on from step 250, the rows logged after it are dropped (they replay) and the
    result of step 500 is not kept for a run at step 250."""
    from orca_torch.training.loop import setup

    run = _copy(finished_run, tmp_path)
    shutil.copy(finished_run.parent / "checkpoint-250.pt", run / "checkpoint.pt")
    saved = load_checkpoint_file(run / "checkpoint.pt")
    resumed = setup(_cfg(run), resume=True, explicit={"out"})
    resumed.logger.close()
    assert resumed.state.step == 250 and len(resumed.rb) == 250
    for key, value in resumed.agent.state_dict().items():
        assert torch.equal(value, saved["agent"][key]), key
    assert [r["step"] for r in read_log(run / "log.csv")] == ["250"]
    assert not (run / "result.json").exists()


def test_a_config_json_one_step_behind_finishes_the_run_where_its_checkpoint_is(
        finished_run, tmp_path):
    """An older config.json (steps 250) beside the checkpoint of step 500: steps is the one
    setting a resume may change, so the run is finished: nothing trains, nothing goes
    back."""
    from orca_torch.training import train

    run = _copy(finished_run, tmp_path)
    _edit_json(run / "config.json", steps=250)
    before = _files(run)
    result = train(_cfg(run), resume=True, explicit={"out"})
    assert result["step"] == 500
    after = _files(run)
    assert after["checkpoint.pt"] == before["checkpoint.pt"]
    assert after["log.csv"] == before["log.csv"]


def test_a_run_killed_after_an_evaluation_but_before_its_first_checkpoint_lost_nothing(
        tmp_path):
    """Evaluations come more often than checkpoints: a log alone does not mean that a
    checkpoint was written and lost; a log past the first checkpoint's step, a result or a
    buffer dump does."""
    from orca_torch.training.resume import no_checkpoint_message

    cfg = _cfg(tmp_path, checkpoint_every=1000)
    log = RunLogger(tmp_path)
    log.write({"step": 500, "episodes": 1, "reward_method": "orca"})
    text = no_checkpoint_message(tmp_path, cfg)
    assert "left no checkpoint yet" in text and "lost" not in text and "step 500" not in text
    log.write({"step": 1500, "episodes": 3, "reward_method": "orca"})
    text = no_checkpoint_message(tmp_path, cfg)
    assert "left no checkpoint yet" in text
    assert "log.csv reaches step 1500, past the first checkpoint's step" in text
    (tmp_path / "buffer-0000001000.ckpt").mkdir()
    text = no_checkpoint_message(tmp_path, cfg)
    assert "has lost its checkpoint (no checkpoint.pt, though it wrote buffer-0000001000.ckpt)" \
        in text
    (tmp_path / "result.json").write_text("{}")
    assert "though it wrote result.json, log.csv, buffer-" in no_checkpoint_message(tmp_path,
                                                                                    cfg)


def _reward_state(path: Path) -> dict:
    return torch.load(path, weights_only=True)["state_dict"]


@pytest.mark.parametrize("how", ["missing", "empty", "another run's", "one step behind"])
def test_a_resume_writes_reward_pt_again_and_rewards_with_the_checkpoint_s_state(
        finished_run, tmp_path, how):
    """reward.pt is for plots; a resume writes it again from config.json and the demos, as
    a new run does, and the run's reward state is the checkpoint's, whatever reward.pt
    held."""
    from orca_torch.training.build import REWARD_FILE_FORMAT
    from orca_torch.training.loop import setup

    run = _copy(finished_run, tmp_path)
    path = run / "reward.pt"
    own = _reward_state(path)
    if how == "missing":
        path.unlink()
    elif how == "empty":
        path.write_bytes(b"")
    elif how == "another run's":
        atomic_save({"format": REWARD_FILE_FORMAT, "method": "orca",
                     "state_dict": {k: v + 1 if v.is_floating_point() else v
                                    for k, v in own.items()}}, path)
    else:  # the reward state the checkpoint of step 250 holds
        older = load_checkpoint_file(finished_run.parent / "checkpoint-250.pt")["reward"]
        atomic_save({"format": REWARD_FILE_FORMAT, "method": "orca", "state_dict": older},
                    path)
    resumed = setup(_cfg(run), resume=True, explicit={"out"})
    resumed.logger.close()
    again = _reward_state(path)
    assert sorted(again) == sorted(own)
    for key, value in own.items():
        assert torch.equal(again[key], value), key
    # the entries a run changes from the checkpoint, the fixed ones (the encoded demos) as
    # built again, equal to the run's own
    ck = load_checkpoint_file(run / "checkpoint.pt")
    assert set(ck["reward"]) | set(ck["reward_fixed"]) == set(resumed.reward.state_dict())
    for key, value in resumed.reward.state_dict().items():
        want = ck["reward"][key] if key in ck["reward"] else own[key]
        assert torch.equal(value.cpu(), want), key


# a run whose buffer is a memmap dump (as DrQ-v2's), without a simulator: save_checkpoint
# and the resume's checks on a stand-in for the agent
class _NoAgent:
    def state_dict(self):
        return {}

    def optim_state_dict(self):
        return {}

    def load_state_dict(self, state):
        pass

    def load_optim_state_dict(self, state):
        pass


def _run_with(run_dir: Path, rb, step: int):
    from types import SimpleNamespace

    run_dir.mkdir(parents=True, exist_ok=True)
    return SimpleNamespace(cfg=_cfg(run_dir, agent="drqv2"), run_dir=run_dir, rb=rb,
                           agent=_NoAgent(), reward=None, gaifo=None, train_stats={},
                           state=RunState(step=step, t0=time.time(),
                                          capacity=rb.storage.max_size))


def _filled(folder: Path, n: int, seed: int, capacity: int = 50) -> TensorDictReplayBuffer:
    g = torch.Generator().manual_seed(seed)
    rb = _memmap_rb(folder) if capacity == 50 else TensorDictReplayBuffer(
        storage=LazyMemmapStorage(capacity, scratch_dir=str(folder)), batch_size=4)
    rb.extend(TensorDict({"pixels": torch.randint(0, 255, (n, 3, 4, 4), generator=g,
                                                  dtype=torch.uint8),
                          "next": {"reward": torch.rand(n, 1, generator=g)}}, [n]))
    return rb


def _resume_checks(run):
    from orca_torch.training.resume import check_resume_files, load_checkpoint

    ck = load_checkpoint_file(run.run_dir / "checkpoint.pt", keys=CHECKPOINT_KEYS)
    check_resume_files(run.run_dir, ck, run.cfg)
    fresh = _run_with(run.run_dir, _memmap_rb(run.run_dir / "again"), 0)
    load_checkpoint(fresh, ck)
    return fresh


@pytest.mark.parametrize("how", ["missing", "empty", "another run's", "one step behind"])
def test_a_resume_refuses_a_buffer_dump_that_is_not_its_checkpoint_s(tmp_path, how):
    from orca_torch.training.resume import save_checkpoint

    run_dir = tmp_path / "run"
    run = _run_with(run_dir, _filled(tmp_path / "scratch", 10, seed=0), 10)
    save_checkpoint(run)  # step 10: buffer-0000000010.ckpt
    older = tmp_path / "older.ckpt"
    shutil.copytree(run_dir / "buffer-0000000010.ckpt", older)
    run.rb.extend(_filled(tmp_path / "more", 10, seed=1)[:])
    run.state.step = 20
    save_checkpoint(run)  # step 20: buffer-0000000020.ckpt; the one of step 10 is removed
    assert not (run_dir / "buffer-0000000010.ckpt").exists()
    assert len(_resume_checks(run).rb) == 20  # as saved: it resumes
    folder = run_dir / "buffer-0000000020.ckpt"
    if how == "missing":
        shutil.rmtree(folder)
        why = "is missing"
    elif how == "empty":
        shutil.rmtree(folder)
        folder.mkdir()
        why = "has no manifest"
    else:
        shutil.rmtree(folder)
        if how == "another run's":  # as many transitions, other values
            dump_replay_buffer(_filled(tmp_path / "other", 20, seed=2), folder)
        else:
            shutil.copytree(older, folder)
        why = "is not the one it was saved with"
    with pytest.raises(DamagedFileError, match=rf"replay buffer {_re(folder)} that the "
                                               rf"checkpoint \S+ \(step 20\) names {why}"):
        _resume_checks(run)


def test_a_checkpoint_whose_buffer_does_not_hold_its_steps_is_refused(tmp_path):
    """A buffer holds every step until it is full; an empty one at step > 0, an older or
    a larger one is not the buffer that step saved (checkpoints of earlier versions name
    no manifest: the length is then the check)."""
    from torchrl.data import LazyTensorStorage

    from orca_torch.training.build import rng_state
    from orca_torch.training.resume import load_checkpoint

    def buffer(n, capacity=50):
        rb = TensorDictReplayBuffer(storage=LazyTensorStorage(capacity), batch_size=4)
        rb.extend(TensorDict({"x": torch.arange(float(max(n, 1)))[:, None]}, [max(n, 1)]))
        if not n:
            rb.empty()  # (a storage that held data once)
        return rb

    def resumed(rb, step, capacity=True):
        state = RunState(step=step, capacity=rb.storage.max_size).to_dict()
        if not capacity:  # a checkpoint of an earlier version
            del state["capacity"]
        ck = {"agent": {}, "optim": {}, "rb": rb.state_dict(), "rb_dir": None, "reward": None,
              "gaifo": None, "state": state, "rng": rng_state()}
        fresh = _run_with(tmp_path / "run", buffer(0, rb.storage.max_size), 0)
        load_checkpoint(fresh, ck)
        return fresh.rb

    assert len(resumed(buffer(20), 20)) == 20
    assert len(resumed(buffer(30, capacity=10), 30)) == 10  # full: the latest 10
    for n, step in ((0, 20), (10, 20), (30, 20)):
        with pytest.raises(ValueError, match=rf"holds {n} transitions, which does not "
                                             rf"match the checkpoint's step {step}"):
            resumed(buffer(n), step)
    # a checkpoint of an earlier version records no capacity: 10 of 20 may be a full buffer
    assert len(resumed(buffer(10), 20, capacity=False)) == 10
    for n, step in ((0, 20), (30, 20)):
        with pytest.raises(ValueError, match=rf"holds {n} transitions, which does not "
                                             rf"match the checkpoint's step {step}:"):
            resumed(buffer(n), step, capacity=False)


# ---------------------------------------------------------------------------- buffer dumps
def _memmap_rb(folder: Path) -> TensorDictReplayBuffer:
    return TensorDictReplayBuffer(storage=LazyMemmapStorage(50, scratch_dir=str(folder)),
                                  batch_size=4)


def _dump(tmp_path: Path) -> Path:
    rb = _memmap_rb(tmp_path / "scratch")
    rb.extend(TensorDict({"pixels": torch.randint(1, 255, (20, 3, 4, 4), dtype=torch.uint8),
                          "next": {"reward": torch.arange(1.0, 21.0)[:, None]}}, [20]))
    path = tmp_path / "buffer-0000000020.ckpt"
    dump_replay_buffer(rb, path)
    return path


_DUMP_DAMAGE = {
    "empty": (lambda b: b"", r"is 0 bytes, where 2400 were written"),
    "truncated": (lambda b: b[:1000], r"is 1000 bytes, where 2400 were written"),
    "garbage": (lambda b: os.urandom(len(b)), r"does not match the SHA-256"),
    "deleted": (None, r"is missing"),
}


@pytest.mark.parametrize("damage", sorted(_DUMP_DAMAGE))
def test_a_damaged_buffer_dump_is_refused_not_loaded_as_zeros(tmp_path, damage):
    path = _dump(tmp_path)
    assert (path / BUFFER_MANIFEST).exists()
    good = _memmap_rb(tmp_path / "good")
    load_replay_buffer(good, path)
    assert len(good) == 20 and bool((good[:]["pixels"] > 0).all())
    memmap = path / "storage" / "pixels.memmap"
    change, why = _DUMP_DAMAGE[damage]
    if change is None:
        memmap.unlink()
    else:
        memmap.write_bytes(change(memmap.read_bytes()))
    with pytest.raises(DamagedFileError, match=rf"replay buffer {_re(path)} is damaged: "
                                               rf"{_re(memmap)} {why}.*restore that folder"):
        load_replay_buffer(_memmap_rb(tmp_path / "again"), path)


def test_a_dump_without_its_manifest_still_gets_its_sizes_checked(tmp_path):
    """A dump of an earlier version (no manifest): each memmap against its meta.json."""
    path = _dump(tmp_path)
    (path / BUFFER_MANIFEST).unlink()
    load_replay_buffer(_memmap_rb(tmp_path / "ok"), path)
    memmap = path / "storage" / "next" / "reward.memmap"
    memmap.write_bytes(b"")
    with pytest.raises(DamagedFileError, match=rf"{_re(memmap)} is 0 bytes, where its shape "
                                               r"\[50, 1\] of torch.float32 takes 200"):
        load_replay_buffer(_memmap_rb(tmp_path / "again"), path)
    (path / BUFFER_MANIFEST).write_text("{not json")
    with pytest.raises(DamagedFileError, match=r"its manifest \S+ is unreadable"):
        load_replay_buffer(_memmap_rb(tmp_path / "third"), path)


# ---------------------------------------------------------------------------- atomic writes
def test_an_atomic_replace_leaves_a_reader_of_the_old_file_whole(tmp_path):
    """Deterministic: a reader that opened the old file still reads all of it after the
    replace, and the path is a new file (a new inode), not the old one rewritten."""
    text_path, torch_path = tmp_path / "log.csv", tmp_path / "checkpoint.pt"
    old_text = "step\n" + "".join(f"{i}\n" for i in range(10_000))
    atomic_write_text(text_path, old_text)
    atomic_save({"x": torch.arange(50_000.0)}, torch_path)
    with text_path.open() as text_reader, torch_path.open("rb") as torch_reader:
        inodes = text_path.stat().st_ino, torch_path.stat().st_ino
        text_reader.read(7)  # part-way through
        atomic_write_text(text_path, "step\n1\n")
        atomic_save({"x": torch.zeros(3)}, torch_path)
        assert (text_path.stat().st_ino, torch_path.stat().st_ino) != inodes
        assert text_path.stat().st_ino != inodes[0] and torch_path.stat().st_ino != inodes[1]
        text_reader.seek(0)
        assert text_reader.read() == old_text  # the old file, whole
        old = torch.load(io.BytesIO(torch_reader.read()), weights_only=True)
        torch.testing.assert_close(old["x"], torch.arange(50_000.0))
    assert text_path.read_text() == "step\n1\n"
    assert torch.equal(load_checkpoint_file(torch_path)["x"], torch.zeros(3))
    assert sorted(p.name for p in tmp_path.iterdir()) == ["checkpoint.pt", "log.csv"]
    # a buffer dump is a folder swapped in by renames: an open file of the old one stays whole
    path = _dump(tmp_path)
    memmap = path / "storage" / "pixels.memmap"
    with memmap.open("rb") as reader:
        before, inode = memmap.read_bytes(), memmap.stat().st_ino
        rb = _memmap_rb(tmp_path / "other")
        rb.extend(TensorDict({"pixels": torch.zeros(5, 3, 4, 4, dtype=torch.uint8),
                              "next": {"reward": torch.zeros(5, 1)}}, [5]))
        dump_replay_buffer(rb, path)
        assert memmap.stat().st_ino != inode
        assert reader.read() == before


# ---------------------------------------------------------------------------- one writer
def _runlock_module():
    """runlock.py loaded on its own (stdlib only), as a holder subprocess loads it."""
    import orca_torch.training.runlock as module

    return module


def _hold_lock(run_dir: Path) -> subprocess.Popen:
    """A process that takes ``run_dir``'s lock and sleeps (runlock.py loaded alone: fast)."""
    module = _runlock_module()
    script = textwrap.dedent(f"""
        import importlib.util, sys, time
        spec = importlib.util.spec_from_file_location("runlock", {module.__file__!r})
        runlock = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(runlock)
        lock = runlock.RunLock({str(run_dir)!r}).acquire()
        print("held", flush=True)
        time.sleep(600)
    """)
    proc = subprocess.Popen([sys.executable, "-c", script], stdout=subprocess.PIPE, text=True)
    assert proc.stdout.readline().strip() == "held"
    return proc


def test_the_lock_names_its_holder_and_dies_with_its_process(tmp_path):
    from orca_torch.training.runlock import LOCK_NAME, RunDirLocked, RunLock

    run_dir = tmp_path / "run"
    holder = _hold_lock(run_dir)
    try:
        t0 = time.monotonic()
        with pytest.raises(RunDirLocked, match=rf"{_re(run_dir)} is being written by another "
                                               rf"process: pid {holder.pid}, since .* holds its "
                                               rf"lock .*{LOCK_NAME}.*kill {holder.pid}"):
            RunLock(run_dir).acquire()
        assert time.monotonic() - t0 < 2  # at once, never waiting
    finally:
        os.kill(holder.pid, signal.SIGKILL)  # kill -9: no cleanup runs in the holder
        holder.wait()
    assert (run_dir / LOCK_NAME).exists()  # the stale file stays, but its lock died
    with RunLock(run_dir) as lock:
        assert lock.held
        assert json.loads((run_dir / LOCK_NAME).read_text())["pid"] == os.getpid()
        with pytest.raises(RunDirLocked, match=f"pid {os.getpid()}"):
            RunLock(run_dir).acquire()  # one writer even within a process
    assert not (run_dir / LOCK_NAME).exists()
    fresh = tmp_path / "made" / "run"
    with RunLock(fresh):
        assert fresh.is_dir()
    assert not (tmp_path / "made").exists()  # folders the lock made, left empty, go again
    with RunLock(fresh):
        (fresh / "config.json").write_text("{}")
    assert sorted(p.name for p in fresh.iterdir()) == ["config.json"]


def test_a_second_writer_of_a_training_run_fails_at_once_and_changes_nothing(tmp_path, capsys):
    """The second ``train`` (even with --overwrite) or sweep used to clear the first's files
    and train the same directory at the same time."""
    pytest.importorskip("metaworld")
    from orca_torch.cli import main
    from orca_torch.training import train
    from orca_torch.training.protocol import run_one
    from orca_torch.training.runlock import RunDirLocked

    run_dir = tmp_path / "run"
    first = subprocess.Popen([sys.executable, "-m", "orca_torch", "train", "--out", str(run_dir),
                              *TINY_FLAGS], cwd=ROOT, env=_env(), stdout=subprocess.PIPE,
                             stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 120
        while not (run_dir / "config.json").exists():
            assert first.poll() is None, first.communicate()
            assert time.monotonic() < deadline, "the first run never started"
            time.sleep(0.1)
        # the first run's files so far; an atomic write's temporary file (".reward.pt.X.tmp")
        # is renamed into place a moment later, not cleared, so it is not one of them
        files = sorted(p.name for p in run_dir.iterdir()
                       if not (p.name.startswith(".") and p.name.endswith(".tmp")))
        t0 = time.monotonic()
        with pytest.raises(RunDirLocked, match=rf"{_re(run_dir)} is being written by another "
                                               rf"process: pid {first.pid}"):
            train(_cfg(run_dir), overwrite=True)
        assert time.monotonic() - t0 < 5
        capsys.readouterr()
        assert main(["train", "--out", str(run_dir), *TINY_FLAGS, "--overwrite"]) == 1
        assert f"pid {first.pid}" in capsys.readouterr().err
        out = run_one(_cfg(run_dir))  # a sweep's run: skipped and said so, no error.txt
        assert out == {"skipped": out["skipped"]} and f"pid {first.pid}" in out["skipped"], out
        assert not (run_dir / "error.txt").exists()
        assert set(files) <= {p.name for p in run_dir.iterdir()}  # nothing cleared
        assert first.wait(timeout=300) == 0, first.communicate()
    finally:
        if first.poll() is None:
            first.kill()
            first.wait()
    assert [r["step"] for r in read_log(run_dir / "log.csv")] == ["250", "500"]
    assert json.loads((run_dir / "result.json").read_text())["step"] == 500
    assert not (run_dir / "run.lock").exists()


def test_a_sweep_says_it_skipped_a_run_another_process_holds(tmp_path, capsys):
    from orca_torch.training.protocol import run_protocol

    run_dir = tmp_path / "sweep" / "door-close-v3" / "orca" / "seed0"
    run_dir.mkdir(parents=True)
    (run_dir / "config.json").write_text(_cfg(run_dir).to_json())  # a run without checkpoint
    holder = _hold_lock(run_dir)
    try:
        run_protocol([_cfg(run_dir)], str(tmp_path / "sweep"), launcher="serial")
    finally:
        os.kill(holder.pid, signal.SIGKILL)
        holder.wait()
    out = capsys.readouterr().out
    assert (f"[protocol] door-close-v3 orca seed 0: skipped: {run_dir} is being written by "
            f"another process: pid {holder.pid}") in out, out
    assert sorted(p.name for p in run_dir.iterdir()) == ["config.json", "run.lock"]


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc")
def test_kill_9_of_a_local_sweep_ends_its_workers(tmp_path):
    """SIGKILL runs no handler in the sweep: its workers used to train on, orphaned, and a
    rerun then trained the same run directories beside them."""
    script = ("from orca_torch.training.launch import launch\n"
              "from tests._launch_jobs import sleep_forever\n"
              f"launch(sleep_forever, [{str(tmp_path)!r}] * 3, launcher='local', "
              "jobs_at_once=2)\n")
    parent = subprocess.Popen([sys.executable, "-c", script], cwd=ROOT, env=_env(),
                              stderr=subprocess.PIPE, text=True)
    workers: list[int] = []
    try:
        deadline = time.monotonic() + 120
        while len(list(tmp_path.iterdir())) < 2:
            assert parent.poll() is None, parent.stderr.read()
            assert time.monotonic() < deadline, "the workers never started"
            time.sleep(0.1)
        workers = [int(p.name) for p in tmp_path.iterdir()]
        assert all(_alive(w) for w in workers)
        parent.kill()
        parent.wait(timeout=60)
        deadline = time.monotonic() + 10
        while any(_alive(w) for w in workers) and time.monotonic() < deadline:
            time.sleep(0.05)
        assert not any(_alive(w) for w in workers), "workers outlived the killed sweep"
    finally:
        parent.kill()
        for w in workers:
            with contextlib.suppress(ProcessLookupError):
                if _alive(w):
                    os.kill(w, signal.SIGKILL)


def test_a_worker_whose_sweep_died_before_it_started_exits(tmp_path):
    """The worker's own check: orphaned before it could ask for its parent's death signal."""
    module = importlib.util.find_spec("orca_torch.training.launch").origin
    script = textwrap.dedent(f"""
        import importlib.util, os, sys
        spec = importlib.util.spec_from_file_location("launch", {module!r})
        launch = sys.modules["launch"] = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(launch)
        launch._die_with_parent(os.getppid() + 100000)  # not its parent: exits at once
        print("still alive")
    """)
    proc = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True,
                          timeout=60)
    assert (proc.returncode, proc.stdout, proc.stderr) == (1, "", ""), proc  # no traceback


# ---------------------------------------------------------------------------- no code runs
class _Payload:
    """Pickles to a call that creates ``marker``: what a hostile run file would hold."""

    def __init__(self, marker: Path):
        self.marker = marker

    def __reduce__(self):
        return (self.marker.touch, ())


def test_a_checkpoint_that_would_run_code_is_refused_without_running_it(finished_run,
                                                                          tmp_path):
    from orca_torch.fileio import UnsafeFileError
    from orca_torch.training import train

    run = _copy(finished_run, tmp_path)
    marker = tmp_path / "ran"
    ck = torch.load(run / "checkpoint.pt", weights_only=False)
    atomic_save({**ck, "state": {**ck["state"], "x": _Payload(marker)}}, run / "checkpoint.pt")
    with pytest.raises(UnsafeFileError, match=r"holds more than tensors and numbers: it names "
                                              r"\S+, which would run when the file is loaded"):
        train(_cfg(run, steps=750), resume=True)
    assert not marker.exists()
    # the checkpoint a run writes loads as data (its numpy RNG state included)
    assert sorted(load_checkpoint_file(finished_run / "checkpoint.pt")) == sorted(ck)


def test_plot_runs_no_code_from_a_run_folder(finished_run, tmp_path, capsys):
    pytest.importorskip("matplotlib")
    from orca_torch.cli import main

    run = _copy(finished_run, tmp_path)
    marker = tmp_path / "ran"
    # an earlier version's reward.pt (a pickled module): not unpickled, the plot rebuilds it
    torch.save({"module": _Payload(marker)}, run / "reward.pt")
    assert main(["plot", str(run), "--out", str(tmp_path / "plots")]) == 0
    assert not marker.exists() and list((tmp_path / "plots").glob("episode_*.png"))
    episode = sorted((run / "episodes").glob("eval_*.pt"))[-1]
    torch.save({"method": "orca", "observation": _Payload(marker)}, episode)
    assert main(["plot", str(run), "--out", str(tmp_path / "plots2")]) == 1
    assert "would run when the file is loaded" in capsys.readouterr().err
    assert not marker.exists()


def test_a_buffer_dump_with_a_pickled_call_is_refused_without_running_it(tmp_path):
    import pickle

    from orca_torch.fileio import UnsafeFileError

    path = _dump(tmp_path)
    marker = tmp_path / "ran"
    (path / "prefetch.pkl").write_bytes(pickle.dumps(_Payload(marker)))
    (path / BUFFER_MANIFEST).unlink()  # (else its digests refuse the file first)
    with pytest.raises(UnsafeFileError, match=r"prefetch.pkl, a pickle that names"):
        load_replay_buffer(_memmap_rb(tmp_path / "s2"), path)
    assert not marker.exists()


def test_a_run_s_reward_file_is_its_state_dict_and_rebuilds_the_same_rewards(finished_run):
    from orca_torch.training.build import REWARD_FILE_FORMAT, rebuild_reward

    payload = torch.load(finished_run / "reward.pt", weights_only=True)
    assert payload["format"] == REWARD_FILE_FORMAT and payload["method"] == "orca"
    module = rebuild_reward(finished_run)
    torch.testing.assert_close(module.state_dict()["demo_features"],
                               payload["state_dict"]["demo_features"], rtol=0, atol=0)
    for key in ("log_scale", "scale_fixed", "demo_cost_scale"):
        assert torch.equal(module.state_dict()[key], payload["state_dict"][key]), key


# ---------------------------------------------------------------------------- --overwrite
def test_overwrite_deletes_the_old_run_only_once_every_input_was_read(finished_run, tmp_path,
                                                                        capsys):
    from orca_torch.cli import main

    run = _copy(finished_run, tmp_path)
    before = sorted(p.relative_to(run) for p in run.rglob("*"))
    code = main(["train", *TINY_FLAGS, "--out", str(run), "--overwrite",
                 "--demo", str(tmp_path / "typo.pt")])
    assert code == 1 and "no demo at" in capsys.readouterr().err
    assert sorted(p.relative_to(run) for p in run.rglob("*")) == before


def test_a_killed_writer_s_temporaries_are_removed_when_the_run_starts_again(finished_run,
                                                                            tmp_path):
    from orca_torch.training import train

    run = _copy(finished_run, tmp_path)
    stale = run / ".checkpoint.pt.abc123.tmp"
    stale.write_bytes(b"half a checkpoint")
    fresh = run / ".log.csv.def456.tmp"  # a writer at work now: kept
    fresh.write_bytes(b"")
    old = time.time() - 3600
    os.utime(stale, (old, old))
    train(_cfg(run, steps=750), resume=True)
    assert not stale.exists() and fresh.exists()


# the keys of a checkpoint's "state", in the order it writes them (checkpoint.pt's format)
_STATE_KEYS = ["step", "episodes", "segment", "segment_start", "segment_batches",
               "updates_owed", "updates", "next_eval", "wall", "last", "recent_reward",
               "recent_success", "q_abs_max", "capacity"]


def test_a_run_state_is_saved_as_a_plain_dict_and_read_back():
    state = RunState(step=250, episodes=2, segment=1, updates=250, next_eval=500, wall=6.5,
                     last={"step": 250}, recent_reward=[1.0, 2.0], recent_success=[0.0],
                     q_abs_max=0.5, capacity=625, t0=123.0)
    saved = state.to_dict()
    assert list(saved) == _STATE_KEYS and "t0" not in saved  # this process's clock
    again = RunState.from_dict(saved)
    assert again == RunState(**{**saved, "t0": 0.0}) and again.t0 == 0.0


def test_a_run_state_of_an_earlier_version_gets_the_defaults_of_its_later_fields():
    """The first version's checkpoints saved neither the updates, the largest |Q|, the
    segment's start and batches nor the buffer's capacity."""
    first = {"step": 250, "episodes": 2, "segment": 1, "updates_owed": 0.5,
             "next_eval": 500, "wall": 6.5, "last": {}, "recent_reward": [1.0],
             "recent_success": [0.0]}
    state = RunState.from_dict(first)
    assert (state.updates, state.q_abs_max, state.segment_start, state.segment_batches,
            state.capacity) == (0, 0.0, 0, 0, None)
    assert RunState.from_dict({k: v for k, v in first.items() if k != "last"}).last == {}


@pytest.mark.parametrize("change, why", [
    (lambda s: s.update(later_field=1), r"unknown keys \['later_field'\]"),
    (lambda s: s.update(t0=1.0), r"unknown keys \['t0'\]"),
    (lambda s: s.pop("next_eval"), r"lacks \['next_eval'\]"),
])
def test_a_run_state_with_keys_of_another_kind_is_refused(change, why):
    saved = RunState(step=10).to_dict()
    change(saved)
    with pytest.raises(ValueError, match=why):
        RunState.from_dict(saved)


def test_a_resume_refuses_a_checkpoint_whose_state_holds_unknown_keys(tmp_path):
    from orca_torch.training.resume import save_checkpoint

    run_dir = tmp_path / "run"
    run = _run_with(run_dir, _filled(tmp_path / "scratch", 10, seed=0), 10)
    save_checkpoint(run)
    ck = load_checkpoint_file(run_dir / "checkpoint.pt")
    atomic_save({**ck, "state": {**ck["state"], "later_field": 1}}, run_dir / "checkpoint.pt")
    with pytest.raises(DamagedFileError, match=r"the checkpoint \S+ holds no run state this "
                                               r"version reads \(a run state holds unknown "
                                               r"keys \['later_field'\]"):
        _resume_checks(run)
