"""``orca-torch train`` and ``orca-torch protocol``.

The ``train`` flags are generated from :class:`~orca_torch.training.config.TrainConfig`, so
each default and help text lives in one place.
"""

from __future__ import annotations

import argparse
import json
import sys


def _check(fn, *args, **kwargs):
    """Runs a validation; its ValueError/TypeError become a usage error (exit code 2). A
    damaged file stays a failure (exit code 1), not a bad argument."""
    from orca_torch.errors import UsageError
    from orca_torch.training.checkpoint import DamagedFileError

    try:
        return fn(*args, **kwargs)
    except DamagedFileError:
        raise
    except (ValueError, TypeError) as err:
        raise UsageError(str(err)) from None


def _train(args: argparse.Namespace) -> int:
    from orca_torch.training.config import config_from_args, prepare_config
    from orca_torch.training.loop import train

    cfg, explicit = config_from_args(args)
    # bad flags, and flags contradicting a saved run, are usage errors (exit 2); a damaged
    # run file stays a failure (exit 1)
    cfg = _check(prepare_config, cfg, resume=args.resume, explicit=explicit)
    print(plan(cfg), flush=True)
    from orca_torch.training.launch import sigterm_as_exit

    try:
        # SIGTERM (kill PID) exits through Python like Ctrl-C: the run's finally blocks
        # close its collector, envs, logger and lock, and multiprocessing unregisters the
        # replay buffer's and tqdm's semaphores (killed outright, the process leaves its
        # resource tracker to warn of "leaked semaphore objects")
        with sigterm_as_exit():
            result = train(cfg, resume=args.resume, overwrite=args.overwrite,
                           prepared=True)
    except (KeyboardInterrupt, SystemExit):
        print(_stopped_message(cfg), file=sys.stderr, flush=True)
        raise
    print(json.dumps({k: v for k, v in result.items() if k != "config"}, indent=1))
    return 0


def _stopped_message(cfg) -> str:
    """What a stopped ``train`` says of its run directory: how to go on from there."""
    from pathlib import Path

    run_dir = Path(cfg.run_dir)
    if (run_dir / "checkpoint.pt").exists():
        return (f"orca-torch train: stopped; {run_dir} holds its last checkpoint: go on from "
                f"there with 'orca-torch train --resume --out {run_dir}'.")
    if (run_dir / "config.json").exists():
        return (f"orca-torch train: stopped before its first checkpoint (during setup): "
                f"nothing to resume in {run_dir}; start it again with --overwrite.")
    return (f"orca-torch train: stopped during setup, before {run_dir} held a run: start "
            f"it again with the same command.")


# measured on a 2-core CPU (README, "Training"): the paper's SAC update on one thread
# (benchmarks/results/sac_budget_paper_agent.json), DrQ-v2's at its defaults
_PAPER_SAC_UPDATE_S = 0.32
_DRQV2_UPDATE_S = 10


def plan(cfg) -> str:
    """One line of what the run will do and what that costs on a CPU, before it starts.

    The defaults are the paper's (1M steps, SAC 2x1024 with batch 512), which suit a GPU;
    on a CPU they take days, so the line says so and names the setting README's CPU runs use.
    """
    acfg = cfg.agent_settings()
    every = acfg.update_every
    agent = (f"{cfg.agent} hidden {acfg.hidden}, batch {acfg.batch_size}, an update every "
             f"{every} step{'s' if every > 1 else ''}")
    line = (f"training {cfg.task} with reward {cfg.reward}: {cfg.steps:,} steps, {agent} "
            f"-> {cfg.run_dir}")
    slow = {"sac": _PAPER_SAC_UPDATE_S, "drqv2": _DRQV2_UPDATE_S}[cfg.agent]
    if not cfg.fast and acfg.hidden >= 1024 and not torch_cuda():
        hours = max(cfg.steps - acfg.random_steps, 0) / every * slow / 3600
        line += (f"\n  these are the paper's settings, for a GPU: at about {slow} s an update on "
                 f"this kind of CPU the run needs about {_duration(hours * 3600)}. README's CPU "
                 f"runs use --agent sac --fast --steps 50000 (18-23 min a run; 9-19 with "
                 f"--agent-opt update_every=2).")
    elif not torch_cuda():
        line += f"\n  {estimate(cfg, acfg)}"
    evals = cfg.steps // cfg.eval_every
    if evals < 3:
        line += (f"\n  note: --eval-every {cfg.eval_every} gives {evals + 1 if evals else 1} "
                 f"evaluation{'s' if evals else ''} in {cfg.steps:,} steps (a curve of "
                 f"{max(evals, 1)} point{'s' if evals > 1 else ''}); pass e.g. --eval-every "
                 f"{max(cfg.steps // 5, 1)} for five.")
    return line


