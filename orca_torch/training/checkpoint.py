"""Writing run files so that a kill at any moment loses nothing that was saved.

Every file is written to a temporary name in the same folder, flushed to disk, then moved
into place with ``os.replace`` (atomic on POSIX): a reader sees the old file or the new one,
never half of one. Folders (a TorchRL replay buffer's ``dumps``) are written the same way
and swapped in with two renames, the previous copy kept until the new one is in place.

Every run file is checked when it is read, and a damaged one is a :class:`DamagedFileError`
(a ``ValueError``) naming the file and saying what to do, never an empty table, zeros or a
truncated number: a torch file's zip entries are checked against their CRC-32 (``torch.load``
does not), JSON files must hold an object with the fields expected of them
(:func:`read_json`, :func:`read_config_json`), and a replay-buffer dump is checked file by
file against the sizes and SHA-256 digests written beside it at save time
(:data:`BUFFER_MANIFEST`) and the array sizes its own metadata records.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import os
import shutil
import zipfile
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any

import torch

from orca_torch.fileio import (
    UnsafeFileError,
    atomic_save,
    atomic_write,
    atomic_write_text,
    check_data_folder,
    fsync_dir,
    load_torch_file,
)

__all__ = [
    "BUFFER_MANIFEST",
    "CHECKPOINT_KEYS",
    "DamagedFileError",
    "UnsafeFileError",
    "atomic_save",
    "atomic_write_text",
    "dump_replay_buffer",
    "load_checkpoint_file",
    "load_replay_buffer",
    "read_config_json",
    "read_json",
]

#: the file beside a replay-buffer dump's own files that records their sizes and digests
BUFFER_MANIFEST = "orca_torch_manifest.json"
#: what a run's ``checkpoint.pt`` holds at least
CHECKPOINT_KEYS = ("agent", "optim", "rb", "rb_dir", "state", "rng")


class DamagedFileError(ValueError):
    """A run file that cannot be what it should be (truncated, garbage, empty, of the wrong
    shape); the message names the file and says what to do."""


# (atomic writes live in orca_torch.fileio, shared with the demo files)
_atomic_write = atomic_write


def _check_zip(path: Path, what: str, fix: str) -> None:
    """A torch file is a zip archive; ``torch.load`` reads its entries without checking
    their CRC-32, so garbage inside a tensor's bytes would load as wrong numbers."""
    if not zipfile.is_zipfile(path):
        return  # the legacy (pre-1.6) format, or not a zip: torch.load decides
    try:
        with zipfile.ZipFile(path) as z:
            bad = z.testzip()
    except (zipfile.BadZipFile, OSError, EOFError, ValueError) as err:
        raise DamagedFileError(
            f"the {what} {path} is damaged ({type(err).__name__}: {err}). {fix}"
        ) from None
    if bad is not None:
        raise DamagedFileError(
            f"the {what} {path} is damaged: its entry {bad!r} does not match the CRC-32 "
            f"recorded when it was written (garbage or a partial copy). {fix}"
        )


def load_checkpoint_file(path: str | Path, what: str = "checkpoint",
                         keys: Iterable[str] | None = None) -> Any:
    """``torch.load`` with an error that names the file and the way out when it is damaged.

    Args:
        path: the torch file.
        what: what it is, for the messages.
        keys: keys the loaded dict must hold (e.g. :data:`CHECKPOINT_KEYS`); None: any
            object.
    """
    path = Path(path)
    fix = "Delete it to start the run afresh, or restore a good copy."
    if not path.exists():
        raise FileNotFoundError(f"no {what} at {path}.")
    _check_zip(path, what, fix)
    try:
        obj = load_torch_file(path, what, fix)
    except UnsafeFileError:
        raise
    except ValueError as err:  # pickle, zip and EOF errors all mean the same to a user
        raise DamagedFileError(str(err)) from None
    if keys is not None:
        keys = list(keys)
        missing = keys if not isinstance(obj, dict) else [k for k in keys if k not in obj]
        if missing:
            got = (f"a dict without {missing}" if isinstance(obj, dict)
                   else f"a {type(obj).__name__}")
            raise DamagedFileError(
                f"the {what} {path} is not one: it holds {got}, where a dict with {keys} was "
                f"expected (a file of another kind or version). {fix}"
            )
    return obj


