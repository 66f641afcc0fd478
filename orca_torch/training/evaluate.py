"""Evaluation: deterministic episodes, success metrics normalised by the scripted expert."""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence

import numpy as np
import torch
from tensordict.nn import InteractionType, set_interaction_type

from orca_torch.training.stats import iqm

__all__ = ["evaluate", "summarise"]


def summarise(norm: Sequence[float]) -> dict[str, float]:
    """Mean, IQM and standard error of normalised returns."""
    x = np.asarray(norm, dtype=np.float64)
    se = float(x.std(ddof=1) / math.sqrt(len(x))) if len(x) > 1 else 0.0
    return {"norm_return": float(x.mean()), "norm_iqm": float(iqm(x)), "norm_se": se}


@torch.no_grad()
def evaluate(env, policy, *, episodes: int, horizon: int, expert_cum_success: float,
             on_episode: Callable[[int, int], None] | None = None) -> dict:
    """Runs ``episodes`` deterministic episodes of ``policy`` in ``env``.

    ``on_episode(i, episodes)``, when given, is called as episode ``i`` (from 1) starts (a
    progress bar's "evaluating i/episodes").

    Returns:
        ``success_rate`` (success at the last step), ``cum_success`` (mean number of
        successful steps), ``norm_return`` (``cum_success / expert_cum_success``, mean), its
        IQM and standard error over episodes, ``env_return``, and ``episodes_norm`` (the
        per-episode list) and ``first_episode`` (the TensorDict of episode 0, for plots).
    """
    cum, final, ret, norm = [], [], [], []
    first = None
    with torch.random.fork_rng(), set_interaction_type(InteractionType.DETERMINISTIC):
        for i in range(episodes):
            if on_episode is not None:
                on_episode(i + 1, episodes)
            td = env.rollout(horizon, policy, break_when_any_done=True)
            succ = td.get(("next", "success")).reshape(-1).float()
            cum.append(float(succ.sum()))
            final.append(float(succ[-1]))
            ret.append(float(td.get(("next", "reward")).sum()))
            norm.append(cum[-1] / max(expert_cum_success, 1e-8))
            if i == 0:
                first = td
    out = {
        "success_rate": float(np.mean(final)),
        "cum_success": float(np.mean(cum)),
        "env_return": float(np.mean(ret)),
        **summarise(norm),
        "episodes_norm": norm,
        "first_episode": first,
    }
    return out
