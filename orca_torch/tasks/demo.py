"""Demonstrations: a TensorDict of one demo's frames, with its metadata; save, load, view.

A Demo is a ``TensorDict`` with batch size ``(N,)`` (one entry per demo frame)::

    "state"    (N, S) float32   the task state at each frame (no time feature); absent in
                                a video-only demo (imported from a video, see below)
    "pixels"   (N, H, W, 3) uint8, when rendered (always in a video-only demo)
    "success"  (N,) bool        the task's success signal at each frame
    "action"   (N, A) float32   the action taken at that frame (zeros at the last one)
    "index"    (N,) int64       the frame of the *source* expert demo each frame shows
                                (arange(N) for an expert demo; the index map once misaligned)
    "meta"     non-tensor metadata: task, suite, seed, horizon, action_repeat, fps, camera,
               kind ("expert", "misaligned", "paused"), and how it was made

Frame ``i`` is the state reached after ``i`` agent steps from reset.

A *video-only* demo (:func:`orca_torch.tasks.video.import_video`, ``orca-torch demos
import``) has ``"pixels"`` and no ``"state"``: it is rewarded from frames (e.g. with
:class:`~orca_torch.encoders.ResNetEncoder`); :func:`demo_states` and
``check_demo(demo, states=True)`` refuse it with :class:`VideoOnlyDemoError`.
"""

from __future__ import annotations

import math
import os
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase

DEMO_FORMAT = "orca_torch.demo/1"
_TENSOR_KEYS = ("state", "pixels", "success", "action", "index")


class VideoOnlyDemoError(ValueError):
    """A demo without states (imported from a video) where states are needed."""


def make_demo(
    state: torch.Tensor | None,
    *,
    success: torch.Tensor,
    action: torch.Tensor | None = None,
    pixels: torch.Tensor | None = None,
    index: torch.Tensor | None = None,
    meta: dict[str, Any] | None = None,
) -> TensorDict:
    """Builds a Demo TensorDict from its tensors (see the module docstring for the layout).

    Args:
        state: ``(N, S)`` float states; None for a video-only demo (``pixels`` required).
        success: ``(N,)`` bool success flags.
        action: ``(N, A)`` actions (default: none stored).
        pixels: ``(N, H, W, 3)`` uint8 frames (default: none stored).
        index: ``(N,)`` source frame indices (default: ``arange(N)``).
        meta: scalar metadata (str, int, float or bool values; None ones are left out).

    Returns:
        A TensorDict of batch size ``(N,)``.

    Example:
        >>> demo = make_demo(torch.zeros(4, 3), success=torch.tensor([0, 0, 1, 1]).bool(),
        ...                  meta={"task": "toy"})
        >>> demo.batch_size, demo_meta(demo)["task"]
        (torch.Size([4]), 'toy')
    """
    entries: dict[str, torch.Tensor] = {}
    if state is None:
        if pixels is None:
            raise ValueError("a demo needs states or pixels; got neither (state=None and "
                             "pixels=None)")
        pixels = torch.as_tensor(pixels)
        n = pixels.shape[0] if pixels.ndim else 0
    else:
        state = torch.as_tensor(state)
        if state.ndim != 2:
            raise ValueError(f"state must have shape (N, S), got {tuple(state.shape)}")
        n = state.shape[0]
        entries["state"] = state.to(torch.float32)
    if n < 1:
        raise ValueError("a demo needs at least one frame, got N = 0")
    success = torch.as_tensor(success).to(torch.bool).reshape(-1)
    if success.shape != (n,):
        raise ValueError(f"success must have shape ({n},), got {tuple(success.shape)}")
    entries["success"] = success
    if action is not None:
        action = torch.as_tensor(action).to(torch.float32)
        if action.ndim != 2 or action.shape[0] != n:
            raise ValueError(f"action must have shape ({n}, A), got {tuple(action.shape)}")
        entries["action"] = action
    if pixels is not None:
        pixels = torch.as_tensor(pixels)
        if pixels.dtype != torch.uint8 or pixels.ndim != 4 or pixels.shape[0] != n:
            raise ValueError(
                f"pixels must be uint8 of shape ({n}, H, W, 3), got {pixels.dtype} "
                f"{tuple(pixels.shape)}"
            )
        entries["pixels"] = pixels
    index = torch.arange(n) if index is None else torch.as_tensor(index).to(torch.int64)
    if index.shape != (n,):
        raise ValueError(f"index must have shape ({n},), got {tuple(index.shape)}")
    entries["index"] = index
    demo = TensorDict(entries, batch_size=[n])
    return set_demo_meta(demo, **(meta or {}))


