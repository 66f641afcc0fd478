"""Training agents from demos: the loop, episode relabelling, evaluation, the reduced
protocol.

Importing is light; :func:`train` pulls in TorchRL's collectors when called.
"""

from orca_torch.training.episodes import EpisodeRelabel, episode_states, split_episodes
from orca_torch.training.evaluate import evaluate, expert_cumulative_success, iqm, summarise
from orca_torch.training.loop import TrainConfig, build_demos, make_feature_fn, train
from orca_torch.training.relabel import (
    DemoReward,
    RewardSanityError,
    RewardSchedule,
    parse_reward_schedule,
)

__all__ = [
    "DemoReward",
    "EpisodeRelabel",
    "RewardSanityError",
    "RewardSchedule",
    "TrainConfig",
    "build_demos",
    "episode_states",
    "evaluate",
    "expert_cumulative_success",
    "iqm",
    "make_feature_fn",
    "parse_reward_schedule",
    "split_episodes",
    "summarise",
    "train",
]
