"""Nothing lost: run files are written atomically, and damaged files get an error that names
them and says what to do."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
import time

import pytest
import torch
from tensordict import TensorDict
from torchrl.data import LazyMemmapStorage, LazyTensorStorage, TensorDictReplayBuffer

from orca_torch.tasks import load_demo, make_demo, save_demo
from orca_torch.training.checkpoint import (
    atomic_save,
    atomic_write_text,
    dump_replay_buffer,
    load_checkpoint_file,
    load_replay_buffer,
)
from orca_torch.training.logs import RunLogger, read_log


class _Unpicklable:
    def __reduce__(self):
        raise RuntimeError("cannot pickle this")


def test_a_failed_save_leaves_the_previous_file_and_no_temporary(tmp_path):
    path = tmp_path / "checkpoint.pt"
    atomic_save({"step": 1}, path)
    with pytest.raises(RuntimeError, match="cannot pickle"):
        atomic_save({"step": 2, "bad": _Unpicklable()}, path)
    assert load_checkpoint_file(path)["step"] == 1
    assert sorted(p.name for p in tmp_path.iterdir()) == ["checkpoint.pt"]
    mask = os.umask(0)
    os.umask(mask)
    assert path.stat().st_mode & 0o777 == 0o666 & ~mask  # the usual mode, not mkstemp's 0600


def test_a_kill_during_saving_never_leaves_a_damaged_checkpoint(tmp_path):
    """SIGKILL a process that keeps rewriting a 16 MB checkpoint: what is on disk loads."""
    path = tmp_path / "checkpoint.pt"
    import orca_torch.training.checkpoint as module

    # load the one file (torch only), not the training package with TorchRL: a fast start
    script = textwrap.dedent(f"""
        import importlib.util, torch
        spec = importlib.util.spec_from_file_location("ck", {module.__file__!r})
        ck = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(ck)
        atomic_save = ck.atomic_save
        x = torch.zeros(4 * 1024 * 1024)
        i = 0
        while True:
            i += 1
            x[0] = i
            atomic_save({{"step": i, "x": x}}, {str(path)!r})
    """)
    proc = subprocess.Popen([sys.executable, "-c", script])
    try:
        deadline = time.time() + 60
        while not path.exists() and time.time() < deadline:
            time.sleep(0.05)
        time.sleep(0.4)  # in the middle of some later write
    finally:
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait()
    ck = load_checkpoint_file(path)
    assert ck["step"] >= 1 and float(ck["x"][0]) == ck["step"]


@pytest.mark.parametrize("content", [b"", b"garbage, not a torch file", "truncated"])
def test_damaged_checkpoints_and_demos_name_the_file(tmp_path, content):
    good = tmp_path / "good.pt"
    atomic_save({"step": 3, "x": torch.arange(1000.0)}, good)
    demo_path = tmp_path / "demo.pt"
    save_demo(make_demo(torch.rand(6, 39), success=torch.zeros(6, dtype=torch.bool)), demo_path)
    for path, load, what in ((good, load_checkpoint_file, "checkpoint"),
                             (demo_path, load_demo, "demo file")):
        data = path.read_bytes()
        bad = tmp_path / f"bad_{path.name}"
        bad.write_bytes(data[: len(data) // 2] if content == "truncated" else content)
        with pytest.raises(ValueError, match=rf"{what} .*{bad.name}.* damaged"):
            load(bad)
    with pytest.raises(FileNotFoundError, match="no checkpoint at"):
        load_checkpoint_file(tmp_path / "missing.pt")


def test_log_csv_is_rewritten_atomically_and_truncated_on_resume(tmp_path):
    log = RunLogger(tmp_path)
    for step in (100, 200, 300):
        log.write({"step": step, "norm_return": step / 1000, "not_a_column": 1})
    assert [r["step"] for r in read_log(tmp_path / "log.csv")] == ["100", "200", "300"]
    again = RunLogger(tmp_path)  # a resumed run reads what was there
    again.truncate(200)
    again.write({"step": 300, "norm_return": 0.5})
    rows = read_log(tmp_path / "log.csv")
    assert [(r["step"], r["norm_return"]) for r in rows] == [("100", "0.1"), ("200", "0.2"),
                                                             ("300", "0.5")]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["log.csv"]
    atomic_write_text(tmp_path / "log.csv", "not,a\nlog")
    with pytest.raises((ValueError, KeyError)):
        RunLogger(tmp_path).truncate(10)


@pytest.mark.parametrize("storage", ["memmap", "tensor"])
def test_replay_buffer_dumps_round_trip_and_survive_a_swap(tmp_path, storage):
    def make(d):
        if storage == "memmap":
            return TensorDictReplayBuffer(
                storage=LazyMemmapStorage(50, scratch_dir=str(tmp_path / d)), batch_size=4)
        return TensorDictReplayBuffer(storage=LazyTensorStorage(50), batch_size=4)

    rb = make("a")
    rb.extend(TensorDict({"x": torch.arange(20.0)[:, None]}, [20]))
    dump_replay_buffer(rb, tmp_path / "buffer.ckpt")
    rb.extend(TensorDict({"x": torch.arange(5.0)[:, None]}, [5]))
    dump_replay_buffer(rb, tmp_path / "buffer.ckpt")  # replaces the first copy
    assert not (tmp_path / "buffer.ckpt.old").exists()
    back = make("b")
    load_replay_buffer(back, tmp_path / "buffer.ckpt")
    assert len(back) == 25
    torch.testing.assert_close(back[:]["x"], rb[:]["x"])
    # a kill between the two renames leaves only the previous copy: it is used
    os.replace(tmp_path / "buffer.ckpt", tmp_path / "buffer.ckpt.old")
    other = make("c")
    load_replay_buffer(other, tmp_path / "buffer.ckpt")
    assert len(other) == 25


def test_tensorboard_rows_after_the_checkpoint_are_purged_on_resume(tmp_path):
    pytest.importorskip("tensorboard")
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    log = RunLogger(tmp_path, "tensorboard", name="run")
    for step in (100, 200, 300):
        log.write({"step": step, "norm_return": step / 1000})
    log.close()
    resumed = RunLogger(tmp_path, "tensorboard", name="run")  # resumed from step 200
    resumed.truncate(200)
    resumed.write({"step": 300, "norm_return": 0.9})
    resumed.close()
    acc = EventAccumulator(str(tmp_path / "tensorboard" / "run"))
    acc.Reload()
    assert [(e.step, round(e.value, 3)) for e in acc.Scalars("norm_return")] == [
        (100, 0.1), (200, 0.2), (300, 0.9)]
