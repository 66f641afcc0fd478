"""Episode-level reward relabelling used by the training loop.

A :class:`DemoReward` turns a batch of *complete* learner trajectories into per-step rewards
against one or several demos with any method of :func:`orca_torch.functional.get_reward_fn`,
then scales them the paper's way (after the first episode, by ``10 / |sum of its rewards|``).
It is the small interface the agents are trained against; the TensorDict-level wrappers of
:mod:`orca_torch.rewards` / :mod:`orca_torch.transforms` can replace it one for one.

Every output is checked: a non-finite reward, an episode whose rewards are all (near) zero
when the scale is fixed, or a scaled reward beyond ``max_abs_reward`` stops training with a
message saying which knob to turn (usually ``tau``), instead of letting Q values explode.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from typing import Any

import torch
from torch import Tensor

from orca_torch.functional import cost_matrix, get_reward_fn, pool_demos, reward_fn_names

__all__ = ["DemoReward", "RewardSanityError", "parse_reward_schedule", "RewardSchedule"]


class RewardSanityError(RuntimeError):
    """Raised when rewards or value estimates leave a sane range."""


def _pad(demos: Sequence[Tensor]) -> tuple[Tensor, Tensor]:
    n = torch.tensor([d.shape[0] for d in demos])
    out = demos[0].new_zeros(len(demos), int(n.max()), demos[0].shape[-1])
    for i, d in enumerate(demos):
        out[i, : d.shape[0]] = d
    return out, n


class DemoReward:
    """Rewards of complete learner trajectories against demos, scaled and sanity-checked.

    Args:
        demo_features: one ``(N_d, F)`` tensor per demo (ragged lengths are fine).
        method: a registered reward method (``"orca"``, ``"temporal_ot"``, ...).
        config: options of the method (e.g. ``{"tau": 10.0}``).
        metric: distance of :func:`~orca_torch.functional.cost_matrix`.
        context: TemporalOT's context window K (the reference pipeline: 3).
        scale: ``"first_episode"`` (the paper: fixed after the first call to
            ``10 / |sum of the first episode's rewards|``), a float, or ``None`` (1).
        target: the ``10`` of the paper's scaling.
        max_abs_reward: a scaled reward beyond this raises :class:`RewardSanityError`.

    Call it with ``features`` ``(B, T, F)`` and ``lengths`` ``(B,)``; it returns ``(B, T)``
    rewards (0 on padding).

    Example:
        >>> demo = torch.linspace(0, 1, 6)[:, None]
        >>> fn = DemoReward([demo], method="orca", config={"tau": 1.0}, metric="euclidean")
        >>> r = fn(demo[None], torch.tensor([6]))
        >>> round(float(r.sum()), 4)
        10.0
    """

    def __init__(
        self,
        demo_features: Sequence[Tensor],
        *,
        method: str = "orca",
        config: dict[str, Any] | None = None,
        metric: str = "euclidean",
        context: int = 1,
        scale: str | float | None = "first_episode",
        target: float = 10.0,
        max_abs_reward: float = 1e4,
    ):
        if not demo_features:
            raise ValueError("DemoReward needs at least one demo")
        if method not in reward_fn_names():
            raise ValueError(
                f"unknown reward method {method!r}; expected one of {reward_fn_names()}")
        self.method = method
        self.config = dict(config or {})
        self.fn: Callable[..., Tensor] = get_reward_fn(method, **self.config)
        self.demos, self.demo_lengths = _pad([torch.as_tensor(d).float() for d in demo_features])
        self.metric, self.context = metric, int(context)
        if scale not in (None, "first_episode") and not isinstance(scale, (int, float)):
            raise ValueError(f"scale must be 'first_episode', a number or None, got {scale!r}")
        self._fixed_scale: float | None = (
            None if scale == "first_episode" else float(1.0 if scale is None else scale)
        )
        self.target = float(target)
        self.max_abs_reward = float(max_abs_reward)

    # scale is part of a run's state: checkpoints save and restore it
    @property
    def scale(self) -> float | None:
        return self._fixed_scale

    def state_dict(self) -> dict[str, Any]:
        return {"scale": self._fixed_scale, "method": self.method}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self._fixed_scale = state["scale"]

    def raw(self, features: Tensor, lengths: Tensor) -> Tensor:
        """Unscaled rewards ``(B, T)``, best demo per trajectory (trajectory max-pool)."""
        B, T, _ = features.shape
        cost = cost_matrix(
            features.float(), self.demos, metric=self.metric, context=self.context,
            x_lengths=lengths, y_lengths=self.demo_lengths,
        )  # (B, D, T, N)
        rew = self.fn(
            cost.nan_to_num(0.0), demo_lengths=self.demo_lengths[None, :],
            learner_lengths=lengths[:, None].expand(B, len(self.demo_lengths)),
        )  # (B, D, T)
        mask = torch.arange(T) < lengths[:, None]  # (B, T)
        pooled, _ = pool_demos(rew, learner_mask=mask)
        return pooled.masked_fill(~mask, 0.0)

    def __call__(self, features: Tensor, lengths: Tensor) -> Tensor:
        rew = self.raw(features, lengths)
        if not torch.isfinite(rew).all():
            raise RewardSanityError(
                f"the {self.method!r} reward returned non-finite values; check the features "
                "(NaN states?) and the method's options"
            )
        if self._fixed_scale is None:
            total = rew[0].sum().abs().item()
            if not total > 1e-6:
                raise RewardSanityError(
                    f"the first episode's {self.method!r} rewards sum to {total:.3g}: scaling by "
                    f"{self.target}/|sum| would blow them up. The rewards underflow on these "
                    "features: raise tau (e.g. --tau 10 for Metaworld state features) or pass "
                    "a fixed --reward-scale."
                )
            self._fixed_scale = self.target / total
        out = rew * self._fixed_scale
        worst = out.abs().max().item()
        if not worst <= self.max_abs_reward:
            raise RewardSanityError(
                f"a scaled {self.method!r} reward reached {worst:.3g} (scale "
                f"{self._fixed_scale:.3g}, limit {self.max_abs_reward:g}); the first episode's "
                "rewards were tiny compared with later ones: raise tau or fix --reward-scale."
            )
        return out


def parse_reward_schedule(spec: str) -> list[tuple[str, int | None]]:
    """``"temporal_ot:500000,orca"`` -> ``[("temporal_ot", 500000), ("orca", None)]``.

    Each entry is ``name[:steps]``: the method is used for that many env steps, the last
    one for the rest of the run.
    """
    if not isinstance(spec, str) or not spec.strip():
        raise ValueError(f"reward must be a method name or a schedule like "
                         f"'temporal_ot:500000,orca', got {spec!r}")
    out: list[tuple[str, int | None]] = []
    parts = [p.strip() for p in spec.split(",")]
    for i, part in enumerate(parts):
        name, _, steps = part.partition(":")
        if name not in reward_fn_names():
            raise ValueError(f"unknown reward method {name!r} in {spec!r}; expected one of "
                             f"{reward_fn_names()}")
        if steps:
            if not steps.isdigit() or int(steps) <= 0:
                raise ValueError(f"steps of {name!r} in {spec!r} must be a positive integer")
            out.append((name, int(steps)))
        elif i < len(parts) - 1:
            raise ValueError(f"every method but the last needs a step count, e.g. "
                             f"'{name}:500000', in {spec!r}")
        else:
            out.append((name, None))
    return out


class RewardSchedule:
    """The reward method in use at each env step of a run (one :class:`DemoReward` each).

    Args:
        schedule: the output of :func:`parse_reward_schedule`.
        make: ``method name -> DemoReward``.
    """

    def __init__(self, schedule: list[tuple[str, int | None]], make: Callable[[str], DemoReward]):
        self.schedule = schedule
        self.rewards = [make(name) for name, _ in schedule]
        bounds, acc = [], 0
        for _, steps in schedule:
            acc = math.inf if steps is None else acc + steps
            bounds.append(acc)
        self.bounds = bounds

    def index(self, step: int) -> int:
        for i, bound in enumerate(self.bounds):
            if step < bound:
                return i
        return len(self.bounds) - 1

    def at(self, step: int) -> DemoReward:
        return self.rewards[self.index(step)]

    def state_dict(self) -> dict[str, Any]:
        return {"rewards": [r.state_dict() for r in self.rewards]}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        for r, s in zip(self.rewards, state["rewards"], strict=True):
            r.load_state_dict(s)
