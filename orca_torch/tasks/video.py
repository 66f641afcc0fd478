"""Demos from a video: an mp4 (or any format imageio reads), a GIF, or a folder of frames.

:func:`import_video` reads the frames with imageio, centre-crops each one to a square and
resizes it to ``size x size`` (the reward encoder's resolution, 224 for the paper's
ResNet-50), and returns a *video-only* Demo (see :mod:`orca_torch.tasks.demo`): ``"pixels"``
``(N, size, size, 3)`` uint8, no ``"state"``, ``"success"`` all False (a video carries no
success signal; the misalignment protocol's trimming then keeps the whole video), ``"index"``
``arange(N)``, and ``meta`` with ``task``, ``kind="video"``, ``source`` (the absolute path),
``fps``, ``source_fps``, ``source_frames``, ``source_width`` and ``source_height``.

Reading an mp4 needs an imageio video plugin (``pip install imageio[ffmpeg]`` or
``imageio[pyav]``); GIFs and PNG/JPEG frames need only Pillow.
"""

from __future__ import annotations

import math
import os
import re
import warnings
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from tensordict import TensorDict

from orca_torch.tasks.demo import make_demo

__all__ = ["FRAME_SUFFIXES", "ORIENTATIONS", "detect_orientation", "import_video", "read_frames",
           "reorient", "still_tail"]

FRAME_SUFFIXES = (".png", ".jpg", ".jpeg")
MIN_FRAMES = 2


def _natural_key(path: Path) -> list:
    """Sorts ``frame2.png`` before ``frame10.png`` (numbers compared as numbers)."""
    # ASCII digits only: \d and str.isdigit() take other scripts' digits, and int() of
    # a superscript fails
    return [int(part) if part.isascii() and part.isdigit() else part.lower()
            for part in re.split(r"([0-9]+)", path.name)]


def _as_rgb(frame: np.ndarray, where: str) -> np.ndarray:
    """An ``(H, W, 3)`` uint8 view of a frame imageio read (gray, RGBA, 16-bit, bool)."""
    frame = np.asarray(frame)
    if frame.ndim == 2:
        frame = frame[..., None]
    if frame.ndim != 3 or frame.shape[-1] not in (1, 2, 3, 4):
        raise ValueError(f"{where}: a frame of shape {frame.shape} is not an image "
                         f"(expected (H, W), (H, W, 3) or (H, W, 4))")
    if frame.shape[-1] in (1, 2):  # gray (with alpha)
        frame = np.repeat(frame[..., :1], 3, axis=-1)
    frame = frame[..., :3]  # RGBA: the alpha channel is dropped
    if frame.dtype == np.bool_:
        return frame.astype(np.uint8) * 255
    if frame.dtype == np.uint16:
        return (frame >> 8).astype(np.uint8)
    if frame.dtype != np.uint8:
        raise ValueError(f"{where}: frames of dtype {frame.dtype} are not supported (expected "
                         f"8- or 16-bit images)")
    return frame


def _square(frame: np.ndarray, size: int) -> torch.Tensor:
    """The centred largest square of ``frame``, resized to ``size x size`` (uint8)."""
    h, w = frame.shape[:2]
    side = min(h, w)
    top, left = (h - side) // 2, (w - side) // 2
    x = torch.from_numpy(np.ascontiguousarray(frame[top:top + side, left:left + side]))
    if side == size:
        return x
    x = x.permute(2, 0, 1)[None].float()
    x = F.interpolate(x, size=(size, size), mode="bilinear", align_corners=False,
                      antialias=True)
    return x[0].permute(1, 2, 0).round_().clamp_(0, 255).to(torch.uint8)


def _folder_frames(path: Path):
    files = sorted((p for p in path.iterdir()
                    if p.is_file() and p.suffix.lower() in FRAME_SUFFIXES), key=_natural_key)
    if not files:
        raise ValueError(
            f"the folder {str(path)!r} holds no frames: expected image files named in order "
            f"with the suffixes {list(FRAME_SUFFIXES)}"
        )
    import imageio.v3 as iio

    for file in files:
        try:
            with warnings.catch_warnings():  # imageio's deprecated plugins, tried in turn
                warnings.simplefilter("ignore", DeprecationWarning)
                frame = iio.imread(file)
        except Exception as err:
            raise ValueError(f"cannot read the frame {str(file)!r} ({type(err).__name__}: "
                             f"{_line(err)})") from None
        if frame.ndim == 4 and frame.shape[0] == 1:  # some readers give a batch of one
            frame = frame[0]
        yield str(file), frame, None


