"""Public helpers shared by the functional core and the layers above it.

The reward functions of :mod:`orca_torch.functional` validate and flatten their input the
same way; these helpers are that shared part, public so that other modules (and users
writing their own reward function for the registry) need no private names:

* :func:`describe` formats a tensor for error messages;
* :func:`prepare_problem` validates a cost ``(..., T, N)`` with optional demo / learner
  lengths and returns a :class:`Problem`: the cost flattened to ``(B, T, N)`` in the
  compute dtype, padding replaced by 0 (padded values, even NaN, change nothing);
* :func:`pad_sequences` is the one padding routine (demos, trajectories);
* :func:`valid_cells`, :func:`row_valid`, :func:`lengths_or_full` and
  :func:`check_problem_finite` (with :func:`apply_value_rule`, the rule of the value
  checks off) work on a :class:`Problem`.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass
from typing import Any

import torch
from torch import Tensor

from orca_torch.functional._checks import (
    check_cost_and_lengths,
    compute_dtype,
    describe,
    raise_if_nonfinite,
    value_checks_enabled,
)

__all__ = [
    "Problem",
    "apply_value_rule",
    "check_problem_finite",
    "describe",
    "lengths_or_full",
    "nan_poisoned",
    "pad_sequences",
    "poisoned_problems",
    "prepare_problem",
    "row_valid",
    "valid_cells",
]


@dataclass
class Problem:
    """A validated problem batch, flattened to ``(B, T, N)`` in the compute dtype."""

    cost: Tensor  # (B, T, N), padding replaced by 0 when lengths are given
    n: Tensor | None  # (B,) demo lengths, None when every problem uses all N columns
    m: Tensor | None  # (B,) learner lengths, None when every problem uses all T rows
    batch_shape: torch.Size
    out_dtype: torch.dtype

    @property
    def shape(self) -> tuple[int, int, int]:
        B, T, N = self.cost.shape
        return B, T, N

    def finish(self, x: Tensor) -> Tensor:
        """``(B, ...)`` -> ``(*batch_shape, ...)`` in the input's dtype."""
        return x.reshape(*self.batch_shape, *x.shape[1:]).to(self.out_dtype)


def prepare_problem(cost: object, demo_lengths: object, learner_lengths: object) -> Problem:
    """Validates ``cost`` ``(..., T, N)`` and its lengths; flattens to ``(B, T, N)``."""
    cost, n, m = check_cost_and_lengths(cost, demo_lengths, learner_lengths)
    T, N = cost.shape[-2:]
    batch_shape = cost.shape[:-2]
    c = cost.to(compute_dtype(cost)).reshape(-1, T, N)
    if n is not None:
        n = n.reshape(-1)
    if m is not None:
        m = m.reshape(-1)
    if n is not None or m is not None:
        # torch.where, not a product: padding may hold NaN and must change nothing.
        c = torch.where(valid_cells(c.shape, n, m, c.device), c, 0.0)
    else:
        c = c.contiguous()
    return Problem(c, n, m, batch_shape, cost.dtype)


def valid_cells(shape: torch.Size, n: Tensor | None, m: Tensor | None, device) -> Tensor:
    """Boolean ``(B or 1, T or 1, N or 1)`` mask of the cells inside each problem."""
    _, T, N = shape
    mask = torch.ones((1, 1, 1), dtype=torch.bool, device=device)
    if n is not None:
        mask = mask & (torch.arange(N, device=device) < n[:, None, None])
    if m is not None:
        mask = mask & (torch.arange(T, device=device)[:, None] < m[:, None, None])
    return mask


def row_valid(p: Problem) -> Tensor | None:
    """``(B, T)`` mask of the learner steps inside each problem (None: all are)."""
    if p.m is None:
        return None
    T = p.cost.shape[1]
    return torch.arange(T, device=p.cost.device) < p.m[:, None]


def check_problem_finite(p: Problem, rewards: Tensor,
                         temperature: tuple[str, Any] | None = None, *,
                         pad: float = 0.0) -> Tensor:
    """The value rule of every baseline, applied to its ``(B, T)`` rewards; returns them.

    Value checks on: raises on NaN/inf anywhere in the (valid part of the) cost, or in the
    result (``temperature``: the method's ``(name, value)`` the costs are divided by, if
    any), and returns ``rewards`` unchanged. Every baseline reads the whole cost, but some
    (final frame, threshold, DTW off the path) would let a NaN off the used cells pass
    silently; one min/max reduction catches it without a cost-sized temporary.

    Value checks off (:mod:`orca_torch.functional._checks`): a problem whose valid cost
    holds a NaN or ``-inf`` gets NaN at all its valid steps, whichever cells the method
    read, and every padded step gets ``pad`` (0; ``-inf`` for log rewards), whatever the
    solve left there. One reduction over the cost, no device sync.
    """
    if p.cost.numel() == 0:
        return rewards
    if value_checks_enabled():
        lo, hi = torch.aminmax(p.cost)
        raise_if_nonfinite(torch.cat([rewards.reshape(-1), lo[None], hi[None]]), p.cost,
                           temperature=temperature)
        return rewards
    return apply_value_rule(p, rewards, pad=pad)


def poisoned_problems(p: Problem, tau: float | None = None) -> Tensor:
    """``(B,)`` the problems with a NaN or ``-inf`` valid cost (padding is 0 in ``p.cost``;
    ``amin`` keeps a NaN), or, given ``tau``, a ``-C / tau`` that overflows to ``+inf``."""
    lo = p.cost.detach().amin((1, 2))
    return ~(lo > -math.inf) if tau is None else ~(lo.double() / -tau < math.inf)


