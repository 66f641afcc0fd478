"""A run's demos as its reward reads them: loaded from files (checked to be of the task and,
for a frame reward, drawn as the run draws its frames) or collected from the scripted expert,
then misaligned. The training loop builds its demos here; so can a user's own loop."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch
from tensordict import TensorDictBase

__all__ = ["DemoFrames", "resize_demo_frames", "run_demos"]


@dataclass(frozen=True)
class DemoFrames:
    """How a frame reward's frames are drawn; a demo's frames must be drawn the same way.

    Attributes:
        size: the reward's frame size (square).
        render_size: what the envs render at; their frames are resized to ``size``.
        shadows: whether the scene casts shadows.
        lite_render: whether the scene is drawn with simplified meshes.
    """

    size: int
    render_size: int
    shadows: bool = True
    lite_render: bool = False


def resize_demo_frames(demo: TensorDictBase, size: int) -> TensorDictBase:
    """A demo whose ``"pixels"`` are resized to ``size`` as the envs resize theirs."""
    from orca_torch.tasks._gym import resize_frame

    frames = demo.get("pixels").numpy()
    out = demo.clone()
    out.set("pixels", torch.from_numpy(np.stack([resize_frame(f, size) for f in frames])))
    return out


def _check_drawn_alike(demo: TensorDictBase, path: str, task: str, frames: DemoFrames | None
                       ) -> None:
    """Refuses a demo file of another task, or (frame rewards) one whose frames were drawn
    otherwise than the run draws its own: the reward would compare two kinds of picture."""
    from orca_torch.tasks.demo import demo_meta
    from orca_torch.tasks.registry import task_camera

    meta = demo_meta(demo)
    shadows = meta.get("shadows")
    camera, expected = meta.get("camera"), task_camera(task)
    if frames is not None and camera is not None and expected is not None and (
            camera != expected):
        raise ValueError(
            f"--demo {path} was rendered from camera {camera!r} and the learner's frames "
            f"come from {task}'s camera {expected!r}: the reward would compare two "
            f"views. Collect the demo from the task's camera.")
    if frames is not None and shadows is not None and bool(shadows) != frames.shadows:
        raise ValueError(
            f"--demo {path} was rendered {'with' if shadows else 'without'} shadows and "
            f"this run renders {'with' if frames.shadows else 'without'}: the reward would "
            f"compare differently lit frames. "
            + ("Drop --no-shadows." if shadows else "Add --no-shadows."))
    lite = bool(meta.get("lite_render", False))
    if frames is not None and "pixels" in demo.keys() and shadows is not None and (
            lite != frames.lite_render):
        raise ValueError(
            f"--demo {path} was rendered {'with' if lite else 'without'} --lite-render "
            f"and this run renders {'with' if frames.lite_render else 'without'}: the reward "
            f"would compare differently drawn frames. "
            + ("Add --lite-render." if lite else "Drop --lite-render."))
    recorded = meta.get("task")
    if recorded is not None and recorded != task:
        raise ValueError(f"--demo {path} was recorded on task {recorded!r}, not --task {task!r}.")


def run_demos(task: str, paths: Sequence[str] = (), *, frames: DemoFrames | None = None,
              num: int = 1, seed: int = 1000,
              misalignment: tuple[str, int] | None = None) -> list[TensorDictBase]:
    """A run's demos of ``task``.

    Args:
        paths: demo files (``orca-torch demos collect`` / ``import``); none: ``num`` demos of
            the scripted expert, seeded ``seed``, ``seed + 1``, ...
        frames: for a frame reward, how the run draws its frames: every demo then needs
            frames (a video-only demo is enough), drawn alike, at ``frames.size`` (others
            are resized as the envs resize theirs); collected demos render them. None: a
            state reward, which needs the demos' states.
        misalignment: ``(speed, level)`` of :func:`~orca_torch.tasks.misalign`, each demo
            with seed ``seed + i``; None keeps them as recorded.

    Raises:
        ValueError: a demo file of another task, without what the reward reads, or drawn
            otherwise (each message names the file and the fix).
    """
    from orca_torch.tasks.demo import check_demo, load_demo
    from orca_torch.tasks.misalign import misalign
    from orca_torch.tasks.registry import collect_demo, task_spec

    demos = []
    for path in paths:
        demo = load_demo(path)
        # a state reward refuses a video-only demo, saying so
        check_demo(demo, states=frames is None, what=f"--demo {path}")
        if frames is not None and "pixels" not in demo.keys():
            raise ValueError(f"--demo {path} has no frames ('pixels'), which --reward-input "
                             f"pixels compares: collect it with frames (orca-torch demos "
                             f"collect --pixels) or import a video (orca-torch demos import).")
        _check_drawn_alike(demo, path, task, frames)
        if frames is not None and tuple(demo.get("pixels").shape[1:3]) != (frames.size,) * 2:
            # frames of another size are resized as the envs resize theirs (the encoder
            # would resize them too, with a different chain of filters)
            demo = resize_demo_frames(demo, frames.size)
        demos.append(demo)
    if not demos:
        kw: dict = {"pixels": False}
        if frames is not None:
            # rendered as the learner's reward frames are: at the envs' render size, then
            # resized to the reward's
            kw = {"pixels": True, "size": frames.render_size}
            if not frames.shadows:  # (Humanoid tasks take no shadows option)
                kw["shadows"] = False
            if frames.lite_render:
                kw["lite_render"] = True
        demos = [collect_demo(task, seed=seed + i, **kw) for i in range(num)]
        if frames is not None and frames.render_size != frames.size:
            demos = [resize_demo_frames(d, frames.size) for d in demos]
    for path, demo in zip(paths or ["(collected)"] * len(demos), demos, strict=True):
        if "state" in demo.keys():
            task_spec(task).check_states(demo.get("state"), f"the states of demo {path}")
    if misalignment is not None:
        speed, level = misalignment
        demos = [misalign(d, speed=speed, level=level, seed=seed + i)
                 for i, d in enumerate(demos)]
    return demos
