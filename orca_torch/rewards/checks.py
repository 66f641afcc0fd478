"""Checks of a reward module's arguments and of the ``state_dict`` it loads.
"""

from __future__ import annotations

import json
from typing import Any

import torch
from torch import Tensor, nn


def check_options(*, pool: str, context: int, on_limit: str, reward_limit: float | None,
                  target_return: float, trajectory_features: Any) -> None:
    """Raises ``ValueError`` (``TypeError`` for ``trajectory_features``) on an argument of
    :class:`~orca_torch.rewards.SequenceReward` out of its range."""
    if pool not in ("trajectory", "step"):
        raise ValueError(f"pool must be 'trajectory' or 'step', got {pool!r}.")
    if not (isinstance(context, int) and context >= 1):
        raise ValueError(f"context must be an int >= 1, got {context!r}.")
    if on_limit not in ("raise", "warn"):
        raise ValueError(f"on_limit must be 'raise' or 'warn', got {on_limit!r}.")
    if reward_limit is not None and not (
        isinstance(reward_limit, (int, float)) and reward_limit > 0
    ):
        raise ValueError(f"reward_limit must be None or a number > 0, got {reward_limit!r}.")
    if not (isinstance(target_return, (int, float)) and target_return > 0):
        raise ValueError(f"target_return must be a number > 0, got {target_return!r}.")
    if trajectory_features is not None and not callable(trajectory_features):
        raise TypeError(
            f"trajectory_features must be a callable or an nn.Module, got "
            f"{type(trajectory_features).__name__}."
        )


def json_tensor(value: Any) -> Tensor:
    """``value`` as JSON in a uint8 tensor (a ``state_dict`` entry that stays a tensor)."""
    return torch.tensor(list(json.dumps(value, sort_keys=True).encode()), dtype=torch.uint8)


def from_json_tensor(value: object) -> dict[str, Any]:
    """The JSON object of a module's ``_extra_state`` (:func:`json_tensor`), checked."""
    if not isinstance(value, Tensor) or value.dtype != torch.uint8 or value.dim() != 1:
        raise ValueError(f"a SequenceReward state_dict's '_extra_state' is a uint8 tensor of "
                         f"JSON, got {type(value).__name__}: not one of this module's.")
    try:
        out = json.loads(bytes(value.tolist()).decode())
    except (UnicodeDecodeError, ValueError):
        raise ValueError("a SequenceReward state_dict's '_extra_state' is damaged (not "
                         "JSON).") from None
    if not isinstance(out, dict):
        raise ValueError("a SequenceReward state_dict's '_extra_state' is not a JSON object.")
    return out


def check_saved_state(saved: Tensor, module: nn.Module) -> None:
    """Raises ``ValueError`` when the ``_extra_state`` ``saved`` was recorded by a module of
    another method or scale than ``module``'s (its factor would mean something else)."""
    state = from_json_tensor(saved)
    for name in ("method", "scale"):
        if name in state and state[name] != getattr(module, name):
            raise ValueError(
                f"this state_dict was saved by a {type(module).__name__} of {name} "
                f"{state[name]!r}, and this module's {name} is "
                f"{getattr(module, name)!r}: its scale factor would mean something "
                f"else here. Build the module with {name}={state[name]!r} to load it."
            )
