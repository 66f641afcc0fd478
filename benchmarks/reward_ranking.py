"""Does a run's reward rank the scripted expert above what its agent did?

When a run learns nothing, two causes look alike from the curves: the reward may not prefer
the task's solution (a reward problem), or it does and the agent never found it (an
optimisation problem: the spec says ORCA alone can stall in a bad basin). This scores, with
the run's own reward module (``reward.pt``: its demos, features and options), fresh
scripted-expert rollouts on scenes the demo was not recorded on, and the run's saved
evaluation episodes (``episodes/eval_*.pt``). Returns are shown relative to the experts'
mean (for costs, the experts' mean over the agent's), so the first-episode scale factor
cancels: 1 is as good as the experts, and lower is worse. ``--also`` scores the same trajectories
with other rewards built for the run (e.g. ``temporal_ot``).

    python benchmarks/reward_ranking.py runs/p50k2/window-open-v3/orca/seed0 --also temporal_ot \
        --out benchmarks/results/reward_ranking_window-open.json

A run whose evaluation episodes score far below the experts, while its training return
rose, has a reward that ranks correctly and an agent that did not get there.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path


def _score(module, states):
    """Summed reward of one trajectory ``(T+1, S)`` (reset frame first)."""
    import torch

    with torch.no_grad():
        return float(module(states[1:], initial=states[0]).sum())


def _stages(module):
    from orca_torch.rewards import RewardSchedule

    if isinstance(module, RewardSchedule):
        return [(m.method, m) for m in module.stages]
    return [(module.method, module)]


def rank_run(run_dir: Path, expert_seeds: list[int], also: list[str]) -> dict:
    import torch

    from orca_torch.tasks import collect_demo
    from orca_torch.training import loop
    from orca_torch.training.config import TrainConfig

    cfg_dict = json.loads((run_dir / "config.json").read_text())
    cfg = TrainConfig.from_dict(cfg_dict)
    if not (run_dir / "reward.pt").exists():
        raise SystemExit(f"{run_dir} has no reward.pt: only sequence-reward runs can be "
                         f"ranked (gaifo and env runs have no reward module to load).")
    modules = _stages(torch.load(run_dir / "reward.pt", weights_only=False))
    demos = loop.build_demos(cfg) if also else []
    for name in also:
        if name == cfg.reward:
            continue  # the run's own module is scored already
        other = TrainConfig.from_dict({**cfg_dict, "reward": name, "scale": "auto"})
        modules.append((f"{name} (--also)", loop.build_reward(other, demos)))
    episodes = sorted((run_dir / "episodes").glob("eval_*.pt"))
    if not episodes:
        raise SystemExit(f"{run_dir}/episodes holds no eval_*.pt to score.")
    demo_dim = None
    experts = {}
    for s in expert_seeds:
        states = collect_demo(cfg.task, seed=s, pixels=False).get("state")
        demo_dim = states.shape[-1]
        experts[s] = states
    learners = {}
    for path in episodes:
        ep = torch.load(path, weights_only=False)
        learners[int(ep["step"])] = ep["observation"][:, :demo_dim].to(torch.float32)
    out = {"run": str(run_dir), "task": cfg.task, "reward": cfg.reward,
           "expert_seeds": expert_seeds, "rewards": {}}
    for name, module in modules:
        # the first trajectory a first-episode scale sees fixes its factor: every return
        # below is divided by the experts' mean, so the factor cancels
        ex = {s: _score(module, x) for s, x in experts.items()}
        le = {k: _score(module, x) for k, x in learners.items()}
        ref = sum(ex.values()) / len(ex)
        if ref == 0:
            raise SystemExit(f"{name}: the experts' mean return is 0; nothing to compare with.")
        # rewards (ORCA, > 0): agent / expert; costs (OT, < 0): expert / agent; either way
        # 1 is the expert's and a smaller number is a worse trajectory
        def rel(v: float, r: float = ref) -> float:
            return v / r if r > 0 else (r / v if v != 0 else float("inf"))

        out["rewards"][name] = {
            "expert_returns": ex, "eval_returns": le,
            "expert_relative": {s: rel(v) for s, v in ex.items()},
            "eval_relative": {k: rel(v) for k, v in le.items()},
        }
    return out


def _print(res: dict) -> None:
    print(f"{res['run']} ({res['task']}, --reward {res['reward']}): return relative to the "
          f"experts' mean (1 = as good as the expert, lower = worse; for costs, expert / agent)")
    for name, r in res["rewards"].items():
        ex = ", ".join(f"{v:.2f}" for v in r["expert_relative"].values())
        ev = ", ".join(f"{k}: {v:.2f}" for k, v in r["eval_relative"].items())
        print(f"  {name}: experts {ex}; the agent's eval episodes by step {ev}")


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("runs", nargs="+", type=Path,
                   help="run directories (OUT/<task>/<reward>/seed<k>)")
    p.add_argument("--expert-seeds", type=int, nargs="+", default=[7, 8],
                   help="scenes of the fresh expert rollouts (not the demo's seed 1000)")
    p.add_argument("--also", nargs="*", default=[], help="other rewards to score with")
    p.add_argument("--out", type=Path, default=None, help="write the results as JSON")
    args = p.parse_args(argv)
    results = []
    for run in args.runs:
        res = rank_run(run, args.expert_seeds, args.also)
        _print(res)
        results.append(res)
    if args.out is not None:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(results, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
