"""Reward shapes of ORCA with a cost unit taken from the demo itself.

ORCA's log reward is a sum over the N subgoals: with the hard recursion,
``tau * log cov[t, j] = -D[t, j]``, where ``D[t, j]`` is the smallest summed cost of
matching subgoals ``0..j`` in order to learner frames up to ``t`` (the last column: with
subgoal ``N-1`` matched at frame ``t`` itself). Rewards ``exp(-D / tau)`` therefore span many
orders of magnitude, and how many depends on N, on tau and on the cost's units: on
Metaworld state features with training's ``tau = 10`` the in-order expert earns 30x to
10^21 times a random policy (benchmarks/quality.py), more the longer the demo. The
functions here remove those dependencies:

* :func:`demo_cost_scale` measures the demo's own cost unit ``s``: the median cost between
  two of its frames (a "typical mismatch");
* :func:`calibrated_log_rewards` gives ORCA's log rewards at the temperature ``n s / k``:
  ``-k`` times the in-order cost per subgoal in that unit, whatever ``tau`` and N;
* :func:`orca_progress_rewards` mixes that (sharper) reward with the mean in-order quality
  of every subgoal reached so far, a dense progress term;
* :func:`pool_scaled_log_rewards` gives per-demo log rewards the shape of a named scale
  (``"bounded"``: ``log r / n``, ``"calibrated"``) and pools them over demos: the one step
  between ORCA's per-demo log rewards and a module's constant factor, for whole episodes
  and for one streamed step alike.

Both shapes are in ``[0, 1]`` (1 for a perfect match). They are pure functions of tensors
with any leading batch dims; the reward modules call them and multiply them by a
first-episode factor (``SequenceReward(..., scale="calibrated" | "progress")``).
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

from orca_torch.functional._checks import value_checks_enabled
from orca_torch.functional.pool import POOL_MODES, pool_demos
from orca_torch.functional.utils import describe

__all__ = [
    "LOG_SHAPED_SCALES",
    "calibrated_log_rewards",
    "demo_cost_scale",
    "orca_progress_rewards",
    "pool_scaled_log_rewards",
]

#: the named scales :func:`pool_scaled_log_rewards` shapes (None and numbers have no shape)
LOG_SHAPED_SCALES = ("bounded", "calibrated")

#: ``k`` of :func:`calibrated_log_rewards`: a typical mismatch on every subgoal is paid
#: ``e^-k``. Chosen on the reward-quality suite (benchmarks/quality.py, context 1 / 3):
#: k = 3, 5, 8 rank complete-but-slow trajectories first in 55/62%, 70/80%, 85/88% of
#: cases while the in-order / random return ratio grows to 12-14x, 68-84x, 900-1300x
#: (median of the trials' largest random return); every other failure mode is 100% from 3.
CALIBRATED_SHARPNESS = 5.0
#: ``k`` of :func:`orca_progress_rewards`' completion term (same origin: with k_q = 3-6 and
#: w = 0.1-0.2, k = 8-15 ranks complete-but-slow trajectories first in 78-88% of cases at a
#: return ratio of 8-58x)
PROGRESS_SHARPNESS = 10.0
#: ``k_q`` of its progress term: a subgoal matched at the typical mismatch counts ``e^-k_q``
PROGRESS_SUBGOAL_SHARPNESS = 4.0
#: ``w``, the weight of its progress term
PROGRESS_WEIGHT = 0.1


def _check_lengths(lengths: Tensor | None, size: int | None, what: str) -> None:
    """Integer lengths in ``[1, size]`` (``>= 1`` when size is None)."""
    if lengths is None:
        return
    if not isinstance(lengths, Tensor) or lengths.is_floating_point() or (
        lengths.dtype == torch.bool
    ):
        got = describe(lengths) if isinstance(lengths, Tensor) else type(lengths).__name__
        raise TypeError(f"{what} must be an integer tensor, got {got}.")
    if not value_checks_enabled() or lengths.numel() == 0:
        return
    if bool((lengths < 1).any()) or (size is not None and bool((lengths > size).any())):
        bound = f"lie in [1, {size}]" if size is not None else "be >= 1"
        raise ValueError(f"{what} must {bound}, got {lengths.tolist()}.")


def demo_cost_scale(self_cost: Tensor, lengths: Tensor | None = None) -> Tensor:
    """The median cost between two different frames of each demo: its own cost unit.

    Args:
        self_cost: ``(..., N, N)`` the cost of each demo against itself (e.g.
            ``cost_matrix(demo, demo)``), padded after ``lengths`` on both axes.
        lengths: integer tensor broadcastable to the leading dims, the valid frames of each
            demo; None: all N.

    Returns:
        ``(...)`` the median (torch's: the lower of the two middle values for an even count)
        of the off-diagonal valid entries, in the cost's dtype; 0 where a demo has no two
        frames (length 1). Padding, whatever its values, changes nothing.

    Example:
        >>> import torch
        >>> demo = torch.tensor([[0.0], [1.0], [3.0]])  # 3 frames on a line
        >>> cost = (demo - demo.T).abs()                # distances 1, 2, 3 (each twice)
        >>> float(demo_cost_scale(cost))
        2.0
    """
    if not isinstance(self_cost, Tensor) or not self_cost.is_floating_point():
        got = describe(self_cost) if isinstance(self_cost, Tensor) else type(self_cost).__name__
        raise TypeError(f"self_cost must be a floating tensor (..., N, N), got {got}.")
    if self_cost.dim() < 2 or self_cost.shape[-1] != self_cost.shape[-2]:
        raise ValueError(f"self_cost must have shape (..., N, N), got {describe(self_cost)}.")
    N = self_cost.shape[-1]
    lead = self_cost.shape[:-2]
    _check_lengths(lengths, N, "lengths")
    n = torch.full(lead, N, dtype=torch.long, device=self_cost.device)
    if lengths is not None:
        n = torch.broadcast_to(lengths.to(self_cost.device).long(), lead)
    idx = torch.arange(N, device=self_cost.device)
    inside = idx < n[..., None]  # (..., N)
    valid = inside[..., :, None] & inside[..., None, :] & (idx[:, None] != idx[None, :])
    flat = self_cost.masked_fill(~valid, math.nan).reshape(*lead, N * N)
    if N * N == 0 or flat.numel() == 0:
        return self_cost.new_zeros(lead)
    med = torch.nanmedian(flat, dim=-1).values
    return torch.where(n > 1, med, torch.zeros_like(med))


def _positive(value: float, name: str, *, zero_ok: bool = False) -> float:
    ok = isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)
    if not ok or value < 0 or (value == 0 and not zero_ok):
        bound = ">= 0" if zero_ok else "> 0"
        raise ValueError(f"{name} must be a finite number {bound}, got {value!r}.")
    return float(value)


def _prepare(x: Tensor, cost_scale, what: str, lead_dims: int):
    """Checks ``x`` and returns ``(s, n)`` broadcast to its leading dims ``(...)``."""
    if not isinstance(x, Tensor) or not x.is_floating_point():
        got = describe(x) if isinstance(x, Tensor) else type(x).__name__
        raise TypeError(f"{what} must be a floating tensor, got {got}.")
    if x.dim() < lead_dims or (lead_dims == 2 and x.shape[-1] == 0):
        shape = "(..., T, N) with N >= 1" if lead_dims == 2 else "(..., T)"
        raise ValueError(f"{what} must have shape {shape}, got {describe(x)}.")
    lead = x.shape[:-lead_dims]
    s = torch.as_tensor(cost_scale, device=x.device, dtype=x.dtype)
    try:
        s = torch.broadcast_to(s, lead)
    except RuntimeError:
        raise ValueError(
            f"cost_scale must broadcast to the leading dims {tuple(lead)}, got {describe(s)}."
        ) from None
    if value_checks_enabled() and bool(torch.isnan(s).any()):
        raise ValueError("cost_scale holds NaN; compute it with demo_cost_scale on finite costs.")
    return s, lead


def _lengths(demo_lengths, lead, N: int | None, device) -> Tensor | None:
    if demo_lengths is None:
        return None
    _check_lengths(demo_lengths, N, "demo_lengths")
    try:
        return torch.broadcast_to(demo_lengths.to(device).long(), lead)
    except RuntimeError:
        raise ValueError(
            f"demo_lengths must broadcast to the leading dims {tuple(lead)}, got "
            f"{describe(demo_lengths)}."
        ) from None


def _factor(s: Tensor, n: Tensor | float, k: float, tau: float) -> Tensor:
    """``k tau / (n s)`` where ``s > 0``, else 1 (keep ``tau``)."""
    return torch.where(s > 0, k * tau / (n * s.clamp_min(1e-300)), torch.ones_like(s))


def calibrated_log_rewards(
    log_rewards: Tensor,
    cost_scale: Tensor | float,
    demo_lengths: Tensor | int,
    *,
    tau: float = 1.0,
    sharpness: float = CALIBRATED_SHARPNESS,
) -> Tensor:
    r"""ORCA's log rewards at the temperature ``n s / k``, from those at ``tau``.

    .. math:: \log r^*_t = \frac{k\,\tau}{n\,s} \log r_t = -k\,\frac{D_t}{n\,s}

    With the hard recursion ``-tau log r_t = D_t`` is the in-order matching cost of the n
    subgoals, so ``r* = exp(-k D_t / (n s))`` is ORCA at temperature ``n s / k`` exactly:
    ``tau`` cancels, and paying the demo's typical mismatch ``s`` on every subgoal costs
    ``e^-k``, whatever n and the cost's units. (``"bounded"`` is the case ``k tau / s = 1``.)
    With a smooth recursion its log rewards are rescaled the same way.

    Args:
        log_rewards: ``(..., T)`` ORCA's log rewards at ``tau`` (``-inf`` on padding).
        cost_scale: the demo's cost unit ``s`` (:func:`demo_cost_scale`), broadcastable to
            the leading dims ``(...)``. Where ``s <= 0`` (a demo of one frame, or one that
            never moves, has no unit of its own) the log rewards are kept at ``tau``.
        demo_lengths: the demo length ``n`` of each problem: an int, or an integer tensor
            broadcastable to the leading dims.
        tau: the temperature ``log_rewards`` were computed at (> 0).
        sharpness: ``k`` > 0.

    Returns:
        ``(..., T)`` log rewards ``<= 0`` where ``log_rewards <= 0``, in ``log_rewards``'s
        dtype (``-inf`` stays ``-inf``).

    Example:
        >>> import torch
        >>> from orca_torch.functional import cost_matrix, orca_rewards
        >>> demo = torch.linspace(0, 1, 6)[:, None]
        >>> walk = torch.stack([demo, demo.flip(0)])            # in order, reversed
        >>> logr = orca_rewards(cost_matrix(walk, demo, metric="euclidean"), log=True)
        >>> s = demo_cost_scale(cost_matrix(demo, demo, metric="euclidean"))
        >>> r = calibrated_log_rewards(logr, s, 6).exp()        # (2, 6)
        >>> bool(r[0].sum() > r[1].sum()), float(r[0, -1])      # a perfect match ends at 1
        (True, 1.0)
    """
    tau = _positive(tau, "tau")
    k = _positive(sharpness, "sharpness")
    s, lead = _prepare(log_rewards, cost_scale, "log_rewards", 1)
    if isinstance(demo_lengths, int) and not isinstance(demo_lengths, bool):
        demo_lengths = torch.tensor(demo_lengths)
    if not isinstance(demo_lengths, Tensor):
        raise TypeError(
            f"demo_lengths must be an int or an integer tensor, got {type(demo_lengths).__name__}."
        )
    n = _lengths(demo_lengths, lead, None, log_rewards.device)
    return log_rewards * _factor(s, n.to(s.dtype), k, tau)[..., None]


def orca_progress_rewards(
    log_coverage: Tensor,
    cost_scale: Tensor | float,
    *,
    tau: float = 1.0,
    demo_lengths: Tensor | None = None,
    sharpness: float = PROGRESS_SHARPNESS,
    subgoal_sharpness: float = PROGRESS_SUBGOAL_SHARPNESS,
    progress_weight: float = PROGRESS_WEIGHT,
) -> Tensor:
    r"""A sharp calibrated ORCA reward plus the mean in-order quality of the subgoals so far.

    From the log coverage ``L`` at temperature ``tau`` (:func:`orca_coverage`), with ``n``
    the demo's length, ``s`` its cost unit (:func:`demo_cost_scale`) and ``L[t, -1] = 0``:

    .. math::

        q_{t,j} = \exp\Big(\frac{k_q\,\tau}{s}\,(L_{t,j} - L_{t,j-1})\Big), \qquad
        r_t = (1 - w)\,\exp\Big(\frac{k\,\tau}{n\,s} L_{t,n-1}\Big)
              + \frac{w}{n} \sum_{j<n} q_{t,j}

    The first term is ORCA's reward at temperature ``n s / k``
    (:func:`calibrated_log_rewards`): all subgoals in order and now at the last. In the
    second, ``-tau (L[t, j] - L[t, j-1])`` is what covering subgoal j adds to the cheapest
    in-order cover of ``0..j-1`` by step t (columns ``j < n-1`` accumulate over time, as in
    ORCA; the last is the cost of the current frame to the last subgoal), so ``q[t, j]`` is
    how well subgoal j has been reached in order, ``e^-k_q`` at the typical mismatch, and
    their mean is a progress in ``[0, 1]`` that stays once reached. It keeps the reward of
    a trajectory that is not yet near the end from vanishing under the sharp first term,
    which is what ranks completed trajectories above those stopping short.

    Args:
        log_coverage: ``(..., T, N)`` ORCA's log coverage at ``tau`` (``-inf`` on padding).
        cost_scale: the demo's cost unit ``s``, broadcastable to the leading dims ``(...)``;
            where ``s <= 0`` both terms use the coverage at ``tau`` as it is.
        tau: the temperature ``log_coverage`` was computed at (> 0).
        demo_lengths: integer tensor broadcastable to the leading dims, each problem's valid
            demo columns ``n``; None: all N.
        sharpness: ``k`` > 0 of the completion term.
        subgoal_sharpness: ``k_q`` > 0 of the progress term.
        progress_weight: ``w`` in ``[0, 1]``.

    Returns:
        ``(..., T)`` rewards in ``[0, 1]`` (1 only for a perfect in-order match), 0 on padded
        learner steps (coverage ``-inf``), in ``log_coverage``'s dtype.

    Example:
        >>> import torch
        >>> from orca_torch.functional import cost_matrix, orca_coverage
        >>> demo = torch.linspace(0, 1, 6)[:, None]
        >>> walk = torch.stack([demo, demo.flip(0)])            # in order, reversed
        >>> L = orca_coverage(cost_matrix(walk, demo, metric="euclidean"))  # (2, 6, 6)
        >>> s = demo_cost_scale(cost_matrix(demo, demo, metric="euclidean"))
        >>> r = orca_progress_rewards(L, s)                      # (2, 6)
        >>> bool(r[0].sum() > r[1].sum()), float(r[0, -1])
        (True, 1.0)
    """
    tau = _positive(tau, "tau")
    k = _positive(sharpness, "sharpness")
    kq = _positive(subgoal_sharpness, "subgoal_sharpness")
    w = _positive(progress_weight, "progress_weight", zero_ok=True)
    if w > 1:
        raise ValueError(f"progress_weight must be in [0, 1], got {progress_weight!r}.")
    s, lead = _prepare(log_coverage, cost_scale, "log_coverage", 2)
    N = log_coverage.shape[-1]
    device, dtype = log_coverage.device, log_coverage.dtype
    n = _lengths(demo_lengths, lead, N, device)
    if n is None:
        n = torch.full(lead, N, dtype=torch.long, device=device)
    nf = n.to(dtype)
    inside = torch.arange(N, device=device) < n[..., None]  # (..., N)
    L = log_coverage.masked_fill(~inside[..., None, :], -math.inf)
    last = torch.gather(L, -1, (n - 1)[..., None, None].expand(*L.shape[:-1], 1))[..., 0]
    complete = (last * _factor(s, nf, k, tau)[..., None]).exp()  # (..., T)
    prev = torch.cat([torch.zeros_like(L[..., :1]), L[..., :-1]], -1)
    step = (L - prev).masked_fill(~torch.isfinite(L), -math.inf)  # -inf - -inf: not reached
    q = (step * _factor(s, torch.ones_like(nf), kq, tau)[..., None, None]).exp()
    progress = q.sum(-1) / nf[..., None]
    return (1.0 - w) * complete + w * progress


def pool_scaled_log_rewards(
    log_rewards: Tensor,
    *,
    scale: str | float | None = None,
    demo_lengths: Tensor | None = None,
    cost_scale: Tensor | float | None = None,
    tau: float = 1.0,
    pool: str = "step",
    learner_mask: Tensor | None = None,
) -> tuple[Tensor, Tensor]:
    """Per-demo log rewards, shaped as ``scale`` says and pooled over demos.

    The step between ORCA's log rewards against every demo and a module's constant factor
    (:class:`~orca_torch.SequenceReward` multiplies the result by it and checks it): the
    same for whole episodes ``(B, D, T)`` and for one streamed step ``(M, D, 1)``
    (:class:`~orca_torch.transforms.ORCARewardTransform`).

    * ``scale=None`` or a number: the log rewards as they are (a number is a factor,
      applied after pooling);
    * ``"bounded"``: ``log r / n_d``, each demo's per-subgoal geometric mean;
    * ``"calibrated"``: :func:`calibrated_log_rewards` with ``cost_scale`` and ``tau``.

    Then padded learner steps (``learner_mask`` False) are set to ``-inf`` and the demos are
    pooled with :func:`~orca_torch.functional.pool_demos` (``pool="step"``: the max per
    step; ``"trajectory"``: the demo whose rewards sum highest); one demo is kept as it is.

    Args:
        log_rewards: ``(..., D, T)`` log rewards against D demos.
        scale: None, a number, ``"bounded"`` or ``"calibrated"`` (the first-episode factor
            of ``"calibrated"`` is the caller's; ``"progress"`` is shaped from the coverage,
            :func:`orca_progress_rewards`, not from log rewards).
        demo_lengths: integer tensor broadcastable to ``(..., D)``, each demo's length
            ``n_d``; needed by ``"bounded"`` and ``"calibrated"``.
        cost_scale: each demo's cost unit, broadcastable to ``(..., D)``; ``"calibrated"``.
        tau: the temperature the log rewards were computed at; ``"calibrated"``.
        pool: ``"step"`` or ``"trajectory"``.
        learner_mask: ``(..., T)`` bool, True at valid steps; None: all valid.

    Returns:
        ``(pooled, demo_index)``: pooled log rewards ``(..., T)`` (``-inf`` on padding) in
        ``log_rewards``' dtype, and the demo chosen, ``(...)`` for ``"trajectory"`` or
        ``(..., T)`` for ``"step"``.

    Example:
        >>> import torch
        >>> logr = torch.tensor([[[-6.0, -3.0], [-3.0, -2.0]]])  # (B=1, D=2, T=2)
        >>> pooled, index = pool_scaled_log_rewards(
        ...     logr, scale="bounded", demo_lengths=torch.tensor([6, 2]))
        >>> pooled, index                                         # -6/6, then -2/2
        (tensor([[-1.0000, -0.5000]]), tensor([[0, 0]]))
    """
    if not isinstance(log_rewards, Tensor) or not log_rewards.is_floating_point():
        got = describe(log_rewards) if isinstance(log_rewards, Tensor) else type(
            log_rewards).__name__
        raise TypeError(f"log_rewards must be a floating tensor (..., D, T), got {got}.")
    if log_rewards.dim() < 2 or 0 in log_rewards.shape[-2:]:
        raise ValueError(
            f"log_rewards must have shape (..., D, T) with D >= 1 demos and T >= 1 steps, "
            f"got {describe(log_rewards)}."
        )
    if pool not in POOL_MODES:
        raise ValueError(f"pool must be one of {list(POOL_MODES)}, got {pool!r}.")
    lead = log_rewards.shape[:-1]  # (..., D)
    numeric = isinstance(scale, (int, float)) and not isinstance(scale, bool)
    if scale is None or numeric:
        r = log_rewards
    elif scale in LOG_SHAPED_SCALES:
        if demo_lengths is None:
            raise ValueError(f"scale={scale!r} needs demo_lengths (each demo's length n_d).")
        if scale == "bounded":
            n = _lengths(demo_lengths, lead, None, log_rewards.device)
            r = log_rewards / n.to(log_rewards.dtype)[..., None]
        else:
            if cost_scale is None:
                raise ValueError("scale='calibrated' needs cost_scale (demo_cost_scale).")
            r = calibrated_log_rewards(log_rewards, cost_scale, demo_lengths, tau=tau)
    else:
        raise ValueError(
            f"scale must be None, a number or one of {list(LOG_SHAPED_SCALES)}, got "
            f"{scale!r} (scale='progress' is shaped from the coverage: "
            f"orca_progress_rewards)."
        )
    mask = None
    if learner_mask is not None:
        mask = torch.broadcast_to(learner_mask, (*lead[:-1], log_rewards.shape[-1]))
        r = r.masked_fill(~mask[..., None, :], -math.inf)
    if r.shape[-2] == 1:
        shape = lead[:-1] if pool == "trajectory" else (*lead[:-1], r.shape[-1])
        return r[..., 0, :], torch.zeros(shape, dtype=torch.long, device=r.device)
    return pool_demos(r, mode=pool, learner_mask=mask, log=True)
