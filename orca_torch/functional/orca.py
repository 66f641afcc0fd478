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

Backends (``backend=``):

* ``"native"``: C kernels on CPU (:mod:`orca_torch.functional._native`), hard and smooth,
  forward and backward (``torch.autograd.Function`` s). The hard forward uses the same float
  operations as the torch scan, so it gives the same bits; its backward puts the gradient
  where torch autograd of the ``cummax`` scan puts it (ties go to the later index, as in
  ``torch.cummax``), keeping one bit or byte per cell instead of N scans. The smooth
  backward recomputes the forward in segments from checkpoints (``ceil(T / K)`` rows per
  problem, at most one byte per cell; a lone rollout's by anti-diagonals, every K-th
  diagonal kept).
* ``"triton"``: Triton kernels on CUDA (:mod:`orca_torch.functional._triton`), hard and
  smooth, forward and backward; on CPU tensors only under ``TRITON_INTERPRET=1``.
* ``"torch"``: the column scans above in plain torch: any device, ``torch.compile``.
* ``"auto"``: native on CPU, triton on CUDA when it imports, torch otherwise and while
  ``torch.compile`` traces.

Which function (and which C kernels) a call reaches is written in one table,
:data:`_ROUTES`, keyed on the backend (from ``backend=`` and the device), whether the
native kernels can read the cost in place (its dtype and layout), whether a gradient is
needed, one rollout or a batch, whether lengths are given, and smooth or hard; one
function, :func:`_route`, reads it.
"""

from __future__ import annotations

import itertools
import math
import os

import torch
from torch import Tensor
from torch._C._functorch import peek_interpreter_stack as _ft_stack
from torch.autograd import forward_ad as _fwad

from orca_torch.functional import _checks, _native
from orca_torch.functional._checks import split_grad_scalar
from orca_torch.functional.utils import available_memory as _available_memory

__all__ = ["orca_rewards", "orca_coverage", "orca_stream_step", "orca_stream_init"]

_BACKENDS = ("auto", "torch", "native", "triton")
_HALF = (torch.float16, torch.bfloat16)


# ----------------------------------------------------------------------------- helpers
def _prepare(
    cost: object,
    tau: object,
    demo_lengths: object,
    learner_lengths: object,
    smooth: object,
) -> tuple[Tensor, float, Tensor | None, Tensor | None, Tensor | None, float]:
    cost, n, t = _checks.check_cost_and_lengths(cost, demo_lengths, learner_lengths)
    tau_value, tau_t = split_grad_scalar(tau, "tau")
    tau_f = _checks.check_positive_scalar(tau_value, "tau")
    smooth_f = _check_smooth(smooth, _checks.compute_dtype(cost))
    return cost, tau_f, tau_t, n, t, smooth_f


def _check_smooth(smooth: object, dtype: torch.dtype) -> float:
    """``smooth`` >= 0, and 0 or at least ``dtype``'s smallest normal number: the recursion
    divides by it, and ``1 / smooth`` of a smaller one overflows to inf."""
    smooth_f = _checks.check_nonnegative_scalar(smooth, "smooth")
    tiny = torch.finfo(dtype).tiny
    if 0.0 < smooth_f < tiny:
        raise ValueError(
            f"smooth={smooth_f!r} is below {dtype}'s smallest normal number ({tiny:.3g}): the "
            f"smooth recursion divides by it and 1 / smooth overflows. Use smooth=0 (the hard "
            f"max, which a smooth this small equals), a larger smooth, or float64 costs."
        )
    return smooth_f


def _out_dtype(dtype: torch.dtype, log: bool) -> torch.dtype:
    """The returned dtype: the cost's, except float32 for half-precision log values.

    float16 ends at -65504, where log rewards of long demos or small tau lie (they would
    become -inf); bfloat16 keeps 8 bits of mantissa. Probabilities keep the cost's dtype.
    """
    return torch.float32 if log and dtype in _HALF else dtype


def _scale(cost: Tensor, tau_f: float, tau_t: Tensor | None, extra: float = 1.0):
    """``-1 / (tau * extra)`` as a Python float, or a tensor when tau is differentiated."""
    if tau_t is None:
        return -1.0 / (tau_f * extra)
    return -1.0 / (tau_t.to(device=cost.device, dtype=_checks.compute_dtype(cost)) * extra)


def _log_probs(
    cost: Tensor, tau_f: float, tau_t: Tensor | None, n: Tensor | None, t: Tensor | None
) -> Tensor:
    """``-cost / tau`` in the compute dtype, padding (beyond the lengths) set to 0."""
    logp = cost.to(_checks.compute_dtype(cost)) * _scale(cost, tau_f, tau_t)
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

    (float32 ``exp`` takes a slow path for arguments below about -87.3, where its results
    are subnormal and ORCA's log rewards usually are; the float64 detour is exact and costs
    a conversion.)
    """
    if logr.dtype == torch.float32 and logr.device.type == "cpu":
        return logr.double().exp().float()
    return logr.exp()


def _triton_module():
    from orca_torch.functional import _triton

    return _triton


