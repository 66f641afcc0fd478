"""The reduced protocol: a CPU-sized version of the paper's Metaworld comparison.

State SAC (:data:`~orca_torch.agents.FAST_SAC`), Metaworld state features as the reward's
embedding, misaligned scripted-expert demos, ORCA against TemporalOT on a few easy tasks
and seeds, a fixed step budget. Runs go to ``OUT/<task>/<reward>/seed<k>``, several at once
(one thread each); the table of final normalised returns is printed and written to
``OUT/table.md``. Re-running skips finished runs and resumes unfinished ones.
"""

from __future__ import annotations

import csv
import json
import math
from concurrent.futures import ProcessPoolExecutor
from dataclasses import replace
from multiprocessing import get_context
from pathlib import Path

import numpy as np

from orca_torch.training.evaluate import iqm
from orca_torch.training.loop import TrainConfig, train

__all__ = ["protocol_configs", "run_protocol", "protocol_table"]

DEFAULT_TASKS = ("door-close-v3", "button-press-v3")
DEFAULT_REWARDS = ("orca", "temporal_ot")


def protocol_configs(out: str, *, tasks=DEFAULT_TASKS, rewards=DEFAULT_REWARDS, seeds=(0, 1),
                     steps: int = 25_000, misaligned: str = "fast:2", eval_every: int = 5_000,
                     eval_episodes: int = 10) -> list[TrainConfig]:
    base = TrainConfig(agent="sac", fast=True, steps=steps, misaligned=misaligned,
                       eval_every=eval_every, eval_episodes=eval_episodes,
                       checkpoint_every=eval_every, threads=1, progress=False)
    return [replace(base, task=t, reward=r, seed=s, out=str(Path(out) / t / r / f"seed{s}"))
            for t in tasks for r in rewards for s in seeds]


def _run_one(cfg: TrainConfig) -> dict:
    done = Path(cfg.out) / "done.json"
    if done.exists():
        return json.loads(done.read_text())
    try:
        resume = (Path(cfg.out) / "checkpoint.pt").exists()
        result = train(cfg, resume=resume)
    except Exception as err:  # one failed run must not kill the table
        result = {"error": f"{type(err).__name__}: {err}"}
        (Path(cfg.out) / "error.txt").write_text(result["error"])
        return result
    done.write_text(json.dumps(result))
    return result


def _final_episodes(run_dir: Path) -> tuple[list[float], float] | None:
    log = run_dir / "log.csv"
    if not log.exists():
        return None
    rows = list(csv.DictReader(log.open()))
    if not rows:
        return None
    last = rows[-1]
    return [float(last["norm_return"])], float(last["success_rate"])


def protocol_table(configs: list[TrainConfig]) -> str:
    """Markdown table: per task and reward, final normalised return (mean ± SE over seeds),
    its IQM over seeds, final success rate, and the last step reached."""
    cells: dict[tuple[str, str], list[tuple[float, float, int]]] = {}
    for cfg in configs:
        run = Path(cfg.out)
        log = run / "log.csv"
        if not log.exists():
            continue
        rows = list(csv.DictReader(log.open()))
        if rows:
            r = rows[-1]
            cells.setdefault((cfg.task, cfg.reward), []).append(
                (float(r["norm_return"]), float(r["success_rate"]), int(r["step"])))
    tasks = list(dict.fromkeys(c.task for c in configs))
    rewards = list(dict.fromkeys(c.reward for c in configs))
    head = "| task | " + " | ".join(f"{r} norm. return (IQM) / success" for r in rewards) + " |"
    lines = [head, "|---|" + "---|" * len(rewards)]
    means: dict[str, list[float]] = {r: [] for r in rewards}
    for t in tasks:
        row = [t]
        for r in rewards:
            vals = cells.get((t, r), [])
            if not vals:
                row.append("-")
                continue
            x = np.array([v[0] for v in vals])
            se = x.std(ddof=1) / math.sqrt(len(x)) if len(x) > 1 else 0.0
            succ = np.mean([v[1] for v in vals])
            steps = min(v[2] for v in vals)
            means[r].extend(x.tolist())
            row.append(f"{x.mean():.2f} ± {se:.2f} ({iqm(x):.2f}) / {succ:.2f} "
                       f"[{len(x)} seeds, {steps} steps]")
        lines.append("| " + " | ".join(row) + " |")
    lines.append("| **mean** | " + " | ".join(
        f"{np.mean(means[r]):.2f}" if means[r] else "-" for r in rewards) + " |")
    return "\n".join(lines)


def run_protocol(configs: list[TrainConfig], *, jobs: int = 2) -> str:
    """Runs every config (``jobs`` at a time), then returns :func:`protocol_table`."""
    ctx = get_context("spawn")
    with ProcessPoolExecutor(max_workers=jobs, mp_context=ctx) as pool:
        for cfg, res in zip(configs, pool.map(_run_one, configs), strict=True):
            status = res.get("error") or (f"norm {res.get('norm_return', float('nan')):.2f}, "
                                          f"success {res.get('success_rate', float('nan')):.2f}")
            print(f"[protocol] {cfg.task} {cfg.reward} seed {cfg.seed}: {status}", flush=True)
    table = protocol_table(configs)
    out = Path(configs[0].out).parents[2]
    (out / "table.md").write_text(table + "\n")
    return table
