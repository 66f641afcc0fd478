"""orca_torch: ORCA rewards for imitation from a single temporally misaligned demonstration.

The maths lives in :mod:`orca_torch.functional` (pure tensor functions); the reward modules
(:class:`SequenceReward`, :class:`ORCAReward`, ...) in :mod:`orca_torch.rewards`, the encoders
in :mod:`orca_torch.encoders`, the TorchRL transforms in :mod:`orca_torch.transforms` and the
learned GAIfO reward in :mod:`orca_torch.gaifo`. Everything is imported on first use:
``import orca_torch`` imports no torch, so the command line starts in a fraction of a second.
"""

from orca_torch._lazy import lazy_attributes

__version__ = "0.1.0"

_LAZY = {
    "SequenceReward": "orca_torch.rewards",
    "ORCAReward": "orca_torch.rewards",
    "OTReward": "orca_torch.rewards",
    "TemporalOTReward": "orca_torch.rewards",
    "DTWReward": "orca_torch.rewards",
    "ThresholdReward": "orca_torch.rewards",
    "FinalFrameReward": "orca_torch.rewards",
    "EvenReward": "orca_torch.rewards",
    "RewardSchedule": "orca_torch.rewards",
    "RewardSanityError": "orca_torch.rewards",
    "GAIfOReward": "orca_torch.gaifo",
    "GAIfORewardTransform": "orca_torch.gaifo",
    "ORCARewardTransform": "orca_torch.transforms",
    "TrajectoryRewardTransform": "orca_torch.transforms",
    "StateEncoder": "orca_torch.encoders",
    "ResNetEncoder": "orca_torch.encoders",
}


__getattr__, __dir__ = lazy_attributes(
    "orca_torch", _LAZY, ("functional", "rewards", "encoders", "transforms", "gaifo"))

__all__ = ["functional", "__version__", *_LAZY]
