"""The training loop: Collector -> relabelled replay buffer -> agent updates, with periodic
evaluation, a CSV log, checkpoints and exact resume.

A run is cut into *segments* of ``checkpoint_every`` env steps. Each segment builds a fresh
collector over envs seeded from ``(seed, segment)``, so a run resumed from the checkpoint
written at the end of segment k replays segment k+1 exactly as an uninterrupted run would
(the agent, optimisers, replay buffer, reward scales and RNG states are all restored).
"""

from __future__ import annotations

import csv
import functools
import json
import math
import random
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tensordict.nn import TensorDictModuleBase
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer

from orca_torch.training.episodes import EpisodeRelabel
from orca_torch.training.evaluate import evaluate, expert_cumulative_success
from orca_torch.training.relabel import (
    DemoReward,
    RewardSanityError,
    RewardSchedule,
    parse_reward_schedule,
)

__all__ = ["TrainConfig", "train", "build_demos", "make_feature_fn", "RewardSanityError"]

# options of each reward method on Metaworld state features (Euclidean cost, demo spread 1):
# with the paper's tau = 1 ORCA's random-episode rewards underflow to 1e-29..1e-44, so the
# first-episode scale explodes; tau = 10 was measured to learn.
STATE_REWARD_DEFAULTS: dict[str, dict[str, Any]] = {"orca": {"tau": 10.0}}


@dataclass
class TrainConfig:
    """Everything a run needs; saved as ``config.json`` in the run directory."""

    task: str = "door-close-v3"
    reward: str = "orca"  # a method or a schedule "temporal_ot:500000,orca"
    demos: list[str] = field(default_factory=list)  # demo files; empty: collect one
    misaligned: str | None = None  # "fast:2" -> misalign(speed="fast", level=2)
    demo_seed: int = 1000  # seed of the collected expert demo (the learner's scenes differ)
    agent: str = "sac"
    steps: int = 1_000_000
    seed: int = 0
    num_envs: int = 1
    eval_every: int = 10_000
    eval_episodes: int = 10
    checkpoint_every: int = 50_000
    tau: float | None = None  # ORCA temperature (default: per STATE_REWARD_DEFAULTS)
    reward_scale: float | None = None  # None: the paper's 10/|first episode sum|
    context: int = 3
    metric: str = "euclidean"
    pixel_size: int = 84
    agent_options: dict[str, Any] = field(default_factory=dict)  # e.g. {"hidden": 256}
    fast: bool = False  # the smaller CPU agent settings (FAST_SAC)
    threads: int | None = None
    progress: bool = True
    max_abs_q: float = 1e5
    out: str = "runs/run"


# ---------------------------------------------------------------------------- demos


def build_demos(cfg: TrainConfig) -> list:
    """The run's demos: loaded from ``cfg.demos`` or collected from the scripted expert,
    then misaligned when ``cfg.misaligned`` is set (``"speed:level"``)."""
    from orca_torch.tasks import collect_demo, load_demo, misalign

    demos = [load_demo(p) for p in cfg.demos] or [
        collect_demo(cfg.task, seed=cfg.demo_seed, pixels=False)
    ]
    if cfg.misaligned:
        speed, _, level = cfg.misaligned.partition(":")
        demos = [misalign(d, speed=speed, level=int(level or 1), seed=cfg.demo_seed + i)
                 for i, d in enumerate(demos)]
    return demos


def make_feature_fn(task: str, demo_states: list[torch.Tensor]):
    """``states (B, T, S) -> reward features`` for the task's suite, scaled by the demos."""
    from orca_torch.tasks.metaworld import TASKS, metaworld_feature_scale, metaworld_reward_features

    if task in TASKS:
        scale = metaworld_feature_scale(torch.cat([d[:, :39] for d in demo_states]))
        return functools.partial(metaworld_reward_features, scale=scale)
    from orca_torch.tasks import humanoid_reward_features

    return functools.partial(humanoid_reward_features, task=task)


