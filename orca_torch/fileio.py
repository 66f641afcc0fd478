"""Files that every layer writes and reads: atomically written, never over an input, and
loaded without running code.

- :func:`atomic_save` / :func:`atomic_write_text` / :func:`atomic_dir`: written to a
  temporary name in the same folder, flushed, then moved into place with ``os.replace``
  (atomic on POSIX): a reader sees the old file or the whole new one, never half of one.
- :func:`check_output`: an output path that exists is refused unless the user said
  ``overwrite``, and one that is an input of the same command is refused always.
- :func:`load_torch_file`: ``torch.load(weights_only=True)``: tensors, numbers, strings,
  containers and numpy arrays only; a file that would run code when unpickled is refused
  with a :class:`UnsafeFileError`.
"""

from __future__ import annotations

import errno
import os
import pickle
import re
import shutil
import tempfile
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import Any

__all__ = [
    "UnsafeFileError",
    "atomic_dir",
    "atomic_save",
    "atomic_write",
    "atomic_write_text",
    "check_name",
    "check_data_folder",
    "check_output",
    "load_error_cause",
    "load_torch_file",
    "remove_stale_temporaries",
]


class UnsafeFileError(ValueError):
    """A torch file that holds more than data (a pickled class or function): loading it
    would run code from the file, so it is refused."""


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


# mkstemp makes files readable by their owner only; written files get the usual mode
_FILE_MODE = 0o666 & ~_umask()


def fsync_dir(path: Path) -> None:
    """Flushes a folder's entries (a rename into it) to disk; best effort."""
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


def is_write_failure(err: BaseException) -> bool:
    """Whether ``err`` says the disk refused the bytes (full, quota, I/O): an OSError of
    writing, or torch.save's RuntimeError from its zip writer ("enforce fail at
    inline_container.cc ... file write failed")."""
    if isinstance(err, OSError):
        return err.errno in (errno.ENOSPC, errno.EDQUOT, errno.EIO, errno.EFBIG)
    text = str(err)
    return isinstance(err, RuntimeError) and (
        "inline_container" in text or "file write failed" in text)


def write_failure(path: Path, err: BaseException, then: str = "resume with --resume"
                  ) -> OSError:
    """The error to raise when writing ``path`` failed for lack of space (or I/O): how much
    is free there and what to do; the file there before is untouched."""
    try:
        free = f"{shutil.disk_usage(path.parent).free / 2**20:.0f} MiB free"
    except OSError:
        free = "free space unknown"
    cause = " ".join(str(err).split())[:200]
    return OSError(
        errno.ENOSPC if not isinstance(err, OSError) else err.errno,
        f"could not write {path} ({free} on its filesystem; {cause}). The file there before "
        f"is untouched: free some space (or choose another output), then {then}.",
    )


def atomic_write(path: str | Path, write: Callable[[Any], Any], mode: str, *,
                 then: str = "resume with --resume") -> None:
    """``write(f)`` into a temporary file beside ``path``, flushed and fsynced, then moved
    into place; on any failure the temporary is removed and ``path`` is untouched (a full
    disk is an ``OSError`` saying how much is free and ``then``, what to do next)."""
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
    except BaseException as err:
        Path(tmp).unlink(missing_ok=True)
        if is_write_failure(err):
            raise write_failure(path, err, then) from err
        raise
    fsync_dir(path.parent)


def atomic_save(obj: Any, path: str | Path, *, then: str = "resume with --resume") -> None:
    """``torch.save(obj, path)``, atomically."""
    import torch

    atomic_write(path, lambda f: torch.save(obj, f), "wb", then=then)


def atomic_write_text(path: str | Path, text: str, *, then: str = "resume with --resume"
                      ) -> None:
    """Writes ``text`` to ``path``, atomically."""
    atomic_write(path, lambda f: f.write(text), "w", then=then)


