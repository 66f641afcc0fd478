"""Speed and exactness of ``cost_matrix`` against the ways it could be computed.

    python benchmarks/cost_exactness.py                      # F = 8 64 65 512 2048
    python benchmarks/cost_exactness.py --F 512 --reps 3 --out /tmp/cost.json
    python benchmarks/cost_exactness.py --threads 1          # CPU time: steadier when shared

At B x T = 64 x 100 learner frames against D x N = 1 x 100 demo frames, float32, for each
feature width F: the time (best of ``--reps`` after a warm-up) and the largest relative
error against a float64 direct reference, on near matches (every learner frame a demo frame
plus relative noise 1e-3, the reproducer of the issue: the regime where the matrix
expansion cancels). Methods:

* ``cost_matrix``: this checkout (differences, by the C kernel on CPU);
* ``expansion_f32``: what cost_matrix did before: differences (cdist's direct mode) up to
  F = 64, above that ``|x|^2 + |y|^2 - 2 x.y`` in float32 after centring on the demo mean;
* ``cdist_direct``: ``torch.cdist(..., compute_mode="donot_use_mm_for_euclid_dist")``;
* ``expansion_f64``: the expansion in float64, rounded to float32;
* for the cosine metric, ``cost_matrix`` against ``1 - x.y`` of float32 unit rows (what it
  did before).

Writes a JSON with the CPU model, its ISA flags (avx2 / avx512f), the thread count and the
torch version beside the results. The machine is shared and noisy: compare ratios from one
run, not absolute times across runs.
"""

from __future__ import annotations

import argparse
import json
import platform
import sys
import time
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from orca_torch.functional import cost_matrix  # noqa: E402

B, T, N = 64, 100, 100


def machine() -> dict:
    model, flags = platform.processor() or platform.machine(), set()
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name") and model in ("", platform.machine()):
                    model = line.split(":", 1)[1].strip()
                if line.startswith("flags"):
                    flags = set(line.split(":", 1)[1].split())
    except OSError:
        pass
    return {
        "cpu": model, "avx2": "avx2" in flags, "avx512f": "avx512f" in flags,
        "threads": torch.get_num_threads(), "torch": torch.__version__,
        "python": platform.python_version(),
    }


def best_ms(fns: dict, reps: int) -> dict:
    """Best time (ms) of each function over ``reps`` rounds; each round calls every function
    once, so that the noise of a shared machine falls on all of them alike. With one thread
    the clock is the thread's CPU time (steadier there), else the wall time."""
    clock = time.thread_time if torch.get_num_threads() == 1 else time.perf_counter
    for fn in fns.values():
        fn()  # warm-up (and the kernels' first compilation)
    best = {k: float("inf") for k in fns}
    for _ in range(reps):
        for k, fn in fns.items():
            t0 = clock()
            fn()
            best[k] = min(best[k], 1e3 * (clock() - t0))
    return best


def expansion(x: torch.Tensor, y: torch.Tensor, dtype: torch.dtype) -> torch.Tensor:
    """The previous float32 path: ``(B, T, F) x (N, F) -> (B, T, N)`` Euclidean distances."""
    xf, yf = x.reshape(-1, x.shape[-1]).to(dtype), y.to(dtype)
    if x.shape[-1] <= 64:
        return torch.cdist(xf, yf, compute_mode="donot_use_mm_for_euclid_dist").reshape(
            B, T, N).to(x.dtype)
    mean = yf.mean(0)
    xm, ym = xf - mean, yf - mean
    sq = (xm.square().sum(-1)[:, None] + ym.square().sum(-1)[None]
          - 2.0 * torch.einsum("rf,nf->rn", xm, ym)).clamp(min=0.0)
    d = torch.where(sq > 0, sq.clamp(min=1e-30).sqrt(), torch.zeros_like(sq))
    return d.reshape(B, T, N).to(x.dtype)


