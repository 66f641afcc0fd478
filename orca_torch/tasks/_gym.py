"""Gymnasium-level plumbing shared by the Metaworld and Humanoid tasks.

One adapter does what every task needs before TorchRL sees it: repeat each action, cut the
episode at the task's horizon, append the elapsed-time fraction to the state, render frames
offscreen (turned the right way up), and report ``success`` as a bool. Demo collection
drives the same adapter, so demos and learner rollouts share dynamics, frame rate and
camera.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import gymnasium as gym
import numpy as np
import torch
from torchrl.data import Binary, Composite
from torchrl.envs.gym_like import BaseInfoDictReader

from orca_torch.tasks._render import camera_is_upside_down, ensure_rendering


def gym_seed(seed: int | None) -> int | None:
    """``seed`` in the range Gymnasium takes, ``[0, 2**32)``.

    A run derives its env seeds from its own (``seed * 100_003 + segment``, ``* 7919 + i``
    for parallel envs), which pass 2**32 for seeds from 42,949 (from 6 with parallel envs);
    they are reduced modulo 2**32, which leaves every seed below it as it was.
    """
    if seed is None:
        return None
    if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
        raise ValueError(f"an env seed must be an integer >= 0, got {seed!r}.")
    return seed % 2**32


def check_env_options(size: int, action_repeat: int) -> None:
    """Checks the pixel size and action repeat shared by every task suite's env factory."""
    if not isinstance(size, int) or size < 8:
        raise ValueError(f"size must be an int >= 8 (pixels per side), got {size!r}")
    if not isinstance(action_repeat, int) or action_repeat < 1:
        raise ValueError(f"action_repeat must be an int >= 1, got {action_repeat!r}")


class TaskAdapter(gym.Wrapper):
    """Action repeat, horizon, time feature, pixels and ``success`` around a gymnasium env.

    Observations are a dict: ``"observation"`` (float32 state, plus the elapsed fraction
    ``t / horizon`` as its last entry when ``time_feature``) and, when ``pixels``,
    ``"pixels"`` (``(size, size, 3)`` uint8). ``info["success"]`` is a bool.

    Args:
        env: a gymnasium env; with ``pixels`` it must have been made with
            ``render_mode="rgb_array"`` at the wanted size and camera.
        horizon: episode length in agent steps (after action repeat); ``truncated`` is set
            at the horizon.
        action_repeat: env steps per agent step; rewards are summed, the last info is kept.
        time_feature: append ``t / horizon`` to the state.
        pixels: add rendered frames.
        camera: the camera name, used to detect upside-down cameras.
        success_fn: ``info -> bool`` for envs whose info has no ``"success"``.
        state_fn: ``raw observation -> state`` (default: the observation itself).
        state_space: the Box of ``state_fn``'s output (default: the env's observation space).
    """

    def __init__(
        self,
        env: gym.Env,
        *,
        horizon: int,
        action_repeat: int = 1,
        time_feature: bool = True,
        pixels: bool = False,
        camera: str | None = None,
        success_fn: Callable[[dict[str, Any]], bool] | None = None,
        state_fn: Callable[[np.ndarray], np.ndarray] | None = None,
        state_space: gym.spaces.Box | None = None,
    ):
        super().__init__(env)
        self.horizon = int(horizon)
        self.action_repeat = int(action_repeat)
        self.time_feature = bool(time_feature)
        self.pixels = bool(pixels)
        self.camera = camera
        self._success_fn = success_fn
        self._state_fn = state_fn
        self._t = 0
        self._flip: bool | None = None
        box = state_space if state_space is not None else env.observation_space
        low = np.asarray(box.low, dtype=np.float32)
        high = np.asarray(box.high, dtype=np.float32)
        if self.time_feature:
            low, high = np.append(low, 0.0), np.append(high, 1.0)
        spaces = {
            "observation": gym.spaces.Box(
                low.astype(np.float32), high.astype(np.float32), dtype=np.float32
            )
        }
        if self.pixels:
            ensure_rendering()
            width = int(getattr(env.unwrapped, "width", 0) or 0)
            height = int(getattr(env.unwrapped, "height", 0) or 0)
            spaces["pixels"] = gym.spaces.Box(0, 255, (height, width, 3), dtype=np.uint8)
        self.observation_space = gym.spaces.Dict(spaces)

    @property
    def elapsed(self) -> int:
        """Agent steps taken since the last reset."""
        return self._t

    def state(self, raw: np.ndarray) -> np.ndarray:
        """The float32 state of one raw observation, without the time feature."""
        state = self._state_fn(raw) if self._state_fn is not None else raw
        return np.asarray(state, dtype=np.float32)

    def render_frame(self) -> np.ndarray:
        """One ``(H, W, 3)`` uint8 frame of the current scene, the right way up."""
        frame = self.env.render()
        if self._flip is None:
            unwrapped = self.env.unwrapped
            self._flip = self.camera is not None and camera_is_upside_down(
                unwrapped.model, unwrapped.data, self.camera
            )
        if self._flip:
            frame = frame[::-1, ::-1]
        return np.ascontiguousarray(frame, dtype=np.uint8)

    def _observe(self, raw: np.ndarray) -> dict[str, np.ndarray]:
        state = self.state(raw)
        if self.time_feature:
            state = np.append(state, np.float32(self._t / self.horizon)).astype(np.float32)
        out = {"observation": state}
        if self.pixels:
            out["pixels"] = self.render_frame()
        return out

    def _success(self, info: dict[str, Any]) -> bool:
        if self._success_fn is not None:
            return bool(self._success_fn(info))
        return bool(info.get("success", False))

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        raw, info = self.env.reset(seed=seed, options=options)
        self._t = 0
        info = dict(info)
        info["success"] = self._success(info) if info else False
        return self._observe(raw), info

    def step(self, action):
        total = 0.0
        terminated = truncated = False
        for _ in range(self.action_repeat):
            raw, reward, terminated, truncated, info = self.env.step(action)
            total += float(reward)
            if terminated or truncated:
                break
        self._t += 1
        truncated = bool(truncated) or self._t >= self.horizon
        info = dict(info)
        info["success"] = self._success(info)
        return self._observe(raw), total, bool(terminated), truncated, info


class SuccessReader(BaseInfoDictReader):
    """Writes ``info["success"]`` (any truthy Python value) as a ``(1,)`` bool entry.

    TorchRL's default info reader builds its spec from the first values it sees and rejects
    Metaworld's Python floats; this one has a fixed spec.
    """

    def __init__(self, key: str = "success"):
        self.key = key

    def __call__(self, info_dict: dict[str, Any], tensordict):
        value = bool(info_dict.get("success", False)) if info_dict else False
        tensordict.set(self.key, torch.tensor([value], dtype=torch.bool))
        return tensordict

    @property
    def info_spec(self) -> Composite:
        return Composite({self.key: Binary(n=1, shape=(1,), dtype=torch.bool)}, shape=())


def wrap_torchrl(adapter: TaskAdapter, *, device: str | torch.device | None = None):
    """A TorchRL ``GymWrapper`` over ``adapter`` with the ``success`` reader registered."""
    from torchrl.envs import GymWrapper

    env = GymWrapper(adapter, device=device)
    env.set_info_dict_reader(SuccessReader())
    return env
