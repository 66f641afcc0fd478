"""Agents built from TorchRL parts: state SAC and pixel DrQ-v2."""

from __future__ import annotations

from typing import Any

from orca_torch.agents.sac import FAST_SAC, SACAgent, SACConfig

__all__ = ["FAST_SAC", "SACAgent", "SACConfig", "make_agent", "AGENTS"]

AGENTS = ("sac", "drqv2")


def make_agent(name: str, env, *, fast: bool = False, **options: Any):
    """An agent for ``env`` by name, with the paper's defaults unless overridden.

    Args:
        name: ``"sac"`` (state) or ``"drqv2"`` (pixels).
        env: a TorchRL env (its specs size the networks).
        fast: start from the smaller CPU settings (:data:`FAST_SAC`).
        **options: config fields to override (``hidden=256``, ``batch_size=128``, ...).
    """
    from dataclasses import replace

    if name == "sac":
        cfg = replace(FAST_SAC if fast else SACConfig(), **options)
        obs_dim = env.observation_spec["observation"].shape[-1]
        return SACAgent(obs_dim, env.action_spec, cfg)
    if name == "drqv2":
        from orca_torch.agents.drqv2 import DrQv2Agent, DrQv2Config

        cfg = replace(DrQv2Config(), **options)
        return DrQv2Agent(env.observation_spec["pixels"].shape, env.action_spec, cfg)
    raise ValueError(f"unknown agent {name!r}; expected one of {AGENTS}")
