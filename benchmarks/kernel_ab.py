"""A/B of two revisions' kernels: per-rollout time of ORCA's public paths, each revision's
``orca_torch`` in its own process and its own kernel cache, the two alternating.

Revision ``A`` and ``B`` are git revisions (``HEAD~1``, a hash, a branch) or ``WORKTREE``
(this checkout as it is, uncommitted edits included: the result records HEAD and a hash of
``git diff HEAD``; the checkout is read live, so do not edit it during a run). The result's
``command`` names the commits, so it reruns the same code. Each committed one is exported with
``git archive`` into a temporary directory; a child process imports ``orca_torch`` from
there (checked: it refuses to time any other copy) and times the paths of
``benchmarks/kernel_targets.py`` with this checkout's harness, so that both sides run the
same timing code. Each side builds its kernels into its own ``ORCA_TORCH_CACHE`` before the
first round.

This machine's speed drifts by up to 2x within minutes, so one side timed minutes after
the other says little. Each round times A and then B, or B and then A (the order alternates
by round), in fresh processes, and the figure is the median over rounds of that round's
time ratio B / A, beside the spread of the ratios. Below 1: B is faster.

    python -m benchmarks.kernel_ab --a HEAD~1 --b WORKTREE [--rounds 8] [--threads 2] \
        [--paths "hard fwd 1x125x50" "smooth fwd 256x100x100"] [--march native] \
        [--out benchmarks/results/kernel_ab.json]
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
WORKTREE = "WORKTREE"


def _cases():
    from benchmarks.kernel_targets import CONTEXT, TARGETS

    return {f"{p} {B}x{T}x{N}": (p, B, T, N) for p, B, T, N, _ in TARGETS + CONTEXT}


def child(tree: str, paths: list[str], threads: int, min_time: float) -> dict:
    """Times ``paths`` once each with the ``orca_torch`` of ``tree``: us per rollout."""
    import torch

    import orca_torch
    from benchmarks.kernel_targets import _fn, _time
    from benchmarks.machine import machine
    from orca_torch.functional import _native

    where = Path(orca_torch.__file__).resolve()
    if where.parent != Path(tree).resolve() / "orca_torch":
        raise SystemExit(f"imported orca_torch from {where}, not from {tree}: a path entry "
                         "ahead of PYTHONPATH shadows the revision under test")
    if not _native.available():
        raise SystemExit(f"native kernels unavailable: {_native.unavailable_reason()}")
    torch.manual_seed(0)
    torch.set_num_threads(threads)
    cases = _cases()
    us = {}
    for name in paths:
        path, B, T, N = cases[name]
        grad = path.endswith("fwd+bwd") or path == "autograd floor"
        inputs = [(torch.rand(B, T, N) * 2).requires_grad_(grad) for _ in range(4)]
        us[name] = _time(_fn(path), inputs, min_time, 1) / B * 1e6
    return {"us_per_rollout": us, "machine": machine(), "orca_torch": str(where.parent)}


def _git(*args: str) -> str:
    return subprocess.run(["git", *args], cwd=ROOT, capture_output=True, text=True,
                          check=True).stdout


def _export(rev: str, into: Path) -> tuple[str, str]:
    """(the directory to import ``orca_torch`` from, the commit, or for ``WORKTREE``
    "WORKTREE at <HEAD> + diff <hash>" / "WORKTREE at <HEAD>, clean")."""
    if rev == WORKTREE:
        import hashlib

        head = _git("rev-parse", "HEAD").strip()
        diff = _git("diff", "HEAD", "--", "orca_torch")
        state = (f"diff sha1 {hashlib.sha1(diff.encode()).hexdigest()[:12]}" if diff
                 else "clean")
        return str(ROOT), f"{WORKTREE} at {head} ({state} orca_torch)"
    commit = subprocess.run(["git", "rev-parse", "--verify", f"{rev}^{{commit}}"], cwd=ROOT,
                            capture_output=True, text=True)
    if commit.returncode:
        raise SystemExit(f"--a/--b: {rev!r} is not a revision of {ROOT} "
                         f"({commit.stderr.strip()}); give a commit, a branch, HEAD~k or "
                         f"{WORKTREE}")
    commit = commit.stdout.strip()
    into.mkdir(parents=True)
    archive = subprocess.run(["git", "archive", commit, "orca_torch"], cwd=ROOT,
                             capture_output=True, check=True).stdout
    subprocess.run(["tar", "-x", "-C", str(into)], input=archive, check=True)
    return str(into), commit


def _run_child(tree: str, cache: str, args, paths: list[str]) -> dict:
    # -P: the script's own folder (benchmarks/) not first on sys.path, where its modules
    # (machine, report, plots) could shadow others
    env = dict(os.environ, ORCA_TORCH_CACHE=cache, ORCA_TORCH_MARCH=args.march,
               PYTHONPATH=os.pathsep.join([tree, str(ROOT)]))
    proc = subprocess.run(
        [sys.executable, "-P", str(Path(__file__).resolve()), "--child", tree, "--threads",
         str(args.threads), "--min-time", str(args.min_time), "--paths", *paths],
        capture_output=True, text=True, env=env, cwd=tempfile.gettempdir())
    if proc.returncode:
        raise SystemExit(f"child of {tree}: {proc.stderr[-2000:]}")
    return json.loads(proc.stdout.strip().splitlines()[-1])


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--a", default="HEAD", help="the baseline revision (default HEAD)")
    ap.add_argument("--b", default=WORKTREE, help=f"the revision under test (default "
                                                   f"{WORKTREE}: this checkout as it is)")
    ap.add_argument("--paths", nargs="+", default=None,
                    help="cases of benchmarks/kernel_targets.py (default: all)")
    ap.add_argument("--rounds", type=int, default=8,
                    help="rounds of A and B (order AB, BA, AB, ...: an even count balances)")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--min-time", type=float, default=0.1)
    ap.add_argument("--march", default="native", help="ORCA_TORCH_MARCH of both builds")
    ap.add_argument("--out", default=None, help="write the result JSON here")
    ap.add_argument("--child", default=None, help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    cases = _cases()
    paths = args.paths or list(cases)
    unknown = [p for p in paths if p not in cases]
    if unknown:
        raise SystemExit(f"--paths: unknown {unknown}; the cases are {list(cases)}")
    if args.child:
        print(json.dumps(child(args.child, paths, args.threads, args.min_time)))
        return {}
    if args.rounds < 1:
        raise SystemExit(f"--rounds must be >= 1, got {args.rounds}")
    with tempfile.TemporaryDirectory(prefix="kernel_ab_") as tmp:
        res = _ab(args, paths, Path(tmp))
    if args.out:
        Path(args.out).write_text(json.dumps(res, indent=1) + "\n")
    print(markdown(res))
    return res


def _ab(args, paths: list[str], tmp: Path) -> dict:
    sides = {}
    for key, rev in (("A", args.a), ("B", args.b)):
        tree, commit = _export(rev, tmp / f"src_{key}")
        sides[key] = {"rev": rev, "commit": commit, "tree": tree,
                      "cache": str(tmp / f"cache_{key}")}
    for s in sides.values():  # builds the kernels outside the timed rounds
        first = _run_child(s["tree"], s["cache"], argparse.Namespace(
            threads=args.threads, min_time=0.001, march=args.march), paths[:1])
        s["machine"], s["imported"] = first["machine"], first["orca_torch"]

    times = {k: {p: [] for p in paths} for k in sides}
    try:
        from tqdm import tqdm
    except ImportError:  # the progress bar is optional
        def tqdm(x, **_):
            return x
    for r in tqdm(range(args.rounds), desc="A/B rounds"):
        for key in ("AB" if r % 2 == 0 else "BA"):
            res = _run_child(sides[key]["tree"], sides[key]["cache"], args, paths)
            for p in paths:
                times[key][p].append(res["us_per_rollout"][p])

    rows = []
    for p in paths:
        ratios = [b / a for a, b in zip(times["A"][p], times["B"][p], strict=True)]
        rows.append({"path": p, "us_A": round(statistics.median(times["A"][p]), 3),
                     "us_B": round(statistics.median(times["B"][p]), 3),
                     "ratio_B_over_A": round(statistics.median(ratios), 4),
                     "ratio_min": round(min(ratios), 4), "ratio_max": round(max(ratios), 4)})
    given = {**vars(args), "paths": paths,  # the commits, not the names typed
             **{k.lower(): (s["commit"] if s["rev"] != WORKTREE else WORKTREE)
                for k, s in sides.items()}}
    return {
        "what": "A/B of two revisions' orca_rewards paths: median over rounds of time(B) / "
                "time(A), each round both sides in fresh processes (order alternating); "
                "below 1: B faster",
        "command": "python -m benchmarks.kernel_ab " + " ".join(
            f"--{k.replace('_', '-')} " + (" ".join(f'"{x}"' for x in v)
                                           if isinstance(v, list) else str(v))
            for k, v in given.items() if k not in ("out", "child") and v is not None),
        "sides": {k: {n: s[n] for n in ("rev", "commit", "imported", "machine")}
                  for k, s in sides.items()},
        "rows": rows,
    }


def markdown(res: dict) -> str:
    m = res["sides"]["A"]["machine"]
    a, b = (c if c.startswith(WORKTREE) else c[:10]
            for c in (res["sides"][k]["commit"] for k in "AB"))
    lines = [f"CPU: {m['cpu']} ({', '.join(m['isa'])}), {m['threads']} threads, torch "
             f"{m['torch']}; A = {a}, B = {b}; `{res['command']}`", "",
             "| path | A us/rollout | B us/rollout | B / A (median) | B / A range |",
             "|---|---|---|---|---|"]
    for r in res["rows"]:
        lines.append(f"| {r['path']} | {r['us_A']:.3g} | {r['us_B']:.3g} | "
                     f"{r['ratio_B_over_A']:.3f} | {r['ratio_min']:.3f}-{r['ratio_max']:.3f} |")
    return "\n".join(lines)


if __name__ == "__main__":
    main()
