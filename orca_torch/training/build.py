"""Building a run's parts: its demos, reward, replay buffer, envs and exploration policy,
as a user would build them from the library's modules (see :mod:`orca_torch.training.loop`).
"""

from __future__ import annotations

import functools
import random
import shutil
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torchrl.data import LazyMemmapStorage, LazyTensorStorage, TensorDictReplayBuffer

from orca_torch.functional import reward_fn_defaults
from orca_torch.rewards import RewardSchedule, SequenceReward
from orca_torch.training.config import TrainConfig
from orca_torch.transforms import TrajectoryRewardTransform

__all__ = [
    "build_demos",
    "build_gaifo",
    "build_replay_buffer",
    "build_reward",
    "fixed_reward_entries",
    "rebuild_reward",
    "reward_file_entries",
    "save_reward_file",
    "buffer_capacity",
    "collector_devices",
    "make_envs",
    "to_run_device",
    "reward_features",
]


# ---------------------------------------------------------------------------- demos, rewards
def build_demos(cfg: TrainConfig) -> list[TensorDictBase]:
    """The run's demos (:func:`~orca_torch.tasks.run_demos.run_demos`): loaded from
    ``cfg.demos`` or collected from the scripted expert, then misaligned when
    ``cfg.misaligned`` is set. With ``--reward-input pixels`` every demo needs frames drawn
    as the run draws its reward frames; state rewards need the demo's states."""
    from orca_torch.tasks.run_demos import DemoFrames, run_demos

    frames = None
    if cfg.reward_input == "pixels":
        frames = DemoFrames(size=cfg.reward_size, render_size=_render_size(cfg, frames=True),
                            shadows=cfg.shadows, lite_render=cfg.lite_render)
    return run_demos(cfg.task, cfg.demos, frames=frames, num=cfg.num_demos,
                     seed=cfg.demo_seed, misalignment=cfg.misalignment)


def reward_features(task: str, demos: list[TensorDictBase]) -> dict[str, Any]:
    """The reward's embedding of states for ``task`` (:meth:`TaskSpec.reward_features`)."""
    from orca_torch.tasks import task_spec

    return task_spec(task).reward_features(demos)


def build_reward(cfg: TrainConfig, demos: list[TensorDictBase]
                 ) -> SequenceReward | RewardSchedule | None:
    """The sequence reward of ``cfg.reward`` (a :class:`~orca_torch.SequenceReward`, or a
    :class:`~orca_torch.rewards.RewardSchedule` for a schedule); None for ``gaifo`` and
    ``env``, which have no sequence reward."""
    spec = cfg.reward_spec
    if spec.kind != "sequence":
        return None
    from orca_torch.tasks import task_spec

    task = task_spec(cfg.task)
    if cfg.reward_input == "pixels":
        inputs = [d.get("pixels") for d in demos]
        encoder = frame_encoder(cfg)
        # the frames the envs render for the reward (:func:`make_envs`), one encoder for
        # every stage of a schedule (the demos are encoded once per module)
        features = {"encoder": encoder, "in_key": ("next", REWARD_FRAMES),
                    "demo_key": "pixels"}
    else:
        inputs = [d.get("state") for d in demos]
        features = task.reward_features(demos)

    def make(name: str, scale: str | float | None) -> SequenceReward:
        # the task's options are those of its state-feature reward (tau in the unit of its
        # features); frame features get the method's own defaults (the paper's tau = 1)
        options = task.options_for(name) if cfg.reward_input == "state" else {}
        if cfg.tau is not None and "tau" in reward_fn_defaults(name):
            options["tau"] = cfg.tau
        return SequenceReward(
            name, inputs, metric=cfg.cost_metric, context=cfg.context,
            scale=scale,
            reward_limit=cfg.reward_limit, **features, **options,
        )

    modules = [make(name, scale) for name, scale in zip(spec.methods, spec.module_scales,
                                                         strict=True)]
    # the module and its encoder on the run's device (it moves each batch's states there
    # and writes the rewards back on the batch's device)
    if not spec.is_schedule:
        return modules[0].to(cfg.torch_device)
    return RewardSchedule([(m, steps) for m, (_, steps) in zip(modules, spec.stages,
                                                                strict=True)]
                          ).to(cfg.torch_device)


#: the format of a run's ``reward.pt``: the module's state_dict, tensors only
REWARD_FILE_FORMAT = "orca_torch.reward_state/1"


_DEMO_ENTRIES = ("demo_features", "demo_lengths")  # a SequenceReward's encoded demos


def _frozen_encoders(reward) -> list[tuple[str, object]]:
    """``(name, module)`` of the reward's encoders that nothing trains (no parameter
    requires a gradient): their weights stay as built for the whole run."""
    return [(name, m) for name, m in reward.named_modules()
            if name.rpartition(".")[2] == "encoder"
            and not any(p.requires_grad for p in m.parameters())]


