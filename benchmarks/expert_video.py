"""Writes the video a user would record of a task's scripted expert: an mp4 of the expert's
episode (until it has held success for 10% of the horizon), rendered from the task's camera
as Metaworld renders it, i.e. upside down for its ``corner`` cameras (``--as-rendered``,
the default) or the right way up (``--upright``). ``orca-torch demos import`` then makes
the demo of it (its orientation detected).

    python benchmarks/expert_video.py --task door-close-v3 --out demos/door-close-v3.mp4 \
        --size 224 --no-shadows --lite-render [--seed 1000] [--fps 20]
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def write_expert_video(task: str, out: Path, *, size: int = 224, seed: int = 1000,
                       shadows: bool = True, lite_render: bool = False,
                       as_rendered: bool = True, fps: float | None = None) -> dict:
    import imageio.v2 as imageio

    from orca_torch.fileio import check_output
    from orca_torch.tasks import collect_demo, demo_meta
    from orca_torch.tasks._render import camera_is_upside_down
    from orca_torch.tasks.metaworld import get_task, make_gym_env
    from orca_torch.tasks.video import reorient

    check_output(out, overwrite=False, what="video")
    kw = {"shadows": False} if not shadows else {}
    if lite_render:
        kw["lite_render"] = True
    demo = collect_demo(task, seed=seed, pixels=True, size=size, **kw)
    frames = demo.get("pixels")
    env = make_gym_env(task, seed=seed)
    env.reset()
    camera = get_task(task).camera
    upside_down = camera_is_upside_down(env.unwrapped.model, env.unwrapped.data, camera)
    env.close()
    if as_rendered and upside_down:  # the package turns such cameras upright; a raw render
        frames = reorient(frames, "rotate180")  # does not
    rate = float(fps or demo_meta(demo)["fps"])
    out.parent.mkdir(parents=True, exist_ok=True)
    imageio.mimsave(out, list(frames.numpy()), fps=rate, macro_block_size=16, quality=8)
    return {"task": task, "frames": int(frames.shape[0]), "fps": rate, "size": size,
            "seed": seed, "camera": camera, "upside_down": upside_down,
            "as_rendered": as_rendered, "path": str(out)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--task", required=True)
    ap.add_argument("--out", required=True, type=Path)
    ap.add_argument("--size", type=int, default=224)
    ap.add_argument("--seed", type=int, default=1000, help="the demo's scene seed")
    ap.add_argument("--fps", type=float, default=None, help="default: the env's frame rate")
    ap.add_argument("--no-shadows", dest="shadows", action="store_false")
    ap.add_argument("--lite-render", action="store_true")
    ap.add_argument("--upright", dest="as_rendered", action="store_false",
                    help="write the frames the right way up (default: as Metaworld renders)")
    args = ap.parse_args()
    print(write_expert_video(args.task, args.out, size=args.size, seed=args.seed,
                             shadows=args.shadows, lite_render=args.lite_render,
                             as_rendered=args.as_rendered, fps=args.fps))


if __name__ == "__main__":
    main()