def _line(err: BaseException) -> str:
    return " ".join(str(err).split())[:400]


def _video_frames(path: Path):
    """``(where, frame, duration in s or None)`` of each frame of a video file."""
    import imageio.v3 as iio

    try:
        with warnings.catch_warnings():  # imageio's deprecated plugins, tried in turn
            warnings.simplefilter("ignore", DeprecationWarning)
            reader = iio.imopen(path, "r")
    except Exception as err:
        raise ValueError(
            f"cannot read {str(path)!r} as a video ({type(err).__name__}: {_line(err)}): it "
            f"is damaged or not a video, or imageio lacks the plugin for its format (an mp4 "
            f"needs pip install 'imageio[ffmpeg]')"
        ) from None
    with reader:
        try:
            meta = reader.metadata()
        except Exception:
            meta = {}
        try:
            rate = float(meta.get("fps") or 0.0)
        except (TypeError, ValueError):
            rate = 0.0
        rate = rate if math.isfinite(rate) and rate > 0 else None
        per_frame = rate is None and "duration" in meta  # Pillow (GIF, APNG): ms per frame
        i = -1
        try:
            for i, frame in enumerate(reader.iter()):
                duration = None if rate is None else 1.0 / rate
                if per_frame:
                    ms = reader.metadata(index=i).get("duration")
                    duration = float(ms) / 1000.0 if ms else None
                yield f"{path} (frame {i})", frame, duration
        except Exception as err:
            raise ValueError(f"cannot read {str(path)!r} as a video: frame {i + 1} fails "
                             f"({type(err).__name__}: {_line(err)})") from None


def read_frames(path: str | os.PathLike, *, size: int) -> tuple[torch.Tensor, dict]:
    """Every frame of a video file or frame folder, as ``(N, size, size, 3)`` uint8.

    Returns:
        ``(frames, info)``; ``info`` holds ``durations`` (seconds per frame, or None when
        the source has no timing), ``width`` and ``height`` (the source's frame size).

    Raises:
        FileNotFoundError: nothing at ``path``.
        ValueError: an unreadable file, a folder without frames, frames of different sizes.
    """
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"no video or frame folder at {str(path)!r}")
    source = _folder_frames(path) if path.is_dir() else _video_frames(path)
    frames, durations, first = [], [], None
    for where, raw, duration in source:
        rgb = _as_rgb(raw, where)
        if first is None:
            first = (where, rgb.shape[:2])
        elif rgb.shape[:2] != first[1]:
            (h0, w0), (h, w) = first[1], rgb.shape[:2]
            raise ValueError(
                f"frames of different sizes in {str(path)!r}: {where} is {w}x{h}, the first "
                f"({first[0]}) {w0}x{h0}; every frame of a demo must have one size"
            )
        frames.append(_square(rgb, size))
        durations.append(duration)
    if first is None:
        raise ValueError(f"{str(path)!r} holds no frames: a demo needs at least "
                         f"{MIN_FRAMES}")
    timed = all(d is not None and d > 0 for d in durations)
    h, w = first[1]
    return torch.stack(frames), {
        "durations": durations if timed else None, "width": int(w), "height": int(h),
    }


def resample_index(durations: list[float], fps: float) -> torch.Tensor:
    """The source frame shown at each tick of a ``fps`` clock over the video's duration
    (frames dropped or repeated), always ending with the last source frame.

    Example:
        >>> resample_index([0.1] * 6, 5.0).tolist()  # 10 fps -> 5 fps
        [0, 2, 4, 5]
    """
    starts = np.concatenate([[0.0], np.cumsum(durations)[:-1]])
    total = float(np.sum(durations))
    ticks = np.arange(0.0, total - 1e-9, 1.0 / fps)
    index = np.searchsorted(starts, ticks + 1e-9, side="right") - 1
    index = np.clip(index, 0, len(durations) - 1)
    if index[-1] != len(durations) - 1:
        index = np.append(index, len(durations) - 1)
    return torch.as_tensor(index, dtype=torch.int64)