def _entries_of(reward, modules) -> set[str]:
    """The ``state_dict`` keys of ``reward`` whose tensors belong to ``modules``."""
    ids = {id(t) for m in modules for t in (*m.parameters(), *m.buffers())}
    return {k for k, t in reward.state_dict(keep_vars=True).items() if id(t) in ids}


def reward_file_entries(reward) -> tuple[set[str], dict | None]:
    """What ``reward.pt`` leaves out of the module's ``state_dict``: the keys of a frozen
    encoder loaded from a file (a trained encoder, ImageNet or torchvision weights, a
    TorchScript module: it is stored by reference, its ``encoder_source`` with the file's
    SHA-256, never copied into the run folder) and that reference (None: nothing left
    out; ``resnet50:random``'s weights come from no file, so they are kept)."""
    for _, module in _frozen_encoders(reward):
        source = getattr(module, "encoder_source", None)
        if isinstance(source, dict) and source.get("sha256"):
            keys = _entries_of(reward, [m for _, m in _frozen_encoders(reward)
                                        if getattr(m, "encoder_source", None) == source])
            return keys, dict(source)
    return set(), None


def fixed_reward_entries(reward) -> set[str]:
    """The ``state_dict`` keys of ``reward`` that stay as setup built them for the whole
    run: frozen encoders' weights and the demos' encoded features. ``reward.pt`` holds them
    (or, for an encoder from a file, its reference) and a checkpoint does not: it holds only
    the entries a run changes (scale factors)."""
    demo = {k for k in reward.state_dict() if k.rpartition(".")[2] in _DEMO_ENTRIES}
    return demo | _entries_of(reward, [m for _, m in _frozen_encoders(reward)])


def save_reward_file(reward, path: Path) -> None:
    """Writes a run's ``reward.pt``: the reward module's ``state_dict`` (demos, features,
    scale factors), tensors only, so loading it runs no code (:func:`rebuild_reward`). An
    encoder loaded from a file is stored by reference (see :func:`reward_file_entries`)."""
    from orca_torch.fileio import atomic_save

    left_out, encoder = reward_file_entries(reward)
    state = {k: v for k, v in reward.state_dict().items() if k not in left_out}
    atomic_save({"format": REWARD_FILE_FORMAT, "method": reward.method, "state_dict": state,
                 "encoder": encoder}, path)


def rebuild_reward(run_dir: str | Path):
    """The reward module of a finished or running state-reward run, rebuilt from its
    ``config.json`` and ``demos.pt`` as :func:`build_reward` built it, then given the saved
    ``reward.pt`` state (loaded with ``weights_only=True``: no code runs). A ``reward.pt`` of
    an earlier version (a pickled module) is not loaded: the rebuilt module's demos and
    features are the same, and only a scale factor (which the raw rewards do not use) is
    not restored. Raises ``ValueError`` for a frame-reward run (its demos' frames are not
    kept in the run folder)."""
    import dataclasses

    from tensordict import TensorDict

    from orca_torch.fileio import UnsafeFileError, load_torch_file
    from orca_torch.training.checkpoint import read_config_json
    from orca_torch.training.config import RENAMED_FIELDS

    run_dir = Path(run_dir)
    fix = "Rerun the run, or restore a good copy of the run folder."
    cfg = TrainConfig.from_dict(read_config_json(run_dir / "config.json", TrainConfig,
                                                 fix=fix, renamed=RENAMED_FIELDS))
    cfg = dataclasses.replace(cfg, device="cpu")
    if cfg.reward_input == "pixels":
        raise ValueError(f"{run_dir}: its reward compares frames, which the run folder does "
                         f"not keep; only state rewards are rebuilt.")
    saved = load_torch_file(run_dir / "demos.pt", "run's demo states", fix)
    states = saved.get("demo_states") if isinstance(saved, dict) else None
    if not states or any(not isinstance(s, torch.Tensor) for s in states):
        raise ValueError(f"{run_dir / 'demos.pt'} holds no demo states. {fix}")
    demos = [TensorDict({"state": s}, batch_size=[s.shape[0]]) for s in states]
    reward = build_reward(cfg, demos)
    if reward is None:
        raise ValueError(f"{run_dir}: reward {cfg.reward!r} has no sequence reward module.")
    path = run_dir / "reward.pt"
    if path.exists():
        try:
            payload = load_torch_file(path, "reward state", fix)
        except UnsafeFileError:
            payload = None  # an earlier version's pickled module: not loaded (see above)
        if isinstance(payload, dict) and payload.get("format") == REWARD_FILE_FORMAT:
            reward.load_state_dict(payload["state_dict"])
    return reward