def atomic_dir(path: str | Path, fill: Callable[[Path], Any], *, then: str = "try again"
               ) -> Path:
    """``fill(tmp)`` writes a folder's files into a fresh temporary folder beside ``path``,
    which then takes ``path``'s place (a folder there before is moved aside first and
    removed once the new one is in place). On a failure the temporary folder is removed
    and ``path`` is as it was."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent))
    try:
        fill(tmp)
    except BaseException as err:
        shutil.rmtree(tmp, ignore_errors=True)
        if is_write_failure(err):
            raise write_failure(path, err, then) from err
        raise
    old = None
    if path.exists():
        old = Path(tempfile.mkdtemp(prefix=f".{path.name}.", suffix=".old", dir=path.parent))
        os.replace(path, old / "x")
    os.replace(tmp, path)
    if old is not None:
        shutil.rmtree(old, ignore_errors=True)
    fsync_dir(path.parent)
    return path


def _same(a: Path, b: Path) -> bool:
    try:
        return a.exists() and b.exists() and os.path.samefile(a, b)
    except OSError:
        return False


def check_output(path: str | Path, *, overwrite: bool, inputs: Iterable[str | Path] = (),
                 flag: str = "--overwrite", what: str = "output") -> Path:
    """``path``, checked before anything is written: an input of the same command (the same
    file, by ``os.path.samefile`` or by path) is never written over; an existing file or
    folder is refused unless ``overwrite``. Raises ``FileExistsError`` with the way out."""
    path = Path(path)
    for src in inputs:
        src = Path(src)
        if _same(path, src) or path.resolve() == src.resolve():
            raise FileExistsError(
                f"the {what} {str(path)!r} is the input {str(src)!r}: it would be written "
                f"over. Choose another output path (--out)."
            )
        if path.is_dir() and src.resolve().is_relative_to(path.resolve()):
            raise FileExistsError(
                f"the {what} {str(path)!r} is a folder that holds the input {str(src)!r}: "
                f"writing it would replace the folder and the input with it. Choose another "
                f"output path (--out)."
            )
    if path.exists() and not overwrite:
        raise FileExistsError(
            f"the {what} {str(path)!r} exists: pass {flag} to replace it, or choose another "
            f"output path (--out)."
        )
    return path


_NAME = re.compile(r"[A-Za-z0-9_][A-Za-z0-9._,:=+@-]*")


def check_name(value: object, what: str) -> str:
    """``value`` as a name that becomes one folder or file name (a task, a reward, an
    export label): letters, digits and ``._,:=+@-``, not starting with ``.`` or ``-``; no
    path separator, ``..``, space or control character, so that it cannot point outside
    the folder it is joined to. ``ValueError`` naming ``what`` otherwise."""
    if not isinstance(value, str) or not _NAME.fullmatch(value) or ".." in value:
        raise ValueError(
            f"{what} must be a plain name (letters, digits and . _ , : = + @ -, not "
            f"starting with '.' or '-'; no '/', '..' or spaces), got {value!r}: it names a "
            f"folder or file inside the output folder."
        )
    return value


def remove_stale_temporaries(folder: str | Path, names: Iterable[str] | None = None,
                             min_age_s: float = 60.0) -> list[Path]:
    """Removes the temporary files (``.NAME.*.tmp``) and folders that :func:`atomic_write`
    and :func:`atomic_dir` left in ``folder`` when their process was killed, older than
    ``min_age_s`` (so that a writer at work now keeps its own); only those of ``names``
    when given. Returns what it removed."""
    import time

    folder = Path(folder)
    if not folder.is_dir():
        return []
    removed = []
    now = time.time()
    for p in folder.iterdir():
        if not (p.name.startswith(".") and (p.name.endswith(".tmp") or p.name.endswith(".old"))):
            continue
        if names is not None and not any(p.name.startswith(f".{n}.") for n in names):
            continue
        try:
            if now - p.lstat().st_mtime < min_age_s:
                continue
            if p.is_dir() and not p.is_symlink():
                shutil.rmtree(p)
            else:
                p.unlink()
        except OSError:
            continue
        removed.append(p)
    return removed


def _numpy_globals() -> list:
    """The numpy functions and types that a pickled numpy array (``np.random.get_state()``
    in a checkpoint) names: array and dtype reconstruction, no code of the file's."""
    try:
        import numpy as np
    except ImportError:
        return []
    core = getattr(np, "_core", None) or np.core
    out = [core.multiarray._reconstruct, np.ndarray, np.dtype, core.multiarray.scalar]
    out += [type(np.dtype(t)) for t in ("uint32", "int64", "float64", "float32", "bool",
                                         "int32", "uint8")]
    return out


