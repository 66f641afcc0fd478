"""What the Python around one ORCA call costs: a single rollout's public call
(``orca_rewards(cost)`` of a ``(T, N)`` float32 cost, hard and ``smooth=0.1``) beside its
kernel alone (the one-rollout entry through ctypes, pointers prepared, no tensor made), on
a 1x1 problem (the kernel doing next to nothing) and on 1x125x50. The difference is what
the checks, the route and the result's allocation add to each call.

The ways alternate within each round (the order flips by round) in one process, and the
figures are medians over rounds of the best of 3 batches of at least ``--min-time``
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
GAMMA = 0.1
WAYS = ("hard kernel", "hard orca_rewards", "smooth kernel", "smooth orca_rewards")


def measure(rounds: int, min_time: float) -> dict:
    import torch

    from benchmarks.machine import machine
    from benchmarks.smooth_isa import timeit
    from orca_torch.functional import _native, orca_rewards

    if not _native.available():
        raise SystemExit(f"native kernels unavailable: {_native.unavailable_reason()}")
    lib = _native._load()
    out = {"what": "us per call of a float32 single rollout: the one-rollout kernel entry "
                   "through ctypes (pointers prepared) and the public orca_rewards call; "
                   "median over rounds of the best of 3 batches",
           "command": f"python -m benchmarks.call_overhead --rounds {rounds} --min-time "
                      f"{min_time}",
           "machine": machine(), "us": {}, "python_us": {}}
    for T, N in SIZES:
        cost = torch.rand(T, N) * 2
        res = torch.empty(T)
        p, q = cost.data_ptr(), res.data_ptr()
        hard = (lib.orca_hard_fwd_one_f32, (p, T, N, -1.0, q, True))
        smooth = (lib.orca_smooth_fwd_one_f32_small, (p, T, N, 1.0, GAMMA, q, True))
        ways = {
            "hard kernel": lambda k=hard: k[0](*k[1]),
            "hard orca_rewards": lambda c=cost: orca_rewards(c),
            "smooth kernel": lambda k=smooth: k[0](*k[1]),
            "smooth orca_rewards": lambda c=cost: orca_rewards(c, smooth=GAMMA),
        }
        times = {way: [] for way in WAYS}
        for r in range(rounds):
            for way in (WAYS if r % 2 == 0 else WAYS[::-1]):
                times[way].append(timeit(ways[way], min_time) * 1e6)
        key = f"1x{T}x{N}"
        out["us"][key] = {way: round(statistics.median(v), 3) for way, v in times.items()}
        out["python_us"][key] = {
            kind: round(statistics.median(
                [a - b for a, b in zip(times[f"{kind} orca_rewards"], times[f"{kind} kernel"],
                                       strict=True)]), 3)
            for kind in ("hard", "smooth")}
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--rounds", type=int, default=9)
    ap.add_argument("--min-time", type=float, default=0.05)
    ap.add_argument("--out", default="benchmarks/results/call_overhead.json")
    args = ap.parse_args()
    res = measure(args.rounds, args.min_time)
    Path(args.out).write_text(json.dumps(res, indent=1) + "\n")
    print("| size | hard kernel us | hard orca_rewards us | smooth kernel us | "
          "smooth orca_rewards us | Python around, hard / smooth (median of rounds) |")
    print("|---|---|---|---|---|---|")
    for key, us in res["us"].items():
        py = res["python_us"][key]
        print(f"| {key} | " + " | ".join(str(us[w]) for w in WAYS)
              + f" | {py['hard']} / {py['smooth']} |")


if __name__ == "__main__":
    main()
