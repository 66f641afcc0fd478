"""The training loop: a Collector of complete episodes -> a replay buffer that relabels them
with the reward module -> agent updates, with evaluations, a CSV log, atomic checkpoints and
exact resume.

The reward is the library's own, built the way a user would build it::

    reward = ORCAReward(demo_states, trajectory_features=MetaworldFeatures(demos),
                        metric="euclidean", context=3)  # scale="progress"
    rb = TensorDictReplayBuffer(storage=LazyTensorStorage(n),
                                transform=TrajectoryRewardTransform(reward, n_steps=1))

(:func:`build_reward`, :func:`build_replay_buffer`; ``--scale auto``, the default, is
``progress`` for ORCA and the paper's ``first_episode`` for the others); ``--reward gaifo``
trains a discriminator and rewards sampled batches
(:class:`~orca_torch.gaifo.GAIfORewardTransform`); ``--reward env`` keeps the task's own
reward (an oracle).

A run is cut into *segments* of ``checkpoint_every`` env steps. Each segment builds a fresh
collector over envs seeded from ``(seed, segment)``, so a run resumed from the checkpoint
written at the end of segment k replays segment k+1 exactly as an uninterrupted run would
(the agent, optimisers, replay buffer, reward scales and RNG states are all restored). On
Metaworld a checkpoint is also written inside a segment once ``checkpoint_minutes`` have
passed: it records the episode batches the segment took, and a resume resets the segment's
fresh envs that many times (the scenes those batches drew) before collecting on, which
replays the rest of the segment exactly (Metaworld's episodes have a fixed length, so after
each batch the env has just been reset and the collector holds nothing). The
pieces are small functions: :func:`setup`, :func:`collect`, :func:`update`,
:func:`evaluate_run`, :func:`save_checkpoint` / :func:`load_checkpoint`; :func:`train`
strings them together.
"""

from __future__ import annotations

import contextlib
import dataclasses
import functools
import json
import logging
import math
import random
import shutil
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torchrl.data import LazyMemmapStorage, LazyTensorStorage, TensorDictReplayBuffer

from orca_torch.functional import reward_fn_defaults
from orca_torch.rewards import RewardSanityError, RewardSchedule, SequenceReward
from orca_torch.training.checkpoint import (
    CHECKPOINT_KEYS,
    atomic_save,
    atomic_write_text,
    dump_replay_buffer,
    load_checkpoint_file,
    load_replay_buffer,
    read_config_json,
    read_json,
)
from orca_torch.training.config import (
    RESUMABLE_CHANGES,
    TrainConfig,
    parse_agent_options,
    parse_misaligned,
    config_differences,
)
from orca_torch.training.evaluate import evaluate
from orca_torch.training.logs import RunLogger
from orca_torch.training.runlock import holds_run_dir
from orca_torch.transforms import TrajectoryRewardTransform

__all__ = [
    "Run",
    "TrainConfig",
    "RewardSanityError",
    "build_demos",
    "build_gaifo",
    "build_replay_buffer",
    "build_reward",
    "collect",
    "evaluate_run",
    "evaluation_seed",
    "buffer_capacity",
    "load_checkpoint",
    "resolve_config",
    "reward_features",
    "save_checkpoint",
    "setup",
    "train",
    "update",
]



# ---------------------------------------------------------------------------- demos, rewards
def build_demos(cfg: TrainConfig) -> list[TensorDictBase]:
    """The run's demos: loaded from ``cfg.demos`` (checked to be of ``cfg.task``) or
    collected from the scripted expert, then misaligned when ``cfg.misaligned`` is set."""
    from orca_torch.tasks import collect_demo, demo_meta, load_demo, misalign, task_spec

    demos = []
    for path in cfg.demos:
        demo = load_demo(path)
        task = demo_meta(demo).get("task")
        if task is not None and task != cfg.task:
            raise ValueError(
                f"--demo {path} was recorded on task {task!r}, not --task {cfg.task!r}."
            )
        demos.append(demo)
    if not demos:
        demos = [collect_demo(cfg.task, seed=cfg.demo_seed + i, pixels=False)
                 for i in range(cfg.num_demos)]
    for path, demo in zip(cfg.demos or ["(collected)"] * len(demos), demos, strict=True):
        task_spec(cfg.task).check_states(demo.get("state"), f"the states of demo {path}")
    if cfg.misaligned:
        # saved=True: a config saved by an earlier version may read "fast" (level 1); the
        # command line refuses that (TrainConfig.validate)
        speed, level = parse_misaligned(cfg.misaligned, saved=True)
        demos = [misalign(d, speed=speed, level=level, seed=cfg.demo_seed + i)
                 for i, d in enumerate(demos)]
    return demos


def reward_features(task: str, demos: list[TensorDictBase]) -> dict[str, Any]:
    """The reward's embedding of states for ``task`` (:meth:`TaskSpec.reward_features`)."""
    from orca_torch.tasks import task_spec

    return task_spec(task).reward_features(demos)


