"""Peak memory of ``cost_matrix`` + ``orca_rewards`` against B, T, N and F; chunking bounds it.

    python benchmarks/test_memory.py --out benchmarks/results/memory_cpu.json      # table
    python benchmarks/test_memory.py --device cuda --out benchmarks/results/memory_cuda.json
    python -m pytest benchmarks/test_memory.py                                     # + checks

How it is measured:

* CPU: every case runs in a fresh ``python -c`` process. After the inputs exist (and one tiny
  warm-up call), it reads its peak resident set size (``resource.getrusage(RUSAGE_SELF)
  .ru_maxrss``), runs the pipeline, and reads it again; the difference is the extra peak the
  pipeline needed, outputs included. (``tracemalloc`` does not see torch's allocator.)
  Resolution: a few hundred kB (page and allocator granularity).
* CUDA: in this process, ``torch.cuda.max_memory_allocated()`` after
  ``reset_peak_memory_stats()``, minus what was allocated before (the inputs).

The pipeline is ``cost_matrix(x (B, T, F), y (N, F))`` then ``orca_rewards`` on the
``(B, T, N)`` cost; "model" is the size of that cost tensor (the least any pipeline that
materialises it can need). Chunking appears twice: ``cost_matrix``'s own ``chunk_frames``
(learner frames per chunk, bounding the per-chunk temporaries, e.g. the normalised copy of
100352-dim ResNet features), and the caller's loop over chunks of rollouts (``rollout_chunk``),
which bounds the cost tensor itself.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

_CASE = r"""
import gc, json, resource, sys
import torch
from orca_torch.functional import cost_matrix, orca_rewards
cfg = json.loads(sys.argv[1])
torch.set_num_threads(cfg["threads"])
B, T, N, F = cfg["B"], cfg["T"], cfg["N"], cfg["F"]
dev = torch.device(cfg["device"])
g = torch.Generator().manual_seed(0)
x = torch.rand(B, T, F, generator=g).to(dev)
y = torch.rand(N, F, generator=g).to(dev)

def pipeline(xb, yb=y):
    c = cost_matrix(xb, yb, metric=cfg["metric"], chunk_frames=cfg["chunk_frames"])
    return orca_rewards(c, backend=cfg["backend"] if dev.type == "cpu" else "torch")

def run():
    rc = cfg["rollout_chunk"]
    if rc is None:
        return pipeline(x)
    out = torch.empty(B, T, device=dev)
    for i in range(0, B, rc):
        out[i:i + rc] = pipeline(x[i:i + rc])
    return out

# warm-up on tiny inputs: library initialisation is not the pipeline's memory, and a
# warm-up on the real y would raise the baseline high-water mark by y's temporaries
pipeline(x[:1, :2, :8].contiguous(), y[:2, :8].contiguous())
gc.collect()
if dev.type == "cuda":
    torch.cuda.synchronize(); torch.cuda.reset_peak_memory_stats()
    before = torch.cuda.memory_allocated()
    r = run(); torch.cuda.synchronize()
    extra = torch.cuda.max_memory_allocated() - before
else:
    before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024
    r = run()
    extra = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024 - before
print(json.dumps({"extra_bytes": int(extra)}))
"""

DEFAULTS = dict(B=16, T=100, N=100, F=64, metric="cosine", chunk_frames=None,
                rollout_chunk=None, backend="auto")


def cases(full: bool = False) -> list[dict]:
    """Named sweeps over B, T, N, F, ORCA's backend and the two kinds of chunking."""
    out: list[dict] = []

    def add(sweep: str, **kw):
        out.append({"sweep": sweep, **DEFAULTS, **kw})

    for B in [16, 64, 256, 1024] + ([4096] if full else []):
        add("B", B=B)
        add("B", B=B, backend="torch")
    for T in [100, 400, 1600] + ([6400] if full else []):
        add("T", T=T)
    for N in [100, 400, 1600] + ([6400] if full else []):
        add("N", N=N)
    for F in [64, 2048, 16384, 100352]:
        add("F", B=4, F=F)
    # cost_matrix's chunk_frames on 100352-dim features: 4 x 100 learner frames
    for chunk in [16, 64, 400]:
        add("chunk_frames", B=4, F=100352, chunk_frames=chunk)
        add("chunk_frames", B=4, F=100352, chunk_frames=chunk, metric="euclidean")
    # the caller's loop over rollouts bounds the (B, T, N) cost itself
    for rc in [None, 256, 64, 16]:
        add("rollout_chunk", B=1024, rollout_chunk=rc)
    return out