def nan_poisoned(p: Problem, rewards: Tensor, poisoned: Tensor) -> Tensor:
    """``rewards`` ``(B, T)`` with NaN at the valid steps of the ``poisoned`` problems
    (padded steps keep their value): the value rule with the checks off."""
    mask = poisoned[:, None]
    rv = row_valid(p)
    return rewards.masked_fill(mask if rv is None else mask & rv, math.nan)


def apply_value_rule(p: Problem, rewards: Tensor, *, pad: float = 0.0) -> Tensor:
    """Value checks off: NaN at the valid steps of the problems with a NaN or ``-inf``
    valid cost (:func:`poisoned_problems`), ``pad`` at every padded step."""
    if p.cost.numel() == 0:
        return rewards
    out = nan_poisoned(p, rewards, poisoned_problems(p))
    rv = row_valid(p)
    return out if rv is None else out.masked_fill(~rv, pad)


def lengths_or_full(p: Problem) -> tuple[Tensor, Tensor]:
    B, T, N = p.shape
    dev = p.cost.device
    n = p.n if p.n is not None else torch.full((B,), N, dtype=torch.long, device=dev)
    m = p.m if p.m is not None else torch.full((B,), T, dtype=torch.long, device=dev)
    return n, m


def pad_sequences(seqs: list[Tensor], *, value: float = 0.0) -> tuple[Tensor, Tensor]:
    """Stacks tensors ``(L_i, ...)`` of different lengths into ``(S, L_max, ...)``.

    The one padding routine of the package (demos of different lengths, trajectories of
    a batch). Padding holds ``value``; every consumer masks it with the lengths.

    Args:
        seqs: a non-empty list of tensors (at least 1 dim) with equal trailing shapes, on
            one device.
        value: the fill of the padding.

    Returns:
        ``(padded, lengths)``: ``(S, L_max, ...)`` in the promoted dtype of ``seqs`` (a
        float64 sequence is never rounded to float32 because another one is float32), and
        ``(S,)`` int64 lengths on the same device.

    Example:
        >>> x, n = pad_sequences([torch.ones(2, 3), torch.ones(1, 3)])
        >>> tuple(x.shape), n.tolist()
        ((2, 2, 3), [2, 1])
    """
    if not seqs:
        raise ValueError("pad_sequences needs at least one tensor, got an empty list.")
    for i, s in enumerate(seqs):
        if not isinstance(s, Tensor):
            raise TypeError(
                f"pad_sequences needs tensors, got {type(s).__name__} at index {i}: convert "
                f"it with torch.as_tensor(...)."
            )
        if s.dim() == 0:
            raise ValueError(
                f"pad_sequences needs tensors of shape (L, ...), got a 0-dim tensor at index "
                f"{i}: a sequence of one frame has shape (1, ...)."
            )
    trail = {tuple(s.shape[1:]) for s in seqs}
    if len(trail) > 1:
        raise ValueError(
            f"pad_sequences needs tensors that differ in their first dim only, got trailing "
            f"shapes {sorted(trail)}."
        )
    devices = {s.device for s in seqs}
    if len(devices) > 1:
        raise ValueError(
            f"pad_sequences needs tensors on one device, got {sorted(map(str, devices))}: "
            f"move them first, e.g. [s.to(device) for s in seqs]."
        )
    first = seqs[0]
    dtype = first.dtype
    for s in seqs[1:]:
        dtype = torch.promote_types(dtype, s.dtype)
    lengths = torch.tensor([s.shape[0] for s in seqs], dtype=torch.long, device=first.device)
    out = torch.full(
        (len(seqs), int(lengths.max()), *first.shape[1:]), value, dtype=dtype,
        device=first.device,
    )
    for i, s in enumerate(seqs):
        out[i, : s.shape[0]] = s
    return out, lengths


def available_memory(device: torch.device) -> int | None:
    """Bytes a new allocation on ``device`` can still get, or None if unknown.

    CUDA: the free memory plus what torch's allocator holds unused. CPU: the smallest of
    ``MemAvailable``, a container's own cgroup limit (v2, then v1) less its usage, and the
    free physical pages when neither is known. The one memory probe behind every guard
    that splits a call or fails fast with a ``MemoryError``.
    """
    if device.type == "cuda":
        free, _ = torch.cuda.mem_get_info(device)
        cached = torch.cuda.memory_reserved(device) - torch.cuda.memory_allocated(device)
        return int(free + max(cached, 0))
    if device.type != "cpu":
        return None
    known: list[int] = []
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    known.append(int(line.split()[1]) * 1024)
                    break
    except (OSError, ValueError, IndexError):
        pass
    # a container's own limit (cgroup v2, then v1) can be far below the host's memory
    for limit_path, usage_path in (
        ("/sys/fs/cgroup/memory.max", "/sys/fs/cgroup/memory.current"),
        ("/sys/fs/cgroup/memory/memory.limit_in_bytes",
         "/sys/fs/cgroup/memory/memory.usage_in_bytes"),
    ):
        try:
            with open(limit_path) as f:
                limit = f.read().strip()
            with open(usage_path) as f:
                usage = int(f.read().strip())
        except (OSError, ValueError):
            continue
        if limit.isascii() and limit.isdigit() and int(limit) < 1 << 60:
            known.append(max(int(limit) - usage, 0))
        break
    if not known:
        try:
            known.append(os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE"))
        except (ValueError, OSError, AttributeError):
            return None
    return min(known)
