"""What transparent huge pages save on the native kernels' large fresh buffers.

A fresh CPU tensor of many MB is new memory from the OS: writing it takes a page fault per
4 KiB page. ``orca_torch.functional._native.empty_big`` advises such buffers (the hard and
smooth backward's gradient, the smooth checkpoints, the hard choices) onto 2 MiB pages.
This times, in one process each so that nothing is shared:

* filling a fresh ``(64, 500, 500)`` float32 tensor, plain and advised, and a reused one;
* ``orca_rewards(cost, log=True).sum().backward()`` at 64x500x500 (hard) and 256x100x100
  (smooth, gamma 0.1), with ``ORCA_TORCH_HUGEPAGES=1`` (the default) and ``=0``,
  interleaved over ``--repeats`` processes each.

    python -m benchmarks.huge_pages [--repeats 2] [--out benchmarks/results/huge_pages.json]

Stop other work on the machine first: the fault cost depends on the kernel and on what
else is touching memory.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
from pathlib import Path

ROWS = [("hard fwd+bwd", 64, 500, 500), ("smooth fwd+bwd", 256, 100, 100)]


def child() -> dict:
    import time

    import torch

    from benchmarks.kernel_targets import _fn, _time
    from orca_torch.functional import _native

    torch.set_num_threads(2)
    torch.manual_seed(0)
    out = {}
    shape = (64, 500, 500)

    def best_ms(fn, n=10):
        fn()
        runs = []
        for _ in range(3):
            t = time.perf_counter()
            for _ in range(n):
                fn()
            runs.append((time.perf_counter() - t) / n * 1e3)
        return min(runs)

    reused = torch.empty(shape)
    out["fill ms: fresh"] = best_ms(lambda: torch.empty(shape).fill_(1.0))
    out["fill ms: fresh, empty_big"] = best_ms(
        lambda: _native.empty_big(shape, torch.float32).fill_(1.0))
    out["fill ms: reused"] = best_ms(lambda: reused.fill_(1.0))
    for path, B, T, N in ROWS:
        inputs = [(torch.rand(B, T, N) * 2).requires_grad_(True) for _ in range(4)]
        out[f"{path} {B}x{T}x{N} us/rollout"] = _time(_fn(path), inputs, 0.3, 3) / B * 1e6
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--repeats", type=int, default=2)
    ap.add_argument("--out", default="benchmarks/results/huge_pages.json")
    ap.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.child:
        print(json.dumps(child()))
        return
    from benchmarks.machine import machine

    thp = Path("/sys/kernel/mm/transparent_hugepage/enabled")
    runs: dict[str, list[dict]] = {"1": [], "0": []}
    for _ in range(args.repeats):
        for flag in ("1", "0"):
            env = {**os.environ, "ORCA_TORCH_HUGEPAGES": flag}
            res = subprocess.run([sys.executable, "-m", "benchmarks.huge_pages", "--child"],
                                 env=env, capture_output=True, text=True, check=True)
            runs[flag].append(json.loads(res.stdout.strip().splitlines()[-1]))
    summary = {
        flag: {k: statistics.median(r[k] for r in rs) for k in rs[0]} for flag, rs in runs.items()
    }
    result = {
        "machine": machine(),
        "transparent_hugepage": thp.read_text().strip() if thp.exists() else None,
        "command": "python -m benchmarks.huge_pages " + " ".join(sys.argv[1:]),
        "median over repeats, ORCA_TORCH_HUGEPAGES=1": summary["1"],
        "median over repeats, ORCA_TORCH_HUGEPAGES=0": summary["0"],
        "runs": runs,
    }
    Path(args.out).write_text(json.dumps(result, indent=1) + "\n")
    for flag in ("1", "0"):
        print(f"ORCA_TORCH_HUGEPAGES={flag}")
        for k, v in summary[flag].items():
            print(f"  {k}: {v:.1f}")


if __name__ == "__main__":
    main()