def read_json(path: str | Path, what: str, *, fix: str,
              fields: Mapping[str, type | tuple[type, ...]] | None = None) -> dict[str, Any]:
    """The JSON object in ``path``, checked: unreadable, truncated, garbage or empty files,
    a JSON value that is not an object, and missing or mistyped ``fields`` are a
    :class:`DamagedFileError` that names the file and ends with ``fix`` (what to do).

    Args:
        path: the file.
        what: what it is, e.g. ``"sweep result"``.
        fix: what a user should do about a damaged one.
        fields: field name -> the type(s) its value must have (``float`` takes ints too, and
            ``bool`` is never a number).
    """
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise
    except (OSError, UnicodeDecodeError) as err:
        raise DamagedFileError(
            f"cannot read the {what} {path} ({type(err).__name__}: {err}). {fix}"
        ) from None
    if not text.strip():
        raise DamagedFileError(f"the {what} {path} is empty (a truncated copy?). {fix}")
    try:
        data = json.loads(text)
    except json.JSONDecodeError as err:
        raise DamagedFileError(
            f"the {what} {path} is damaged: not valid JSON ({err}; truncated or garbage). "
            f"{fix}"
        ) from None
    if not isinstance(data, dict):
        raise DamagedFileError(
            f"the {what} {path} is damaged: it holds a JSON {type(data).__name__}, not the "
            f"object it is written as. {fix}"
        )
    for name, types in (fields or {}).items():
        if name not in data:
            raise DamagedFileError(f"the {what} {path} has no {name!r} field. {fix}")
        if not _is_a(data[name], types):
            raise DamagedFileError(
                f"the {what} {path} is damaged: its {name!r} is {data[name]!r}, not "
                f"{_type_names(types)}. {fix}"
            )
    return data


def _is_a(value: Any, types: type | tuple[type, ...]) -> bool:
    types = types if isinstance(types, tuple) else (types,)
    if isinstance(value, bool):
        return bool in types
    if float in types and isinstance(value, int):
        return True
    return isinstance(value, types)


def _type_names(types: type | tuple[type, ...]) -> str:
    names = {bool: "true/false", int: "an integer", float: "a number", str: "a string",
             dict: "an object", list: "a list", type(None): "null"}
    types = types if isinstance(types, tuple) else (types,)
    return " or ".join(names.get(t, t.__name__) for t in types)


def read_config_json(path: str | Path, cls: type, *, what: str = "run config",
                     fix: str, required: Iterable[str] = ("task", "reward", "agent", "steps",
                                                          "seed"),
                     renamed: dict[str, str] | None = None) -> dict[str, Any]:
    """A saved dataclass config (``config.json``), checked as :func:`read_json` does plus:
    only fields ``cls`` knows (after ``renamed``, ``{earlier name: name}``), the
    ``required`` ones present (fields a later version added may be missing: they take their
    defaults), and each value of the type of its default (a field whose default is None
    takes any JSON value)."""
    data = read_json(path, what, fix=fix)
    if renamed:
        data = {renamed.get(k, k): v for k, v in data.items()}
    known = {f.name: f for f in dataclasses.fields(cls)}
    unknown = sorted(set(data) - set(known))
    if unknown:
        raise DamagedFileError(
            f"the {what} {path} has fields this version does not know: {unknown} (written "
            f"by another version of orca_torch, or damaged). {fix}"
        )
    missing = [n for n in required if n not in data]
    if missing:
        raise DamagedFileError(f"the {what} {path} lacks the fields {missing}. {fix}")
    for name, value in data.items():
        f = known[name]
        if f.default is not dataclasses.MISSING:
            default = f.default
        elif f.default_factory is not dataclasses.MISSING:
            default = f.default_factory()
        else:
            continue
        if default is None:
            continue
        types = {bool: bool, int: int, float: float, str: str, list: list, tuple: list,
                 dict: dict}.get(type(default))
        if types is not None and not _is_a(value, types):
            raise DamagedFileError(
                f"the {what} {path} is damaged: its {name!r} is {value!r}, not "
                f"{_type_names(types)}. {fix}"
            )
    return data


def _digest(path: Path, sync: bool = False) -> str:
    """The SHA-256 of a file; with ``sync`` the file is also flushed to disk (``fsync``)."""
    with path.open("rb") as f:
        digest = hashlib.file_digest(f, "sha256").hexdigest()
        if sync:
            try:
                os.fsync(f.fileno())
            except OSError:
                pass
    return digest


def _dump_files(folder: Path) -> list[Path]:
    return sorted(p for p in folder.rglob("*") if p.is_file() and p.name != BUFFER_MANIFEST)


def _write_manifest(folder: Path) -> None:
    files = {p.relative_to(folder).as_posix(): {"size": p.stat().st_size,
                                                  "sha256": _digest(p, sync=True)}
             for p in _dump_files(folder)}
    atomic_write_text(folder / BUFFER_MANIFEST, json.dumps({"format": 1, "files": files},
                                                           indent=1))


