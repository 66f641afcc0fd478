"""Issue 24's kernel targets: per-rollout speed-up of ORCA's public paths over the float64
loop reference, for the tuned build of this machine and for an AVX2 build (x86-64-v3).

Each build is timed in its own process (``ORCA_TORCH_MARCH`` and its own kernel cache), at
the given thread counts, through ``orca_rewards`` as a user calls it (value checks on):

* ``hard fwd``: probability rewards, no gradient;
* ``hard fwd+bwd``: log rewards, ``.sum().backward()`` to the cost;
* ``smooth fwd`` / ``smooth fwd+bwd``: gamma = 0.1, log rewards.

The reference is the float64 Python double loop of ``orca_torch/testing/reference.py``,
hard (``orca_reference``, the paper's code style: the issue's table is against it); the
smooth rows also give the speed-up over the smooth loop (``orca_log_reference``, slower).
Each round times the loop reference and then the row's path, one after the other in the same
process, and the row's speed-up is the median over rounds of the two's ratio: this machine's
speed drifts by up to 2x within minutes, which a reference timed once, minutes away from the
row, would turn into a false speed-up or slowdown. A time is the best of 3 batches of at
least ``--min-time`` seconds; every call gets one of 4 fresh cost tensors in turn.

    python -m benchmarks.kernel_targets [--builds native x86-64-v3] [--threads 1 2] \
        [--paths "smooth fwd 1x125x50" ...] [--out benchmarks/results/kernel_targets.json]

``--paths`` times only those rows (named as in the table: path and size), e.g. to give two
rows near their targets more rounds.
"""

from __future__ import annotations

import argparse
import json
import os
import shlex
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

# (path, B, T, N, target speed-up over the hard float64 loop)
TARGETS = [
    ("smooth fwd", 256, 100, 100, 300),
    ("smooth fwd+bwd", 256, 100, 100, 150),
    ("hard fwd+bwd", 64, 500, 500, 300),
    ("hard fwd", 1, 125, 50, 500),
    ("hard fwd+bwd", 1, 125, 50, 200),
    ("smooth fwd", 1, 125, 50, 200),
]
# context: the other rows of the table, and the floor of any autograd path: a
# trivial graph's (x * 2).sum().backward() on a cost of the same size
CONTEXT = [
    ("hard fwd", 256, 100, 100, None),
    ("hard fwd+bwd", 256, 100, 100, None),
    ("smooth fwd+bwd", 1, 125, 50, None),
    ("autograd floor", 1, 125, 50, None),
]
GAMMA = 0.1


def _fn(path: str):
    import torch  # noqa: F401

    from orca_torch.functional import orca_rewards

    smooth = GAMMA if path.startswith("smooth") else 0.0
    if path == "autograd floor":
        def run(cost):
            cost.grad = None
            (cost * 2).sum().backward()
            return cost.grad
    elif path.endswith("fwd+bwd"):
        def run(cost):
            cost.grad = None
            orca_rewards(cost, smooth=smooth, log=True).sum().backward()
            return cost.grad
    elif smooth:
        def run(cost):
            return orca_rewards(cost, smooth=smooth, log=True)
    else:
        def run(cost):
            return orca_rewards(cost)
    return run


def _time(fn, inputs, min_time: float, rounds: int) -> float:
    """Median over rounds of the best of 3 batches: seconds per call."""
    k = 0

    def call():
        nonlocal k
        fn(inputs[k % len(inputs)])
        k += 1

    from benchmarks.smooth_isa import timeit  # best of 3 batches of >= min_time, warmed up

    return statistics.median(timeit(call, min_time) for _ in range(rounds))


def _rows(paths: list[str] | None) -> list[tuple]:
    """TARGETS + CONTEXT, or the rows named in ``paths`` ("smooth fwd 1x125x50")."""
    rows = TARGETS + CONTEXT
    if not paths:
        return rows
    names = {f"{p} {B}x{T}x{N}": (p, B, T, N, t) for p, B, T, N, t in rows}
    unknown = [p for p in paths if p not in names]
    if unknown:
        raise SystemExit(f"unknown --paths {unknown}; expected some of {sorted(names)}")
    return [names[p] for p in paths]


def child(threads: list[int], min_time: float, rounds: int,
          paths: list[str] | None = None) -> dict:
    import torch

    from benchmarks.machine import machine
    from orca_torch.functional import _native

    if not _native.available():
        raise SystemExit(f"native kernels unavailable: {_native.unavailable_reason()}")
    torch.manual_seed(0)
    out = {"machine": machine(), "us_per_rollout": {}, "x_hard_loop": {}, "x_smooth_loop": {},
           "reference_us": {}}
    for th in threads:
        torch.set_num_threads(th)
        for path, B, T, N, _ in _rows(paths):
            grad = path.endswith("fwd+bwd") or path == "autograd floor"
            inputs = [(torch.rand(B, T, N) * 2).requires_grad_(grad) for _ in range(4)]
            refs = {"hard": _reference(T, N, False)}
            if "smooth" in path and T * N <= 125 * 100:
                refs["smooth"] = _reference(T, N, True)
            fn = _fn(path)
            us, ratios = [], {k: [] for k in refs}
            for _ in range(rounds):  # the reference and the path, side by side in time
                ref_s = {k: _time(f, c, min_time, 1) for k, (f, c) in refs.items()}
                s = _time(fn, inputs, min_time, 1) / B
                us.append(s * 1e6)
                for k in refs:
                    ratios[k].append(ref_s[k] / s)
                    out["reference_us"].setdefault(f"{k} {T}x{N}", []).append(ref_s[k] * 1e6)
            key = f"{path} {B}x{T}x{N} t{th}"
            out["us_per_rollout"][key] = statistics.median(us)
            out["x_hard_loop"][key] = statistics.median(ratios["hard"])
            if "smooth" in ratios:
                out["x_smooth_loop"][key] = statistics.median(ratios["smooth"])
    out["reference_us"] = {k: statistics.median(v) for k, v in out["reference_us"].items()}
    return out


