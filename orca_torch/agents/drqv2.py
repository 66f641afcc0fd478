"""Pixel DrQ-v2 (Yarats et al., 2021) on TorchRL data: the paper's pixel policy.

A deterministic actor with clipped Gaussian exploration noise whose std decays linearly,
twin critics with a target copy (TorchRL ``SoftUpdate``), n-step returns (computed per
episode when episodes enter the replay buffer, see
:class:`~orca_torch.transforms.TrajectoryRewardTransform`), random shift augmentation, and a
conv encoder trained by the critic only (the actor sees detached features), behind a
Linear + LayerNorm + Tanh trunk. Frames are stacked (``frame_stack``, 3) by TorchRL's
``CatFrames``; the env repeats each action twice.

The losses are a TorchRL ``LossModule``, :class:`DrQv2Loss` (keys through ``set_keys``,
target critic parameters for ``SoftUpdate``, losses returned as a TensorDict);
:class:`DrQv2Agent` owns it with the optimisers and steps it the DrQ-v2 way: critic (and
encoder) first, then the actor against the updated critic.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from tensordict import NestedKey, TensorDict, TensorDictBase, TensorDictParams
from tensordict.nn import InteractionType, TensorDictModule, interaction_type
from torch import nn
from torchrl.modules import MLP
from torchrl.objectives import LossModule, SoftUpdate

from orca_torch.agents.common import Agent

__all__ = ["DrQv2Config", "DrQv2Agent", "DrQv2Loss", "pixel_transforms", "random_shift"]


@dataclass(frozen=True)
class DrQv2Config:
    """Hyperparameters of :class:`DrQv2Agent` (the paper's settings by default).

    Attributes:
        hidden: actor/critic MLP width.  feature_dim: trunk output size.
        lr: Adam learning rate.  gamma: discount.  batch_size: transitions per update.
        n_step: multi-step return length.  target_tau: Polyak rate of the target critic.
        update_every: env steps per update.  random_steps: initial uniform-random steps.
        buffer_size: replay capacity.  std_start / std_end / std_steps: linear schedule
        of the exploration noise std.  std_clip: noise clip in the target policy
        smoothing and exploration.  frame_stack: stacked frames.  pad: shift augmentation
        padding in pixels.  channels: conv filters.
    """

    hidden: int = 1024
    feature_dim: int = 50
    lr: float = 1e-4
    gamma: float = 0.9
    batch_size: int = 512
    n_step: int = 3
    target_tau: float = 0.01
    update_every: int = 2
    random_steps: int = 2000
    buffer_size: int = 100_000
    std_start: float = 1.0
    std_end: float = 0.1
    std_steps: int = 500_000
    std_clip: float = 0.3
    frame_stack: int = 3
    pad: int = 4
    channels: int = 32


def pixel_transforms(env, frame_stack: int = 3):
    """``env`` with TorchRL's ``CatFrames`` stacking the last ``frame_stack`` uint8 frames
    along channels: ``"pixels"`` becomes ``(H, W, 3 * frame_stack)``."""
    from torchrl.envs import CatFrames, TransformedEnv

    return TransformedEnv(env, CatFrames(N=frame_stack, dim=-1, in_keys=["pixels"]))


def random_shift(x: torch.Tensor, pad: int) -> torch.Tensor:
    """DrQ's augmentation: replicate-pad by ``pad`` and crop back at a random integer
    offset per image. ``x``: ``(B, C, H, W)`` float."""
    if pad <= 0:
        return x
    B, C, H, W = x.shape
    padded = F.pad(x, (pad, pad, pad, pad), mode="replicate")
    dy = torch.randint(0, 2 * pad + 1, (B,), device=x.device)
    dx = torch.randint(0, 2 * pad + 1, (B,), device=x.device)
    rows = (dy[:, None] + torch.arange(H, device=x.device))[:, None, :, None]  # (B,1,H,1)
    cols = (dx[:, None] + torch.arange(W, device=x.device))[:, None, None, :]  # (B,1,1,W)
    b = torch.arange(B, device=x.device)[:, None, None, None]
    c = torch.arange(C, device=x.device)[None, :, None, None]
    return padded[b, c, rows, cols]


class _Encoder(nn.Module):
    def __init__(self, in_channels: int, size: int, channels: int):
        super().__init__()
        self.net = nn.Sequential(
            nn.Conv2d(in_channels, channels, 3, stride=2), nn.ReLU(),
            nn.Conv2d(channels, channels, 3, stride=1), nn.ReLU(),
            nn.Conv2d(channels, channels, 3, stride=1), nn.ReLU(),
            nn.Conv2d(channels, channels, 3, stride=1), nn.ReLU(),
            nn.Flatten(),
        )
        with torch.no_grad():
            self.out_dim = self.net(torch.zeros(1, in_channels, size, size)).shape[-1]

    def forward(self, pixels: torch.Tensor) -> torch.Tensor:  # (B, C, H, W) in [0, 255]
        return self.net(pixels / 255.0 - 0.5)


def _trunk(in_dim: int, feature_dim: int) -> nn.Sequential:
    return nn.Sequential(nn.Linear(in_dim, feature_dim), nn.LayerNorm(feature_dim), nn.Tanh())


class _Actor(nn.Module):
    def __init__(self, repr_dim: int, act_dim: int, cfg: DrQv2Config):
        super().__init__()
        self.trunk = _trunk(repr_dim, cfg.feature_dim)
        self.mlp = MLP(in_features=cfg.feature_dim, out_features=act_dim,
                       num_cells=[cfg.hidden, cfg.hidden], activation_class=nn.ReLU)

    def forward(self, h: torch.Tensor) -> torch.Tensor:
        return torch.tanh(self.mlp(self.trunk(h)))


class _Critic(nn.Module):
    def __init__(self, repr_dim: int, act_dim: int, cfg: DrQv2Config):
        super().__init__()
        self.trunk = _trunk(repr_dim, cfg.feature_dim)
        self.qs = nn.ModuleList(
            MLP(in_features=cfg.feature_dim + act_dim, out_features=1,
                num_cells=[cfg.hidden, cfg.hidden], activation_class=nn.ReLU)
            for _ in range(2))

    def forward(self, h: torch.Tensor, a: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        z = torch.cat([self.trunk(h), a], -1)
        return self.qs[0](z), self.qs[1](z)


def linear_std(step: int, cfg: DrQv2Config) -> float:
    """The exploration std after ``step`` env steps: linear from ``std_start`` to
    ``std_end`` over ``std_steps``, then flat."""
    frac = min(1.0, max(float(step), 0.0) / max(cfg.std_steps, 1))
    return cfg.std_start + frac * (cfg.std_end - cfg.std_start)


class DrQv2Loss(LossModule):
    """DrQ-v2's losses as a TorchRL ``LossModule``.

    With augmented pixels ``h = encoder(shift(o))``, ``h' = encoder(shift(o'))`` (no
    gradient), the exploration std ``sigma`` of the current step and noise
    ``eps ~ clip(N(0, sigma^2), -c, c)``::

        y = r + (1 - terminated) * gamma^k * min(Q1', Q2')(h', clip(pi(h') + eps, -1, 1))
        loss_qvalue = (Q1(h, a) - y)^2 + (Q2(h, a) - y)^2          (mean over the batch)
        loss_actor = -min(Q1, Q2)(sg(h), clip(pi(sg(h)) + eps, -1, 1))  (critic held fixed)

    The clamp to the action bounds passes the gradient straight through (DrQ-v2's truncated
    normal), so actions pushed past a bound still teach the actor; acting uses the same
    noise unclipped (:meth:`noisy_action`).

    where ``r`` is the n-step reward, ``k`` its ``steps_to_next_obs`` (1 when absent) and
    ``Q'`` the target critic. The encoder learns from ``loss_qvalue`` only.

    Args:
        encoder: ``(B, C, H, W)`` float pixels in [0, 255] -> ``(B, R)``.
        actor: ``(B, R) -> (B, A)`` in [-1, 1].
        critic: ``(h (B, R), a (B, A)) -> (Q1, Q2)``, each ``(B, 1)``; converted to
            functional parameters with a target copy (``target_qvalue_network_params``),
            which :class:`~torchrl.objectives.SoftUpdate` updates.
        config: gamma, the noise schedule and clip, the shift padding.

    Keys (``set_keys``): ``pixels``, ``action``, ``reward``, ``terminated``,
    ``steps_to_next_obs``; ``reward`` and ``terminated`` are read under ``"next"``.

    :meth:`forward` returns ``loss_qvalue`` and ``loss_actor`` (the actor's against the
    critic as it is now) with ``target_value``, ``q_abs`` and ``exploration_std`` for
    logging. :class:`DrQv2Agent` instead calls :meth:`qvalue_loss`, steps the critic, then
    :meth:`actor_loss`, as DrQ-v2 does.
    """

    @dataclass
    class _AcceptedKeys:
        """Configurable keys of :class:`DrQv2Loss` (``loss.set_keys(pixels=...)``)."""

        pixels: NestedKey = "pixels"
        action: NestedKey = "action"
        reward: NestedKey = "reward"
        terminated: NestedKey = "terminated"
        steps_to_next_obs: NestedKey = "steps_to_next_obs"

    tensor_keys: _AcceptedKeys
    default_keys = _AcceptedKeys
    out_keys = ["loss_qvalue", "loss_actor", "target_value", "q_abs", "exploration_std"]
    qvalue_network: nn.Module
    qvalue_network_params: TensorDictParams
    target_qvalue_network_params: TensorDictParams

    def __init__(self, encoder: nn.Module, actor: nn.Module, critic: nn.Module,
                 config: DrQv2Config) -> None:
        super().__init__()
        self.config = config
        self.encoder = encoder
        self.actor = actor
        self.convert_to_functional(critic, "qvalue_network", create_target_params=True)
        self.register_buffer("step", torch.zeros((), dtype=torch.long))

    def _forward_value_estimator_keys(self, **kwargs) -> None:
        pass

    @property
    def in_keys(self) -> list[NestedKey]:
        k = self.tensor_keys
        return [k.pixels, k.action, ("next", k.pixels), ("next", k.reward),
                ("next", k.terminated), k.steps_to_next_obs]

    def std(self) -> float:
        """The exploration std at the current step."""
        return linear_std(int(self.step), self.config)

    def noisy_action(self, mu: torch.Tensor, *, clip_noise: bool = True) -> torch.Tensor:
        """``mu`` plus Gaussian noise of the scheduled std, clipped to ``+-std_clip`` when
        ``clip_noise`` (the losses' target smoothing and actor update; acting samples
        unclipped noise, as DrQ-v2 does), then clamped to ``(-1, 1)`` with a straight-through
        gradient (the clamp does not cut the actor's gradient at the bounds)."""
        noise = torch.randn_like(mu) * self.std()
        if clip_noise:
            noise = noise.clamp(-self.config.std_clip, self.config.std_clip)
        x = mu + noise
        bounded = x.clamp(-1.0 + 1e-6, 1.0 - 1e-6)
        return x - x.detach() + bounded.detach()

    def _pixels(self, td: TensorDictBase, key: NestedKey) -> torch.Tensor:
        x = td.get(key)
        return random_shift(x.permute(0, 3, 1, 2).float(), self.config.pad)

    def _q(self, params: TensorDictParams, h: torch.Tensor, a: torch.Tensor):
        with params.to_module(self.qvalue_network):
            return self.qvalue_network(h, a)

    @torch.no_grad()
    def target_value(self, td: TensorDictBase) -> torch.Tensor:
        """``y`` ``(B, 1)`` of the batch (see the class docstring)."""
        k = self.tensor_keys
        h_next = self.encoder(self._pixels(td, ("next", k.pixels)))
        a_next = self.noisy_action(self.actor(h_next))
        tq1, tq2 = self._q(self.target_qvalue_network_params, h_next, a_next)
        reward = td.get(("next", k.reward)).reshape(-1, 1).to(tq1.dtype)
        steps = td.get(k.steps_to_next_obs, None)
        steps = torch.ones_like(reward) if steps is None else steps.reshape(-1, 1).to(tq1.dtype)
        notdone = 1.0 - td.get(("next", k.terminated)).reshape(-1, 1).to(tq1.dtype)
        return reward + notdone * self.config.gamma ** steps * torch.min(tq1, tq2)

    def qvalue_loss(self, td: TensorDictBase) -> tuple[torch.Tensor, torch.Tensor, dict]:
        """``(loss_qvalue, h, info)``: the critic's loss (it reaches the encoder), the
        augmented features ``h`` of the batch for :meth:`actor_loss`, and logging values."""
        k = self.tensor_keys
        h = self.encoder(self._pixels(td, k.pixels))
        target = self.target_value(td)
        q1, q2 = self._q(self.qvalue_network_params, h, td.get(k.action))
        loss = F.mse_loss(q1, target) + F.mse_loss(q2, target)
        q_abs = torch.maximum(q1.detach().abs().max(), q2.detach().abs().max())
        return loss, h, {"target_value": target.mean(), "q_abs": q_abs}

    def actor_loss(self, h: torch.Tensor) -> torch.Tensor:
        """The actor's loss on features ``h`` (detached here: the encoder learns from the
        critic only), against the critic's current parameters held fixed."""
        h = h.detach()
        a = self.noisy_action(self.actor(h))
        q1, q2 = self._q(self.qvalue_network_params.detach(), h, a)
        return -torch.min(q1, q2).mean()

    def forward(self, tensordict: TensorDictBase) -> TensorDict:
        loss_q, h, info = self.qvalue_loss(tensordict)
        loss_a = self.actor_loss(h)
        return TensorDict(
            {"loss_qvalue": loss_q, "loss_actor": loss_a,
             "target_value": info["target_value"].detach(), "q_abs": info["q_abs"],
             "exploration_std": torch.tensor(self.std())},
            batch_size=[],
        )


class _Policy(nn.Module):
    """pixels ``(..., H, W, C)`` uint8 -> action, with scheduled clipped noise unless the
    interaction type is DETERMINISTIC."""

    def __init__(self, agent: DrQv2Agent):
        super().__init__()
        self._agent = [agent]  # not a submodule: the agent owns the weights

    def forward(self, pixels: torch.Tensor) -> torch.Tensor:
        agent = self._agent[0]
        lead = pixels.shape[:-3]
        x = pixels.reshape(-1, *pixels.shape[-3:]).permute(0, 3, 1, 2).float()
        with torch.no_grad():
            mu = agent.actor(agent.encoder(x))
            if interaction_type() != InteractionType.DETERMINISTIC:
                mu = agent.loss.noisy_action(mu, clip_noise=False)
        return mu.reshape(*lead, -1)


class DrQv2Agent(Agent):
    """DrQ-v2 over stacked ``"pixels"`` ``(H, W, 3 * frame_stack)`` uint8.

    Args:
        pixel_shape: the env's ``"pixels"`` shape ``(H, W, C)``; ``C`` must be
            ``3 * config.frame_stack`` (make the env with ``pixel_transforms(env,
            config.frame_stack)``).
        action_spec: bounded action spec in [-1, 1].
        config: hyperparameters (default: :class:`DrQv2Config`).

    Attributes:
        policy: a TensorDictModule ``"pixels" -> "action"`` for TorchRL collectors (noise
            off under ``ExplorationType.DETERMINISTIC``).
        loss: the :class:`DrQv2Loss`; ``target_updater`` its ``SoftUpdate``.
    """

    uses_pixels = True
    config_class = DrQv2Config

    def __init__(self, pixel_shape, action_spec, config: DrQv2Config | None = None):
        super().__init__()
        self.config = cfg = config or DrQv2Config()
        self.n_step = cfg.n_step
        H, W, C = pixel_shape[-3:]
        if H != W:
            raise ValueError(f"DrQv2Agent expects square frames, got {H}x{W}")
        if C != 3 * cfg.frame_stack:
            raise ValueError(
                f"pixels have {C} channels but frame_stack={cfg.frame_stack} needs "
                f"{3 * cfg.frame_stack} (3 per stacked RGB frame): build the env with "
                f"pixel_transforms(env, frame_stack={cfg.frame_stack})."
            )
        act_dim = int(action_spec.shape[-1])
        self.encoder = _Encoder(C, H, cfg.channels)
        self.actor = _Actor(self.encoder.out_dim, act_dim, cfg)
        self.loss = DrQv2Loss(self.encoder, self.actor,
                              _Critic(self.encoder.out_dim, act_dim, cfg), cfg)
        self.target_updater = SoftUpdate(self.loss, tau=cfg.target_tau)
        self.policy = TensorDictModule(_Policy(self), in_keys=["pixels"], out_keys=["action"])
        self.opt_encoder = torch.optim.Adam(self.encoder.parameters(), lr=cfg.lr)
        self.opt_actor = torch.optim.Adam(self.actor.parameters(), lr=cfg.lr)
        self.opt_critic = torch.optim.Adam(
            list(self.loss.qvalue_network_params.values(True, True)), lr=cfg.lr)
        self.optimizers = {"encoder": self.opt_encoder, "actor": self.opt_actor,
                           "critic": self.opt_critic}

    def set_step(self, step: int) -> None:
        """Env steps so far (drives the exploration noise schedule)."""
        self.loss.step.fill_(int(step))

    def std(self) -> float:
        """The exploration std at the current step."""
        return self.loss.std()

    def update(self, batch: TensorDictBase) -> dict[str, float]:
        """One critic (and encoder) step, then one actor step against the updated critic,
        then the target update.

        Returns:
            ``loss_qvalue``, ``loss_actor``, ``target_value`` (mean), ``q_abs`` (the
            largest |Q| of the batch) and ``exploration_std``.
        """
        loss_q, h, info = self.loss.qvalue_loss(batch)
        self.opt_encoder.zero_grad(set_to_none=True)
        self.opt_critic.zero_grad(set_to_none=True)
        loss_q.backward()
        self.opt_critic.step()
        self.opt_encoder.step()
        loss_a = self.loss.actor_loss(h)
        self.opt_actor.zero_grad(set_to_none=True)
        loss_a.backward()
        self.opt_actor.step()
        self.target_updater.step()
        self._last_q = float(info["q_abs"])
        return {"loss_qvalue": float(loss_q.detach()), "loss_actor": float(loss_a.detach()),
                "target_value": float(info["target_value"]), "q_abs": self._last_q,
                "exploration_std": self.std()}

    def q_abs(self, batch: TensorDictBase) -> float:
        """The largest |Q| seen in the last update's batch."""
        return getattr(self, "_last_q", 0.0)
