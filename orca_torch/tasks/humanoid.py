"""Humanoid pose-sequence tasks (gymnasium ``Humanoid-v5``).

Each task is an ordered list of goal poses of the upper body (joint angles in radians;
a joint a pose does not name is at its neutral angle, 0). The task succeeds at a step when
every goal pose has been reached in order (each within ``tolerance`` on all the task's
tracked joints, i.e. the joints any of its poses name) and the body is still at the last one.

Demos are kinematic: the joint angles are interpolated linearly from the initial standing
pose through the goal poses, a few frames held at each, with the root fixed; frames are
rendered from a front camera when asked.

The demo "state" is ``qpos[2:]`` (22 floats: root height, root quaternion, then the 17 joint
angles in model order), which is also the first 22 entries of ``Humanoid-v5``'s default
observation, so learner rollouts and demos share it as a prefix of ``"observation"``.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import torch
from torch import nn

JOINTS = (
    "abdomen_z", "abdomen_y", "abdomen_x",
    "right_hip_x", "right_hip_z", "right_hip_y", "right_knee",
    "left_hip_x", "left_hip_z", "left_hip_y", "left_knee",
    "right_shoulder1", "right_shoulder2", "right_elbow",
    "left_shoulder1", "left_shoulder2", "left_elbow",
)  # model order; joint j's angle is qpos[7 + j], i.e. state[5 + j]
STATE_DIM = 22
_JOINT_OFFSET = 5  # state index of the first joint angle
DEFAULT_ACTION_REPEAT = 2
CAMERA_CONFIG = {  # front view of the torso and arms
    "trackbodyid": 1,
    "distance": 2.8,
    "lookat": np.array([0.0, 0.0, 1.1]),
    "elevation": -10.0,
    "azimuth": 180.0,
}


@dataclass(frozen=True)
class PoseTask:
    """A Humanoid pose-sequence task.

    Attributes:
        name: the task's name (``"humanoid-arms-up-down"``).
        poses: goal poses in order, each a mapping joint name -> angle (radians).
        horizon: episode length in agent steps (after the action repeat).
        tolerance: max absolute joint error (radians) that counts as reaching a pose.
        steps_per_pose: demo frames spent moving from one pose to the next.
        hold: demo frames held at each intermediate pose.
        ends_on_fall: whether an episode ends when the body falls (``Humanoid-v5``'s rule,
            its ``terminate_when_unhealthy``) or runs to the horizon whatever happens.
    """

    name: str
    poses: tuple[dict[str, float], ...]
    horizon: int = 150
    tolerance: float = 0.25
    steps_per_pose: int = 15
    hold: int = 3
    ends_on_fall: bool = True
    description: str = field(default="", compare=False)

    @property
    def tracked(self) -> tuple[str, ...]:
        """The joints any pose names, in model order."""
        named = {joint for pose in self.poses for joint in pose}
        return tuple(j for j in JOINTS if j in named)

    def goal_matrix(self) -> torch.Tensor:
        """``(K, J)`` goal angles of the tracked joints (0 where a pose does not name one)."""
        return torch.tensor(
            [[pose.get(j, 0.0) for j in self.tracked] for pose in self.poses],
            dtype=torch.float32,
        )

    def joint_index(self) -> torch.Tensor:
        """Indices of the tracked joints in the state."""
        return torch.tensor([_JOINT_OFFSET + JOINTS.index(j) for j in self.tracked])


_UP_R, _UP_L = -1.4, 1.4  # shoulder1 angles that raise the right / left arm overhead
HUMANOID_TASKS: dict[str, PoseTask] = {
    task.name: task
    for task in (
        PoseTask(
            "humanoid-arms-up-down",
            ({"right_shoulder1": _UP_R, "left_shoulder1": _UP_L}, {}),
            horizon=100,
            description="raise both arms overhead, then lower them",
        ),
        PoseTask(
            "humanoid-reach-left-right",
            (
                {"left_shoulder2": 1.4, "left_elbow": -1.5},
                {"right_shoulder2": -1.4, "right_elbow": -1.5},
            ),
            horizon=100,
            description="stretch the left arm out sideways, then the right arm instead",
        ),
        PoseTask(
            "humanoid-wave-right",
            (
                {"right_shoulder1": _UP_R},
                {"right_shoulder1": _UP_R, "right_elbow": 0.8},
                {"right_shoulder1": _UP_R, "right_elbow": -0.8},
                {"right_shoulder1": _UP_R, "right_elbow": 0.8},
            ),
            horizon=150,
            description="raise the right arm, then wave the forearm twice",
        ),
        PoseTask(
            "humanoid-twist",
            ({"abdomen_z": 0.7}, {"abdomen_z": -0.7}, {}),
            horizon=150,
            description="twist the torso left, then right, then back to the front",
        ),
        PoseTask(
            "humanoid-bow",
            ({"abdomen_y": -1.0}, {}),
            horizon=100,
            description="bend the torso forward, then stand up straight",
        ),
    )
}


def get_pose_task(task: str | PoseTask) -> PoseTask:
    """Looks a Humanoid task up by name, with a clear error for unknown names."""
    if isinstance(task, PoseTask):
        return task
    if not isinstance(task, str):
        raise TypeError(f"task must be a task name (str), got {type(task).__name__}")
    if task not in HUMANOID_TASKS:
        raise ValueError(
            f"unknown Humanoid task {task!r}; expected one of {sorted(HUMANOID_TASKS)}"
        )
    return HUMANOID_TASKS[task]


def pose_progress(
    states: torch.Tensor, task: str | PoseTask
) -> tuple[torch.Tensor, torch.Tensor]:
    """Which goal poses a trajectory has reached in order, and its success signal.

    ``reached[t]`` counts the goal poses reached in order by frame ``t`` (a pose counts
    at the first frame within ``tolerance`` after the previous one was reached);
    ``success[t]`` is ``reached[t] == K`` and frame ``t`` within tolerance of the last pose.

    Args:
        states: ``(T, S)`` states whose entries 5..21 are the joint angles (``S >= 22``).
        task: a Humanoid task.

    Returns:
        ``(reached, success)``: ``(T,)`` int64 and ``(T,)`` bool.
    """
    spec = get_pose_task(task)
    if states.ndim != 2 or states.shape[-1] < STATE_DIM:
        raise ValueError(
            f"states must have shape (T, S) with S >= {STATE_DIM}, got {tuple(states.shape)}"
        )
    goals = spec.goal_matrix().to(states.device, torch.float32)  # (K, J)
    joints = states[:, spec.joint_index().to(states.device)].to(torch.float32)  # (T, J)
    near = (joints[:, None, :] - goals[None]).abs().amax(-1) <= spec.tolerance  # (T, K)
    reached = torch.zeros(states.shape[0], dtype=torch.int64)
    k = 0
    for t, row in enumerate(near.tolist()):  # sequential by nature; T is small
        if k < len(goals) and row[k]:
            k += 1
        reached[t] = k
    success = (reached == len(goals)) & near[:, -1].cpu()
    return reached, success


class _PoseSuccess:
    """Streams :func:`pose_progress` one step at a time inside a gym wrapper."""

    def __init__(self, spec: PoseTask):
        self.spec = spec
        self.goals = spec.goal_matrix().numpy()
        self.index = spec.joint_index().numpy()
        self.reached = 0

    def reset(self) -> None:
        self.reached = 0

    def update(self, state: np.ndarray) -> bool:
        near = np.abs(state[self.index][None] - self.goals).max(-1) <= self.spec.tolerance
        if self.reached < len(self.goals) and near[self.reached]:
            self.reached += 1
        return bool(self.reached == len(self.goals) and near[-1])


def _make_pose_wrapper(env, spec: PoseTask):
    import gymnasium as gym

    class PoseSuccessWrapper(gym.Wrapper):
        """Adds ``info["success"]`` and ``info["poses_reached"]`` for a pose task."""

        def __init__(self, env):
            super().__init__(env)
            self.tracker = _PoseSuccess(spec)

        def _info(self, obs, info):
            info = dict(info)
            info["success"] = self.tracker.update(np.asarray(obs[:STATE_DIM]))
            info["poses_reached"] = self.tracker.reached
            return info

        def reset(self, **kwargs):
            obs, info = self.env.reset(**kwargs)
            self.tracker.reset()
            return obs, self._info(obs, info)

        def step(self, action):
            obs, reward, terminated, truncated, info = self.env.step(action)
            return obs, reward, terminated, truncated, self._info(obs, info)

    return PoseSuccessWrapper(env)


def make_gym_env(
    task: str | PoseTask,
    *,
    pixels: bool = False,
    size: int = 224,
    action_repeat: int = DEFAULT_ACTION_REPEAT,
    seed: int | None = None,
    time_feature: bool = True,
    reward_size: int | None = None,
    ends_on_fall: bool | None = None,
):
    """The gymnasium-level env behind :func:`make_env` (also renders the demos)."""
    import gymnasium as gym

    from orca_torch.tasks._gym import TaskAdapter, check_env_options, gym_seed, render_size

    spec = get_pose_task(task)
    check_env_options(size, action_repeat, reward_size)
    kwargs = {}
    rendered = render_size(pixels, size, reward_size)
    if rendered:
        from orca_torch.tasks._render import ensure_rendering

        ensure_rendering()
        kwargs = dict(render_mode="rgb_array", width=rendered, height=rendered)
    env = gym.make(
        "Humanoid-v5",
        max_episode_steps=spec.horizon * action_repeat,
        terminate_when_unhealthy=spec.ends_on_fall if ends_on_fall is None else ends_on_fall,
        default_camera_config=dict(CAMERA_CONFIG),
        **kwargs,
    )
    env = _make_pose_wrapper(env, spec)
    adapter = TaskAdapter(
        env,
        horizon=spec.horizon,
        action_repeat=action_repeat,
        time_feature=time_feature,
        pixels=pixels,
        size=size,
        reward_size=reward_size,
    )
    if seed is not None:
        seed = gym_seed(seed)
        adapter.reset(seed=seed)  # seeds the initial-state noise generator
        adapter.action_space.seed(seed)
    return adapter


def make_env(
    task: str | PoseTask,
    *,
    pixels: bool = False,
    size: int = 224,
    action_repeat: int = DEFAULT_ACTION_REPEAT,
    seed: int | None = None,
    time_feature: bool = True,
    device: str | torch.device | None = None,
    reward_size: int | None = None,
    ends_on_fall: bool | None = None,
):
    """A TorchRL env for a Humanoid pose-sequence task.

    ``"observation"`` is ``Humanoid-v5``'s default observation (348 floats, the demo state
    first) plus ``t / horizon`` when ``time_feature``; ``"success"`` follows
    :func:`pose_progress`; ``"reward"`` is Humanoid's own; the horizon truncates an
    episode, and a fall ends it first where the task's ``ends_on_fall`` (or the argument)
    says so, as in ``Humanoid-v5``.

    Args:
        task: a name from :data:`HUMANOID_TASKS`.
        pixels: also render frames from the front camera.
        size: frame height and width.
        action_repeat: env steps per agent step.
        seed: seeds the initial-state noise.
        time_feature: append the elapsed-time fraction.
        device: the TorchRL env's device.
        reward_size: also render ``"reward_pixels"`` for a frame reward at this size.
        ends_on_fall: whether a fall ends the episode (None: the task's rule).

    Returns:
        A ``torchrl.envs.GymWrapper``.
    """
    from orca_torch.tasks._gym import wrap_torchrl

    adapter = make_gym_env(
        task, pixels=pixels, size=size, action_repeat=action_repeat, seed=seed,
        time_feature=time_feature, reward_size=reward_size, ends_on_fall=ends_on_fall,
    )
    return wrap_torchrl(adapter, device=device)


def interpolate_poses(task: str | PoseTask) -> torch.Tensor:
    """The demo's joint-angle keyframes: ``(N, 17)`` angles from the neutral pose through
    every goal pose (``steps_per_pose`` frames per move, ``hold`` frames at each goal, and
    10% of the horizon at the last one)."""
    from orca_torch.tasks.metaworld import success_hold_steps

    spec = get_pose_task(task)
    neutral = np.zeros(len(JOINTS))
    goals = []
    for pose in spec.poses:
        goal = neutral.copy()
        for joint, angle in pose.items():
            goal[JOINTS.index(joint)] = angle
        goals.append(goal)
    frames = [neutral]
    for k, goal in enumerate(goals):
        start = frames[-1]
        for i in range(1, spec.steps_per_pose + 1):
            frames.append(start + (goal - start) * i / spec.steps_per_pose)
        hold = success_hold_steps(spec.horizon) if k == len(goals) - 1 else spec.hold
        frames.extend([goal] * hold)
    return torch.tensor(np.stack(frames), dtype=torch.float32)


def collect_humanoid_demo(
    task: str | PoseTask,
    *,
    seed: int = 0,
    pixels: bool = True,
    size: int = 224,
    action_repeat: int = DEFAULT_ACTION_REPEAT,
    progress: bool = False,
):
    """The kinematic demo of a pose task: states (and frames) along the interpolated poses.

    Args:
        task: a name from :data:`HUMANOID_TASKS`.
        seed: recorded in the metadata (the demo itself is deterministic).
        pixels: render frames.
        size: frame height and width.
        action_repeat: only sets the demo's frame rate (it matches the learner's).
        progress: show a tqdm progress bar while rendering.

    Returns:
        A Demo TensorDict (no ``"action"``: the demo is kinematic).
    """
    from tqdm.auto import tqdm

    from orca_torch.tasks.demo import make_demo

    spec = get_pose_task(task)
    angles = interpolate_poses(spec)  # (N, 17)
    n = angles.shape[0]
    states = torch.zeros(n, STATE_DIM)
    states[:, 0] = 1.4  # standing root height of Humanoid-v5's initial pose
    states[:, 1] = 1.0  # identity root quaternion
    states[:, _JOINT_OFFSET:] = angles
    frames = None
    env = make_gym_env(spec, pixels=pixels, size=size, action_repeat=action_repeat)
    fps = 1.0 / (float(env.unwrapped.dt) * action_repeat)
    if pixels:
        env.reset(seed=seed)  # the renderer refuses to draw before a reset
        unwrapped = env.unwrapped
        qvel = np.zeros(unwrapped.model.nv)
        rendered = []
        for state in tqdm(states.numpy(), desc=spec.name, disable=not progress, leave=False):
            qpos = unwrapped.init_qpos.copy()
            qpos[2:] = state
            unwrapped.set_state(qpos, qvel)
            rendered.append(env.render_frame())
        frames = torch.from_numpy(np.stack(rendered))
    env.close()
    _, success = pose_progress(states, spec)
    return make_demo(
        states,
        success=success,
        pixels=frames,
        meta=dict(
            task=spec.name, suite="humanoid", kind="expert", seed=seed, attempt=1,
            horizon=spec.horizon, action_repeat=action_repeat, fps=fps,
            camera="front" if pixels else None, size=size if pixels else None,
        ),
    )


def humanoid_reward_features(states: torch.Tensor, task: str | PoseTask | None = None):
    """Joint angles for state-based rewards: the task's tracked joints (all 17 when
    ``task`` is None), ``(..., T, J)``."""
    if states.shape[-1] < STATE_DIM:
        raise ValueError(
            f"states must end in a dim of size >= {STATE_DIM}, got {tuple(states.shape)}"
        )
    if task is None:
        return states[..., _JOINT_OFFSET:STATE_DIM]
    return states[..., get_pose_task(task).joint_index().to(states.device)]


class HumanoidFeatures(nn.Module):
    """:func:`humanoid_reward_features` as a per-frame encoder for the reward modules.

    Args:
        task: the pose task whose tracked joints are kept (None: all 17 joint angles).

    Example:
        >>> HumanoidFeatures()(torch.zeros(4, STATE_DIM)).shape[-1]
        17
    """

    def __init__(self, task: str | PoseTask | None = None) -> None:
        super().__init__()
        self.task = None if task is None else get_pose_task(task).name

    def forward(self, states: torch.Tensor) -> torch.Tensor:
        return humanoid_reward_features(states, self.task)

    def extra_repr(self) -> str:
        return f"task={self.task!r}"