def build_reward(cfg: TrainConfig, demos: list[TensorDictBase]
                 ) -> SequenceReward | RewardSchedule | None:
    """The sequence reward of ``cfg.reward`` (a :class:`~orca_torch.SequenceReward`, or a
    :class:`~orca_torch.rewards.RewardSchedule` for a schedule); None for ``gaifo`` and
    ``env``, which have no sequence reward."""
    spec = cfg.reward_spec
    if spec.kind != "sequence":
        return None
    from orca_torch.tasks import task_spec

    task = task_spec(cfg.task)
    features = task.reward_features(demos)
    states = [d.get("state") for d in demos]

    def make(name: str, scale: str | float | None) -> SequenceReward:
        options = task.options_for(name)
        if cfg.tau is not None and "tau" in reward_fn_defaults(name):
            options["tau"] = cfg.tau
        return SequenceReward(
            name, states, metric=cfg.metric, context=cfg.context,
            scale=scale,
            reward_limit=cfg.reward_limit, **features, **options,
        )

    modules = [make(name, scale) for name, scale in zip(spec.methods, spec.module_scales,
                                                         strict=True)]
    if not spec.is_schedule:
        return modules[0]
    return RewardSchedule([(m, steps) for m, (_, steps) in zip(modules, spec.stages,
                                                                strict=True)])


def build_gaifo(cfg: TrainConfig, demos: list[TensorDictBase]):
    """The GAIfO discriminator reward of ``--reward gaifo`` (on the task's states, without the
    elapsed-time entry)."""
    from orca_torch.gaifo import GAIfOReward, StatePrefix
    from orca_torch.tasks import task_spec

    opts = cfg.gaifo
    dim = task_spec(cfg.task).state_dim
    return GAIfOReward(
        [d.get("state") for d in demos], features=StatePrefix(dim),
        hidden=(opts.hidden,) * opts.depth, lr=opts.lr, grad_penalty=opts.grad_penalty,
        reward=opts.reward,
    )


def buffer_capacity(cfg: TrainConfig, agent, horizon: int) -> int:
    """Transitions the replay buffer holds: the agent's ``buffer_size``, or fewer when the
    run is shorter (a storage allocates its whole capacity at the first write)."""
    return min(agent.config.buffer_size, cfg.steps + horizon * cfg.num_envs)


def build_replay_buffer(cfg: TrainConfig, agent, reward, gaifo, run_dir: Path, horizon: int,
                        *, capacity: int | None = None):
    """The replay buffer and its reward transform.

    Sequence rewards relabel complete episodes on ``extend``
    (:class:`~orca_torch.transforms.TrajectoryRewardTransform`, with the agent's n-step
    returns); GAIfO rewards sampled batches; ``env`` keeps the stored reward. Pixel agents
    store on disk (``LazyMemmapStorage`` in ``run_dir/buffer``, emptied first: a resumed
    run refills it from its checkpoint). ``capacity`` defaults to :func:`buffer_capacity`;
    a resumed run passes its checkpoint's, so that a longer ``--steps`` changes nothing.
    """
    acfg = agent.config
    if capacity is None:
        capacity = buffer_capacity(cfg, agent, horizon)
    if gaifo is not None:
        from orca_torch.gaifo import GAIfORewardTransform

        transform = GAIfORewardTransform(gaifo)
    else:
        n = agent.n_step
        transform = TrajectoryRewardTransform(
            reward, n_steps=n, gamma=acfg.gamma if n > 1 else None
        )
    if agent.uses_pixels:
        shutil.rmtree(run_dir / "buffer", ignore_errors=True)
        storage = LazyMemmapStorage(capacity, scratch_dir=str(run_dir / "buffer"))
    else:
        storage = LazyTensorStorage(capacity)
    rb = TensorDictReplayBuffer(storage=storage, batch_size=acfg.batch_size, transform=transform)
    return rb, transform


# ---------------------------------------------------------------------------- envs, agents
def _make_one_env(cfg: TrainConfig, seed: int, pixels: bool):
    from orca_torch.tasks import make_env

    env = make_env(cfg.task, seed=seed, pixels=pixels, size=cfg.pixel_size)
    if pixels:
        from orca_torch.agents.drqv2 import DrQv2Config, pixel_transforms

        frame_stack = cfg.agent_options.get("frame_stack", DrQv2Config.frame_stack)
        env = pixel_transforms(env, frame_stack=int(frame_stack))
    return env


def make_envs(cfg: TrainConfig, seed: int, pixels: bool):
    """One env, or TorchRL's ``ParallelEnv`` of ``cfg.num_envs`` (one process each)."""
    if cfg.num_envs <= 1:
        return _make_one_env(cfg, seed, pixels)
    from torchrl.envs import ParallelEnv

    fns = [functools.partial(_make_one_env, cfg, seed * 7919 + i, pixels)
           for i in range(cfg.num_envs)]
    return ParallelEnv(cfg.num_envs, fns)


class _ExplorePolicy(TensorDictModuleBase):
    """The agent's exploration policy, or uniform random actions while ``random`` is set."""

    def __init__(self, policy, action_spec):
        super().__init__()
        self.policy = policy
        self.action_spec = action_spec
        self.in_keys = list(policy.in_keys)
        self.out_keys = ["action"]
        self.random = True

    def forward(self, td):
        if self.random:
            return td.set("action", self.action_spec.rand(td.batch_size))
        return self.policy(td)


