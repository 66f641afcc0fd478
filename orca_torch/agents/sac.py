"""State SAC from TorchRL parts: ProbabilisticActor + TanhNormal, MLP critics, SACLoss,
SoftUpdate.

The defaults follow the paper's policy settings where SAC has the same knob (discount 0.9,
batch 512, learning rate 1e-4, hidden 1024, an update every other step, 2000 random steps);
:data:`FAST_SAC` is a smaller configuration that learns Metaworld's easy tasks from states
on a CPU (README's Training section: its runs and their times).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from tensordict import TensorDictBase
from tensordict.nn import InteractionType, NormalParamExtractor, TensorDictModule
from torch import nn
from torchrl.modules import MLP, ProbabilisticActor, TanhNormal, ValueOperator
from torchrl.modules.distributions.utils import safetanh_noeps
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


# the optimisers of a SACAgent's checkpoints before they became one Adam's groups, in order
_OLD_OPTIMIZERS = ("actor", "critic", "alpha")


def _merge_optimizer_states(states: list[dict]) -> dict:
    """One optimiser ``state_dict`` whose param groups are those of ``states`` in turn (the
    parameters renumbered after the groups before them)."""
    groups, merged, offset = [], {}, 0
    for sd in states:
        index = {}
        for group in sd["param_groups"]:
            for p in group["params"]:
                index[p] = offset + len(index)
            groups.append({**group, "params": [index[p] for p in group["params"]]})
        merged.update({index[p]: s for p, s in sd["state"].items()})
        offset += len(index)
    return {"state": merged, "param_groups": groups}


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
        loss: the ``SACLoss``: it holds the parameters (the critics stacked on a leading
            dimension of 2), the target critics, ``log_alpha`` and the target entropy.
            :meth:`update` computes the same losses as ``loss(batch)`` with plain tensor ops
            on these parameters (twin critics as one batched matmul a layer) and steps the
            fused Adam; :meth:`update_sacloss` is the same step through ``SACLoss`` itself.
        optimizer: one Adam, a parameter group each for the actor, the critics and
            ``log_alpha`` (``optimizers["sac"]``, what checkpoints hold).
    """

    uses_pixels = False
    config_class = SACConfig
    fast_config = FAST_SAC
    n_step = 1

    def __init__(self, obs_dim: int, action_spec, config: SACConfig | None = None, *,
                 obs_key: str = "observation"):
        super().__init__()
        self.config = config = config or SACConfig()
        self.obs_key = obs_key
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
        self._scale_map = actor_net[1]
        # One Adam with a parameter group each for the actor, the critics and the
        # temperature: Adam is per parameter, so this is the three Adams of earlier versions
        # bit for bit, in one step() (one pass of Optimizer.step's Python per update instead
        # of three). fused: Adam's arithmetic in one kernel (the same update as the default
        # for-loop Adam to float rounding, and faster on CPU: README's SAC update timings).
        self.optimizer = torch.optim.Adam(
            [{"params": list(self.loss.actor_network_params.flatten_keys().values())},
             {"params": list(self.loss.qvalue_network_params.flatten_keys().values())},
             {"params": [self.loss.log_alpha]}], lr=config.lr, fused=True)
        self.optimizers = {"sac": self.optimizer}

    def load_optim_state_dict(self, state) -> None:
        """Restores :meth:`optim_state_dict`, also as saved by earlier versions (three Adams,
        ``"actor"``, ``"critic"`` and ``"alpha"``: they become this Adam's three groups)."""
        if set(state) == set(_OLD_OPTIMIZERS):
            state = {"sac": _merge_optimizer_states([state[k] for k in _OLD_OPTIMIZERS])}
        super().load_optim_state_dict(state)

    def _layers(self, params) -> list[tuple[torch.Tensor, torch.Tensor]]:
        """(weight, bias) of each Linear of an MLP's parameters, in order (the Parameters the
        optimisers hold)."""
        flat = params.flatten_keys()
        names = sorted({k.rsplit(".", 1)[0] for k in flat.keys()},
                       key=lambda n: int(n.rsplit(".", 1)[1]))
        return [(flat[f"{n}.weight"], flat[f"{n}.bias"]) for n in names]

    def _actor(self, layers, obs):
        """A reparameterised TanhNormal action and its log-probability, as ``SACLoss`` draws
        them (``rsample_and_log_prob``: the Normal scored at its own pre-tanh sample)."""
        h = obs
        for i, (w, b) in enumerate(layers):
            h = F.linear(h, w, b)
            if i < len(layers) - 1:
                h = torch.relu_(h)  # in place: linear saves its input, not its output
        loc, scale = h.chunk(2, -1)
        scale = self._scale_map.scale_mapping(scale).clamp_min(self._scale_map.scale_lb)
        x = loc + torch.empty_like(loc).normal_() * scale
        action = safetanh_noeps(x)
        log_prob = (-((x - loc) ** 2) / (2 * scale ** 2) - scale.log()
                    - math.log(math.sqrt(2 * math.pi))).sum(-1)
        log_prob = log_prob - (2.0 * (math.log(2.0) - x - F.softplus(-2.0 * x))).sum(-1)
        return action, log_prob

    @staticmethod
    def _critics(layers, obs, action, detach: bool = False):
        """Both critics at once on the same inputs: ``(2, B, 1)``."""
        x = torch.cat([obs, action], -1)
        h = x.expand(2, *x.shape)
        for i, (w, b) in enumerate(layers):
            if detach:
                w, b = w.detach(), b.detach()
            h = torch.baddbmm(b.unsqueeze(1), h, w.transpose(1, 2))
            if i < len(layers) - 1:
                h = torch.relu_(h)  # in place (one buffer less a layer): the same values
        return h

    def _param_lists(self):
        """The actor's, the critics' and the target critics' (weight, bias) lists, cached
        (``load_state_dict`` copies into these tensors; moving the module drops the cache)."""
        cached = self.__dict__.get("_plists")
        if cached is None:
            L = self.loss
            cached = self.__dict__["_plists"] = (
                self._layers(L.actor_network_params), self._layers(L.qvalue_network_params),
                self._layers(L.target_qvalue_network_params))
        return cached

    def _apply(self, fn, *args, **kwargs):
        self.__dict__.pop("_plists", None)
        return super()._apply(fn, *args, **kwargs)

    def losses(self, batch: TensorDictBase) -> dict[str, torch.Tensor]:
        """``SACLoss``'s ``loss_actor``, ``loss_qvalue``, ``loss_alpha`` and ``alpha`` on
        ``batch`` (the same definitions, the same noise draws in the same order: the next
        actions first, then the current ones) with plain tensor ops."""
        L = self.loss
        actor, critic, target_critic = self._param_lists()
        obs, act = batch.get(self.obs_key), batch.get("action")
        nxt = batch.get("next")
        alpha = L.log_alpha.detach().exp()
        with torch.no_grad():
            next_action, next_log_prob = self._actor(actor, nxt.get(self.obs_key))
            q_next = self._critics(target_critic, nxt.get(self.obs_key), next_action)
            next_value = (q_next - alpha * next_log_prob.unsqueeze(-1)).min(0)[0]
            terminated = nxt.get("terminated", None)
            if terminated is None:
                terminated = nxt.get("done")
            target = (nxt.get("reward") + L.value_estimator.gamma * (~terminated).int()
                      * next_value).squeeze(-1)
        pred = self._critics(critic, obs, act).squeeze(-1)
        loss_q = F.mse_loss(pred, target.expand_as(pred), reduction="none").sum(0).mean()
        action, log_prob = self._actor(actor, obs)
        min_q = self._critics(critic, obs, action, detach=True).min(0)[0].squeeze(-1)
        loss_actor = (alpha * log_prob - min_q).mean()
        loss_alpha = (-L.log_alpha * (log_prob.detach() + L.target_entropy)).mean()
        return {"loss_actor": loss_actor, "loss_qvalue": loss_q, "loss_alpha": loss_alpha,
                "alpha": alpha}

    def _step(self, out, fast: bool = True) -> dict[str, float]:
        total = out["loss_actor"] + out["loss_qvalue"] + out["loss_alpha"]
        for opt in self.optimizers.values():
            opt.zero_grad(set_to_none=True)
        total.backward()
        for opt in self.optimizers.values():
            opt.step()
        if fast:  # SoftUpdate's lerp_(source, 1 - eps) on every target tensor, in one call
            _, critic, target_critic = self._param_lists()
            with torch.no_grad():
                torch._foreach_lerp_([t for wb in target_critic for t in wb],
                                     [p for wb in critic for p in wb],
                                     1 - self.target_updater.eps)
        else:
            self.target_updater.step()
        return {k: float(out[k].detach()) for k in ("loss_actor", "loss_qvalue", "loss_alpha",
                                                     "alpha")}

    def update(self, batch: TensorDictBase) -> dict[str, float]:
        """One gradient step on ``batch`` (transitions with ``("next", "reward")``).

        Returns:
            Detached scalars: ``loss_actor``, ``loss_qvalue``, ``loss_alpha``, ``alpha``
            (see :meth:`q_abs` for value sanity checks).
        """
        return self._step(self.losses(batch))

    def update_sacloss(self, batch: TensorDictBase) -> dict[str, float]:
        """:meth:`update` through TorchRL's ``SACLoss`` (the same step to float rounding,
        slower: kept as the reference)."""
        return self._step(self.loss(batch), fast=False)

    @torch.no_grad()
    def q_abs(self, batch: TensorDictBase) -> float:
        """The largest |Q| of the first critic on ``batch``'s actions (for sanity checks)."""
        params = self.loss.qvalue_network_params[0]
        with params.to_module(self.loss.qvalue_network):
            q = self.loss.qvalue_network(batch.select(*self.loss.qvalue_network.in_keys).clone())
        return float(q["state_action_value"].abs().max())
