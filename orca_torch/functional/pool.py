"""Pooling rewards computed against several demonstrations."""

from __future__ import annotations

import torch
from torch import Tensor

from orca_torch.functional import _checks

__all__ = ["pool_demos"]

POOL_MODES = ("trajectory", "step")


def pool_demos(
    rewards: Tensor,
    *,
    mode: str = "trajectory",
    learner_mask: Tensor | None = None,
    log: bool = False,
) -> tuple[Tensor, Tensor]:
    """Keeps, per rollout, the best demo's rewards.

    Args:
        rewards: ``(..., D, T)`` rewards of every rollout against D demos (log rewards when
            ``log=True``).
        mode: ``"trajectory"`` keeps, per rollout, the demo whose summed reward over the
            valid steps is largest (the reference's max-pool; ties go to the lowest demo
            index); ``"step"`` takes the maximum over demos at every step.
        learner_mask: ``(..., T)`` bool, True at valid learner steps (broadcastable to
            ``rewards.shape[:-2] + (T,)``); None means every step is valid. Masked steps
            are excluded from the sums and their pooled reward is 0 (``-inf`` if ``log``).
        log: the rewards are log rewards. "trajectory" then compares
            ``logsumexp_t(log r_t)`` (the log of the summed reward, exact where the rewards
            themselves underflow) and "step" the log rewards directly.

    Returns:
        ``(pooled, demo_index)``: pooled rewards ``(..., T)``, and the chosen demo, ``(...)``
        for "trajectory" or ``(..., T)`` for "step" (int64).

    Example:
        >>> import torch
        >>> from orca_torch.functional import pool_demos
        >>> r = torch.tensor([[[0.1, 0.2], [0.5, 0.0]]])  # (B=1, D=2, T=2)
        >>> pool_demos(r)
        (tensor([[0.5000, 0.0000]]), tensor([1]))
    """
    rewards = _checks.check_float(_checks.check_tensor(rewards, "rewards"), "rewards")
    _checks.check_choice(mode, "mode", POOL_MODES)
    if rewards.dim() < 2 or rewards.shape[-2] == 0 or rewards.shape[-1] == 0:
        raise ValueError(
            f"rewards must have shape (..., D, T) with D >= 1 demos and T >= 1 steps, got "
            f"{_checks.describe(rewards)}: there is no best demo among none, and no reward "
            f"without a step. Drop empty trajectories first (an empty batch, e.g. shape "
            f"(0, D, T), is fine and gives an empty result)."
        )
    fill = -torch.inf if log else 0.0
    T = rewards.shape[-1]
    if learner_mask is not None:
        learner_mask = _checks.check_tensor(learner_mask, "learner_mask")
        if learner_mask.dtype != torch.bool:
            raise TypeError(
                f"learner_mask must be a bool tensor, got {_checks.describe(learner_mask)}."
            )
        _checks.check_same_device(("rewards", rewards), ("learner_mask", learner_mask))
        try:
            mask = torch.broadcast_to(learner_mask, (*rewards.shape[:-2], T))
        except RuntimeError:
            raise ValueError(
                f"learner_mask of shape {tuple(learner_mask.shape)} does not broadcast to "
                f"the rewards' (..., T) = {(*rewards.shape[:-2], T)}."
            ) from None
        if _checks.value_checks_enabled() and mask.numel() and not bool(mask.any(-1).all()):
            raise ValueError(
                "learner_mask has a rollout with no valid step: every rollout needs at "
                "least one True entry (drop empty rollouts before pooling)."
            )
        mask_d = mask[..., None, :]  # (..., 1, T)
    else:
        mask, mask_d = None, None
    if _checks.value_checks_enabled():
        valid = rewards if mask_d is None else rewards.masked_fill(~mask_d, 0.0)
        # log rewards may be -inf (a reward of 0), never NaN or +inf (an infinite reward)
        bad = (torch.isnan(valid) | (valid == torch.inf)) if log else ~torch.isfinite(valid)
        if bool(bad.any()):
            where = tuple(torch.nonzero(bad)[0].tolist())
            raise ValueError(
                f"rewards contain {'NaN or +inf' if log else 'NaN or inf'} at valid steps "
                f"(first at index {where} of {_checks.describe(rewards)}): pass finite "
                f"rewards{' (log rewards may be -inf)' if log else ''}, or mask the steps "
                f"that are not valid with learner_mask."
            )
    masked = rewards if mask_d is None else rewards.masked_fill(~mask_d, fill)
    if mode == "step":
        pooled, index = masked.max(dim=-2)
    else:
        score = torch.logsumexp(masked, dim=-1) if log else masked.sum(dim=-1)  # (..., D)
        index = score.argmax(dim=-1)  # first maximum on ties
        gather_index = index[..., None, None].expand(*index.shape, 1, T)
        pooled = torch.gather(masked, -2, gather_index)[..., 0, :]
    if mask is not None:
        pooled = pooled.masked_fill(~mask, fill)
    return pooled, index
