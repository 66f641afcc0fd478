"""Training curves of runs: the normalised return against env steps.

Runs sharing task and reward are averaged (band: standard error over seeds; a lone run
shows its evaluation episodes' standard error). Used by ``orca-torch plot`` and by the
protocol's report; needs matplotlib (the ``plot`` extra).
"""

from __future__ import annotations

import json
from collections import defaultdict
from pathlib import Path

import numpy as np

__all__ = ["curves_figure", "plot_curves", "plots_name", "run_label"]


def _read_log(run: Path) -> dict[str, np.ndarray]:
    from orca_torch.training.logs import read_log

    rows = read_log(run / "log.csv")
    cols = {}
    for key in ("step", "norm_return", "norm_se", "success_rate"):
        cols[key] = np.array([float(r[key]) for r in rows])
    return cols


def run_label(run: Path, *, with_task: bool = True) -> str:
    """What sets a run apart: reward, agent, the scale as the reward sees it (``auto`` and
    its choice alike), tau when given, the misalignment and the number of demos."""
    from orca_torch.rewards.spec import RewardSpec

    cfg = json.loads((run / "config.json").read_text())
    extra = ""
    try:
        scales = [s for s in RewardSpec.of_saved(cfg).module_scales if s is not None]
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
        label = (labels or {}).get(run) or run_label(run, with_task=False)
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


