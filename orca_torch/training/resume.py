"""Resuming a run: what its directory may hold, and its
checkpoints (everything a resume restores: agent, optimisers, buffer, reward scales, RNGs).
"""

from __future__ import annotations

import dataclasses
import json
import shutil
import time
from pathlib import Path
from typing import TYPE_CHECKING

import torch
from torchrl.data import LazyMemmapStorage

from orca_torch.training.build import (
    fixed_reward_entries,
    reward_file_entries,
    rng_state,
    set_rng_state,
)
from orca_torch.training.checkpoint import (
    BUFFER_MANIFEST,
    DamagedFileError,
    atomic_save,
    dump_replay_buffer,
    load_checkpoint_file,
    load_replay_buffer,
)
from orca_torch.training.config import (
    RENAMED_FIELDS,
    RESUMABLE_CHANGES,
    TrainConfig,
    config_differences,
)
from orca_torch.training.state import RunState

if TYPE_CHECKING:
    from orca_torch.training.loop import Run

__all__ = ["EncoderChangedError", "check_resume_files", "load_checkpoint",
           "restore_reward_state", "save_checkpoint"]


# what a run directory holds (removed by overwrite=True)
_RUN_FILES = ("config.json", "checkpoint.pt", "log.csv", "result.json", "error.txt",
              "expert.json", "demos.pt", "reward.pt")


def no_checkpoint_message(run_dir: Path, cfg: TrainConfig) -> str:
    """What ``--resume`` says of a run directory without a checkpoint, and what to do."""
    # a result (written after the last checkpoint) or a buffer dump (written with one) says
    # that a checkpoint was written and lost; a log alone does not (evaluations come more
    # often than checkpoints: a run killed before its first checkpoint has one)
    left = sorted(p.name for p in run_dir.glob("buffer-*.ckpt"))
    if (run_dir / "result.json").exists():
        left = ["result.json"] + (["log.csv"] if (run_dir / "log.csv").exists() else []) + left
    if left:
        return (
            f"--resume: the run in {run_dir} has lost its checkpoint (no checkpoint.pt, "
            f"though it wrote {', '.join(left[:3])}), so it cannot go on from where it "
            f"stopped: restore checkpoint.pt from a copy of the run, or start it again with "
            f"--overwrite (drop --resume)."
        )
    when = f"every {cfg.checkpoint_every} steps"
    if timed_checkpoints(cfg):
        when += f" or {cfg.checkpoint_minutes:g} minutes"
    logged = _last_logged_step(run_dir / "log.csv")
    past = ""
    if logged is not None and logged > cfg.checkpoint_every:
        past = (f" Its log.csv reaches step {logged}, past the first checkpoint's step: if "
                f"checkpoint.pt was deleted, restore it from a copy of the run.")
    return (
        f"--resume: the run in {run_dir} left no checkpoint yet (no checkpoint.pt; the first "
        f"is written when setup ends, then {when}), so there is nothing to resume: start it "
        f"again with --overwrite (drop --resume), or point --out at the run you meant.{past}"
    )


def _last_logged_step(path: Path) -> int | None:
    """The step of the last row of the log ``path``; None without a readable one."""
    from orca_torch.training.logs import read_log

    try:
        rows = read_log(path)
    except (OSError, ValueError):  # (DamagedFileError is a ValueError)
        return None
    return int(float(rows[-1]["step"])) if rows else None


def used_directory_message(run_dir: Path) -> str:
    """Why a new run is refused in ``run_dir`` (it holds one), and the way out that fits."""
    if (run_dir / "result.json").exists():
        try:
            step = json.loads((run_dir / "result.json").read_text()).get("step")
        except (json.JSONDecodeError, OSError, AttributeError):
            step = None
        done = f"finished at step {step}" if step is not None else "finished"
        return (
            f"{run_dir} holds another run ({done}, result.json): train it longer with "
            f"--resume and a larger --steps, start afresh there with --overwrite, or choose a "
            f"new --out."
        )
    if (run_dir / "checkpoint.pt").exists():
        return (
            f"{run_dir} holds another run (config.json, checkpoint.pt): resume it with "
            f"--resume, start afresh there with --overwrite, or choose a new --out."
        )
    return (
        f"{run_dir} holds another run that left no checkpoint (config.json, no "
        f"checkpoint.pt: nothing to --resume): start it again with --overwrite, or choose a "
        f"new --out."
    )


