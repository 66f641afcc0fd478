"""Speed of every reward method, the cost matrix, the streaming ORCA step and the encoders.

    python -m pytest benchmarks/test_speed_suite.py \
        --benchmark-json benchmarks/results/speed_cpu.json
    python benchmarks/plots.py benchmarks/results/speed_cpu.json --out benchmarks/results/speed_cpu

Every batched method (from the registry; ORCA with both its backends) is timed over B, T
and N sweeps, in float32 and float64, on CPU and on CUDA when present; its loop reference
(``orca_torch/testing/reference.py``, ``orca_torch/testing/baselines.py``: one rollout at a time, float64) and the
DRAM floor (one read of the cost tensor, a ``sum``) at the same (T, N). Every round gets a
fresh input made in the untimed setup (on CPU followed by a 64 MB write, so that the input
is read cold from DRAM as the floor assumes); one warm-up call first, which also picks the number
of rounds (about 0.5 s of timing per case, 3 to 20 rounds). CUDA calls end with a
synchronize inside the timed function.

Environment variables (defaults keep the run to a few minutes on 2 CPU cores):

* ``ORCA_BENCH_SIZES=small|full`` -- the sweeps below; ``full`` adds B up to 1024, T up to
  800, N up to 500 and the 500x500 case.
* ``ORCA_BENCH_DEVICES=cpu,cuda`` -- devices to time (CUDA skipped when absent).
* ``ORCA_BENCH_DTYPES=float32,float64``.
* ``ORCA_BENCH_COMPILE=0|1|all`` -- ``torch.compile`` cases (eager vs compiled, value
  checks off in both): 0 (default; compiling takes 10-130 s per method and shape on 2 cores)
  none, 1 ORCA's torch path, final frame and even, ``all`` every method. Compile time is
  recorded in ``extra_info["compile_s"]``.
* ``ORCA_BENCH_REFERENCE=1|0`` -- time the loop references (CPU).
* ``ORCA_BENCH_BUDGET=0.5`` -- seconds of timing per case (sets the number of rounds).

``extra_info`` of every case: ``kind`` (reward, reference, floor, cost, cost_reference,
stream, stream_reference, encoder, compile), ``method``, ``impl``, ``B``, ``T``, ``N``,
``F``, ``dtype``, ``device``, ``mode`` and ``rollouts`` (time per rollout = median /
rollouts; for the encoders, rollouts counts frames).
"""

from __future__ import annotations

import math
import os
import time

import numpy as np
import pytest
import torch

from orca_torch.functional import (
    _native,
    cost_matrix,
    get_reward_fn,
    orca_rewards,
    orca_stream_step,
    reward_fn_names,
    value_checks,
)
from orca_torch.testing import baselines as ref_baselines
from orca_torch.testing.reference import cost_reference, orca_reference

pytestmark = pytest.mark.benchmark

SIZES_MODE = os.environ.get("ORCA_BENCH_SIZES", "small")
FULL = SIZES_MODE == "full"
DEVICES = [d for d in os.environ.get("ORCA_BENCH_DEVICES", "cpu,cuda").split(",") if d]
DTYPES = os.environ.get("ORCA_BENCH_DTYPES", "float32,float64").split(",")
COMPILE = os.environ.get("ORCA_BENCH_COMPILE", "0")
REFERENCE = os.environ.get("ORCA_BENCH_REFERENCE", "1") != "0"
BUDGET_S = float(os.environ.get("ORCA_BENCH_BUDGET", "0.5"))

B_SWEEP = [1, 16, 64, 256, 1024] if FULL else [1, 16, 256]
T_SWEEP = [25, 50, 100, 200, 400, 800] if FULL else [50, 100, 200, 400]
N_SWEEP = [25, 50, 100, 200, 400] if FULL else [25, 50, 100, 200]
B_FIXED, T_FIXED, N_FIXED = 16, 100, 100


def _sizes() -> list[tuple[int, int, int]]:
    sizes = [(b, T_FIXED, N_FIXED) for b in B_SWEEP]
    sizes += [(B_FIXED, t, N_FIXED) for t in T_SWEEP]
    sizes += [(B_FIXED, T_FIXED, n) for n in N_SWEEP]
    if FULL:
        sizes += [(64, 500, 500), (256, 300, 100)]
    return sorted(set(sizes))


