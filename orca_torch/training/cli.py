"""``orca-torch train``, ``orca-torch protocol`` and ``orca-torch plot``."""

from __future__ import annotations

import argparse
import json


def _add_train_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--task", default="door-close-v3", help="task name (see 'orca-torch demos')")
    p.add_argument("--reward", default="orca",
                   help="reward method, or a schedule such as 'temporal_ot:500000,orca'")
    p.add_argument("--demo", action="append", default=[], metavar="PATH",
                   help="demo file (repeat for several demos, max-pooled per trajectory); "
                        "default: collect the scripted expert's demo")
    p.add_argument("--misaligned", default=None, metavar="SPEED:LEVEL",
                   help="misalign the demo(s) first, e.g. fast:2, slow:3, mixed:1")
    p.add_argument("--demo-seed", type=int, default=1000, help="seed of a collected demo")
    p.add_argument("--agent", choices=["sac", "drqv2"], default="sac")
    p.add_argument("--steps", type=int, default=1_000_000, help="env (agent) steps")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--num-envs", type=int, default=1, help="parallel envs (TorchRL ParallelEnv)")
    p.add_argument("--eval-every", type=int, default=10_000)
    p.add_argument("--eval-episodes", type=int, default=10)
    p.add_argument("--checkpoint-every", type=int, default=50_000)
    p.add_argument("--tau", type=float, default=None,
                   help="ORCA temperature (default 10 on Metaworld state features)")
    p.add_argument("--reward-scale", type=float, default=None,
                   help="fixed reward scale (default: 10 / |first episode's reward sum|)")
    p.add_argument("--context", type=int, default=3, help="cost context window K")
    p.add_argument("--pixel-size", type=int, default=84, help="DrQ-v2 frame size")
    p.add_argument("--fast", action="store_true",
                   help="smaller CPU agent (SAC 2x256, batch 256, lr 3e-4, 1 update/step)")
    p.add_argument("--agent-opt", action="append", default=[], metavar="KEY=VALUE",
                   help="override an agent hyperparameter, e.g. hidden=256 (JSON values)")
    p.add_argument("--threads", type=int, default=None, help="torch threads")
    p.add_argument("--out", default=None, help="run directory (default runs/TASK-REWARD-sSEED)")
    p.add_argument("--resume", action="store_true", help="continue the run in --out")
    p.add_argument("--no-progress", action="store_true")


def _config(args: argparse.Namespace):
    from orca_torch.training.loop import TrainConfig

    opts = {}
    for item in args.agent_opt:
        key, _, value = item.partition("=")
        try:
            opts[key] = json.loads(value)
        except json.JSONDecodeError:
            opts[key] = value
    reward_tag = args.reward.replace(":", "_").replace(",", "+")
    out = args.out or f"runs/{args.task}-{reward_tag}-s{args.seed}"
    return TrainConfig(
        task=args.task, reward=args.reward, demos=list(args.demo), misaligned=args.misaligned,
        demo_seed=args.demo_seed, agent=args.agent, steps=args.steps, seed=args.seed,
        num_envs=args.num_envs, eval_every=args.eval_every, eval_episodes=args.eval_episodes,
        checkpoint_every=args.checkpoint_every, tau=args.tau, reward_scale=args.reward_scale,
        context=args.context, pixel_size=args.pixel_size, agent_options=opts, fast=args.fast,
        threads=args.threads, progress=not args.no_progress, out=out,
    )


def _train(args: argparse.Namespace) -> int:
    from orca_torch.training.loop import train

    result = train(_config(args), resume=args.resume)
    print(json.dumps({k: v for k, v in result.items()}, indent=1))
    return 0


def _protocol(args: argparse.Namespace) -> int:
    from orca_torch.training.protocol import protocol_configs, protocol_table, run_protocol

    configs = protocol_configs(
        args.out, tasks=args.tasks, rewards=args.rewards, seeds=list(range(args.seeds)),
        steps=args.steps, misaligned=args.misaligned, eval_every=args.eval_every,
    )
    print(protocol_table(configs) if args.table_only else run_protocol(configs, jobs=args.jobs))
    return 0


def register(subparsers) -> None:
    """Adds ``train`` and ``protocol`` to the ``orca-torch`` command."""
    p = subparsers.add_parser(
        "train", help="train an agent from one (possibly misaligned) demo",
        description="Train state SAC or pixel DrQ-v2 from demos with any reward; evaluates "
                    "every --eval-every steps (log.csv, checkpoint.pt in --out).",
    )
    _add_train_args(p)
    p.set_defaults(func=_train)

    q = subparsers.add_parser(
        "protocol", help="the reduced (CPU) protocol: ORCA vs TemporalOT, table of returns",
        description="State SAC on misaligned scripted demos of easy Metaworld tasks, ORCA vs "
                    "TemporalOT over seeds; prints the table of final normalised returns.",
    )
    q.add_argument("--out", default="runs/protocol")
    q.add_argument("--tasks", nargs="+", default=["door-close-v3", "button-press-v3"])
    q.add_argument("--rewards", nargs="+", default=["orca", "temporal_ot"])
    q.add_argument("--seeds", type=int, default=2)
    q.add_argument("--steps", type=int, default=25_000)
    q.add_argument("--eval-every", type=int, default=5_000)
    q.add_argument("--misaligned", default="fast:2")
    q.add_argument("--jobs", type=int, default=2, help="runs at once (one thread each)")
    q.add_argument("--table-only", action="store_true", help="print the table of what exists")
    q.set_defaults(func=_protocol)
