"""Training agents from demos: the config, the loop, evaluation, the reduced protocol, the
launchers and the statistics.

It is a user of the reward modules and transforms like any researcher's own loop: the
reward of a run is a :class:`~orca_torch.SequenceReward` relabelling complete episodes in
the replay buffer through :class:`~orca_torch.transforms.TrajectoryRewardTransform`.
Importing is light; :func:`train` pulls in TorchRL's collectors when called.
"""

from orca_torch.rewards import RewardSanityError, RewardSchedule, parse_reward_schedule
from orca_torch.training.config import GAIfOConfig, TrainConfig
from orca_torch.training.evaluate import evaluate, summarise
from orca_torch.training.launch import JobResult, launch
from orca_torch.training.loop import (
    build_demos,
    build_gaifo,
    build_replay_buffer,
    build_reward,
    reward_features,
    setup,
    train,
)
from orca_torch.training.stats import (
    Interval,
    Profile,
    aggregate_intervals,
    interval_table,
    iqm,
    performance_profile,
    plot_interval_estimates,
    plot_performance_profile,
    task_intervals,
)

__all__ = [
    "GAIfOConfig",
    "Interval",
    "Profile",
    "interval_table",
    "plot_interval_estimates",
    "JobResult",
    "RewardSanityError",
    "RewardSchedule",
    "TrainConfig",
    "aggregate_intervals",
    "build_demos",
    "build_gaifo",
    "build_replay_buffer",
    "build_reward",
    "evaluate",
    "iqm",
    "launch",
    "parse_reward_schedule",
    "performance_profile",
    "plot_performance_profile",
    "reward_features",
    "setup",
    "summarise",
    "task_intervals",
    "train",
]