def demo_meta(demo: TensorDictBase) -> dict[str, Any]:
    """The demo's metadata as a plain dict."""
    if "meta" not in demo.keys():
        return {}
    return {key: demo.get_non_tensor(("meta", key)) for key in demo["meta"].keys()}


_META_TYPES = (str, int, float, bool)


def set_demo_meta(demo: TensorDictBase, **updates: Any) -> TensorDictBase:
    """Sets metadata entries in place; a None value removes the entry (absent means None)."""
    for key, value in updates.items():
        if value is None:
            if "meta" in demo.keys() and key in demo["meta"].keys():
                del demo["meta", key]
            continue
        if not isinstance(value, _META_TYPES):
            raise TypeError(
                f"demo metadata {key!r} must be a str, int, float or bool, got "
                f"{type(value).__name__}"
            )
        demo.set_non_tensor(("meta", key), value)
    return demo


def check_demo(demo: Any, *, states: bool = False, what: str = "the demo") -> TensorDictBase:
    """Validates a Demo at a public boundary; returns it.

    A demo needs ``"success"``, ``"index"`` and ``"state"`` or ``"pixels"`` (a video-only
    demo has pixels alone). With ``states=True`` a video-only demo is refused with
    :class:`VideoOnlyDemoError` (``what`` names the demo in the message).
    """
    if not isinstance(demo, TensorDictBase):
        raise TypeError(f"demo must be a TensorDict (see orca_torch.tasks.demo), got "
                        f"{type(demo).__name__}")
    keys = set(demo.keys())
    missing = [key for key in ("success", "index") if key not in keys]
    if "state" not in keys and "pixels" not in keys:
        missing.insert(0, "state")
    if missing:
        raise KeyError(f"demo is missing the keys {missing}; it has {sorted(keys)}")
    if demo.batch_dims != 1:
        raise ValueError(f"demo must have batch size (N,), got {tuple(demo.batch_size)}")
    if states:
        demo_states(demo, what=what)
    return demo


def is_video_only(demo: TensorDictBase) -> bool:
    """True for a demo of frames without states (imported from a video)."""
    return "state" not in demo.keys() and "pixels" in demo.keys()


def demo_states(demo: TensorDictBase, *, what: str = "the demo") -> torch.Tensor:
    """The demo's ``(N, S)`` states; :class:`VideoOnlyDemoError` for a video-only demo."""
    if "state" in demo.keys():
        return demo.get("state")
    meta = demo_meta(demo)
    source = f" (imported from {meta['source']!r})" if meta.get("source") else ""
    raise VideoOnlyDemoError(
        f"{what} is a video-only demo{source}: it has frames and no states, so it can be "
        f"used only by rewards computed from frames: on the command line add "
        f"--reward-input pixels --encoder FILE (a file from 'orca-torch encoder train', or "
        f"resnet50), in Python SequenceReward('orca', demo['pixels'], encoder=...). "
        f"State-based rewards, GAIfO and state plots need a demo with states (orca-torch "
        f"demos collect --task TASK)."
    )


# ------------------------------------------------------------------------------------------
# Saving and loading


def save_demo(demo: TensorDictBase, path: str | os.PathLike, *, video: bool = True,
              overwrite: bool = False, inputs: tuple[str | os.PathLike, ...] = ()) -> Path:
    """Saves a demo as ``.pt`` (a plain dict, loadable with ``weights_only=True``) or, for a
    path without the ``.pt`` suffix, as a memory-mapped TensorDict directory; atomically (a
    temporary beside it, then renamed into place: a killed save leaves the old file or
    none, never half of one).

    Args:
        demo: the Demo.
        path: ``something.pt`` or a directory.
        video: when the demo has frames, also write a preview ``<path stem>.gif`` beside it
            (:func:`preview_path`).
        overwrite: replace an existing demo (and preview); without it an existing one is a
            ``FileExistsError``, checked before anything is written.
        inputs: the files the demo was made from (a source video, the demo it misaligns):
            never written over, even with ``overwrite``.

    Returns:
        The path written.
    """
    from orca_torch.fileio import atomic_dir, atomic_save, check_output

    check_demo(demo)
    path = Path(path)
    outputs = [path] + ([preview_path(path)] if video and "pixels" in demo.keys() else [])
    for out in outputs:
        check_output(out, overwrite=overwrite, inputs=inputs, what="demo output")
    if path.suffix != ".pt" and path.exists() and not _is_demo_dir(path):
        raise FileExistsError(
            f"{str(path)!r} exists and is not a saved demo folder: a demo folder would "
            f"replace it and all it holds. Choose another output path (or NAME.pt for a "
            f"file).")
    meta = demo_meta(demo)
    if path.suffix == ".pt":
        tensors = {k: demo.get(k).contiguous() for k in _TENSOR_KEYS if k in demo.keys()}
        atomic_save({"format": DEMO_FORMAT, "tensors": tensors, "meta": meta}, path,
                    then="save the demo again")
    else:
        atomic_dir(path, lambda tmp: demo.memmap(tmp, num_threads=0, existsok=True),
                   then="save the demo again")
    if len(outputs) > 1:
        write_video(demo, outputs[1])
    return path