def _reference(T: int, N: int, smooth: bool):
    """The float64 loop reference as (fn, inputs) for _time."""
    import numpy as np

    from orca_torch.testing.reference import orca_log_reference, orca_reference

    rng = np.random.default_rng(0)
    costs = [rng.random((T, N)) * 2 for _ in range(2)]
    if smooth:
        def fn(c):
            return orca_log_reference(c, 1.0, smooth=GAMMA)
    else:
        def fn(c):
            return orca_reference(c, 1.0)
    return fn, costs


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--builds", nargs="+", default=["native", "x86-64-v3"])
    ap.add_argument("--threads", nargs="+", type=int, default=[2])
    ap.add_argument("--rounds", type=int, default=5)
    ap.add_argument("--min-time", type=float, default=0.1)
    ap.add_argument("--paths", nargs="+", default=None,
                    help="only these rows, e.g. \"smooth fwd 1x125x50\" (default: all)")
    ap.add_argument("--out", default="benchmarks/results/kernel_targets.json")
    ap.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args()
    _rows(args.paths)  # unknown names: refused before anything runs
    if args.child:
        print(json.dumps(child(args.threads, args.min_time, args.rounds, args.paths)))
        return

    builds = {}
    root = Path(__file__).resolve().parents[1]
    for march in args.builds:
        env = dict(os.environ, ORCA_TORCH_MARCH=march,
                   ORCA_TORCH_CACHE=tempfile.mkdtemp(prefix=f"kt_{march}_"))
        proc = subprocess.run(
            [sys.executable, "-m", "benchmarks.kernel_targets", "--child", "--rounds",
             str(args.rounds), "--min-time", str(args.min_time),
             "--threads", *map(str, args.threads), *(["--paths", *args.paths] if args.paths
                                                     else [])],
            capture_output=True, text=True, env=env, cwd=root)
        if proc.returncode:
            raise SystemExit(f"build {march}: {proc.stderr[-2000:]}")
        builds[march] = json.loads(proc.stdout.strip().splitlines()[-1])

    rows, met = [], {}
    for march, res in builds.items():
        for th in args.threads:
            for path, B, T, N, target in _rows(args.paths):
                key = f"{path} {B}x{T}x{N} t{th}"
                us, x = res["us_per_rollout"][key], res["x_hard_loop"][key]
                sm = res["x_smooth_loop"].get(key)
                row = {"build": march, "threads": th, "path": path, "size": f"{B}x{T}x{N}",
                       "us_per_rollout": round(us, 3), "x_hard_loop": round(x, 1),
                       "x_smooth_loop": None if sm is None else round(sm, 1),
                       "target": target, "met": None if target is None else x >= target}
                rows.append(row)
                if target is not None:
                    met[f"{march} t{th} {path} {B}x{T}x{N}"] = row["met"]
    res = {
        "what": "us per rollout through orca_rewards (float32, value checks on), and the "
                "speed-up over the float64 loop reference (hard loop; smooth loop too for "
                "smooth rows); targets from issue 24",
        "command": "python -m benchmarks.kernel_targets " + " ".join(
            f"--{k.replace('_', '-')} "
            + (" ".join(shlex.quote(str(x)) for x in v) if isinstance(v, list) else str(v))
            for k, v in vars(args).items() if k not in ("out", "child") and v is not None),
        "reference_us": {m: {k: round(v, 1) for k, v in r["reference_us"].items()}
                         for m, r in builds.items()},
        "builds": {m: r["machine"] for m, r in builds.items()},
        "rows": rows,
        "targets_met": met,
    }
    Path(args.out).write_text(json.dumps(res, indent=1) + "\n")
    print(markdown(res))


def markdown(res: dict) -> str:
    m = next(iter(res["builds"].values()))
    lines = [f"CPU: {m['cpu']} ({', '.join(m['isa'])}), torch {m['torch']}; "
             f"`{res['command']}`", "",
             "| build | threads | path | size | us/rollout | x hard loop | x smooth loop | "
             "target | met |", "|---|---|---|---|---|---|---|---|---|"]
    for r in res["rows"]:
        sm = "" if r["x_smooth_loop"] is None else f"{r['x_smooth_loop']}x"
        tg = "" if r["target"] is None else f">= {r['target']}x"
        ok = "" if r["met"] is None else ("yes" if r["met"] else "**no**")
        lines.append(f"| {r['build']} | {r['threads']} | {r['path']} | {r['size']} | "
                     f"{r['us_per_rollout']:.3g} | {r['x_hard_loop']}x | {sm} | {tg} | {ok} |")
    return "\n".join(lines)


if __name__ == "__main__":
    main()
