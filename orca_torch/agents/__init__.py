"""Agents built from TorchRL parts: state SAC and pixel DrQ-v2."""

from __future__ import annotations

from typing import Any

from orca_torch.agents.sac import FAST_SAC, SACAgent, SACConfig

__all__ = ["FAST_SAC", "SACAgent", "SACConfig", "agent_config", "make_agent", "AGENTS"]

AGENTS = ("sac", "drqv2")


def agent_config(name: str, *, fast: bool = False, **options: Any):
    """The config :func:`make_agent` builds ``name`` with: the paper's defaults (or, for SAC
    with ``fast``, :data:`FAST_SAC`) with ``options`` over them."""
    from dataclasses import replace

    if name == "sac":
        return replace(FAST_SAC if fast else SACConfig(), **options)
    if name == "drqv2":
        from orca_torch.agents.drqv2 import DrQv2Config

        return replace(DrQv2Config(), **options)
    raise ValueError(f"unknown agent {name!r}; expected one of {AGENTS}")


def make_agent(name: str, env, *, fast: bool = False, **options: Any):
    """An agent for ``env`` by name, with the paper's defaults unless overridden.

    Args:
        name: ``"sac"`` (state) or ``"drqv2"`` (pixels).
        env: a TorchRL env (its specs size the networks).
        fast: start from the smaller CPU settings (:data:`FAST_SAC`).
        **options: config fields to override (``hidden=256``, ``batch_size=128``, ...).
    """
    cfg = agent_config(name, fast=fast, **options)
    if name == "sac":
        obs_dim = env.observation_spec["observation"].shape[-1]
        return SACAgent(obs_dim, env.action_spec, cfg)
    from orca_torch.agents.drqv2 import DrQv2Agent

    return DrQv2Agent(env.observation_spec["pixels"].shape, env.action_spec, cfg)