REWARD_FRAMES = "reward_pixels"  # the envs' frames for a frame reward (never stored)


def _render_size(cfg: TrainConfig, *, frames: bool) -> int | None:
    """What the run's envs render at (see :func:`~orca_torch.tasks._gym.render_size`)."""
    from orca_torch.tasks._gym import render_size

    reward_size = cfg.reward_size if frames and cfg.reward_input == "pixels" else None
    return render_size(cfg.pixel_agent, cfg.pixel_size, reward_size)


def frame_encoder(cfg: TrainConfig):
    """The frozen frame encoder of ``--reward-input pixels``: ``--encoder``, loaded by
    :func:`~orca_torch.encoder_files.load_encoder` (a trained encoder, checked against the run
    by :meth:`TrainConfig.check_encoder`; ImageNet ResNet-50 layer-4 features at
    ``--reward-size``; a TorchScript module), ``resnet50:random`` with a warning."""
    import warnings

    from orca_torch.encoder_files import load_encoder

    spec = cfg.encoder_spec
    if spec == "resnet50:random":
        warnings.warn("--encoder resnet50:random: the frame encoder's ResNet-50 has random "
                      "weights, so the rewards are not the paper's (a test of the pixel "
                      "path); pass --encoder resnet50, a weights file or a trained encoder for "
                      "real runs.", UserWarning, stacklevel=2)
    cfg.check_encoder()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)  # the encoder's own: said above
        return load_encoder(spec, size=cfg.reward_size)


def build_gaifo(cfg: TrainConfig, demos: list[TensorDictBase]):
    """The GAIfO discriminator reward of ``--reward gaifo`` (on the task's states, without the
    elapsed-time entry)."""
    from orca_torch.encoders import StateEncoder
    from orca_torch.gaifo import GAIfOReward
    from orca_torch.tasks import task_spec

    opts = cfg.gaifo
    dim = task_spec(cfg.task).state_dim
    return GAIfOReward(
        [d.get("state") for d in demos], features=StateEncoder(slice(0, dim)),
        hidden=(opts.hidden,) * opts.depth, lr=opts.lr, grad_penalty=opts.grad_penalty,
        reward=opts.reward,
    ).to(cfg.torch_device)  # before its first update, which creates the optimiser


def buffer_capacity(cfg: TrainConfig, agent, horizon: int) -> int:
    """Transitions the replay buffer holds: the agent's ``buffer_size``, or fewer when the
    run is shorter (a storage allocates its whole capacity at the first write)."""
    return min(agent.config.buffer_size, cfg.steps + horizon * cfg.num_envs)


def build_replay_buffer(cfg: TrainConfig, agent, reward, gaifo, run_dir: Path, horizon: int,
                        *, capacity: int | None = None):
    """The replay buffer and its reward transform.

    Sequence rewards relabel complete episodes on ``extend``
    (:class:`~orca_torch.transforms.TrajectoryRewardTransform`, with the agent's n-step
    returns); GAIfO rewards sampled batches; ``env`` keeps the stored reward. Pixel agents
    store on disk (``LazyMemmapStorage`` in ``run_dir/buffer``, emptied first: a resumed
    run refills it from its checkpoint) and their samples are moved to the run's device in
    :func:`to_run_device` (pinned first on CUDA); state agents store on the run's device
    (``LazyTensorStorage(device=...)``), so their samples are there already. ``capacity``
    defaults to :func:`buffer_capacity`;
    a resumed run passes its checkpoint's, so that a longer ``--steps`` changes nothing.
    """
    acfg = agent.config
    if capacity is None:
        capacity = buffer_capacity(cfg, agent, horizon)
    if gaifo is not None:
        from orca_torch.gaifo import GAIfORewardTransform

        transform = GAIfORewardTransform(gaifo)
    else:
        n = agent.n_step
        # the reward's frames are read once, when the episode is relabelled, never stored
        drop = (REWARD_FRAMES, ("next", REWARD_FRAMES)) if cfg.reward_input == "pixels" else ()
        transform = TrajectoryRewardTransform(
            reward, n_steps=n, gamma=acfg.gamma if n > 1 else None, exclude_keys=drop,
        )
    device = cfg.torch_device
    if agent.uses_pixels:
        shutil.rmtree(run_dir / "buffer", ignore_errors=True)
        storage = LazyMemmapStorage(capacity, scratch_dir=str(run_dir / "buffer"))
    else:
        storage = LazyTensorStorage(capacity, device=device)
    # pinned samples of the CPU (memmap) storage: their copy to the GPU can overlap
    pin = agent.uses_pixels and device.type == "cuda"
    rb = TensorDictReplayBuffer(storage=storage, batch_size=acfg.batch_size, transform=transform,
                                pin_memory=pin)
    return rb, transform