def cosine_gemm(x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    """The previous cosine: ``1 - x.y`` of float32 unit rows (one matrix product)."""
    xn = torch.nn.functional.normalize(x.reshape(-1, x.shape[-1]), dim=-1)
    yn = torch.nn.functional.normalize(y, dim=-1)
    return torch.rsub(xn @ yn.T, 1.0).clamp_(0.0, 2.0).reshape(B, T, N)


def near_matches(F: int, seed: int = 0) -> tuple[torch.Tensor, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    y = torch.randn(N, F, generator=g)
    pick = torch.randint(0, N, (B, T), generator=g)
    x = y[pick] * (1 + 1e-3 * torch.randn(B, T, F, generator=g))
    return x, y


def max_rel(got: torch.Tensor, want: torch.Tensor) -> float:
    return float(((got.double() - want).abs() / want.abs().clamp(min=1e-300)).max())


def run(widths: list[int], reps: int) -> dict:
    rows = []
    for F in widths:
        x, y = near_matches(F)
        X, Y = x.reshape(-1, F).double(), y.double()
        ref = torch.cdist(X, Y, compute_mode="donot_use_mm_for_euclid_dist").reshape(B, T, N)
        un = (X / X.norm(dim=-1, keepdim=True))
        vn = (Y / Y.norm(dim=-1, keepdim=True))
        ref_cos = (torch.cdist(un, vn, compute_mode="donot_use_mm_for_euclid_dist")
                   .square().mul(0.5).reshape(B, T, N))
        methods = {
            ("euclidean", "cost_matrix"): lambda: cost_matrix(x, y, metric="euclidean"),
            ("euclidean", "expansion_f32"): lambda: expansion(x, y, torch.float32),
            ("euclidean", "cdist_direct"): lambda: torch.cdist(
                x.reshape(-1, F), y, compute_mode="donot_use_mm_for_euclid_dist"
            ).reshape(B, T, N),
            ("euclidean", "expansion_f64"): lambda: expansion(x, y, torch.float64),
            ("cosine", "cost_matrix"): lambda: cost_matrix(x, y, metric="cosine"),
            ("cosine", "unit_rows_gemm"): lambda: cosine_gemm(x, y),
        }
        slow = {k: v for k, v in methods.items() if k[1] == "cdist_direct"}
        fast = {k: v for k, v in methods.items() if k[1] != "cdist_direct"}
        times = best_ms(fast, reps)
        times.update(best_ms(slow, min(reps, 2 if F > 512 else reps)))  # ~1 s at F = 2048
        for (metric, name), fn in methods.items():
            ms = times[(metric, name)]
            err = max_rel(fn(), ref if metric == "euclidean" else ref_cos)
            rows.append({"F": F, "metric": metric, "method": name, "ms": round(ms, 2),
                         "max_rel_err": err})
            print(f"F={F:5d} {metric:9s} {name:15s} {ms:9.2f} ms   max rel err {err:.2e}",
                  flush=True)
    clock = "thread CPU time" if torch.get_num_threads() == 1 else "wall time"
    return {"machine": machine(), "clock": clock, "shape": {"B": B, "T": T, "D": 1, "N": N},
            "dtype": "float32", "data": "near matches (relative noise 1e-3)",
            "results": rows}


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--F", type=int, nargs="+", default=[8, 64, 65, 512, 2048])
    parser.add_argument("--reps", type=int, default=5)
    parser.add_argument("--threads", type=int, default=None,
                        help="torch and kernel threads (default: torch's); 1 times CPU time")
    parser.add_argument("--out", type=Path,
                        default=ROOT / "benchmarks" / "results" / "cost_exactness_cpu.json")
    args = parser.parse_args(argv)
    if args.threads is not None:
        torch.set_num_threads(args.threads)
    result = run(args.F, args.reps)
    print(json.dumps(result["machine"]))
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=1) + "\n")
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
