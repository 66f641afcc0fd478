"""The paper's Metaworld tasks (metaworld 3.x, ``-v3`` names) as TorchRL environments.

Observation layout of a Metaworld v3 state (39 floats, checked against
``SawyerXYZEnv._get_obs`` in metaworld 3.1)::

    0:3    hand (end effector) xyz
    3      gripper opening, 0 (closed) .. 1 (open)
    4:7    object 1 position        7:11   object 1 quaternion
    11:14  object 2 position        14:18  object 2 quaternion (zeros if absent)
    18:36  the same 18 values one *env* step earlier (with action repeat 2, half-way
           through the previous agent step, not at the previous frame)
    36:39  goal position (MT1 fills it in, although it declares these dims as [0, 0])

:func:`make_env` appends the elapsed-time fraction ``t / horizon`` as entry 39.
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch
from tensordict import TensorDictBase
from torch import nn

# layout of the Metaworld v3 state, see the module docstring
HAND = slice(0, 3)
GRIPPER = 3
OBJ1_POS = slice(4, 7)
OBJ1_QUAT = slice(7, 11)
OBJ2_POS = slice(11, 14)
PREV = slice(18, 36)
GOAL = slice(36, 39)
STATE_DIM = 39


@dataclass(frozen=True)
class MetaworldTask:
    """One Metaworld task of the paper.

    Attributes:
        name: metaworld 3.x name (``"door-open-v3"``).
        difficulty: ``"easy"``, ``"medium"`` or ``"hard"`` (the paper's grouping).
        horizon: episode length in agent steps, i.e. after the action repeat of 2.
        camera: the Metaworld camera the demo and learner frames are rendered from.
        zero_action_after_success: the expert's demo holds still (zero action) once the
            task has succeeded, as the reference does for lever-pull, whose scripted policy
            otherwise keeps pushing the lever and can undo the success.
    """

    name: str
    difficulty: str
    horizon: int
    camera: str
    zero_action_after_success: bool = False


# Horizons sit in the paper's 125-175 range and leave the scripted expert (which succeeds
# in 20-50 agent steps at action repeat 2) at least ~3x its time.
METAWORLD_TASKS: dict[str, MetaworldTask] = {
    task.name: task
    for task in (
        MetaworldTask("button-press-v3", "easy", 125, "corner"),
        MetaworldTask("door-close-v3", "easy", 125, "corner"),
        MetaworldTask("door-open-v3", "medium", 125, "corner"),
        MetaworldTask("window-open-v3", "medium", 125, "corner"),
        MetaworldTask("lever-pull-v3", "medium", 175, "corner", zero_action_after_success=True),
        MetaworldTask("hand-insert-v3", "medium", 125, "corner3"),
        MetaworldTask("door-unlock-v3", "medium", 125, "corner"),
        MetaworldTask("push-v3", "hard", 175, "corner3"),
        MetaworldTask("basketball-v3", "hard", 175, "corner3"),
        MetaworldTask("stick-push-v3", "hard", 175, "corner3"),
    )
}

DEFAULT_ACTION_REPEAT = 2


def get_task(task: str | MetaworldTask) -> MetaworldTask:
    """Looks a task up by name, with a clear error for unknown names."""
    if isinstance(task, MetaworldTask):
        return task
    if not isinstance(task, str):
        raise TypeError(f"task must be a task name (str), got {type(task).__name__}")
    if task not in METAWORLD_TASKS:
        hint = ""
        if task.endswith("-v2") and task[:-3] + "-v3" in METAWORLD_TASKS:
            hint = f" (metaworld 3.x renamed it {task[:-3] + '-v3'!r})"
        raise ValueError(
            f"unknown Metaworld task {task!r}{hint}; expected one of {sorted(METAWORLD_TASKS)}"
        )
    return METAWORLD_TASKS[task]


def make_gym_env(
    task: str | MetaworldTask,
    *,
    pixels: bool = False,
    size: int = 224,
    action_repeat: int = DEFAULT_ACTION_REPEAT,
    seed: int | None = None,
    time_feature: bool = True,
    camera: str | None = None,
    reward_size: int | None = None,
    shadows: bool = True,
    lite_render: bool = False,
):
    """The gymnasium-level env behind :func:`make_env` (used directly to collect demos).

    Returns:
        A :class:`orca_torch.tasks._gym.TaskAdapter` over ``gym.make("Meta-World/MT1")``.
    """
    import gymnasium as gym
    import metaworld  # noqa: F401  (registers the Meta-World/* ids)

    from orca_torch.tasks._gym import TaskAdapter, check_env_options, gym_seed, render_size

    spec = get_task(task)
    check_env_options(size, action_repeat, reward_size)
    camera = camera or spec.camera
    kwargs = {}
    rendered = render_size(pixels, size, reward_size)
    if rendered:
        from orca_torch.tasks._render import ensure_rendering

        ensure_rendering()
        kwargs = dict(render_mode="rgb_array", camera_name=camera, width=rendered,
                      height=rendered)
    max_env_steps = spec.horizon * action_repeat
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # MT1's goal dims have low == high: replaced below
        env = gym.make(
            "Meta-World/MT1",
            env_name=spec.name,
            seed=gym_seed(seed),
            max_episode_steps=max_env_steps,
            disable_env_checker=True,
            **kwargs,
        )
    # the raw env raises once it passes its own limit (500 by default)
    env.unwrapped.max_path_length = max_env_steps
    low = np.asarray(env.observation_space.low, dtype=np.float64).copy()
    high = np.asarray(env.observation_space.high, dtype=np.float64).copy()
    low[GOAL], high[GOAL] = -np.inf, np.inf  # MT1 declares [0, 0] but returns the goal
    state_space = gym.spaces.Box(low, high, dtype=np.float64)
    return TaskAdapter(
        env,
        horizon=spec.horizon,
        action_repeat=action_repeat,
        time_feature=time_feature,
        pixels=pixels,
        size=size,
        reward_size=reward_size,
        shadows=shadows,
        lite_render=lite_render,
        camera=camera,
        state_space=state_space,
    )


def make_env(
    task: str | MetaworldTask,
    *,
    pixels: bool = False,
    size: int = 224,
    action_repeat: int = DEFAULT_ACTION_REPEAT,
    seed: int | None = None,
    time_feature: bool = True,
    camera: str | None = None,
    device: str | torch.device | None = None,
    reward_size: int | None = None,
    shadows: bool = True,
    lite_render: bool = False,
):
    """A TorchRL env for one of the paper's Metaworld tasks.

    Each reset draws one of MT1's 50 object/goal configurations for the task (Metaworld's
    default randomisation), from a generator seeded by ``seed``. Episodes are truncated at
    the task's horizon (in agent steps). Entries: ``"observation"`` (float32, 39 state dims
    plus ``t / horizon`` when ``time_feature``), ``"pixels"`` (``(size, size, 3)`` uint8,
    when ``pixels``), ``"reward_pixels"`` (``(reward_size, reward_size, 3)`` uint8, the same
    camera and render, when ``reward_size``), ``"success"`` (``(1,)`` bool), ``"reward"``
    (Metaworld's dense reward, summed over the repeated steps), ``"done"`` /
    ``"terminated"`` / ``"truncated"``.

    Args:
        task: a name from :data:`METAWORLD_TASKS`.
        pixels: also render frames offscreen from the task's camera.
        size: frame height and width in pixels.
        action_repeat: env steps per agent step (the paper: 2).
        seed: seeds the choice of configurations (None: random).
        time_feature: append the elapsed-time fraction to the state.
        camera: override the task's camera.
        device: the TorchRL env's device.
        reward_size: also render the frames of a frame reward at this size (one render a
            step serves both).
        shadows: False renders without shadows and reflections (faster; see
            :class:`~orca_torch.tasks._gym.TaskAdapter`).
        lite_render: simplified meshes and no antialiasing (faster again; see
            :class:`~orca_torch.tasks._gym.TaskAdapter`).

    Returns:
        A ``torchrl.envs.GymWrapper``.

    Example:
        >>> env = make_env("door-open-v3", seed=0)  # doctest: +SKIP
        >>> env.rollout(3)["next", "success"].shape  # doctest: +SKIP
        torch.Size([3, 1])
    """
    from orca_torch.tasks._gym import wrap_torchrl

    adapter = make_gym_env(
        task,
        pixels=pixels,
        size=size,
        action_repeat=action_repeat,
        seed=seed,
        time_feature=time_feature,
        camera=camera,
        reward_size=reward_size,
        shadows=shadows,
        lite_render=lite_render,
    )
    return wrap_torchrl(adapter, device=device)


def expert_policy(task: str | MetaworldTask):
    """Metaworld's scripted expert for ``task``: an object with ``get_action(obs)``."""
    from metaworld.policies import ENV_POLICY_MAP

    spec = get_task(task)
    return ENV_POLICY_MAP[spec.name]()


# ------------------------------------------------------------------------------------------
# State features for state-based rewards


def metaworld_feature_scale(
    demo_states: torch.Tensor | Sequence[torch.Tensor],
) -> torch.Tensor:
    """The one number :func:`metaworld_reward_features` divides by: the demos' spread.

    It is the root mean square, over the 6 raw feature dims, of each dim's standard
    deviation over the demos' frames. One number for all dims keeps dims the demo barely
    moves from being blown up (a per-dim standardisation would divide such a dim by its
    near-zero spread).

    Args:
        demo_states: ``(..., N, S)`` Metaworld states (``S >= 39``; leading dims are demos of
            one length), or a list of ``(N_i, S)`` demos of different lengths. Each demo's
            object displacement is measured from its own first frame; the frames of all
            demos are then pooled.

    Returns:
        A 0-dim tensor, at least ``1e-6``.
    """
    if isinstance(demo_states, torch.Tensor):
        raw = _raw_features(demo_states).reshape(-1, 6)  # (frames, 6)
    else:
        if len(demo_states) == 0:
            raise ValueError("metaworld_feature_scale needs at least one demo, got none.")
        raw = torch.cat([_raw_features(d).reshape(-1, 6) for d in demo_states])
    spread = raw.std(dim=0, unbiased=False).pow(2).mean().sqrt()
    return spread.clamp_min(1e-6)


def _raw_features(states: torch.Tensor) -> torch.Tensor:
    if not isinstance(states, torch.Tensor):
        raise TypeError(f"states must be a torch.Tensor, got {type(states).__name__}")
    if states.ndim < 2 or states.shape[-1] < STATE_DIM:
        raise ValueError(
            f"states must have shape (..., T, S) with S >= {STATE_DIM} (a Metaworld v3 "
            f"state, optionally followed by the time feature), got {tuple(states.shape)}"
        )
    hand = states[..., HAND]
    obj = states[..., OBJ1_POS]
    obj0 = obj[..., :1, :]  # the object where the episode started
    return torch.cat([hand - obj, obj - obj0], dim=-1)  # (..., T, 6)


def metaworld_reward_features(
    states: torch.Tensor,
    demo_states: torch.Tensor | None = None,
    *,
    scale: float | torch.Tensor | None = None,
) -> torch.Tensor:
    """Scene-invariant features of Metaworld trajectories, for Euclidean-distance rewards.

    Per frame: the hand minus the (first) object's position, and the object's displacement
    since the first frame of the trajectory, all divided by one number (the demo's spread,
    :func:`metaworld_feature_scale`). Neither moves with the per-reset randomisation of the
    object's position, so a learner in one scene can be compared with a demo recorded in
    another. Frame 0 of ``states`` must be the frame right after reset.

    Args:
        states: ``(..., T, S)`` states of whole trajectories from reset (``S >= 39``).
        demo_states: ``(..., N, S)`` demo states giving the scale (default: ``states``).
        scale: the scale itself, overriding ``demo_states``.

    Returns:
        ``(..., T, 6)`` float features.

    Example:
        >>> s = torch.zeros(5, 39); s[:, 0] = torch.arange(5.0)
        >>> metaworld_reward_features(s).shape
        torch.Size([5, 6])
    """
    raw = _raw_features(states)
    if scale is None:
        scale = metaworld_feature_scale(states if demo_states is None else demo_states)
    scale = torch.as_tensor(scale, dtype=raw.dtype, device=raw.device)
    return raw / scale


class MetaworldFeatures(nn.Module):
    """Metaworld's scene-invariant reward features as a trajectory-feature module.

    Plugs into :class:`~orca_torch.SequenceReward` as ``trajectory_features``: it maps whole
    trajectories of states, reset frame first, ``(..., T+1, S)`` to
    :func:`metaworld_reward_features` ``(..., T+1, 6)`` (the hand minus the object, and the
    object's displacement since the reset frame, over the demos' spread). The spread is
    computed once from the demos and kept as a buffer, so it travels in the reward module's
    ``state_dict``.

    Args:
        demos: the demos' states: one ``(N, S)`` tensor, a list of them (lengths may differ),
            or demo TensorDicts (read at ``"state"``). ``S`` is 39 (a Metaworld v3 state) or
            40 (with the time feature); other widths are refused rather than cut.

    Example:
        >>> s = torch.zeros(5, 39); s[:, 0] = torch.arange(5.0)
        >>> MetaworldFeatures(s)(s[None]).shape
        torch.Size([1, 5, 6])
    """

    def __init__(self, demos: torch.Tensor | Sequence[torch.Tensor] | TensorDictBase) -> None:
        super().__init__()
        states = [demos] if isinstance(demos, (torch.Tensor, TensorDictBase)) else list(demos)
        if not states:
            raise ValueError("MetaworldFeatures needs at least one demo, got none.")
        states = [d.get("state") if isinstance(d, TensorDictBase) else d for d in states]
        for i, d in enumerate(states):
            check_metaworld_states(d, f"demo {i}")
        self.register_buffer("scale", metaworld_feature_scale([d.float() for d in states]))

    def forward(self, states: torch.Tensor, lengths: torch.Tensor | None = None) -> torch.Tensor:
        """``(..., T+1, S)`` states from reset -> ``(..., T+1, 6)`` features; ``lengths``
        (valid frames per trajectory) is accepted and not needed: each frame's features
        depend on the frame and the reset frame only."""
        check_metaworld_states(states, "states")
        return metaworld_reward_features(states, scale=self.scale)

    def extra_repr(self) -> str:
        return f"scale={float(self.scale):.4g}"


def check_metaworld_states(states: torch.Tensor, what: str = "states") -> None:
    """Raises unless ``states`` is ``(..., T, 39)`` or ``(..., T, 40)`` (with the time
    feature): wider states (another suite's, or a stack) are refused, never cut."""
    if not isinstance(states, torch.Tensor):
        raise TypeError(f"{what} must be a torch.Tensor, got {type(states).__name__}")
    if states.ndim < 2 or states.shape[-1] not in (STATE_DIM, STATE_DIM + 1):
        raise ValueError(
            f"{what} must have shape (..., T, {STATE_DIM}) (a Metaworld v3 state) or "
            f"(..., T, {STATE_DIM + 1}) (with the time feature), got {tuple(states.shape)}: "
            f"are these states from a Metaworld task?"
        )


def success_hold_steps(horizon: int) -> int:
    """Consecutive successful steps that count as "succeeded for 10% of the horizon"."""
    return max(1, math.ceil(0.1 * horizon))


# ------------------------------------------------------------------------------------------
# Expert demonstrations


def collect_metaworld_demo(
    task: str | MetaworldTask,
    *,
    seed: int,
    pixels: bool = True,
    size: int = 224,
    action_repeat: int = DEFAULT_ACTION_REPEAT,
    camera: str | None = None,
    full_episode: bool = False,
    max_attempts: int = 5,
    progress: bool = False,
    shadows: bool = True,
    lite_render: bool = False,
):
    """Runs Metaworld's scripted expert until it succeeds; returns the Demo.

    The expert acts at the learner's rate (each action repeated ``action_repeat`` times) so
    demo frames and learner frames are one agent step apart. An episode counts once the
    task has stayed successful for 10% of the horizon; by default collection stops there,
    which is where the paper's protocol trims demos anyway (``full_episode=True`` runs to
    the horizon). A failed episode is retried from the next reset (a new configuration
    drawn from the same seeded generator), up to ``max_attempts`` episodes. For tasks with
    ``zero_action_after_success`` the expert holds still after its first success.

    Args:
        task: a name from :data:`METAWORLD_TASKS`.
        seed: seeds the env's configurations, hence the demo.
        pixels: render frames.
        size: frame height and width.
        action_repeat: env steps per demo frame.
        camera: override the task's camera.
        full_episode: run to the horizon instead of stopping after the success hold.
        max_attempts: episodes to try before giving up.
        progress: show a tqdm progress bar.
        shadows: False renders without shadows and reflections (as the learner's env must).
        lite_render: render as ``lite_render`` envs do (as the learner's env must).

    Returns:
        A Demo TensorDict (see :mod:`orca_torch.tasks.demo`).

    Raises:
        RuntimeError: no attempt succeeded.
    """
    from tqdm.auto import tqdm

    from orca_torch.tasks.demo import make_demo

    spec = get_task(task)
    if not isinstance(seed, int):
        raise TypeError(f"seed must be an int, got {type(seed).__name__}")
    if not isinstance(max_attempts, int) or max_attempts < 1:
        raise ValueError(f"max_attempts must be an int >= 1, got {max_attempts!r}")
    env = make_gym_env(
        spec, pixels=pixels, size=size, action_repeat=action_repeat, seed=seed,
        time_feature=False, camera=camera, shadows=shadows, lite_render=lite_render,
    )
    policy = expert_policy(spec)
    hold = success_hold_steps(spec.horizon)
    fps = 1.0 / (float(env.unwrapped.dt) * action_repeat)
    try:
        for attempt in range(1, max_attempts + 1):
            obs, _ = env.reset()
            states, frames, successes, actions = [obs["observation"]], [], [False], []
            if pixels:
                frames.append(obs["pixels"])
            run, succeeded_once = 0, False
            bar = tqdm(total=spec.horizon, desc=f"{spec.name} seed {seed} try {attempt}",
                       disable=not progress, leave=False)
            for _ in range(spec.horizon):
                if spec.zero_action_after_success and succeeded_once:
                    action = np.zeros(env.action_space.shape, dtype=np.float32)
                else:
                    with warnings.catch_warnings():
                        warnings.simplefilter("ignore")  # "constants may be too high"
                        action = policy.get_action(obs["observation"].astype(np.float64))
                    action = np.clip(action, -1.0, 1.0).astype(np.float32)
                actions.append(action)
                obs, _, terminated, truncated, info = env.step(action)
                bar.update(1)
                states.append(obs["observation"])
                successes.append(bool(info["success"]))
                if pixels:
                    frames.append(obs["pixels"])
                succeeded_once |= successes[-1]
                run = run + 1 if successes[-1] else 0
                if run >= hold and not full_episode:  # the bar ends here, and says why
                    bar.total = bar.n
                    bar.set_postfix_str(f"stopped at success (held {hold} steps)")
                    break
                if terminated or truncated:
                    break
            bar.close()
            if run >= hold or (full_episode and succeeded_once and successes[-1]):
                break
        else:
            raise RuntimeError(
                f"the scripted expert for {spec.name!r} (seed {seed}) did not stay successful "
                f"for {hold} steps in {max_attempts} attempts; try another seed or raise "
                "max_attempts"
            )
    finally:
        env.close()
    actions.append(np.zeros(env.action_space.shape, dtype=np.float32))
    return make_demo(
        torch.from_numpy(np.stack(states)),
        success=torch.tensor(successes),
        action=torch.from_numpy(np.stack(actions)),
        pixels=torch.from_numpy(np.stack(frames)) if pixels else None,
        meta=dict(
            task=spec.name, suite="metaworld", kind="expert", seed=seed, attempt=attempt,
            horizon=spec.horizon, action_repeat=action_repeat, fps=fps,
            camera=(camera or spec.camera) if pixels else None,
            size=size if pixels else None, shadows=shadows if pixels else None,
            lite_render=lite_render if pixels and lite_render else None,
        ),
    )


def expert_cumulative_success(task: str, *, seed: int, episodes: int) -> float:
    """Mean cumulative success of Metaworld's scripted expert over full-horizon episodes
    drawn from the same configurations an eval env with ``seed`` draws: the denominator of
    the normalised return (the learner's cumulative success over the expert's on the same
    scenes)."""
    spec = get_task(task)
    env = make_gym_env(spec, seed=seed, time_feature=False)
    policy = expert_policy(spec)
    totals = []
    try:
        for _ in range(episodes):
            obs, _ = env.reset()
            total, succeeded = 0, False
            for _ in range(spec.horizon):
                if spec.zero_action_after_success and succeeded:
                    action = np.zeros(env.action_space.shape, dtype=np.float32)
                else:
                    with warnings.catch_warnings():
                        warnings.simplefilter("ignore")
                        action = policy.get_action(obs["observation"].astype(np.float64))
                    action = np.clip(action, -1.0, 1.0).astype(np.float32)
                obs, _, terminated, truncated, info = env.step(action)
                succeeded |= bool(info["success"])
                total += int(bool(info["success"]))
                if terminated or truncated:
                    break
            totals.append(total)
    finally:
        env.close()
    return float(np.mean(totals))
