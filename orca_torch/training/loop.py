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

import dataclasses
import json
import math
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tensordict import TensorDictBase
from torchrl.data import TensorDictReplayBuffer

from orca_torch.fileio import remove_stale_temporaries
from orca_torch.rewards import RewardSanityError, RewardSchedule, SequenceReward
from orca_torch.training.build import (
    ExplorePolicy,
    buffer_capacity,
    build_demos,
    build_gaifo,
    build_replay_buffer,
    build_reward,
    collector_devices,
    make_envs,
    make_one_env,
    policy_for_env,
    reward_features,
    rng_state,
    save_reward_file,
    seed_all,
    set_rng_state,
    to_run_device,
)
from orca_torch.training.checkpoint import (
    CHECKPOINT_KEYS,
    atomic_save,
    atomic_write_text,
    load_checkpoint_file,
    read_json,
)
from orca_torch.training.config import TrainConfig, prepare_config, resolve_config
from orca_torch.training.evaluate import evaluate
from orca_torch.training.logs import RunLogger
from orca_torch.training.progress import Progress, torchrl_logs_above
from orca_torch.training.resume import (
    check_resume_files,
    clear_run_dir,
    load_checkpoint,
    no_checkpoint_message,
    save_checkpoint,
    timed_checkpoints,
    used_directory_message,
)
from orca_torch.training.runlock import holds_run_dir
from orca_torch.training.state import RunState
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
    explore: ExplorePolicy
    horizon: int
    expert_cum: float
    eval_seed: int
    logger: RunLogger
    state: RunState = field(default_factory=RunState)
    train_stats: dict[str, float] = field(default_factory=dict)
    # seconds and counts of relabelling and updates since the last evaluation (for the log;
    # measures the machine, not the run: not checkpointed)
    times: dict[str, tuple[float, int]] = field(default_factory=dict)
    # cfg.torch_device, resolved once: the agent, its samples, the reward and GAIfO's
    device: torch.device = field(default_factory=lambda: torch.device("cpu"))

    @property
    def method(self) -> str:
        """The reward in use now."""
        if self.reward is not None:
            return self.reward.method
        return self.cfg.reward_spec.methods[0]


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