# ---------------------------------------------------------------------------- envs, agents


def _make_one_env(task: str, seed: int, pixels: bool, size: int):
    from orca_torch.tasks import make_env

    env = make_env(task, seed=seed, pixels=pixels, size=size)
    if pixels:
        from orca_torch.agents.drqv2 import pixel_transforms

        env = pixel_transforms(env)
    return env


def make_envs(cfg: TrainConfig, seed: int, pixels: bool):
    """One env, or TorchRL's ``ParallelEnv`` of ``cfg.num_envs`` (one process each)."""
    if cfg.num_envs <= 1:
        return _make_one_env(cfg.task, seed, pixels, cfg.pixel_size)
    from torchrl.envs import ParallelEnv

    fns = [functools.partial(_make_one_env, cfg.task, seed * 7919 + i, pixels, cfg.pixel_size)
           for i in range(cfg.num_envs)]
    return ParallelEnv(cfg.num_envs, fns)


def make_agent(cfg: TrainConfig, env):
    from orca_torch.agents import make_agent as _make

    return _make(cfg.agent, env, fast=cfg.fast, **cfg.agent_options)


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


# ---------------------------------------------------------------------------- the run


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


_CSV_FIELDS = ["step", "episodes", "wall_s", "reward_method", "success_rate", "cum_success",
               "norm_return", "norm_iqm", "norm_se", "env_return", "train_reward",
               "train_success", "loss_actor", "loss_qvalue", "alpha", "q_abs"]


class _Logger:
    def __init__(self, run_dir: Path):
        self.path = run_dir / "log.csv"
        self.tb = None
        try:
            from torch.utils.tensorboard import SummaryWriter

            self.tb = SummaryWriter(str(run_dir / "tb"))
        except Exception:  # tensorboard not installed: CSV only
            self.tb = None

    def write(self, row: dict[str, Any], truncate_after: int | None = None) -> None:
        new = not self.path.exists()
        with self.path.open("a", newline="") as f:
            w = csv.DictWriter(f, fieldnames=_CSV_FIELDS, extrasaction="ignore")
            if new:
                w.writeheader()
            w.writerow(row)
        if self.tb is not None:
            for k, v in row.items():
                if isinstance(v, (int, float)) and k != "step":
                    self.tb.add_scalar(k, v, row["step"])

    def truncate(self, step: int) -> None:
        """Drops rows logged after ``step`` (written after the checkpoint a resume uses)."""
        if not self.path.exists():
            return
        with self.path.open() as f:
            rows = [r for r in csv.DictReader(f) if int(r["step"]) <= step]
        with self.path.open("w", newline="") as f:
            w = csv.DictWriter(f, fieldnames=_CSV_FIELDS)
            w.writeheader()
            w.writerows(rows)