def _masked(cost: Tensor, n: Tensor | None, t: Tensor | None) -> Tensor:
    """The cost with its padding set to 0, so that error reports only see valid entries."""
    if n is None and t is None:
        return cost
    T, N = cost.shape[-2:]
    lead = cost.shape[:-2]
    # (the native Functions pass one length per problem, (M,), with the caller's cost)
    n, t = (x if x is None or x.shape == lead else x.reshape(lead) for x in (n, t))
    valid = torch.ones(cost.shape, dtype=torch.bool, device=cost.device)
    if n is not None:
        valid &= torch.arange(N, device=cost.device) < n[..., None, None]
    if t is not None:
        valid &= (torch.arange(T, device=cost.device) < t[..., None])[..., None]
    return cost.masked_fill(~valid, 0.0)


def _report_nonfinite(out: Tensor, cost: Tensor, n, t) -> Tensor:
    """A kernel saw a NaN/inf among the valid entries of -cost / tau or in a result: raise
    the usual error (value checks on), else return ``out`` as it is: the kernels already
    made the rewards of each problem with a NaN or +inf log probability NaN, and a -inf one
    (probability 0) went through the recursion as in the torch scan."""
    bad = out.new_full((1,), math.nan)
    _checks.raise_if_nonfinite(bad, lambda: _masked(cost, n, t))
    return out


def _poisoned(logp: Tensor) -> Tensor | None:
    """``(...)`` True for the problems of a ``(..., T, N)`` log probability (padding 0)
    holding a NaN or ``+inf`` (a NaN or -inf cost, or one whose ``-C / tau`` overflows);
    None while the value checks are on (those raise instead). One reduction, no sync."""
    if _checks.value_checks_enabled():
        return None
    return ~(logp.detach().amax(dim=(-2, -1)) < math.inf)  # (amax keeps a NaN)


# ----------------------------------------------------------------------------- memory guard
_GUARD_FROM = 1 << 28  # calls needing less than 256 MB are never checked


