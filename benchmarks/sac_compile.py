"""Does torch.compile speed up a SAC update on this CPU?

The plain-torch SAC update of ``benchmarks/sac_update.py`` (``PlainSAC``: the agent's own
2x256 networks and hyperparameters, batch 256, fused Adam, one thread) is timed eager, then
with its losses compiled (forward and backward through AOTAutograd), then eager again.

    python -m benchmarks.sac_compile [--out benchmarks/results/sac_compile.json]

Issue 24 asks whether a compiled update could buy a protocol run 1.5x env steps per second.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import torch


def bench_ms(sac, inputs, n: int = 100) -> float:
    for _ in range(10):
        sac.update(*inputs)
    best = float("inf")
    for _ in range(3):
        t = time.perf_counter()
        for _ in range(n):
            sac.update(*inputs)
        best = min(best, (time.perf_counter() - t) / n * 1e3)
    return best


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--out", default="benchmarks/results/sac_compile.json")
    args = ap.parse_args()
    from benchmarks.machine import machine
    from benchmarks.sac_update import PlainSAC, make_agent, make_batch, plain_inputs

    torch.set_num_threads(1)
    sac = PlainSAC(make_agent(), {"fused": True})
    inputs = plain_inputs(make_batch(256))
    first = bench_ms(sac, inputs)
    eager_losses = sac.losses
    sac.losses = torch.compile(eager_losses)
    t = time.perf_counter()
    sac.update(*inputs)
    compile_s = time.perf_counter() - t
    compiled = bench_ms(sac, inputs)
    sac.losses = eager_losses
    again = bench_ms(sac, inputs)
    res = {"machine": machine(), "command": "python -m benchmarks.sac_compile "
           + " ".join(sys.argv[1:]), "eager_ms_before_and_after": [first, again],
           "compiled_ms": compiled, "compile_s": compile_s}
    print(f"eager {first:.2f} / {again:.2f} ms, compiled {compiled:.2f} ms "
          f"(compiling took {compile_s:.0f} s)")
    Path(args.out).write_text(json.dumps(res, indent=1) + "\n")


if __name__ == "__main__":
    main()