def dump_replay_buffer(rb, path: str | Path) -> None:
    """``rb.dumps`` into a temporary folder, its files' sizes and SHA-256 digests recorded
    beside them (:data:`BUFFER_MANIFEST`), then swapped in for ``path``."""
    path = Path(path)
    tmp = path.with_name(path.name + ".tmp")
    old = path.with_name(path.name + ".old")
    shutil.rmtree(tmp, ignore_errors=True)
    rb.dumps(tmp)
    _write_manifest(tmp)
    if path.exists():
        shutil.rmtree(old, ignore_errors=True)
        os.replace(path, old)
    os.replace(tmp, path)
    shutil.rmtree(old, ignore_errors=True)
    fsync_dir(path.parent)


def _check_memmap_sizes(folder: Path) -> str | None:
    """What is wrong with the arrays of a TensorDict memmap dump (each ``KEY.memmap`` must
    be as large as the shape and dtype its folder's ``meta.json`` records), or None."""
    for meta_path in sorted(folder.rglob("meta.json")):
        try:
            meta = json.loads(meta_path.read_text())
        except (OSError, UnicodeDecodeError, json.JSONDecodeError) as err:
            return f"{meta_path} is unreadable ({type(err).__name__}: {err})"
        if not isinstance(meta, dict):
            return f"{meta_path} is not a JSON object"
        for key, entry in meta.items():
            if not (isinstance(entry, dict) and "shape" in entry and "dtype" in entry):
                continue
            if entry.get("is_nested"):
                continue
            file = meta_path.parent / f"{key}.memmap"
            try:
                dtype = getattr(torch, str(entry["dtype"]).removeprefix("torch."))
                want = math.prod(int(n) for n in entry["shape"]) * dtype.itemsize
            except (AttributeError, TypeError, ValueError):
                return f"{meta_path} records an unreadable shape or dtype for {key!r}"
            if not file.exists():
                return f"{file} is missing"
            got = file.stat().st_size
            if got != want:
                return (f"{file} is {got} bytes, where its shape {entry['shape']} of "
                        f"{entry['dtype']} takes {want} (an empty or truncated copy)")
    return None


def _check_dump(folder: Path) -> str | None:
    """What is wrong with a replay-buffer dump, or None: every file the manifest written at
    save time lists must be there with its size and SHA-256, and every memmap as large as
    its metadata says. A dump without a manifest (an earlier version's) gets the size
    checks only."""
    manifest_path = folder / BUFFER_MANIFEST
    if manifest_path.exists():
        try:
            manifest = json.loads(manifest_path.read_text())
            files = manifest["files"]
            entries = [(name, int(e["size"]), str(e["sha256"])) for name, e in files.items()]
        except (OSError, UnicodeDecodeError, json.JSONDecodeError, KeyError, TypeError,
                AttributeError, ValueError) as err:
            return f"its manifest {manifest_path} is unreadable ({type(err).__name__}: {err})"
        for name, size, digest in entries:
            file = folder / name
            if not file.is_file():
                return f"{file} is missing"
            got = file.stat().st_size
            if got != size:
                return (f"{file} is {got} bytes, where {size} were written (an empty, "
                        f"truncated or altered copy)")
            if _digest(file) != digest:
                return (f"{file} does not match the SHA-256 recorded when it was written "
                        f"(garbage or a partial copy)")
    return _check_memmap_sizes(folder)


def load_replay_buffer(rb, path: str | Path) -> None:
    """``rb.loads`` from ``path`` (or from the previous copy a kill left behind), after
    checking the dump's files (:func:`dump_replay_buffer`'s manifest, the memmap sizes):
    a damaged dump is a :class:`DamagedFileError` naming the file, never zeros or garbage
    in the buffer."""
    path = Path(path)
    old = path.with_name(path.name + ".old")
    source = path if path.exists() else old
    if not source.exists():
        raise FileNotFoundError(f"no saved replay buffer at {path}.")
    fix = ("The run cannot resume from it: restore that folder from a copy, or start the run "
           "afresh (train --overwrite, or delete the run directory).")
    problem = _check_dump(source)
    if problem is not None:
        raise DamagedFileError(f"the saved replay buffer {source} is damaged: {problem}. {fix}")
    check_data_folder(source, "saved replay buffer", fix)  # (rb.loads unpickles)
    try:
        rb.loads(source)
    except Exception as err:
        raise DamagedFileError(
            f"the saved replay buffer {source} is damaged ({type(err).__name__}: {err}). "
            f"{fix}"
        ) from None
