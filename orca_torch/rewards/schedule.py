"""RewardSchedule: several reward modules one after the other, by env step.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence

import torch
from tensordict import TensorDictBase
from torch import nn

from orca_torch.rewards.sequence import SequenceReward
from orca_torch.rewards.spec import parse_reward_schedule

_SHARED_KEYS = ("in_key", "initial_key", "out_key", "env_reward_key", "mask_key", "traj_key",
                "done_key")


class RewardSchedule(nn.Module):
    """Several reward modules used one after the other, by env step.

    The paper pretrains with TemporalOT and then switches to ORCA
    (``"temporal_ot:500000,orca"``). Each stage is a :class:`SequenceReward` with its own
    scale; :meth:`set_step` picks the stage, and the schedule is used wherever a
    :class:`SequenceReward` is (e.g. :class:`~orca_torch.transforms.TrajectoryRewardTransform`).
    Its ``state_dict`` holds every stage's state (demos, features, fixed scales), the step and
    the active stage.

    Args:
        stages: ``[(module, steps), ..., (module, None)]``: each module but the last is
            used for ``steps`` env steps; the last for the rest. The stages must share their
            TensorDict keys.

    Example:
        >>> from orca_torch import ORCAReward
        >>> demo = torch.rand(6, 2)
        >>> s = RewardSchedule([(SequenceReward("temporal_ot", demo), 100),
        ...                     (ORCAReward(demo), None)])
        >>> s.set_step(99); s.active.method
        'temporal_ot'
        >>> s.set_step(100); s.active.method
        'orca'
    """

    def __init__(self, stages: Sequence[tuple[SequenceReward, int | None]]) -> None:
        super().__init__()
        if not isinstance(stages, Sequence) or len(stages) == 0:
            raise ValueError("RewardSchedule needs a non-empty list of (module, steps) pairs.")
        modules, bounds, acc = [], [], 0
        for i, stage in enumerate(stages):
            if not (isinstance(stage, tuple) and len(stage) == 2):
                raise TypeError(f"stage {i} must be a (module, steps) pair, got {stage!r}.")
            module, steps = stage
            if not isinstance(module, SequenceReward):
                raise TypeError(
                    f"stage {i} must hold a SequenceReward, got {type(module).__name__}."
                )
            last = i == len(stages) - 1
            if last and steps is not None:
                raise ValueError("the last stage runs for the rest of the run: give it None.")
            if not last and not (isinstance(steps, int) and steps > 0):
                raise ValueError(f"stage {i} needs a step count > 0, got {steps!r}.")
            for key in _SHARED_KEYS:
                if getattr(module, key) != getattr(stages[0][0], key):
                    raise ValueError(
                        f"every stage must use the same {key}: stage 0 has "
                        f"{getattr(stages[0][0], key)!r}, stage {i} {getattr(module, key)!r}."
                    )
            acc = math.inf if steps is None else acc + steps
            modules.append(module)
            bounds.append(acc)
        self.stages = nn.ModuleList(modules)
        self.bounds = bounds
        self.register_buffer("step", torch.zeros((), dtype=torch.long))
        self.register_buffer("active_index", torch.zeros((), dtype=torch.long))

    @classmethod
    def from_spec(cls, spec: str, make: Callable[[str], SequenceReward]) -> RewardSchedule:
        """A schedule from ``"name[:steps],...,name"`` and ``make(name) -> module``."""
        return cls([(make(name), steps) for name, steps in parse_reward_schedule(spec)])

    def index_at(self, step: int) -> int:
        """The stage in use at env step ``step``."""
        for i, bound in enumerate(self.bounds):
            if step < bound:
                return i
        return len(self.bounds) - 1

    def set_step(self, step: int) -> None:
        """Env steps so far: selects the active stage."""
        self.step.fill_(int(step))
        self.active_index.fill_(self.index_at(int(step)))

    def load_state_dict(self, state_dict, strict: bool = True, assign: bool = False):
        """:meth:`torch.nn.Module.load_state_dict`, after checking that the state's active
        stage is the one its step gives with this schedule's bounds.

        A state whose ``active_index`` contradicts ``index_at(step)`` (saved by a schedule
        with other step counts, or damaged) is refused with a ``RuntimeError`` (the error
        type of a state_dict that does not fit) before anything is loaded: it would reward
        with one stage while the step says another.
        """
        step, index = state_dict.get("step"), state_dict.get("active_index")
        if step is not None and index is not None:
            step_i, index_i = int(step), int(index)
            spans = ", ".join(
                f"stage {i} ({m.method}) until {'the end' if b == math.inf else int(b)}"
                for i, (m, b) in enumerate(zip(self.stages, self.bounds, strict=True))
            )
            if step_i < 0:
                raise RuntimeError(
                    f"RewardSchedule.load_state_dict: the state's step is {step_i}; env steps "
                    f"count from 0. The state is damaged: use the one the run saved."
                )
            if index_i != self.index_at(step_i):
                raise RuntimeError(
                    f"RewardSchedule.load_state_dict: the state is at step {step_i} with "
                    f"active stage {index_i}, but this schedule ({spans}) uses stage "
                    f"{self.index_at(step_i)} at step {step_i}. The state was saved by a "
                    f"schedule with other step counts (or is damaged): build the schedule "
                    f"with the stages and steps of the run that saved it."
                )
        return super().load_state_dict(state_dict, strict=strict, assign=assign)

    @property
    def active(self) -> SequenceReward:
        """The stage in use."""
        return self.stages[int(self.active_index)]

    # what the schedule shares with a SequenceReward, so that it stands wherever one does:
    # the TensorDict keys (the same in every stage) and the active stage's settings
    in_key = property(lambda self: self.stages[0].in_key)
    initial_key = property(lambda self: self.stages[0].initial_key)
    out_key = property(lambda self: self.stages[0].out_key)
    env_reward_key = property(lambda self: self.stages[0].env_reward_key)
    mask_key = property(lambda self: self.stages[0].mask_key)
    traj_key = property(lambda self: self.stages[0].traj_key)
    done_key = property(lambda self: self.stages[0].done_key)

    @property
    def method(self) -> str:
        """The active stage's method."""
        return self.active.method

    @property
    def scale(self) -> str | float | None:
        """The active stage's scale."""
        return self.active.scale

    @property
    def scale_factor(self) -> float | None:
        """The active stage's scale factor (None until its first episode fixes it)."""
        return self.active.scale_factor

    @property
    def uses_trajectory_features(self) -> bool:
        return self.active.uses_trajectory_features

    @property
    def feature_dim(self) -> int:
        return self.active.feature_dim

    @property
    def num_demos(self) -> int:
        return self.active.num_demos

    def forward(self, x, **kwargs):
        """The active stage's :meth:`SequenceReward.forward`."""
        return self.active(x, **kwargs)

    def reward_tensordict(self, td: TensorDictBase, **kwargs):
        """The active stage's :meth:`SequenceReward.reward_tensordict`."""
        return self.active.reward_tensordict(td, **kwargs)

    def extra_repr(self) -> str:
        spans = ", ".join(
            f"{m.method} until {'end' if b == math.inf else int(b)}"
            for m, b in zip(self.stages, self.bounds, strict=True)
        )
        return f"{spans}; active {self.active.method!r} at step {int(self.step)}"


