"""State SAC from TorchRL parts: ProbabilisticActor + TanhNormal, MLP critics, SACLoss,
SoftUpdate.

The defaults follow the paper's policy settings where SAC has the same knob (discount 0.9,
batch 512, learning rate 1e-4, hidden 1024, an update every other step, 2000 random steps);
:data:`FAST_SAC` is the smaller configuration measured to learn Metaworld's easy tasks from
states in ~30k steps on a CPU.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from tensordict import TensorDictBase
from tensordict.nn import InteractionType, NormalParamExtractor, TensorDictModule
from torch import nn
from torchrl.modules import MLP, ProbabilisticActor, TanhNormal, ValueOperator
from torchrl.objectives import SACLoss, SoftUpdate

from orca_torch.agents.common import Agent

__all__ = ["SACConfig", "SACAgent", "FAST_SAC"]


@dataclass(frozen=True)
class SACConfig:
    """Hyperparameters of :class:`SACAgent`.

    Attributes:
        hidden: width of the actor's and the critics' hidden layers.
        depth: number of hidden layers.
        lr: Adam learning rate of actor, critics and temperature.
        gamma: discount.
        batch_size: transitions per update.
        target_tau: Polyak rate of the target critics (SoftUpdate's ``tau``).
        alpha_init: initial entropy temperature.
        update_every: env steps per gradient update (2: every other step).
        random_steps: first env steps taken with uniformly random actions.
        buffer_size: replay capacity in transitions.
    """

    hidden: int = 1024
    depth: int = 2
    lr: float = 1e-4
    gamma: float = 0.9
    batch_size: int = 512
    target_tau: float = 0.01
    alpha_init: float = 1.0
    update_every: int = 2
    random_steps: int = 2000
    buffer_size: int = 1_000_000


FAST_SAC = SACConfig(hidden=256, lr=3e-4, batch_size=256, target_tau=0.005, update_every=1,
                     alpha_init=0.1)


class SACAgent(Agent):
    """Soft actor-critic over a flat ``"observation"``.

    Args:
        obs_dim: size of the observation vector.
        action_spec: the env's (bounded) action spec.
        config: hyperparameters (default: :class:`SACConfig`).
        obs_key: the observation entry.

    Attributes:
        policy: the stochastic actor (samples under ``ExplorationType.RANDOM``, the mode
            under ``DETERMINISTIC``), a TensorDictModule for TorchRL collectors.
        loss: the ``SACLoss``; ``update(batch)`` takes one gradient step of all its parts.
    """

    uses_pixels = False
    n_step = 1

    def __init__(self, obs_dim: int, action_spec, config: SACConfig | None = None, *,
                 obs_key: str = "observation"):
        super().__init__()
        self.config = config = config or SACConfig()
        act_dim = int(action_spec.shape[-1])
        cells = [config.hidden] * config.depth
        actor_net = nn.Sequential(
            MLP(in_features=obs_dim, out_features=2 * act_dim, num_cells=cells,
                activation_class=nn.ReLU),
            NormalParamExtractor(scale_mapping="biased_softplus_1.0", scale_lb=1e-4),
        )
        self.policy = ProbabilisticActor(
            TensorDictModule(actor_net, in_keys=[obs_key], out_keys=["loc", "scale"]),
            in_keys=["loc", "scale"],
            spec=action_spec,
            distribution_class=TanhNormal,
            distribution_kwargs={"low": action_spec.space.low, "high": action_spec.space.high},
            default_interaction_type=InteractionType.RANDOM,
            return_log_prob=False,
        )
        qnet = ValueOperator(
            MLP(in_features=obs_dim + act_dim, out_features=1, num_cells=cells,
                activation_class=nn.ReLU),
            in_keys=[obs_key, "action"],
        )
        self.loss = SACLoss(
            self.policy, qnet, num_qvalue_nets=2, loss_function="l2",
            alpha_init=config.alpha_init, action_spec=action_spec, delay_qvalue=True,
        )
        self.loss.make_value_estimator(gamma=config.gamma)
        _ = self.loss.target_entropy  # created lazily: make it part of the state dict now
        self.target_updater = SoftUpdate(self.loss, tau=config.target_tau)
        self.opt_actor = torch.optim.Adam(
            list(self.loss.actor_network_params.flatten_keys().values()), lr=config.lr)
        self.opt_critic = torch.optim.Adam(
            list(self.loss.qvalue_network_params.flatten_keys().values()), lr=config.lr)
        self.opt_alpha = torch.optim.Adam([self.loss.log_alpha], lr=config.lr)
        self.optimizers = {"actor": self.opt_actor, "critic": self.opt_critic,
                           "alpha": self.opt_alpha}

    def update(self, batch: TensorDictBase) -> dict[str, float]:
        """One gradient step on ``batch`` (transitions with ``("next", "reward")``).

        Returns:
            Detached scalars: ``loss_actor``, ``loss_qvalue``, ``loss_alpha``, ``alpha``
            (see :meth:`q_abs` for value sanity checks).
        """
        out = self.loss(batch)
        total = out["loss_actor"] + out["loss_qvalue"] + out["loss_alpha"]
        for opt in self.optimizers.values():
            opt.zero_grad(set_to_none=True)
        total.backward()
        for opt in self.optimizers.values():
            opt.step()
        self.target_updater.step()
        stats = {k: float(out[k].detach()) for k in ("loss_actor", "loss_qvalue", "loss_alpha",
                                                       "alpha")}
        return stats

    @torch.no_grad()
    def q_abs(self, batch: TensorDictBase) -> float:
        """The largest |Q| of the first critic on ``batch``'s actions (for sanity checks)."""
        params = self.loss.qvalue_network_params[0]
        with params.to_module(self.loss.qvalue_network):
            q = self.loss.qvalue_network(batch.select(*self.loss.qvalue_network.in_keys).clone())
        return float(q["state_action_value"].abs().max())
