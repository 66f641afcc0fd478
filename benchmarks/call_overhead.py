"""What one call into the C kernels costs through ctypes and through the C-API extension
(``_csrc/pycall.c``): the single rollout's hard forward entry, called directly with
prepared pointers (no tensor is made), on a 1x1 problem (the call alone, the kernel doing
next to nothing) and on 1x125x50 (the call with its kernel).

The two ways alternate within each round (the order flips by round) in one process, and
the figures are medians over rounds of the best of 3 batches of at least ``--min-time``
seconds, with the machine they ran on:

    python -m benchmarks.call_overhead [--rounds 9] [--min-time 0.05] \
        [--out benchmarks/results/call_overhead.json]
"""

from __future__ import annotations

import argparse
import json
import statistics
from pathlib import Path

SIZES = ((1, 1), (125, 50))


def measure(rounds: int, min_time: float) -> dict:
    import torch

    from benchmarks.machine import machine
    from benchmarks.smooth_isa import timeit
    from orca_torch.functional import _native

    if not _native.available():
        raise SystemExit(f"native kernels unavailable: {_native.unavailable_reason()}")
    calls = _native.info().calls
    if calls != "C-API":
        raise SystemExit(f"the C-API entry points are not in use here: {calls}")
    ways = {"ctypes": _native._load().orca_hard_fwd_one_f32, "C-API": _native._ONE32}
    out = {"what": "us per call of the float32 one-rollout hard forward entry, pointers "
                   "prepared; median over rounds of the best of 3 batches",
           "command": f"python -m benchmarks.call_overhead --rounds {rounds} --min-time "
                      f"{min_time}",
           "machine": machine(), "us": {}, "c_api_saves_us": {}}
    for T, N in SIZES:
        cost = torch.rand(T, N) * 2
        res = torch.empty(T)
        args = (cost.data_ptr(), T, N, -1.0, res.data_ptr(), True)
        times = {way: [] for way in ways}
        for r in range(rounds):
            for way in (list(ways) if r % 2 == 0 else list(ways)[::-1]):
                fn = ways[way]
                times[way].append(timeit(lambda fn=fn, args=args: fn(*args), min_time) * 1e6)
        key = f"1x{T}x{N}"
        out["us"][key] = {way: round(statistics.median(v), 3) for way, v in times.items()}
        out["c_api_saves_us"][key] = round(statistics.median(
            [a - b for a, b in zip(times["ctypes"], times["C-API"], strict=True)]), 3)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--rounds", type=int, default=9)
    ap.add_argument("--min-time", type=float, default=0.05)
    ap.add_argument("--out", default="benchmarks/results/call_overhead.json")
    args = ap.parse_args()
    res = measure(args.rounds, args.min_time)
    Path(args.out).write_text(json.dumps(res, indent=1) + "\n")
    print("| size | ctypes us | C-API us | C-API saves (median of rounds) |")
    print("|---|---|---|---|")
    for key, us in res["us"].items():
        print(f"| {key} | {us['ctypes']} | {us['C-API']} | {res['c_api_saves_us'][key]} |")


if __name__ == "__main__":
    main()
