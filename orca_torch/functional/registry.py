"""Pick a reward method by name: ``get_reward_fn("orca", tau=10.0)``.

Every registered function follows one calling convention::

    fn(cost, *, demo_lengths=None, learner_lengths=None, return_assignment=False, **config)

with ``cost`` of shape ``(..., T, N)``; it returns rewards ``(..., T)``, or
``(rewards, assignment)`` with an assignment ``(..., T, N)`` (transport plan, DTW path,
band, ORCA coverage) when ``return_assignment=True``. ``get_reward_fn`` binds the
configuration (the paper's defaults unless overridden) and checks its names, so a typo in a
CLI flag or config string fails loudly instead of being ignored.
"""

from __future__ import annotations

import functools
import inspect
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

__all__ = ["get_reward_fn", "is_causal", "is_log_space", "register_reward_fn",
           "reward_fn_names", "reward_fn_defaults"]


@dataclass(frozen=True)
class _Entry:
    fn: Callable[..., Any]
    defaults: dict[str, Any] = field(default_factory=dict)
    causal: bool = False
    log_space: bool = False  # fn takes ``log=True`` (log-probability rewards)


_REGISTRY: dict[str, _Entry] = {}


def register_reward_fn(
    name: str, fn: Callable[..., Any], *, options: tuple[str, ...] = (),
    defaults: dict[str, Any] | None = None, causal: bool,
) -> None:
    """Registers ``fn`` under ``name`` with its default configuration.

    Args:
        name: the method's name (``"orca"``, ``"temporal_ot"``, ...).
        fn: a function following the module's calling convention.
        options: the method's hyperparameters (keyword-only arguments of ``fn``): their
            defaults are read from ``fn``'s signature, so each is written once.
        defaults: configuration over those (for a registration whose defaults differ
            from its function's).
        causal: whether ``r_t`` depends on learner frames ``<= t`` only (needed by the
            streaming env transform).
    """
    params = inspect.signature(fn).parameters
    missing = [o for o in options if o not in params or params[o].default is params[o].empty]
    if missing:
        raise TypeError(f"{name}: options {missing} are not keyword arguments of {fn.__name__} "
                        f"with a default.")
    base = {o: params[o].default for o in options}
    _REGISTRY[name] = _Entry(fn, {**base, **(defaults or {})}, causal, "log" in params)


def reward_fn_names() -> list[str]:
    """The registered method names, sorted."""
    return sorted(_REGISTRY)


def _entry(name: str) -> _Entry:
    if name not in _REGISTRY:
        raise ValueError(
            f"unknown reward method {name!r}; expected one of {reward_fn_names()}."
        )
    return _REGISTRY[name]


def reward_fn_defaults(name: str) -> dict[str, Any]:
    """The default configuration of method ``name`` (a copy)."""
    return dict(_entry(name).defaults)


def is_causal(name: str) -> bool:
    """Whether method ``name`` gives rewards that depend on past learner frames only."""
    return _entry(name).causal


def is_log_space(name: str) -> bool:
    """Whether method ``name`` can give log-probability rewards (its function takes
    ``log=True``; a registry flag read from its signature once, at registration)."""
    return _entry(name).log_space


def get_reward_fn(name: str, **config: Any) -> Callable[..., Any]:
    """Returns method ``name`` with its configuration bound.

    Args:
        name: one of :func:`reward_fn_names`.
        **config: overrides of the method's defaults (see :func:`reward_fn_defaults`);
            unknown names raise ``ValueError``.

    Returns:
        ``fn(cost, *, demo_lengths=None, learner_lengths=None, return_assignment=False)``.

    Example:
        >>> import torch
        >>> from orca_torch.functional import get_reward_fn
        >>> fn = get_reward_fn("orca", tau=0.5)
        >>> fn(torch.rand(2, 8, 5)).shape
        torch.Size([2, 8])
    """
    entry = _entry(name)
    params = inspect.signature(entry.fn).parameters
    reserved = {"cost", "demo_lengths", "learner_lengths", "return_assignment"}
    allowed = {
        p for p, v in params.items() if v.kind == inspect.Parameter.KEYWORD_ONLY
    } - reserved
    unknown = sorted(set(config) - allowed)
    if unknown:
        raise ValueError(
            f"reward method {name!r} has no option(s) {unknown}; its options are "
            f"{sorted(allowed)}."
        )
    bound = {**entry.defaults, **config}
    fn = functools.partial(entry.fn, **bound)
    functools.update_wrapper(fn, entry.fn)
    return fn
