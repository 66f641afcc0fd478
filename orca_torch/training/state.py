"""A run's counters and recent results (:class:`RunState`): what :func:`~orca_torch.training.
loop.train` advances step by step and a checkpoint saves, as a plain dict of plain values
(``checkpoint.pt``'s ``"state"``, :meth:`RunState.to_dict` / :meth:`RunState.from_dict`)."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any

__all__ = ["RunState"]


@dataclass
class RunState:
    """Where a run stands. The fields in checkpoint order; ``t0`` is this process's clock
    and is not saved."""

    step: int = 0  # env steps collected
    episodes: int = 0  # episodes collected (``num_envs`` a batch)
    segment: int = 0  # segments completed: the next one's envs are seeded from it
    segment_start: int = 0  # the step the current segment began at
    # episode batches of the current segment stored (a checkpoint by wall time is written
    # inside a segment: a resume replays the segment's scenes past them)
    segment_batches: int = 0
    updates_owed: float = 0.0  # the fraction of an update carried to the next batch
    updates: int = 0  # agent updates done
    next_eval: int = 0  # the step of the next evaluation
    wall: float = 0.0  # seconds of training before this process (at the last checkpoint)
    last: dict[str, Any] = field(default_factory=dict)  # the last evaluation's log row
    recent_reward: list[float] = field(default_factory=list)  # the last 10 batches' mean
    recent_success: list[float] = field(default_factory=list)  # training return, success
    q_abs_max: float = 0.0  # the largest |Q| seen
    capacity: int | None = None  # the replay buffer's size (None: a checkpoint without it)
    t0: float = 0.0  # time.time() when wall was 0 (this process's clock)

    def to_dict(self) -> dict[str, Any]:
        """The saved fields as a checkpoint holds them (everything but ``t0``)."""
        return {name: getattr(self, name) for name in _saved_fields()}

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> RunState:
        """The state a checkpoint saved (:meth:`to_dict`). A checkpoint of an earlier
        version may lack the fields added since (``segment_start``, ``segment_batches``,
        ``updates``, ``q_abs_max``, ``capacity``, ``last``): they get the defaults above.

        Raises:
            ValueError: ``data`` is not a dict, lacks a field every version saved, or holds
                a key that is not a field.
        """
        if not isinstance(data, dict):
            raise ValueError(f"a run state is a dict, not {type(data).__name__}")
        names = _saved_fields()
        unknown = sorted(str(k) for k in data if k not in names)
        if unknown:
            raise ValueError(f"a run state holds unknown keys {unknown} (known: "
                             f"{', '.join(names)})")
        missing = [k for k in _ALWAYS_SAVED if k not in data]
        if missing:
            raise ValueError(f"a run state lacks {missing}, which every checkpoint holds")
        return cls(**data)


# the fields every version's checkpoint holds; the others came later and are filled in
_ALWAYS_SAVED = ("step", "episodes", "segment", "updates_owed", "next_eval", "wall",
                 "recent_reward", "recent_success")


def _saved_fields() -> tuple[str, ...]:
    return tuple(f.name for f in dataclasses.fields(RunState) if f.name != "t0")