def _rng_state() -> dict[str, Any]:
    return {"torch": torch.get_rng_state(), "numpy": np.random.get_state(),
            "python": random.getstate()}


def _set_rng_state(state: dict[str, Any]) -> None:
    torch.set_rng_state(state["torch"])
    np.random.set_state(state["numpy"])
    random.setstate(state["python"])


def _seed_all(seed: int) -> None:
    torch.manual_seed(seed)
    np.random.seed(seed % 2**32)
    random.seed(seed)


# ---------------------------------------------------------------------------- the run
@dataclass
class Run:
    """Everything a run holds between the steps of :func:`train`."""

    cfg: TrainConfig
    run_dir: Path
    demos: list[TensorDictBase]
    reward: SequenceReward | RewardSchedule | None
    gaifo: Any
    agent: Any
    rb: TensorDictReplayBuffer
    transform: Any
    explore: _ExplorePolicy
    horizon: int
    expert_cum: float
    eval_seed: int
    logger: RunLogger
    state: dict[str, Any] = field(default_factory=dict)
    train_stats: dict[str, float] = field(default_factory=dict)

    @property
    def method(self) -> str:
        """The reward in use now."""
        if self.reward is not None:
            return self.reward.method
        return self.cfg.reward_spec.methods[0]


def resolve_config(cfg: TrainConfig, resume: bool, explicit: set[str] | None = None
                   ) -> TrainConfig:
    """The config a run uses: ``cfg``, or with ``resume`` the saved one of ``cfg.run_dir``
    with the changes it allows (``steps``, ``progress``, ``threads``, ``logger``).

    Args:
        explicit: the fields the user gave (CLI flags): those that contradict the saved run
            raise ``ValueError``, naming them. None: every field counts as given.
    """
    if not resume:
        return cfg
    run_dir = Path(cfg.run_dir)
    saved_path = run_dir / "config.json"
    if not saved_path.exists():
        raise FileNotFoundError(
            f"--resume: no run to resume in {run_dir} (no config.json): point --out at the "
            f"run's directory, or drop --resume to start a new run there."
        )
    saved = TrainConfig.from_dict(read_config_json(
        saved_path, TrainConfig, fix="Restore a good copy, or start the run afresh there "
        "with --overwrite (drop --resume)."))
    names = {f.name for f in dataclasses.fields(TrainConfig)} - {"out"}
    given = names if explicit is None else (set(explicit) & names)
    old = dataclasses.asdict(saved)
    wanted = {**old, **{n: getattr(cfg, n) for n in given}}  # the saved run, as asked for
    if explicit is not None:  # options given again with the same values are fine
        for name in ("agent_options", "gaifo_options"):
            wanted[name] = {**old[name], **wanted[name]}
    clash = config_differences(old, wanted, given - RESUMABLE_CHANGES)
    if clash:
        what = ", ".join(f"{n}: saved {a!r}, given {b!r}" for n, (a, b) in clash.items())
        raise ValueError(
            f"--resume continues the run saved in {run_dir} with its own settings, but "
            f"different ones were given ({what}). Drop those flags to resume, or pass a new "
            f"--out to start another run."
        )
    changes = {n: getattr(cfg, n) for n in given & RESUMABLE_CHANGES}
    return dataclasses.replace(saved, out=cfg.out or saved.out, **changes)


def evaluation_seed(cfg: TrainConfig) -> int:
    """The seed of a run's evaluation env: its episodes (the first is saved under
    ``episodes/``) are on the scenes an env seeded with it draws, away from the training
    seeds and the demos' (1000, 1001, ...)."""
    return cfg.seed + 1_000_003


def _expert_cumulative_success(run_dir: Path, cfg: TrainConfig, demos, eval_seed: int
                               ) -> float:
    from orca_torch.tasks import task_spec

    path = run_dir / "expert.json"
    key = {"task": cfg.task, "eval_seed": eval_seed, "episodes": cfg.eval_episodes}
    if path.exists():
        saved = read_json(path, "expert score", fields={"cum_success": float}, fix="Delete "
                          "it: the run then measures the expert's score again.")
        if {k: saved.get(k) for k in key} == key:
            return float(saved["cum_success"])
    value = task_spec(cfg.task).expert_cumulative_success(demos, seed=eval_seed,
                                                          episodes=cfg.eval_episodes)
    atomic_write_text(path, json.dumps({**key, "cum_success": value}))
    return value


# what a run directory holds (removed by overwrite=True)
_RUN_FILES = ("config.json", "checkpoint.pt", "log.csv", "result.json", "error.txt",
              "expert.json", "demos.pt", "reward.pt")


def _no_checkpoint_message(run_dir: Path, cfg: TrainConfig) -> str:
    """What ``--resume`` says of a run directory without a checkpoint, and what to do."""
    when = f"every {cfg.checkpoint_every} steps"
    if _timed_checkpoints(cfg):
        when += f" or {cfg.checkpoint_minutes:g} minutes"
    return (
        f"--resume: the run in {run_dir} left no checkpoint yet (no checkpoint.pt; one is "
        f"written {when}), so there is nothing to resume: start it again with --overwrite "
        f"(drop --resume), or point --out at the run you meant."
    )


