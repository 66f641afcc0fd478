"""Errors at the right time, naming the right thing: whatever a run's inputs get wrong is
found before the run writes anything, and says which flag, file or parameter it is."""

from __future__ import annotations

import pytest
import torch

from orca_torch.training import train
from tests._tiny import tiny_config

_cfg = tiny_config


def _main(capsys, *args) -> tuple[int, str]:
    from orca_torch.cli import main

    try:
        code = main(list(args))
    except SystemExit as exit_:
        code = exit_.code
    return code, capsys.readouterr().err


@pytest.mark.parametrize("args,message", [
    (["--seed", "4294967296"], "--seed must be an integer >= 0 and below 2**32, got 4294967296"),
    (["--demo-seed", "-1"], "--demo-seed must be an integer >= 0 and below 2**32, got -1"),
    (["--num-envs", "100000"], "--num-envs 100000 would start 100000 env processes; at most 64"),
])
def test_out_of_range_flags_are_usage_errors_before_any_file(tmp_path, capsys, args, message):
    out = tmp_path / "run"
    code, err = _main(capsys, "train", "--out", str(out), "--fast", "--steps", "3000", *args)
    assert code == 2 and message in err, err
    assert not out.exists()


def test_env_seeds_beyond_gymnasiums_range_are_reduced_not_refused():
    """A run derives env seeds (seed * 100_003 + segment, * 7919 + i with parallel envs)
    that pass 2**32 for ordinary seeds; they map into Gymnasium's range, unchanged below."""
    from orca_torch.tasks import make_env
    from orca_torch.tasks._gym import gym_seed

    assert gym_seed(12345) == 12345 and gym_seed(2**32 - 1) == 2**32 - 1
    assert gym_seed(2**32 + 7) == 7 and gym_seed(None) is None
    with pytest.raises(ValueError, match="integer >= 0"):
        gym_seed(-1)
    env = make_env("door-close-v3", seed=6 * 100_003 * 7919 + 1)  # --seed 6 --num-envs 2
    assert env.reset()["observation"].shape[-1] == 40


def test_a_nan_in_a_demo_file_is_named_with_its_frame_before_anything_is_written(tmp_path):
    from orca_torch.tasks import make_demo, save_demo

    states = torch.rand(30, 39)
    states[5, 7] = float("nan")
    path = save_demo(make_demo(states, success=torch.zeros(30, dtype=torch.bool)),
                     tmp_path / "bad.pt", video=False)
    out = tmp_path / "run"
    with pytest.raises(ValueError,
                       match=r"bad\.pt hold nan at index \(5, 7\) \(frame 5, entry 7\)"):
        train(_cfg(out, demos=[str(path)], misaligned=None))
    assert not (out / "config.json").exists()  # the corrected retry needs no --overwrite


def test_a_tiny_reg_names_reg_and_does_not_advise_the_dtype_it_has():
    from orca_torch.functional import ot_rewards
    from orca_torch.functional._checks import raise_if_nonfinite

    # a cost whose Sinkhorn at reg=1e-300 is not finite (most are: the plan is then exact)
    cost = torch.rand(2, 5, 4, dtype=torch.float64, generator=torch.Generator().manual_seed(2))
    with pytest.raises(ValueError, match=r"once divided by reg=1e-300\. Use a larger reg\.$"):
        ot_rewards(cost, reg=1e-300)
    with pytest.raises(ValueError, match=r"divided by reg=1e-44\. Use a larger reg or float64"):
        ot_rewards(cost.float(), reg=1e-44)
    # a method without a temperature is not told to change one
    with pytest.raises(ValueError, match=r"overflow torch.float32\. Use smaller costs .* or "
                                         r"float64\.$"):
        raise_if_nonfinite(torch.tensor([float("inf")]), cost.float(), temperature=None)


def test_a_full_disk_while_checkpointing_says_so_and_keeps_the_old_file(tmp_path, monkeypatch):
    """torch.save's zip writer fails with 'enforce fail at inline_container.cc' when the disk
    is full; the error names the file, the free space and what to do, and the file there
    before is untouched (as for an OSError of a full disk from a text write)."""
    import errno
    import os

    from orca_torch.fileio import atomic_write
    from orca_torch.training import checkpoint

    target = tmp_path / "checkpoint.pt"
    checkpoint.atomic_save({"step": 1}, target)
    before = target.read_bytes()

    def full(obj, f):
        raise RuntimeError("[enforce fail at inline_container.cc:778] . PytorchStreamWriter "
                           "failed writing file data/0: file write failed")

    monkeypatch.setattr(checkpoint.torch, "save", full)
    with pytest.raises(OSError, match=r"could not write .*checkpoint\.pt \(\d+ MiB free .*"
                                      r"then resume with --resume") as err:
        checkpoint.atomic_save({"step": 2}, target)
    assert err.value.errno == errno.ENOSPC and target.read_bytes() == before
    monkeypatch.undo()

    def no_space(fd):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(checkpoint.os, "fsync", no_space)
    with pytest.raises(OSError, match=r"could not write .*log\.csv"):
        checkpoint.atomic_write_text(tmp_path / "log.csv", "step\n1\n")
    assert [p.name for p in tmp_path.iterdir()] == ["checkpoint.pt"]  # no temporary left
    monkeypatch.setattr(checkpoint.os, "fsync", os.fsync)
    with pytest.raises(ValueError, match="unrelated"):  # other errors pass through as they are
        atomic_write(tmp_path / "x", lambda f: (_ for _ in ()).throw(
            ValueError("unrelated")), "w")