# per-step costs measured on this project's 2-core CPU, one thread (README "Training"): a
# Metaworld env step with no render, a --fast SAC update, and a frame's render at 64 px
_ENV_STEP_S, _FAST_UPDATE_S = 0.00265, 0.015
_RENDER_S = {(True, False): 0.11, (False, False): 0.024, (False, True): 0.011}


def _duration(seconds: float) -> str:
    if seconds < 120:
        return f"{seconds:.0f} s"
    minutes, hours = seconds / 60, seconds / 3600
    if minutes < 120:
        return f"{minutes:.0f} min"
    return f"{hours:.1f} h" if hours < 10 else f"{hours:,.0f} h"


def estimate(cfg, acfg) -> str:
    """The run's time on a quiet machine of this project's kind, from measured per-step
    costs: env steps, their renders (a frame reward's), the updates and the evaluations."""
    from orca_torch.tasks import task_spec

    per_step = _ENV_STEP_S
    if cfg.reward_input == "pixels" or cfg.pixel_agent:
        render = _RENDER_S.get((cfg.shadows, cfg.lite_render), _RENDER_S[(False, False)])
        per_step += render * max(1.0, (cfg.reward_size / 64) ** 2 * 0.5)
    updates = max(cfg.steps - acfg.random_steps, 0) / acfg.update_every
    update_s = _FAST_UPDATE_S if cfg.fast else _PAPER_SAC_UPDATE_S
    evals = (cfg.steps // cfg.eval_every + 1) * cfg.eval_episodes * task_spec(cfg.task).horizon
    seconds = cfg.steps * per_step + updates * update_s + evals * _ENV_STEP_S
    return (f"about {_duration(seconds)} on a quiet 2-core CPU like this project's "
            f"({_duration(cfg.steps * per_step)} of env steps"
            + (" and renders" if per_step > _ENV_STEP_S else "")
            + f", {_duration(updates * update_s)} of updates, {_duration(evals * _ENV_STEP_S)} "
            f"of evaluations; several times that on a loaded machine)")


def torch_cuda() -> bool:
    import torch

    return torch.cuda.is_available()


def _positive(name: str):
    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{name} must be an integer, got {text!r}") from None
        if value <= 0:
            raise argparse.ArgumentTypeError(f"{name} must be > 0, got {value}")
        return value

    return parse


def _seeds(text: str) -> list[int]:
    """``S`` (seeds 0..S-1), ``A-B`` (A to B inclusive) or ``A,B,...``: how a sweep adds seeds
    3 and 4 beside finished runs of 0-2 (``--seeds 3-4``) without rerunning them."""
    how = ("--seeds takes S (seeds 0..S-1), A-B (A to B, inclusive) or a list A,B,..., e.g. "
           "5, 3-4 or 0,2")
    try:
        if "," in text:
            seeds = [int(part) for part in text.split(",")]
        elif "-" in text.strip("-"):
            lo, hi = (int(part) for part in text.split("-"))
            if hi < lo:
                raise argparse.ArgumentTypeError(f"{how}; got {text!r}, which is empty")
            seeds = list(range(lo, hi + 1))
        else:
            count = int(text)
            if count <= 0:
                raise argparse.ArgumentTypeError(f"{how}; got {text!r}")
            seeds = list(range(count))
    except ValueError:
        raise argparse.ArgumentTypeError(f"{how}; got {text!r}") from None
    if any(seed < 0 for seed in seeds) or len(set(seeds)) != len(seeds):
        raise argparse.ArgumentTypeError(f"{how}, each seed >= 0 and once; got {text!r}")
    return seeds


def _protocol(args: argparse.Namespace) -> int:
    from orca_torch.training.protocol import (
        export_results,
        protocol_configs,
        protocol_report,
        run_protocol,
        tree_report,
    )

    if args.report:
        from pathlib import Path

        if not Path(args.report).is_dir():
            from orca_torch.errors import UsageError

            raise UsageError(f"--report: {args.report} is not a directory")
        print(_check(tree_report, args.report, tuned_on=args.tuned_on))
        return 0
    configs = _check(
        protocol_configs, args.out, tasks=args.tasks, rewards=args.rewards,
        seeds=args.seeds, steps=args.steps, misaligned=args.misaligned,
        eval_every=args.eval_every, eval_episodes=args.eval_episodes, scale=args.scale,
        demos=args.demos, demo_seed=args.demo_seed, device=args.device,
        reward_input=args.reward_input, reward_size=args.reward_size,
        encoder_weights=args.encoder_weights, shadows=args.shadows, encoder=args.encoder,
        lite_render=args.lite_render, demo_files=args.demo_files,
        episode_end=args.episode_end,
        **{k: dict(v) for k, v in (("agent_options", args.agent_options),
                                   ("gaifo_options", args.gaifo_options)) if v},
    )
    if args.table_only or args.export:
        print(protocol_report(configs, args.out))
    else:
        print(run_protocol(configs, args.out, launcher=args.launcher, jobs=args.jobs,
                           address=args.address))
    if args.export:
        copied = _check(export_results, configs, args.export, label=args.export_label,
                        by=args.export_by)
        print(f"copied the small files of {len(copied)} finished runs to {args.export}")
    return 0


def register(subparsers) -> None:
    """Adds ``train`` and ``protocol`` to the ``orca-torch`` command."""
    from orca_torch.training.config import EPISODE_ENDS, add_config_arguments, key_value_arg

    p = subparsers.add_parser(
        "train", help="train an agent from one (possibly misaligned) demo",
        description="Train state SAC or pixel DrQ-v2 from demos with any reward; evaluates "
                    "every --eval-every steps (log.csv, checkpoint.pt, result.json in --out).",
    )
    add_config_arguments(p)
    p.add_argument("--resume", action="store_true",
                   help="continue the run in --out exactly where its checkpoint stopped")
    p.add_argument("--overwrite", action="store_true",
                   help="start afresh in an --out that holds another run (deletes its files)")
    p.set_defaults(func=_train)

    q = subparsers.add_parser(
        "protocol", help="the reduced (CPU) protocol: rewards compared over tasks and seeds",
        description="State SAC on misaligned scripted demos of Metaworld tasks, each (task, "
                    "reward, seed) one run in OUT/<task>/<reward>/seed<k> (result.json when "
                    "done; finished runs are skipped, unfinished ones resumed); prints the "
                    "table of final normalised returns with IQM and bootstrap CIs.",
    )
    q.add_argument("--out", default="runs/protocol", help="sweep directory")
    q.add_argument("--tasks", nargs="+", default=["door-close-v3", "button-press-v3"])
    q.add_argument("--rewards", nargs="+", default=["orca", "temporal_ot"],
                   help="rewards to compare (any --reward of 'train')")
    q.add_argument("--seeds", type=_seeds, default=[0, 1],
                   help="S: seeds 0..S-1; A-B or A,B,...: those seeds (default 2)")
    q.add_argument("--steps", type=_positive("--steps"), default=25_000)
    q.add_argument("--eval-every", type=_positive("--eval-every"), default=5_000)
    q.add_argument("--eval-episodes", type=_positive("--eval-episodes"), default=10)
    q.add_argument("--misaligned", default="fast:2", help="SPEED:LEVEL of the demos")
    q.add_argument("--scale", default="auto", help="reward scale (see 'train'; default auto: "
                   "progress for orca, first_episode for the others)")
    q.add_argument("--demos", type=_positive("--demos"), default=1,
                   help="demos per run (collected from seeds DEMO_SEED, DEMO_SEED+1, ...)")
    q.add_argument("--demo-seed", type=int, default=1000,
                   help="scene seed of the (first) demo of every run (default 1000)")
    q.add_argument("--reward-input", choices=("state", "pixels"), default="state",
                   help="what the sequence rewards compare (see 'train --reward-input')")
    q.add_argument("--reward-size", type=_positive("--reward-size"), default=224,
                   help="frame size of --reward-input pixels")
    q.add_argument("--encoder", default=None, metavar="FILE|NAME|URL",
                   help="--reward-input pixels: the frame encoder (see 'train --encoder'); "
                        "{task} is replaced by each run's task, e.g. encoders/{task}.pt")
    q.add_argument("--encoder-weights", default=None, metavar="FILE|random",
                   help="the former --encoder for resnet50 weights (see 'train')")
    q.add_argument("--demo", dest="demo_files", action="append", default=[],
                   metavar="PATH", help="demo file of every run instead of the collected "
                   "expert demo ({task} is replaced by each run's task, e.g. "
                   "demos/{task}.pt; repeatable)")
    q.add_argument("--no-shadows", dest="shadows", action="store_false",
                   help="render without shadows and reflections (see 'train --no-shadows')")
    q.add_argument("--lite-render", action="store_true",
                   help="render simplified meshes without antialiasing (see 'train "
                        "--lite-render')")
    q.add_argument("--device", default="auto", metavar="auto|cpu|cuda|cuda:N",
                   help="where each run's agent and reward run (see 'train --device')")
    q.add_argument("--episode-end", choices=tuple(EPISODE_ENDS), default="task",
                   help="when a Humanoid episode ends (see 'train --episode-end')")
    q.add_argument("--agent-opt", dest="agent_options", action="append", default=[],
                   type=key_value_arg, metavar="KEY=VALUE",
                   help="override a SAC hyperparameter of every run, e.g. update_every=2 "
                        "(repeatable; see 'train --agent-opt')")
    q.add_argument("--gaifo-opt", dest="gaifo_options", action="append", default=[],
                   type=key_value_arg, metavar="KEY=VALUE",
                   help="override a GAIfO option of every gaifo run, e.g. grad_penalty=10 "
                        "(repeatable; see 'train --gaifo-opt')")
    q.add_argument("--launcher", choices=["local", "ray"], default="local",
                   help="local: a process pool; ray: one Ray task per run (num_cpus=1)")
    q.add_argument("--address", default=None,
                   help="Ray cluster address (default: start a local Ray instance)")
    q.add_argument("--jobs", type=_positive("--jobs"), default=2,
                   help="runs at once with --launcher local (one thread each)")
    q.add_argument("--table-only", action="store_true", help="print the table of what exists")
    q.add_argument("--export", default=None, metavar="DIR",
                   help="copy the finished runs' result.json, log.csv and config.json to "
                        "DIR/<task>/<label>/seed<k> (demo<k> with --export-by demo; e.g. "
                        "to commit them), then report")
    q.add_argument("--export-label", default=None,
                   help="the <label> folder of --export (default: the reward)")
    q.add_argument("--export-by", choices=("seed", "demo"), default="seed",
                   help="the run folder of --export: seed<k> (default), or demo<demo seed> "
                        "for a demo study (runs that differ by --demo-seed; its report "
                        "takes the demos as replicates)")
    q.add_argument("--report", default=None, metavar="DIR",
                   help="only report the results under DIR/<task>/<label>/seed<k> (or "
                        "demo<k>)")
    q.add_argument("--tuned-on", nargs="+", default=None, metavar="TASK",
                   help="with --report: the tasks a method, scale or setting was chosen on; "
                        "every table is given over the held-out tasks and over these apart, "
                        "beside the pooled one (default: DIR/roles.json, when it exists)")
    q.set_defaults(func=_protocol)