def setup(cfg: TrainConfig, *, resume: bool = False, explicit: set[str] | None = None,
          overwrite: bool = False, prepared: bool = False) -> Run:
    """Builds (or, with ``resume``, restores) everything a run needs.

    Args:
        cfg: the run's configuration (checked and resolved by :func:`prepare_config` first,
            before anything slow).
        resume: continue the run in ``cfg.run_dir`` from its checkpoint.
        explicit: see :func:`resolve_config`.
        overwrite: start afresh in a run directory that holds another run (its files are
            deleted); without it such a directory is refused.
        prepared: ``cfg`` is :func:`prepare_config`'s result already (the CLI prepares it
            to print the plan and to report bad flags as usage errors).
    """
    if not prepared:
        cfg = prepare_config(cfg, resume=resume, explicit=explicit)
    run_dir = Path(cfg.run_dir)
    ckpt_path = run_dir / "checkpoint.pt"
    ck = None
    if resume:
        if not ckpt_path.exists():
            raise FileNotFoundError(no_checkpoint_message(run_dir, cfg))
        # first: its buffer capacity sizes the buffer
        ck = load_checkpoint_file(ckpt_path, keys=CHECKPOINT_KEYS)
        # the run's other files agree with it (before anything is built or written)
        check_resume_files(run_dir, ck, cfg)
    elif (run_dir / "config.json").exists() and not overwrite:
        raise FileExistsError(used_directory_message(run_dir))
    if cfg.torch_threads:
        torch.set_num_threads(cfg.torch_threads)
    seed_all(cfg.seed)

    from orca_torch.agents import make_agent
    from orca_torch.tasks import task_spec

    def say(text: str) -> None:  # what setup is doing (it can take minutes with frames)
        if cfg.progress_bar:
            print(f"{run_dir}: {text}", file=sys.stderr, flush=True)

    # everything that can fail on the run's inputs (demo files, the reward, an env) comes
    # first: a run that fails there leaves no file behind, so the corrected retry starts
    frames = cfg.reward_input == "pixels"
    say("loading the demos" if cfg.demos else "collecting the scripted expert's demo"
        + (" (rendering its frames)" if frames else ""))
    demos = build_demos(cfg)
    if frames:
        say(f"loading the frame encoder {cfg.encoder_spec} and encoding the demo's frames")
    reward = build_reward(cfg, demos)
    gaifo = build_gaifo(cfg, demos) if cfg.reward_spec.kind == "gaifo" else None
    probe_env = make_one_env(cfg, cfg.seed, cfg.pixel_agent)
    device = cfg.torch_device
    agent = make_agent(cfg.agent, probe_env, config=cfg.agent_settings(), device=device)
    horizon = task_spec(cfg.task).horizon
    # every input is read and checked: only now is an old run (--overwrite) deleted
    if not resume and (run_dir / "config.json").exists():
        clear_run_dir(run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    remove_stale_temporaries(run_dir)  # a killed writer's (older than a minute)
    atomic_write_text(run_dir / "config.json", cfg.to_json())  # with a resume's new --steps
    # a video-only demo (frames alone) has no states to save
    atomic_save({"demo_states": [d.get("state", None) for d in demos]}, run_dir / "demos.pt")
    if reward is not None:  # for plots (rebuild_reward); a resume writes it again
        save_reward_file(reward, run_dir / "reward.pt")
    capacity = None if ck is None else RunState.from_dict(ck["state"]).capacity
    rb, transform = build_replay_buffer(cfg, agent, reward, gaifo, run_dir, horizon,
                                        capacity=capacity)
    explore = ExplorePolicy(agent.policy, probe_env.action_spec)
    probe_env.close()
    eval_seed = evaluation_seed(cfg)
    if not (run_dir / "expert.json").exists():
        say(f"measuring the scripted expert's score on the {cfg.eval_episodes} evaluation "
            f"scenes (the normalised return's denominator)")
    expert_cum = _expert_cumulative_success(run_dir, cfg, demos, eval_seed)
    logger = RunLogger(run_dir, cfg.logger, name=run_dir.name)
    run = Run(cfg=cfg, run_dir=run_dir, demos=demos, reward=reward, gaifo=gaifo, agent=agent,
              rb=rb, transform=transform, explore=explore, horizon=horizon,
              expert_cum=expert_cum, eval_seed=eval_seed, logger=logger, device=device)
    run.state = RunState(next_eval=cfg.eval_every, capacity=rb.storage.max_size)
    if resume:
        load_checkpoint(run, ck)
        logger.truncate(run.state.step, last_row=run.state.last)
        if run.state.step < cfg.steps:  # it goes on: an earlier result is not its own
            (run_dir / "result.json").unlink(missing_ok=True)
    (run_dir / "episodes").mkdir(exist_ok=True)
    return run


# ---------------------------------------------------------------------------- steps
def _add_time(run: Run, what: str, seconds: float, count: int) -> None:
    """Adds to the time spent on ``what`` since the last evaluation (``count`` episodes or
    updates); read by :func:`_take_times`. Not part of what a run learns."""
    if count:
        s, c = run.times.get(what, (0.0, 0))
        run.times[what] = (s + seconds, c + count)


def _take_times(run: Run) -> dict[str, float]:
    """The mean relabelling time per episode and time per update since the last evaluation
    (ms), for the log; starts the next interval."""
    times, run.times = run.times, {}
    out = {}
    for what, key in (("reward", "reward_ms_per_episode"), ("update", "update_ms")):
        s, c = times.get(what, (0.0, 0))
        if c:
            out[key] = round(s / c * 1e3, 3)
    return out


def _set_step(run: Run, step: int) -> None:
    if isinstance(run.reward, RewardSchedule):
        run.reward.set_step(step)
    if hasattr(run.agent, "set_step"):
        run.agent.set_step(step)


def collect(run: Run, batch: TensorDictBase) -> int:
    """Stores a batch of complete episodes (relabelled on the way in) and records its
    training reward and success; returns the number of env steps it holds."""
    cfg, state = run.cfg, run.state
    _set_step(run, state.step)
    n = batch.numel()
    t0 = time.perf_counter()
    run.rb.extend(batch.exclude("loc", "scale"))  # relabels: the sequence reward's whole cost
    _add_time(run, "reward", time.perf_counter() - t0, cfg.num_envs)
    if isinstance(run.transform, TrajectoryRewardTransform) and run.reward is not None:
        ret = float(run.transform.last_returns.mean())
    elif run.gaifo is not None:
        with torch.no_grad():
            r = run.gaifo.compute(batch.get("observation"), batch.get(("next", "observation")))
        ret = float(r.sum()) / cfg.num_envs
    else:
        ret = float(batch.get(("next", "reward")).sum()) / cfg.num_envs
    state.recent_reward.append(ret)
    succ = float(batch.get(("next", "success")).float().sum())
    state.recent_success.append(succ / cfg.num_envs)
    del state.recent_reward[:-10], state.recent_success[:-10]
    state.step += n
    state.episodes += cfg.num_envs
    return n


def update(run: Run, n_new: int, on_update: Callable[[int, int], None] | None = None
           ) -> dict[str, float]:
    """The agent updates owed for ``n_new`` new env steps (``update_every``), with GAIfO's
    discriminator steps between them; raises :class:`RewardSanityError` on non-finite
    losses or exploding Q values. ``on_update(i, k)``, when given, is called after the
    ``i``-th of the ``k`` updates (a progress bar's)."""
    cfg, state, agent = run.cfg, run.state, run.agent
    acfg = agent.config
    if state.step < acfg.random_steps or len(run.rb) < acfg.batch_size:
        return run.train_stats
    state.updates_owed += n_new / acfg.update_every
    k = int(state.updates_owed)
    state.updates_owed -= k
    gaifo_every = cfg.gaifo.update_every
    stats = run.train_stats
    sample = None
    t0 = time.perf_counter()
    for i in range(k):
        if run.gaifo is not None and state.updates % gaifo_every == 0:
            disc = run.gaifo.update(to_run_device(run.rb.sample(), run.device))
            stats = {**stats, "disc_accuracy": float(disc["accuracy"])}
        sample = to_run_device(run.rb.sample(), run.device)
        stats = {**stats, **agent.update(sample)}
        state.updates += 1
        bad = {key: v for key, v in stats.items() if not math.isfinite(v)}
        if bad:
            raise RewardSanityError(f"non-finite losses at step {state.step}: {bad}")
        if on_update is not None:
            on_update(i + 1, k)
    _add_time(run, "update", time.perf_counter() - t0, k)  # each reads its losses: synced
    if sample is not None:
        q = agent.q_abs(sample)
        stats["q_abs"] = q
        state.q_abs_max = max(state.q_abs_max, q)
        if not q <= cfg.max_abs_q:
            raise RewardSanityError(
                f"Q values reached {q:.3g} (--max-abs-q {cfg.max_abs_q:g}) at step "
                f"{state.step}: the rewards are too large or the critic diverged; use a "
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
    env = make_one_env(cfg, run.eval_seed, run.agent.uses_pixels)
    m = evaluate(env, policy_for_env(run.agent.policy, run.device),
                 episodes=cfg.eval_episodes, horizon=run.horizon,
                 expert_cum_success=run.expert_cum, on_episode=on_episode)
    env.close()
    ep = m.pop("first_episode")
    m.pop("episodes_norm")
    obs = torch.cat([ep.get("observation")[:1], ep.get(("next", "observation"))])  # (T+1, S)
    method = run.method
    atomic_save({"observation": obs, "step": state.step, "method": method,
                 "success": ep.get(("next", "success")).reshape(-1)},
                run.run_dir / "episodes" / f"eval_{state.step:08d}.pt")
    factor = run.reward.scale_factor if run.reward is not None else None
    timing = _take_times(run)
    if run.device.type == "cuda":
        timing["device_memory_mb"] = round(torch.cuda.max_memory_allocated(run.device) / 2**20,
                                           1)
    row = {"step": state.step, "episodes": state.episodes,
           "wall_s": round(time.time() - state.t0, 1), "reward_method": method, **m,
           "train_reward": float(np.mean(state.recent_reward[-10:])),
           "train_success": float(np.mean(state.recent_success[-10:])),
           **run.train_stats, "q_abs_max": state.q_abs_max,
           "reward_scale": "" if factor is None else factor, **timing}
    run.logger.write(row)
    state.last = dict(row)
    return row


def _result(run: Run) -> dict[str, Any]:
    last = {k: v for k, v in run.state.last.items()}
    return {**last, "step": run.state.step, "run_dir": str(run.run_dir),
            "q_abs_max": run.state.q_abs_max, "config": dataclasses.asdict(run.cfg)}


@holds_run_dir  # one writer per run directory: a second one fails at once (RunDirLocked)
def train(cfg: TrainConfig, *, resume: bool = False, stop_after_segments: int | None = None,
          stop_after_checkpoints: int | None = None, explicit: set[str] | None = None,
          overwrite: bool = False, prepared: bool = False) -> dict:
    """Trains an agent from the demos with the configured reward; returns the final metrics.

    A checkpoint is written before the first step of a new run (so a run stopped early
    resumes), at the end of each segment (``checkpoint_every`` steps) and, within one,
    after an episode batch once ``checkpoint_minutes`` have passed since the last (only
    those two count for ``stop_after_checkpoints``). Such a checkpoint records the batches
    already taken in the segment; a resume builds the segment's envs again and resets them
    that many times (the scenes those batches drew), so the run goes on as if never stopped.

    Args:
        cfg: the run's configuration.
        resume: continue from ``cfg.run_dir/checkpoint.pt`` (exactly where it stopped).
        stop_after_segments: stop after this many segments in this call (tests, time limits).
        stop_after_checkpoints: stop after this many checkpoints of any kind in this call.
        explicit, overwrite, prepared: see :func:`setup`.

    Returns:
        The last evaluation's metrics plus ``step``, ``run_dir``, ``q_abs_max`` (the largest
        |Q| seen) and ``config``; also written to ``result.json`` when the run completes.

    Raises:
        RewardSanityError: rewards or Q values left a sane range (the message says why).
    """
    from torchrl.collectors import Collector

    run = setup(cfg, resume=resume, explicit=explicit, overwrite=overwrite, prepared=prepared)
    cfg, state = run.cfg, run.state
    acfg = run.agent.config
    state.t0 = time.time() - state.wall
    progress = Progress(cfg, state, acfg.random_steps)
    every_s = cfg.checkpoint_minutes * 60 if timed_checkpoints(cfg) else math.inf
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
        if not resume:  # a run stopped before its first segment ends can still --resume
            progress.show("saving the first checkpoint (step 0)")
            save_checkpoint(run)
        with torchrl_logs_above(progress.bar):
            while state.step < cfg.steps and not stop:
                taken = state.segment_batches  # >0: resumed inside the segment
                if not taken:
                    state.segment_start = state.step
                start = state.segment_start
                seg_end = start + min(cfg.checkpoint_every, cfg.steps - start)
                # set before the collector exists: it may call the policy to read its outputs
                run.explore.random = state.step < acfg.random_steps
                rng = rng_state()
                env = make_envs(cfg, cfg.seed * 100_003 + state.segment,
                                run.agent.uses_pixels)
                for _ in range(taken):  # the scenes of the batches already taken
                    env.reset()
                collector = Collector(
                    env, run.explore, frames_per_batch=run.horizon * cfg.num_envs,
                    total_frames=-1, trajs_per_batch=cfg.num_envs, traj_format="cat",
                    auto_register_policy_transforms=False, **collector_devices(run.device),
                )
                if taken:  # the random numbers as they were when the checkpoint was saved
                    set_rng_state(rng)
                try:
                    t_batch = time.monotonic()
                    for batch in collector:
                        progress.show("relabelling the episode (the sequence reward)"
                                      if run.reward is not None else None)
                        n = collect(run, batch)
                        progress.collected(n, time.monotonic() - t_batch)
                        state.segment_batches += 1
                        updates = state.updates
                        update(run, n, on_update=progress.updating)
                        progress.timed_steps(n, time.monotonic() - t_batch,
                                             state.updates > updates)
                        if state.step >= state.next_eval or state.step >= cfg.steps:
                            t_eval = time.monotonic()
                            row = evaluate_run(run, on_episode=progress.evaluating)
                            state.next_eval += cfg.eval_every
                            progress.evaluated(row, time.monotonic() - t_eval)
                        run.explore.random = state.step < acfg.random_steps  # next batch
                        if state.step >= seg_end:
                            break
                        if time.monotonic() - last_checkpoint >= every_s and checkpoint():
                            stop = True
                            break
                        t_batch = time.monotonic()
                finally:
                    collector.shutdown()
                if stop:
                    break
                state.segment += 1
                state.segment_batches = 0
                stop = checkpoint()
                segments_done += 1
                if stop_after_segments is not None and segments_done >= stop_after_segments:
                    break
    finally:
        progress.bar.close()
        run.logger.close()
    result = _result(run)
    if state.step >= cfg.steps:
        atomic_write_text(run.run_dir / "result.json", json.dumps(result, indent=1))
    return result
