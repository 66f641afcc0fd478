"""Checks of an installed orca_torch, run by the python of a fresh venv, outside the checkout.

``python installed_checks.py PART [--checkout DIR]``, PART one of:

- ``base``: the package alone (from the wheel or the sdist). The native kernels compile from
  the installed files and agree with the torch paths on a random ragged batch (ORCA hard and
  smooth, forward and backward; DTW and TemporalOT against a process with
  ``ORCA_TORCH_NATIVE=0``); ``orca-torch quickstart`` prints its table and the backend;
  ``import orca_torch.transforms`` works; ``orca-torch --help`` imports no torch; a command of
  a missing extra says which extra to install.
- ``envs``: README's demo and training commands at tiny size, then ``protocol --report``.
- ``plot``: ``orca-torch plot`` of a committed run (no simulator installed).
- ``cluster``: a tiny protocol through a local Ray instance.
- ``triton``: the Triton kernels in the interpreter against the torch path.

Each part exits non-zero with the reason on the first failure.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

TINY_AGENT = ["--agent-opt", "random_steps=100", "--agent-opt", "hidden=16",
              "--agent-opt", "batch_size=16", "--eval-episodes", "1"]


def fail(message: str) -> None:
    print(f"FAILED: {message}", file=sys.stderr)
    sys.exit(1)


def run(*cmd: str, env: dict | None = None, expect: int = 0) -> subprocess.CompletedProcess:
    """Runs a command of the venv; a wrong exit code fails the check with its output."""
    proc = subprocess.run(cmd, capture_output=True, text=True, env={**os.environ, **(env or {})})
    if proc.returncode != expect:
        fail(f"{' '.join(cmd)} exited {proc.returncode} (expected {expect}):\n"
             f"{proc.stdout[-3000:]}\n{proc.stderr[-3000:]}")
    return proc


def command(name: str) -> str:
    """The venv's console script (what ``pip install`` put beside its python)."""
    path = Path(sys.executable).with_name(name)
    if not path.exists():
        fail(f"the console script {name} was not installed beside {sys.executable}")
    return str(path)


def check_outside(checkout: Path | None) -> None:
    import orca_torch

    where = Path(orca_torch.__file__).resolve()
    if checkout is not None and checkout.resolve() in where.parents:
        fail(f"orca_torch was imported from the checkout ({where}), not the installed package")
    print(f"orca_torch {orca_torch.__version__} from {where.parent}")


NATIVE_CASE = r"""
import sys, torch
from orca_torch.functional import dtw_rewards, temporal_ot_rewards
data = torch.load(sys.argv[1])
cost, lengths = data["cost"], data["lengths"]
torch.save({"dtw": dtw_rewards(cost, demo_lengths=lengths),
            "temporal_ot": temporal_ot_rewards(cost, demo_lengths=lengths)}, sys.argv[2])
"""


def part_base(checkout: Path | None) -> None:
    import warnings

    warnings.simplefilter("error", RuntimeWarning)  # a fallback warning fails the check
    import torch

    import orca_torch.functional as F

    info = F.native_info()
    if not info.available:
        fail(f"the native kernels did not build from the installed files: {info.reason}")
    print(f"native kernels: {info.build} -> {info.library}")
    g = torch.Generator().manual_seed(0)
    cost = torch.rand(37, 23, 11, generator=g, dtype=torch.float64) * 3  # (M, T, N), 37: lanes + tail
    lengths = torch.randint(1, 12, (37,), generator=g)
    for smooth in (0.0, 0.1):
        out = {}
        for backend in ("native", "torch"):
            c = cost.clone().requires_grad_(True)
            r = F.orca_rewards(c, tau=0.7, demo_lengths=lengths, smooth=smooth, log=True,
                               backend=backend)
            (grad,) = torch.autograd.grad(r.sum(), c)
            out[backend] = (r.detach(), grad)
        for a, b, what in zip(out["native"], out["torch"], ("rewards", "gradient"), strict=True):
            if not torch.allclose(a, b, rtol=1e-9, atol=1e-9):
                fail(f"ORCA smooth={smooth}: native and torch {what} differ by "
                     f"{(a - b).abs().max().item():.3g}")
    with tempfile.TemporaryDirectory() as tmp:
        case, native_out, torch_out = (Path(tmp) / n for n in ("in.pt", "native.pt", "torch.pt"))
        torch.save({"cost": cost, "lengths": lengths}, case)
        script = Path(tmp) / "case.py"
        script.write_text(NATIVE_CASE)
        run(sys.executable, str(script), str(case), str(native_out))
        run(sys.executable, str(script), str(case), str(torch_out), env={"ORCA_TORCH_NATIVE": "0"})
        a, b = torch.load(native_out), torch.load(torch_out)
        for name in a:
            if not torch.allclose(a[name], b[name], rtol=1e-7, atol=1e-9):
                fail(f"{name}: the native kernel and the torch path differ by "
                     f"{(a[name] - b[name]).abs().max().item():.3g}")
    print("native == torch: ORCA hard and smooth (forward, backward), DTW, TemporalOT")

    import orca_torch.transforms  # noqa: F401
    from orca_torch import ORCAReward

    demo = torch.rand(20, 5, generator=g)
    reward = ORCAReward(demo, metric="euclidean")
    r = reward(torch.rand(2, 30, 5, generator=g))
    if r.shape != (2, 30) or not torch.isfinite(r).all():
        fail(f"ORCAReward gave {tuple(r.shape)} / non-finite rewards")
    print("import orca_torch.transforms, ORCAReward: ok")

    out = run(command("orca-torch"), "quickstart").stdout
    for needle in ("trajectory", "ORCA's ranking: in order >", "Backend: native C kernels"):
        if needle not in out:
            fail(f"orca-torch quickstart printed no {needle!r}:\n{out}")
    print("orca-torch quickstart: the table, on the native backend")

    probe = "import sys, orca_torch.cli as c; c.build_parser(['--help']); print('torch' in sys.modules)"
    if run(sys.executable, "-c", probe).stdout.strip() != "False":
        fail("orca-torch --help imports torch")
    run(command("orca-torch"), "--help")
    print("orca-torch --help imports no torch")


