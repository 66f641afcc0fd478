"""Entropic optimal transport rewards (the paper's OT baseline), batched."""

from __future__ import annotations

import torch
from torch import Tensor

from orca_torch.functional._checks import (
    check_int,
    check_positive_scalar,
    refuse_forward_ad,
    split_grad_scalar,
)
from orca_torch.functional._sinkhorn import (
    neg_inverse,
    sinkhorn,
    sinkhorn_potentials,
    uniform_marginals,
)
from orca_torch.functional.registry import register_reward_fn
from orca_torch.functional.utils import check_problem_finite, prepare_problem

__all__ = ["ot_rewards"]


def ot_rewards(
    cost: Tensor,
    *,
    reg: float | Tensor = 0.01,
    iters: int = 1000,
    tol: float | None = 1e-9,
    demo_lengths: Tensor | None = None,
    learner_lengths: Tensor | None = None,
    return_assignment: bool = False,
) -> Tensor | tuple[Tensor, Tensor]:
    """OT rewards: ``r_t = -sum_j plan[t, j] C[t, j]`` with the row-normalised Sinkhorn plan.

    The plan solves entropic OT between uniform marginals over the m learner and n demo
    frames, ``min <plan, C> - reg * H(plan)``, with the Sinkhorn iterations of the
    reference (POT's ``ot.sinkhorn`` defaults: 1000 iterations, stop threshold 1e-9), in
    log-domain-equivalent form so that it neither under- nor overflows::

        v = log b - LSE_i(-C / reg + u);   u = log a - LSE_j(-C / reg + v)   (from u = v = 0)

    Gradients (a cost or ``reg`` that requires grad) go *through the Sinkhorn iterations*
    (reverse mode through every update, the plan not held fixed), so they are the exact
    derivatives of the computed rewards: they match finite differences. The iterations a
    problem runs are decided in the forward (``tol``) and are piecewise constant in the
    cost. The backward keeps the potentials of every 10th iteration.

    Args:
        cost: ``(..., T, N)`` cost (empty leading dims give empty results).
        reg: entropic regularisation > 0 (default 0.01), a number or a one-element tensor
            (differentiated if it requires grad).
        iters: maximum number of iterations, each one v update then one u update
            (default 1000, POT's ``numItermax``).
        tol: after iterations 0, 10, 20, ... a problem stops once the L2 norm of its plan's
            column-marginal error is below ``tol`` (default 1e-9, POT's ``stopThr``); the
            batch stops when all have. ``None``: always run ``iters`` iterations (no sync).
        demo_lengths: optional int lengths broadcastable to the leading dims.
        learner_lengths: optional int lengths (padded steps get 0).
        return_assignment: also return the row-normalised plan ``(..., T, N)``.

    Returns:
        Rewards ``(..., T)`` in the cost's dtype.

    Example:
        >>> c = torch.tensor([[0.0, 1.0, 1.0], [1.0, 1.0, 0.0]], dtype=torch.float64)
        >>> ot_rewards(c).round(decimals=4).tolist()
        [-0.3333, -0.3333]
        >>> ot_rewards(c.flip(0)).round(decimals=4).tolist()  # order does not matter to OT
        [-0.3333, -0.3333]
    """
    refuse_forward_ad("ot_rewards", "its Sinkhorn iterations update their potentials in "
                      "place", cost, reg)
    reg_value, reg_t = split_grad_scalar(reg, "reg")
    reg = check_positive_scalar(reg_value, "reg")
    iters = check_int(iters, "iters", minimum=1)
    if tol is not None:
        tol = check_positive_scalar(tol, "tol")
    p = prepare_problem(cost, demo_lengths, learner_lengths)
    c = p.cost
    B, T, N = p.shape
    if B == 0:
        empty = c.new_zeros((0, T))
        return p.finish(empty) if not return_assignment else (p.finish(empty), p.finish(c))
    a, b = uniform_marginals(B, T, N, p.n, p.m, c.dtype, c.device)
    grad = torch.is_grad_enabled() and (c.requires_grad or reg_t is not None)
    if grad:
        logk = c * neg_inverse(reg, reg_t, c)
        f, g = sinkhorn_potentials(logk, a, b, iters=iters, tol=tol)
        plan = (logk + f[:, :, None] + g[:, None, :]).exp()  # 0 on padded rows / columns
        rowsum = torch.where(a > 0, plan.sum(-1), 1.0)
        plan = plan / rowsum[:, :, None]
        rewards = -(plan * c).sum(-1)
        rewards = check_problem_finite(p, rewards, ("reg", reg))
        return p.finish(rewards) if not return_assignment else (p.finish(rewards),
                                                                 p.finish(plan))
    logk = c * (-1.0 / reg)
    K, u, v = sinkhorn(logk, a, b, iters=iters, tol=tol)
    # Row normalisation cancels u: plan[t] / plan[t].sum() = K[t] v / (K v)[t].
    Kv = torch.bmm(K, v[:, :, None])[:, :, 0]  # (B, T)
    KCv = torch.bmm(torch.mul(K, c, out=logk), v[:, :, None])[:, :, 0]
    rowsum = torch.where(a > 0, Kv, 1.0)
    rewards = -KCv / rowsum
    rewards = check_problem_finite(p, rewards, ("reg", reg))
    if not return_assignment:
        return p.finish(rewards)
    plan = K * (v[:, None, :] / rowsum[:, :, None])
    plan = plan * (a > 0)[:, :, None]
    return p.finish(rewards), p.finish(plan)


register_reward_fn("ot", ot_rewards, options=("reg", "iters", "tol"), causal=False)
