"""What a Metaworld step with its frame costs on this machine, by render setting: shadows on,
``--no-shadows``, and ``--no-shadows --lite-render``, at one frame size; and a step with no
frame. Median over rounds of ms per agent step (action repeat 2, one render), each setting in
its own process, the settings interleaved by round.

    python benchmarks/render_cost.py [--task door-close-v3] [--size 64] [--rounds 5] \
        [--out benchmarks/results/render_cost.json]
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchmarks.machine import machine  # noqa: E402

SETTINGS = {
    "no frame": {},
    "shadows": {"pixels": True},
    "no shadows": {"pixels": True, "shadows": False},
    "no shadows, lite render": {"pixels": True, "shadows": False, "lite_render": True},
}

_CHILD = """
import json, sys, time
import numpy as np
from orca_torch.tasks.metaworld import make_gym_env
kw = json.loads(sys.argv[1]); size = int(sys.argv[2]); task = sys.argv[3]; steps = int(sys.argv[4])
env = make_gym_env(task, seed=0, size=size, **kw)
obs, _ = env.reset()
if len(sys.argv) > 5:  # the reset frame, to compare render settings
    np.save(sys.argv[5], obs["pixels"])
action = np.zeros(env.action_space.shape, np.float32)
for _ in range(5):
    env.step(action)
t = time.perf_counter()
for _ in range(steps):
    env.step(action)
print(json.dumps((time.perf_counter() - t) / steps * 1e3))
env.close()
"""


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--task", default="door-close-v3")
    ap.add_argument("--size", type=int, default=64)
    ap.add_argument("--rounds", type=int, default=5)
    ap.add_argument("--steps", type=int, default=100, help="steps a round (below the horizon)")
    ap.add_argument("--out", type=Path, default=None)
    args = ap.parse_args()
    import tempfile

    import numpy as np

    times: dict[str, list[float]] = {name: [] for name in SETTINGS}
    frames_dir = Path(tempfile.mkdtemp())
    for r in range(args.rounds):
        for i, (name, kw) in enumerate(SETTINGS.items()):
            extra = [str(frames_dir / f"{i}.npy")] if r == 0 and kw else []
            proc = subprocess.run([sys.executable, "-c", _CHILD, json.dumps(kw), str(args.size),
                                   args.task, str(args.steps), *extra], capture_output=True,
                                  text=True, check=True)
            times[name].append(json.loads(proc.stdout.strip().splitlines()[-1]))
    # how far each setting's reset frame is from the full render's (shadows on) and from the
    # one without shadows: mean absolute difference, and the share of pixels more than 30 off
    frames = {name: np.load(frames_dir / f"{i}.npy").astype(int)
              for i, name in enumerate(SETTINGS) if (frames_dir / f"{i}.npy").exists()}
    diffs = {f"{a} vs {b}": {"mean_abs": round(float(np.abs(frames[a] - frames[b]).mean()), 2),
                             "share_over_30": round(float((np.abs(frames[a] - frames[b]).max(-1)
                                                           > 30).mean()), 4)}
             for a, b in (("no shadows", "shadows"), ("no shadows, lite render", "no shadows"))}
    result = {"machine": machine(), "command": " ".join(sys.argv), "task": args.task,
              "size": args.size, "ms_per_step": {
                  name: {"median": round(statistics.median(v), 2),
                         "rounds": [round(x, 2) for x in v]} for name, v in times.items()},
              "frame_differences": diffs}
    text = json.dumps(result, indent=1)
    print(text)
    if args.out is not None:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(text + "\n")


if __name__ == "__main__":
    main()
