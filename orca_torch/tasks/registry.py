"""One entry point for every task: Metaworld names and Humanoid pose tasks alike.

:func:`task_spec` gives a task's :class:`TaskSpec`: everything training needs to know of a
task (its horizon, state size, reward features and their options, the check of its demo
states, the expert's success), so callers ask the spec and never branch on the family.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from types import MappingProxyType
from typing import Any

import torch

from orca_torch.tasks.humanoid import HUMANOID_TASKS
from orca_torch.tasks.metaworld import METAWORLD_TASKS

__all__ = ["TaskSpec", "collect_demo", "make_env", "task_names", "task_spec"]


def task_names() -> list[str]:
    """All task names: the paper's Metaworld tasks, then the Humanoid pose tasks."""
    return list(METAWORLD_TASKS) + list(HUMANOID_TASKS)


# options of each reward method on state features (Euclidean cost, demo spread 1): with the
# paper's tau = 1 ORCA's rewards of a random Metaworld episode are vanishingly small (near
# float32's smallest numbers), so the first-episode factor explodes; tau = 10 learns there
# (README's training runs). Humanoid's pose features use the same value, untuned on them.
_STATE_REWARD_OPTIONS = MappingProxyType({"orca": MappingProxyType({"tau": 10.0})})


@dataclass(frozen=True)
class TaskSpec:
    """A task's facts, in one place.

    Attributes:
        name: the task's name.
        family: ``"metaworld"`` or ``"humanoid"`` (for messages; callers ask the fields).
        horizon: episode length in agent steps.
        state_dim: simulator state entries of the observation (before the elapsed-time
            entry) and of the demos' states.
        ends_on_fall: whether an episode ends when the body falls (Humanoid); None where
            nothing falls (Metaworld).
        reward_options: per reward method, the options its state-feature reward uses.
    """

    name: str
    family: str
    horizon: int
    state_dim: int
    ends_on_fall: bool | None
    reward_options: Mapping[str, Mapping[str, Any]] = field(
        default_factory=lambda: _STATE_REWARD_OPTIONS)

    @property
    def fixed_length(self) -> bool:
        """Every episode lasts ``horizon`` steps (it is truncated, never terminated), so a
        checkpoint inside a segment can be resumed exactly."""
        return not self.ends_on_fall

    def options_for(self, method: str) -> dict[str, Any]:
        """The options of ``method``'s state-feature reward on this task (a copy)."""
        return dict(self.reward_options.get(method, {}))

    def reward_features(self, demos: list) -> dict[str, Any]:
        """The reward's embedding of states: ``trajectory_features`` (Metaworld:
        :class:`~orca_torch.tasks.MetaworldFeatures`) or an ``encoder`` (Humanoid joints)."""
        if self.family == "metaworld":
            from orca_torch.tasks.metaworld import MetaworldFeatures

            return {"trajectory_features": MetaworldFeatures(demos)}
        from orca_torch.tasks.humanoid import HumanoidFeatures

        return {"encoder": HumanoidFeatures(self.name)}

    def check_states(self, states: torch.Tensor, what: str) -> None:
        """Raises ``ValueError`` when demo ``states`` are not this task's: not finite (the
        first bad frame and entry named), or not of its shape (Metaworld: 39 entries per
        frame, or 40 with the time feature, never cut)."""
        if self.family == "metaworld":
            from orca_torch.tasks.metaworld import check_metaworld_states

            check_metaworld_states(states, what)
        if not isinstance(states, torch.Tensor):
            raise TypeError(f"{what} must be a torch.Tensor, got {type(states).__name__}")
        if states.is_floating_point():
            bad = ~torch.isfinite(states)
            if bool(bad.any()):
                index = tuple(torch.nonzero(bad)[0].tolist())
                value = states[index].item()
                raise ValueError(
                    f"{what} hold {value} at index {index} (frame {index[0]}, entry "
                    f"{index[-1]}) of shape {tuple(states.shape)}: a demo's states must be "
                    f"finite. Record the demo again, or drop the frames from {index[0]} on.")

    def expert_cumulative_success(self, demos: list, *, seed: int, episodes: int) -> float:
        """The scripted expert's cumulative success on the scenes an eval env with ``seed``
        draws (Metaworld), or the first demo's held for the horizon (Humanoid: the demo is
        the expert): the denominator of the normalised return."""
        if self.family == "metaworld":
            from orca_torch.tasks.metaworld import expert_cumulative_success

            return expert_cumulative_success(self.name, seed=seed, episodes=episodes)
        succ = demos[0].get("success").float()
        return float(succ.sum() + max(self.horizon - succ.numel(), 0) * succ[-1])