def train(
    cfg: TrainConfig, *, resume: bool = False, stop_after_segments: int | None = None
) -> dict:
    """Trains an agent from the demos with the configured reward; returns the final metrics.

    Args:
        cfg: the run's configuration.
        resume: continue from ``cfg.out/checkpoint.pt`` (exactly where it stopped).
        stop_after_segments: stop after this many segments in this call (tests, time limits).

    Returns:
        The last evaluation's metrics plus ``step`` and ``run_dir``.

    Raises:
        RewardSanityError: rewards or Q values left a sane range (the message says why).
    """
    from torchrl.collectors import Collector
    from tqdm.auto import tqdm

    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    run_dir = Path(cfg.out)
    run_dir.mkdir(parents=True, exist_ok=True)
    ckpt_path = run_dir / "checkpoint.pt"
    if resume and not ckpt_path.exists():
        raise FileNotFoundError(f"--resume: no checkpoint at {ckpt_path}")
    if resume:
        saved = json.loads((run_dir / "config.json").read_text())
        saved.update({"steps": cfg.steps, "progress": cfg.progress, "threads": cfg.threads})
        cfg = TrainConfig(**saved)
    else:
        (run_dir / "config.json").write_text(json.dumps(asdict(cfg), indent=1))
    _seed_all(cfg.seed)

    # demos and rewards ------------------------------------------------------------------
    demos = build_demos(cfg)
    demo_states = [d.get("state") for d in demos]
    features = make_feature_fn(cfg.task, demo_states)
    demo_feats = [features(s[None])[0] for s in demo_states]
    torch.save({"demo_features": demo_feats, "demo_states": demo_states}, run_dir / "demos.pt")
    schedule = parse_reward_schedule(cfg.reward)

    def make_reward(name: str) -> DemoReward:
        options = dict(STATE_REWARD_DEFAULTS.get(name, {}))
        if cfg.tau is not None and name == "orca":
            options["tau"] = cfg.tau
        return DemoReward(demo_feats, method=name, config=options, metric=cfg.metric,
                          context=cfg.context,
                          scale="first_episode" if cfg.reward_scale is None else cfg.reward_scale)

    rewards = RewardSchedule(schedule, make_reward)

    # agent, buffer -------------------------------------------------------------------------
    probe_env = _make_one_env(cfg.task, cfg.seed, cfg.agent != "sac", cfg.pixel_size)
    agent = make_agent(cfg, probe_env)
    from orca_torch.tasks import TASKS

    horizon = (TASKS[cfg.task].horizon if cfg.task in TASKS
               else int(demos[0].get_non_tensor(("meta", "horizon"))))
    acfg = agent.config
    relabel = EpisodeRelabel(rewards.at, features, n_step=agent.n_step, gamma=acfg.gamma)
    rb = TensorDictReplayBuffer(
        storage=LazyTensorStorage(min(acfg.buffer_size, cfg.steps + horizon * cfg.num_envs)),
        batch_size=acfg.batch_size, transform=relabel,
    )
    explore = _ExplorePolicy(agent.policy, probe_env.action_spec)
    eval_seed = cfg.seed + 1_000_003
    expert_path = run_dir / "expert.json"
    if expert_path.exists():
        expert_cum = json.loads(expert_path.read_text())["cum_success"]
    elif cfg.task in TASKS:
        expert_cum = expert_cumulative_success(cfg.task, seed=eval_seed, episodes=cfg.eval_episodes)
        expert_path.write_text(json.dumps({"cum_success": expert_cum}))
    else:
        succ = demos[0].get("success").float()
        expert_cum = float(succ.sum() + max(horizon - succ.numel(), 0) * succ[-1])
        expert_path.write_text(json.dumps({"cum_success": expert_cum}))

    state = {"step": 0, "episodes": 0, "segment": 0, "updates_owed": 0.0,
             "next_eval": cfg.eval_every, "wall": 0.0, "last": {}, "recent_reward": [],
             "recent_success": []}
    logger = _Logger(run_dir)
    if resume:
        ck = torch.load(ckpt_path, weights_only=False)
        agent.load_state_dict(ck["agent"])
        agent.load_optim_state_dict(ck["optim"])
        rb.load_state_dict(ck["rb"])
        rewards.load_state_dict(ck["rewards"])
        state = ck["state"]
        _set_rng_state(ck["rng"])
        logger.truncate(state["step"])
    (run_dir / "episodes").mkdir(exist_ok=True)

    bar = tqdm(total=cfg.steps, initial=state["step"], disable=not cfg.progress, unit="step",
               dynamic_ncols=True, desc=f"{cfg.task} {cfg.reward} s{cfg.seed}")
    train_stats: dict[str, float] = {}
    segments_done = 0
    t0 = time.time() - state["wall"]
    last = state["last"]
    recent_reward, recent_success = state["recent_reward"], state["recent_success"]

    def run_eval() -> dict:
        env = _make_one_env(cfg.task, eval_seed, agent.uses_pixels, cfg.pixel_size)
        m = evaluate(env, agent.policy, episodes=cfg.eval_episodes, horizon=horizon,
                     expert_cum_success=expert_cum)
        env.close()
        ep = m.pop("first_episode")
        from orca_torch.training.episodes import episode_states

        states, _ = episode_states([ep])
        torch.save({"states": states[0], "features": features(states)[0], "step": state["step"],
                    "method": rewards.at(state["step"]).method,
                    "success": ep.get(("next", "success")).reshape(-1)},
                   run_dir / "episodes" / f"eval_{state['step']:08d}.pt")
        return m

    while state["step"] < cfg.steps:
        seg_steps = min(cfg.checkpoint_every, cfg.steps - state["step"])
        # set before the collector exists: it may call the policy to read its outputs
        explore.random = state["step"] < acfg.random_steps
        env = make_envs(cfg, cfg.seed * 100_003 + state["segment"], agent.uses_pixels)
        collector = Collector(
            env, explore, frames_per_batch=horizon * cfg.num_envs, total_frames=-1,
            trajs_per_batch=cfg.num_envs, traj_format="cat", auto_register_policy_transforms=False,
        )
        seg_end = state["step"] + seg_steps
        try:
            for batch in collector:
                relabel.step = state["step"]
                if hasattr(agent, "set_step"):
                    agent.set_step(state["step"])
                n = batch.numel()
                rb.extend(batch)
                ep_r = relabel.last_rewards
                recent_reward.append(float(ep_r.sum(-1).mean()))
                succ = float(batch.get(("next", "success")).float().sum())
                recent_success.append(succ / cfg.num_envs)
                del recent_reward[:-10], recent_success[:-10]
                state["step"] += n
                state["episodes"] += cfg.num_envs
                bar.update(n)
                if state["step"] >= acfg.random_steps and len(rb) >= acfg.batch_size:
                    state["updates_owed"] += n / acfg.update_every
                    k = int(state["updates_owed"])
                    state["updates_owed"] -= k
                    for _ in range(k):
                        sample = rb.sample()
                        train_stats = agent.update(sample)
                        if not all(math.isfinite(v) for v in train_stats.values()):
                            raise RewardSanityError(f"non-finite losses at step {state['step']}: "
                                                    f"{train_stats}")
                    if k:
                        q = agent.q_abs(sample)
                        train_stats["q_abs"] = q
                        if not q <= cfg.max_abs_q:
                            raise RewardSanityError(
                                f"Q values reached {q:.3g} (limit {cfg.max_abs_q:g}) at step "
                                f"{state['step']}: the rewards are too large or the critic "
                                "diverged; lower the reward scale or raise tau.")
                if state["step"] >= state["next_eval"] or state["step"] >= cfg.steps:
                    m = run_eval()
                    state["next_eval"] += cfg.eval_every
                    last = {"step": state["step"], "episodes": state["episodes"],
                            "wall_s": round(time.time() - t0, 1),
                            "reward_method": rewards.at(state["step"] - 1).method,
                            **{k: v for k, v in m.items() if k != "episodes_norm"},
                            "train_reward": float(np.mean(recent_reward[-10:])),
                            "train_success": float(np.mean(recent_success[-10:])),
                            **train_stats}
                    logger.write(last)
                    bar.set_postfix(succ=f"{m['success_rate']:.2f}", norm=f"{m['norm_return']:.2f}")
                    state["last"] = {k: v for k, v in last.items()}
                explore.random = state["step"] < acfg.random_steps  # for the next batch
                if state["step"] >= seg_end:
                    break
        finally:
            collector.shutdown()
        state["segment"] += 1
        state["wall"] = time.time() - t0
        torch.save({"agent": agent.state_dict(), "optim": agent.optim_state_dict(),
                    "rb": rb.state_dict(), "rewards": rewards.state_dict(), "state": state,
                    "rng": _rng_state()}, ckpt_path)
        segments_done += 1
        if stop_after_segments is not None and segments_done >= stop_after_segments:
            break
    bar.close()
    return {**state["last"], "step": state["step"], "run_dir": str(run_dir)}