def _used_directory_message(run_dir: Path) -> str:
    """Why a new run is refused in ``run_dir`` (it holds one), and the way out that fits."""
    if (run_dir / "result.json").exists():
        try:
            step = json.loads((run_dir / "result.json").read_text()).get("step")
        except (json.JSONDecodeError, OSError, AttributeError):
            step = None
        done = f"finished at step {step}" if step is not None else "finished"
        return (
            f"{run_dir} holds another run ({done}, result.json): train it longer with "
            f"--resume and a larger --steps, start afresh there with --overwrite, or choose a "
            f"new --out."
        )
    if (run_dir / "checkpoint.pt").exists():
        return (
            f"{run_dir} holds another run (config.json, checkpoint.pt): resume it with "
            f"--resume, start afresh there with --overwrite, or choose a new --out."
        )
    return (
        f"{run_dir} holds another run that left no checkpoint (config.json, no "
        f"checkpoint.pt: nothing to --resume): start it again with --overwrite, or choose a "
        f"new --out."
    )


def _clear_run_dir(run_dir: Path) -> None:
    for name in _RUN_FILES:
        (run_dir / name).unlink(missing_ok=True)
    for sub in ("episodes", "buffer", "tensorboard", "wandb", "mlflow"):
        shutil.rmtree(run_dir / sub, ignore_errors=True)
    for old in run_dir.glob("buffer-*.ckpt*"):
        shutil.rmtree(old, ignore_errors=True)


def setup(cfg: TrainConfig, *, resume: bool = False, explicit: set[str] | None = None,
          overwrite: bool = False) -> Run:
    """Builds (or, with ``resume``, restores) everything a run needs.

    Args:
        cfg: the run's configuration (validated first, before anything slow).
        resume: continue the run in ``cfg.run_dir`` from its checkpoint.
        explicit: see :func:`resolve_config`.
        overwrite: start afresh in a run directory that holds another run (its files are
            deleted); without it such a directory is refused.
    """
    cfg.validate(check_steps=not resume)
    cfg = resolve_config(cfg, resume, explicit)
    if resume:
        cfg.check_steps()  # the resolved steps against the saved run's warm-up
    run_dir = Path(cfg.run_dir)
    ckpt_path = run_dir / "checkpoint.pt"
    ck = None
    if resume:
        if not ckpt_path.exists():
            raise FileNotFoundError(_no_checkpoint_message(run_dir, cfg))
        # first: its buffer capacity sizes the buffer
        ck = load_checkpoint_file(ckpt_path, keys=CHECKPOINT_KEYS)
    elif (run_dir / "config.json").exists():
        if not overwrite:
            raise FileExistsError(_used_directory_message(run_dir))
        _clear_run_dir(run_dir)
    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    _seed_all(cfg.seed)

    from orca_torch.agents import make_agent
    from orca_torch.tasks import task_spec

    # everything that can fail on the run's inputs (demo files, the reward, an env) comes
    # first: a run that fails there leaves no file behind, so the corrected retry starts
    demos = build_demos(cfg)
    reward = build_reward(cfg, demos)
    gaifo = build_gaifo(cfg, demos) if cfg.reward_spec.kind == "gaifo" else None
    pixels = cfg.agent != "sac"
    probe_env = _make_one_env(cfg, cfg.seed, pixels)
    options = parse_agent_options(cfg.agent, cfg.agent_options, fast=cfg.fast)
    agent = make_agent(cfg.agent, probe_env, fast=cfg.fast, **options)
    horizon = task_spec(cfg.task).horizon
    run_dir.mkdir(parents=True, exist_ok=True)
    atomic_write_text(run_dir / "config.json", cfg.to_json())  # with a resume's new --steps
    atomic_save({"demo_states": [d.get("state") for d in demos]}, run_dir / "demos.pt")
    if reward is not None:
        atomic_save(reward, run_dir / "reward.pt")  # for plots: the module, demos and all
    capacity = None if ck is None else ck["state"].get("capacity")
    rb, transform = build_replay_buffer(cfg, agent, reward, gaifo, run_dir, horizon,
                                        capacity=capacity)
    explore = _ExplorePolicy(agent.policy, probe_env.action_spec)
    probe_env.close()
    eval_seed = evaluation_seed(cfg)
    expert_cum = _expert_cumulative_success(run_dir, cfg, demos, eval_seed)
    logger = RunLogger(run_dir, cfg.logger, name=run_dir.name)
    run = Run(cfg=cfg, run_dir=run_dir, demos=demos, reward=reward, gaifo=gaifo, agent=agent,
              rb=rb, transform=transform, explore=explore, horizon=horizon,
              expert_cum=expert_cum, eval_seed=eval_seed, logger=logger)
    # segment_batches: episode batches of the current segment stored (a checkpoint by wall
    # time is written inside a segment: a resume replays the segment's scenes past them)
    run.state = {"step": 0, "episodes": 0, "segment": 0, "segment_start": 0,
                 "segment_batches": 0, "updates_owed": 0.0, "updates": 0,
                 "next_eval": cfg.eval_every, "wall": 0.0, "last": {}, "recent_reward": [],
                 "recent_success": [], "q_abs_max": 0.0, "capacity": rb.storage.max_size}
    if resume:
        load_checkpoint(run, ck)
        logger.truncate(run.state["step"], last_logged=run.state["last"].get("step"))
    (run_dir / "episodes").mkdir(exist_ok=True)
    return run