def task_spec(task: str, *, ends_on_fall: bool | None = None) -> TaskSpec:
    """The :class:`TaskSpec` of ``task`` (``ValueError`` naming the known tasks otherwise);
    ``ends_on_fall`` overrides a Humanoid task's episode rule (see :func:`make_env`)."""
    if _suite(task) == "metaworld":
        from orca_torch.tasks.metaworld import STATE_DIM

        _check_episode_rule(task, ends_on_fall)
        return TaskSpec(task, "metaworld", METAWORLD_TASKS[task].horizon, STATE_DIM,
                        ends_on_fall=None)
    from orca_torch.tasks.humanoid import STATE_DIM

    pose = HUMANOID_TASKS[task]
    return TaskSpec(task, "humanoid", pose.horizon, STATE_DIM,
                    ends_on_fall=pose.ends_on_fall if ends_on_fall is None else ends_on_fall)


def _check_episode_rule(task: str, ends_on_fall: bool | None) -> None:
    if ends_on_fall:
        raise ValueError(f"{task!r} is a Metaworld task: nothing in it falls, and its episodes "
                         f"always run to the horizon; a fall-ends-the-episode rule is for the "
                         f"Humanoid tasks.")


def _suite(task: str) -> str:
    if not isinstance(task, str):
        raise TypeError(f"task must be a task name (str), got {type(task).__name__}")
    if task in METAWORLD_TASKS:
        return "metaworld"
    if task in HUMANOID_TASKS:
        return "humanoid"
    hint = ""
    if task.endswith("-v2") and task[:-3] + "-v3" in METAWORLD_TASKS:
        hint = f" (metaworld 3.x renamed it {task[:-3] + '-v3'!r})"
    raise ValueError(f"unknown task {task!r}{hint}; expected one of {task_names()}")


def task_camera(task: str) -> str | None:
    """The camera a task's frames are rendered from (Metaworld's; None for the others)."""
    if task_spec(task).family != "metaworld":
        return None
    from orca_torch.tasks.metaworld import get_task

    return get_task(task).camera


def make_env(
    task: str,
    *,
    pixels: bool = False,
    size: int = 224,
    action_repeat: int = 2,
    seed: int | None = None,
    time_feature: bool = True,
    device: str | torch.device | None = None,
    reward_size: int | None = None,
    shadows: bool = True,
    lite_render: bool = False,
    ends_on_fall: bool | None = None,
):
    """A TorchRL env for any task (see :func:`orca_torch.tasks.metaworld.make_env` and
    :func:`orca_torch.tasks.humanoid.make_env`); ``reward_size`` adds ``"reward_pixels"``,
    the frames of a frame reward, from the same render as ``"pixels"``; ``shadows=False``
    renders without shadows and reflections and ``lite_render=True`` with simplified meshes
    and no antialiasing (Metaworld tasks); ``ends_on_fall`` sets whether a fall ends a
    Humanoid episode (None: the task's rule; Metaworld episodes always run to the horizon).

    Example:
        >>> env = make_env("door-open-v3", seed=0)  # doctest: +SKIP
    """
    kwargs = dict(
        pixels=pixels, size=size, action_repeat=action_repeat, seed=seed,
        time_feature=time_feature, device=device, reward_size=reward_size,
    )
    if _suite(task) == "metaworld":
        from orca_torch.tasks.metaworld import make_env as make

        _check_episode_rule(task, ends_on_fall)
        return make(task, shadows=shadows, lite_render=lite_render, **kwargs)
    if not shadows or lite_render:
        what = "shadows=False" if not shadows else "lite_render=True"
        raise ValueError(f"{what} is for the Metaworld tasks; {task!r} is a Humanoid task, "
                         f"which renders as Gymnasium's Humanoid-v5 does.")
    from orca_torch.tasks.humanoid import make_env as make

    return make(task, ends_on_fall=ends_on_fall, **kwargs)


def collect_demo(
    task: str,
    *,
    seed: int = 0,
    pixels: bool = True,
    size: int = 224,
    action_repeat: int = 2,
    progress: bool = False,
    **kwargs,
):
    """An expert Demo for any task: Metaworld's scripted policy run to success, or the
    Humanoid task's interpolated pose sequence.

    Args:
        task: a name from :func:`task_names`.
        seed: seeds the scene (Metaworld); recorded in the metadata.
        pixels: render frames.
        size: frame height and width.
        action_repeat: env steps per demo frame (the paper: 2).
        progress: show a progress bar.
        **kwargs: passed to :func:`~orca_torch.tasks.metaworld.collect_metaworld_demo`
            (``full_episode``, ``max_attempts``, ``camera``).

    Returns:
        A Demo TensorDict (see :mod:`orca_torch.tasks.demo`).
    """
    if _suite(task) == "metaworld":
        from orca_torch.tasks.metaworld import collect_metaworld_demo

        return collect_metaworld_demo(
            task, seed=seed, pixels=pixels, size=size, action_repeat=action_repeat,
            progress=progress, **kwargs,
        )
    if kwargs:
        raise ValueError(f"Humanoid demos take no options {sorted(kwargs)}")
    from orca_torch.tasks.humanoid import collect_humanoid_demo

    return collect_humanoid_demo(
        task, seed=seed, pixels=pixels, size=size, action_repeat=action_repeat,
        progress=progress,
    )
