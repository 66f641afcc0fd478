"""TemporalOT rewards (Fu et al., NeurIPS 2024; the paper's TemporalOT baseline), batched."""

from __future__ import annotations

import torch
from torch import Tensor

from orca_torch.functional._checks import check_int, check_positive_scalar
from orca_torch.functional._sinkhorn import sinkhorn, uniform_marginals
from orca_torch.functional.registry import register_reward_fn
from orca_torch.functional.simple import _band_for, _check_finite, _prepare

__all__ = ["temporal_ot_rewards"]


def temporal_ot_rewards(
    cost: Tensor,
    *,
    mask_k: int = 10,
    reg: float = 0.01,
    iters: int = 100,
    demo_lengths: Tensor | None = None,
    learner_lengths: Tensor | None = None,
    return_assignment: bool = False,
) -> Tensor | tuple[Tensor, Tensor]:
    """TemporalOT rewards: ``r_t = -sum_j plan[t, j] C[t, j]`` (plan not row-normalised).

    The plan is masked entropic OT between uniform marginals: log kernel ``-C / reg`` on
    the band of :func:`~orca_torch.functional.simple.stretched_identity_band` (half-width
    ``mask_k``), ``-1e6`` off it, and exactly ``iters`` log-domain Sinkhorn iterations
    (each a v update then a u update, from u = v = 0), as in the reference.

    The ``-1e6`` entries are handled exactly but without the float32 cancellation they
    would cause (``-1e6 + v`` with ``v ~ 1e6``): off-band entries of a column that has some
    band entries contribute ``e^-1e6`` relative to them, i.e. nothing, so they are ``-inf``
    here; a column with no band entry at all (possible when T < N) is a constant ``-1e6``,
    which its potential absorbs, so it is ``0`` here. The reference also stops early when the
    column-marginal error is below 1e-9 at iterations 0, 10, ...; its plan then differs from
    the fixed-iteration one by less than that error.

    The cost is used as given: the reference feeds TemporalOT the context-smoothed cost
    (``cost_matrix(..., context=3)``).

    Args:
        cost: ``(..., T, N)`` cost.
        mask_k: half-width of the band, >= 0 (default 10).
        reg: entropic regularisation > 0 (default 0.01).
        iters: number of Sinkhorn iterations, >= 1 (default 100).
        demo_lengths: optional int lengths broadcastable to the leading dims (the band and
            the marginals are those of each problem's m x n matrix).
        learner_lengths: optional int lengths (padded steps get 0).
        return_assignment: also return the transport plan ``(..., T, N)``.

    Returns:
        Rewards ``(..., T)`` in the cost's dtype.

    Example:
        >>> c = torch.tensor([[0.0, 1.0], [1.0, 0.0]])
        >>> temporal_ot_rewards(c, mask_k=0).round(decimals=6).tolist()  # plan diag(1/2, 1/2)
        [-0.0, -0.0]
    """
    mask_k = check_int(mask_k, "mask_k", minimum=0)
    reg = check_positive_scalar(reg, "reg")
    iters = check_int(iters, "iters", minimum=1)
    p = _prepare(cost, demo_lengths, learner_lengths)
    c = p.cost
    B, T, N = p.shape
    a, b = uniform_marginals(B, T, N, p.n, p.m, c.dtype, c.device)
    band = _band_for(p, mask_k)  # (B or 1, T, N); False on padding
    empty_col = ~band.any(-2, keepdim=True)  # (B or 1, 1, N)
    off_band = torch.where(empty_col, 0.0, float("-inf")).to(c.dtype)
    logk = torch.where(band, c * (-1.0 / reg), off_band)
    K, u, v = sinkhorn(logk, a, b, iters=iters)
    Kc = torch.mul(K, c, out=logk)
    rewards = -u * torch.bmm(Kc, v[:, :, None])[:, :, 0]
    _check_finite(p, rewards)
    if not return_assignment:
        return p.finish(rewards)
    plan = K * u[:, :, None] * v[:, None, :]
    return p.finish(rewards), p.finish(plan)


register_reward_fn(
    "temporal_ot",
    temporal_ot_rewards,
    defaults={"mask_k": 10, "reg": 0.01, "iters": 100},
    causal=False,
)
