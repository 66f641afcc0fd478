"""Writing run files so that a kill at any moment loses nothing that was saved.

Every file is written to a temporary name in the same folder, flushed to disk, then moved
into place with ``os.replace`` (atomic on POSIX): a reader sees the old file or the new one,
never half of one. Folders (a TorchRL replay buffer's ``dumps``) are written the same way
and swapped in with two renames, the previous copy kept until the new one is in place.
Loading a damaged file gives an error naming the file and what to do.
"""

from __future__ import annotations

import os
import shutil
import tempfile
from pathlib import Path
from typing import Any

import torch

__all__ = [
    "atomic_save",
    "atomic_write_text",
    "dump_replay_buffer",
    "load_checkpoint_file",
    "load_replay_buffer",
]


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


# mkstemp makes files readable by their owner only; written files get the usual mode
_FILE_MODE = 0o666 & ~_umask()


def _fsync_dir(path: Path) -> None:
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def _atomic_write(path: str | Path, write: Any, mode: str) -> None:
    """``write(f)`` into a temporary file beside ``path``, flushed and fsynced, then moved
    into place; on any failure the temporary is removed and ``path`` is untouched."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, mode, **({"newline": ""} if "b" not in mode else {})) as f:
            write(f)
            f.flush()
            os.fsync(f.fileno())
        os.chmod(tmp, _FILE_MODE)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    _fsync_dir(path.parent)


def atomic_save(obj: Any, path: str | Path) -> None:
    """``torch.save(obj, path)``, atomically."""
    _atomic_write(path, lambda f: torch.save(obj, f), "wb")


def atomic_write_text(path: str | Path, text: str) -> None:
    """Writes ``text`` to ``path``, atomically."""
    _atomic_write(path, lambda f: f.write(text), "w")


def load_checkpoint_file(path: str | Path, what: str = "checkpoint") -> Any:
    """``torch.load`` with an error that names the file and the way out when it is damaged."""
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"no {what} at {path}.")
    try:
        return torch.load(path, weights_only=False, map_location="cpu")
    except Exception as err:  # pickle, zip and EOF errors all mean the same to a user
        raise ValueError(
            f"the {what} {path} is damaged or not a torch file ({type(err).__name__}: "
            f"{err}). Delete it to start the run afresh, or restore a good copy."
        ) from None


def dump_replay_buffer(rb, path: str | Path) -> None:
    """``rb.dumps`` into a temporary folder, then swapped in for ``path``."""
    path = Path(path)
    tmp = path.with_name(path.name + ".tmp")
    old = path.with_name(path.name + ".old")
    shutil.rmtree(tmp, ignore_errors=True)
    rb.dumps(tmp)
    if path.exists():
        shutil.rmtree(old, ignore_errors=True)
        os.replace(path, old)
    os.replace(tmp, path)
    shutil.rmtree(old, ignore_errors=True)
    _fsync_dir(path.parent)


def load_replay_buffer(rb, path: str | Path) -> None:
    """``rb.loads`` from ``path`` (or from the previous copy a kill left behind)."""
    path = Path(path)
    old = path.with_name(path.name + ".old")
    source = path if path.exists() else old
    if not source.exists():
        raise FileNotFoundError(f"no saved replay buffer at {path}.")
    try:
        rb.loads(source)
    except Exception as err:
        raise ValueError(
            f"the saved replay buffer {source} is damaged ({type(err).__name__}: {err}). "
            f"Delete the run directory's checkpoint to start afresh."
        ) from None
