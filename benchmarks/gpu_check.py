"""The GPU check's reward parts (run by ``benchmarks/run_gpu.sh``):

    python benchmarks/gpu_check.py exact --device cuda --out DIR [--tiny]
    python benchmarks/gpu_check.py time  --device cuda --out DIR [--tiny]

``exact``: the Triton ORCA kernels against the torch path on random ragged batches: the hard
variant forward and backward bit for bit (tied costs, integer upstream gradients), the
smooth one against a float64 torch reference to float tolerance; float32 and float64.
Writes ``DIR/exactness.json``; exit 1 when a case differs (each case is still recorded).
``time``: every reward path (each registered method; ORCA on each backend that runs: torch,
triton, and native on CPU tensors) forward and forward+backward, median seconds and the
ratio to ORCA's torch path at the same shape and variant. Writes ``DIR/timing.json``.
``--tiny``: small shapes for a dry run (CPU; Triton under ``TRITON_INTERPRET=1``, which
must be set before this process starts).
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import platform
import statistics
import sys
import time
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from orca_torch.functional import _triton, get_reward_fn, orca_rewards, reward_fn_names  # noqa: E402


def device_info(device: torch.device) -> dict:
    info = {"device": str(device), "torch": torch.__version__, "python": platform.python_version(),
            "triton_interpreted": _triton.interpreted(),
            "triton_available": _triton.available()}
    if device.type == "cuda":
        info["device_name"] = torch.cuda.get_device_name(device)
        info["cuda"] = torch.version.cuda
    else:
        info["device_name"] = platform.processor() or platform.machine()
    return info


def _run(cost, backend, g, **kw):
    c = cost.clone().requires_grad_()
    r = orca_rewards(c, backend=backend, log=True, **kw)
    r.backward(g)
    return r.detach(), c.grad


def _ragged(rng, M, T, N, device):
    return {"demo_lengths": torch.from_numpy(rng.integers(1, N + 1, size=M)).to(device),
            "learner_lengths": torch.from_numpy(rng.integers(1, T + 1, size=M)).to(device)}


def exact(device: torch.device, tiny: bool) -> list[dict]:
    """The exactness cases (see the module docstring)."""
    if not _triton.available():
        raise SystemExit(f"triton cannot run here: {_triton.unavailable_reason()}")
    rng = np.random.default_rng(0)
    if tiny:
        shapes = [((1, 1, 1), False), ((2, 5, 1), True), ((3, 4, 6), True)]
    else:
        shapes = [((1, 1, 1), False), ((7, 33, 5), True), ((64, 100, 100), True),
                  ((256, 50, 150), True), ((1024, 128, 64), True), ((16, 500, 300), True)]
    cases = []
    for dtype in (torch.float64, torch.float32):
        for (M, T, N), ragged in shapes:
            kw = _ragged(rng, M, T, N, device) if ragged else {}
            g = torch.from_numpy(rng.integers(-2, 3, size=(M, T))).to(device, dtype)
            cost = torch.from_numpy(rng.integers(0, 3, size=(M, T, N)) * 0.5).to(device, dtype)
            ra, ga = _run(cost, "triton", g, tau=0.6, **kw)
            rb, gb = _run(cost, "torch", g, tau=0.6, **kw)
            case = {"dtype": str(dtype), "shape": [M, T, N], "ragged": ragged}
            cases.append({**case, "variant": "hard", "forward_equal": bool(torch.equal(ra, rb)),
                          "backward_equal": bool(torch.equal(ga, gb))})
            cost = torch.from_numpy(rng.random((M, T, N)) * 2).to(device, dtype)
            ra, ga = _run(cost, "triton", g, tau=0.6, smooth=0.3, **kw)
            rb, gb = _run(cost.double(), "torch", g.double(), tau=0.6, smooth=0.3, **kw)
            tol = 1e-5 if dtype == torch.float32 else 1e-12
            ok = torch.isfinite(rb)
            fwd = float((ra.double() - rb)[ok].abs().max()) if ok.any() else 0.0
            bwd = float((ga.double() - gb).abs().max())
            fwd_ok = fwd <= tol * (1 + float(rb[ok].abs().max())) if ok.any() else True
            bwd_ok = bwd <= tol * (1e-30 + float(gb.abs().max()))
            cases.append({**case, "variant": "smooth", "forward_max_abs_err": fwd,
                          "backward_max_abs_err": bwd, "tolerance": tol,
                          "forward_equal": bool(fwd_ok), "backward_equal": bool(bwd_ok)})
    return cases


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def _median_s(fn, device, budget_s: float, min_reps: int = 3, warmup: bool = True) -> float:
    if warmup:  # compilation, autotuning
        fn()
        _sync(device)
    times, start = [], time.perf_counter()
    while len(times) < min_reps or (time.perf_counter() - start < budget_s and len(times) < 200):
        t = time.perf_counter()
        fn()
        _sync(device)
        times.append(time.perf_counter() - t)
    return statistics.median(times)


def timing(device: torch.device, tiny: bool) -> list[dict]:
    """Every reward path's median seconds, forward and forward+backward (see above)."""
    shapes = [(4, 12, 10)] if tiny else [(256, 100, 100), (4096, 100, 100)]
    budget = 0.05 if tiny else 0.5
    # a dry run checks that every path runs and is timed, not its speed (the interpreter)
    reps = {"min_reps": 1, "warmup": False} if tiny else {}
    rows = []
    for B, T, N in shapes:
        gen = torch.Generator().manual_seed(0)
        base = torch.rand(B, T, N, generator=gen, dtype=torch.float32)
        lengths = {"demo_lengths": torch.randint(1, N + 1, (B,), generator=gen),
                   "learner_lengths": torch.randint(1, T + 1, (B,), generator=gen)}
        paths = []  # (method, backend, variant, device, fn of a cost)
        for variant, smooth in (("hard", 0.0), ("smooth", 0.3)):
            backends = ["torch"]
            if _triton.available():
                backends.append("triton")
            backends.append("native")  # CPU tensors
            for backend in backends:
                dev = torch.device("cpu") if backend == "native" else device
                if backend == "native" and smooth:
                    continue  # the native kernels are ORCA's hard variant
                paths.append(("orca", backend, variant, dev,
                              lambda c, kw, b=backend, s=smooth: orca_rewards(
                                  c, backend=b, smooth=s, tau=1.0, **kw)))
        for name in reward_fn_names():
            if name == "orca":
                continue
            fn = get_reward_fn(name)
            paths.append((name, "default", "default", device, lambda c, kw, f=fn: f(c, **kw)))
        for method, backend, variant, dev, fn in paths:
            cost = base.to(dev)
            kw = {k: v.to(dev) for k, v in lengths.items()}
            row = {"method": method, "backend": backend, "variant": variant, "device": str(dev),
                   "shape": [B, T, N]}
            try:
                row["forward_s"] = _median_s(lambda: fn(cost, kw), dev, budget, **reps)
                c = cost[:1].clone().requires_grad_()  # does it differentiate?
                out = fn(c, {k: v[:1] for k, v in kw.items()})
                if isinstance(out, tuple):
                    out = out[0]
                if out.requires_grad:
                    def step():
                        cc = cost.clone().requires_grad_()
                        r = fn(cc, kw)
                        (r[0] if isinstance(r, tuple) else r).sum().backward()
                    row["forward_backward_s"] = _median_s(step, dev, budget, **reps)
            except Exception as err:  # a path that cannot run here is recorded, not fatal
                row["error"] = f"{type(err).__name__}: {str(err)[:300]}"
            rows.append(row)
            print(json.dumps(row), flush=True)
        for row in rows:  # ratios to ORCA's torch path, same shape and variant
            ref = next((r for r in rows if r["method"] == "orca" and r["backend"] == "torch"
                        and r["shape"] == row["shape"]
                        and r["variant"] == (row["variant"] if row["method"] == "orca"
                                             else "hard")), None)
            for key in ("forward_s", "forward_backward_s"):
                if ref is not None and key in row and key in ref:
                    row[key.replace("_s", "_vs_torch")] = row[key] / ref[key]
    return rows


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("part", choices=("exact", "time"))
    parser.add_argument("--device", default="cuda")
    parser.add_argument("--out", required=True)
    parser.add_argument("--tiny", action="store_true")
    args = parser.parse_args(argv)
    device = torch.device(args.device)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    if args.part == "exact":
        if args.tiny and importlib.util.find_spec("triton") is None:  # as the tests skip
            (out / "exactness.json").write_text(json.dumps(
                {**device_info(device), "tiny": True, "skipped": "triton is not installed"}))
            print("exactness: skipped (triton is not installed: pip install -e .[triton])")
            return 0
        cases = exact(device, args.tiny)
        bad = [c for c in cases if not (c["forward_equal"] and c["backward_equal"])]
        payload = {**device_info(device), "tiny": args.tiny, "cases": cases,
                   "failed": len(bad), "seconds": time.perf_counter() - t0}
        (out / "exactness.json").write_text(json.dumps(payload, indent=1))
        print(f"exactness: {len(cases) - len(bad)}/{len(cases)} cases exact"
              + (f"; FAILED: {bad}" if bad else ""))
        return 1 if bad else 0
    rows = timing(device, args.tiny)
    payload = {**device_info(device), "tiny": args.tiny, "rows": rows,
               "seconds": time.perf_counter() - t0}
    (out / "timing.json").write_text(json.dumps(payload, indent=1))
    failed = [r for r in rows if "error" in r]
    print(f"timing: {len(rows) - len(failed)}/{len(rows)} paths timed"
          + "".join(f"\n  {r['method']}/{r['backend']}/{r['variant']}: {r['error']}"
                    for r in failed))
    return 0


if __name__ == "__main__":
    sys.exit(main())
