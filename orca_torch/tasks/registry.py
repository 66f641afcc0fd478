"""One entry point for every task: Metaworld names and Humanoid pose tasks alike."""

from __future__ import annotations

import torch

from orca_torch.tasks.humanoid import HUMANOID_TASKS
from orca_torch.tasks.metaworld import TASKS


def task_names() -> list[str]:
    """All task names: the paper's Metaworld tasks, then the Humanoid pose tasks."""
    return list(TASKS) + list(HUMANOID_TASKS)


def _suite(task: str) -> str:
    if not isinstance(task, str):
        raise TypeError(f"task must be a task name (str), got {type(task).__name__}")
    if task in TASKS:
        return "metaworld"
    if task in HUMANOID_TASKS:
        return "humanoid"
    hint = ""
    if task.endswith("-v2") and task[:-3] + "-v3" in TASKS:
        hint = f" (metaworld 3.x renamed it {task[:-3] + '-v3'!r})"
    raise ValueError(f"unknown task {task!r}{hint}; expected one of {task_names()}")


def make_env(
    task: str,
    *,
    pixels: bool = False,
    size: int = 224,
    action_repeat: int = 2,
    seed: int | None = None,
    time_feature: bool = True,
    device: str | torch.device | None = None,
):
    """A TorchRL env for any task (see :func:`orca_torch.tasks.metaworld.make_env` and
    :func:`orca_torch.tasks.humanoid.make_env`).

    Example:
        >>> env = make_env("door-open-v3", seed=0)  # doctest: +SKIP
    """
    kwargs = dict(
        pixels=pixels, size=size, action_repeat=action_repeat, seed=seed,
        time_feature=time_feature, device=device,
    )
    if _suite(task) == "metaworld":
        from orca_torch.tasks.metaworld import make_env as make

        return make(task, **kwargs)
    from orca_torch.tasks.humanoid import make_env as make

    return make(task, **kwargs)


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
