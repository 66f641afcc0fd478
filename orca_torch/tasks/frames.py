"""Frames of a task from a non-expert policy: what a frame encoder is trained on beside the
demo video (:mod:`orca_torch.frame_cnn`, ``orca-torch encoder train``).

:func:`explore_frames` renders episodes of random behaviour from the task's camera, as the
learner's frames are rendered: ``"uniform"`` (a uniformly random action each step, which
keeps the arm near its start), ``"sticky"`` (a random action held for a geometric number of
steps, mean ``hold``, which carries the arm across the workspace) or ``"mixed"`` (sticky
and uniform episodes in turn). No expert acts: the only expert frames an encoder sees are
the demo's.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch

__all__ = ["POLICIES", "explore_frames"]

POLICIES = ("uniform", "sticky", "mixed")


def explore_frames(
    task: str,
    *,
    seeds: Sequence[int],
    size: int = 64,
    policy: str = "mixed",
    hold: float = 10.0,
    shadows: bool = True,
    lite_render: bool = False,
    ends_on_fall: bool | None = None,
    progress: bool = False,
) -> list[torch.Tensor]:
    """One episode of ``(T, size, size, 3)`` uint8 frames per seed (the reset frame, then
    one frame per agent step until the episode ends), from ``task``'s camera.

    Args:
        task: a task name (:func:`~orca_torch.tasks.task_names`).
        seeds: one episode per seed: it seeds the scene and the policy.
        size: the frames' size.
        policy: ``"uniform"``, ``"sticky"`` or ``"mixed"`` (see the module docstring).
        hold: the sticky policy's mean hold, in steps.
        shadows, lite_render: the render settings (as the run's, see
            :func:`~orca_torch.tasks.make_env`).
        ends_on_fall: a Humanoid task's episode rule, as the run's (None: the task's).
        progress: a progress bar over the episodes.
    """
    from tqdm.auto import tqdm

    from orca_torch.tasks.registry import make_env

    if policy not in POLICIES:
        raise ValueError(f"policy must be one of {POLICIES}, got {policy!r}.")
    if not hold >= 1:
        raise ValueError(f"hold must be >= 1 step, got {hold!r}.")
    seeds = list(seeds)
    if not seeds or any(isinstance(s, bool) or not isinstance(s, int) or s < 0 for s in seeds):
        raise ValueError(f"seeds must be a non-empty list of ints >= 0, got {seeds!r}.")
    options = {} if shadows and not lite_render else {"shadows": shadows,
                                                         "lite_render": lite_render}
    if ends_on_fall is not None:
        options["ends_on_fall"] = ends_on_fall
    out = []
    for i, seed in enumerate(tqdm(seeds, desc=f"{task}: exploring", disable=not progress,
                                  leave=False)):
        kind = policy if policy != "mixed" else ("sticky", "uniform")[i % 2]
        env = make_env(task, seed=seed, reward_size=size, time_feature=False, **options)
        rng = np.random.default_rng(seed)
        low = env.action_spec.space.low.numpy()
        high = env.action_spec.space.high.numpy()
        try:
            td = env.reset()
            frames = [td.get("reward_pixels").clone()]
            action = rng.uniform(low, high).astype(np.float32)
            while True:
                if kind == "uniform" or rng.random() < 1.0 / hold:
                    action = rng.uniform(low, high).astype(np.float32)
                td.set("action", torch.from_numpy(action))
                td = env.step(td)
                nxt = td.get("next")
                frames.append(nxt.get("reward_pixels").clone())
                if bool(nxt.get("done").any()):
                    break
                td = nxt
        finally:
            env.close()
        out.append(torch.stack(frames))
    return out
