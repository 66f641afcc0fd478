"""Pixel DrQ-v2 (Yarats et al., 2021) on TorchRL data: the paper's pixel policy.

A deterministic actor with clipped Gaussian exploration noise whose std decays linearly,
twin critics with target copies (TorchRL ``SoftUpdate``-style Polyak averaging), n-step
returns computed by TorchRL's ``MultiStep`` when episodes enter the replay buffer, random
shift augmentation, and a conv encoder trained by the critic only (the actor sees detached
features), behind a Linear + LayerNorm + Tanh trunk. Frames are stacked (3) by TorchRL's
``CatFrames``; the env repeats each action twice.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Any

import torch
import torch.nn.functional as F
from tensordict import TensorDictBase
from tensordict.nn import InteractionType, TensorDictModule, interaction_type
from torch import nn
from torchrl.modules import MLP

__all__ = ["DrQv2Config", "DrQv2Agent", "pixel_transforms", "random_shift"]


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

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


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
                noise = (torch.randn_like(mu) * agent.std()).clamp(-agent.config.std_clip,
                                                                   agent.config.std_clip)
                mu = (mu + noise).clamp(-1.0, 1.0)
        return mu.reshape(*lead, -1)


class DrQv2Agent(nn.Module):
    """DrQ-v2 over stacked ``"pixels"`` ``(H, W, 3 * frame_stack)`` uint8.

    Args:
        pixel_shape: the env's ``"pixels"`` shape ``(H, W, C)``.
        action_spec: bounded action spec in [-1, 1].
        config: hyperparameters (default: :class:`DrQv2Config`).

    Attributes:
        policy: a TensorDictModule ``"pixels" -> "action"`` for TorchRL collectors (noise
            off under ``ExplorationType.DETERMINISTIC``).
    """

    uses_pixels = True

    def __init__(self, pixel_shape, action_spec, config: DrQv2Config | None = None):
        super().__init__()
        self.config = cfg = config or DrQv2Config()
        self.n_step = cfg.n_step
        H, W, C = pixel_shape[-3:]
        if H != W:
            raise ValueError(f"DrQv2Agent expects square frames, got {H}x{W}")
        act_dim = int(action_spec.shape[-1])
        self.encoder = _Encoder(C, H, cfg.channels)
        self.actor = _Actor(self.encoder.out_dim, act_dim, cfg)
        self.critic = _Critic(self.encoder.out_dim, act_dim, cfg)
        self.critic_target = _Critic(self.encoder.out_dim, act_dim, cfg)
        self.critic_target.load_state_dict(self.critic.state_dict())
        self.critic_target.requires_grad_(False)
        self.register_buffer("step", torch.zeros((), dtype=torch.long))
        self.policy = TensorDictModule(_Policy(self), in_keys=["pixels"], out_keys=["action"])
        self.opt_encoder = torch.optim.Adam(self.encoder.parameters(), lr=cfg.lr)
        self.opt_actor = torch.optim.Adam(self.actor.parameters(), lr=cfg.lr)
        self.opt_critic = torch.optim.Adam(self.critic.parameters(), lr=cfg.lr)
        self._optims = {"encoder": self.opt_encoder, "actor": self.opt_actor,
                        "critic": self.opt_critic}

    def set_step(self, step: int) -> None:
        """Env steps so far (drives the exploration noise schedule)."""
        self.step.fill_(int(step))

    def std(self) -> float:
        cfg = self.config
        frac = min(1.0, float(self.step) / max(cfg.std_steps, 1))
        return cfg.std_start + frac * (cfg.std_end - cfg.std_start)

    def _pixels(self, td: TensorDictBase, key) -> torch.Tensor:
        return random_shift(td.get(key).permute(0, 3, 1, 2).float(), self.config.pad)

    def update(self, batch: TensorDictBase) -> dict[str, float]:
        """One critic (and encoder) step then one actor step on n-step transitions."""
        cfg = self.config
        h = self.encoder(self._pixels(batch, "pixels"))
        with torch.no_grad():
            h_next = self.encoder(self._pixels(batch, ("next", "pixels")))
            mu = self.actor(h_next)
            noise = (torch.randn_like(mu) * self.std()).clamp(-cfg.std_clip, cfg.std_clip)
            a_next = (mu + noise).clamp(-1.0, 1.0)
            tq1, tq2 = self.critic_target(h_next, a_next)
            reward = batch.get(("next", "reward")).reshape(-1, 1)
            steps = batch.get("steps_to_next_obs", None)
            steps = torch.ones_like(reward) if steps is None else steps.reshape(-1, 1).float()
            notdone = 1.0 - batch.get(("next", "terminated")).reshape(-1, 1).float()
            target = reward + notdone * cfg.gamma ** steps * torch.min(tq1, tq2)
        q1, q2 = self.critic(h, batch.get("action"))
        critic_loss = F.mse_loss(q1, target) + F.mse_loss(q2, target)
        self.opt_encoder.zero_grad(set_to_none=True)
        self.opt_critic.zero_grad(set_to_none=True)
        critic_loss.backward()
        self.opt_critic.step()
        self.opt_encoder.step()

        h = h.detach()  # the encoder learns from the critic only
        mu = self.actor(h)
        noise = (torch.randn_like(mu) * self.std()).clamp(-cfg.std_clip, cfg.std_clip)
        a = (mu + noise).clamp(-1.0, 1.0)
        for p in self.critic.parameters():
            p.requires_grad_(False)
        aq1, aq2 = self.critic(h, a)
        for p in self.critic.parameters():
            p.requires_grad_(True)
        actor_loss = -torch.min(aq1, aq2).mean()
        self.opt_actor.zero_grad(set_to_none=True)
        actor_loss.backward()
        self.opt_actor.step()

        with torch.no_grad():
            for p, tp in zip(self.critic.parameters(), self.critic_target.parameters(),
                             strict=True):
                tp.lerp_(p, cfg.target_tau)
        self._last_q = float(torch.max(q1.detach().abs().max(), q2.detach().abs().max()))
        return {"loss_actor": float(actor_loss.detach()),
                "loss_qvalue": float(critic_loss.detach()), "alpha": self.std()}

    def q_abs(self, batch: TensorDictBase) -> float:
        """The largest |Q| seen in the last update's batch."""
        return getattr(self, "_last_q", 0.0)

    def optim_state_dict(self) -> dict[str, Any]:
        return {k: o.state_dict() for k, o in self._optims.items()}

    def load_optim_state_dict(self, state: dict[str, Any]) -> None:
        for k, o in self._optims.items():
            o.load_state_dict(state[k])
