"""ORCA speed: the batched implementations against the float64 loop reference, per rollout.

Run (CPU, float32, the sizes of the ORCA issues)::

    python -m pytest benchmarks/test_orca_bench.py --benchmark-json benchmarks/results/orca_cpu.json
    python benchmarks/report.py benchmarks/results/orca_cpu.json

Every round gets a fresh cost tensor (made in the untimed setup); one warm-up round comes
first; one untimed call sizes the number of rounds (about ``ORCA_BENCH_BUDGET`` seconds of
timing per case, 1 to 200 rounds). ``extra_info["rollouts"]`` holds B so that times can be
reported per rollout. Implementations:

* ``native`` / ``torch``: hard forward (probability rewards), the C kernels / the torch
  column scan;
* ``*-fwdbwd``: hard log rewards, forward and ``.sum().backward()`` (the gradient of the
  cost), native autograd Function / torch autograd of the scan;
* ``*-smooth`` / ``*-smooth-fwdbwd``: the smooth variant (gamma = 0.1), log rewards;
* ``floor``: one read of the cost tensor (a sum), the DRAM bound of any method;
* ``reference``: the float64 Python double loop of ``orca_torch/testing/reference.py`` (hard, the
  paper's code style), on a few rollouts; every speed-up in the report is against it.
  ``reference-smooth`` is the smooth loop (``orca_log_reference``), slower still.
"""

from __future__ import annotations

import os
import time

import pytest
import torch

from orca_torch.functional import _native, orca_rewards, value_checks
from orca_torch.testing.reference import orca_log_reference, orca_reference

SIZES = [
    (1, 125, 50), (8, 125, 50), (1, 100, 100), (256, 100, 100), (1024, 100, 100),
    (256, 300, 100), (64, 500, 500),
]
IMPLS = [
    "native", "torch", "native-fwdbwd", "torch-fwdbwd", "native-smooth", "torch-smooth",
    "native-smooth-fwdbwd", "torch-smooth-fwdbwd", "floor", "reference", "reference-smooth",
]
# the new paths are timed at the sizes of issue 11 only
ISSUE11_SIZES = {(1, 125, 50), (8, 125, 50), (256, 100, 100), (64, 500, 500)}
# the loop references are timed on a few rollouts: their cost per rollout does not depend on B
REFERENCE_ROLLOUTS = 2
BUDGET_S = float(os.environ.get("ORCA_BENCH_BUDGET", "1.0"))
GAMMA = 0.1


def _make_run(impl: str, rollouts: int):
    if impl == "reference":
        def run(cost):
            arr = cost.double().numpy()
            return [orca_reference(arr[b], 1.0)[0] for b in range(rollouts)]
    elif impl == "reference-smooth":
        def run(cost):
            arr = cost.double().numpy()
            return [orca_log_reference(arr[b], 1.0, smooth=GAMMA) for b in range(rollouts)]
    elif impl == "floor":
        def run(cost):
            return cost.sum()
    else:
        backend = impl.split("-")[0]
        smooth = GAMMA if "smooth" in impl else 0.0
        if impl.endswith("fwdbwd"):
            def run(cost):
                cost.requires_grad_(True)
                orca_rewards(cost, backend=backend, smooth=smooth, log=True).sum().backward()
                return cost.grad
        elif smooth:
            def run(cost):
                return orca_rewards(cost, backend=backend, smooth=smooth, log=True)
        else:
            def run(cost):
                return orca_rewards(cost, backend=backend)
    return run


@pytest.mark.parametrize("impl", IMPLS)
@pytest.mark.parametrize("size", SIZES, ids=lambda s: "x".join(map(str, s)))
def test_orca_speed(benchmark, size, impl):
    B, T, N = size
    if impl not in ("native", "torch", "floor", "reference") and size not in ISSUE11_SIZES:
        pytest.skip("timed at the sizes of issue 11 only")
    if impl == "reference-smooth" and T * N > 100 * 100:
        pytest.skip("the smooth loop reference is timed up to 100x100")
    if impl.startswith("native") and not _native.available():
        pytest.skip(f"native kernel unavailable: {_native.unavailable_reason()}")
    rollouts = min(B, REFERENCE_ROLLOUTS) if impl.startswith("reference") else B
    benchmark.group = f"orca {B}x{T}x{N}"
    benchmark.extra_info.update(
        {"B": B, "T": T, "N": N, "rollouts": rollouts, "impl": impl, "dtype": "float32",
         "device": "cpu", "threads": torch.get_num_threads(), "smooth": GAMMA}
    )
    run = _make_run(impl, rollouts)

    def setup():
        return (torch.rand(rollouts, T, N),), {}

    t0 = time.perf_counter()
    run(*setup()[0])  # sizes the rounds (and compiles the kernels on first use)
    once = time.perf_counter() - t0
    rounds = max(1, min(200, int(BUDGET_S / max(once, 1e-6))))
    benchmark.pedantic(run, setup=setup, rounds=rounds, warmup_rounds=1 if once < 2 else 0)


@pytest.mark.parametrize("mode", ["eager", "compiled"])
def test_orca_torch_compile_speed(benchmark, mode):
    """The torch path eager vs ``torch.compile`` at (256, 100, 100); compile time recorded."""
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


# ---------------------------------------------------------------------------- GPU sweep
GPU_B = [1, 4, 16, 64, 256, 1024, 4096, 16384, 65536]
GPU_IMPLS = ["triton", "triton-fwdbwd", "triton-smooth", "triton-smooth-fwdbwd", "torch",
             "torch-fwdbwd", "native", "native-fwdbwd"]


@pytest.mark.skipif(os.environ.get("ORCA_BENCH_GPU") != "1",
                    reason="the GPU sweep runs from benchmarks/run_gpu.sh (ORCA_BENCH_GPU=1)")
@pytest.mark.parametrize("impl", GPU_IMPLS)
@pytest.mark.parametrize("B", GPU_B)
def test_orca_gpu_batch_sweep(benchmark, B, impl):
    """Triton vs the torch column scan on CUDA vs the native kernels on the host's CPU, for
    B from 1 to 65536 rollouts at T = N = 100, float32 (CUDA calls end with a synchronize)."""
    T, N = 100, 100
    on_gpu = not impl.startswith("native")
    if on_gpu and not torch.cuda.is_available():
        pytest.skip("CUDA is not available")
    if impl.startswith("triton"):
        from orca_torch.functional import _triton

        if not _triton.available():
            pytest.skip(f"triton unavailable: {_triton.unavailable_reason()}")
    device = "cuda" if on_gpu else "cpu"
    benchmark.group = f"orca gpu sweep {B}x{T}x{N}"
    benchmark.extra_info.update({"B": B, "T": T, "N": N, "rollouts": B, "impl": impl,
                                 "device": device, "dtype": "float32",
                                 "threads": torch.get_num_threads()})
    inner = _make_run(impl, B)

    def run(cost):
        out = inner(cost)
        if on_gpu:
            torch.cuda.synchronize()
        return out

    def setup():
        return (torch.rand(B, T, N, device=device),), {}

    t0 = time.perf_counter()
    run(*setup()[0])
    once = time.perf_counter() - t0
    rounds = max(1, min(20, int(0.5 / max(once, 1e-6))))
    benchmark.pedantic(run, setup=setup, rounds=rounds, warmup_rounds=1 if once < 2 else 0)
