"""The simple baselines: Threshold tracking, final frame and the even (stretched-identity) band.

Also holds the stretched-identity band that TemporalOT masks with; the input preparation
every baseline shares (validation, flattening, neutralising padding) is in
:mod:`orca_torch.functional.utils`.

All functions follow the calling convention of :mod:`orca_torch.functional.registry`: a cost
``(..., T, N)`` with any leading dims gives rewards ``(..., T)``; ``demo_lengths`` and
``learner_lengths`` describe problems padded at the end along N and T (padded values, even
NaN, change nothing; padded learner steps get reward 0). With the value checks off, a
problem with a NaN or ``-inf`` among its valid costs gets NaN rewards at its valid steps
(that problem only), whichever cells the method reads.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

from orca_torch.functional._checks import (
    as_lengths_tensor,
    check_int,
    check_lengths,
    check_positive_scalar,
    check_probability,
    value_checks_enabled,
)
from orca_torch.functional.registry import register_reward_fn
from orca_torch.functional.utils import (
    Problem,
    check_problem_finite,
    lengths_or_full,
    nan_poisoned,
    poisoned_problems,
    prepare_problem,
    row_valid,
)

__all__ = [
    "problem_band",
    "even_rewards",
    "final_frame_rewards",
    "stretched_identity_band",
    "threshold_rewards",
]


def _poison_rewards(p: Problem, rewards: Tensor, tau: float | None = None) -> Tensor:
    """Value checks off: NaN at the valid steps (padded steps keep 0) of each problem with a
    NaN or -inf cost (or, given ``tau``, a ``-C / tau`` that overflows to +inf), the rule
    of every reward function; unchanged while the checks are on (they raise instead)."""
    if value_checks_enabled() or p.cost.numel() == 0:
        return rewards
    return nan_poisoned(p, rewards, poisoned_problems(p, tau))


def stretched_identity_band(
    T: int,
    N: int,
    mask_k: int = 10,
    *,
    learner_lengths: Tensor | None = None,
    demo_lengths: Tensor | None = None,
    device: torch.device | str | None = None,
) -> Tensor:
    """The TemporalOT / Even band: a stretched identity widened by ``mask_k`` columns.

    Walking the n demo columns in order, each owns ``m // n`` consecutive learner rows and
    the last ``m % n`` columns own one extra row (so when ``m < n`` only the last m columns
    own a row, as in the reference). Row t is then widened to the columns
    ``owner(t) - k .. owner(t) + k``, clipped to ``[0, n-1]``.

    Args:
        T: number of (padded) learner rows.
        N: number of (padded) demo columns.
        mask_k: half-width k >= 0 of the band (default 10).
        learner_lengths: optional ``(B,)`` integer lengths (a tensor, ints or a sequence
            of ints), each problem's m in [1, T] (default T).
        demo_lengths: optional ``(B,)`` integer lengths, each problem's n in [1, N]
            (default N). One of the two may be a single length for every problem.
        device: device of the result (default: the lengths' device, else CPU).

    Returns:
        Boolean band ``(T, N)``, or ``(B, T, N)`` when lengths are given (rows >= m and
        columns >= n are False).

    Example:
        >>> stretched_identity_band(4, 2, mask_k=0).int().tolist()
        [[1, 0], [1, 0], [0, 1], [0, 1]]
        >>> stretched_identity_band(2, 4, mask_k=0).int().tolist()  # T < N: last T columns
        [[0, 0, 1, 0], [0, 0, 0, 1]]
    """
    check_int(T, "T", minimum=1)
    check_int(N, "N", minimum=1)
    check_int(mask_k, "mask_k", minimum=0)
    if device is None:
        ref = learner_lengths if isinstance(learner_lengths, Tensor) else demo_lengths
        device = ref.device if isinstance(ref, Tensor) else torch.device("cpu")
    device = torch.device(device)
    batched = learner_lengths is not None or demo_lengths is not None
    # the shared checks: integers only (never truncated), one per problem, in range
    m, n = (
        None if v is None else as_lengths_tensor(v, name, device).reshape(-1)
        for v, name in ((learner_lengths, "learner_lengths"), (demo_lengths, "demo_lengths"))
    )
    batch = torch.Size([max(v.numel() for v in (m, n) if v is not None)] if batched else [1])
    m = check_lengths(
        m, "learner_lengths", batch_shape=batch, max_len=T, device=device, dim_name="T"
    )
    n = check_lengths(n, "demo_lengths", batch_shape=batch, max_len=N, device=device)
    m = (m if m is not None else torch.tensor(T, device=device)).reshape(-1, 1)  # (B or 1, 1)
    n = (n if n is not None else torch.tensor(N, device=device)).reshape(-1, 1)
    t = torch.arange(T, device=device)  # (T,)
    q, r = m // n, m % n
    boundary = (n - r) * q  # rows owned by the first n - r columns (q rows each)
    owner = torch.where(
        t < boundary,
        t // q.clamp(min=1),
        (n - r) + (t - boundary) // (q + 1),
    )  # (B or 1, T)
    j = torch.arange(N, device=device)
    band = (j - owner[:, :, None]).abs() <= mask_k
    band = band & (j < n[:, :, None]) & (t[:, None] < m[:, :, None])
    return band if batched else band[0]


def problem_band(p: Problem, mask_k: int) -> Tensor:
    """The band of every problem of ``p``: ``(B, T, N)``, or ``(1, T, N)`` if not ragged."""
    B, T, N = p.shape
    band = stretched_identity_band(
        T, N, mask_k, learner_lengths=p.m, demo_lengths=p.n, device=p.cost.device
    )
    return band if band.dim() == 3 else band[None]


def threshold_rewards(
    cost: Tensor,
    *,
    threshold: float = 0.9,
    tau: float = 1.0,
    demo_lengths: Tensor | None = None,
    learner_lengths: Tensor | None = None,
    return_assignment: bool = False,
) -> Tensor | tuple[Tensor, Tensor]:
    """Threshold tracking of the current subgoal (the paper's "Threshold" baseline).

    With ``P[t, j] = exp(-C[t, j] / tau)`` and a subgoal index s starting at 0::

        r_t = (P[t, s] + s) / n;   if P[t, s] > threshold: s = min(s + 1, n - 1)

    (the update comes after the reward). The rule is strict: a probability exactly at
    the threshold does not advance. It is decided in log space, ``-C/tau > log(threshold)``
    in float64, so a tiny ``tau`` (where ``P`` itself underflows to 0) or
    ``threshold = 0`` (``P > 0``, true for every finite cost) is decided right; the
    per-step values are float64 too, so a ``tau`` below float32's range works on float32
    costs. Sequential in t: one vectorised step per learner frame, batched over problems.

    Args:
        cost: ``(..., T, N)`` cost.
        threshold: probability above which the tracker moves on (default 0.9), in [0, 1].
        tau: temperature of ``P`` (default 1; the reference uses 1).
        demo_lengths: optional int lengths broadcastable to the leading dims.
        learner_lengths: optional int lengths broadcastable to the leading dims.
        return_assignment: also return the tracking indicator ``(..., T, N)`` (1 at
            ``(t, s_t)``).

    Returns:
        Rewards ``(..., T)`` in the cost's dtype, in [0, 1] (0 on padded steps).

    With the value checks off (:func:`~orca_torch.functional.value_checks`), a problem with
    a NaN or ``-inf`` among its valid costs (or a ``-C / tau`` that overflows to ``+inf``)
    gets NaN rewards at its valid steps, and only that problem; a ``+inf`` cost is P = 0,
    which never advances the tracker (not even with ``threshold = 0``).

    Example:
        >>> c = torch.tensor([[0.0, 5.0], [5.0, 0.0], [5.0, 0.0]])
        >>> threshold_rewards(c).tolist()  # s: 0 -> 1 after step 0, then stays at 1
        [0.5, 1.0, 1.0]
    """
    threshold = check_probability(threshold, "threshold")
    tau = check_positive_scalar(tau, "tau")
    # P > threshold  <=>  log P = -C / tau > log(threshold); log(0) = -inf
    log_threshold = math.log(threshold) if threshold > 0.0 else -math.inf
    p = prepare_problem(cost, demo_lengths, learner_lengths)
    c = p.cost
    B, T, N = p.shape
    n, _ = lengths_or_full(p)
    s = torch.zeros((B, 1), dtype=torch.long, device=c.device)
    last = (n - 1)[:, None]
    subgoals = torch.empty((B, T), dtype=torch.long, device=c.device)
    log_probs = torch.empty((B, T), dtype=torch.float64, device=c.device)
    for t in range(T):
        subgoals[:, t : t + 1] = s
        ct = c[:, t].gather(1, s)  # (B, 1)
        lp = ct.double() / -tau  # float64: tiny tau stays > 0
        log_probs[:, t : t + 1] = lp
        if threshold > 0.0:
            advance = lp > log_threshold
        else:  # P > 0 for every cost below +inf, even where -C/tau overflows to -inf
            advance = ct < math.inf  # (a +inf cost is P = 0: no advance)
        s = torch.where(advance, torch.minimum(s + 1, last), s)
    rewards = (log_probs.exp() + subgoals) / n[:, None]
    rv = row_valid(p)
    if rv is not None:
        rewards = rewards.masked_fill(~rv, 0.0)
    rewards = _poison_rewards(p, rewards, tau)
    check_problem_finite(p, rewards, ("tau", tau))
    if not return_assignment:
        return p.finish(rewards)
    assign = torch.zeros_like(c).scatter_(2, subgoals[:, :, None], 1.0)
    if rv is not None:
        assign = assign * rv[:, :, None]
    # (value checks off: NaN on the valid rows of a problem whose rewards are NaN)
    assign = assign.masked_fill(torch.isnan(rewards)[:, :, None], math.nan)
    return p.finish(rewards), p.finish(assign)


def final_frame_rewards(
    cost: Tensor,
    *,
    demo_lengths: Tensor | None = None,
    learner_lengths: Tensor | None = None,
    return_assignment: bool = False,
) -> Tensor | tuple[Tensor, Tensor]:
    """Distance to the demo's last frame: ``r_t = -C[t, n-1]``.

    Args:
        cost: ``(..., T, N)`` cost.
        demo_lengths: optional int lengths; each problem's last frame is column n-1.
        learner_lengths: optional int lengths (padded steps get 0).
        return_assignment: also return the indicator of column n-1 ``(..., T, N)``.

    Returns:
        Rewards ``(..., T)`` in the cost's dtype.

    Example:
        >>> final_frame_rewards(torch.tensor([[0.3, 0.5], [0.2, 0.25]])).tolist()
        [-0.5, -0.25]
    """
    p = prepare_problem(cost, demo_lengths, learner_lengths)
    c = p.cost
    B, T, N = p.shape
    n, _ = lengths_or_full(p)
    idx = (n - 1).view(B, 1, 1).expand(B, T, 1)
    rewards = -c.gather(2, idx)[..., 0]  # padded rows of c are 0 already
    rewards = _poison_rewards(p, rewards)
    check_problem_finite(p, rewards)
    if not return_assignment:
        return p.finish(rewards)
    assign = torch.zeros_like(c).scatter_(2, idx, 1.0)
    rv = row_valid(p)
    if rv is not None:
        assign = assign * rv[:, :, None]
    return p.finish(rewards), p.finish(assign)


def even_rewards(
    cost: Tensor,
    *,
    mask_k: int = 10,
    demo_lengths: Tensor | None = None,
    learner_lengths: Tensor | None = None,
    return_assignment: bool = False,
) -> Tensor | tuple[Tensor, Tensor]:
    """The stretched-identity band without OT, row-normalised (the paper's "Even").

    ``r_t = -sum_j band[t, j] C[t, j] / sum_j band[t, j]`` with the band of
    :func:`stretched_identity_band`.

    Args:
        cost: ``(..., T, N)`` cost.
        mask_k: half-width of the band (default 10).
        demo_lengths: optional int lengths broadcastable to the leading dims.
        learner_lengths: optional int lengths (padded steps get 0).
        return_assignment: also return the row-normalised band ``(..., T, N)``.

    Returns:
        Rewards ``(..., T)`` in the cost's dtype.

    Example:
        >>> even_rewards(torch.tensor([[1.0, 3.0], [5.0, 7.0]]), mask_k=0).tolist()
        [-1.0, -7.0]
    """
    mask_k = check_int(mask_k, "mask_k", minimum=0)
    p = prepare_problem(cost, demo_lengths, learner_lengths)
    c = p.cost
    band = problem_band(p, mask_k).to(c.dtype)  # (B or 1, T, N)
    weights = band / band.sum(-1, keepdim=True).clamp(min=1.0)
    rewards = -torch.einsum("btn,btn->bt", weights.expand_as(c), c)
    rewards = _poison_rewards(p, rewards)
    check_problem_finite(p, rewards)
    if not return_assignment:
        return p.finish(rewards)
    return p.finish(rewards), p.finish(weights.expand_as(c))


register_reward_fn("threshold", threshold_rewards, options=("threshold", "tau"), causal=True)
register_reward_fn("final_frame", final_frame_rewards, causal=True)
register_reward_fn("even", even_rewards, options=("mask_k",), causal=False)
