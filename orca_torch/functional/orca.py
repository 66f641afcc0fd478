"""ORCA: ordered coverage alignment rewards, exact and batched, in log space.

For learner frames ``o_0..o_{T-1}`` and demo frames (subgoals) ``q_0..q_{N-1}`` with cost
``C[t, j]`` and probability ``P[t, j] = exp(-C[t, j] / tau)``, the ordered coverage
``cov[t, j]`` is the probability that ``o_0..o_t`` covered ``q_0..q_j`` in order::

    cov[t, 0] = max(cov[t-1, 0], P[t, 0])                       (cov[-1, .] = 0)
    cov[t, j] = max(cov[t-1, j], cov[t, j-1] * P[t, j])        for 1 <= j <= N-2
    cov[t, N-1] = cov[t, N-2] * P[t, N-1]                       (last column not accumulated)

and the reward is ``r_t = cov[t, N-1]`` (``P[t, 0]`` when ``N = 1``).

In log space (``L = log cov``, ``logP = -C / tau``) every column is a cumulative maximum over
learner time, ``L[:, j] = cummax_t(L[:, j-1] + logP[:, j])``, so the matrix is ``N - 1``
vectorised scans and never underflows. The smooth variant replaces ``max(a, b)`` by
``gamma * log(exp(a / gamma) + exp(b / gamma))``, i.e. ``cummax`` by
``gamma * logcumsumexp(. / gamma)``; it is differentiable everywhere and tends to the hard
variant as ``gamma -> 0`` (it is an upper bound, within ``gamma * log(T * N)`` of it).

On CPU, without gradients, the hard variant runs in a small C kernel (see
:mod:`orca_torch.functional._native`) that is exact like the torch path and about an order of
magnitude faster; the torch path is the fallback and the one used on CUDA, for autograd, for
``smooth > 0`` and under ``torch.compile``.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

from orca_torch.functional import _checks, _native

__all__ = ["orca_rewards", "orca_coverage", "orca_stream_step", "orca_stream_init"]

_BACKENDS = ("auto", "torch", "native")


# ----------------------------------------------------------------------------- helpers
def _prepare(
    cost: object,
    tau: object,
    demo_lengths: object,
    learner_lengths: object,
    smooth: object,
) -> tuple[Tensor, float, Tensor | None, Tensor | None, float]:
    cost, n, t = _checks.check_cost_and_lengths(cost, demo_lengths, learner_lengths)
    tau_f = _checks.check_positive_scalar(tau, "tau")
    smooth_f = _checks.check_nonnegative_scalar(smooth, "smooth")
    return cost, tau_f, n, t, smooth_f


def _log_probs(cost: Tensor, tau: float, n: Tensor | None, t: Tensor | None) -> Tensor:
    """``-cost / tau`` in the compute dtype, padding (beyond the lengths) set to 0."""
    logp = cost.to(_checks.compute_dtype(cost)) * (-1.0 / tau)
    T, N = cost.shape[-2:]
    if n is not None:
        cols = torch.arange(N, device=cost.device)
        logp = logp.masked_fill(cols >= n[..., None, None], 0.0)
    if t is not None:
        rows = torch.arange(T, device=cost.device)
        logp = logp.masked_fill((rows >= t[..., None])[..., None], 0.0)
    # a +inf cost (probability 0) would be absorbed by the max and go unnoticed in the
    # rewards, so the torch path checks every valid entry (the native kernel does the same)
    _checks.raise_if_nonfinite(logp, lambda: _masked(cost, n, t))
    return logp


def _scan(v: Tensor, smooth: float) -> Tensor:
    """Cumulative (soft) maximum along the last dim."""
    if smooth == 0.0:
        return torch.cummax(v, dim=-1).values
    return torch.logcumsumexp(v * (1.0 / smooth), dim=-1) * smooth


def _torch_log_coverage(logp: Tensor, n: Tensor | None, smooth: float) -> Tensor:
    """Log coverage ``(..., T, N)``: columns 0..n-2 accumulated, column n-1 not, rest -inf."""
    N = logp.shape[-1]
    cols = logp.movedim(-1, 0)  # (N, ..., T): each column scanned along T
    acc: list[Tensor] = []
    if N > 1:
        acc.append(_scan(cols[0], smooth))
        for j in range(1, N - 1):
            acc.append(_scan(acc[-1] + cols[j], smooth))
    if n is None:
        last = acc[-1] + cols[N - 1] if N > 1 else cols[0]
        return torch.stack([*acc, last], dim=-1)
    # ragged: problem m keeps columns < n_m - 1 accumulated, column n_m - 1 = acc[n-2] + logp
    acc_t = torch.stack(acc, dim=-1) if N > 1 else logp.new_zeros(logp.shape[:-1] + (1,))
    index_shape = (*logp.shape[:-1], 1)
    prev = torch.gather(acc_t, -1, (n - 2).clamp(min=0)[..., None, None].expand(index_shape))
    prev = prev.masked_fill((n == 1)[..., None, None], 0.0)
    idx_last = (n - 1)[..., None, None].expand(index_shape)
    last = prev + torch.gather(logp, -1, idx_last)  # (..., T, 1)
    full = torch.cat([acc_t[..., : N - 1], torch.full_like(last, -math.inf)], dim=-1)
    beyond = torch.arange(N, device=logp.device) >= (n - 1)[..., None, None]
    full = full.masked_fill(beyond, -math.inf)
    return full.scatter(-1, idx_last, last)


def _torch_log_rewards(logp: Tensor, n: Tensor | None, smooth: float) -> Tensor:
    """Log rewards ``(..., T)`` without materialising the coverage matrix when possible."""
    N = logp.shape[-1]
    if N == 1:
        return logp[..., 0]
    cols_tn = logp.movedim(-1, 0)  # (N, ..., T)
    L = _scan(cols_tn[0], smooth)
    if n is None:
        for j in range(1, N - 1):
            L = _scan(L + cols_tn[j], smooth)
        return L + cols_tn[N - 1]
    # ragged: record column n-2 for each problem as the scan passes it
    nm2 = n[..., None] - 2  # (..., 1)
    rec = torch.where(nm2 <= 0, L, torch.zeros_like(L))
    for j in range(1, N - 1):
        L = _scan(L + cols_tn[j], smooth)
        rec = torch.where(nm2 == j, L, rec)
    last = torch.gather(logp, -1, (n - 1)[..., None, None].expand(*logp.shape[:-1], 1))[..., 0]
    return torch.where(n[..., None] == 1, last, rec + last)


def _exp(logr: Tensor) -> Tensor:
    """``exp``; float32 goes through float64, whose exp has no slow path until -708.

    (float32 ``exp`` is 10-50x slower for arguments below about -87.3, where ORCA's log
    rewards usually are; the float64 detour is exact and costs a conversion.)
    """
    if logr.dtype == torch.float32 and logr.device.type == "cpu":
        return logr.double().exp().float()
    return logr.exp()


def _choose_backend(backend: str, cost: Tensor, smooth: float) -> str:
    _checks.check_choice(backend, "backend", _BACKENDS)
    needs_grad = torch.is_grad_enabled() and cost.requires_grad
    reason = None
    if cost.device.type != "cpu":
        reason = f"the cost is on {cost.device}"
    elif smooth > 0:
        reason = "smooth > 0"
    elif needs_grad:
        reason = "the cost requires grad"
    elif torch.compiler.is_compiling():
        reason = "torch.compile is tracing"
    elif not _native.available():
        reason = f"the native kernel is unavailable ({_native.unavailable_reason()})"
    if backend == "native" and reason is not None:
        raise ValueError(
            f"backend='native' cannot be used because {reason}; it runs the hard variant on "
            f"CPU tensors without gradients. Use backend='auto' or 'torch'."
        )
    if backend == "auto":
        return "torch" if reason is not None else "native"
    return backend


# ----------------------------------------------------------------------------- public API
def orca_rewards(
    cost: Tensor,
    *,
    tau: float = 1.0,
    demo_lengths: Tensor | None = None,
    learner_lengths: Tensor | None = None,
    smooth: float = 0.0,
    log: bool = False,
    return_assignment: bool = False,
    backend: str = "auto",
) -> Tensor | tuple[Tensor, Tensor]:
    """ORCA rewards ``r_t = cov[t, N-1]`` for every learner frame.

    Args:
        cost: ``(..., T, N)`` cost between T learner frames and N demo frames, any leading
            dims (e.g. ``(B, D, T, N)`` for B rollouts and D demos). Floating point; half and
            bfloat16 are computed in float32.
        tau: temperature of ``P = exp(-C / tau)``. Default 1.
        demo_lengths: integer tensor broadcastable to the leading dims: the valid number of
            demo frames of each problem (demos padded at the end along N). Each problem uses
            its own last column; its padding, whatever its values, changes nothing.
        learner_lengths: the same along T for padded learner trajectories. ORCA is causal,
            so this only marks the padded steps, which get reward 0 (``-inf`` with
            ``log=True``); their cost values are ignored.
        smooth: 0 for the exact (hard max) recursion; ``gamma > 0`` replaces max by a
            temperature-gamma log-sum-exp (differentiable everywhere).
        log: return ``log r_t`` (finite even where ``r_t`` underflows).
        return_assignment: also return the coverage probabilities ``cov`` ``(..., T, N)``
            (``exp`` of :func:`orca_coverage`, 0 on padding) for heatmaps.
        backend: ``"auto"`` (native C kernel on CPU without grad for the hard variant, torch
            otherwise), ``"torch"`` or ``"native"`` (an error where it cannot run).

    Returns:
        Rewards ``(..., T)`` in the cost's dtype; with ``return_assignment`` a tuple
        ``(rewards, coverage)``.

    Raises:
        TypeError: non-tensor or non-floating cost, lengths of a wrong type.
        ValueError: fewer than 2 dims, T = 0 or N = 0, NaN/inf in the valid costs, tau <= 0
            or not finite, smooth < 0, lengths outside ``[1, N]`` (or ``[1, T]``) or not
            broadcastable, tensors on different devices.

    Example:
        >>> import torch
        >>> from orca_torch.functional import orca_rewards
        >>> cost = 1.0 - torch.eye(4)  # the learner visits the 4 subgoals in order
        >>> orca_rewards(cost, tau=0.1).argmax().item()
        3
    """
    cost, tau_f, n, t, smooth_f = _prepare(cost, tau, demo_lengths, learner_lengths, smooth)
    chosen = _choose_backend(backend, cost, smooth_f)
    if chosen == "native":
        logr, bad = _native.orca_log_rewards(cost, 1.0 / tau_f, n, t)
        if bad:  # the kernel saw a NaN/inf in the valid costs (or in -cost / tau)
            logr = logr + math.nan
    else:
        logr = _torch_log_rewards(_log_probs(cost, tau_f, n, t), n, smooth_f)
    _checks.raise_if_nonfinite(logr, lambda: _masked(cost, n, t))
    if t is not None:
        steps = torch.arange(cost.shape[-2], device=cost.device)
        logr = logr.masked_fill(steps >= t[..., None], -math.inf)
    out = (logr if log else _exp(logr)).to(cost.dtype)
    if not return_assignment:
        return out
    cov = _exp(_torch_log_coverage(_log_probs(cost, tau_f, n, t), n, smooth_f))
    if t is not None:
        rows = torch.arange(cost.shape[-2], device=cost.device)
        cov = cov.masked_fill((rows >= t[..., None])[..., None], 0.0)
    return out, cov.to(cost.dtype)


def _masked(cost: Tensor, n: Tensor | None, t: Tensor | None) -> Tensor:
    """The cost with its padding set to 0, so that error reports only see valid entries."""
    if n is None and t is None:
        return cost
    T, N = cost.shape[-2:]
    valid = torch.ones(cost.shape, dtype=torch.bool, device=cost.device)
    if n is not None:
        valid &= torch.arange(N, device=cost.device) < n[..., None, None]
    if t is not None:
        valid &= (torch.arange(T, device=cost.device) < t[..., None])[..., None]
    return cost.masked_fill(~valid, 0.0)


def orca_coverage(
    cost: Tensor,
    *,
    tau: float = 1.0,
    demo_lengths: Tensor | None = None,
    learner_lengths: Tensor | None = None,
    smooth: float = 0.0,
) -> Tensor:
    """The log ordered-coverage matrix ``log cov`` ``(..., T, N)``, for heatmaps and debugging.

    Columns ``0..n-2`` hold the accumulated coverage, column ``n-1`` the non-accumulated last
    column (so ``orca_coverage(...)[..., n-1].exp()`` are the rewards); padded demo columns
    and learner rows are ``-inf``. Arguments as in :func:`orca_rewards`.

    Example:
        >>> import torch
        >>> from orca_torch.functional import orca_coverage
        >>> orca_coverage(torch.zeros(2, 3)).exp()  # every probability is 1
        tensor([[1., 1., 1.],
                [1., 1., 1.]])
    """
    cost, tau_f, n, t, smooth_f = _prepare(cost, tau, demo_lengths, learner_lengths, smooth)
    L = _torch_log_coverage(_log_probs(cost, tau_f, n, t), n, smooth_f)
    if n is None:
        last = L[..., -1]
    else:
        last = torch.gather(L, -1, (n - 1)[..., None, None].expand(*L.shape[:-1], 1))[..., 0]
    _checks.raise_if_nonfinite(last, lambda: _masked(cost, n, t))
    if t is not None:
        rows = torch.arange(cost.shape[-2], device=cost.device)
        L = L.masked_fill((rows >= t[..., None])[..., None], -math.inf)
    return L.to(cost.dtype)


def orca_stream_init(
    batch_shape: tuple[int, ...] | torch.Size, num_demo_frames: int, *, device=None
) -> Tensor:
    """The streaming state of a fresh episode: ``log cov[-1, :N-1] = -inf``, shape ``(..., N-1)``.

    Equivalent to passing ``state=None`` to :func:`orca_stream_step`; useful to reset some
    environments of a batch (``state[done] = orca_stream_init(...)[done]``).
    """
    _checks.check_int(num_demo_frames, "num_demo_frames", minimum=1)
    return torch.full(
        (*batch_shape, num_demo_frames - 1), -math.inf, dtype=_state_dtype(device), device=device
    )


def _state_dtype(device) -> torch.dtype:
    """float64 for the streaming state, except where the device has none (Apple MPS)."""
    return torch.float32 if torch.device(device or "cpu").type == "mps" else torch.float64


def orca_stream_step(
    state: Tensor | None,
    cost_t: Tensor,
    *,
    tau: float = 1.0,
    demo_lengths: Tensor | None = None,
    smooth: float = 0.0,
    log: bool = False,
) -> tuple[Tensor, Tensor]:
    """One learner frame of ORCA: ``O(N)`` work and memory per problem.

    Row ``t`` of the coverage follows from row ``t-1`` (the state) by the recursion read
    along ``j``: ``x_j = max(a_j, x_{j-1} + b_j)`` with ``a = L[t-1]`` and ``b = logP[t]``.
    With ``S = cumsum(b)``, ``x_j - S_j = max(0, cummax_j(a - S))``, so one ``cumsum`` and one
    ``cummax`` give the whole row (for ``smooth > 0``, ``logcumsumexp`` replaces ``cummax``).
    The state is kept in float64, which bounds the rounding of that subtraction: the rewards
    equal :func:`orca_rewards` on the stacked costs to float64 precision.

    Args:
        state: ``None`` to start an episode, else the state returned by the previous step,
            ``(..., N-1)`` float64 (the accumulated log coverage of the previous row).
        cost_t: ``(..., N)`` cost of the new learner frame against the N demo frames.
        tau, demo_lengths, smooth, log: as in :func:`orca_rewards`.

    Returns:
        ``(reward_t, state)``: the reward ``(...)`` in ``cost_t``'s dtype (its log with
        ``log=True``) and the new state.

    Example:
        >>> import torch
        >>> from orca_torch.functional import orca_rewards, orca_stream_step
        >>> cost = torch.rand(3, 6, 4, dtype=torch.float64)
        >>> state, rs = None, []
        >>> for t in range(6):
        ...     r, state = orca_stream_step(state, cost[:, t])
        ...     rs.append(r)
        >>> torch.allclose(torch.stack(rs, -1), orca_rewards(cost))
        True
    """
    cost_t = _checks.check_float(_checks.check_tensor(cost_t, "cost_t"), "cost_t")
    if cost_t.dim() < 1 or cost_t.shape[-1] == 0:
        raise ValueError(
            f"cost_t must have shape (..., N) with N >= 1 demo frames, got "
            f"{_checks.describe(cost_t)}."
        )
    tau_f = _checks.check_positive_scalar(tau, "tau")
    smooth_f = _checks.check_nonnegative_scalar(smooth, "smooth")
    batch_shape, N = cost_t.shape[:-1], cost_t.shape[-1]
    n = _checks.check_lengths(
        demo_lengths, "demo_lengths", batch_shape=batch_shape, max_len=N, device=cost_t.device
    )
    if state is None:
        state = orca_stream_init(batch_shape, N, device=cost_t.device)
    else:
        _checks.check_tensor(state, "state")
        _checks.check_same_device(("cost_t", cost_t), ("state", state))
        if state.shape != (*batch_shape, N - 1):
            raise ValueError(
                f"state must have shape {(*batch_shape, N - 1)} (the cost_t leading dims and "
                f"N-1 = {N - 1}), got {tuple(state.shape)}. Start episodes with state=None."
            )
        state = state.to(_state_dtype(cost_t.device))
    b = cost_t.to(_state_dtype(cost_t.device)) * (-1.0 / tau_f)  # (..., N)
    if n is not None:
        b = b.masked_fill(torch.arange(N, device=b.device) >= n[..., None], 0.0)
    _checks.raise_if_nonfinite(b, cost_t, "cost_t")
    if N == 1:
        logr = b[..., 0]
        new_state = state
    else:
        S = torch.cumsum(b[..., : N - 1], dim=-1)
        if smooth_f == 0.0:
            y = torch.cummax(state - S, dim=-1).values.clamp(min=0.0)
            new_state = y + S
        else:
            z = torch.logcumsumexp((state - S) * (1.0 / smooth_f), dim=-1)
            new_state = torch.logaddexp(z, torch.zeros_like(z)) * smooth_f + S
        if n is None:
            logr = new_state[..., N - 2] + b[..., N - 1]
        else:
            prev = torch.gather(new_state, -1, (n - 2).clamp(min=0)[..., None])[..., 0]
            last = torch.gather(b, -1, (n - 1)[..., None])[..., 0]
            logr = torch.where(n == 1, last, prev + last)
    out = logr if log else _exp(logr)
    return out.to(cost_t.dtype), new_state