def clear_run_dir(run_dir: Path) -> None:
    for name in _RUN_FILES:
        (run_dir / name).unlink(missing_ok=True)
    for sub in ("episodes", "buffer", "tensorboard", "wandb", "mlflow"):
        shutil.rmtree(run_dir / sub, ignore_errors=True)
    for old in run_dir.glob("buffer-*.ckpt*"):
        shutil.rmtree(old, ignore_errors=True)


def save_checkpoint(run: Run) -> None:
    """Writes ``checkpoint.pt`` atomically. An on-disk buffer is dumped first into a folder
    named after the step (``buffer-<step>.ckpt``) that the checkpoint names, so a kill
    between the two leaves the previous checkpoint with its own buffer; older folders are
    removed once the checkpoint is in place. An empty on-disk buffer (the checkpoint a run
    writes before its first step) is not dumped (torchrl cannot dump one): the checkpoint
    holds its (empty) state like a buffer in memory, and names no folder."""
    state = run.state
    state.wall = time.time() - state.t0
    uses_disk = isinstance(run.rb.storage, LazyMemmapStorage) and len(run.rb) > 0
    rb_dir = f"buffer-{state.step:010d}.ckpt" if uses_disk else None
    manifest = None
    if uses_disk:
        dump_replay_buffer(run.rb, run.run_dir / rb_dir)
        manifest = _file_digest(run.run_dir / rb_dir / BUFFER_MANIFEST)
    fixed = set() if run.reward is None else fixed_reward_entries(run.reward)
    payload = {
        "agent": run.agent.state_dict(), "optim": run.agent.optim_state_dict(),
        "rb": None if uses_disk else run.rb.state_dict(), "rb_dir": rb_dir,
        "rb_manifest": manifest, "config": json.loads(run.cfg.to_json()),  # as config.json
        # the entries a run changes; the fixed ones (encoded demos, a frozen encoder) are
        # in reward.pt, written once at the start
        "reward": None if run.reward is None else {
            k: v for k, v in run.reward.state_dict().items() if k not in fixed},
        "reward_fixed": sorted(fixed),
        # an encoder from a file, by reference: a resume refuses one that changed since
        "reward_encoder": None if run.reward is None else reward_file_entries(run.reward)[1],
        "gaifo": None if run.gaifo is None else run.gaifo.state_dict(),
        "state": state.to_dict(),
        "train_stats": dict(run.train_stats), "rng": rng_state(),
    }
    atomic_save(payload, run.run_dir / "checkpoint.pt")
    for old in run.run_dir.glob("buffer-*.ckpt"):
        if old.name != rb_dir:
            shutil.rmtree(old, ignore_errors=True)


class EncoderChangedError(ValueError):
    """A resume whose frame encoder is not the file the run started with."""


def restore_reward_state(reward, ck: dict) -> None:
    """Gives ``reward`` its entries from a loaded checkpoint ``ck``: all of them (a
    checkpoint of an earlier version), or those a run changes (``ck["reward_fixed"]`` names
    the others, which stay as the module was built: the encoded demos and a frozen encoder;
    ``reward.pt`` holds them too, for plots).

    Raises:
        RuntimeError: the checkpoint's entries are not this reward's.
        EncoderChangedError: the module's encoder is not the file (by SHA-256) the run
            started with.
    """
    state, fixed = ck["reward"], ck.get("reward_fixed")
    saved = ck.get("reward_encoder")
    if saved is not None:
        now = reward_file_entries(reward)[1]
        if now is None or now.get("sha256") != saved.get("sha256"):
            raise EncoderChangedError(
                f"the run started with the encoder {saved.get('spec')!r} of SHA-256 "
                f"{saved.get('sha256')}, but the one loaded now is "
                + ("not from a file" if now is None else
                   f"{now.get('path')} of SHA-256 {now.get('sha256')}")
                + ": the encoder file changed, so its rewards would not be the run's. "
                "Restore the file the run started with, or start the run afresh with "
                "--overwrite.")
    if fixed is None:
        reward.load_state_dict(state)
        return
    want = set(reward.state_dict())
    if set(state) | set(fixed) != want or set(state) & set(fixed):
        raise RuntimeError(
            f"its reward entries ({len(state)} saved, {len(fixed)} fixed) are not this "
            f"reward's {len(want)}")
    reward.load_state_dict(state, strict=False)