SIZES = _sizes()
REF_SIZES = sorted({(t, n) for _, t, n in SIZES})
IMPLS = [("orca", "native"), ("orca", "torch"), ("orca", "triton")] + [
    (m, "batched") for m in reward_fn_names() if m != "orca"
]
# reference loops per method (float64, one rollout at a time)
REFERENCES = {
    "orca": lambda c: orca_reference(c, 1.0)[0],
    "ot": lambda c: ref_baselines.ot(c)[0],
    "temporal_ot": lambda c: ref_baselines.temporal_ot(c)[0],
    "dtw": lambda c: ref_baselines.dtw(c)[0],
    "threshold": lambda c: ref_baselines.threshold(c)[0],
    "final_frame": lambda c: ref_baselines.final_frame(c)[0],
    "even": lambda c: ref_baselines.even(c)[0],
}
SLOW_REFERENCE = {"temporal_ot", "ot"}  # ~50 ms per 100x100 rollout and more
# batched OT runs Sinkhorn to convergence (up to 1000 iterations at reg 0.01): seconds per
# call from (16, 100, 100) up; the small sweep keeps it to this many cost entries
OT_SMALL_MAX = 16 * 100 * 100


def _ids(size: tuple[int, ...]) -> str:
    return "x".join(map(str, size))


def _device(name: str) -> torch.device:
    if name == "cuda" and not torch.cuda.is_available():
        pytest.skip("CUDA is not available")
    if name not in DEVICES:
        pytest.skip(f"device {name} not in ORCA_BENCH_DEVICES={','.join(DEVICES)}")
    return torch.device(name)


def _dtype(name: str) -> torch.dtype:
    if name not in DTYPES:
        pytest.skip(f"dtype {name} not in ORCA_BENCH_DTYPES")
    return getattr(torch, name)


def _sync(device: torch.device):
    if device.type == "cuda":
        torch.cuda.synchronize()


def _timed(fn, device: torch.device):
    if device.type != "cuda":
        return fn

    def run(*args):
        out = fn(*args)
        torch.cuda.synchronize()
        return out

    return run


def _rounds(fn, setup, budget_s: float = BUDGET_S, lo: int = 3, hi: int = 20) -> int:
    """One untimed-by-pytest call (the warm-up) that also sizes the number of rounds."""
    args, kwargs = setup()
    t0 = time.perf_counter()
    fn(*args, **kwargs)
    dt = time.perf_counter() - t0
    if dt > 4 * budget_s:  # a slow case (OT at larger sizes): one timed round is enough
        return 1
    return int(min(hi, max(lo, budget_s / max(dt, 1e-9))))


def _run(benchmark, fn, setup, **info):
    benchmark.extra_info.update(threads=torch.get_num_threads(), **info)
    rounds = _rounds(fn, setup)
    benchmark.pedantic(fn, setup=setup, rounds=rounds, warmup_rounds=1)


_SCRATCH: list[torch.Tensor] = []


def _flush_cache():
    """Writes 64 MB so that a fresh CPU input is read from DRAM, not from a warm cache."""
    if not _SCRATCH:
        _SCRATCH.append(torch.empty(16 * 2**20, dtype=torch.float32))
    _SCRATCH[0].fill_(1.0)


def _costs(shape, dtype, device, seed_iter):
    g = torch.Generator().manual_seed(next(seed_iter))
    # costs in the cosine-distance range [0, 2); made on the CPU, then moved (untimed)
    c = (2.0 * torch.rand(shape, generator=g, dtype=torch.float64)).to(dtype).to(device)
    if c.device.type == "cpu":
        _flush_cache()
    return c


