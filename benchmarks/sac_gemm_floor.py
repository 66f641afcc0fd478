"""The matrix-multiply floor of one SAC update: what no update code can go below.

A state SAC update of the protocol's agent (``fast``: 2x256 MLPs, batch 256, twin critics
and their targets, actor and temperature) runs these matrix products: both critics forward
and backward on the batch, both target critics and the actor forward on the next states,
and the actor loss (the actor forward and backward through both critics on its own
actions). This times exactly those products, shape by shape, as plain ``a @ b`` on the given
threads: the update's cost if everything else (elementwise ops, autograd, the optimiser,
TensorDict) were free. Beside it, the same run times a protocol run's env steps and its
update at one thread (a protocol run's setting) through ``benchmarks/sac_budget.py``'s
``measure``, so all figures come from one machine state.

    python -m benchmarks.sac_gemm_floor [--threads 1 2] \
        [--out benchmarks/results/sac_gemm_floor.json]

Issue 24 asks for a protocol run's env steps per second up 1.5x at the same settings: with
an update every 2 env steps that needs ``update_ms <= 2 * (step_ms / 1.5 - collect_ms)``;
compare that with the floor printed here.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path


def sac_gemms(batch: int = 256, hidden: int = 256, obs: int = 39, act: int = 4
              ) -> list[tuple[int, int, int]]:
    """``(m, k, n)`` of every ``(m, k) @ (k, n)`` product of one update."""
    shapes: list[tuple[int, int, int]] = []

    def mlp(i: int, o: int, *, backward: bool, grad_to_input: bool = False) -> None:
        dims = [i, hidden, hidden, o]
        for k in range(3):
            shapes.append((batch, dims[k], dims[k + 1]))  # forward
            if backward:
                if k > 0 or grad_to_input:
                    shapes.append((batch, dims[k + 1], dims[k]))  # gradient of the input
                shapes.append((dims[k + 1], batch, dims[k]))  # gradient of the weight

    for _ in range(2):
        mlp(obs + act, 1, backward=True)  # the critic loss
        mlp(obs + act, 1, backward=False)  # the target critics
    mlp(obs, 2 * act, backward=False)  # the actor on the next states (the target)
    mlp(obs, 2 * act, backward=True)  # the actor loss: the actor...
    for _ in range(2):
        mlp(obs + act, 1, backward=True, grad_to_input=True)  # ...through both critics
    return shapes


def gemm_ms(shapes, threads: int, repeats: int = 30) -> float:
    import torch

    torch.set_num_threads(threads)
    mats = [(torch.randn(m, k), torch.randn(k, n)) for m, k, n in shapes]
    for a, b in mats:
        a @ b
    best = float("inf")
    for _ in range(repeats):
        t = time.perf_counter()
        for a, b in mats:
            a @ b
        best = min(best, time.perf_counter() - t)
    return best * 1e3


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--threads", type=int, nargs="+", default=[1, 2],
                    help="thread counts of the products alone")
    ap.add_argument("--updates", type=int, default=200, help="SAC updates timed")
    ap.add_argument("--episodes", type=int, default=3, help="episodes of env steps timed")
    ap.add_argument("--out", default="benchmarks/results/sac_gemm_floor.json")
    args = ap.parse_args()
    import torch

    from benchmarks.machine import machine
    from benchmarks.sac_budget import measure

    shapes = sac_gemms()
    flops = sum(2 * m * k * n for m, k, n in shapes)
    before = {str(th): gemm_ms(shapes, th) for th in args.threads}
    budget = measure("door-close-v3", "orca", args.episodes, [256], args.updates)
    update, collect = budget["update_ms"]["256"], budget["collect_ms_per_step"]
    step_every2 = collect + update / 2
    need = 2 * (step_every2 / 1.5 - collect)
    floors = {}
    for th in args.threads:  # the products before and after the run's timing: the lower
        floors[str(th)] = min(before[str(th)], gemm_ms(shapes, th))
        print(f"{th} thread(s): {len(shapes)} products, {flops / 1e9:.3f} GFLOP in "
              f"{floors[str(th)]:.2f} ms ({flops / floors[str(th)] / 1e6:.0f} GFLOP/s)")
    torch.set_num_threads(1)
    print(f"1 thread: the update {update:.2f} ms (its products {floors.get('1', float('nan')):.2f} "
          f"ms), an env step {collect:.2f} ms; 1.5x env steps/s at update_every=2 needs an "
          f"update of at most {need:.2f} ms")
    out = {"machine": machine(), "command": "python -m benchmarks.sac_gemm_floor "
           + " ".join(sys.argv[1:]), "products": len(shapes), "gflop": flops / 1e9,
           "gemm_floor_ms_by_threads": floors, "update_ms_1thread": update,
           "collect_ms_per_step_1thread": collect,
           "update_ms_needed_for_1.5x_at_update_every_2": need}
    Path(args.out).write_text(json.dumps(out, indent=1) + "\n")


if __name__ == "__main__":
    main()