def part_base_without_envs() -> None:
    """With no extras, the commands of the envs extra name it (exit 2)."""
    for args in (["train", "--steps", "5000"], ["demos", "collect", "--task", "door-close-v3"]):
        err = run(command("orca-torch"), *args, expect=2).stderr
        if "pip install 'orca_torch[envs]'" not in err:
            fail(f"orca-torch {' '.join(args)} without the envs extra said:\n{err}")
    print("commands of a missing extra name it: ok")


def part_envs(work: Path) -> None:
    cli = command("orca-torch")
    demos = work / "demos"
    run(cli, "demos", "collect", "--task", "door-close-v3", "--seeds", "0", "--out", str(demos))
    demo = next(demos.glob("door-close-v3_seed0*.pt"), None)
    if demo is None:
        fail(f"demos collect wrote no demo into {demos}: {sorted(demos.iterdir())}")
    run(cli, "demos", "misalign", str(demo), "--speed", "fast", "--level", "2", "--seed", "0")
    out = work / "run"
    run(cli, "train", "--task", "door-close-v3", "--reward", "orca", "--misaligned", "fast:2",
        "--steps", "200", "--eval-every", "200", "--out", str(out), "--fast", "--threads", "1",
        *TINY_AGENT)
    result = json.loads((out / "result.json").read_text())
    print(f"orca-torch train: normalised return {result['norm_return']:.3g}, success rate "
          f"{result['success_rate']:.3g} after {result['step']} steps")
    sweep = work / "sweep"
    run(cli, "protocol", "--out", str(sweep), "--tasks", "door-close-v3", "--rewards", "orca",
        "--seeds", "1", "--steps", "200", "--eval-every", "200", "--jobs", "1", *TINY_AGENT)
    report = run(cli, "protocol", "--report", str(sweep)).stdout
    if "door-close-v3" not in report:
        fail(f"protocol --report printed no row of door-close-v3:\n{report}")
    print("orca-torch demos collect / misalign, train, protocol, protocol --report: ok")


def part_plot(work: Path, checkout: Path | None) -> None:
    if checkout is None:
        fail("the plot check needs --checkout (it plots a committed run)")
    run_dir = checkout / "docs" / "protocol" / "door-close-v3" / "orca" / "seed0"
    out = work / "plots"
    printed = run(command("orca-torch"), "plot", str(run_dir), "--out", str(out)).stdout
    pngs = sorted(out.glob("curves_*.png"))
    if not pngs or any(p.read_bytes()[:8] != b"\x89PNG\r\n\x1a\n" for p in pngs):
        fail(f"orca-torch plot wrote no curves PNG into {out}; it printed:\n{printed}")
    print("orca-torch plot of a committed run: ok")


def part_cluster(work: Path) -> None:
    sweep = work / "ray-sweep"
    run(command("orca-torch"), "protocol", "--out", str(sweep), "--tasks", "door-close-v3",
        "--rewards", "env", "--seeds", "1", "--steps", "150", "--eval-every", "150",
        "--jobs", "1", "--launcher", "ray", *TINY_AGENT)
    if not (sweep / "door-close-v3" / "env" / "seed0" / "result.json").exists():
        fail("the Ray sweep finished without the run's result.json")
    print("orca-torch protocol --launcher ray: ok")


def part_triton() -> None:
    os.environ["TRITON_INTERPRET"] = "1"
    import torch

    from orca_torch.functional import orca_rewards

    g = torch.Generator().manual_seed(0)
    cost = torch.rand(3, 13, 7, generator=g)
    lengths = torch.tensor([7, 4, 1])
    for smooth in (0.0, 0.2):
        a = orca_rewards(cost, demo_lengths=lengths, smooth=smooth, log=True, backend="triton")
        b = orca_rewards(cost, demo_lengths=lengths, smooth=smooth, log=True, backend="torch")
        if not torch.allclose(a, b, rtol=1e-5, atol=1e-5):
            fail(f"triton and torch differ by {(a - b).abs().max().item():.3g} (smooth={smooth})")
    print("triton (interpreter) == torch: ok")


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("part", choices=["base", "base-no-extras", "envs", "plot", "cluster", "triton"])
    p.add_argument("--checkout", type=Path, default=None, help="the source tree (never imported)")
    args = p.parse_args()
    here = Path.cwd().resolve()
    if args.checkout is not None and args.checkout.resolve() in [here, *here.parents]:
        fail(f"run the checks outside the checkout (cwd {Path.cwd()})")
    check_outside(args.checkout)
    with tempfile.TemporaryDirectory() as tmp:
        work = Path(tmp)
        if args.part == "base":
            part_base(args.checkout)
        elif args.part == "base-no-extras":
            part_base(args.checkout)
            part_base_without_envs()
        elif args.part == "envs":
            part_envs(work)
        elif args.part == "plot":
            part_plot(work, args.checkout)
        elif args.part == "cluster":
            part_cluster(work)
        else:
            part_triton()


if __name__ == "__main__":
    main()
