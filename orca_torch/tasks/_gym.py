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

from orca_torch.tasks._render import camera_is_upside_down, ensure_rendering, simplify_meshes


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


def check_env_options(size: int, action_repeat: int, reward_size: int | None = None) -> None:
    """Checks the pixel sizes and action repeat shared by every task suite's env factory."""
    for name, value in (("size", size), ("reward_size", reward_size)):
        if value is None and name == "reward_size":
            continue
        if isinstance(value, bool) or not isinstance(value, int) or value < 8:
            raise ValueError(f"{name} must be an int >= 8 (pixels per side), got {value!r}")
    if not isinstance(action_repeat, int) or action_repeat < 1:
        raise ValueError(f"action_repeat must be an int >= 1, got {action_repeat!r}")


def render_size(pixels: bool, size: int, reward_size: int | None) -> int | None:
    """The size an env renders at: the largest of the frames it gives (None: it renders
    nothing). One render per step serves both the agent's and the reward's frames."""
    sizes = ([size] if pixels else []) + ([reward_size] if reward_size else [])
    return max(sizes) if sizes else None


def resize_frame(frame: np.ndarray, size: int) -> np.ndarray:
    """``(H, W, 3)`` uint8 -> ``(size, size, 3)`` uint8, bilinear with antialiasing (the
    same filter the frame encoders use), rounded to the nearest integer (any channel count
    is resized the same way). Anything but an ``(H, W, C)`` uint8 array is a ``ValueError``
    naming its shape and dtype (a float frame would be cast to garbage)."""
    if (not isinstance(frame, np.ndarray) or frame.ndim != 3 or frame.dtype != np.uint8
            or 0 in frame.shape):
        what = (f"shape {tuple(frame.shape)}, dtype {frame.dtype}" if hasattr(frame, "shape")
                else type(frame).__name__)
        raise ValueError(
            f"resize_frame takes one (H, W, C) uint8 frame, got {what}: pass the frames one "
            f"at a time, channels last, as uint8 (a float frame in [0, 1]: "
            f"(frame * 255).round().astype(np.uint8)).")
    if frame.shape[0] == size and frame.shape[1] == size:
        return frame
    x = torch.from_numpy(np.ascontiguousarray(frame)).permute(2, 0, 1)[None].float()
    y = torch.nn.functional.interpolate(x, size=(size, size), mode="bilinear",
                                        antialias=True, align_corners=False)
    return y[0].permute(1, 2, 0).round_().clamp_(0, 255).to(torch.uint8).numpy()


