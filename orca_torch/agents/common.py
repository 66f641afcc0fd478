"""What the agents share: their optimisers' state in one checkpointable dict."""

from __future__ import annotations

from typing import Any

import torch
from torch import nn

__all__ = ["Agent"]

_IMPLEMENTATION_FLAGS = ("fused", "foreach")


class Agent(nn.Module):
    """Base of the agents: ``state_dict`` holds the weights, ``optim_state_dict`` the
    optimisers (registered in :attr:`optimizers` by name), so that a checkpoint restores a
    run exactly."""

    optimizers: dict[str, torch.optim.Optimizer]
    #: the config ``--fast`` starts from (None: the agent has no smaller setting)
    fast_config: Any = None
    #: the return length its updates learn from where the class fixes it (SAC's one step;
    #: None: set from the agent's config)
    n_step: int | None = None

    def optim_state_dict(self) -> dict[str, Any]:
        """The state of every optimiser, by name."""
        return {name: opt.state_dict() for name, opt in self.optimizers.items()}

    def load_optim_state_dict(self, state: dict[str, Any]) -> None:
        """Restores :meth:`optim_state_dict`; the names must match."""
        if set(state) != set(self.optimizers):
            raise KeyError(
                f"the saved optimiser state has {sorted(state)} but this agent has "
                f"{sorted(self.optimizers)}: was it saved by another agent?"
            )
        for name, opt in self.optimizers.items():
            opt.load_state_dict(state[name])
            # how the step is computed (fused kernel, foreach) is this agent's, not the
            # checkpoint's: a state saved by a for-loop Adam resumes on this agent's kernel
            for group in opt.param_groups:
                for key in _IMPLEMENTATION_FLAGS:
                    if key in opt.defaults and key in group:
                        group[key] = opt.defaults[key]