# ---------------------------------------------------------------------------- steps
def _set_step(run: Run, step: int) -> None:
    if isinstance(run.reward, RewardSchedule):
        run.reward.set_step(step)
    if hasattr(run.agent, "set_step"):
        run.agent.set_step(step)


def collect(run: Run, batch: TensorDictBase) -> int:
    """Stores a batch of complete episodes (relabelled on the way in) and records its
    training reward and success; returns the number of env steps it holds."""
    cfg, state = run.cfg, run.state
    _set_step(run, state["step"])
    n = batch.numel()
    run.rb.extend(batch.exclude("loc", "scale"))
    if isinstance(run.transform, TrajectoryRewardTransform) and run.reward is not None:
        ret = float(run.transform.last_returns.mean())
    elif run.gaifo is not None:
        with torch.no_grad():
            r = run.gaifo.compute(batch.get("observation"), batch.get(("next", "observation")))
        ret = float(r.sum()) / cfg.num_envs
    else:
        ret = float(batch.get(("next", "reward")).sum()) / cfg.num_envs
    state["recent_reward"].append(ret)
    succ = float(batch.get(("next", "success")).float().sum())
    state["recent_success"].append(succ / cfg.num_envs)
    del state["recent_reward"][:-10], state["recent_success"][:-10]
    state["step"] += n
    state["episodes"] += cfg.num_envs
    return n


def update(run: Run, n_new: int, on_update: Callable[[int, int], None] | None = None
           ) -> dict[str, float]:
    """The agent updates owed for ``n_new`` new env steps (``update_every``), with GAIfO's
    discriminator steps between them; raises :class:`RewardSanityError` on non-finite
    losses or exploding Q values. ``on_update(i, k)``, when given, is called after the
    ``i``-th of the ``k`` updates (a progress bar's)."""
    cfg, state, agent = run.cfg, run.state, run.agent
    acfg = agent.config
    if state["step"] < acfg.random_steps or len(run.rb) < acfg.batch_size:
        return run.train_stats
    state["updates_owed"] += n_new / acfg.update_every
    k = int(state["updates_owed"])
    state["updates_owed"] -= k
    gaifo_every = cfg.gaifo.update_every
    stats = run.train_stats
    sample = None
    for i in range(k):
        if run.gaifo is not None and state["updates"] % gaifo_every == 0:
            disc = run.gaifo.update(run.rb.sample())
            stats = {**stats, "disc_accuracy": float(disc["accuracy"])}
        sample = run.rb.sample()
        stats = {**stats, **agent.update(sample)}
        state["updates"] += 1
        bad = {key: v for key, v in stats.items() if not math.isfinite(v)}
        if bad:
            raise RewardSanityError(f"non-finite losses at step {state['step']}: {bad}")
        if on_update is not None:
            on_update(i + 1, k)
    if sample is not None:
        q = agent.q_abs(sample)
        stats["q_abs"] = q
        state["q_abs_max"] = max(state["q_abs_max"], q)
        if not q <= cfg.max_abs_q:
            raise RewardSanityError(
                f"Q values reached {q:.3g} (--max-abs-q {cfg.max_abs_q:g}) at step "
                f"{state['step']}: the rewards are too large or the critic diverged; use a "
                f"bounded reward scale (--scale progress or bounded) or a smaller one, or "
                f"(with --scale first_episode) raise tau (--tau)."
            )
    run.train_stats = stats
    return stats


def evaluate_run(run: Run, on_episode: Callable[[int, int], None] | None = None
                 ) -> dict[str, Any]:
    """Deterministic evaluation episodes on the eval scenes; logs a row and saves the first
    episode's states (for ``orca-torch plot``). ``on_episode``: see
    :func:`~orca_torch.training.evaluate.evaluate`."""
    cfg, state = run.cfg, run.state
    env = _make_one_env(cfg, run.eval_seed, run.agent.uses_pixels)
    m = evaluate(env, run.agent.policy, episodes=cfg.eval_episodes, horizon=run.horizon,
                 expert_cum_success=run.expert_cum, on_episode=on_episode)
    env.close()
    ep = m.pop("first_episode")
    m.pop("episodes_norm")
    obs = torch.cat([ep.get("observation")[:1], ep.get(("next", "observation"))])  # (T+1, S)
    method = run.method
    atomic_save({"observation": obs, "step": state["step"], "method": method,
                 "success": ep.get(("next", "success")).reshape(-1)},
                run.run_dir / "episodes" / f"eval_{state['step']:08d}.pt")
    factor = run.reward.scale_factor if run.reward is not None else None
    row = {"step": state["step"], "episodes": state["episodes"],
           "wall_s": round(time.time() - state["t0"], 1), "reward_method": method, **m,
           "train_reward": float(np.mean(state["recent_reward"][-10:])),
           "train_success": float(np.mean(state["recent_success"][-10:])),
           **run.train_stats, "q_abs_max": state["q_abs_max"],
           "reward_scale": "" if factor is None else factor}
    run.logger.write(row)
    state["last"] = dict(row)
    return row


