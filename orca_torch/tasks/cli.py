"""``orca-torch demos``: collect, import, misalign and look at demonstrations.

    orca-torch demos collect --task door-open-v3 [--pixels] [--seeds 0 1 2] [--out demos/]
    orca-torch demos import video.mp4 --task door-open-v3 [--out demos/x.pt] [--fps 20]
    orca-torch demos misalign demos/door-open-v3_seed0.pt --speed fast --level 3 --seed 0
    orca-torch demos show demos/door-open-v3_seed0.pt [--out strip.png]
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path


def _usage(message: str):
    from orca_torch.errors import UsageError

    return UsageError(message)


def _short(values: list, edge: int = 12) -> str:
    if len(values) <= 2 * edge:
        return str(values)
    return f"{values[:edge]} ... {values[-edge:]} ({len(values)} entries)"


def _collect(args: argparse.Namespace) -> int:
    from tqdm.auto import tqdm

    from orca_torch.tasks.demo import demo_meta, save_demo
    from orca_torch.tasks.registry import collect_demo, task_names

    if args.task != "all" and args.task not in task_names():
        raise _usage(f"--task: unknown task {args.task!r}; expected 'all' or one of "
                     f"{task_names()}")
    if any(seed < 0 for seed in args.seeds):
        raise _usage(f"--seeds must be >= 0, got {args.seeds}")
    if args.size < 8:
        raise _usage(f"--size must be >= 8 pixels, got {args.size}")
    if not args.shadows and not args.pixels:
        raise _usage("--no-shadows is about rendering frames: add --pixels or drop it")
    tasks = task_names() if args.task == "all" else [args.task]
    out = Path(args.out)
    jobs = [(task, seed) for task in tasks for seed in args.seeds]
    targets = {job: out / f"{job[0]}_seed{job[1]}{args.format}" for job in jobs}
    for target in targets.values():  # all refused before any is collected
        _check_new(target, args.overwrite, video=args.pixels)
    for task, seed in tqdm(jobs, desc="demos", disable=len(jobs) == 1):
        start = time.perf_counter()
        demo = collect_demo(
            task, seed=seed, pixels=args.pixels, size=args.size, progress=True,
            **({} if args.shadows else {"shadows": False})
        )
        path = save_demo(demo, targets[task, seed], overwrite=args.overwrite)
        success = demo.get("success")
        first = int(success.float().argmax())
        horizon = demo_meta(demo).get("horizon")
        ended = (f", ended once success had held {demo.batch_size[0] - 1 - first} steps (the "
                 f"protocol's trim; horizon {horizon})"
                 if horizon and demo.batch_size[0] - 1 < horizon and bool(success[-1]) else "")
        tqdm.write(
            f"{path}: {demo.batch_size[0]} frames, first success at frame {first}{ended}, "
            f"{time.perf_counter() - start:.1f} s{_preview_note(path, demo)}"
        )
    return 0


def _check_new(target: Path, overwrite: bool, *, video: bool, inputs=()) -> None:
    """Refuses an output (and its preview GIF) that exists without --overwrite, or that is
    an input, before anything slow or any write."""
    from orca_torch.fileio import check_output
    from orca_torch.tasks.demo import preview_path

    for path in [target] + ([preview_path(target)] if video else []):
        try:
            check_output(path, overwrite=overwrite, inputs=inputs, what="demo output")
        except FileExistsError as err:
            raise _usage(str(err)) from None


def _preview_note(path: Path, demo) -> str:
    from orca_torch.tasks.demo import preview_path

    return f" (preview: {preview_path(path)})" if "pixels" in demo.keys() else ""


def _check_name(value: str, flag: str) -> str:
    """A task (or label) used in a file name: a plain name, never a path."""
    from orca_torch.fileio import check_name

    try:
        return check_name(value, flag)
    except ValueError as err:
        raise _usage(str(err)) from None


def _import(args: argparse.Namespace) -> int:
    from orca_torch.tasks.demo import demo_meta, save_demo
    from orca_torch.tasks.registry import task_names
    from orca_torch.tasks.video import import_video

    if not args.task.strip():
        raise _usage("--task must name the task the video shows")
    _check_name(args.task, "--task")
    if args.size < 8:
        raise _usage(f"--size must be >= 8 pixels, got {args.size}")
    if args.fps is not None and not args.fps > 0:
        raise _usage(f"--fps must be > 0, got {args.fps}")
    src = Path(args.video)
    target = Path(args.out) if args.out else Path("demos") / f"{args.task}_{src.stem}.pt"
    _check_new(target, args.overwrite, video=args.preview, inputs=[src])
    orientation = args.orientation
    if orientation == "auto" and args.task not in task_names():
        print(f"note: {args.task!r} is not one of this package's tasks, so the video's "
              f"orientation is not checked against a render of it: taken as upright "
              f"(--orientation to say otherwise)")
        orientation = "upright"
    print(f"reading {src}" + (" and rendering the task once to check which way up it is"
                              if orientation == "auto" else ""), flush=True)
    demo = import_video(args.video, task=args.task, size=args.size, fps=args.fps,
                        orientation=orientation, start=args.start, end=args.end,
                        trim_static=args.trim_static)
    save_demo(demo, target, video=args.preview, overwrite=args.overwrite, inputs=[src])
    meta = demo_meta(demo)
    rate = f"{meta['source_fps']:g} fps" if meta.get("source_fps") else "no frame rate"
    fps = f", {meta['fps']:g} fps" if meta.get("fps") else ""
    print(f"{target}: {demo.batch_size[0]} frames of {args.size}x{args.size}{fps} from {src} "
          f"({meta['source_frames']} frames of {meta['source_width']}x"
          f"{meta['source_height']}, {rate}); a video-only demo (no states), "
          f"{meta['orientation']}{' (detected)' if meta['orientation_detected'] else ''}"
          + (f"; {meta['trimmed_still_frames']} still frames dropped from the end"
             if meta.get("trimmed_still_frames") else "")
          + (_preview_note(target, demo) if args.preview else ""))
    if args.task not in task_names():
        print(f"note: {args.task!r} is not one of this package's tasks ({len(task_names())}: "
              f"orca-torch train --task needs one of them)")
    return 0


def _misalign(args: argparse.Namespace) -> int:
    from orca_torch.tasks.demo import load_demo, save_demo
    from orca_torch.tasks.misalign import misalign, pause

    if not 1 <= args.level <= 5:
        raise _usage(f"--level must be 1-5, got {args.level}")
    if args.sections < 1:
        raise _usage(f"--sections must be >= 1, got {args.sections}")
    if args.num_changed is not None and not 1 <= args.num_changed <= args.sections:
        raise _usage(f"--num-changed must be 1-{args.sections} (--sections), got "
                     f"{args.num_changed}")
    if args.pause_length < 1:
        raise _usage(f"--pause-length must be >= 1, got {args.pause_length}")
    src = Path(args.path)
    if args.pause_at is not None:
        suffix = f"pause{args.pause_at}x{args.pause_length}"
    else:
        suffix = f"{args.speed}{args.level}_s{args.seed}"
    target = Path(args.out) if args.out else src.with_name(f"{src.stem}_{suffix}.pt")
    _check_new(target, args.overwrite, video=False, inputs=[src])
    demo = load_demo(args.path)
    if args.pause_at is not None:
        out = pause(demo, at=args.pause_at, length=args.pause_length)
    else:
        out = misalign(
            demo, speed=args.speed, level=args.level, sections=args.sections,
            num_changed=args.num_changed, seed=args.seed,
        )
    save_demo(out, target, video=False, overwrite=args.overwrite, inputs=[src])
    print(f"{target}: {demo.batch_size[0]} -> {out.batch_size[0]} frames, "
          f"index map {_short(out.get('index').tolist())}")
    return 0


def _show(args: argparse.Namespace) -> int:
    from orca_torch.fileio import check_output
    from orca_torch.tasks.demo import (
        demo_meta,
        load_demo,
        preview_path,
        write_strip,
        write_video,
    )

    if args.frames < 1:
        raise _usage(f"--frames must be >= 1, got {args.frames}")
    demo = load_demo(args.path)
    meta = demo_meta(demo)
    print(", ".join(f"{k}={v}" for k, v in meta.items()))
    states = (f"state dim {demo.get('state').shape[-1]}" if "state" in demo.keys()
              else "no states (a video-only demo)")
    print(f"{demo.batch_size[0]} frames, {states}, "
          f"success at {demo.get('success').nonzero().flatten().tolist()[:3]}...")
    if "pixels" in demo.keys():
        from orca_torch.tasks.video import still_tail

        still = still_tail(demo.get("pixels"))
        print(f"{still} frame{'s' if still != 1 else ''} still at the end (no longer differing "
              f"from the last" + (": 'demos import --trim-static' drops such a tail)"
                                  if still > 1 else ")"))
    src = Path(args.path)
    if "pixels" not in demo.keys():
        target = Path(args.out) if args.out else src.with_name(f"{src.stem}_states.png")
        try:
            check_output(target, overwrite=args.overwrite, inputs=[src], what="output")
        except FileExistsError as err:
            raise _usage(str(err)) from None
        if target.suffix in (".gif", ".mp4"):
            raise _usage(
                f"--out {target}: the demo has no frames (collected without --pixels), so "
                f"there is no video to write: collect it again with 'orca-torch demos collect "
                f"--pixels', or pass --out NAME.png for a plot of its states over time"
            )
        try:
            import matplotlib  # noqa: F401
        except ImportError:
            raise _usage(
                "the demo has no frames (collected without --pixels) and matplotlib, which "
                "plots its states instead, is not installed: pip install matplotlib, or "
                "collect the demo again with 'orca-torch demos collect --pixels'"
            ) from None
        plot_states(demo, target)
        print(f"no frames stored (collected without --pixels): wrote a plot of the states "
              f"over time to {target}")
        return 0
    target = Path(args.out) if args.out else preview_path(src)
    try:
        check_output(target, overwrite=args.overwrite, inputs=[src], what="output")
    except FileExistsError as err:
        raise _usage(str(err)) from None
    if target.suffix in (".gif", ".mp4"):
        write_video(demo, target)
    else:
        write_strip(demo, target, num_frames=args.frames)
    print(f"wrote {target}")
    return 0


def _state_groups(demo) -> list[tuple[str, slice]]:
    """The state entries to plot: Metaworld's hand, gripper and object positions by name;
    for other demos the first 12 entries."""
    from orca_torch.tasks.demo import demo_meta

    dim = demo.get("state").shape[-1]
    if demo_meta(demo).get("suite") == "metaworld" and dim >= 7:
        return [("hand xyz", slice(0, 3)), ("gripper", slice(3, 4)),
                ("object xyz", slice(4, 7))]
    return [(f"state[0:{min(dim, 12)}]", slice(0, min(dim, 12)))]


def plot_states(demo, path) -> Path:
    """A demo's states against its frames (one panel per group of :func:`_state_groups`),
    its successful frames shaded: what ``demos show`` draws of a demo without frames."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    from orca_torch.tasks.demo import demo_meta

    state = demo.get("state").float().cpu().numpy()
    success = demo.get("success").reshape(-1).cpu().numpy()
    groups = _state_groups(demo)
    fig, axes = plt.subplots(len(groups), 1, figsize=(8, 2.2 * len(groups) + 0.6),
                             sharex=True, squeeze=False)
    for ax, (title, sl) in zip(axes[:, 0], groups, strict=True):
        values = state[:, sl]
        for j in range(values.shape[1]):
            label = "xyz"[j] if title.endswith("xyz") else f"[{sl.start + j}]"
            ax.plot(values[:, j], label=label, lw=1)
        ax.fill_between(np.arange(len(success)), 0, 1, where=success, step="mid",
                        transform=ax.get_xaxis_transform(), color="green", alpha=0.12, lw=0)
        ax.set_ylabel(title)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7, loc="upper right", ncol=min(values.shape[1], 6))
    axes[-1, 0].set_xlabel("demo frame (green: success)")
    meta = demo_meta(demo)
    fig.suptitle(f"{meta.get('task', 'demo')} ({meta.get('kind', '?')}): {len(state)} frames, "
                 f"states only")
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


