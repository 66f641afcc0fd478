"""Training agents from demos: the config, the loop, evaluation, the reduced protocol, the
launchers and the statistics.

It is a user of the reward modules and transforms like any researcher's own loop: the
reward of a run is a :class:`~orca_torch.SequenceReward` relabelling complete episodes in
the replay buffer through :class:`~orca_torch.transforms.TrajectoryRewardTransform`.
Importing is light: each name below is imported on first use (``orca-torch train --help``
imports no torch).
"""

from orca_torch._lazy import lazy_attributes

_LAZY = {
    "RewardSanityError": "orca_torch.rewards",
    "RewardSchedule": "orca_torch.rewards",
    "parse_reward_schedule": "orca_torch.rewards",
    "GAIfOConfig": "orca_torch.training.config",
    "TrainConfig": "orca_torch.training.config",
    "evaluate": "orca_torch.training.evaluate",
    "summarise": "orca_torch.training.evaluate",
    "JobResult": "orca_torch.training.launch",
    "launch": "orca_torch.training.launch",
    "build_demos": "orca_torch.training.build",
    "build_gaifo": "orca_torch.training.build",
    "build_replay_buffer": "orca_torch.training.build",
    "build_reward": "orca_torch.training.build",
    "reward_features": "orca_torch.training.build",
    "setup": "orca_torch.training.loop",
    "train": "orca_torch.training.loop",
    "Interval": "orca_torch.training.stats",
    "Profile": "orca_torch.training.stats",
    "aggregate_intervals": "orca_torch.training.stats",
    "interval_table": "orca_torch.training.stats",
    "iqm": "orca_torch.training.stats",
    "performance_profile": "orca_torch.training.stats",
    "plot_interval_estimates": "orca_torch.training.stats",
    "plot_performance_profile": "orca_torch.training.stats",
    "task_intervals": "orca_torch.training.stats",
}


__getattr__, __dir__ = lazy_attributes("orca_torch.training", _LAZY)

__all__ = sorted(_LAZY)