def save_checkpoint(run: Run) -> None:
    """Writes ``checkpoint.pt`` atomically. An on-disk buffer is dumped first into a folder
    named after the step (``buffer-<step>.ckpt``) that the checkpoint names, so a kill
    between the two leaves the previous checkpoint with its own buffer; older folders are
    removed once the checkpoint is in place."""
    state = run.state
    state["wall"] = time.time() - state["t0"]
    uses_disk = isinstance(run.rb.storage, LazyMemmapStorage)
    rb_dir = f"buffer-{state['step']:010d}.ckpt" if uses_disk else None
    if uses_disk:
        dump_replay_buffer(run.rb, run.run_dir / rb_dir)
    payload = {
        "agent": run.agent.state_dict(), "optim": run.agent.optim_state_dict(),
        "rb": None if uses_disk else run.rb.state_dict(), "rb_dir": rb_dir,
        "reward": None if run.reward is None else run.reward.state_dict(),
        "gaifo": None if run.gaifo is None else run.gaifo.state_dict(),
        "state": {k: v for k, v in state.items() if k != "t0"},
        "train_stats": dict(run.train_stats), "rng": _rng_state(),
    }
    atomic_save(payload, run.run_dir / "checkpoint.pt")
    for old in run.run_dir.glob("buffer-*.ckpt"):
        if old.name != rb_dir:
            shutil.rmtree(old, ignore_errors=True)


def load_checkpoint(run: Run, ck: dict | None = None) -> None:
    """Restores what :func:`save_checkpoint` wrote (``ck``: the loaded checkpoint)."""
    path = run.run_dir / "checkpoint.pt"
    ck = load_checkpoint_file(path) if ck is None else ck
    try:
        run.agent.load_state_dict(ck["agent"])
        run.agent.load_optim_state_dict(ck["optim"])
        if ck["rb"] is None:
            load_replay_buffer(run.rb, run.run_dir / ck["rb_dir"])
        else:
            run.rb.load_state_dict(ck["rb"])
        if run.reward is not None:
            run.reward.load_state_dict(ck["reward"])
        if run.gaifo is not None:
            run.gaifo.load_state_dict(ck["gaifo"])
        run.state = ck["state"]
        run.train_stats = dict(ck.get("train_stats", {}))
        _set_rng_state(ck["rng"])
    except (KeyError, RuntimeError, TypeError) as err:
        raise ValueError(
            f"the checkpoint {path} does not fit this run ({type(err).__name__}: {err}); was "
            f"it written by another version or configuration? Delete it to start afresh."
        ) from None
    if len(run.rb) > run.state["step"] or (run.state["step"] and len(run.rb) == 0):
        raise ValueError(
            f"the replay buffer restored for {path} holds {len(run.rb)} transitions, which "
            f"does not match the checkpoint's step {run.state['step']}: delete the run "
            f"directory's checkpoint to start afresh."
        )


# ---------------------------------------------------------------------------- progress
def _evals_left(step: int, next_eval: int, eval_every: int, steps: int,
                final_done: bool = False) -> int:
    """Evaluations a run at ``step`` still makes: one at each ``next_eval + k * eval_every``
    below ``steps``, and the final one (unless ``final_done``)."""
    if step >= steps:
        return 0 if final_done else 1
    return len(range(next_eval, steps, eval_every)) + 1


def _eta(*, warmup_left: int, update_left: int, evals_left: int, warmup_s: float | None,
         update_s: float | None, eval_s: float | None) -> tuple[float, list[str]]:
    """The seconds a run still needs: ``warmup_left`` random-action steps at ``warmup_s``
    seconds a step, ``update_left`` steps with agent updates at ``update_s`` (timed apart:
    once updates start a step can take a hundred times longer) and ``evals_left``
    evaluations at ``eval_s`` each. A None time is one not measured yet.

    Returns:
        The seconds of the parts measured, and the names of the parts still to come without
        a measurement (``"warm-up"``, ``"updates"``, ``"evaluations"``): while there are
        any, the seconds are only a lower bound.
    """
    seconds, unknown = 0.0, []
    for name, count, each in (("warm-up", warmup_left, warmup_s),
                              ("updates", update_left, update_s),
                              ("evaluations", evals_left, eval_s)):
        if count <= 0:
            continue
        if each is None:
            unknown.append(name)
        else:
            seconds += count * each
    return seconds, unknown


def _eta_text(seconds: float, unknown: list[str]) -> str:
    """:func:`_eta` for a progress bar: ``"ETA 12:30"``; ``"ETA unknown (...)"`` before any
    update was timed (warm-up steps say nothing of the steps after); ``"ETA > 12:30 (...)"``
    while the evaluations are not timed yet."""
    from tqdm import tqdm

    if "updates" in unknown:
        return "ETA unknown (no update timed yet)"
    if unknown:
        return f"ETA > {tqdm.format_interval(seconds)} ({' and '.join(unknown)} not timed yet)"
    return f"ETA {tqdm.format_interval(seconds)}"