#: how a recording's frames may be turned relative to the package's (upright) frames:
#: ``rotate180`` is what a raw render of Metaworld's upside-down cameras gives
ORIENTATIONS = ("upright", "rotate180", "flip-vertical", "flip-horizontal")


def reorient(frames: torch.Tensor, orientation: str) -> torch.Tensor:
    """``(N, H, W, 3)`` frames turned by ``orientation`` (its own inverse: applying it to
    frames recorded that way makes them upright)."""
    if orientation not in ORIENTATIONS:
        raise ValueError(f"orientation must be one of {ORIENTATIONS} or 'auto', got "
                         f"{orientation!r}.")
    dims = {"upright": (), "rotate180": (1, 2), "flip-vertical": (1,),
            "flip-horizontal": (2,)}[orientation]
    return frames.flip(dims).contiguous() if dims else frames


def _reference_frame(task: str, size: int) -> torch.Tensor:
    """One upright frame of ``task``'s scene at reset from its camera, as the package
    renders learner frames (the scene's layout: the table, the robot, the object)."""
    from orca_torch.tasks.registry import make_env

    env = make_env(task, seed=0, reward_size=size, time_feature=False)
    try:
        return env.reset().get("reward_pixels")
    finally:
        env.close()


def detect_orientation(frames: torch.Tensor, task: str, *, margin: float = 0.1) -> dict:
    """Which of :data:`ORIENTATIONS` makes a recording of ``task`` upright: its first frame
    (the scene at the start) is compared with a reference render of the task's scene
    (:func:`_reference_frame`), each way turned, by the correlation of their 32x32 gray
    images.

    Returns:
        ``{"orientation": best, "scores": {orientation: correlation}}``.

    Raises:
        ValueError: no orientation is ahead of the next by ``margin`` (a recording from
            another camera, or of another scene): pass the orientation explicitly.
    """
    ref = _reference_frame(task, 64)

    def gray(x: torch.Tensor) -> torch.Tensor:
        x = x.permute(2, 0, 1)[None].float()
        x = F.interpolate(x, size=(32, 32), mode="bilinear", antialias=True,
                          align_corners=False)[0].mean(0).flatten()
        return (x - x.mean()) / x.std().clamp(min=1e-6)

    target = gray(ref)
    scores = {o: float((gray(reorient(frames[:1], o)[0]) * target).mean())
              for o in ORIENTATIONS}
    ranked = sorted(scores, key=scores.get, reverse=True)
    if scores[ranked[0]] - scores[ranked[1]] < margin:
        raise ValueError(
            f"cannot tell how the video is turned: its first frame matches {task}'s scene "
            f"about as well {ranked[0]} ({scores[ranked[0]]:.2f}) as {ranked[1]} "
            f"({scores[ranked[1]]:.2f}); is it from the task's camera? Pass --orientation "
            f"(one of {list(ORIENTATIONS)}) to say it.")
    return {"orientation": ranked[0], "scores": {k: round(v, 3) for k, v in scores.items()}}


#: frames whose mean absolute difference from the last frame is at most this (of 255) are
#: "still": the scene no longer moves
STILL_LEVEL = 1.5


def still_tail(frames: torch.Tensor, level: float = STILL_LEVEL) -> int:
    """How many frames at the end of ``(N, H, W, 3)`` uint8 ``frames`` differ from the last
    frame by at most ``level`` (mean absolute difference, of 255), the last one included:
    the part of a recording after the scene stopped moving."""
    if frames.shape[0] == 0:
        return 0
    last = frames[-1].float()
    diff = (frames.float() - last).abs().mean(dim=(1, 2, 3))  # (N,)
    moving = torch.nonzero(diff > level).flatten()
    return int(frames.shape[0] - (int(moving[-1]) + 1 if moving.numel() else 0))


