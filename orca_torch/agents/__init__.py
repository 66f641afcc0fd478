"""Agents built from TorchRL parts: state SAC and pixel DrQ-v2."""

from __future__ import annotations

from typing import Any

import torch

from orca_torch.agents.sac import FAST_SAC, SACAgent, SACConfig

__all__ = ["FAST_SAC", "SACAgent", "SACConfig", "agent_class", "agent_config",
           "agent_config_class", "make_agent", "to_device", "AGENTS"]

AGENTS = ("sac", "drqv2")


def agent_class(name: str) -> type:
    """The agent class of ``name`` (``SACAgent``, ``DrQv2Agent``): what a run asks of an
    agent (``uses_pixels``, its config class) is read from it."""
    if name == "sac":
        return SACAgent
    if name == "drqv2":
        from orca_torch.agents.drqv2 import DrQv2Agent

        return DrQv2Agent
    raise ValueError(f"unknown agent {name!r}; expected one of {AGENTS}")


def agent_config_class(name: str) -> type:
    """The config dataclass of agent ``name`` (its fields are the ``--agent-opt`` keys)."""
    return agent_class(name).config_class


def agent_config(name: str, *, fast: bool = False, **options: Any):
    """The config :func:`make_agent` builds ``name`` with: the paper's defaults (or, with
    ``fast``, the agent's ``fast_config``: :data:`FAST_SAC` for SAC) with ``options`` over
    them."""
    from dataclasses import replace

    cls = agent_class(name)
    base = cls.fast_config if fast and cls.fast_config is not None else cls.config_class()
    return replace(base, **options)


def make_agent(name: str, env, *, fast: bool = False, device: Any = None, config: Any = None,
               **options: Any):
    """An agent for ``env`` by name, with the paper's defaults unless overridden.

    Args:
        name: ``"sac"`` (state) or ``"drqv2"`` (pixels).
        env: a TorchRL env (its specs size the networks).
        fast: start from the smaller CPU settings (:data:`FAST_SAC`).
        device: where the agent's weights (and so its optimisers' state) live (default: where
            they are built, the CPU). The agent is built on the CPU and moved: ``Module.to``
            moves parameters in place, so the optimisers keep their parameters.
        config: the agent's whole config (e.g. from :func:`agent_config`), in place of
            ``fast`` and ``options``.
        **options: config fields to override (``hidden=256``, ``batch_size=128``, ...).
    """
    if config is None:
        config = agent_config(name, fast=fast, **options)
    elif options or fast:
        raise ValueError("make_agent: give either config or fast/options, not both.")
    cls = agent_class(name)
    if not isinstance(config, cls.config_class):
        raise TypeError(f"make_agent: agent {name!r} takes a {cls.config_class.__name__}, got "
                        f"{type(config).__name__}.")
    if cls.uses_pixels:
        agent = cls(env.observation_spec["pixels"].shape, env.action_spec, config)
    else:
        agent = cls(env.observation_spec["observation"].shape[-1], env.action_spec, config)
    if device is not None:
        to_device(agent, torch.device(device))
    return agent


def to_device(agent, device: torch.device):
    """Moves ``agent`` to ``device`` from outside (the agents build on the CPU): its
    modules (parameters and buffers), the tensors its policy's distribution is built with
    (the action bounds, no module's buffers), and its optimisers, which are pointed at the
    moved parameters (``Module.to`` keeps the parameter objects for CPU -> CUDA but makes new
    ones where the tensor types differ, e.g. ``meta``) with any state they hold moved too.

    Raises:
        RuntimeError: an optimiser holds a parameter that is not one of the agent's (it
            could not follow the move).
    """
    device = torch.device(device)
    name_of = {id(p): n for n, p in agent.named_parameters()}
    optimizers = getattr(agent, "optimizers", {})
    for opt_name, opt in optimizers.items():
        for group in opt.param_groups:
            for p in group["params"]:
                if id(p) not in name_of:
                    raise RuntimeError(
                        f"{type(agent).__name__}'s optimiser {opt_name!r} holds a tensor that is "
                        f"not one of its parameters: the agent cannot be moved to {device} "
                        f"from outside; build it on that device instead.")
    old = {opt_name: [[name_of[id(p)] for p in g["params"]] for g in opt.param_groups]
           for opt_name, opt in optimizers.items()}
    agent.to(device)
    params = dict(agent.named_parameters())
    for opt_name, opt in optimizers.items():
        state = {}
        for group, names in zip(opt.param_groups, old[opt_name], strict=True):
            moved = [params[n] for n in names]
            # a fused or capturable Adam keeps its step count beside the parameter too
            step_too = bool(group.get("fused") or group.get("capturable"))
            for was, now in zip(group["params"], moved, strict=True):
                if was in opt.state:
                    state[now] = {k: (v.to(device) if isinstance(v, torch.Tensor)
                                      and (k != "step" or step_too) else v)
                                  for k, v in opt.state[was].items()}
            group["params"] = moved
        opt.state.clear()
        opt.state.update(state)
    for module in agent.modules():
        kwargs = getattr(module, "distribution_kwargs", None)
        if isinstance(kwargs, dict):
            for key, value in list(kwargs.items()):
                if isinstance(value, torch.Tensor):
                    kwargs[key] = value.to(device)
    return agent