class _Progress:
    """A run's tqdm bar: env steps, what the run is doing (warm-up, updates, evaluation
    episodes, a checkpoint), the last evaluation, and an ETA (:func:`_eta`) from the times
    this call measured: warm-up steps, steps with updates and evaluations, each apart."""

    def __init__(self, cfg: TrainConfig, state: dict[str, Any], random_steps: int):
        from tqdm.auto import tqdm

        self.cfg, self.state, self.random_steps = cfg, state, random_steps
        self.step = state["step"]  # steps collected and updated on (the bar's count)
        # tqdm's own "<remaining" is left out: it extrapolates the mean rate so far
        self.bar = tqdm(total=cfg.steps, initial=state["step"], disable=not cfg.progress,
                        unit="step", dynamic_ncols=True,
                        desc=f"{cfg.task} {cfg.reward} s{cfg.seed}",
                        bar_format="{l_bar}{bar}| {n_fmt}/{total_fmt} "
                                   "[{elapsed}, {rate_fmt}{postfix}]")
        self.timed = {"warm-up": [0.0, 0], "updates": [0.0, 0], "evaluations": [0.0, 0]}
        self.last_eval = ""
        self.final_done = False
        self._drawn = 0.0

    def _each(self, name: str) -> float | None:
        seconds, count = self.timed[name]
        return seconds / count if count else None

    def eta(self) -> str:
        cfg, step = self.cfg, self.step
        left = max(cfg.steps - step, 0)
        warmup_left = min(max(self.random_steps - step, 0), left)
        return _eta_text(*_eta(
            warmup_left=warmup_left, update_left=left - warmup_left,
            evals_left=_evals_left(step, self.state["next_eval"], cfg.eval_every, cfg.steps,
                                   final_done=self.final_done),
            warmup_s=self._each("warm-up"), update_s=self._each("updates"),
            eval_s=self._each("evaluations")))

    def show(self, doing: str | None = None, *, every: float = 0.0) -> None:
        """Redraws the postfix (at most once in ``every`` seconds)."""
        if self.bar.disable or time.monotonic() - self._drawn < every:
            return
        self._drawn = time.monotonic()
        if doing is None:
            doing = ("warm-up (random actions)" if self.step < self.random_steps
                     else "training")
        self.bar.set_postfix_str(", ".join(p for p in (doing, self.eta(), self.last_eval) if p))

    def timed_steps(self, n: int, seconds: float, updated: bool) -> None:
        """``n`` more steps are done; they took ``seconds`` (collecting and, when
        ``updated``, the agent's updates)."""
        entry = self.timed["updates" if updated else "warm-up"]
        entry[0] += seconds
        entry[1] += n
        self.step += n
        self.bar.update(n)
        self.show()

    def evaluated(self, row: dict[str, Any], seconds: float) -> None:
        entry = self.timed["evaluations"]
        entry[0] += seconds
        entry[1] += 1
        self.final_done = self.step >= self.cfg.steps
        self.last_eval = f"succ {row['success_rate']:.2f} norm {row['norm_return']:.2f}"
        self.show()

    def updating(self, i: int, k: int) -> None:
        self.show(f"update {i}/{k}", every=0.5)

    def evaluating(self, i: int, episodes: int) -> None:
        self.show(f"evaluating {i}/{episodes} episodes")


class _TqdmHandler(logging.Handler):
    """Writes log records above a tqdm bar (``tqdm.write``), plain text, on ``stream``."""

    def __init__(self, tqdm_cls, stream):
        super().__init__()
        self.tqdm_cls, self.stream = tqdm_cls, stream
        self.setFormatter(logging.Formatter("%(name)s [%(levelname)s] %(message)s"))

    def emit(self, record: logging.LogRecord) -> None:
        try:
            self.tqdm_cls.write(self.format(record), file=self.stream)
        except Exception:  # noqa: BLE001 - logging must never break the run
            self.handleError(record)


@contextlib.contextmanager
def _torchrl_logs_above(bar) -> Iterator[None]:
    """While ``bar`` is shown, torchrl's log lines (its handler writes coloured lines on
    stdout, which land inside the bar) go above the bar as plain text through
    ``tqdm.write``, on the stream torchrl's own handler uses; its handlers come back after.
    """
    if bar.disable:
        yield
        return
    import sys

    logger = logging.getLogger("torchrl")
    handlers = list(logger.handlers)
    stream = next((h.stream for h in handlers if isinstance(h, logging.StreamHandler)),
                  sys.stdout)
    ours = _TqdmHandler(type(bar), stream)
    ours.setLevel(min((h.level for h in handlers), default=logging.NOTSET))
    for h in handlers:
        logger.removeHandler(h)
    logger.addHandler(ours)
    try:
        yield
    finally:
        logger.removeHandler(ours)
        for h in handlers:
            logger.addHandler(h)


def _result(run: Run) -> dict[str, Any]:
    last = {k: v for k, v in run.state["last"].items()}
    return {**last, "step": run.state["step"], "run_dir": str(run.run_dir),
            "q_abs_max": run.state["q_abs_max"], "config": dataclasses.asdict(run.cfg)}


