"""Smooth (and hard) ORCA kernel speed by ISA flags: why is the smooth kernel slower on an
AVX2-only CPU?

Compiles the kernel sources (``_native._SOURCES`` in ``_native._CSRC``, the flags of
``_native._COMMON``) into temporary shared libraries with different ``-march`` flags, loads
each with ctypes (``_native._declare``), and times through ``_native``'s own wrappers (by
pointing ``_native._lib`` at each library in turn), per rollout:

* smooth forward (``orca_rewards(cost, smooth=0.1)`` without gradients: tau 1, gamma 0.1,
  rewards),
* smooth forward with checkpoints + backward (what training with gradients runs),
* hard forward,

at 256x100x100 and 1x125x50 float32, interleaved across variants, median of rounds.

    python -m benchmarks.smooth_isa [--rounds 7] [--threads 1] [--out benchmarks/results/smooth_isa.json]
"""

from __future__ import annotations

import argparse
import ctypes
import json
import platform
import statistics
import subprocess
import tempfile
import time
from pathlib import Path

import torch

from orca_torch.functional import _native

VARIANTS = {
    "native": ["-march=native"],
    "x86-64-v3": ["-march=x86-64-v3"],
    "x86-64-v3-w256": ["-march=x86-64-v3", "-mprefer-vector-width=256"],
    "x86-64-v2": ["-march=x86-64-v2"],
    "plain": [],
    # diagnostic, not a build _native.py uses: without -ftrapping-math GCC if-converts the
    # selects of exp/log1p and vectorises the smooth loops on AVX2 too
    "x86-64-v3-notrap": ["-march=x86-64-v3", "-fno-trapping-math"],
}
SHAPES = ((256, 100, 100), (1, 125, 50))
TAU, GAMMA = 1.0, 0.1


def cpu_info() -> dict:
    model, flags = platform.processor(), []
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name") and not model.strip("x86_64 "):
                model = line.split(":", 1)[1].strip()
            if line.startswith("flags") and not flags:
                flags = line.split(":", 1)[1].split()
    except OSError:
        pass
    isa = sorted(f for f in flags if f.startswith(("avx", "fma", "sse4", "f16c", "bmi")))
    return {"model": model, "isa_flags": isa}


def build(cc: str, extra: list[str], tmp: Path, name: str) -> ctypes.CDLL:
    target = tmp / f"orca_{name}.so"
    cmd = [cc, *extra, *_native._COMMON, *(str(_native._CSRC / s) for s in _native._SOURCES),
           "-o", str(target), "-lm"]
    subprocess.run(cmd, check=True, capture_output=True, text=True)
    lib = ctypes.CDLL(str(target))
    _native._declare(lib)
    return lib


def use(lib: ctypes.CDLL) -> None:
    _native._lib = lib
    _native._tried = True
    _native._declare(lib)  # every entry point of _native on this build (through ctypes)


def _smooth_kernels(cost):
    """The smooth wrapper orca_rewards reaches: the anti-diagonal kernels for one rollout,
    the lane kernels for a batch."""
    return _native.orca_smooth_wave if cost.shape[0] == 1 else _native.orca_smooth


def smooth_fwd(cost):
    return _smooth_kernels(cost)(cost, TAU, GAMMA, None, None, want_exp=True, keep=False)


def smooth_fwd_bwd(cost, g):
    out, ck, _ = _smooth_kernels(cost)(cost, TAU, GAMMA, None, None, want_exp=False,
                                       keep=True)
    return _native.orca_smooth_backward(cost, TAU, GAMMA, None, None, ck, g)


def hard_fwd(cost):
    return _native.orca_hard(cost, -1.0 / TAU, None, None, want_exp=True, keep_choices=False)


def timeit(fn, min_time: float) -> float:
    """Seconds per call: repeats until min_time has passed, best of 3 such batches."""
    fn()
    best = float("inf")
    for _ in range(3):
        n, t0 = 0, time.perf_counter()
        while True:
            fn()
            n += 1
            el = time.perf_counter() - t0
            if el >= min_time:
                break
        best = min(best, el / n)
    return best


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--rounds", type=int, default=5)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--min-time", type=float, default=0.05)
    ap.add_argument("--out", default="benchmarks/results/smooth_isa.json")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    cc = _native._compiler()
    tmp = Path(tempfile.mkdtemp(prefix="smooth_isa_"))
    libs = {name: build(cc, fl, tmp, name) for name, fl in VARIANTS.items()}

    torch.manual_seed(0)
    cases = {}
    for M, T, N in SHAPES:
        cost = torch.rand(M, T, N, dtype=torch.float32) * 2
        g = torch.randn(M, T, dtype=torch.float32)
        key = f"{M}x{T}x{N}"
        cases[f"smooth_fwd {key}"] = (M, lambda c=cost: smooth_fwd(c))
        cases[f"smooth_fwd_bwd {key}"] = (M, lambda c=cost, g=g: smooth_fwd_bwd(c, g))
        cases[f"hard_fwd {key}"] = (M, lambda c=cost: hard_fwd(c))

    # same results from every build (within float rounding of fma vs mul+add)
    ref = None
    for name, lib in libs.items():
        use(lib)
        r = smooth_fwd(torch.rand(8, 20, 30, generator=torch.Generator().manual_seed(1)))[0]
        ref = r if ref is None else ref
        assert torch.allclose(r, ref, rtol=1e-4, atol=1e-6), name

    samples = {c: {v: [] for v in libs} for c in cases}
    for rnd in range(args.rounds):
        for case, (M, fn) in cases.items():
            order = list(libs) if rnd % 2 == 0 else list(libs)[::-1]
            for name in order:
                use(libs[name])
                samples[case][name].append(timeit(fn, args.min_time) / M * 1e6)
    table = {c: {v: round(statistics.median(s), 3) for v, s in vs.items()} for c, vs in samples.items()}

    res = {
        "what": "us per rollout, float32, median of rounds (each the best of 3 batches of >= "
                "min_time), variants interleaved; smooth: tau 1, gamma 0.1",
        "command": "python -m benchmarks.smooth_isa " + " ".join(
            f"--{k.replace('_', '-')} {v}" for k, v in vars(args).items() if k != "out"),
        "cpu": cpu_info(),
        "threads": torch.get_num_threads(),
        "torch": torch.__version__,
        "python": platform.python_version(),
        "compiler": subprocess.run([cc, "--version"], capture_output=True, text=True).stdout.splitlines()[0],
        "common_flags": _native._COMMON,
        "variants": {k: " ".join(v) or "(no -march)" for k, v in VARIANTS.items()},
        "us_per_rollout": table,
        "samples": samples,
    }
    Path(args.out).write_text(json.dumps(res, indent=1) + "\n")
    w = max(len(c) for c in table)
    print(f"{'case':{w}} " + " ".join(f"{v:>16}" for v in libs))
    for c, vs in table.items():
        print(f"{c:{w}} " + " ".join(f"{vs[v]:16.2f}" for v in libs))


if __name__ == "__main__":
    main()