def load_torch_file(path: str | Path, what: str, fix: str) -> Any:
    """``torch.load(path, weights_only=True)`` on the CPU, numpy arrays allowed: data only.

    Raises:
        UnsafeFileError: the file names a class or function beyond those (a pickled
            module, or a payload that would run code): it is not loaded.
        ValueError: the file is damaged or not a torch file (``fix`` says what to do).
    """
    import torch

    path = Path(path)
    try:
        with torch.serialization.safe_globals(_numpy_globals()):
            return torch.load(path, weights_only=True, map_location="cpu")
    except pickle.UnpicklingError as err:
        text = str(err)
        if "Unsupported global" in text or "GLOBAL" in text or "not an allowed" in text:
            name = text.split("GLOBAL", 1)[1].split()[0] if "GLOBAL" in text else "a global"
            raise UnsafeFileError(
                f"the {what} {path} holds more than tensors and numbers: it names {name}, "
                f"which would run when the file is loaded. orca_torch does not load such "
                f"files (they can execute code); it writes plain tensors and JSON. {fix}"
            ) from None
        raise ValueError(
            f"the {what} {path} is damaged or not a torch file (UnpicklingError: "
            f"{load_error_cause(text)}). {fix}"
        ) from None
    except (RuntimeError, EOFError, OSError, ValueError, KeyError, AttributeError) as err:
        if isinstance(err, FileNotFoundError):
            raise
        raise ValueError(
            f"the {what} {path} is damaged or not a torch file ({type(err).__name__}: "
            f"{load_error_cause(err)}). {fix}"
        ) from None


def load_error_cause(err: BaseException | str) -> str:
    """torch.load's reason for a failure, without its advice to load with
    ``weights_only=False`` (which would run the file's code): its first two sentences that
    do not give it, at most 200 characters."""
    text = " ".join(str(err).split())
    if "WeightsUnpickler error:" in text:  # torch's reason, inside its advice
        reason = text.split("WeightsUnpickler error:", 1)[1].split("Check the documentation")[0]
        return f"its pickle holds more than data: {reason.strip()}"[:200]
    parts = [p for p in text.split(". ")
             if "weights_only" not in p and "trusted source" not in p]
    return (". ".join(parts[:2]) or "unreadable")[:200]


class _NoGlobals(pickle.Unpickler):
    """An unpickler of plain data: any class or function the pickle names is refused."""

    def find_class(self, module: str, name: str):
        raise UnsafeFileError(f"{module}.{name}")


def check_data_folder(folder: str | Path, what: str, fix: str) -> None:
    """Raises :class:`UnsafeFileError` when a folder of saved data (a TensorDict memmap, a
    TorchRL replay-buffer dump) holds anything that would run code when loaded: a pickle
    that names a class or function (``*.pkl``, ``*.pickle``; plain dicts, lists and numbers
    are data), or a ``meta.json`` whose ``_type`` is not a tensordict class."""
    import json

    folder = Path(folder)
    for p in sorted(folder.rglob("*")):
        if not p.is_file():
            continue
        rel = p.relative_to(folder)
        if p.suffix in (".pkl", ".pickle"):
            try:
                with p.open("rb") as f:
                    _NoGlobals(f).load()
            except UnsafeFileError as err:
                raise UnsafeFileError(
                    f"the {what} {folder} holds {rel}, a pickle that names {err}, which would "
                    f"run when it is loaded: orca_torch does not load it. {fix}"
                ) from None
            except (pickle.UnpicklingError, EOFError, ValueError, TypeError) as err:
                raise ValueError(f"the {what} {folder}: {rel} is damaged ({err}). {fix}"
                                 ) from None
        elif p.name == "meta.json":
            try:
                kind = json.loads(p.read_text()).get("_type")
            except (OSError, ValueError, AttributeError):
                continue  # the size and digest checks name a damaged file
            if kind is not None and not str(kind).startswith("<class 'tensordict."):
                raise UnsafeFileError(
                    f"the {what} {folder}: {rel} names the class {kind!r}, not a tensordict "
                    f"one, which loading would import. {fix}"
                )