def _timed_checkpoints(cfg: TrainConfig) -> bool:
    """Whether the run checkpoints by wall time too (``checkpoint_minutes``): only where a
    resume can replay the rest of a segment exactly, Metaworld's fixed-length episodes
    (each batch one episode per env, the env reset after it, nothing in flight)."""
    from orca_torch.tasks import task_spec

    return bool(cfg.checkpoint_minutes) and task_spec(cfg.task).fixed_length


@holds_run_dir  # one writer per run directory: a second one fails at once (RunDirLocked)
def train(cfg: TrainConfig, *, resume: bool = False, stop_after_segments: int | None = None,
          stop_after_checkpoints: int | None = None, explicit: set[str] | None = None,
          overwrite: bool = False) -> dict:
    """Trains an agent from the demos with the configured reward; returns the final metrics.

    A checkpoint is written at the end of each segment (``checkpoint_every`` steps) and,
    within one, after an episode batch once ``checkpoint_minutes`` have passed since the
    last. Such a checkpoint records the batches already taken in the segment; a resume
    builds the segment's envs again and resets them that many times (the scenes those
    batches drew), so the run goes on as if never stopped.

    Args:
        cfg: the run's configuration.
        resume: continue from ``cfg.run_dir/checkpoint.pt`` (exactly where it stopped).
        stop_after_segments: stop after this many segments in this call (tests, time limits).
        stop_after_checkpoints: stop after this many checkpoints of any kind in this call.
        explicit, overwrite: see :func:`setup`.

    Returns:
        The last evaluation's metrics plus ``step``, ``run_dir``, ``q_abs_max`` (the largest
        |Q| seen) and ``config``; also written to ``result.json`` when the run completes.

    Raises:
        RewardSanityError: rewards or Q values left a sane range (the message says why).
    """
    from torchrl.collectors import Collector

    run = setup(cfg, resume=resume, explicit=explicit, overwrite=overwrite)
    cfg, state = run.cfg, run.state
    acfg = run.agent.config
    state["t0"] = time.time() - state["wall"]
    progress = _Progress(cfg, state, acfg.random_steps)
    every_s = cfg.checkpoint_minutes * 60 if _timed_checkpoints(cfg) else math.inf
    last_checkpoint = time.monotonic()
    segments_done = checkpoints = 0
    stop = False

    def checkpoint() -> bool:
        """Saves; True when this call should stop now."""
        nonlocal last_checkpoint, checkpoints
        progress.show("saving a checkpoint")
        save_checkpoint(run)
        last_checkpoint = time.monotonic()
        checkpoints += 1
        return stop_after_checkpoints is not None and checkpoints >= stop_after_checkpoints

    try:
        with _torchrl_logs_above(progress.bar):
            while state["step"] < cfg.steps and not stop:
                taken = state.get("segment_batches", 0)  # >0: resumed inside the segment
                if not taken:
                    state["segment_start"] = state["step"]
                start = state["segment_start"]
                seg_end = start + min(cfg.checkpoint_every, cfg.steps - start)
                # set before the collector exists: it may call the policy to read its outputs
                run.explore.random = state["step"] < acfg.random_steps
                rng = _rng_state()
                env = make_envs(cfg, cfg.seed * 100_003 + state["segment"],
                                run.agent.uses_pixels)
                for _ in range(taken):  # the scenes of the batches already taken
                    env.reset()
                collector = Collector(
                    env, run.explore, frames_per_batch=run.horizon * cfg.num_envs,
                    total_frames=-1, trajs_per_batch=cfg.num_envs, traj_format="cat",
                    auto_register_policy_transforms=False,
                )
                if taken:  # the random numbers as they were when the checkpoint was saved
                    _set_rng_state(rng)
                try:
                    t_batch = time.monotonic()
                    for batch in collector:
                        n = collect(run, batch)
                        state["segment_batches"] = state.get("segment_batches", 0) + 1
                        updates = state["updates"]
                        update(run, n, on_update=progress.updating)
                        progress.timed_steps(n, time.monotonic() - t_batch,
                                             state["updates"] > updates)
                        if state["step"] >= state["next_eval"] or state["step"] >= cfg.steps:
                            t_eval = time.monotonic()
                            row = evaluate_run(run, on_episode=progress.evaluating)
                            state["next_eval"] += cfg.eval_every
                            progress.evaluated(row, time.monotonic() - t_eval)
                        run.explore.random = state["step"] < acfg.random_steps  # next batch
                        if state["step"] >= seg_end:
                            break
                        if time.monotonic() - last_checkpoint >= every_s and checkpoint():
                            stop = True
                            break
                        t_batch = time.monotonic()
                finally:
                    collector.shutdown()
                if stop:
                    break
                state["segment"] += 1
                state["segment_batches"] = 0
                stop = checkpoint()
                segments_done += 1
                if stop_after_segments is not None and segments_done >= stop_after_segments:
                    break
    finally:
        progress.bar.close()
        run.logger.close()
    result = _result(run)
    if state["step"] >= cfg.steps:
        atomic_write_text(run.run_dir / "result.json", json.dumps(result, indent=1))
    return result