def import_video(
    path: str | os.PathLike, *, task: str, size: int = 224, fps: float | None = None,
    orientation: str = "upright", start: int | None = None, end: int | None = None,
    trim_static: bool = False,
) -> TensorDict:
    """A video-only Demo from a video file (mp4, GIF, ...) or a folder of frames.

    Args:
        path: a video file imageio reads, or a folder of PNG/JPEG frames taken in the
            order of their names (numbers in names compared as numbers: ``f2`` before
            ``f10``).
        task: the task the video shows (recorded in ``meta.task``; ``orca-torch train``
            refuses a demo of another task).
        size: frames are centre-cropped to a square and resized to ``size x size``.
        fps: the demo's frame rate. For a video with timing (mp4, GIF) its frames are
            resampled to it: the frame shown at each tick is kept (frames dropped or
            repeated), and the last frame always ends the demo. None keeps every frame.
            A folder of frames (or a GIF without frame durations) has no timing: its
            frames are kept one for one and ``fps`` is recorded as their rate.
        orientation: how the recording is turned (:data:`ORIENTATIONS`; it is turned
            upright), or ``"auto"``: detected by :func:`detect_orientation` against a
            render of the task (a raw render of Metaworld's ``corner`` camera is upside
            down: ``rotate180``). Recorded in ``meta.orientation``.
        start, end: keep the source frames ``[start, end)`` only (after resampling to
            ``fps``; Python slice bounds, negative from the end).
        trim_static: drop the still tail (:func:`still_tail`) but its first frame: the demo
            ends where the scene stopped moving (ORCA's last subgoal is its last frame).

    Returns:
        The Demo (see the module docstring): ``"pixels"``, ``"success"`` (all False),
        ``"index"``, ``meta``; no ``"state"``.

    Raises:
        FileNotFoundError: nothing at ``path``.
        ValueError: an unreadable video, a folder without frames, frames of different
            sizes, fewer than 2 frames, or a bad ``task``, ``size`` or ``fps``.
    """
    if not isinstance(task, str) or not task.strip():
        raise ValueError(f"task must be a non-empty string, got {task!r}")
    if isinstance(size, bool) or not isinstance(size, int) or size < 8:
        raise ValueError(f"size must be an int >= 8 pixels, got {size!r}")
    if fps is not None:
        if isinstance(fps, bool) or not isinstance(fps, (int, float)) or not (
            math.isfinite(fps) and fps > 0
        ):
            raise ValueError(f"fps must be None or a number > 0, got {fps!r}")
        fps = float(fps)
    path = Path(path)
    frames, info = read_frames(path, size=size)
    source_frames = frames.shape[0]
    if source_frames < MIN_FRAMES:
        raise ValueError(
            f"{str(path)!r} has {source_frames} frame; a demo needs at least {MIN_FRAMES} "
            f"(a start and a goal)"
        )
    detected = None
    if orientation == "auto":
        detected = detect_orientation(frames, task)
        orientation = detected["orientation"]
    frames = reorient(frames, orientation)
    durations = info["durations"]
    source_fps = None if durations is None else source_frames / float(sum(durations))
    if fps is not None and durations is not None:
        frames = frames[resample_index(durations, fps)]
    if start is not None or end is not None:
        for name, value in (("start", start), ("end", end)):
            if value is not None and (isinstance(value, bool) or not isinstance(value, int)):
                raise ValueError(f"{name} must be an int or None, got {value!r}")
        kept = frames[start:end]
        if kept.shape[0] < MIN_FRAMES:
            raise ValueError(
                f"start={start}, end={end} keep {kept.shape[0]} of the video's "
                f"{frames.shape[0]} frames; a demo needs at least {MIN_FRAMES}")
        frames = kept
    trimmed = 0
    if trim_static:
        trimmed = max(still_tail(frames) - 1, 0)
        if frames.shape[0] - trimmed < MIN_FRAMES:
            trimmed = frames.shape[0] - MIN_FRAMES
        frames = frames[: frames.shape[0] - trimmed]
    n = frames.shape[0]
    meta = {
        "task": task,
        "kind": "video",
        "source": str(path.resolve()),
        "fps": fps if fps is not None else (None if source_fps is None
                                            else round(source_fps, 6)),
        "source_fps": None if source_fps is None else round(source_fps, 6),
        "source_frames": int(source_frames),
        "source_width": info["width"],
        "source_height": info["height"],
        "orientation": orientation,
        "orientation_detected": detected is not None,
        "start": start, "end": end, "trimmed_still_frames": trimmed if trim_static else None,
    }
    return make_demo(None, success=torch.zeros(n, dtype=torch.bool), pixels=frames,
                     meta=meta)