class TaskAdapter(gym.Wrapper):
    """Action repeat, horizon, time feature, pixels and ``success`` around a gymnasium env.

    Observations are a dict: ``"observation"`` (float32 state, plus the elapsed fraction
    ``t / horizon`` as its last entry when ``time_feature``), when ``pixels``, ``"pixels"``
    (``(size, size, 3)`` uint8), and when ``reward_size``, ``"reward_pixels"`` (the same
    camera at ``reward_size``, for a frame reward): one render per step at the larger size,
    the other resized from it. ``info["success"]`` is a bool.

    Args:
        env: a gymnasium env; with ``pixels`` it must have been made with
            ``render_mode="rgb_array"`` at the wanted size and camera.
        horizon: episode length in agent steps (after action repeat); ``truncated`` is set
            at the horizon.
        action_repeat: env steps per agent step; rewards are summed, the last info is kept.
        time_feature: append ``t / horizon`` to the state.
        pixels: add rendered frames.
        size: the size of ``"pixels"`` (default: the env's render size).
        reward_size: also give ``"reward_pixels"`` at this size (None: not).
        shadows: render shadows and reflections (MuJoCo's defaults); False turns both off,
            which software rendering draws several times faster (README: the frame
            reward's render times).
        lite_render: render for speed on a software rasterizer: the heavy meshes simplified
            (:func:`~orca_torch.tasks._render.simplify_meshes`) and no multisample
            antialiasing (faster again; objects' edges drawn by whole pixels). The
            simulation is unchanged.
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
        size: int | None = None,
        reward_size: int | None = None,
        shadows: bool = True,
        lite_render: bool = False,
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
        self.reward_size = reward_size
        self.shadows = bool(shadows)
        self.lite_render = bool(lite_render)
        self._lite_set = False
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
        if self.pixels or reward_size:
            ensure_rendering()
            if self.lite_render:  # before the renderer makes its context
                simplify_meshes(env.unwrapped.model)
                env.unwrapped.model.vis.quality.offsamples = 0
            width = int(getattr(env.unwrapped, "width", 0) or 0)
            height = int(getattr(env.unwrapped, "height", 0) or 0)
            self.size = int(size) if size else height
            if self.pixels:
                spaces["pixels"] = gym.spaces.Box(0, 255, (self.size, self.size, 3),
                                                  dtype=np.uint8)
            if reward_size:
                spaces["reward_pixels"] = gym.spaces.Box(0, 255, (reward_size, reward_size, 3),
                                                         dtype=np.uint8)
            if max(self.size if self.pixels else 0, reward_size or 0) > min(height, width):
                raise ValueError(f"the env renders {height}x{width} frames, smaller than the "
                                 f"frames asked ({self.size}, reward {reward_size}): make it "
                                 f"with render_size(...)'s size")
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
        if not self.shadows and not self._lite_set:
            self._render_without_shadows()
        self._own_context_current()
        frame = self.env.render()
        if self._flip is None:
            unwrapped = self.env.unwrapped
            self._flip = self.camera is not None and camera_is_upside_down(
                unwrapped.model, unwrapped.data, self.camera
            )
        if self._flip:
            frame = frame[::-1, ::-1]
        return np.ascontiguousarray(frame, dtype=np.uint8)

    def _own_context_current(self) -> None:
        """Makes this env's OpenGL context the thread's current one before it renders.

        gymnasium's renderer does so only when one env holds two viewers, and MuJoCo's EGL
        context releases the thread's current context whenever any context is made or freed:
        with a second rendering env in the process (a pixel agent's evaluation env, or an env
        a finished run left to the garbage collector), this env would otherwise draw into
        another context, or into none and read back black frames, silently."""
        viewer = self._viewers().get(self.env.unwrapped.render_mode)
        if viewer is not None:  # else the render makes it, and makes it current
            viewer.make_context_current()

    def _viewers(self) -> dict:
        """gymnasium's viewers of this env by render mode (none before its first frame)."""
        renderer = getattr(self.env.unwrapped, "mujoco_renderer", None)
        return getattr(renderer, "_viewers", None) or {}

    def close(self):
        """Closes the env, first freeing its MuJoCo render contexts' GL objects inside their
        own GL context: freed later (by the garbage collector, in whatever context is then
        current) they would delete another env's framebuffer, whose frames turn black."""
        self._free_render_objects()
        return super().close()

    def _free_render_objects(self) -> None:
        for viewer in list(self._viewers().values()):
            con = getattr(viewer, "con", None)
            context = getattr(viewer, "opengl_context", None)
            if con is not None and context is not None and getattr(context, "_context", 1):
                viewer.make_context_current()
                con.free()

    def _render_without_shadows(self) -> None:
        import mujoco

        renderer = getattr(self.env.unwrapped, "mujoco_renderer", None)
        if renderer is None or not hasattr(renderer, "_get_viewer"):
            raise RuntimeError(
                "shadows=False needs gymnasium's MujocoRenderer (env.unwrapped.mujoco_renderer),"
                f" which {type(self.env.unwrapped).__name__} lacks; render with shadows.")
        scene = renderer._get_viewer("rgb_array").scn
        scene.flags[mujoco.mjtRndFlag.mjRND_SHADOW] = 0
        scene.flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = 0
        self._lite_set = True

    def _observe(self, raw: np.ndarray) -> dict[str, np.ndarray]:
        state = self.state(raw)
        if self.time_feature:
            state = np.append(state, np.float32(self._t / self.horizon)).astype(np.float32)
        out = {"observation": state}
        if self.pixels or self.reward_size:
            frame = self.render_frame()
            if self.pixels:
                out["pixels"] = resize_frame(frame, self.size)
            if self.reward_size:
                out["reward_pixels"] = resize_frame(frame, self.reward_size)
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