def _plan_chunks(
    M: int, cells: int, bytes_per_cell: float, out_bytes: int, grad: bool,
    device: torch.device, what: str,
) -> int | None:
    """None if one call fits; else the number of problems per chunk, or MemoryError.

    ``cells`` = T * N per problem; the estimate is ``M * cells * bytes_per_cell``.
    """
    need = int(M * cells * bytes_per_cell)
    if need < _GUARD_FROM:
        return None
    avail = _available_memory(device)
    if avail is None or need <= 0.7 * avail:
        return None
    per_problem = max(1, int(cells * bytes_per_cell))
    fits = max(1, int(0.5 * avail) // per_problem)
    gib = 2.0**30
    advice = (
        f"split the {M} problems (the flattened leading dims) into chunks of at most "
        f"{fits}, e.g. `torch.cat([f(c) for c in cost.split({fits})])`"
    )
    if grad or out_bytes > 0.5 * avail or fits < 1:
        hint = (
            " or use backend='native' on CPU (the cost plus one byte per cell)"
            if grad and device.type == "cpu" else ""
        )
        raise MemoryError(
            f"{what} on {device} would need about {need / gib:.2f} GiB "
            f"({bytes_per_cell:.0f} bytes per cost entry for {M} x {cells} entries) but "
            f"only {avail / gib:.2f} GiB are available: {advice}{hint}."
        )
    return fits


def _chunked(fn, M: int, chunk: int, cost: Tensor, n, t, lead: tuple, T: int, N: int):
    """Runs ``fn(cost_chunk, n_chunk, t_chunk)`` over chunks of the flattened problems."""
    c = cost.reshape(M, T, N)
    nn = None if n is None else n.reshape(M)
    tt = None if t is None else t.reshape(M)
    parts = [
        fn(c[s : s + chunk], None if nn is None else nn[s : s + chunk],
           None if tt is None else tt[s : s + chunk])
        for s in range(0, M, chunk)
    ]
    if isinstance(parts[0], tuple):
        return tuple(torch.cat(p).reshape(*lead, *p[0].shape[1:]) for p in zip(*parts, strict=True))
    return torch.cat(parts).reshape(*lead, *parts[0].shape[1:])


# ----------------------------------------------------------------------------- native
class _NativeHard(torch.autograd.Function):
    """Hard log rewards ``(M, T)`` of a ``(M, T, N)`` cost; backward from the choices."""

    @staticmethod
    def forward(ctx, c, tau_t, n, t, tau_f, cost_for_error):
        out, choices, bad = _native.orca_hard(
            c, -1.0 / tau_f, n, t, want_exp=False, keep_choices=True
        )
        if bad:
            out = _report_nonfinite(out, cost_for_error, n, t)
        ctx.tau_f, ctx.N = tau_f, c.shape[-1]
        ctx.save_for_backward(c if ctx.needs_input_grad[1] else None, choices, n, t)
        return out

    @staticmethod
    def backward(ctx, g):
        c, choices, n, t = ctx.saved_tensors
        grad = _native.orca_hard_backward(
            g.contiguous(), n, t, -1.0 / ctx.tau_f, choices, ctx.N
        )
        grad_tau = None
        if ctx.needs_input_grad[1]:  # d/dtau of f(-c / tau) = -sum(dL/dc * c) / tau
            grad_tau = -(grad.double() * c.double()).sum() / ctx.tau_f
        return grad, grad_tau, None, None, None, None


class _NativeSmooth(torch.autograd.Function):
    """Smooth log rewards; backward by recomputing segments from checkpoints. ``forward``:
    the kernels' wrapper that keeps them (:func:`_native.orca_smooth_wave` for one rollout,
    :func:`_native.orca_smooth` for a batch)."""

    @staticmethod
    def forward(ctx, c, tau_t, n, t, tau_f, gamma, cost_for_error, forward):
        out, ck, bad = forward(c, tau_f, gamma, n, t, want_exp=False, keep=True)
        if bad:
            out = _report_nonfinite(out, cost_for_error, n, t)
        ctx.tau_f, ctx.gamma = tau_f, gamma
        ctx.save_for_backward(c, ck, n, t)
        return out

    @staticmethod
    def backward(ctx, g):
        c, ck, n, t = ctx.saved_tensors
        grad = _native.orca_smooth_backward(
            c, ctx.tau_f, ctx.gamma, n, t, ck, g.contiguous()
        )
        grad_tau = None
        if ctx.needs_input_grad[1]:
            grad_tau = -(grad.double() * c.double()).sum() / ctx.tau_f
        return grad, grad_tau, None, None, None, None, None, None


# copies (dtype changes, non-contiguous input) are made this many bytes at a time
_NATIVE_COPY_CHUNK = 1 << 26


def _kernel_copy(c: Tensor, cd: torch.dtype, m: int, T: int, N: int) -> Tensor:
    """``c`` ``(m, T, N)`` as a contiguous ``cd`` tensor, the kernels' layout; a
    ``MemoryError`` saying so when that copy cannot fit (an expanded view of a huge shape
    holds few bytes but its copy holds every entry)."""
    need = m * T * N * cd.itemsize
    if need >= _GUARD_FROM:
        avail = _available_memory(c.device)
        if avail is not None and need > 0.7 * avail:
            gib = 2.0**30
            raise MemoryError(
                f"orca_rewards (native path) needs a contiguous {cd} copy of the cost "
                f"({m} x {T} x {N} entries, {need / gib:.2f} GiB; the cost given is "
                f"{_checks.describe(c)}, a view or another dtype) but only "
                f"{avail / gib:.2f} GiB are available: pass a smaller cost, or split its "
                f"learner or demo frames."
            )
    return c.resolve_neg().to(cd).contiguous()


def _flat(cost: Tensor, n: Tensor | None, t: Tensor | None):
    """``(c, nl, tl)``: the cost as ``(M, T, N)`` and one int64 length per problem, ``(M,)``
    (broadcast lengths are strided views; the kernels read one value per problem)."""
    T, N = cost.shape[-2:]
    M = cost.numel() // (T * N)
    c = cost if cost.dim() == 3 else cost.reshape(M, T, N)
    nl = None if n is None else n.reshape(M).contiguous()
    tl = None if t is None else t.reshape(M).contiguous()
    return c, nl, tl


def _unflat(out: Tensor, cost: Tensor, log: bool) -> Tensor:
    """``(M, T)`` rewards as ``(..., T)`` of the cost's leading dims, in the returned dtype."""
    if cost.dim() != 3:
        out = out.reshape(cost.shape[:-1])
    dtype = _out_dtype(cost.dtype, log)
    return out if out.dtype is dtype else out.to(dtype)


# The routes. Each takes ``(cost, n, t, tau_f, tau_t, smooth, log, caller)``: the checked
# ``(..., T, N)`` cost and its lengths (of its leading dims, or None), the numbers, and the
# caller's ``(cost, n, t)`` that error messages describe (the cost itself, or the one a copy
# was made of); each returns the rewards ``(..., T)`` in the returned dtype.
def _hard_one(cost, n, t, tau_f, tau_t, smooth, log, caller):
    out, bad = _native.orca_hard_one(cost, -1.0 / tau_f, not log)
    return _report_nonfinite(out, *caller) if bad else out


def _hard(cost, n, t, tau_f, tau_t, smooth, log, caller):
    c, nl, tl = _flat(cost, n, t)
    out, _, bad = _native.orca_hard(c, -1.0 / tau_f, nl, tl, want_exp=not log,
                                    keep_choices=False)
    return _unflat(_report_nonfinite(out, *caller) if bad else out, cost, log)


def _smooth_one(cost, n, t, tau_f, tau_t, smooth, log, caller):
    out, bad = _native.orca_smooth_one(cost, tau_f, smooth, not log)
    return _report_nonfinite(out, *caller) if bad else out


def _smooth_wave(cost, n, t, tau_f, tau_t, smooth, log, caller):
    c, nl, tl = _flat(cost, n, t)
    out, _, bad = _native.orca_smooth_wave(c, tau_f, smooth, nl, tl, want_exp=not log,
                                           keep=False)
    return _unflat(_report_nonfinite(out, *caller) if bad else out, cost, log)


def _smooth_lanes(cost, n, t, tau_f, tau_t, smooth, log, caller):
    c, nl, tl = _flat(cost, n, t)
    out, _, bad = _native.orca_smooth(c, tau_f, smooth, nl, tl, want_exp=not log, keep=False)
    return _unflat(_report_nonfinite(out, *caller) if bad else out, cost, log)


def _copied(cost, n, t, tau_f, tau_t, smooth, log, caller):
    """A cost the kernels cannot read in place (another dtype, strided, a negative view):
    copied into their dtype and layout a bounded slice of problems at a time, each slice
    taking the route of a contiguous cost."""
    c, nl, tl = _flat(cost, n, t)
    M, T, N = c.shape
    cd = _checks.compute_dtype(cost)
    chunk = max(1, min(M, _NATIVE_COPY_CHUNK // (T * N * 8)))
    parts = []
    for s in range(0, M, chunk):
        cs = _kernel_copy(c[s : s + chunk], cd, min(chunk, M - s), T, N)
        ns = None if nl is None else nl[s : s + chunk]
        ts = None if tl is None else tl[s : s + chunk]
        route = _route("native", cs, False, nl is not None or tl is not None, smooth != 0.0)
        parts.append(route(cs, ns, ts, tau_f, tau_t, smooth, log, caller))
    out = parts[0] if len(parts) == 1 else torch.cat(parts)
    return _unflat(out, cost, log)


def _native_grad(cost, n, t, tau_f, tau_t, smooth, log, caller, forward=None):
    """Through the native autograd Functions (hard: ``forward`` None), the cost copied once
    into the kernels' dtype and layout where they cannot read it in place."""
    c, nl, tl = _flat(cost, n, t)
    cd = _checks.compute_dtype(cost)
    if c.dtype is not cd or not c.is_contiguous() or c.is_neg():
        c = _kernel_copy(c, cd, *c.shape)
    if forward is None:
        logr = _NativeHard.apply(c, tau_t, nl, tl, tau_f, cost)
    else:
        logr = _NativeSmooth.apply(c, tau_t, nl, tl, tau_f, smooth, cost, forward)
    return _unflat(logr if log else _exp(logr), cost, log)


def _hard_grad(cost, n, t, tau_f, tau_t, smooth, log, caller):
    return _native_grad(cost, n, t, tau_f, tau_t, smooth, log, caller)


def _smooth_wave_grad(cost, n, t, tau_f, tau_t, smooth, log, caller):
    return _native_grad(cost, n, t, tau_f, tau_t, smooth, log, caller,
                        _native.orca_smooth_wave)


def _smooth_lanes_grad(cost, n, t, tau_f, tau_t, smooth, log, caller):
    return _native_grad(cost, n, t, tau_f, tau_t, smooth, log, caller, _native.orca_smooth)


def _triton(cost, n, t, tau_f, tau_t, smooth, log, caller):
    out = _triton_module().orca_rewards(cost, tau_f, tau_t, n, t, smooth, log)
    return out.reshape(cost.shape[:-1]).to(_out_dtype(cost.dtype, log))


def _torch(cost, n, t, tau_f, tau_t, smooth, log, caller):
    """The column scans in torch, split over problems when they would not fit at once."""
    *lead, T, N = cost.shape
    M = math.prod(lead)
    grad = torch.is_grad_enabled() and (cost.requires_grad or tau_t is not None)
    elem = _checks.compute_dtype(cost).itemsize
    per_cell = 3 * elem + (8 + 2 * elem if grad else 0)
    chunk = _plan_chunks(M, T * N, per_cell, M * T * elem, grad, cost.device,
                         "orca_rewards (torch path)")
    if chunk is not None:
        def part(c, nn, tt):
            return orca_rewards(c, tau=tau_f, demo_lengths=nn, learner_lengths=tt,
                                smooth=smooth, log=log, backend="torch")
        return _chunked(part, M, chunk, cost, n, t, tuple(lead), T, N)
    logp = _log_probs(cost, tau_f, tau_t, n, t)
    logr = _torch_log_rewards(logp, n, smooth)
    _checks.raise_if_nonfinite(logr, lambda: _masked(cost, n, t))
    poisoned = _poisoned(logp)
    if poisoned is not None:
        logr = logr.masked_fill(poisoned[..., None], math.nan)
    if t is not None:
        steps = torch.arange(T, device=cost.device)
        logr = logr.masked_fill(steps >= t[..., None], -math.inf)
    return (logr if log else _exp(logr)).to(_out_dtype(cost.dtype, log))


# ----------------------------------------------------------------------------- the routes
_ANY = None
# Every route of an ORCA call; the first matching row wins (_ANY matches any value). Keys:
#   backend: the kernels that run it, from backend= and the cost's device (see _route);
#   in place: the native kernels read the cost as it is (float32/float64, contiguous);
#   grad: a gradient is needed (of the cost or of tau);
#   rollouts: the problems of the leading dims, "none", "one" or "batch";
#   lengths: demo or learner lengths were given; smooth: smooth > 0 (else the hard max).
_ROUTES = (
    # backend in place grad  rollouts lengths smooth route                # C kernels
    (_ANY,     _ANY,  _ANY,  "none",  _ANY,  _ANY,  _torch),              # (empty result)
    ("native", _ANY,  True,  _ANY,    _ANY,  False, _hard_grad),          # hard_fwd, _bwd
    ("native", _ANY,  True,  "one",   _ANY,  True,  _smooth_wave_grad),   # fwd_wave_keep, ..
    ("native", _ANY,  True,  "batch", _ANY,  True,  _smooth_lanes_grad),  # smooth_fwd, _bwd
    ("native", False, False, _ANY,    _ANY,  _ANY,  _copied),             # (the rows below)
    ("native", True,  False, "one",   False, False, _hard_one),           # hard_fwd_one
    ("native", True,  False, "one",   False, True,  _smooth_one),         # smooth_fwd_one
    ("native", True,  False, "one",   True,  True,  _smooth_wave),        # smooth_fwd_wave
    ("native", True,  False, _ANY,    _ANY,  False, _hard),               # hard_fwd
    ("native", True,  False, "batch", _ANY,  True,  _smooth_lanes),       # smooth_fwd
    ("triton", _ANY,  _ANY,  _ANY,    _ANY,  _ANY,  _triton),
    ("torch",  _ANY,  _ANY,  _ANY,    _ANY,  _ANY,  _torch),
)
_KEY_VALUES = (("native", "triton", "torch"), (True, False), (True, False),
               ("none", "one", "batch"), (True, False), (True, False))


def _route_of_key() -> dict:
    """:data:`_ROUTES` as a dict over every key (first match); every key must have a row."""
    table = {}
    for *pattern, route in _ROUTES:
        for key in itertools.product(*((v,) if v is not _ANY else values
                                       for v, values in zip(pattern, _KEY_VALUES,
                                                            strict=True))):
            table.setdefault(key, route)
    missing = set(itertools.product(*_KEY_VALUES)) - set(table)
    if missing:
        raise AssertionError(f"ORCA calls without a route: {sorted(missing)}")
    return table


_ROUTE_OF_KEY = _route_of_key()
_KERNEL_DTYPES = (torch.float32, torch.float64)


def _route(backend: str, cost: Tensor, grad: bool, lengths: bool, smooth: bool):
    """The route of an ORCA call (a row of :data:`_ROUTES`): ``backend=`` resolved against
    the cost's device, ``torch.compile`` and what is installed (``"auto"``: native on CPU,
    triton on CUDA when it imports and T fits, torch otherwise; a backend named that cannot
    run raises ``ValueError``), then the row for the cost's dtype and layout, ``grad``, its
    number of problems, ``lengths`` and ``smooth``."""
    if backend == "triton":
        reason = None
        if _compiling():
            reason = "torch.compile is tracing"
        elif not cost.is_cuda and os.environ.get("TRITON_INTERPRET") != "1":
            reason = (
                f"the cost is on {cost.device} (Triton runs CUDA tensors, or CPU tensors "
                f"under TRITON_INTERPRET=1)"
            )
        elif not _triton_module().available():
            reason = f"triton is unavailable ({_triton_module().unavailable_reason()})"
        elif not cost.is_cuda and not _triton_module().interpreted():
            reason = "triton was imported before TRITON_INTERPRET=1 was set"
        if reason is not None:
            raise ValueError(
                f"backend='triton' cannot be used because {reason}. Use backend='auto' or "
                f"'torch'."
            )
    elif backend != "torch":
        _checks.check_choice(backend, "backend", _BACKENDS)
        reason = None
        if not cost.is_cpu:
            reason = f"the cost is on {cost.device}"
        elif _compiling():
            reason = "torch.compile is tracing"
        elif not _native.available():
            reason = f"the native kernels are unavailable ({_native.unavailable_reason()})"
        if reason is None:
            backend = "native"
        elif backend == "native":
            raise ValueError(
                f"backend='native' cannot be used because {reason}; it runs on CPU tensors. "
                f"Use backend='auto' or 'torch'."
            )
        elif (cost.is_cuda and not _compiling() and _triton_module().available()
              and cost.shape[-2] <= _triton_module().MAX_T):
            backend = "triton"
        else:
            backend = "torch"
    shape = cost.shape
    M = cost.numel() // (shape[-2] * shape[-1])
    in_place = backend == "native" and (  # (only native rows ask; is_neg does not trace)
        cost.dtype in _KERNEL_DTYPES and cost.is_contiguous() and not cost.is_neg())
    rollouts = "batch" if M > 1 else "one" if M == 1 else "none"
    return _ROUTE_OF_KEY[backend, in_place, grad, rollouts, lengths, smooth]


# module-level names for the inline checks (each torch.<name> lookup is a dict lookup)
_TINY = {dt: torch.finfo(dt).tiny for dt in _KERNEL_DTYPES}
_grad_enabled, _compiling = torch.is_grad_enabled, torch.compiler.is_compiling


def _plain(cost: object, tau: object, smooth: object) -> bool:
    """Whether the call is one whose checks :func:`_prepare` would pass unchanged, checked
    here inline (a single rollout's call costs as much in Python as in its kernel): a
    float32/float64 tensor of at least 2 dims with T, N >= 1, a float tau in (0, inf) and a
    float smooth 0 or in [the dtype's smallest normal number, inf)."""
    if type(cost) is not Tensor or type(tau) is not float or type(smooth) is not float:
        return False
    dtype = cost.dtype
    return (
        (dtype is torch.float32 or dtype is torch.float64) and 0.0 < tau < math.inf
        and (smooth == 0.0 or _TINY[dtype] <= smooth < math.inf)
        and cost.dim() >= 2 and cost.shape[-1] > 0 and cost.shape[-2] > 0
    )


# ----------------------------------------------------------------------------- public API
def orca_rewards(
    cost: Tensor,
    *,
    tau: float | Tensor = 1.0,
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
            dims (e.g. ``(B, D, T, N)`` for B rollouts and D demos; empty leading dims give
            an empty result). Floating point; half and bfloat16 are computed in float32.
        tau: temperature of ``P = exp(-C / tau)``, a number or a one-element tensor.
            Default 1. A tensor that requires grad gets its gradient (every backend).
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
        backend: ``"auto"``, ``"native"`` (CPU), ``"triton"`` (CUDA) or ``"torch"``; see
            the module docstring. A backend that cannot run raises a ``ValueError``.

    Returns:
        Rewards ``(..., T)`` in the cost's dtype, except that log rewards of float16 and
        bfloat16 costs are float32 (float16 ends at -65504, where log rewards often are);
        with ``return_assignment`` a tuple ``(rewards, coverage)``.

    With the value checks off (:func:`~orca_torch.functional.value_checks`), nothing is
    checked and every backend (native, torch, triton) gives the same: a problem whose valid
    costs hold a NaN or ``-inf`` (or a cost whose ``-C / tau`` overflows to ``+inf``) gets
    NaN rewards at all its valid steps, and only that problem; a ``+inf`` cost is a
    probability 0 and is computed as the recursion says (log rewards ``-inf``, rewards 0,
    where no in-order path avoids it; finite elsewhere); padding, NaN or not, changes
    nothing.

    Raises:
        TypeError: non-tensor or non-floating cost, lengths of a wrong type.
        ValueError: fewer than 2 dims, T = 0 or N = 0, NaN/inf in the valid costs, tau <= 0
            or not finite, smooth < 0, lengths outside ``[1, N]`` (or ``[1, T]``) or not
            broadcastable, tensors on different devices.
        MemoryError: the torch path would need more memory than the device has and cannot
            be split (gradients, or the result itself does not fit); the message says how
            much and how to chunk. Without gradients the call splits itself over problems.

    Example:
        >>> import torch
        >>> from orca_torch.functional import orca_rewards
        >>> cost = 1.0 - torch.eye(4)  # the learner visits the 4 subgoals in order
        >>> orca_rewards(cost, tau=0.1).argmax().item()
        3
    """
    compiling = _compiling()
    transformed = not compiling and (
        _fwad._current_level >= 0 or _ft_stack() is not None) and isinstance(cost, Tensor)
    if transformed:
        backend = _transform_backend(backend, smooth, cost, tau)
    if (not compiling and not transformed and demo_lengths is None
            and learner_lengths is None and _plain(cost, tau, smooth)):
        tau_f, tau_t, n, t, smooth_f = tau, None, None, None, smooth  # (what _prepare gives)
    else:
        cost, tau_f, tau_t, n, t, smooth_f = _prepare(cost, tau, demo_lengths,
                                                      learner_lengths, smooth)
    grad = _grad_enabled() and (cost.requires_grad or tau_t is not None)
    route = _route(backend, cost, grad, n is not None or t is not None, smooth_f != 0.0)
    out = route(cost, n, t, tau_f, tau_t, smooth_f, log, (cost, n, t))
    if not return_assignment:
        return out
    return out, _coverage(cost, tau_f, tau_t, n, t, smooth_f, log=False)


def _transform_backend(backend: str, smooth: object, cost: Tensor, tau: object) -> str:
    """The backend of a call under forward-mode AD or a ``torch.func`` transform: the torch
    scan, whose ``cummax`` carries tangents exactly and works under ``vmap`` and ``grad``;
    the native and triton kernels carry none and read raw memory. Smooth ORCA with a
    tangent is refused: torch's ``logcumsumexp`` tangent is wrong for inputs of a wide
    range."""
    tangent = _checks.has_tangent(cost, tau)
    if tangent and smooth != 0.0:
        raise NotImplementedError(
            "smooth ORCA does not support forward-mode AD (torch.autograd.forward_ad / "
            "torch.func.jvp): torch's logcumsumexp gives wrong tangents for inputs of a wide "
            "range. Use reverse mode (loss.backward(), torch.autograd.grad, torch.func.vjp), "
            "or smooth=0."
        )
    if backend in ("native", "triton"):
        what = "a forward-mode tangent" if tangent else "a torch.func transform"
        raise ValueError(
            f"backend={backend!r} cannot run under {what} (its kernels are reverse-mode "
            f"autograd Functions reading raw memory); use backend='auto' or 'torch'."
        )
    if not tangent and not _checks.transformed():
        return backend
    return "torch"


def _coverage(cost, tau_f, tau_t, n, t, smooth_f, *, log: bool) -> Tensor:
    """The (log) coverage matrix, chunked over problems when it would not fit at once."""
    *lead, T, N = cost.shape
    M = math.prod(lead)
    elem = _checks.compute_dtype(cost).itemsize
    grad = torch.is_grad_enabled() and (cost.requires_grad or tau_t is not None)
    per_cell = 10 * elem + (8 + 2 * elem if grad else 0)
    chunk = _plan_chunks(M, T * N, per_cell, M * T * N * elem, grad, cost.device,
                         "the ORCA coverage matrix")
    if chunk is not None:
        return _chunked(
            lambda c, nn, tt: _coverage(c, tau_f, tau_t, nn, tt, smooth_f, log=log),
            M, chunk, cost, n, t, tuple(lead), T, N,
        )
    logp = _log_probs(cost, tau_f, tau_t, n, t)
    L = _torch_log_coverage(logp, n, smooth_f)
    poisoned = _poisoned(logp)
    if poisoned is not None:  # NaN on the problem's valid columns (padding stays -inf)
        mask = poisoned[..., None, None]
        if n is not None:
            mask = mask & (torch.arange(N, device=L.device) < n[..., None, None])
        L = L.masked_fill(mask, math.nan)
    if n is None:
        last = L[..., -1]
    else:
        last = torch.gather(L, -1, (n - 1)[..., None, None].expand(*L.shape[:-1], 1))[..., 0]
    _checks.raise_if_nonfinite(last, lambda: _masked(cost, n, t))
    if t is not None:
        rows = torch.arange(T, device=cost.device)
        L = L.masked_fill((rows >= t[..., None])[..., None], -math.inf)
    if log:
        return L.to(_out_dtype(cost.dtype, True))
    return _exp(L).to(cost.dtype)


def orca_coverage(
    cost: Tensor,
    *,
    tau: float | Tensor = 1.0,
    demo_lengths: Tensor | None = None,
    learner_lengths: Tensor | None = None,
    smooth: float = 0.0,
) -> Tensor:
    """The log ordered-coverage matrix ``log cov`` ``(..., T, N)``, for heatmaps and debugging.

    Columns ``0..n-2`` hold the accumulated coverage, column ``n-1`` the non-accumulated last
    column (so ``orca_coverage(...)[..., n-1].exp()`` are the rewards); padded demo columns
    and learner rows are ``-inf``. Arguments as in :func:`orca_rewards` (always the torch
    path); float16 and bfloat16 costs give float32 (log values). A call that would not fit in
    memory is split over problems (or, with gradients, raises ``MemoryError`` saying how).

    Example:
        >>> import torch
        >>> from orca_torch.functional import orca_coverage
        >>> orca_coverage(torch.zeros(2, 3)).exp()  # every probability is 1
        tensor([[1., 1., 1.],
                [1., 1., 1.]])
    """
    cost, tau_f, tau_t, n, t, smooth_f = _prepare(cost, tau, demo_lengths, learner_lengths, smooth)
    return _coverage(cost, tau_f, tau_t, n, t, smooth_f, log=True)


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


def _check_stream_state(state: Tensor, smooth: float) -> None:
    """Refuses a state no step can return: NaN or ``+inf`` anywhere, and with the hard
    recursion a log coverage above 0 (a coverage probability above 1). ``-inf`` (nothing
    covered yet) is valid. The smooth recursion's soft max may exceed 0, so only NaN and
    ``+inf`` are refused there."""
    top = float(state.detach().max())  # one reduction: NaN propagates through max
    if top <= (0.0 if smooth == 0.0 else math.inf) and top != math.inf:
        return
    bad = torch.isnan(state) | (state == math.inf)
    if smooth == 0.0:
        bad = bad | (state > 0)
    where = tuple(torch.nonzero(bad)[0].tolist())
    value = float(state[where])
    rule = "-inf <= state <= 0 (-inf: nothing covered yet)" if smooth == 0.0 else (
        "finite or -inf")
    hint = "" if value != value or value == math.inf else (
        " A state above 0 also comes from negative costs, whose probabilities "
        "exp(-C / tau) exceed 1: costs are distances >= 0."
    )
    raise ValueError(
        f"state holds {value!r} at index {where} ({_checks.describe(state)}): the state is the "
        f"log coverage of the previous step, a log probability, so {rule}; never NaN or "
        f"+inf. Pass the state the previous step returned, or state=None "
        f"(orca_stream_init) to start an episode.{hint}"
    )


def orca_stream_step(
    state: Tensor | None,
    cost_t: Tensor,
    *,
    tau: float | Tensor = 1.0,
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

    The state is a log coverage, so it never underflows: with a tiny ``tau`` the
    probability rewards (``log=False``) are ``exp`` of very negative numbers and round to 0,
    exactly as their true values would in the output dtype; ``log=True`` gives them finite.

    Args:
        state: ``None`` to start an episode, else the state returned by the previous step,
            ``(..., N-1)`` float64 (the accumulated log coverage of the previous row). It is
            checked: a floating tensor (``TypeError`` otherwise) and, with the value checks
            on (:func:`~orca_torch.functional.value_checks`), no NaN, no ``+inf`` and, for
            ``smooth=0``, no value above 0 (``ValueError``); ``-inf`` is valid.
        cost_t: ``(..., N)`` cost of the new learner frame against the N demo frames (empty
            leading dims give empty results).
        tau, demo_lengths, smooth, log: as in :func:`orca_rewards` (gradients reach
            ``cost_t``, ``tau`` and the state, for ``smooth > 0`` from the first step on).

    Returns:
        ``(reward_t, state)``: the reward ``(...)`` in ``cost_t``'s dtype (float32 for half
        precision log rewards) and the new state.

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
    tau_value, tau_t = split_grad_scalar(tau, "tau")
    tau_f = _checks.check_positive_scalar(tau_value, "tau")
    smooth_f = _check_smooth(smooth, _state_dtype(cost_t.device))
    if smooth_f != 0.0:
        _checks.refuse_forward_ad("smooth orca_stream_step", "torch's logcumsumexp gives "
                                  "wrong tangents for inputs of a wide range", cost_t, tau,
                                  state)
    batch_shape, N = cost_t.shape[:-1], cost_t.shape[-1]
    n = _checks.check_lengths(
        demo_lengths, "demo_lengths", batch_shape=batch_shape, max_len=N, device=cost_t.device
    )
    sd = _state_dtype(cost_t.device)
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
        if not state.dtype.is_floating_point:
            raise TypeError(
                f"state must be the floating log coverage returned by the previous step (or "
                f"orca_stream_init), got {_checks.describe(state)}: an integer or bool "
                f"tensor is no log coverage. Start episodes with state=None."
            )
        state = state.to(sd)
        if _checks.value_checks_enabled() and state.numel():
            _check_stream_state(state, smooth_f)
    if tau_t is None:
        b = cost_t.to(sd) * (-1.0 / tau_f)  # (..., N)
    else:
        b = cost_t.to(sd) * (-1.0 / tau_t.to(device=cost_t.device, dtype=sd))
    if n is not None:
        b = b.masked_fill(torch.arange(N, device=b.device) >= n[..., None], 0.0)
    _checks.raise_if_nonfinite(b, cost_t, "cost_t")
    if N == 1:
        logr = b[..., 0]
        new_state = state
    else:
        bh = b[..., : N - 1]
        if _checks.value_checks_enabled():  # b is finite here (the check above)
            new_state = _stream_row(state, bh, smooth_f)
        else:  # b may hold -inf (a +inf cost: probability 0)
            new_state = _stream_row_zeros(state, bh, smooth_f)
        if n is None:
            logr = new_state[..., N - 2] + b[..., N - 1]
        else:
            prev = torch.gather(new_state, -1, (n - 2).clamp(min=0)[..., None])[..., 0]
            last = torch.gather(b, -1, (n - 1)[..., None])[..., 0]
            logr = torch.where(n == 1, last, prev + last)
    out = logr if log else _exp(logr)
    return out.to(_out_dtype(cost_t.dtype, log)), new_state


def _stream_row(state: Tensor, b: Tensor, smooth: float) -> Tensor:
    """Row ``t`` of the log coverage (columns 0..N-2) from row ``t-1`` (``state``) and the
    finite log probabilities ``b`` of frame ``t``: one cumsum and one (soft) cummax (see
    :func:`orca_stream_step`)."""
    S = torch.cumsum(b, dim=-1)
    if smooth == 0.0:
        y = torch.cummax(state - S, dim=-1).values.clamp(min=0.0)
        return y + S
    u = _floored((state - S) * (1.0 / smooth))
    z = torch.logcumsumexp(u, dim=-1)
    return torch.logaddexp(z, torch.zeros_like(z)) * smooth + S


def _floored(u: Tensor) -> Tensor:
    # -inf (a fresh state) would give logcumsumexp a NaN gradient (exp(-inf + inf)); a huge
    # finite value gives the same result (its exp is 0) and a 0 gradient
    floor = torch.finfo(u.dtype).min / 4
    return torch.where(u > floor, u, torch.full_like(u, floor))


def _stream_row_zeros(state: Tensor, b: Tensor, smooth: float) -> Tensor:
    """:func:`_stream_row` where ``b`` may hold ``-inf`` (probability 0), as the recursion
    says: at such a column ``x_j = max(a_j, x_{j-1} - inf) = a_j``, so the recursion restarts
    there. The cumsum skips those columns (``S`` stays finite: no ``inf - inf``) and the
    (soft) cummax restarts at them (a segmented scan, ``log2(N)`` doubling steps); the
    initial ``x_{-1} = 0`` counts only before the first restart. Exact, no device sync."""
    cpu = b.device.type == "cpu" and not torch.compiler.is_compiling()
    if cpu and bool(b.detach().amin() > -math.inf):
        # (reading a CPU flag is no device sync: skip the dearer segmented scan when no
        # column has probability 0 (a NaN takes the scan too); on an accelerator or while
        # tracing it always runs)
        return _stream_row(state, b, smooth)
    zero = b == -math.inf
    S = torch.cumsum(torch.where(zero, torch.zeros_like(b), b), dim=-1)
    before = torch.cumsum(zero, dim=-1) == 0  # no restart up to this column
    if smooth == 0.0:
        y = _segmented_scan(state - S, zero, torch.maximum)
        y = torch.where(before, y.clamp(min=0.0), y)
        return y + S
    u = _floored((state - S) * (1.0 / smooth))
    z = _segmented_scan(u, zero, torch.logaddexp)
    floor = torch.finfo(u.dtype).min / 4
    ninf = torch.full_like(z, -math.inf)
    # after a restart nothing adds the 0 of x_{-1}: a floored (-inf) run stays -inf
    z = torch.where(before, torch.logaddexp(z, torch.zeros_like(z)),
                    torch.where(z > floor / 2, z, ninf))
    return z * smooth + S


def _segmented_scan(x: Tensor, start: Tensor, op) -> Tensor:
    """Inclusive scan of ``op`` (max, logaddexp) along the last dim that restarts at every
    position where ``start`` is True (Hillis-Steele: after the step of offset ``d``,
    ``x_j`` combines ``[max(j - 2d + 1, s_j), j]``, ``s_j`` the restart at or before j)."""
    L = x.shape[-1]
    d = 1
    while d < L:
        head, tail = x[..., :d], x[..., d:]
        tail = torch.where(start[..., d:], tail, op(x[..., :-d], tail))
        start = torch.cat([start[..., :d], start[..., d:] | start[..., :-d]], dim=-1)
        x = torch.cat([head, tail], dim=-1)
        d *= 2
    return x
