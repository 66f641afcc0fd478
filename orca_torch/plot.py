"""``orca-torch plot RUN_DIR...``: training curves and a logged episode's reward heatmaps.

Curves: the normalised return against env steps; runs sharing task and reward are averaged
(band: standard error over seeds; a lone run shows its evaluation episodes' standard error).
Heatmaps: for the latest (or a chosen) evaluation episode of each run, the cost matrix
between the learner's frames and the demo, the reward's assignment (ORCA's coverage, the
transport plan of OT / TemporalOT, DTW's path) and the per-step reward, side by side.
"""

from __future__ import annotations

import argparse
import os
from pathlib import Path

import torch

from orca_torch.training.curves import curves_figure, plot_curves, plots_name, run_label

__all__ = ["curves_figure", "plot_curves", "plot_episode", "plots_name", "register"]


def plot_episode(run: Path, out: Path, episode: Path | None = None) -> Path:
    """Cost matrix, assignment and rewards of one logged evaluation episode of ``run``."""
    import copy

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from orca_torch.rewards import RewardSchedule
    from orca_torch.training.build import rebuild_reward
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
    module = rebuild_reward(run)  # from the run's config and demos: no pickled code runs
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
    fig.suptitle(f"{run_label(run)}, step {ep['step']}")
    fig.tight_layout()
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return out


def _frame_reward(run: Path) -> bool:
    """Whether the run's reward compares frames (its saved config says so)."""
    import json

    try:
        return json.loads((run / "config.json").read_text()).get("reward_input") == "pixels"
    except (OSError, ValueError):
        return False


def _main(args: argparse.Namespace) -> int:
    from orca_torch.errors import UsageError

    runs = [Path(r) for r in args.runs]
    expanded = []
    names: dict[Path, str] = {}  # each run's episode plot is named by its path in the input
    for r in runs:  # a protocol directory: every run below it
        if not r.is_dir():
            raise UsageError(f"{r} is not a directory (expected a run or sweep directory)")
        if (r / "config.json").exists():
            expanded.append(r)
            names[r] = r.resolve().name
        else:
            for p in sorted(r.rglob("config.json")):
                expanded.append(p.parent)
                names[p.parent] = "_".join(p.parent.relative_to(r).parts)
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
            if _frame_reward(run):
                print(f"no episode plot for {run}: its reward compares frames "
                      f"(--reward-input pixels) and evaluation episodes are saved as states")
                continue
            print(f"wrote {plot_episode(run, out / f'episode_{names[run]}.png')}")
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