def to_run_device(td: TensorDictBase, device: torch.device) -> TensorDictBase:
    """``td`` on ``device`` (itself when it is there): a replay-buffer sample or an env's
    step for the agent; ``non_blocking`` only for CUDA (from pinned memory)."""
    if td.device == device:
        return td
    return td.to(device, non_blocking=device.type == "cuda")


def collector_devices(device: torch.device) -> dict[str, Any]:
    """A Collector's device arguments for an agent on ``device``: the envs step on the CPU
    and batches are stored there (the replay buffer moves what it keeps); the policy runs on
    ``device``. None on the CPU (the collector's defaults, as before)."""
    if device.type == "cpu":
        return {}
    return {"policy_device": device, "env_device": torch.device("cpu"),
            "storing_device": torch.device("cpu")}


class _PolicyOnDevice(TensorDictModuleBase):
    """``policy`` (on ``device``) for an env on the CPU: each step's observation goes to
    ``device`` and the policy's outputs come back (an evaluation rollout's)."""

    def __init__(self, policy, device: torch.device):
        super().__init__()
        self.policy = policy
        self.device = device
        self.in_keys = list(policy.in_keys)
        self.out_keys = list(policy.out_keys)

    def forward(self, td):
        out = self.policy(to_run_device(td.select(*self.in_keys, strict=False), self.device))
        return td.update(out.select(*self.out_keys, strict=False).to(td.device))


def policy_for_env(policy, device: torch.device):
    """``policy`` for a CPU env: itself on the CPU, else wrapped in :class:`_PolicyOnDevice`."""
    return policy if device.type == "cpu" else _PolicyOnDevice(policy, device)


# ---------------------------------------------------------------------------- envs, agents
def make_one_env(cfg: TrainConfig, seed: int, pixels: bool, reward_frames: bool = False):
    """One env; with ``reward_frames`` (training envs of ``--reward-input pixels``) it also
    renders the reward's frames, from the same render as the agent's pixels."""
    from orca_torch.tasks import make_env

    frames = cfg.reward_input == "pixels"
    reward_size = cfg.reward_size if frames and (reward_frames or pixels) else None
    # a pixel agent's evaluation envs render as its training envs do (one render at the
    # larger size, the agent's frames resized from it), so that it sees the same frames;
    # their reward frames are not read
    env = make_env(cfg.task, seed=seed, pixels=pixels, size=cfg.pixel_size,
                   reward_size=reward_size, shadows=cfg.shadows,
                   lite_render=cfg.lite_render and (pixels or reward_size is not None),
                   ends_on_fall=cfg.ends_on_fall)
    if pixels:
        from orca_torch.agents.drqv2 import pixel_transforms

        env = pixel_transforms(env, frame_stack=cfg.agent_settings().frame_stack)
    return env


def make_envs(cfg: TrainConfig, seed: int, pixels: bool):
    """The training envs: one, or TorchRL's ``ParallelEnv`` of ``cfg.num_envs`` (one process
    each); with ``--reward-input pixels`` they render the reward's frames too."""
    if cfg.num_envs <= 1:
        return make_one_env(cfg, seed, pixels, reward_frames=True)
    from torchrl.envs import ParallelEnv

    fns = [functools.partial(make_one_env, cfg, seed * 7919 + i, pixels, True)
           for i in range(cfg.num_envs)]
    return ParallelEnv(cfg.num_envs, fns)


class ExplorePolicy(TensorDictModuleBase):
    """The agent's exploration policy, or uniform random actions while ``random`` is set."""

    def __init__(self, policy, action_spec):
        super().__init__()
        self.policy = policy
        self.action_spec = action_spec
        self.in_keys = list(policy.in_keys)
        self.out_keys = ["action"]
        self.random = True

    def forward(self, td):
        if self.random:
            return td.set("action", self.action_spec.rand(td.batch_size))
        return self.policy(td)


def rng_state() -> dict[str, Any]:
    state = {"torch": torch.get_rng_state(), "numpy": np.random.get_state(),
             "python": random.getstate()}
    if torch.cuda.is_available() and torch.cuda.is_initialized():  # CUDA's own generators
        state["cuda"] = torch.cuda.get_rng_state_all()
    return state


def set_rng_state(state: dict[str, Any]) -> None:
    torch.set_rng_state(state["torch"])
    np.random.set_state(state["numpy"])
    random.setstate(state["python"])
    cuda = state.get("cuda")  # saved on CUDA; a resume on another device has none to set
    if cuda is not None and torch.cuda.is_available() and len(cuda) == torch.cuda.device_count():
        torch.cuda.set_rng_state_all([s.cpu() for s in cuda])


def seed_all(seed: int) -> None:
    torch.manual_seed(seed)
    np.random.seed(seed % 2**32)
    random.seed(seed)


