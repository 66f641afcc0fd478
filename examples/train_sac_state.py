"""State SAC on a Metaworld task, rewarded by ORCA against one misaligned scripted demo.

One readable file (CleanRL style) with the pieces `orca-torch train` assembles, all public
API: the reward module (ORCAReward + the Metaworld trajectory features), a replay buffer
whose TrajectoryRewardTransform relabels every complete episode on `extend`, a TorchRL
Collector yielding complete episodes, and SAC updates. No checkpoints or logs: see
`orca-torch train --help` for those.

    python examples/train_sac_state.py --task door-close-v3 --steps 30000
"""

from __future__ import annotations

import argparse
from dataclasses import dataclass

import torch
from tensordict.nn import InteractionType, set_interaction_type
from torchrl.collectors import Collector
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer

from orca_torch import ORCAReward
from orca_torch.agents import FAST_SAC, SACAgent
from orca_torch.tasks import MetaworldFeatures, collect_demo, make_env, misalign, task_spec
from orca_torch.transforms import TrajectoryRewardTransform


@dataclass
class Config:
    task: str = "door-close-v3"
    steps: int = 30_000
    seed: int = 0
    # ORCA's scale: "progress" (the library's default: a temperature set by the demo's own
    # costs, tau cancels, plus in-order progress) or "first_episode" (the paper's, at tau)
    scale: str = "progress"
    # ORCA's temperature on state features, used by scale="first_episode" only (there tau = 1
    # makes random episodes' rewards underflow, see README); "progress" sets its own
    tau: float = 10.0
    misaligned: str = "fast"
    level: int = 2
    eval_every: int = 5_000


def critic_loss_text(stats: dict[str, float]) -> str:
    """The last update's critic loss, or that no update has run yet (the random warm-up)."""
    if "loss_qvalue" not in stats:
        return "critic loss - (no update yet)"
    return f"critic loss {stats['loss_qvalue']:.3f}"


def main(cfg: Config) -> None:
    torch.manual_seed(cfg.seed)
    horizon = task_spec(cfg.task).horizon

    # one misaligned expert demo; the reward compares scene-invariant state features
    demo = misalign(collect_demo(cfg.task, seed=1000, pixels=False), speed=cfg.misaligned,
                    level=cfg.level, seed=0)
    reward = ORCAReward(demo["state"], trajectory_features=MetaworldFeatures(demo),
                        metric="euclidean", context=3, tau=cfg.tau, scale=cfg.scale)

    env = make_env(cfg.task, seed=cfg.seed)
    agent = SACAgent(env.observation_spec["observation"].shape[-1], env.action_spec, FAST_SAC)
    buffer = TensorDictReplayBuffer(
        storage=LazyTensorStorage(cfg.steps), batch_size=FAST_SAC.batch_size,
        transform=TrajectoryRewardTransform(reward),  # relabels whole episodes on extend
    )
    collector = Collector(env, agent.policy, frames_per_batch=horizon, total_frames=cfg.steps,
                          trajs_per_batch=1, traj_format="cat",
                          init_random_frames=FAST_SAC.random_steps,
                          auto_register_policy_transforms=False)
    eval_env = make_env(cfg.task, seed=cfg.seed + 10_000)
    steps, stats = 0, {}
    for episode in collector:  # one complete episode per batch
        buffer.extend(episode)
        steps += episode.numel()
        if steps >= FAST_SAC.random_steps:
            for _ in range(episode.numel()):
                stats = agent.update(buffer.sample())
        if steps % cfg.eval_every < horizon:
            with set_interaction_type(InteractionType.DETERMINISTIC), torch.no_grad():
                success = [eval_env.rollout(horizon, agent.policy)["next", "success"].float()
                           for _ in range(5)]
            print(f"step {steps}: eval success rate "
                  f"{torch.stack([s[-1] for s in success]).mean():.2f}, "
                  f"successful steps {torch.stack([s.sum() for s in success]).mean():.1f}, "
                  f"{critic_loss_text(stats)}")
    collector.shutdown()


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    for name, default in vars(Config()).items():
        parser.add_argument(f"--{name.replace('_', '-')}", type=type(default), default=default)
    main(Config(**vars(parser.parse_args())))