def _is_demo_dir(path: Path) -> bool:
    """Whether ``path`` is a folder :func:`save_demo` wrote (a TensorDict memmap of a
    demo's tensors)."""
    import json

    try:
        meta = json.loads((path / "meta.json").read_text())
    except (OSError, ValueError):
        return False
    return (isinstance(meta, dict) and meta.get("_type") == _TD_TYPE
            and "success" in meta and "index" in meta)


def preview_path(path: str | os.PathLike) -> Path:
    """Where :func:`save_demo` writes a demo's preview GIF: ``<stem>.preview.gif`` beside
    it (a name of its own, so that it is never a source video ``<stem>.gif``)."""
    path = Path(path)
    return path.with_name(f"{path.stem if path.suffix == '.pt' else path.name}.preview.gif")


# what a memory-mapped demo folder may hold: these tensors, of these dtypes
_DIR_DTYPES = {"state": (torch.float32, torch.float64), "pixels": (torch.uint8,),
               "success": (torch.bool,), "action": (torch.float32, torch.float64),
               "index": (torch.int64,)}
_TD_TYPE = "<class 'tensordict._td.TensorDict'>"


def _load_demo_dir(path: Path, hint: str) -> TensorDict:
    """A demo folder written by :func:`save_demo` (``TensorDict.memmap``), read without
    ``TensorDict.load_memmap``, which unpickles non-tensor entries (``*.pickle``) and
    imports the classes its JSON names: here only the demo's tensors (memory-mapped, of the
    dtypes above) and its JSON metadata values are read. Anything else in the folder, a
    pickle above all, is refused."""
    import json

    from tensordict import MemoryMappedTensor

    from orca_torch.fileio import UnsafeFileError

    def bad(why: str) -> ValueError:
        return ValueError(f"{str(path)!r} is not a readable memory-mapped orca_torch demo "
                          f"({why}); {hint}.")

    pickles = sorted(str(p.relative_to(path)) for p in path.rglob("*.pickle"))
    if pickles:
        raise UnsafeFileError(
            f"the demo folder {str(path)!r} holds pickled data ({pickles}), which would run "
            f"code when loaded: orca_torch demos hold tensors and JSON metadata only. "
            f"Collect or import the demo again (orca-torch demos collect / import)."
        )

    def read_meta(folder: Path) -> dict:
        try:
            meta = json.loads((folder / "meta.json").read_text())
        except (OSError, UnicodeDecodeError, json.JSONDecodeError) as err:
            raise bad(f"{folder / 'meta.json'}: {type(err).__name__}: {err}") from None
        if not isinstance(meta, dict):
            raise bad(f"{folder / 'meta.json'} is not a JSON object")
        return meta

    top = read_meta(path)
    if top.get("_type") != _TD_TYPE:
        raise bad(f"meta.json's _type is {top.get('_type')!r}, not a TensorDict")
    shape = top.get("shape")
    if not (isinstance(shape, list) and len(shape) == 1 and isinstance(shape[0], int)):
        raise bad(f"its batch size {shape!r} is not (N,)")
    entries: dict[str, torch.Tensor] = {}
    meta_values: dict[str, Any] = {}
    for key, entry in top.items():
        if key.startswith("_") or key in ("shape", "device"):
            continue
        if key == "meta":
            sub = read_meta(path / "meta")
            for name in sub:
                if name.startswith("_") or name in ("shape", "device"):
                    continue
                if not name.isidentifier() or not (path / "meta" / name).is_dir():
                    raise bad(f"its metadata entry {name!r} is not one of a saved demo")
                value = read_meta(path / "meta" / name).get("data")
                if not isinstance(value, _META_TYPES):
                    raise bad(f"its metadata {name!r} is {value!r}, not a str, number or "
                              f"bool")
                meta_values[name] = value
            continue
        if key not in _DIR_DTYPES or not isinstance(entry, dict):
            raise bad(f"it holds {key!r}, which is not one of a demo's tensors "
                      f"{list(_DIR_DTYPES)}")
        dtype = getattr(torch, str(entry.get("dtype", "")).removeprefix("torch."), None)
        dims = entry.get("shape")
        if dtype not in _DIR_DTYPES[key] or not (
                isinstance(dims, list) and all(isinstance(d, int) and d >= 0 for d in dims)):
            raise bad(f"{key!r} is recorded as {entry.get('dtype')!r} of shape {dims!r}, "
                      f"expected one of {[str(d) for d in _DIR_DTYPES[key]]}")
        file = path / f"{key}.memmap"
        want = math.prod(dims) * dtype.itemsize
        if not file.is_file() or file.stat().st_size != want:
            got = file.stat().st_size if file.is_file() else "missing"
            raise bad(f"{file.name} is {got} bytes, where {dims} of {dtype} take {want}")
        entries[key] = MemoryMappedTensor.from_filename(filename=file, dtype=dtype,
                                                        shape=torch.Size(dims))
    try:
        demo = TensorDict(entries, batch_size=shape)
    except (RuntimeError, ValueError) as err:
        raise bad(f"its tensors do not share the batch size {shape}: {err}") from None
    return set_demo_meta(demo, **meta_values)


