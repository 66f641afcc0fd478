"""``orca-torch quickstart``: ORCA on a synthetic demo, no simulator needed.

A demo walks through N subgoals on a 2-D curve. Learner trajectories replay it in order,
reversed, stopped halfway, sped up, slowed down and paused; the table shows each one's summed
reward under every registered reward method (ORCA first), so the failure modes the paper
describes can be seen in a second.
"""

from __future__ import annotations

import argparse
import math

import torch

from orca_torch.functional import cost_matrix, get_reward_fn, native_info, reward_fn_names


def synthetic_demo(num_frames: int = 20) -> torch.Tensor:
    """``(N, 2)`` points along a quarter circle: subgoals that must be reached in order."""
    angle = torch.linspace(0.0, math.pi / 2, num_frames, dtype=torch.float64)
    return torch.stack([angle.cos(), angle.sin()], dim=-1) * 4.0


def learner_trajectories(demo: torch.Tensor, seed: int = 0) -> dict[str, torch.Tensor]:
    """Named ``(2N, 2)`` trajectories (a fixed horizon of twice the demo's length).

    Each revisits the demo's frames in some order, with a little noise, and holds its last
    position until the horizon, as an agent in a fixed-length episode would.
    """
    N = demo.shape[0]
    horizon = 2 * N
    g = torch.Generator().manual_seed(seed)
    order = list(range(N))
    pause_at = N // 3
    index = {
        "in order": order,
        "sped up x2": order[::2] + [N - 1],
        "slowed down x2": [j for j in order for _ in range(2)],
        "paused midway": order[:pause_at] + [pause_at] * (N // 2) + order[pause_at:],
        "stopped halfway": order[: N // 2],
        "reversed": order[::-1],
        "never moves": [0],
    }
    out = {}
    for name, idx in index.items():
        idx = (idx + [idx[-1]] * horizon)[:horizon]  # hold the last position
        noise = 0.05 * torch.randn(horizon, demo.shape[1], generator=g, dtype=demo.dtype)
        out[name] = demo[idx] + noise
    return out


def run(num_frames: int = 20, tau: float = 0.5, seed: int = 0) -> dict[str, dict[str, float]]:
    """Summed rewards ``{trajectory: {method: sum_t r_t}}``."""
    demo = synthetic_demo(num_frames)
    trajs = learner_trajectories(demo, seed)
    x = torch.stack(list(trajs.values()))  # (B, T, 2)
    cost = cost_matrix(x, demo, metric="euclidean")  # (B, T, N)
    methods = ["orca"] + [m for m in reward_fn_names() if m != "orca"]
    table: dict[str, dict[str, float]] = {name: {} for name in trajs}
    for method in methods:
        config = {"tau": tau} if method == "orca" else {}
        rewards = get_reward_fn(method, **config)(cost)  # (B, T)
        for name, total in zip(trajs, rewards.sum(-1).tolist(), strict=True):
            table[name][method] = total
    return table


def format_table(table: dict[str, dict[str, float]]) -> str:
    methods = list(next(iter(table.values())))
    head = f"{'trajectory':<18}" + "".join(f"{m:>13}" for m in methods)
    lines = [head, "-" * len(head)]
    for name, row in table.items():
        lines.append(f"{name:<18}" + "".join(f"{row[m]:>13.4g}" for m in methods))
    return "\n".join(lines)


def _main(args: argparse.Namespace) -> int:
    table = run(args.frames, args.tau, args.seed)
    print(
        f"Summed rewards of learner trajectories against a {args.frames}-frame synthetic demo "
        f"(euclidean cost, ORCA tau={args.tau}; higher is better).\n"
    )
    print(format_table(table))
    ranking = sorted(table, key=lambda k: -table[k]["orca"])
    print("\nORCA's ranking: " + " > ".join(ranking))
    print("It rewards reaching every subgoal in order and then staying at the last one.")
    print("\n" + backend_line())
    return 0


def backend_line() -> str:
    """Which CPU backend computed the table (the native C kernels or the torch fallback)."""
    native = native_info()
    if native.available:
        return f"Backend: native C kernels ({native.build})."
    return (f"Backend: torch, the slower fallback: the native kernels are unavailable "
            f"({native.reason}).")


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "quickstart",
        help="ORCA vs the baselines on synthetic in-order / reversed / stopped trajectories",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--frames", type=int, default=20, help="demo length N (default 20)")
    p.add_argument("--tau", type=float, default=0.5, help="ORCA temperature (default 0.5)")
    p.add_argument("--seed", type=int, default=0, help="noise seed (default 0)")
    p.set_defaults(func=_main)