def load_checkpoint(run: Run, ck: dict | None = None) -> None:
    """Restores what :func:`save_checkpoint` wrote (``ck``: the loaded checkpoint).

    The file is read onto the CPU (``map_location="cpu"``: a checkpoint written on a GPU
    loads on a machine without one) and each part is copied onto the run's device by its
    ``load_state_dict`` (the agent's and reward's tensors in place, the optimisers' state
    to their parameters' device, the replay buffer's onto its storage's device)."""
    path = run.run_dir / "checkpoint.pt"
    ck = load_checkpoint_file(path) if ck is None else ck
    try:
        run.agent.load_state_dict(ck["agent"])
        run.agent.load_optim_state_dict(ck["optim"])
        if ck["rb"] is None:
            load_replay_buffer(run.rb, run.run_dir / ck["rb_dir"])
        else:  # onto the storage's device (the file is read onto the CPU)
            device = getattr(run.rb.storage, "device", None)
            rb_state = ck["rb"]
            if device is not None and torch.device(device).type != "cpu":
                rb_state = {**rb_state, "_storage": _tensors_to(rb_state["_storage"], device)}
            run.rb.load_state_dict(rb_state)
        if run.reward is not None:
            restore_reward_state(run.reward, ck)
        if run.gaifo is not None:
            run.gaifo.load_state_dict(ck["gaifo"])
        run.state = _saved_state(ck["state"], path)
        run.train_stats = dict(ck.get("train_stats", {}))
        set_rng_state(ck["rng"])
    except (KeyError, RuntimeError, TypeError) as err:
        raise ValueError(
            f"the checkpoint {path} does not fit this run ({type(err).__name__}: {err}); was "
            f"it written by another version or configuration? Delete it to start afresh."
        ) from None
    # every env step is stored until the buffer is full: a buffer of another length is not
    # the one this checkpoint's step saved (an empty one, another run's, an older one).
    # Checkpoints of earlier versions record no capacity: then only an empty buffer at
    # step > 0 and one longer than the step are known to be wrong.
    step, capacity = run.state.step, run.state.capacity
    want = min(step, capacity if capacity is not None else step)
    if len(run.rb) != want and not (capacity is None and 0 < len(run.rb) < step):
        raise ValueError(
            f"the replay buffer restored for {path} holds {len(run.rb)} transitions, which "
            f"does not match the checkpoint's step {step}"
            + (f" (a buffer of {capacity} holds {want} then)" if capacity is not None else "")
            + ": delete the run directory's checkpoint to start afresh."
        )


def _saved_state(data, path: Path) -> RunState:
    """The run state a checkpoint ``path`` saved; a ``DamagedFileError`` naming the file
    when it is not one (unknown keys: another version's or another kind of file)."""
    try:
        return RunState.from_dict(data)
    except ValueError as err:
        raise DamagedFileError(
            f"the checkpoint {path} holds no run state this version reads ({err}): was it "
            f"written by another version? Delete it to start the run afresh, or restore a "
            f"good copy.") from None


def _file_digest(path: Path) -> str:
    import hashlib

    with path.open("rb") as f:
        return hashlib.file_digest(f, "sha256").hexdigest()