# ---------------------------------------------------------------------------- rewards
@pytest.mark.parametrize("device", ["cpu", "cuda"])
@pytest.mark.parametrize("dtype", ["float32", "float64"])
@pytest.mark.parametrize("size", SIZES, ids=_ids)
@pytest.mark.parametrize("method,impl", IMPLS, ids=[f"{m}-{i}" for m, i in IMPLS])
def test_reward(benchmark, method, impl, size, dtype, device):
    dev, dt = _device(device), _dtype(dtype)
    B, T, N = size
    if method == "ot" and B * T * N > OT_SMALL_MAX and not FULL:
        pytest.skip(f"batched OT beyond {OT_SMALL_MAX} cost entries only with "
                    "ORCA_BENCH_SIZES=full")
    if impl == "native":
        if dev.type != "cpu":
            pytest.skip("the native ORCA kernel is CPU-only")
        if not _native.available():
            pytest.skip(f"native kernel unavailable: {_native.unavailable_reason()}")
        fn = lambda c: orca_rewards(c, backend="native")  # noqa: E731
    elif impl == "triton":
        from orca_torch.functional import _triton

        if dev.type != "cuda" or not _triton.available():
            pytest.skip("the Triton ORCA kernels run on CUDA (triton installed)")
        fn = lambda c: orca_rewards(c, backend="triton")  # noqa: E731
    elif impl == "torch":
        fn = lambda c: orca_rewards(c, backend="torch")  # noqa: E731
    else:
        fn = get_reward_fn(method)
    seeds = iter(range(10**9))
    benchmark.group = f"{method} {dtype} {device} {_ids(size)}"
    _run(benchmark, _timed(fn, dev), lambda: ((_costs(size, dt, dev, seeds),), {}),
         kind="reward", method=method, impl=impl, B=B, T=T, N=N, dtype=dtype,
         device=device, mode="eager", rollouts=B)


@pytest.mark.parametrize("size", REF_SIZES, ids=_ids)
@pytest.mark.parametrize("method", sorted(REFERENCES))
def test_reference(benchmark, method, size):
    if not REFERENCE:
        pytest.skip("ORCA_BENCH_REFERENCE=0")
    T, N = size
    if method in SLOW_REFERENCE and T * N > 100 * 200 and not FULL:
        pytest.skip("slow Sinkhorn loop reference beyond 100x200 only with ORCA_BENCH_SIZES=full")
    ref = REFERENCES[method]
    R = 1 if method in SLOW_REFERENCE else 2
    seeds = iter(range(10**9))

    def run(c):
        return [ref(c[r]) for r in range(R)]

    benchmark.group = f"{method} reference {_ids(size)}"
    benchmark.extra_info.update(kind="reference", method=method, impl="reference", B=R,
                                T=T, N=N, dtype="float64", device="cpu", mode="loop",
                                rollouts=R, threads=torch.get_num_threads())

    def setup():
        return (_costs((R, T, N), torch.float64, "cpu", seeds).numpy(),), {}

    benchmark.pedantic(run, setup=setup,
                       rounds=2 if T * N > 20000 else 3, warmup_rounds=0)


@pytest.mark.parametrize("device", ["cpu", "cuda"])
@pytest.mark.parametrize("dtype", ["float32", "float64"])
@pytest.mark.parametrize("size", SIZES, ids=_ids)
def test_floor(benchmark, size, dtype, device):
    """One read of the cost tensor: the memory-bandwidth bound of any method."""
    dev, dt = _device(device), _dtype(dtype)
    B, T, N = size
    seeds = iter(range(10**9))
    benchmark.group = f"floor {dtype} {device} {_ids(size)}"
    _run(benchmark, _timed(lambda c: c.sum(), dev), lambda: ((_costs(size, dt, dev, seeds),), {}),
         kind="floor", method="floor", impl="floor", B=B, T=T, N=N, dtype=dtype,
         device=device, mode="eager", rollouts=B)


COMPILE_METHODS = (
    [m for m in reward_fn_names()] if COMPILE == "all"
    else ["orca", "final_frame", "even"] if COMPILE != "0" else []
)
COMPILE_SIZE = (64, 100, 100) if FULL else (16, 50, 25)


