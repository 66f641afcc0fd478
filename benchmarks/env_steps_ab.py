"""A/B of a protocol run's env steps per second at two revisions, the same settings.

Issue 24 asks for a protocol run's env steps per second up 1.5x "at the same settings".
This runs ``orca-torch train`` of each revision (exported with ``git archive`` as in
``benchmarks/kernel_ab.py``, each with its own kernel cache) with one set of flags, the
protocol's: state SAC ``--fast`` (2x256, batch 256), ``update_every=2``, one thread, ORCA
on door-close-v3. Setup, the 2000 random steps and the run's last evaluation cost the same
at any length, so each round runs every side twice, ``--steps`` ``lo`` and ``hi``, and takes
the difference: ``(wall(hi) - wall(lo)) / (hi - lo)`` is the cost of one learning env step
(collection, relabelling and its share of the updates). Evaluations are pushed past the end
(``--eval-every`` above ``hi``), so both lengths evaluate once, at the end.

This machine's speed drifts by up to 2x within minutes, so the sides alternate within each
round (AB, BA, ...) and the figure is the median over rounds of that round's ratio
``ms_A / ms_B`` (env steps per second of B over A: above 1, B is faster), beside its range.

    python -m benchmarks.env_steps_ab --a 3b3bcf2 --b HEAD [--rounds 4] [--lo 2500 --hi 6500] \
        [--out benchmarks/results/env_steps_ab.json]
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from benchmarks.kernel_ab import _export

FLAGS = ["--task", "door-close-v3", "--reward", "orca", "--fast", "--agent-opt",
         "update_every=2", "--threads", "1", "--eval-episodes", "1", "--no-progress",
         "--overwrite"]


def _env(tree: str, cache: str) -> dict:
    return dict(os.environ, ORCA_TORCH_CACHE=cache, PYTHONPATH=tree)


def _imported(tree: str, cache: str) -> str:
    """Where a child importing ``orca_torch`` with this side's path gets it from (checked to
    be the side's tree: an installed copy must not shadow it)."""
    proc = subprocess.run([sys.executable, "-P", "-c",
                           "import orca_torch; print(orca_torch.__file__)"],
                          capture_output=True, text=True, env=_env(tree, cache),
                          cwd=tempfile.gettempdir(), check=True)
    where = Path(proc.stdout.strip()).resolve()
    if where.parent != Path(tree).resolve() / "orca_torch":
        raise SystemExit(f"a child imported orca_torch from {where}, not from {tree}")
    return str(where)


def _train(tree: str, cache: str, steps: int, out: Path) -> tuple[float, dict]:
    """Wall seconds of one ``train`` run of ``steps`` steps, and its result.json."""
    cmd = [sys.executable, "-P", "-m", "orca_torch", "train", *FLAGS, "--steps", str(steps),
           "--eval-every", str(10 * steps), "--checkpoint-every", str(10 * steps),
           "--out", str(out)]
    t = time.perf_counter()
    proc = subprocess.run(cmd, capture_output=True, text=True, env=_env(tree, cache),
                          cwd=tempfile.gettempdir())
    wall = time.perf_counter() - t
    if proc.returncode:
        raise SystemExit(f"train of {tree} failed ({proc.returncode}): {proc.stderr[-2000:]}")
    return wall, json.loads((out / "result.json").read_text())


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--a", required=True, help="the baseline revision")
    ap.add_argument("--b", default="HEAD", help="the revision under test (default HEAD)")
    ap.add_argument("--rounds", type=int, default=4)
    ap.add_argument("--lo", type=int, default=2500, help="steps of the short run (> 2000)")
    ap.add_argument("--hi", type=int, default=6500, help="steps of the long run")
    ap.add_argument("--out", default=None, help="write the result JSON here")
    args = ap.parse_args(argv)
    if not 2000 < args.lo < args.hi:
        raise SystemExit(f"need 2000 < --lo < --hi (2000 random steps come first), got "
                         f"--lo {args.lo} --hi {args.hi}")
    if args.rounds < 1:
        raise SystemExit(f"--rounds must be >= 1, got {args.rounds}")
    from benchmarks.machine import machine

    try:
        from tqdm import tqdm
    except ImportError:  # the progress bar is optional
        def tqdm(x, **_):
            return x
    with tempfile.TemporaryDirectory(prefix="env_steps_ab_") as tmp:
        tmp = Path(tmp)
        sides = {}
        for key, rev in (("A", args.a), ("B", args.b)):
            tree, commit = _export(rev, tmp / f"src_{key}")
            cache = str(tmp / f"cache_{key}")
            sides[key] = {"rev": rev, "commit": commit, "tree": tree, "cache": cache,
                          "imported": _imported(tree, cache)}
            _train(tree, cache, args.lo, tmp / f"warm_{key}")  # builds the kernels first
        ms = {k: [] for k in sides}
        update_ms = {k: [] for k in sides}
        for r in tqdm(range(args.rounds), desc="env-step A/B rounds"):
            for key in ("AB" if r % 2 == 0 else "BA"):
                s = sides[key]
                lo, _ = _train(s["tree"], s["cache"], args.lo, tmp / f"run_{key}")
                hi, res = _train(s["tree"], s["cache"], args.hi, tmp / f"run_{key}")
                ms[key].append((hi - lo) / (args.hi - args.lo) * 1e3)
                if "update_ms" in res:
                    update_ms[key].append(res["update_ms"])
    ratios = [a / b for a, b in zip(ms["A"], ms["B"], strict=True)]
    res = {
        "what": "ms per learning env step of `orca-torch train` (FLAGS), from the wall time "
                "difference of --hi and --lo step runs; speed-up = median over rounds of "
                "ms_A / ms_B (above 1: B faster)",
        "command": f"python -m benchmarks.env_steps_ab --a {sides['A']['commit']} --b "
                   f"{sides['B']['commit']} --rounds {args.rounds} --lo {args.lo} "
                   f"--hi {args.hi}",
        "flags": FLAGS,
        "machine": machine(),
        "sides": {k: {n: s[n] for n in ("rev", "commit", "imported")} for k, s in sides.items()},
        "ms_per_step": ms,
        "update_ms_reported_by_run": update_ms,
        "speedup_B_over_A": round(statistics.median(ratios), 3),
        "speedup_range": [round(min(ratios), 3), round(max(ratios), 3)],
    }
    print(f"ms per learning env step: A {statistics.median(ms['A']):.2f}, B "
          f"{statistics.median(ms['B']):.2f}; B's env steps/s = {res['speedup_B_over_A']}x "
          f"A's (rounds {res['speedup_range'][0]}-{res['speedup_range'][1]})")
    if args.out:
        Path(args.out).write_text(json.dumps(res, indent=1) + "\n")
    return res


if __name__ == "__main__":
    main()