def load_demo(path: str | os.PathLike) -> TensorDict:
    """Loads a demo written by :func:`save_demo` (``.pt`` file or memory-mapped directory)."""
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"no demo at {str(path)!r}")
    hint = (
        "collect it again (orca-torch demos collect --task TASK) or restore a good copy"
    )
    if path.is_dir():
        demo = _load_demo_dir(path, hint)
        check_demo(demo)
        return demo
    from orca_torch.fileio import load_torch_file

    payload = load_torch_file(path, "demo file", f"{hint[0].upper()}{hint[1:]}.")
    if not isinstance(payload, dict) or payload.get("format") != DEMO_FORMAT:
        raise ValueError(
            f"{str(path)!r} is not an orca_torch demo (expected a dict with format "
            f"{DEMO_FORMAT!r})"
        )
    tensors = payload.get("tensors")
    if (not isinstance(tensors, dict) or "success" not in tensors
            or ("state" not in tensors and "pixels" not in tensors)):
        raise ValueError(
            f"the demo file {str(path)!r} lacks its 'state' (or, for a video-only demo, "
            f"'pixels') or 'success' tensors; {hint}."
        )
    return make_demo(
        tensors.get("state"),
        success=tensors["success"],
        action=tensors.get("action"),
        pixels=tensors.get("pixels"),
        index=tensors.get("index"),
        meta=payload.get("meta", {}),
    )


# ------------------------------------------------------------------------------------------
# Looking at demos


def _frames(demo: TensorDictBase) -> np.ndarray:
    if "pixels" not in demo.keys():
        raise ValueError(
            "this demo has no frames (it was collected without pixels); collect it again "
            "with pixels=True (CLI: --pixels)"
        )
    return demo.get("pixels").cpu().numpy()


def write_video(
    demo: TensorDictBase, path: str | os.PathLike, *, fps: float | None = None
) -> Path:
    """Writes the demo's frames as a GIF (or MP4 when ``imageio-ffmpeg`` is installed)."""
    import imageio.v2 as imageio

    frames = _frames(demo)
    path = Path(path)
    fps = float(fps or demo_meta(demo).get("fps") or 20.0)
    # to a temporary of the same suffix (imageio picks the format by it), then renamed
    tmp = path.with_name(f".{path.stem}.{os.getpid()}.tmp{path.suffix}")
    try:
        if path.suffix == ".gif":
            imageio.mimsave(tmp, list(frames), duration=1000.0 / fps, loop=0)
        else:
            imageio.mimsave(tmp, list(frames), fps=fps)
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)
    return path


def write_strip(
    demo: TensorDictBase, path: str | os.PathLike, *, num_frames: int = 8
) -> Path:
    """Writes ``num_frames`` evenly spaced frames side by side as one image (PNG, ...)."""
    import imageio.v2 as imageio

    frames = _frames(demo)
    picks = np.unique(np.linspace(0, len(frames) - 1, num=max(1, num_frames)).round())
    strip = np.concatenate([frames[int(i)] for i in picks], axis=1)
    path = Path(path)
    imageio.imwrite(path, strip)
    return path