@pytest.mark.parametrize("device", ["cpu", "cuda"])
@pytest.mark.parametrize("mode", ["eager", "compiled"])
@pytest.mark.parametrize("method", COMPILE_METHODS or ["none"])
def test_compile(benchmark, method, mode, device):
    """Eager vs ``torch.compile`` (default mode) of the torch path, float32, one size."""
    if method == "none":
        pytest.skip("ORCA_BENCH_COMPILE=0")
    dev = _device(device)
    B, T, N = COMPILE_SIZE
    base = get_reward_fn(method)
    if method == "orca":
        base = lambda c: orca_rewards(c, backend="torch")  # noqa: E731
    fn = base
    seeds = iter(range(10**9))
    setup = lambda: ((_costs(COMPILE_SIZE, torch.float32, dev, seeds),), {})  # noqa: E731
    # value checks read tensors back to Python (graph breaks); off in both modes, as a
    # compiled training loop would run
    with value_checks(False):
        if mode == "compiled":
            torch._dynamo.reset()
            fn = torch.compile(base)
            t0 = time.perf_counter()
            fn(*setup()[0])
            _sync(dev)
            benchmark.extra_info["compile_s"] = time.perf_counter() - t0
        benchmark.group = f"{method} compile {device} {_ids(COMPILE_SIZE)}"
        _run(benchmark, _timed(fn, dev), setup, kind="compile", method=method,
             impl=f"torch-{mode}", B=B, T=T, N=N, dtype="float32", device=device, mode=mode,
             rollouts=B)


# ---------------------------------------------------------------------------- cost matrix
F_SWEEP = [6, 64, 512, 2048, 100352] if FULL else [6, 64, 2048, 100352]
COST_CASES = sorted(
    {(B_FIXED, T_FIXED, N_FIXED, f) for f in F_SWEEP if f <= 2048}
    | {(1, T_FIXED, N_FIXED, 100352)}
    | {(b, T_FIXED, N_FIXED, 64) for b in B_SWEEP}
    | ({(B_FIXED, t, N_FIXED, 64) for t in T_SWEEP} if FULL else set())
)


@pytest.mark.parametrize("device", ["cpu", "cuda"])
@pytest.mark.parametrize("dtype", ["float32", "float64"])
@pytest.mark.parametrize("case", COST_CASES, ids=_ids)
@pytest.mark.parametrize("metric", ["cosine", "euclidean"])
def test_cost_matrix(benchmark, metric, case, dtype, device):
    dev, dt = _device(device), _dtype(dtype)
    B, T, N, F = case
    if F > 2048 and dtype == "float64" and not FULL:
        pytest.skip("100352-dim float64 only with ORCA_BENCH_SIZES=full")
    seeds = iter(range(10**9))

    def setup():
        g = torch.Generator().manual_seed(next(seeds))
        x = torch.rand(B, T, F, generator=g).to(dt).to(dev)
        y = torch.rand(N, F, generator=g).to(dt).to(dev)
        return (x, y), {}

    benchmark.group = f"cost_matrix {metric} {dtype} {device} {_ids(case)}"
    _run(benchmark, _timed(lambda x, y: cost_matrix(x, y, metric=metric), dev), setup,
         kind="cost", method=f"cost_matrix-{metric}", impl="batched", B=B, T=T, N=N, F=F,
         dtype=dtype, device=device, mode="eager", rollouts=B)


@pytest.mark.parametrize("F", [6, 64, 2048])
@pytest.mark.parametrize("metric", ["cosine", "euclidean"])
def test_cost_reference(benchmark, metric, F):
    """The loop reference: one (t, j) pair at a time in numpy, one rollout."""
    if not REFERENCE:
        pytest.skip("ORCA_BENCH_REFERENCE=0")
    T, N = 50, 50  # the loop costs ~T*N numpy calls; time per rollout scales as T*N
    seeds = iter(range(10**9))

    def setup():
        rng = np.random.default_rng(next(seeds))
        return (rng.random((T, F)), rng.random((N, F))), {}

    benchmark.group = f"cost_matrix {metric} reference {T}x{N}x{F}"
    benchmark.extra_info.update(kind="cost_reference", method=f"cost_matrix-{metric}",
                                impl="reference", B=1, T=T, N=N, F=F, dtype="float64",
                                device="cpu", mode="loop", rollouts=1)
    benchmark.pedantic(lambda x, y: cost_reference(x, y, metric), setup=setup, rounds=2,
                       warmup_rounds=0)


# ---------------------------------------------------------------------------- streaming
STREAM_CASES = sorted({(b, 100) for b in B_SWEEP} | {(16, n) for n in N_SWEEP})


def _stream_reference_step(row: list[float], cost_t: np.ndarray) -> tuple[float, list[float]]:
    """One learner frame of ORCA for one env, by the spec's recursion in Python floats."""
    N = len(cost_t)
    lp = [-float(c) for c in cost_t]
    if N == 1:
        return lp[0], row
    new = [max(row[0], lp[0])]
    for j in range(1, N - 1):
        new.append(max(row[j], new[j - 1] + lp[j]))
    return new[N - 2] + lp[N - 1], new


