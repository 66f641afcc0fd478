"""GAIfO: a learned reward, a discriminator of state transitions (Torabi et al. 2019).

Generative adversarial imitation from observation trains a discriminator
``D(s, s') = sigmoid(l(s, s'))`` with binary cross-entropy to tell the demo's consecutive
states (label 1, "expert") from the learner's transitions (label 0)::

    loss = -E_demo[log D(s, s')] - E_learner[log(1 - D(s, s'))]   (+ a gradient penalty)

alternating with the policy's updates, and rewards a learner transition with a function of
``D``. Unlike the sequence rewards of :mod:`orca_torch.rewards`, the reward keeps changing
as ``D`` learns, so :class:`GAIfORewardTransform` computes it when a batch is *sampled*
from the replay buffer; the stored reward is never overwritten.

The discriminator step is TorchRL's :class:`~torchrl.objectives.GAILLoss`, which fits
GAIfO once its "action" keys are pointed at the *next* state: ``GAILLoss`` scores
``(observation, action)`` pairs, GAIfO scores ``(s, s')`` pairs. What that loss imposes,
and how this module meets it:

- it applies ``BCELoss`` to *probabilities*, so the discriminator network here ends in a
  sigmoid (key ``"d_prob"``) while its logit (``"d_logit"``) is kept for the reward, which
  is computed from the logit (``softplus`` / identity), finite where ``D`` rounds to 0 or 1;
- it splits one batch into equal expert and learner halves, so every update draws as many
  demo pairs (uniformly, with replacement) as the learner batch holds;
- its labels are float32, so the discriminator runs in float32;
- its optional gradient penalty (``grad_penalty=lambda > 0``) mixes learner and demo inputs
  with an independent uniform weight per entry and adds ``lambda (||dD/dx|| - 1)^2`` on the
  probability output (WGAN-GP's two-sided form). It bounds D's slope, so its weight
  depends on how far apart demo and learner inputs are: on inputs a small step apart (the
  tests' direction-of-motion problem, steps of ~0.1 standardised units) a weight up to 1
  still lets D separate them, while a weight of 10 keeps it little above chance.

Inputs go through ``features`` (a fixed callable on states, e.g.
``StateEncoder(slice(0, S))`` of :mod:`orca_torch.encoders` to drop the elapsed-time entry
that orca_torch's envs append) and, by default, a standardisation
with the demo's mean and standard deviation (buffers), before the discriminator.

Every state it is given is checked first (a float tensor of the demos' width; with
:func:`~orca_torch.functional.value_checks` on, the default, finite in the entries the
discriminator sees): a NaN or inf state is a ``ValueError`` naming the key and its first bad
index, raised before anything changes. :meth:`GAIfOReward.update` also refuses to step on a
non-finite output, loss or gradient (:class:`~orca_torch.rewards.RewardSanityError`, with
the value checks on or off): the parameters and the Adam state stay as they were, so one bad
batch can never turn every later reward NaN.

GAIfO needs one-step transitions ``(s_t, s_{t+1})`` and rewards that are recomputed at
sampling: it works with one-step agents (state SAC). An n-step return
(``MultiStepTransform``) is summed when the data is *stored*, from rewards GAIfO only
knows later, and it moves ``("next", "observation")`` ``n`` steps ahead; the transform
refuses it.

Example:
    >>> import torch
    >>> from tensordict import TensorDict
    >>> demo = torch.linspace(0, 1, 20)[:, None].repeat(1, 3)  # (N=20, S=3) demo states
    >>> reward = GAIfOReward(demo, hidden=(16,))
    >>> batch = TensorDict({"observation": torch.randn(8, 3),
    ...                     "next": {"observation": torch.randn(8, 3)}}, [8])
    >>> stats = reward.update(batch)  # one discriminator step
    >>> sorted(stats)[:3]
    ['accuracy', 'd_demo', 'd_learner']
    >>> reward(batch)["next", "reward"].shape
    torch.Size([8, 1])
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from typing import Any

import torch
import torch.nn.functional as F
from tensordict import NestedKey, TensorDict, TensorDictBase
from tensordict.nn import TensorDictModule, TensorDictSequential
from tensordict.utils import unravel_key
from torch import Tensor, nn
from torchrl.envs import EnvBase
from torchrl.envs.transforms import Compose, MultiStepTransform, Transform
from torchrl.objectives import GAILLoss

from orca_torch.functional import value_checks_enabled
from orca_torch.functional.utils import describe
from orca_torch.rewards import RewardSanityError, demo_tensors

__all__ = ["GAIfOReward", "GAIfORewardTransform", "GAIFO_REWARDS"]

#: Reward of a learner transition as a function of the discriminator's logit
#: ``l = log D - log(1 - D)``; each is increasing in ``D``.
GAIFO_REWARDS: dict[str, str] = {
    "gail": "-log(1 - D) = softplus(l) >= 0 (default)",
    "airl": "log D - log(1 - D) = l",
    "log_d": "log D = -softplus(-l) <= 0",
}

# internal keys of the TensorDict handed to GAILLoss (its "action" is the next state)
_S, _S_NEXT, _L_S, _L_S_NEXT = "s", "s_next", "learner_s", "learner_s_next"
_LOGIT, _PROB = "d_logit", "d_prob"




class _PairMLP(nn.Module):
    """``(s, s') -> logit``: an MLP on the concatenated pair (the discriminator's body)."""

    def __init__(self, dim: int, hidden: Sequence[int], activation: type[nn.Module]) -> None:
        super().__init__()
        layers: list[nn.Module] = []
        width = 2 * dim
        for h in hidden:
            layers += [nn.Linear(width, h), activation()]
            width = h
        layers.append(nn.Linear(width, 1))
        self.net = nn.Sequential(*layers)

    def forward(self, s: Tensor, s_next: Tensor) -> Tensor:
        return self.net(torch.cat([s, s_next], dim=-1))


def _demo_list(demos: Any, demo_key: NestedKey) -> list[Tensor]:
    out = demo_tensors(demos, demo_key, "(N, S) of demo states")
    for i, d in enumerate(out):
        if d.dim() != 2 or not d.is_floating_point():
            raise ValueError(
                f"demo {i} must be float states of shape (N, S), got {describe(d)}."
            )
        if d.shape[0] < 2:
            raise ValueError(
                f"demo {i} has {d.shape[0]} state(s); GAIfO needs at least 2 consecutive states "
                f"(one transition) per demo."
            )
        if not bool(torch.isfinite(d).all()):
            raise ValueError(f"demo {i} holds NaN or inf states.")
    widths = {d.shape[1] for d in out}
    if len(widths) > 1:
        raise ValueError(
            f"all demos must have the same state width S, got {sorted(widths)}; demos may "
            f"differ in length only."
        )
    return out


def _check_finite_inputs(out: Tensor, states: Tensor, what: str) -> None:
    """Raises when the discriminator's inputs ``out`` (``(..., F)``, from ``states``
    ``(..., S)``) are not all finite, naming the first bad index and the cause."""
    finite = torch.isfinite(out)
    if bool(finite.all()):
        return
    row = tuple(torch.nonzero(~finite.all(-1))[0].tolist())  # leading index of the first
    raw = states[row] if row else states
    raw_bad = ~torch.isfinite(raw)
    if bool(raw_bad.any()):
        entry = int(torch.nonzero(raw_bad.reshape(-1))[0])
        kind = "NaN" if bool(torch.isnan(raw).any()) else "inf"
        cause = (f"{kind} at state index {row + (entry,)} of {describe(states)}")
        fix = ("Fix the env or transform that produced it, or end the episode / drop such "
               "transitions before they reach the replay buffer or the reward.")
    else:
        cause = (f"finite states at index {row} of {describe(states)} whose features are not "
                 f"finite in float32 (too large for float32, or the features map gives NaN)")
        fix = "Rescale the states or fix the features map."
    raise ValueError(
        f"{what} must be finite (a single NaN or inf state would make every later GAIfO "
        f"reward NaN), got {cause}. {fix} Nothing was changed."
    )


class GAIfOReward(nn.Module):
    """The GAIfO discriminator and its reward, with its own :meth:`update`.

    Built from demo states, it holds their consecutive pairs ``(s_i, s_{i+1})`` as buffers
    (ragged demos are fine: pairs never straddle two demos), the feature map, the
    standardisation, the discriminator and its optimiser.

    - :meth:`update` takes a learner batch (sampled from the replay buffer, with
      ``obs_key`` and ``next_obs_key``), draws as many demo pairs, and makes one Adam step
      on the discriminator's BCE loss (:class:`~torchrl.objectives.GAILLoss`).
    - :meth:`forward` writes ``scale * r(D(s, s'))`` at ``out_key`` (``("next", "reward")``),
      shape ``(*batch, 1)``, keeping the reward found there at ``env_reward_key`` the first
      time; :meth:`compute` is the same on tensors.

    ``state_dict()`` holds everything needed to continue: demo pairs, standardisation,
    discriminator weights, and (as the module's extra state) the Adam state and the update
    count, so one ``torch.save(reward.state_dict())`` / ``load_state_dict`` pair checkpoints
    and resumes the discriminator. The optimiser is created at the first update (or at
    load), after any ``.to(device)``.

    Args:
        demos: demo states, one ``(N, S)`` float tensor or a list of them (lengths may
            differ), or Demo TensorDicts read at ``demo_key``.
        features: a fixed map applied to demo and learner states before the
            discriminator, ``(..., S) -> (..., F)`` (an ``nn.Module`` such as
            :class:`~orca_torch.encoders.StateEncoder` to keep the module picklable).
            Default: identity. It is
            run without gradients and not trained.
        hidden: hidden widths of the discriminator MLP on ``[f(s), f(s')]``. Default
            ``(256, 256)``.
        activation: the MLP's activation class. Default ``nn.Tanh``.
        lr: Adam learning rate. Default ``3e-4``.
        weight_decay: Adam weight decay. Default 0.
        grad_penalty: ``GAILLoss``'s gradient-penalty weight; 0 (default) turns it off.
        reward: the reward of ``D`` (see :data:`GAIFO_REWARDS`): ``"gail"``
            (``-log(1 - D)``, default), ``"airl"`` (``log D - log(1 - D)``) or ``"log_d"``
            (``log D``).
        scale: a factor on the reward. Default 1.
        normalize: standardise features with the demo's mean and standard deviation
            (``(f - mean) / (std + normalize_eps)``). Default True.
        normalize_eps: added to the standard deviation; it keeps entries the demo holds
            constant (objects it never moves) at a sane scale. Default ``1e-2``.
        demo_key: the key of the states in Demo TensorDicts. Default ``"state"``.
        obs_key: the learner's state. Default ``"observation"``.
        next_obs_key: the learner's next state. Default ``("next", "observation")``.
        out_key: where :meth:`forward` writes the reward. Default ``("next", "reward")``.
        env_reward_key: where the reward found at ``out_key`` is kept, once (an existing
            entry is never overwritten); None drops it. Default ``("next", "env_reward")``.

    Example:
        >>> demo = torch.linspace(0, 1, 20)[:, None].repeat(1, 3)  # (N, S)
        >>> reward = GAIfOReward(demo, hidden=(16,), reward="airl")
        >>> reward.compute(demo[:-1], demo[1:]).shape  # (N - 1,) rewards of the demo's pairs
        torch.Size([19])
    """

    def __init__(
        self,
        demos: Tensor | TensorDictBase | Sequence[Tensor | TensorDictBase],
        *,
        features: Callable[[Tensor], Tensor] | None = None,
        hidden: Sequence[int] = (256, 256),
        activation: type[nn.Module] = nn.Tanh,
        lr: float = 3e-4,
        weight_decay: float = 0.0,
        grad_penalty: float = 0.0,
        reward: str = "gail",
        scale: float = 1.0,
        normalize: bool = True,
        normalize_eps: float = 1e-2,
        demo_key: NestedKey = "state",
        obs_key: NestedKey = "observation",
        next_obs_key: NestedKey = ("next", "observation"),
        out_key: NestedKey = ("next", "reward"),
        env_reward_key: NestedKey | None = ("next", "env_reward"),
    ) -> None:
        super().__init__()
        if reward not in GAIFO_REWARDS:
            raise ValueError(
                f"unknown GAIfO reward {reward!r}; choose one of {sorted(GAIFO_REWARDS)} "
                f"({'; '.join(f'{k}: {v}' for k, v in GAIFO_REWARDS.items())})."
            )
        if features is not None and not callable(features):
            raise TypeError(f"features must be callable or None, got {type(features).__name__}.")
        for name, value in (("lr", lr), ("normalize_eps", normalize_eps)):
            if not (isinstance(value, (int, float)) and value > 0 and math.isfinite(value)):
                raise ValueError(f"{name} must be a positive number, got {value!r}.")
        for name, value in (("grad_penalty", grad_penalty), ("weight_decay", weight_decay)):
            if not (isinstance(value, (int, float)) and value >= 0 and math.isfinite(value)):
                raise ValueError(f"{name} must be a number >= 0, got {value!r}.")
        if not (isinstance(scale, (int, float)) and math.isfinite(scale)):
            raise ValueError(f"scale must be a finite number, got {scale!r}.")
        hidden = tuple(hidden)
        if not all(isinstance(h, int) and h > 0 for h in hidden):
            raise ValueError(f"hidden must be positive ints, got {hidden!r}.")

        self.reward_type = reward
        self.scale = float(scale)
        self.lr, self.weight_decay = float(lr), float(weight_decay)
        self.grad_penalty = float(grad_penalty)
        self.normalize, self.normalize_eps = bool(normalize), float(normalize_eps)
        self.features = features
        self.obs_key = unravel_key(obs_key)
        self.next_obs_key = unravel_key(next_obs_key)
        self.out_key = unravel_key(out_key)
        self.env_reward_key = None if env_reward_key is None else unravel_key(env_reward_key)

        demo_list = _demo_list(demos, demo_key)
        self.state_dim = int(demo_list[0].shape[1])
        states = [d.detach().to(torch.float32) for d in demo_list]
        self.register_buffer("demo_s", torch.cat([d[:-1] for d in states]))  # (P, S)
        self.register_buffer("demo_s_next", torch.cat([d[1:] for d in states]))  # (P, S)
        self.demo_lengths = tuple(int(d.shape[0]) for d in states)
        with torch.no_grad():
            feats = self._raw_features(torch.cat(states), "the demo states")  # (sum N, F)
        self.feature_dim = int(feats.shape[-1])
        mean = feats.mean(0) if self.normalize else torch.zeros(self.feature_dim)
        std = (
            feats.std(0, unbiased=False) + self.normalize_eps
            if self.normalize
            else torch.ones(self.feature_dim)
        )
        self.register_buffer("feature_mean", mean)  # (F,)
        self.register_buffer("feature_std", std)  # (F,)

        body = TensorDictModule(
            _PairMLP(self.feature_dim, hidden, activation), in_keys=[_S, _S_NEXT],
            out_keys=[_LOGIT],
        )
        prob = TensorDictModule(torch.sigmoid, in_keys=[_LOGIT], out_keys=[_PROB])
        self.loss_module = GAILLoss(
            TensorDictSequential(body, prob),
            use_grad_penalty=self.grad_penalty > 0,
            gp_lambda=self.grad_penalty,
        )
        self.loss_module.set_keys(
            expert_observation=_S,
            expert_action=_S_NEXT,
            collector_observation=_L_S,
            collector_action=_L_S_NEXT,
            discriminator_pred=_PROB,
        )
        self._optim: torch.optim.Optimizer | None = None
        self._pending_optim_state: dict | None = None
        self.num_updates = 0

    # ------------------------------------------------------------------ features
    def _raw_features(self, states: Tensor, what: str) -> Tensor:
        if self.features is None:
            return states
        out = self.features(states)
        if not isinstance(out, Tensor) or out.shape[:-1] != states.shape[:-1]:
            got = describe(out) if isinstance(out, Tensor) else type(out).__name__
            raise ValueError(
                f"features must map states (..., S) to (..., F) keeping the leading dims; on "
                f"{what} {describe(states)} it returned {got}."
            )
        return out

    def _features(self, states: Tensor, what: str) -> Tensor:
        """Checked, featurised, standardised float32 inputs ``(..., F)``.

        Structural checks (a float tensor of at least one dim, the demos' width) always run;
        the value check (every input the discriminator sees is finite) follows
        :func:`~orca_torch.functional.value_checks`.
        """
        if not isinstance(states, Tensor):
            raise TypeError(f"{what} must be a torch.Tensor, got {type(states).__name__}.")
        if not states.is_floating_point():
            raise TypeError(
                f"{what} must be floating-point states (..., S), got {describe(states)}. "
                f"Convert them first, e.g. states.float()."
            )
        if states.dim() < 1:
            raise ValueError(f"{what} must be float states (..., S), got {describe(states)}.")
        with torch.no_grad():
            f = self._raw_features(states.to(self.feature_mean.device, torch.float32), what)
        if f.shape[-1] != self.feature_dim:
            raw = (
                f"{what} have {states.shape[-1]} entries per state, the demos {self.state_dim}"
                if self.features is None
                else f"features give {f.shape[-1]} entries for {what} ({describe(states)}) "
                f"but {self.feature_dim} for the demos ({self.state_dim} entries per state)"
            )
            raise ValueError(
                f"state width mismatch: {raw}. Pass learner states like the demo's, or a "
                f"features map (e.g. StateEncoder(slice(0, {self.state_dim})) to drop a time "
                f"entry)."
            )
        out = ((f - self.feature_mean) / self.feature_std).to(torch.float32)
        if value_checks_enabled():
            _check_finite_inputs(out, states, what)
        return out

    def _logits(self, s: Tensor, s_next: Tensor) -> Tensor:
        loss = self.loss_module
        td = TensorDict({_S: s, _S_NEXT: s_next}, batch_size=s.shape[:-1])
        with loss.discriminator_network_params.to_module(loss.discriminator_network):
            return loss.discriminator_network(td).get(_LOGIT)[..., 0]

    def _pairs(self, td: TensorDictBase, where: str) -> tuple[Tensor, Tensor]:
        if not isinstance(td, TensorDictBase):
            raise TypeError(f"{where} takes a TensorDict, got {type(td).__name__}.")
        keys = td.keys(include_nested=True)
        missing = [k for k in (self.obs_key, self.next_obs_key) if k not in keys]
        if missing:
            have = sorted(str(k) for k in td.keys(include_nested=True, leaves_only=True))
            raise KeyError(
                f"{where}: the TensorDict has no learner states at {missing}; its keys are "
                f"{have}. Set obs_key / next_obs_key to where the states are."
            )
        s, s_next = td.get(self.obs_key), td.get(self.next_obs_key)
        for key, x in ((self.obs_key, s), (self.next_obs_key, s_next)):
            if not isinstance(x, Tensor):
                raise TypeError(
                    f"{where}: the learner states at {key!r} must be a tensor, got "
                    f"{type(x).__name__}."
                )
        if s.shape != s_next.shape:
            raise ValueError(
                f"{where}: {self.obs_key!r} is {describe(s)} but {self.next_obs_key!r} is "
                f"{describe(s_next)}; they must match."
            )
        return s, s_next

    # ------------------------------------------------------------------ reward
    def discriminator_logits(self, obs: Tensor, next_obs: Tensor) -> Tensor:
        """The discriminator's logit ``log D - log(1 - D)`` of transitions, no gradients.

        Args:
            obs: ``(..., S)`` finite float states (NaN or inf is a ``ValueError`` naming the
                first bad index, unless :func:`~orca_torch.functional.value_checks` is off).
            next_obs: ``(..., S)`` next states, likewise.

        Returns:
            ``(...)`` logits; ``torch.sigmoid`` of them is ``D``.
        """
        return self._checked_logits(obs, next_obs, "obs", "next_obs")

    def _checked_logits(self, obs: Tensor, next_obs: Tensor, what: str, what_next: str
                        ) -> Tensor:
        if isinstance(obs, Tensor) and isinstance(next_obs, Tensor) and obs.shape != next_obs.shape:
            raise ValueError(
                f"{what} is {describe(obs)} but {what_next} is {describe(next_obs)}; they "
                f"must match."
            )
        s, s_next = self._features(obs, what), self._features(next_obs, what_next)
        with torch.no_grad():
            logits = self._logits(s, s_next)
        if value_checks_enabled() and not bool(torch.isfinite(logits).all()):
            raise ValueError(
                f"GAIfOReward: the discriminator gives non-finite logits on finite inputs "
                f"({what}: {describe(obs)}){self._bad_parameters_text()}. Load a checkpoint "
                f"written before the discriminator was damaged, or start it afresh."
            )
        return logits

    def _reward_of(self, logit: Tensor) -> Tensor:
        if self.reward_type == "gail":
            r = F.softplus(logit)
        elif self.reward_type == "airl":
            r = logit
        else:
            r = -F.softplus(-logit)
        return r * self.scale

    def compute(self, obs: Tensor, next_obs: Tensor) -> Tensor:
        """Rewards of transitions ``(obs, next_obs)``: ``scale * r(D)``.

        Args:
            obs: ``(..., S)`` finite float states (see :meth:`discriminator_logits`).
            next_obs: ``(..., S)`` next states.

        Returns:
            ``(...)`` float32 rewards.
        """
        return self._reward_of(self.discriminator_logits(obs, next_obs))

    def forward(self, td: TensorDictBase) -> TensorDictBase:
        """Writes the rewards of ``td``'s transitions at ``out_key`` (in place).

        Args:
            td: a TensorDict with batch dims ``(*batch)`` holding ``obs_key`` and
                ``next_obs_key`` finite float states ``(*batch, S)``.

        Returns:
            ``td``, with ``out_key`` set to ``(*batch, 1)`` rewards (the shape of the reward
            already there, if any) and the old reward kept at ``env_reward_key``.
        """
        return self._write_rewards(td, "GAIfOReward")

    def _write_rewards(self, td: TensorDictBase, where: str) -> TensorDictBase:
        s, s_next = self._pairs(td, where)
        r = self._reward_of(self._checked_logits(
            s, s_next, f"{where}: the states at {self.obs_key!r}",
            f"{where}: the next states at {self.next_obs_key!r}"))  # (*lead)
        keys = td.keys(include_nested=True)
        old = td.get(self.out_key) if self.out_key in keys else None
        if old is not None:
            if old.numel() != r.numel():
                raise ValueError(
                    f"{where}: the reward at {self.out_key!r} is {describe(old)} but the "
                    f"states give {r.numel()} transitions ({describe(s)}): one reward per "
                    f"transition is needed."
                )
            if self.env_reward_key is not None and self.env_reward_key not in keys:
                td.set(self.env_reward_key, old)
            r = r.to(old.dtype).reshape(old.shape)
        else:
            r = r.unsqueeze(-1)
        td.set(self.out_key, r.to(s.device))
        return td

    # ------------------------------------------------------------------ training
    def _optimizer(self) -> torch.optim.Optimizer:
        if self._optim is None:
            self._optim = torch.optim.Adam(
                self.loss_module.parameters(), lr=self.lr, weight_decay=self.weight_decay
            )
            if self._pending_optim_state is not None:
                self._optim.load_state_dict(self._pending_optim_state)
                self._pending_optim_state = None
        return self._optim

    def update(self, batch: TensorDictBase) -> dict[str, float]:
        """One discriminator step on a learner batch and as many random demo pairs.

        Args:
            batch: learner transitions, a TensorDict with any batch dims holding
                ``obs_key`` and ``next_obs_key`` states ``(*batch, S)``: a fresh sample of
                the replay buffer (or of the latest collection) each call.

        Returns:
            ``loss`` (the BCE, plus the penalty), ``gp_loss`` (0 without a penalty),
            ``d_demo`` and ``d_learner`` (mean ``D`` on each side, before the step) and
            ``accuracy`` (the fraction of both sides classified right at ``D = 0.5``).

        Raises:
            ValueError: a NaN or inf learner state (value checks on), naming its key and
                first index; TypeError / ValueError: states of a wrong dtype or shape. Both
                before anything changes.
            RewardSanityError: the discriminator's output, loss or a gradient is not finite
                (checked with the value checks on or off): the step is refused, parameters
                and optimiser state unchanged.
        """
        where = "GAIfOReward.update"
        s, s_next = self._pairs(batch, where)
        # every input is checked before anything changes (random state included)
        ls = self._features(s, f"{where}: the learner states at {self.obs_key!r}")
        lsn = self._features(s_next, f"{where}: the learner next states at {self.next_obs_key!r}")
        ls, lsn = ls.reshape(-1, self.feature_dim), lsn.reshape(-1, self.feature_dim)  # (M, F)
        m = ls.shape[0]
        if m == 0:
            raise ValueError("GAIfOReward.update got an empty batch.")
        idx = torch.randint(self.demo_s.shape[0], (m,), device=self.demo_s.device)
        ds = self._features(self.demo_s[idx], "demo states")  # (M, F)
        dsn = self._features(self.demo_s_next[idx], "demo states")
        with torch.no_grad():
            d_demo = torch.sigmoid(self._logits(ds, dsn))  # (M,)
            d_learner = torch.sigmoid(self._logits(ls, lsn))  # (M,)
        td = TensorDict({_S: ds, _S_NEXT: dsn, _L_S: ls, _L_S_NEXT: lsn}, batch_size=[m])
        named = [(n, p) for n, p in self.loss_module.named_parameters() if p.requires_grad]
        for _, p in named:
            p.grad = None
        # the step is taken only on finite outputs, a finite loss and finite gradients
        # (always checked: one NaN step would turn every later reward NaN); the optimiser is
        # made (or loaded) only then, so a refused step leaves parameters and Adam state
        bad, loss = [], torch.tensor(math.nan)
        if not bool(torch.isfinite(d_demo).all() & torch.isfinite(d_learner).all()):
            bad = ["the discriminator's output"]
        else:
            out = self.loss_module(td)
            loss = out["loss"]
            if not bool(torch.isfinite(loss.detach()).all()):
                bad = ["the loss"]
        if not bad:
            loss.backward()
            bad = [f"the gradient of {n}" for n, p in named
                   if p.grad is not None and not bool(torch.isfinite(p.grad).all())]
        if bad:
            for _, p in named:
                p.grad = None
            checked = ("finite" if value_checks_enabled() else
                       "not checked (value_checks is off): look for NaN or inf states")
            raise RewardSanityError(
                f"{where}: {', '.join(bad[:3])}{' ...' if len(bad) > 3 else ''} is not finite "
                f"(loss {float(loss.detach()):.6g}), so the discriminator step was refused: its "
                f"parameters and optimiser state are unchanged. The learner states were "
                f"{checked}; a discriminator that diverges on finite data needs a smaller lr or a "
                f"gradient penalty (grad_penalty)."
            )
        optim = self._optimizer()
        optim.step()
        optim.zero_grad(set_to_none=True)
        self.num_updates += 1
        accuracy = 0.5 * ((d_demo > 0.5).float().mean() + (d_learner < 0.5).float().mean())
        gp = out.get("gp_loss", None)
        return {
            "loss": float(loss.detach()),
            "gp_loss": 0.0 if gp is None else float(gp),
            "d_demo": float(d_demo.mean()),
            "d_learner": float(d_learner.mean()),
            "accuracy": float(accuracy),
        }

    def _bad_parameters_text(self) -> str:
        bad = [n for n, p in self.loss_module.named_parameters()
               if not bool(torch.isfinite(p).all())]
        if not bad:
            return ""
        return f" (non-finite parameters: {', '.join(bad[:3])}{' ...' if len(bad) > 3 else ''})"

    # ------------------------------------------------------------------ state
    def get_extra_state(self) -> dict[str, Any]:
        optim = (
            self._optim.state_dict() if self._optim is not None else self._pending_optim_state
        )
        return {"optimizer": optim, "num_updates": self.num_updates}

    def set_extra_state(self, state: dict[str, Any]) -> None:
        self.num_updates = int(state.get("num_updates", 0))
        optim = state.get("optimizer")
        if optim is None:
            self._optim, self._pending_optim_state = None, None
        elif self._optim is not None:
            self._optim.load_state_dict(optim)
        else:
            self._pending_optim_state = optim

    def extra_repr(self) -> str:
        return (
            f"demos={list(self.demo_lengths)}, state_dim={self.state_dim}, "
            f"feature_dim={self.feature_dim}, reward={self.reward_type!r}, scale={self.scale}, "
            f"grad_penalty={self.grad_penalty}, lr={self.lr}, updates={self.num_updates}"
        )


def _find_multistep(transform: Transform) -> bool:
    if isinstance(transform, MultiStepTransform):
        return True
    if isinstance(transform, Compose):
        return any(_find_multistep(t) for t in transform.transforms)
    return False


class GAIfORewardTransform(Transform):
    """Rewards *sampled* replay-buffer batches with a :class:`GAIfOReward`.

    A forward-only replay-buffer transform: ``extend`` stores the data untouched (the
    inverse is the identity) and every ``sample`` writes the discriminator's current reward
    at the module's ``out_key`` of the sampled copy (the env's reward kept at its
    ``env_reward_key``), so the reward follows the discriminator as it learns and the
    storage keeps the env's reward.

    Not for envs or collectors (the reward would be frozen at collection), and not with
    ``MultiStepTransform`` in the same buffer (n-step sums are formed at ``extend``, before
    this reward exists): both raise ``ValueError``. Use a one-step agent such as state SAC.

    Args:
        reward_module: the :class:`GAIfOReward` to reward with (held as a submodule, so the
            buffer's ``state_dict`` holds it too).

    Example:
        >>> from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
        >>> demo = torch.randn(10, 3)
        >>> module = GAIfOReward(demo, hidden=(8,))
        >>> rb = TensorDictReplayBuffer(storage=LazyTensorStorage(100), batch_size=4,
        ...                             transform=GAIfORewardTransform(module))
        >>> _ = rb.extend(TensorDict({"observation": torch.randn(6, 3),
        ...     "next": {"observation": torch.randn(6, 3), "reward": torch.zeros(6, 1)}}, [6]))
        >>> sorted(rb.sample()["next"].keys())
        ['env_reward', 'observation', 'reward']
    """

    ENV_ERR = (
        "GAIfORewardTransform rewards batches sampled from a replay buffer "
        "(TensorDictReplayBuffer(..., transform=GAIfORewardTransform(module))); in an env or a "
        "collector the reward would be frozen at collection while the discriminator keeps "
        "learning."
    )
    MULTISTEP_ERR = (
        "GAIfORewardTransform cannot be combined with MultiStepTransform: n-step returns are "
        "summed when data is stored, from rewards GAIfO only computes at sampling, and they "
        "move ('next', 'observation') n steps ahead of the transition the discriminator "
        "scores. Use a one-step agent (state SAC, n_step=1) with GAIfO."
    )

    def __init__(self, reward_module: GAIfOReward) -> None:
        if not isinstance(reward_module, GAIfOReward):
            raise TypeError(
                f"reward_module must be a GAIfOReward, got {type(reward_module).__name__}."
            )
        super().__init__(in_keys=[], out_keys=[])
        self.reward_module = reward_module

    def _check_container(self) -> None:
        ref = self.__dict__.get("_container")
        container = ref() if ref is not None else None
        while container is not None:
            if isinstance(container, EnvBase):
                raise ValueError(self.ENV_ERR)
            if isinstance(container, Compose):
                if _find_multistep(container):
                    raise ValueError(self.MULTISTEP_ERR)
                ref = container.__dict__.get("_container")
                container = ref() if ref is not None else None
            else:
                break

    def set_container(self, container) -> None:
        super().set_container(container)
        self._check_container()

    def _call(self, next_tensordict: TensorDictBase) -> TensorDictBase:
        raise ValueError(self.ENV_ERR)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Rewards a sampled batch (a shallow copy: the caller's tensors are not written)."""
        self._check_container()
        steps = tensordict.get("steps_to_next_obs", None)
        if steps is not None and bool((steps > 1).any()):
            raise ValueError(self.MULTISTEP_ERR)
        return self.reward_module._write_rewards(
            tensordict.clone(False), "GAIfORewardTransform (a sampled batch)")

    def _inv_call(self, tensordict: TensorDictBase) -> TensorDictBase:
        return tensordict  # extend: store the env's data as it is

    def __repr__(self) -> str:
        return f"{type(self).__name__}({self.reward_module.extra_repr()})"