def check_resume_files(run_dir: Path, ck: dict, cfg: TrainConfig) -> None:
    """What a resume checks of the run's files against its checkpoint ``ck`` before it
    builds or writes anything: each disagreement is a :class:`DamagedFileError` naming the
    file, so that a run never goes on from a state it did not save.

    * ``config.json`` (``cfg``, as resolved) is the run the checkpoint was saved by: every
      field but those a resume may change (:data:`RESUMABLE_CHANGES`) and ``out`` as the
      checkpoint records it (checkpoints of earlier versions record none);
    * the replay-buffer dump it names is there and is the one it was saved with (its
      manifest's SHA-256);
    * ``log.csv`` holds the checkpoint's last evaluation as its last row up to the
      checkpoint's step (rows after it are dropped later: they replay), and none when the
      checkpoint came before any evaluation.

    ``reward.pt`` and ``demos.pt`` are not checked: a resume writes them again from
    ``config.json`` and the demos, as a new run does (an encoder file that changed since
    the start is refused when the checkpoint's reward state is restored).
    """
    from orca_torch.training.logs import check_log

    ckpt = run_dir / "checkpoint.pt"
    state = ck["state"] if isinstance(ck.get("state"), dict) else {}
    step = state.get("step")
    if not isinstance(step, int) or isinstance(step, bool) or step < 0:
        raise DamagedFileError(f"the checkpoint {ckpt} holds no step (damaged, or of another "
                               f"kind). Delete it to start the run afresh, or restore a good "
                               f"copy.")
    last = _saved_state(state, ckpt).last
    saved = ck.get("config")
    if isinstance(saved, dict):
        saved = {RENAMED_FIELDS.get(k, k): v for k, v in saved.items()}  # as config.json's
        names = {f.name for f in dataclasses.fields(TrainConfig)} - RESUMABLE_CHANGES - {"out"}
        diff = config_differences(saved, json.loads(cfg.to_json()), names)
        if diff:
            what = ", ".join(f"{n}: {a!r} in the checkpoint, {b!r} in config.json"
                             for n, (a, b) in list(diff.items())[:4])
            raise DamagedFileError(
                f"the checkpoint {ckpt} was saved by another run than the one "
                f"{run_dir / 'config.json'} describes ({what}): one of the two is another "
                f"run's. Restore the run's own copy, or start afresh there with --overwrite "
                f"(drop --resume)."
            )
    rb_dir = ck.get("rb_dir")
    if ck.get("rb") is None:
        if not isinstance(rb_dir, str) or Path(rb_dir).name != rb_dir or not rb_dir:
            raise DamagedFileError(f"the checkpoint {ckpt} names no replay-buffer folder of "
                                   f"the run ({rb_dir!r}). Delete it to start the run afresh.")
        folder = run_dir / rb_dir
        source = folder if folder.exists() else folder.with_name(folder.name + ".old")
        fix = ("The run cannot resume from it: restore that folder from a copy of the run, "
               "or start the run afresh (train --overwrite, or delete the run directory).")
        if not source.exists():
            raise DamagedFileError(f"the saved replay buffer {folder} that the checkpoint "
                                   f"{ckpt} (step {step}) names is missing. {fix}")
        want = ck.get("rb_manifest")
        if want is not None:
            manifest = source / BUFFER_MANIFEST
            got = _file_digest(manifest) if manifest.is_file() else None
            if got != want:
                why = ("has no manifest" if got is None else
                       "is not the one it was saved with (its manifest differs: a buffer of "
                       "another run or step)")
                raise DamagedFileError(f"the saved replay buffer {source} that the checkpoint "
                                       f"{ckpt} (step {step}) names {why}. {fix}")
    check_log(run_dir / "log.csv", step, last if isinstance(last, dict) else {})


def _tensors_to(obj, device):
    """The tensors in nested dicts ``obj`` (a storage's state) on ``device``."""
    if isinstance(obj, torch.Tensor):
        return obj.to(device)
    if isinstance(obj, dict):
        return type(obj)((k, _tensors_to(v, device)) for k, v in obj.items())
    return obj


def timed_checkpoints(cfg: TrainConfig) -> bool:
    """Whether the run checkpoints by wall time too (``checkpoint_minutes``): only where a
    resume can replay the rest of a segment exactly, episodes of a fixed length
    (each batch one episode per env, the env reset after it, nothing in flight)."""
    from orca_torch.tasks import task_spec

    return bool(cfg.checkpoint_minutes) and task_spec(
        cfg.task, ends_on_fall=cfg.ends_on_fall).fixed_length
