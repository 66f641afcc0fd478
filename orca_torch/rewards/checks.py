"""Checks of a reward module's arguments and of the ``state_dict`` it loads.
"""

from __future__ import annotations

import json
from collections.abc import Callable
from typing import Any

import torch
from torch import Tensor, nn

from orca_torch.functional import get_reward_fn, is_log_space
from orca_torch.functional.utils import describe
from orca_torch.rewards.spec import check_scale_for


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


def method_fn(method: str, config: dict[str, Any],
              scale: str | float | None) -> tuple[Callable[..., Any], bool]:
    """Method ``method``'s function with ``config`` bound, in log space for a log-space
    method (:func:`~orca_torch.functional.is_log_space`), and whether it is one; raises
    ``ValueError`` on an unknown option or a ``scale`` its rewards cannot take."""
    get_reward_fn(method, **config)  # checks the option names
    log_method = is_log_space(method)
    check_scale_for(method, scale, log_method=log_method)
    fn = get_reward_fn(method, **config, **({"log": True} if log_method else {}))
    return fn, log_method


def check_features(features: Tensor, demo_features: Tensor) -> None:
    """Raises ``ValueError`` unless learner ``features`` are ``(B, T, F)`` with the demo
    features' ``F``."""
    if features.dim() != 3:
        raise ValueError(f"features must have shape (B, T, F), got {describe(features)}.")
    if features.shape[-1] != demo_features.shape[-1]:
        raise ValueError(
            f"learner features have {features.shape[-1]} dims but the demo features "
            f"{demo_features.shape[-1]} (learner {describe(features)}, demos "
            f"{describe(demo_features)}): encode both with the same encoder."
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


def check_saved_state(saved: Tensor | None, module: nn.Module) -> None:
    """Raises ``ValueError`` when the ``_extra_state`` ``saved`` was recorded by a module of
    another method or scale than ``module``'s (its factor would mean something else); None
    (a state_dict saved before this was recorded) passes."""
    if saved is None:
        return
    state = from_json_tensor(saved)
    for name in ("method", "scale"):
        if name in state and state[name] != getattr(module, name):
            raise ValueError(
                f"this state_dict was saved by a {type(module).__name__} of {name} "
                f"{state[name]!r}, and this module's {name} is "
                f"{getattr(module, name)!r}: its scale factor would mean something "
                f"else here. Build the module with {name}={state[name]!r} to load it."
            )
