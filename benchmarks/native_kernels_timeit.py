"""A quick timing of the C kernels, to compare two checkouts on one machine.

    python benchmarks/native_kernels_timeit.py                  # this checkout
    python benchmarks/native_kernels_timeit.py --root /tmp/old  # another one (its kernels
                                                                #  are built on first use)

Best-of-``--reps`` CPU time of one call (one thread by default: on a shared machine the CPU
time of a single thread is much steadier than the wall time of two), in ms, of: ORCA hard
forward on 256 x 100 x 100 float32 (the fast path; with lengths; float64), smooth forward
on 64 x 100 x 100, hard forward + backward, DTW and TemporalOT. Run the two checkouts in
turns, a few times each, and compare the best of each.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--root", type=Path, default=Path(__file__).resolve().parents[1])
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--reps", type=int, default=10)
    args = parser.parse_args(argv)
    sys.path.insert(0, str(args.root))
    import torch

    from orca_torch.functional import dtw_rewards, orca_rewards, temporal_ot_rewards

    torch.set_num_threads(args.threads)
    clock = time.thread_time if args.threads == 1 else time.perf_counter
    g = torch.Generator().manual_seed(0)
    c = torch.rand(256, 100, 100, generator=g) * 2
    n = torch.randint(50, 101, (256,), generator=g)
    t = torch.randint(50, 101, (256,), generator=g)
    c64, small = c.double(), c[:64].contiguous()

    def best(fn, reps):
        fn()
        out = float("inf")
        for _ in range(reps):
            t0 = clock()
            fn()
            out = min(out, clock() - t0)
        return 1e3 * out

    def forward_backward():
        x = c.clone().requires_grad_()
        orca_rewards(x, log=True).sum().backward()

    r = args.reps
    timings = {
        "orca_hard": best(lambda: orca_rewards(c), 2 * r),
        "orca_hard_lengths": best(lambda: orca_rewards(c, demo_lengths=n, learner_lengths=t),
                                  2 * r),
        "orca_hard_f64": best(lambda: orca_rewards(c64), 2 * r),
        "orca_smooth_64": best(lambda: orca_rewards(small, smooth=0.1), r),
        "orca_hard_fwd_bwd": best(forward_backward, r),
        "dtw": best(lambda: dtw_rewards(c), r),
        "temporal_ot_64": best(lambda: temporal_ot_rewards(small), max(2, r // 3)),
    }
    print(f"{args.root}: " + "  ".join(f"{k} {v:.2f}" for k, v in timings.items()))


if __name__ == "__main__":
    main()
