"""``orca-torch plot RUN_DIR...``: training curves and a logged episode's reward heatmaps.

Curves: the normalised return against env steps; runs sharing task and reward are averaged
(band: standard error over seeds; a lone run shows its evaluation episodes' standard error).
Heatmaps: for the latest (or a chosen) evaluation episode of each run, the cost matrix
between the learner's frames and the demo, the reward's assignment (ORCA's coverage, the
transport plan of OT / TemporalOT, DTW's path) and the per-step reward, side by side.
"""

from __future__ import annotations

import argparse
import json
import os
from collections import defaultdict
from pathlib import Path

import numpy as np
import torch

__all__ = ["curves_figure", "plot_curves", "plot_episode", "plots_name", "register"]


def _read_log(run: Path) -> dict[str, np.ndarray]:
    from orca_torch.training.logs import read_log

    rows = read_log(run / "log.csv")
    cols = {}
    for key in ("step", "norm_return", "norm_se", "success_rate"):
        cols[key] = np.array([float(r[key]) for r in rows])
    return cols


def _label(run: Path, *, with_task: bool = True) -> str:
    """What sets a run apart: reward, agent, the scale as the reward sees it (``auto`` and
    its choice alike), tau when given, the misalignment and the number of demos."""
    from orca_torch.training.config import scales_of

    cfg = json.loads((run / "config.json").read_text())
    extra = ""
    try:
        scales = [s for s in scales_of(cfg["reward"], cfg.get("scale", "auto")) if s is not None]
    except ValueError:
        scales = [cfg.get("scale")]
    if scales:
        extra += ", scale " + "+".join(dict.fromkeys(str(s) for s in scales))
    if cfg.get("tau") is not None:
        extra += f", tau {cfg['tau']:g}"
    if cfg.get("misaligned"):
        extra += f", {cfg['misaligned']}"
    if cfg.get("num_demos", 1) > 1 or len(cfg.get("demos", [])) > 1:
        extra += f", {max(cfg.get('num_demos', 1), len(cfg.get('demos', [])))} demos"
    label = f"{cfg['reward']} ({cfg['agent']}{extra})"
    return f"{cfg['task']} {label}" if with_task else label


def plot_curves(runs: list[Path], out: Path, *, labels: dict | None = None) -> Path:
    """Normalised return vs steps to ``out``: one panel per task, one curve per setting
    (the mean over its runs, ± the standard error over runs; one run: its evaluation's
    standard error), each evaluation a marker (so a run evaluated once shows a point).
    ``labels`` maps a run to its setting's name (a report's folder labels); by default the
    setting is read from the run's config. Runs with an empty log are left out."""
    import matplotlib.pyplot as plt

    fig = curves_figure(runs, labels=labels)
    fig.savefig(out, dpi=120)
    plt.close(fig)
    return out


