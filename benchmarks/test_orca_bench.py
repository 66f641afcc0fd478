"""ORCA speed: the batched implementations against the float64 loop reference, per rollout.

Run (CPU, float32, the sizes of the ORCA issue)::

    python -m pytest benchmarks/test_orca_bench.py --benchmark-json benchmarks/results/orca_cpu.json
    python benchmarks/report.py benchmarks/results/orca_cpu.json

Every round gets a fresh cost tensor (made in the untimed setup); one warm-up round comes
first. ``extra_info["rollouts"]`` holds B so that times can be reported per rollout. The
"floor" case is one read of the cost tensor (a sum), the DRAM bound of any method.
"""

from __future__ import annotations

import pytest
import torch

from orca_torch.functional import _native, orca_rewards, value_checks
from tests.reference import orca_reference

SIZES = [(1, 100, 100), (256, 100, 100), (1024, 100, 100), (256, 300, 100), (64, 500, 500)]
IMPLS = ["native", "torch", "floor", "reference"]
# the loop reference is timed on a few rollouts only: its cost per rollout does not depend on B
REFERENCE_ROLLOUTS = 2


def _rounds(B: int, T: int, N: int, impl: str) -> int:
    if impl == "reference":
        return 3
    work = B * T * N
    return 5 if work > 5e6 or impl == "torch" else 20


@pytest.mark.parametrize("impl", IMPLS)
@pytest.mark.parametrize("size", SIZES, ids=lambda s: "x".join(map(str, s)))
def test_orca_speed(benchmark, size, impl):
    B, T, N = size
    if impl == "native" and not _native.available():
        pytest.skip(f"native kernel unavailable: {_native.unavailable_reason()}")
    torch.set_num_threads(max(1, torch.get_num_threads()))
    rollouts = min(B, REFERENCE_ROLLOUTS) if impl == "reference" else B
    benchmark.group = f"orca {B}x{T}x{N}"
    benchmark.extra_info.update(
        {"B": B, "T": T, "N": N, "rollouts": rollouts, "impl": impl, "dtype": "float32",
         "device": "cpu", "threads": torch.get_num_threads()}
    )

    def setup():
        return (torch.rand(rollouts, T, N),), {}

    if impl == "reference":
        def run(cost):
            arr = cost.double().numpy()
            return [orca_reference(arr[b], 1.0)[0] for b in range(rollouts)]
    elif impl == "floor":
        def run(cost):
            return cost.sum()
    else:
        def run(cost):
            return orca_rewards(cost, backend=impl)

    benchmark.pedantic(run, setup=setup, rounds=_rounds(B, T, N, impl), warmup_rounds=1)


@pytest.mark.parametrize("mode", ["eager", "compiled"])
def test_orca_torch_compile_speed(benchmark, mode):
    """The torch path eager vs ``torch.compile`` at (256, 100, 100); compile time recorded."""
    import time

    B, T, N = 256, 100, 100
    benchmark.group = "orca torch.compile 256x100x100"
    benchmark.extra_info.update({"B": B, "T": T, "N": N, "rollouts": B, "impl": f"torch-{mode}"})

    def f(c):
        return orca_rewards(c, log=True, backend="torch")

    with value_checks(False):
        fn = f
        if mode == "compiled":
            fn = torch.compile(f, fullgraph=True)
            t0 = time.perf_counter()
            fn(torch.rand(B, T, N))
            benchmark.extra_info["compile_s"] = time.perf_counter() - t0
        benchmark.pedantic(
            fn, setup=lambda: ((torch.rand(B, T, N),), {}), rounds=5, warmup_rounds=1
        )
