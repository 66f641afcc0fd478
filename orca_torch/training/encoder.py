"""``orca-torch encoder``: train a frame encoder on a task's own frames, and look at one.

    orca-torch encoder train --task door-close-v3 --demo demos/door-close.pt --out enc.pt
    orca-torch encoder show enc.pt

Training frames are the demo video's and those of non-expert episodes rendered from the
task's camera (:func:`~orca_torch.tasks.frames.explore_frames`), with the render settings
of the runs that will use the encoder (``--size``, ``--no-shadows``, ``--lite-render``);
the objective uses no simulator state, action, reward or success
(:func:`~orca_torch.frame_cnn.train_frame_encoder`). The file records the architecture,
the frame size, camera and render settings, and the SHA-256 of the training frames; a run
that loads it checks them against its own (:func:`check_encoder_fits`).
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch

__all__ = ["EXPLORE_SEED", "check_encoder_fits", "register", "train_task_encoder"]

#: the exploration episodes' scene seeds start here: away from the training runs' seeds
#: (0...), the demos' (1000...) and the evaluations' (seed + 1_000_003)
EXPLORE_SEED = 5000


def _demo_frames(task: str, demo_path: str | None, size: int, *, shadows: bool,
                 lite_render: bool, demo_seed: int) -> tuple[torch.Tensor, dict[str, Any]]:
    """The demo's frames at ``size`` and a record of where they came from."""
    from orca_torch.tasks import collect_demo, demo_meta, load_demo
    from orca_torch.tasks._gym import resize_frame

    if demo_path is None:  # the scripted expert's demo itself (its only frames used)
        kw: dict[str, Any] = {"shadows": False} if not shadows else {}
        if lite_render:
            kw["lite_render"] = True
        demo = collect_demo(task, seed=demo_seed, pixels=True, size=size, **kw)
        source = {"demo": f"collected (scripted expert, seed {demo_seed})"}
    else:
        demo = load_demo(demo_path)
        if "pixels" not in demo.keys():
            raise ValueError(f"--demo {demo_path} has no frames: collect it with --pixels or "
                             f"import a video (orca-torch demos import).")
        meta = demo_meta(demo)
        if meta.get("task") not in (None, task):
            raise ValueError(f"--demo {demo_path} shows task {meta['task']!r}, not {task!r}.")
        source = {"demo": str(Path(demo_path).resolve()), "demo_kind": meta.get("kind")}
    frames = demo.get("pixels")
    if tuple(frames.shape[1:3]) != (size, size):
        frames = torch.from_numpy(np.stack([resize_frame(f, size) for f in frames.numpy()]))
    return frames, source


