"""Does a run's reward rank the scripted expert above what its agent did?

When a run learns nothing, two causes look alike from the curves: the reward may not prefer
the task's solution (a reward problem), or it does and the agent never found it (an
optimisation problem: the spec says ORCA alone can stall in a bad basin). This scores, with
the run's own reward module (``reward.pt``: its demos, features and options; each stage of
a schedule), the scripted expert on the scene of the run's saved evaluation episodes (the
first of each evaluation, ``episodes/eval_*.pt``) and those episodes. Each return is shown
relative to that expert's, so the first-episode scale factor cancels: 1 is as good as the
expert on the same scene, lower is worse (for costs, OT's negative rewards, the expert's
over the agent's). ``--expert-seeds`` adds experts on other scenes, to show how much the
scene alone moves the return; ``--also`` scores the same trajectories with other sequence
rewards built for the run (e.g. ``temporal_ot``).

    cd /work && python main/benchmarks/reward_ranking.py runs/p50k2/window-open-v3/orca/seed0 \\
        --also temporal_ot --out main/benchmarks/results/reward_ranking_window-open.json

A run whose evaluation episodes score far below the expert, while another run's successful
agents score near it under the same reward, has a reward that ranks correctly and an agent
that did not get there.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path


def _score(module, states) -> float:
    """Summed reward of one trajectory ``(T+1, S)`` (reset frame first)."""
    import torch

    with torch.no_grad():
        return float(module(states[1:], initial=states[0]).sum())


def _stages(module) -> list[tuple[str, object]]:
    from orca_torch.rewards import RewardSchedule

    if isinstance(module, RewardSchedule):
        return [(f"{m.method} (stage {i})", m) for i, m in enumerate(module.stages)]
    return [(module.method, module)]


def relative(value: float, reference: float) -> float | None:
    """``value`` against the expert's ``reference`` return: 1 as good, lower worse.

    Rewards (``reference > 0``): ``value / reference``. Costs (``reference < 0``):
    ``reference / value`` (None for a cost of exactly 0, better than any ratio says).
    """
    if reference == 0 or not math.isfinite(reference):
        raise ValueError(f"the expert's return is {reference}: nothing to compare with.")
    if value != 0 and (value > 0) != (reference > 0):
        raise ValueError(
            f"the return {value} and the expert's {reference} have opposite signs: this "
            f"reward is neither a reward nor a cost throughout, and a ratio means nothing.")
    if reference > 0:
        return value / reference
    return None if value == 0 else reference / value


def rank_run(run_dir: Path, expert_seeds: list[int], also: list[str]) -> dict:
    import torch

    from orca_torch.rewards.spec import RewardSpec
    from orca_torch.tasks import collect_demo
    from orca_torch.training import loop
    from orca_torch.training.config import TrainConfig

    run_dir = Path(run_dir)
    cfg_dict = json.loads((run_dir / "config.json").read_text())
    cfg = TrainConfig.from_dict(cfg_dict)
    if not (run_dir / "reward.pt").exists():
        raise SystemExit(f"{run_dir} has no reward.pt: only sequence-reward runs can be "
                         f"ranked (gaifo and env runs have no reward module to load).")
    from orca_torch.training.build import rebuild_reward

    modules = _stages(rebuild_reward(run_dir))  # from the run's config, demos and reward.pt
    own = {m.method for _, m in modules}
    demos = None
    for name in also:
        names = RewardSpec.parse(name).methods  # an unknown name raises with the known ones
        if len(names) != 1 or names[0] in ("gaifo", "env"):
            raise SystemExit(f"--also {name!r}: give single sequence rewards (orca, "
                             f"temporal_ot, ...), not gaifo, env or a schedule.")
        if name in own:
            continue  # the run's own module scores it already
        demos = loop.build_demos(cfg) if demos is None else demos
        other = TrainConfig.from_dict({**cfg_dict, "reward": name, "scale": "auto"})
        modules.append((f"{name} (--also)", loop.build_reward(other, demos)))
    episodes = sorted((run_dir / "episodes").glob("eval_*.pt"))
    if not episodes:
        raise SystemExit(f"{run_dir}/episodes holds no eval_*.pt to score.")
    eval_seed = loop.evaluation_seed(cfg)
    reference = collect_demo(cfg.task, seed=eval_seed, pixels=False).get("state")
    dim = reference.shape[-1]  # the agent's observations may carry the time feature after it
    others = {s: collect_demo(cfg.task, seed=s, pixels=False).get("state") for s in expert_seeds}
    agent = {}
    for path in episodes:
        ep = torch.load(path, weights_only=False)
        agent[int(ep["step"])] = ep["observation"][:, :dim].to(reference.dtype)
    out = {"run": str(run_dir), "task": cfg.task, "reward": cfg.reward,
           "eval_seed": eval_seed, "expert_seeds": list(expert_seeds), "rewards": {}}
    for name, module in modules:
        # the first trajectory a first-episode scale sees fixes its factor; every ratio
        # below is against the same-scene expert's return, so the factor cancels
        ref = _score(module, reference)
        ag = {k: _score(module, x) for k, x in agent.items()}
        ex = {s: _score(module, x) for s, x in others.items()}
        out["rewards"][name] = {
            "expert_return": ref, "eval_returns": ag, "other_scene_expert_returns": ex,
            "eval_relative": {k: relative(v, ref) for k, v in ag.items()},
            "other_scene_expert_relative": {s: relative(v, ref) for s, v in ex.items()},
        }
    return out


def _fmt(x: float | None) -> str:
    return "cost 0" if x is None else f"{x:.2f}"


def _print(res: dict) -> None:
    print(f"{res['run']} ({res['task']}, --reward {res['reward']}): returns relative to the "
          f"expert's on the eval scene (seed {res['eval_seed']}); 1 = as good, lower = worse")
    for name, r in res["rewards"].items():
        ev = ", ".join(f"{k}: {_fmt(v)}" for k, v in r["eval_relative"].items())
        ex = ", ".join(_fmt(v) for v in r["other_scene_expert_relative"].values())
        print(f"  {name}: the agent by step {ev}" + (f"; experts on other scenes {ex}"
                                                     if ex else ""))


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("runs", nargs="+", type=Path,
                   help="run directories (OUT/<task>/<reward>/seed<k>)")
    p.add_argument("--expert-seeds", type=int, nargs="*", default=[7, 8],
                   help="scenes of more expert rollouts, for the spread the scene alone gives")
    p.add_argument("--also", nargs="*", default=[], help="other sequence rewards to score with")
    p.add_argument("--out", type=Path, default=None, help="write the results as JSON")
    args = p.parse_args(argv)
    results = []
    for run in args.runs:
        res = rank_run(run, args.expert_seeds, args.also)
        _print(res)
        results.append(res)
    if args.out is not None:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(results, indent=1, allow_nan=False) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