@pytest.mark.parametrize("device", ["cpu", "cuda"])
@pytest.mark.parametrize("case", STREAM_CASES, ids=_ids)
def test_stream_step(benchmark, case, device):
    """One ``orca_stream_step`` for B parallel envs (float32 costs, float64 state)."""
    dev = _device(device)
    B, N = case
    seeds = iter(range(10**9))
    _, state = orca_stream_step(None, _costs((B, N), torch.float32, dev, seeds))

    def setup():
        return (state, _costs((B, N), torch.float32, dev, seeds)), {}

    benchmark.group = f"stream {device} B={B} N={N}"
    _run(benchmark, _timed(lambda s, c: orca_stream_step(s, c), dev), setup, kind="stream",
         method="orca_stream_step", impl="batched", B=B, T=1, N=N, dtype="float32",
         device=device, mode="eager", rollouts=B)


@pytest.mark.parametrize("N", [25, 100, 200])
def test_stream_reference(benchmark, N):
    """The same step for one env in Python floats (what a per-env loop costs)."""
    if not REFERENCE:
        pytest.skip("ORCA_BENCH_REFERENCE=0")
    rng = np.random.default_rng(0)
    row = [-math.inf] * (N - 1)
    benchmark.group = f"stream reference N={N}"
    benchmark.extra_info.update(kind="stream_reference", method="orca_stream_step",
                                impl="reference", B=1, T=1, N=N, dtype="float64",
                                device="cpu", mode="loop", rollouts=1)
    benchmark.pedantic(_stream_reference_step, setup=lambda: ((row, 2 * rng.random(N)), {}),
                       rounds=50, warmup_rounds=1)


# ---------------------------------------------------------------------------- encoders
@pytest.mark.parametrize("device", ["cpu", "cuda"])
@pytest.mark.parametrize("frames", [100, 1000])
def test_state_encoder(benchmark, frames, device):
    """StateEncoder (global normalisation) and the Metaworld reward features, per frame."""
    from orca_torch.encoders import StateEncoder
    from orca_torch.tasks import metaworld_reward_features

    dev = _device(device)
    enc = StateEncoder.from_demos(torch.rand(50, 39)).to(dev)

    def run(s):
        return enc(s), metaworld_reward_features(s)

    benchmark.group = f"state encoder {device} {frames} frames"
    _run(benchmark, _timed(run, dev), lambda: ((torch.rand(frames, 39, device=dev),), {}),
         kind="encoder", method="state", impl="StateEncoder+metaworld_reward_features",
         B=frames, T=1, N=0, F=39, dtype="float32", device=device, mode="eager",
         rollouts=frames)


@pytest.mark.parametrize("device", ["cpu", "cuda"])
@pytest.mark.parametrize("pool", [False, True], ids=["layer4-flat", "pooled"])
def test_resnet_encoder(benchmark, pool, device):
    """ResNet50 layer-4 features per frame (random weights, 224x224 uint8 frames)."""
    dev = _device(device)
    try:
        import torchvision  # noqa: F401
    except Exception as err:  # ImportError, or a RuntimeError from a mismatched build
        pytest.skip(f"torchvision does not import ({type(err).__name__}: {err}); "
                    "ResNetEncoder needs it")
    from orca_torch.encoders import ResNetEncoder

    frames = 64 if dev.type == "cuda" else 4
    enc = ResNetEncoder(weights=None, pool=pool).to(dev)
    seeds = iter(range(10**9))

    def setup():
        g = torch.Generator().manual_seed(next(seeds))
        frames_u8 = torch.randint(0, 256, (frames, 224, 224, 3), generator=g, dtype=torch.uint8)
        return (frames_u8.to(dev),), {}

    benchmark.group = f"resnet50 {device} {'pooled' if pool else 'layer4'}"
    benchmark.extra_info.update(threads=torch.get_num_threads())
    with torch.inference_mode():
        _run(benchmark, _timed(enc, dev), setup, kind="encoder", method="resnet50",
             impl="ResNetEncoder-" + ("pooled" if pool else "layer4"), B=frames, T=1, N=0,
             F=2048 if pool else 100352, dtype="float32", device=device, mode="eager",
             rollouts=frames)