def model_bytes(case: dict, itemsize: int = 4) -> int:
    """Bytes of the ``(B, T, N)`` cost tensor, or of one chunk of rollouts of it."""
    b = case["rollout_chunk"] or case["B"]
    return b * case["T"] * case["N"] * itemsize


def measure(case: dict, device: str = "cpu", threads: int = 2,
            in_process: bool | None = None) -> int:
    """Extra peak bytes of one case (a subprocess on CPU, in-process stats on CUDA)."""
    cfg = {**case, "device": device, "threads": threads}
    if in_process is None:
        in_process = device == "cuda"
    if in_process:
        ns: dict = {}
        argv = sys.argv
        try:
            sys.argv = ["case", json.dumps(cfg)]
            import contextlib
            import io

            buf = io.StringIO()
            with contextlib.redirect_stdout(buf):
                exec(compile(_CASE, "<memory case>", "exec"), ns)
        finally:
            sys.argv = argv
        return int(json.loads(buf.getvalue().strip().splitlines()[-1])["extra_bytes"])
    env = dict(os.environ, PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    res = subprocess.run([sys.executable, "-c", _CASE, json.dumps(cfg)], capture_output=True,
                         text=True, env=env, cwd=ROOT, timeout=600)
    if res.returncode != 0:
        raise RuntimeError(f"memory case {case} failed:\n{res.stderr[-2000:]}")
    return int(json.loads(res.stdout.strip().splitlines()[-1])["extra_bytes"])


def run_all(device: str = "cpu", full: bool = False) -> list[dict]:
    rows = []
    for case in cases(full):
        extra = measure(case, device)
        rows.append({**case, "device": device, "extra_bytes": extra,
                     "model_bytes": model_bytes(case)})
    return rows


def _mb(b: float) -> str:
    return f"{b / 2**20:.1f}"


def markdown(rows: list[dict]) -> str:
    lines = ["| sweep | B x T x N x F | metric | orca backend | chunk_frames | rollout chunk | "
             "inputs x, y (MB) | extra peak (MB) | cost tensor (MB) | peak / cost |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        ratio = r["extra_bytes"] / r["model_bytes"] if r["model_bytes"] else float("nan")
        inputs = (r["B"] * r["T"] + r["N"]) * r["F"] * 4
        lines.append(
            f"| {r['sweep']} | {r['B']}x{r['T']}x{r['N']}x{r['F']} | {r['metric']} | "
            f"{r['backend']} | {r['chunk_frames'] or 'default'} | {r['rollout_chunk'] or '-'} | "
            f"{_mb(inputs)} | {_mb(r['extra_bytes'])} | {_mb(r['model_bytes'])} | {ratio:.2f} |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description="peak memory of cost_matrix + orca_rewards")
    p.add_argument("--device", default="cpu", choices=["cpu", "cuda"])
    p.add_argument("--full", action="store_true", help="add the largest sizes")
    p.add_argument("--out", default=None, help="JSON path (a .md table is written beside it)")
    args = p.parse_args(argv)
    rows = run_all(args.device, args.full)
    table = markdown(rows)
    print(table)
    if args.out:
        out = Path(args.out)
        out.parent.mkdir(parents=True, exist_ok=True)
        method = ("ru_maxrss delta in a fresh process per case" if args.device == "cpu"
                  else "torch.cuda.max_memory_allocated delta")
        out.write_text(json.dumps({"method": method, "rows": rows}, indent=1))
        out.with_suffix(".md").write_text(table + "\n")
    return 0


# ---------------------------------------------------------------------------- pytest
def _peak(**kw) -> int:
    return measure({**DEFAULTS, **kw})


def test_chunk_frames_bounds_cost_matrix_temporaries():
    """With 100352-dim features, small chunks need far less than one chunk of all frames."""
    small = _peak(B=4, F=100352, chunk_frames=16)
    whole = _peak(B=4, F=100352, chunk_frames=400)
    # the whole-batch chunk normalises a (400, 100352) float32 copy: ~160 MB
    assert whole - small > 100 * 2**20, (small, whole)


def test_rollout_chunks_bound_the_pipeline():
    full = _peak(B=1024)
    chunked = _peak(B=1024, rollout_chunk=64)
    cost = 1024 * 100 * 100 * 4  # 41 MB
    assert full >= 0.8 * cost, (full, cost)
    assert chunked < full / 4, (chunked, full)


def test_peak_grows_with_batch():
    assert _peak(B=1024) > 4 * max(_peak(B=64), 2**20)


if __name__ == "__main__":
    sys.exit(main())