def curves_figure(runs: list[Path], *, labels: dict | None = None):
    """The figure of :func:`plot_curves` (a matplotlib ``Figure``, not saved)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    panels: dict[str, dict[str, list[dict[str, np.ndarray]]]] = defaultdict(
        lambda: defaultdict(list))
    for run in map(Path, runs):
        if not (run / "log.csv").exists():
            continue
        log = _read_log(run)
        if not len(log["step"]):
            continue
        task = json.loads((run / "config.json").read_text())["task"]
        label = (labels or {}).get(run) or _label(run, with_task=False)
        panels[task][label].append(log)
    if not panels:
        raise FileNotFoundError(f"no log.csv with an evaluation in {[str(r) for r in runs]}")
    cols = min(3, len(panels))
    rows = -(-len(panels) // cols)
    fig, axes = plt.subplots(rows, cols, figsize=(5.5 * cols, 4 * rows), squeeze=False,
                             sharey=True)
    for ax in axes.flat[len(panels):]:
        ax.set_visible(False)
    every = sorted({label for groups in panels.values() for label in groups})
    colors = {label: f"C{i % 10}" for i, label in enumerate(every)}  # one colour per setting
    for ax, (task, groups) in zip(axes.flat, panels.items(), strict=False):
        for label, logs in groups.items():
            n = min(len(log["step"]) for log in logs)
            steps = logs[0]["step"][:n]
            vals = np.stack([log["norm_return"][:n] for log in logs])
            mean = vals.mean(0)
            se = ((vals.std(0, ddof=1) / np.sqrt(len(vals))) if len(vals) > 1
                  else logs[0]["norm_se"][:n])
            ax.plot(steps, mean, color=colors[label], marker="o", markersize=3,
                    label=f"{label} [{len(logs)} run{'s' * (len(logs) > 1)}]")
            if n == 1:  # no band to fill: the standard error as an error bar
                ax.errorbar(steps, mean, yerr=se, color=colors[label], capsize=3, lw=1)
            else:
                ax.fill_between(steps, mean - se, mean + se, color=colors[label], alpha=0.2)
        ax.set_title(task)
        ax.set_xlabel("env steps")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
    for row in axes:
        row[0].set_ylabel("normalised return")
    fig.tight_layout()
    return fig


def plots_name(runs: list[str | Path]) -> str:
    """The name of the plotted runs in file names: the folder names given, joined by
    ``+`` (``door-close-v3-orca-s0``, ``a+b``); a long list is shortened, made unique by
    a hash of all of them."""
    import hashlib

    names = [Path(r).resolve().name or "root" for r in runs]
    joined = "+".join(dict.fromkeys(names))
    if len(joined) <= 80:
        return joined
    digest = hashlib.sha1("\n".join(str(Path(r).resolve()) for r in runs).encode()).hexdigest()
    return f"{names[0][:40]}+{len(names) - 1}-more-{digest[:8]}"


def plot_episode(run: Path, out: Path, episode: Path | None = None) -> Path:
    """Cost matrix, assignment and rewards of one logged evaluation episode of ``run``."""
    import copy

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from orca_torch.rewards import RewardSchedule
    from orca_torch.training.checkpoint import load_checkpoint_file

    episodes = sorted((run / "episodes").glob("eval_*.pt"))
    if episode is None:
        if not episodes:
            raise FileNotFoundError(f"{run} has no logged episodes (episodes/eval_*.pt)")
        episode = episodes[-1]
    ep = load_checkpoint_file(episode, "logged episode")
    if not (run / "reward.pt").exists():
        raise FileNotFoundError(
            f"{run} has no reward.pt (runs with --reward env or gaifo have no sequence "
            f"reward to draw)"
        )
    module = load_checkpoint_file(run / "reward.pt", "reward module")
    method = ep["method"]
    if isinstance(module, RewardSchedule):
        module = next(m for m in module.stages if m.method == method)
    module = copy.deepcopy(module)
    module.scale, module.reward_limit = None, None  # the raw rewards, whatever the run's scale
    obs = ep["observation"]  # (T+1, S): the reset frame, then the frame after each step
    with torch.no_grad():
        rewards, info = module(obs[1:][None], initial=obs[:1], return_info=True)
    d = int(info["demo_index"].reshape(-1)[0])
    cost, assignment, rewards = info["cost"][0, d], info["assignment"][0, d], rewards[0]
    fig, axes = plt.subplots(1, 3, figsize=(13, 4))
    name = f"{method} assignment" + (" (coverage)" if method == "orca" else "")
    for ax, mat, title in ((axes[0], cost, "cost C[t, j]"), (axes[1], assignment, name)):
        im = ax.imshow(mat.T.numpy(), aspect="auto", origin="lower", cmap="viridis")
        ax.set_xlabel("learner step t")
        ax.set_ylabel("demo frame j")
        ax.set_title(title)
        fig.colorbar(im, ax=ax)
    axes[2].plot(rewards.numpy(), label=f"{method} reward (unscaled)")
    axes[2].plot(ep["success"].float().numpy() * float(rewards.max()), "--", label="success")
    axes[2].set_xlabel("learner step t")
    axes[2].legend(fontsize=7)
    fig.suptitle(f"{_label(run)}, step {ep['step']}")
    fig.tight_layout()
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return out


def _main(args: argparse.Namespace) -> int:
    from orca_torch.cli import UsageError

    runs = [Path(r) for r in args.runs]
    expanded = []
    for r in runs:  # a protocol directory: every run below it
        if not r.is_dir():
            raise UsageError(f"{r} is not a directory (expected a run or sweep directory)")
        if (r / "config.json").exists():
            expanded.append(r)
        else:
            expanded += [p.parent for p in sorted(r.rglob("config.json"))]
    if not expanded:
        raise UsageError(f"no run directories (with config.json) under {args.runs}")
    expanded = [r for r in expanded if (r / "log.csv").exists()] or expanded
    # beside the runs (their common parent's plots/), named after them: plotting another
    # run never overwrites this one's
    if args.out is not None:
        out = Path(args.out)
    else:
        parent = Path(os.path.commonpath([str(r.resolve().parent) for r in runs]))
        out = parent / "plots"
    out.mkdir(parents=True, exist_ok=True)
    path = plot_curves(expanded, out / f"curves_{plots_name(runs)}.png")
    print(f"wrote {path}")
    for run in expanded:
        episodes = run / "episodes"
        if (not args.no_episodes and episodes.exists() and any(episodes.iterdir())
                and (run / "reward.pt").exists()):
            name = "_".join(run.resolve().parts[-3:]).replace("/", "_")
            print(f"wrote {plot_episode(run, out / f'episode_{name}.png')}")
    return 0


def register(subparsers) -> None:
    """Adds ``plot`` to the ``orca-torch`` command."""
    p = subparsers.add_parser("plot", help="training curves and reward heatmaps of runs",
                              description=__doc__.split("\n\n")[1])
    p.add_argument("runs", nargs="+", metavar="RUN_DIR",
                   help="run directories (or a directory holding several, e.g. runs/protocol)")
    p.add_argument("--out", default=None,
                   help="folder of the PNGs (default: plots/ beside the runs, i.e. in their "
                        "common parent); files are named after the runs plotted "
                        "(curves_RUN.png, episode_*.png)")
    p.add_argument("--no-episodes", action="store_true", help="curves only")
    p.set_defaults(func=_main)