def train_task_encoder(
    task: str,
    out: str | Path,
    *,
    demo: str | None = None,
    demo_seed: int = 1000,
    episodes: int = 24,
    policy: str = "mixed",
    size: int = 64,
    shadows: bool = True,
    lite_render: bool = False,
    episode_end: str = "task",
    objective: str = "episode",
    steps: int = 1500,
    seed: int = 0,
    overwrite: bool = False,
    progress: bool = True,
    log=print,
):
    """Trains and saves a :class:`~orca_torch.frame_cnn.TrainedFrameEncoder` for ``task``.

    Args:
        task: the task.
        out: the encoder file.
        demo: a demo file with frames (a video imported by ``demos import``); None: the
            scripted expert's demo of scene ``demo_seed`` is rendered.
        episodes: exploration episodes (scene seeds ``EXPLORE_SEED + seed * 1000 + i``).
        policy: their policy (:data:`~orca_torch.tasks.frames.POLICIES`).
        size, shadows, lite_render: the frames' size and render settings (the runs'
            ``--reward-size``, ``--no-shadows``, ``--lite-render``).
        episode_end: when the exploration episodes end, as the runs' ``--episode-end``
            (``task``, ``fall`` or ``horizon``; Humanoid tasks).
        objective, steps, seed: see :func:`~orca_torch.frame_cnn.train_frame_encoder`.
        overwrite: replace an existing ``out``.
        progress: progress bars.
        log: where the lines saying what it does go.

    Returns:
        The encoder.
    """
    from orca_torch.fileio import check_output
    from orca_torch.frame_cnn import train_frame_encoder
    from orca_torch.tasks import task_names
    from orca_torch.tasks.frames import explore_frames
    from orca_torch.tasks.registry import task_camera

    if task not in task_names():
        raise ValueError(f"--task: unknown task {task!r}; expected one of {task_names()}.")
    from orca_torch.tasks import task_spec
    from orca_torch.training.config import ends_on_fall

    fall = ends_on_fall(episode_end)
    try:
        task_spec(task, ends_on_fall=fall)  # a fall rule on Metaworld: refused
    except ValueError as err:
        raise ValueError(f"--episode-end {episode_end}: {err}") from None
    out = check_output(out, overwrite=overwrite, inputs=[demo] if demo else (),
                       what="encoder file")
    t0 = time.perf_counter()
    log(f"{task}: the demo's frames at {size}x{size}"
        + (" (rendering the scripted expert's demo)" if demo is None else f" from {demo}"))
    demo_frames, source = _demo_frames(task, demo, size, shadows=shadows,
                                       lite_render=lite_render, demo_seed=demo_seed)
    seeds = [EXPLORE_SEED + seed * 1000 + i for i in range(episodes)]
    log(f"{task}: rendering {episodes} episodes of a {policy} random policy "
        f"(scene seeds {seeds[0]}-{seeds[-1]}; software rendering, about 5 s each)")
    explored = explore_frames(task, seeds=seeds, size=size, policy=policy, shadows=shadows,
                              lite_render=lite_render, ends_on_fall=fall,
                              progress=progress)
    render_s = time.perf_counter() - t0
    log(f"{task}: training on {1 + episodes} episodes ({demo_frames.shape[0]} demo frames, "
        f"{sum(e.shape[0] for e in explored)} explored), objective {objective!r}, "
        f"{steps} steps")
    meta = {
        "task": task, "camera": task_camera(task),
        "render": {"size": size, "shadows": bool(shadows), "lite_render": bool(lite_render)},
        "data": {**source, "policy": policy, "explore_seeds": [seeds[0], seeds[-1]],
                 "episode_end": episode_end,
                 "render_seconds": round(render_s, 1)},
    }
    enc = train_frame_encoder([demo_frames, *explored], size=size, objective=objective,
                              steps=steps, seed=seed, meta=meta, progress=progress)
    enc.save(out)
    t = enc.meta["train"]
    log(f"wrote {out}: loss {t['loss_first']:.3f} -> {t['loss_last']:.3f}, "
        f"{t['seconds']:.0f} s training, {time.perf_counter() - t0:.0f} s in all")
    return enc


def check_encoder_fits(meta: dict[str, Any], *, task: str, size: int, shadows: bool,
                       lite_render: bool, where: str) -> None:
    """Raises ``ValueError`` naming every way a trained encoder's record (``meta``) differs
    from the run that would use it, and the flags that make them agree."""
    from orca_torch.tasks.registry import task_camera

    render = meta.get("render", {})
    wrong = []
    if meta.get("task") != task:
        wrong.append(f"it was trained on {meta.get('task')!r}'s frames, this run is {task!r} "
                     f"(train one for {task}: orca-torch encoder train --task {task})")
    camera = task_camera(task)
    if meta.get("camera") != camera:
        wrong.append(f"its frames came from camera {meta.get('camera')!r}, this run's from "
                     f"{camera!r}")
    if render.get("size") != size:
        wrong.append(f"it was trained on {render.get('size')} px frames, this run renders "
                     f"{size} px ones (pass --reward-size {render.get('size')})")
    if render.get("shadows") != shadows:
        wrong.append("it was trained on frames " + ("with" if render.get("shadows") else
                     "without") + " shadows (" + ("drop" if render.get("shadows") else "add")
                     + " --no-shadows)")
    if bool(render.get("lite_render")) != lite_render:
        lite = bool(render.get("lite_render"))
        wrong.append(f"it was trained on frames rendered {'with' if lite else 'without'} "
                     f"--lite-render ({'add' if lite else 'drop'} --lite-render)")
    if wrong:
        raise ValueError(f"{where} does not fit this run: " + "; ".join(wrong) + ".")


