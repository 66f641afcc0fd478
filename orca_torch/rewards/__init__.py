"""Reward modules: demos as buffers, an encoder, and a method of the functional core.

``SequenceReward(method, demos)`` rewards whole learner trajectories for following the demos
(any method of :func:`orca_torch.functional.reward_fn_names`); ``ORCAReward(demos)`` and one
shortcut per baseline fix the method. The module holds the demo embeddings (padded, with
their lengths) as buffers, so ``.to(device)``, ``state_dict()`` and ``torch.save`` work, and
it calls the pure functions of :mod:`orca_torch.functional` for the maths.

Input is a tensor ``(B, T, ...)`` of frames or features, or a TensorDict with batch dims
``[B, T]`` (padded, with a mask such as ``("collector", "mask")``) or flat ``[M]``
(trajectories delimited by ``("collector", "traj_ids")`` or ``("next", "done")``); the
rewards come back as ``(B, T)`` or are written into the TensorDict. Features that need a
whole trajectory from its reset frame (Metaworld's object displacement since reset) come
from ``trajectory_features``; :class:`RewardSchedule` switches modules by env step. Each
``scale=`` is one :class:`RewardScale` object (``rewards/scales.py``, :func:`make_scale`).

Example:
    >>> import torch
    >>> from orca_torch import ORCAReward
    >>> demo = torch.linspace(0, 1, 5)[:, None].repeat(1, 2)  # (N=5, F=2) states
    >>> reward = ORCAReward(demo, metric="euclidean")  # scale="progress", the default
    >>> rollouts = torch.stack([demo, demo.flip(0)])  # in order, and reversed
    >>> r = reward(rollouts)  # (B=2, T=5)
    >>> bool(r[0].sum() > r[1].sum())
    True
"""

from __future__ import annotations

from orca_torch._lazy import lazy_attributes

# name -> the module of this package that defines it; imported on first use, so that the
# reward spec (``orca_torch.rewards.spec``) is importable without torch
_LAZY = {
    **dict.fromkeys(("demo_tensors", "segment_trajectories"), "inputs"),
    "RewardSchedule": "schedule",
    **dict.fromkeys(("RewardSanityError", "RewardScale", "make_scale"), "scales"),
    **dict.fromkeys(("DTWReward", "EvenReward", "FinalFrameReward", "ORCAReward", "OTReward",
                     "SequenceReward", "TemporalOTReward", "ThresholdReward"), "sequence"),
    **dict.fromkeys(("DEFAULT_TARGET_RETURN", "DEMO_UNIT_SCALES", "FIRST_EPISODE_SCALES",
                     "RewardSpec", "parse_reward_schedule"), "spec"),
}


__getattr__, __dir__ = lazy_attributes(
    "orca_torch.rewards", {name: f"orca_torch.rewards.{mod}" for name, mod in _LAZY.items()})

__all__ = [
    "DEFAULT_TARGET_RETURN",
    "DEMO_UNIT_SCALES",
    "FIRST_EPISODE_SCALES",
    "RewardSanityError",
    "RewardSchedule",
    "RewardScale",
    "RewardSpec",
    "SequenceReward",
    "demo_tensors",
    "make_scale",
    "parse_reward_schedule",
    "segment_trajectories",
    "ORCAReward",
    "OTReward",
    "TemporalOTReward",
    "DTWReward",
    "ThresholdReward",
    "FinalFrameReward",
    "EvenReward",
]

