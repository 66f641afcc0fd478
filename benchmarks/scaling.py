"""How each method's cost grows with T, N and B: fitted log-log slopes, and where it stops
being linear.

    python benchmarks/scaling.py --out benchmarks/results/scaling_cpu.json
    python benchmarks/scaling.py --device cuda --out benchmarks/results/scaling_cuda.json
    python benchmarks/scaling.py --methods orca-native dtw --dims T   # a subset

For each method and each dim (the other two fixed at B=16, T=N=100), the time of a
call on fresh random costs (float32, values in [0, 2); see :func:`time_call`) is taken along
a geometric sweep, and
a line is fitted to ``log time`` against ``log size``. An O(B T N) method has slope 1 in
each dim once it is past its fixed per-call overhead (slope ~0 while overhead dominates).
Reported per (method, dim): the slope over all points, the slope over the last three
points (the asymptotic rate), the size from which every step's local slope stays within
[0.75, 1.3] ("linear from"), and the first step whose local slope exceeds 1.3 ("super-linear
at": typically the working set leaving a cache level).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

FIXED = {"B": 16, "T": 100, "N": 100}
SWEEPS = {
    "T": [25, 50, 100, 200, 400, 800, 1600],
    "N": [25, 50, 100, 200, 400, 800, 1600],
    "B": [1, 4, 16, 64, 256, 1024],
}
LINEAR = (0.75, 1.3)


# ------------------------------------------------------------------------ pure helpers
def fit_slope(xs, ys) -> float:
    """Least-squares slope of ``log y`` against ``log x``."""
    lx, ly = np.log(np.asarray(xs, float)), np.log(np.asarray(ys, float))
    if len(lx) < 2 or np.ptp(lx) == 0:
        return math.nan
    return float(np.polyfit(lx, ly, 1)[0])


def local_slopes(xs, ys) -> list[float]:
    """Slope between each pair of consecutive points (log-log)."""
    return [
        math.log(ys[i + 1] / ys[i]) / math.log(xs[i + 1] / xs[i]) for i in range(len(xs) - 1)
    ]


def linear_from(xs, ys, band: tuple[float, float] = LINEAR) -> int | None:
    """Smallest x from which every later local slope lies in ``band``; None if none does."""
    sl = local_slopes(xs, ys)
    start = None
    for i in range(len(sl) - 1, -1, -1):
        if band[0] <= sl[i] <= band[1]:
            start = xs[i]
        else:
            break
    return start


def superlinear_at(xs, ys, limit: float = LINEAR[1]) -> int | None:
    """The end point of the first step whose local slope exceeds ``limit``; None if none."""
    for i, s in enumerate(local_slopes(xs, ys)):
        if s > limit:
            return xs[i + 1]
    return None


def summarize(xs, ys) -> dict:
    return {
        "slope": fit_slope(xs, ys),
        "slope_last3": fit_slope(xs[-3:], ys[-3:]),
        "local_slopes": local_slopes(xs, ys),
        "linear_from": linear_from(xs, ys),
        "superlinear_at": superlinear_at(xs, ys),
    }


# ------------------------------------------------------------------------ timing
def method_fns(device: str) -> dict:
    import torch  # noqa: F401

    from orca_torch.functional import _native, get_reward_fn, orca_rewards, reward_fn_names

    fns = {}
    if device == "cpu" and _native.available():
        fns["orca-native"] = lambda c: orca_rewards(c, backend="native")
    fns["orca-torch"] = lambda c: orca_rewards(c, backend="torch")
    for name in reward_fn_names():
        if name != "orca":
            fns[name] = get_reward_fn(name)
    return fns


def time_call(fn, make, device: str, repeats: int = 7, budget_s: float = 2.0,
              sample_s: float = 0.005) -> float:
    """Seconds per call of ``fn`` on fresh inputs from ``make()``: the fastest sample.

    The minimum, not the median, as ``timeit`` advises: on a shared machine interference
    only ever adds time, and a slope fitted to medians follows the neighbours' load.

    One warm-up call first. A sample times a loop over ``k`` inputs made beforehand (``k``
    chosen so that a sample lasts about ``sample_s``; 1 for slow calls) and divides by ``k``,
    so that microsecond calls are not lost in the timer's and the scheduler's noise.
    """
    import torch

    def sync():
        if device == "cuda":
            torch.cuda.synchronize()

    x = make()
    sync()
    t0 = time.perf_counter()
    fn(x)
    sync()
    first = time.perf_counter() - t0
    k = int(min(50, max(1, math.ceil(sample_s / max(first, 1e-9)))))
    n = max(1, min(repeats, int(budget_s / max(first * k, 1e-9))))
    samples = []
    for _ in range(n):
        xs = [make() for _ in range(k)]
        sync()
        t0 = time.perf_counter()
        for x in xs:
            fn(x)
        sync()
        samples.append((time.perf_counter() - t0) / k)
    return float(np.min(samples))


def sweep(name: str, fn, dim: str, device: str, max_elements: float) -> dict:
    import torch

    xs, ys = [], []
    for v in SWEEPS[dim]:
        size = {**FIXED, dim: v}
        B, T, N = size["B"], size["T"], size["N"]
        if B * T * N > max_elements:
            break
        g = torch.Generator().manual_seed(v)

        def make(B=B, T=T, N=N, g=g):
            return (2 * torch.rand(B, T, N, generator=g)).to(device)

        xs.append(v)
        ys.append(time_call(fn, make, device))
    return {"method": name, "dim": dim, "x": xs, "seconds": ys, **summarize(xs, ys)}


def markdown(rows: list[dict]) -> str:
    lines = ["| method | dim | sizes | slope (all) | slope (last 3) | linear from | "
             "super-linear at | local slopes |", "|---|---|---|---|---|---|---|---|"]
    for r in rows:
        if len(r["x"]) < 2:
            continue
        loc = " ".join(f"{s:.2f}" for s in r["local_slopes"])
        lines.append(
            f"| {r['method']} | {r['dim']} | {r['x'][0]}..{r['x'][-1]} | {r['slope']:.2f} | "
            f"{r['slope_last3']:.2f} | {r['linear_from'] or '-'} | "
            f"{r['superlinear_at'] or '-'} | {loc} |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    import torch

    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--device", default="cpu")
    p.add_argument("--methods", nargs="*", default=None,
                   help="default: every method except ot (which runs Sinkhorn to "
                        "convergence, seconds per call)")
    p.add_argument("--dims", nargs="*", default=list(SWEEPS))
    p.add_argument("--max-elements", type=float, default=16 * 1600 * 100,
                   help="largest B*T*N timed (default 2.56M cost entries)")
    p.add_argument("--threads", type=int, default=None,
                   help="torch threads (default: torch's). On a loaded machine use 1: with "
                        "2+ threads every op over ~32k elements waits for a descheduled "
                        "OpenMP thread, adding whole scheduler quanta (4-12 ms) per call")
    p.add_argument("--out", default=None)
    args = p.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    if args.device == "cuda" and not torch.cuda.is_available():
        sys.exit("CUDA is not available")
    fns = method_fns(args.device)
    names = args.methods or [m for m in fns if m != "ot"]
    rows = []
    for name in names:
        for dim in args.dims:
            row = sweep(name, fns[name], dim, args.device, args.max_elements)
            rows.append(row)
            print(f"{name} {dim}: slope {row['slope']:.2f}", file=sys.stderr)
    table = markdown(rows)
    print(table)
    if args.out:
        out = Path(args.out)
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(json.dumps({"device": args.device, "fixed": FIXED,
                                   "threads": torch.get_num_threads(), "rows": rows}, indent=1))
        out.with_suffix(".md").write_text(table + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