def _train(args: argparse.Namespace) -> int:
    from orca_torch.errors import UsageError

    if args.threads:
        torch.set_num_threads(args.threads)
    for name in ("episodes", "steps", "size"):
        if getattr(args, name) < 1:
            raise UsageError(f"--{name} must be >= 1, got {getattr(args, name)}")
    if args.size < 32 or args.size % 16:
        raise UsageError(f"--size must be a multiple of 16 and at least 32, got {args.size}")
    try:
        train_task_encoder(
            args.task, args.out, demo=args.demo, demo_seed=args.demo_seed,
            episodes=args.episodes, policy=args.policy, size=args.size, shadows=args.shadows,
            lite_render=args.lite_render, episode_end=args.episode_end,
            objective=args.objective, steps=args.steps,
            seed=args.seed, overwrite=args.overwrite, progress=not args.no_progress,
        )
    except (FileExistsError, ValueError) as err:
        if isinstance(err, FileExistsError) or "unknown task" in str(err) or str(
                err).startswith("--episode-end"):
            raise UsageError(str(err)) from None
        raise
    return 0


def _show(args: argparse.Namespace) -> int:
    import json

    from orca_torch.frame_cnn import load_trained_encoder

    enc = load_trained_encoder(args.path)
    print(json.dumps(enc.meta, indent=1))
    return 0


def register(subparsers) -> None:
    """Adds ``encoder`` (``train``, ``show``) to the CLI."""
    from orca_torch.frame_cnn import OBJECTIVES
    from orca_torch.tasks.frames import POLICIES
    from orca_torch.training.config import EPISODE_ENDS

    parser = subparsers.add_parser(
        "encoder", help="train a frame encoder on a task's own frames",
        description="Train a small frame encoder on a task's frames (the demo video and "
                    "random-policy episodes; no state, action, reward or success in its "
                    "loss), for --reward-input pixels --encoder FILE.")
    sub = parser.add_subparsers(dest="encoder_command", metavar="ACTION")
    parser.set_defaults(func=lambda args: parser.print_help() or 0)
    t = sub.add_parser("train", help="train an encoder and save it",
                       description=__doc__.split("\n\n")[2])
    t.add_argument("--task", required=True)
    t.add_argument("--out", required=True, help="the encoder file to write")
    t.add_argument("--demo", default=None, metavar="PATH",
                   help="a demo with frames (e.g. a video from 'demos import'); default: "
                        "render the scripted expert's demo of --demo-seed")
    t.add_argument("--demo-seed", type=int, default=1000)
    t.add_argument("--episodes", type=int, default=24,
                   help="random-policy episodes rendered for training (about 5 s each)")
    t.add_argument("--policy", choices=POLICIES, default="mixed",
                   help="their policy: uniform random actions, sticky ones (held a few "
                        "steps), or both in turn")
    t.add_argument("--size", type=int, default=64,
                   help="frame size (the runs' --reward-size; a multiple of 16)")
    t.add_argument("--no-shadows", dest="shadows", action="store_false",
                   help="render without shadows (the runs' --no-shadows)")
    t.add_argument("--lite-render", action="store_true",
                   help="render simplified meshes without antialiasing (the runs' "
                        "--lite-render)")
    t.add_argument("--episode-end", choices=tuple(EPISODE_ENDS), default="task",
                   help="when the exploration episodes end (the runs' --episode-end; "
                        "Humanoid tasks)")
    t.add_argument("--objective", choices=OBJECTIVES, default="episode",
                   help="negatives of the time-contrastive loss: the anchor's own episode "
                        "(default) or the whole batch")
    t.add_argument("--steps", type=int, default=1500, help="optimisation steps")
    t.add_argument("--seed", type=int, default=0)
    t.add_argument("--threads", type=int, default=None, help="torch threads")
    t.add_argument("--overwrite", action="store_true", help="replace an existing --out")
    t.add_argument("--no-progress", action="store_true", help="hide the progress bars")
    t.set_defaults(func=_train)
    s = sub.add_parser("show", help="print what an encoder file records")
    s.add_argument("path")
    s.set_defaults(func=_show)