def register(subparsers) -> None:
    """Adds ``demos`` (with ``collect`` / ``import`` / ``misalign`` / ``show``) to the CLI."""
    parser = subparsers.add_parser(
        "demos", help="collect, import, misalign and look at demonstrations",
        description="Collect expert demos or import one from a video, misalign them, look at "
                    "them.",
    )
    sub = parser.add_subparsers(dest="demos_command", metavar="ACTION")
    parser.set_defaults(func=lambda args: parser.print_help() or 0)

    collect = sub.add_parser("collect", help="collect expert demos with the scripted policy")
    collect.add_argument("--task", required=True,
                         help="a task name (e.g. door-open-v3, humanoid-arms-up-down) or 'all'")
    collect.add_argument("--seeds", type=int, nargs="+", default=[0], help="scene seeds")
    collect.add_argument("--pixels", action="store_true", help="render frames (slow on CPU)")
    collect.add_argument("--size", type=int, default=224, help="frame size in pixels")
    collect.add_argument("--no-shadows", dest="shadows", action="store_false",
                         help="with --pixels: render without shadows and reflections (for "
                              "'train --no-shadows'; about 4.6x faster)")
    collect.add_argument("--out", default="demos", help="output folder")
    collect.add_argument("--format", choices=[".pt", ""], default=".pt",
                         help="'.pt' file, or '' for a memory-mapped TensorDict folder")
    collect.add_argument("--overwrite", action="store_true",
                         help="replace demo files that exist (refused otherwise)")
    collect.set_defaults(func=_collect)

    imp = sub.add_parser(
        "import", help="make a video-only demo (frames, no states) from a video",
        description="Reads an mp4 (needs imageio[ffmpeg]), a GIF or a folder of PNG/JPEG "
                    "frames (in the order of their names), centre-crops and resizes the "
                    "frames to --size, and saves a demo of them without states: for rewards "
                    "from pixels (ResNetEncoder). Its success flags are all False.",
    )
    imp.add_argument("video", help="a video file, or a folder of frames")
    imp.add_argument("--task", required=True, help="the task the video shows")
    imp.add_argument("--out", default=None,
                     help="output demo path (default: demos/TASK_NAME.pt, NAME the video's)")
    imp.add_argument("--fps", type=float, default=None,
                     help="resample a timed video (mp4, GIF) to this frame rate (the last "
                          "frame kept); for a folder, the frames' rate (default: every frame)")
    imp.add_argument("--size", type=int, default=224,
                     help="frame size in pixels (224: the ResNet-50 encoder's)")
    from orca_torch.tasks.video import ORIENTATIONS

    imp.add_argument("--orientation", choices=("auto", *ORIENTATIONS), default="auto",
                     help="how the recording is turned (it is turned upright): auto "
                          "(default) compares its first frame with a render of the task; a "
                          "raw render of Metaworld's corner camera is rotate180")
    imp.add_argument("--start", type=int, default=None,
                     help="first frame to keep (after --fps; negative: from the end)")
    imp.add_argument("--end", type=int, default=None,
                     help="keep the frames before this one (after --fps)")
    imp.add_argument("--trim-static", action="store_true",
                     help="drop the still tail (frames that no longer differ from the last) "
                          "but its first frame: the demo ends where the scene stopped")
    imp.add_argument("--preview", action="store_true",
                     help="also write a preview GIF of the frames beside the demo "
                          "(NAME.preview.gif; tens of seconds for a long video)")
    imp.add_argument("--overwrite", action="store_true",
                     help="replace a demo file that exists (the source video is never "
                          "written over)")
    imp.set_defaults(func=_import)

    mis = sub.add_parser("misalign", help="make a temporally misaligned copy of a demo")
    mis.add_argument("path", help="a demo saved by 'demos collect' or 'demos import'")
    mis.add_argument("--speed", choices=["fast", "slow", "mixed"], default="fast")
    mis.add_argument("--level", type=int, default=1, help="1..5: every 2*level-th frame "
                     "(fast) or level extra copies of each frame (slow)")
    mis.add_argument("--sections", type=int, default=5)
    mis.add_argument("--num-changed", type=int, default=None,
                     help="sections to change (default: random 1..sections)")
    mis.add_argument("--seed", type=int, default=0)
    mis.add_argument("--pause-at", type=int, default=None,
                     help="instead of misaligning, hold this frame (see --pause-length)")
    mis.add_argument("--pause-length", type=int, default=10)
    mis.add_argument("--out", default=None, help="output path (default: beside the input)")
    mis.add_argument("--overwrite", action="store_true",
                     help="replace a demo file that exists (never the input)")
    mis.set_defaults(func=_misalign)

    show = sub.add_parser("show", help="write a GIF (or a strip image) of a demo; a plot of "
                                       "its states for a demo without frames")
    show.add_argument("path")
    show.add_argument("--out", default=None,
                      help="a .gif/.mp4 for a video, .png/.jpg for a strip of frames (default "
                           "NAME.preview.gif beside the demo); a demo without frames (collected "
                           "without --pixels): a .png plot of its states over time (default "
                           "NAME_states.png)")
    show.add_argument("--frames", type=int, default=8, help="frames in a strip image")
    show.add_argument("--overwrite", action="store_true",
                      help="replace an output file that exists")
    show.set_defaults(func=_show)
