"""Validation shared by every public function of :mod:`orca_torch.functional`.

Two kinds of checks live here:

* *structural* checks (types, dtypes, shapes, devices) cost nothing on the tensor data and
  always run;
* *value* checks (NaN/inf, lengths in range) read tensor values, which forces a device
  synchronisation on CUDA and breaks a ``torch.compile`` graph. They run by default and can
  be switched off with :func:`set_value_checks` or the :func:`value_checks` context manager
  once a pipeline is known to be sound.

Every error says which argument was wrong, what was received and what was expected.

Conventions shared by every function (so that bad input never turns into a wrong number):

* empty *batch* dims (B = 0 rollouts, D = 0 demos) give empty results of the usual shape;
  an empty *frame* dim (T = 0 learner frames, N = 0 demo frames) is a ``ValueError``, since
  a reward needs at least one frame of each;
* lengths count frames: integers only (ints, integer sequences or arrays, integer
  tensors). Floats are refused with a ``TypeError`` even when whole (3.0), never rounded
  or truncated: the check is structural (the dtype), so it behaves the same with the
  value checks off and costs no device synchronisation;
* a wrong number of lengths (3 lengths for 2 demos) is a ``ValueError`` naming the
  expected shape.

What the value checks off mean, the same on every backend (native C, torch, triton):

* a problem (one ``(T, N)`` cost of the batch) with a NaN or ``-inf`` among its valid
  entries gets NaN rewards at all its valid steps, whichever cells the method reads, and
  its padded steps keep 0 (``-inf`` for log rewards); the other problems of the call are
  untouched. ``-inf`` counts as NaN because no distance is ``-inf``: it would be a
  probability ``exp(+inf)``. For the methods that divide the cost by a temperature
  (ORCA, threshold) a ``-C / tau`` that overflows to ``+inf`` counts too;
* ``+inf`` is well defined: an infinitely bad match, probability ``exp(-inf) = 0``.
  ORCA gives log rewards ``-inf`` (rewards 0) where no in-order path avoids it and
  finite ones elsewhere, as its recursion says; threshold never advances on it; DTW's
  path avoids it where it can (``-inf`` on the rows where it cannot);
* padding (beyond ``demo_lengths`` / ``learner_lengths``), NaN or not, changes nothing;
* the length bounds stay checked (kernels index memory with them).

With the value checks on, any NaN or inf in the valid part of a cost is a ``ValueError``.
"""

from __future__ import annotations

import contextlib
import math
import numbers
from collections.abc import Callable, Iterator, Sequence
from typing import Any

import torch
from torch import Tensor

_VALUE_CHECKS = True


def set_value_checks(enabled: bool) -> None:
    """Turns the data-dependent checks (NaN/inf, length ranges) on or off globally."""
    global _VALUE_CHECKS
    _VALUE_CHECKS = bool(enabled)


def value_checks_enabled() -> bool:
    """Whether the data-dependent checks run (see :func:`set_value_checks`)."""
    return _VALUE_CHECKS


@contextlib.contextmanager
def value_checks(enabled: bool) -> Iterator[None]:
    """Context manager form of :func:`set_value_checks`.

    With the checks off, a NaN or ``-inf`` cost makes its problem's rewards NaN (that
    problem only) and ``+inf`` is a probability 0, on every backend: see the module
    docstring.

    Example:
        >>> import torch
        >>> from orca_torch.functional import orca_rewards, value_checks
        >>> with value_checks(False):  # no device sync, compile-friendly
        ...     r = orca_rewards(torch.rand(4, 5, 6))
    """
    previous = _VALUE_CHECKS
    set_value_checks(enabled)
    try:
        yield
    finally:
        set_value_checks(previous)


def describe(t: Tensor) -> str:
    """A short description of a tensor for error messages."""
    return f"shape {tuple(t.shape)}, dtype {t.dtype}, device {t.device}"


def check_tensor(x: object, name: str) -> Tensor:
    if not isinstance(x, Tensor):
        raise TypeError(f"{name} must be a torch.Tensor, got {type(x).__name__}.")
    return x


def check_float(x: Tensor, name: str) -> Tensor:
    """Refuses integer, bool and complex tensors; returns ``x``."""
    if not x.dtype.is_floating_point:
        raise TypeError(
            f"{name} must be a floating-point tensor, got {describe(x)}. "
            f"Convert it first, e.g. {name}.float()."
        )
    return x


def compute_dtype(x: Tensor) -> torch.dtype:
    """float64 stays float64; float32, float16 and bfloat16 are computed in float32."""
    return torch.float64 if x.dtype == torch.float64 else torch.float32


def check_cost(cost: object, name: str = "cost") -> Tensor:
    """Checks a ``(..., T, N)`` cost tensor's type, dtype and shape (not its values)."""
    cost = check_float(check_tensor(cost, name), name)
    if cost.dim() < 2:
        raise ValueError(
            f"{name} must have at least 2 dims (..., T, N): T learner frames by N demo "
            f"frames; got {describe(cost)}. For a single learner frame use shape (1, N)."
        )
    T, N = cost.shape[-2:]
    if T == 0 or N == 0:
        raise ValueError(
            f"{name} must have at least one learner frame and one demo frame, got T={T}, "
            f"N={N} ({describe(cost)}). Drop empty trajectories or demos before computing "
            f"rewards (empty batch dims are fine: they give empty results)."
        )
    return cost


def check_cost_and_lengths(
    cost: object, demo_lengths: object, learner_lengths: object
) -> tuple[Tensor, Tensor | None, Tensor | None]:
    """Checks a ``(..., T, N)`` cost and its optional demo (N) and learner (T) lengths.

    Returns ``(cost, n, t)`` with the lengths as int64 tensors of the cost's leading dims
    (or None): the shared entry check of every reward function.
    """
    cost = check_cost(cost)
    batch_shape = cost.shape[:-2]
    T, N = cost.shape[-2:]
    n = check_lengths(
        demo_lengths, "demo_lengths", batch_shape=batch_shape, max_len=N, device=cost.device
    )
    t = check_lengths(
        learner_lengths, "learner_lengths", batch_shape=batch_shape, max_len=T,
        device=cost.device, dim_name="T",
    )
    return cost, n, t


def check_positive_scalar(value: object, name: str) -> float:
    """A finite number > 0 (a Python number or a one-element tensor)."""
    v = _as_float(value, name)
    if not (math.isfinite(v) and v > 0):
        raise ValueError(f"{name} must be a finite number > 0, got {value!r}.")
    return v


def check_nonnegative_scalar(value: object, name: str) -> float:
    v = _as_float(value, name)
    if not (math.isfinite(v) and v >= 0):
        raise ValueError(f"{name} must be a finite number >= 0, got {value!r}.")
    return v


def check_int(value: object, name: str, *, minimum: int) -> int:
    """An integer >= minimum: an int or a numpy integer, never a float or a bool."""
    if isinstance(value, bool) or not isinstance(value, numbers.Integral):
        raise TypeError(f"{name} must be an int, got {type(value).__name__} ({value!r}).")
    value = int(value)
    if value < minimum:
        raise ValueError(f"{name} must be >= {minimum}, got {value}.")
    return value


def check_probability(value: object, name: str) -> float:
    """A number in [0, 1] (a Python number or a one-element tensor, not a string or bool)."""
    v = _as_float(value, name)
    if not (0.0 <= v <= 1.0):
        raise ValueError(f"{name} must be a probability in [0, 1], got {value!r}.")
    return v


def check_choice(value: object, name: str, choices: Sequence[str]) -> str:
    if value not in choices:
        raise ValueError(f"{name} must be one of {list(choices)}, got {value!r}.")
    return value  # type: ignore[return-value]


def _as_float(value: object, name: str) -> float:
    if isinstance(value, Tensor):
        if value.numel() != 1:
            raise ValueError(f"{name} must be a scalar, got a tensor of {describe(value)}.")
        if value.requires_grad and torch.is_grad_enabled():
            # a gradient was asked for but cannot flow through a number: say so instead
            # of detaching (functions that differentiate tau handle it before this check)
            raise TypeError(
                f"{name} is a tensor that requires grad, but here {name} is a "
                f"hyperparameter: it is read as a number and no gradient would reach it. "
                f"Pass {name}.detach() (or a float), or call under torch.no_grad()."
            )
        if value.dtype.is_complex:
            raise TypeError(f"{name} must be a real number, got a tensor of {describe(value)}.")
        return float(value.detach().cpu())
    # numbers.Real: Python and numpy ints and floats (not complex, strings or bools)
    if isinstance(value, bool) or not isinstance(value, numbers.Real):
        raise TypeError(f"{name} must be a number, got {type(value).__name__} ({value!r}).")
    return float(value)


def as_lengths_tensor(lengths: object, name: str, device: torch.device) -> Tensor:
    """``lengths`` as an integer tensor (not yet broadcast); refuses floats and bools."""
    fix = (
        f"Lengths count frames and are never rounded or truncated: pass integers, e.g. "
        f"{name}=torch.tensor([60, 41]) or {name}=[60, 41]; if they are whole numbers held "
        f"as floats, convert them with .long() (tensors) or int(...)."
    )
    if isinstance(lengths, Tensor):
        dt = lengths.dtype
        if dt.is_floating_point or dt.is_complex or dt == torch.bool:
            raise TypeError(f"{name} must hold integers, got {describe(lengths)}. {fix}")
        if lengths.device != device:
            raise ValueError(
                f"{name} is on {lengths.device} but the cost is on {device}: move it with "
                f"{name}.to(cost.device)."
            )
        return lengths
    if isinstance(lengths, bool) or isinstance(lengths, (float, complex, str, bytes)):
        raise TypeError(
            f"{name} must be None, an int, a sequence of ints or an integer tensor, got "
            f"{type(lengths).__name__} ({lengths!r}). {fix}"
        )
    if isinstance(lengths, numbers.Integral):  # int, numpy integers
        return torch.tensor(int(lengths), dtype=torch.long, device=device)
    if isinstance(lengths, Sequence) or hasattr(lengths, "__array__"):
        try:
            t = torch.as_tensor(lengths)
        except (TypeError, ValueError, RuntimeError) as e:
            raise TypeError(
                f"{name} must be None, an int, a sequence of ints or an integer tensor, got "
                f"a {type(lengths).__name__} that is not a rectangular array of numbers "
                f"({e})."
            ) from None
        if t.dtype.is_floating_point or t.dtype.is_complex or t.dtype == torch.bool:
            raise TypeError(
                f"{name} must hold integers, got a {type(lengths).__name__} of "
                f"{str(t.dtype).removeprefix('torch.')} values. {fix}"
            )
        return t.to(device=device, dtype=torch.long)
    raise TypeError(
        f"{name} must be None, an int, a sequence of ints or an integer tensor, got "
        f"{type(lengths).__name__}."
    )


def check_lengths(
    lengths: object,
    name: str,
    *,
    batch_shape: torch.Size,
    max_len: int,
    device: torch.device,
    dim_name: str = "N",
) -> Tensor | None:
    """Validates per-problem lengths against ``batch_shape`` (the leading dims).

    ``lengths`` may be ``None``, an int, a sequence of ints (or a numpy integer array) or an
    integer tensor that broadcasts to ``batch_shape``. Floats are refused (``TypeError``),
    even whole ones, rather than truncated; a shape that does not broadcast (a wrong number
    of lengths) is a ``ValueError``. Returns an int64 tensor of exactly ``batch_shape`` on
    ``device`` (or ``None``).
    """
    if lengths is None:
        return None
    lengths_t = as_lengths_tensor(lengths, name, device).long()
    try:
        lengths_t = torch.broadcast_to(lengths_t, batch_shape)
    except RuntimeError:
        got = tuple(lengths_t.shape)
        raise ValueError(
            f"{name} of shape {got} does not broadcast to the cost's leading dims "
            f"{tuple(batch_shape)} ({lengths_t.numel()} lengths for "
            f"{math.prod(batch_shape)} problems): give one length per problem (a shape "
            f"that broadcasts to {tuple(batch_shape)}), e.g. shape (D,) for a (B, D, T, N) "
            f"cost with D demos (as (1, D) broadcasts over B) or (B, 1) for one length per "
            f"rollout."
        ) from None
    # The bounds of the (small) length vectors are checked even with value checks off:
    # kernels index memory with them. Only on CUDA (a device sync) and while torch.compile
    # traces (a graph break) do they follow the value-check switch; the kernels there clamp.
    always = lengths_t.device.type == "cpu" and not torch.compiler.is_compiling()
    if (_VALUE_CHECKS or always) and lengths_t.numel() > 0:
        lo, hi = int(lengths_t.min()), int(lengths_t.max())
        if lo < 1 or hi > max_len:
            raise ValueError(
                f"{name} must lie in [1, {dim_name}={max_len}] (each problem's valid length "
                f"along the padded {dim_name} axis), got values in [{lo}, {hi}]."
            )
    return lengths_t


def check_same_device(*pairs: tuple[str, Tensor | None]) -> None:
    named = [(n, t) for n, t in pairs if t is not None]
    if not named:
        return
    first_name, first = named[0]
    for n, t in named[1:]:
        if t.device != first.device:
            raise ValueError(
                f"{n} is on {t.device} but {first_name} is on {first.device}: put both on "
                f"the same device, e.g. {n}.to({first_name}.device)."
            )


def raise_if_nonfinite(
    out: Tensor, cost: Tensor | Callable[[], Tensor], name: str = "cost",
    temperature: tuple[str, Any] | None = ("tau", None),
) -> None:
    """Raises a clear error when ``out`` is not finite, blaming ``cost`` if it is the cause.

    Called on a (small) result rather than on the full cost so that the common, valid case
    costs one reduction over the result only; ``cost`` may be a callable producing the
    tensor to inspect (e.g. the cost with its padding masked), evaluated only on failure.
    ``temperature`` names the parameter the costs are divided by and its value (``("reg",
    0.01)``; None: the method has none), so that the advice names the right knob. Skipped
    when value checks are off.
    """
    if not _VALUE_CHECKS or bool(torch.isfinite(out).all()):
        return
    if callable(cost):
        cost = cost()
    bad_nan = bool(torch.isnan(cost).any())
    bad_inf = bool(torch.isinf(cost).any())
    if bad_nan or bad_inf:
        what = "NaN" if bad_nan else "inf"
        where = torch.nonzero(~torch.isfinite(cost))[0].tolist()
        raise ValueError(
            f"{name} contains {what} (first at index {tuple(where)} of {describe(cost)}). "
            f"Costs must be finite: check the features (e.g. zero vectors, NaN observations) "
            f"or mask invalid frames with the lengths arguments instead."
        )
    wider = "" if cost.dtype == torch.float64 else " or float64"
    if temperature is None:
        raise ValueError(
            f"the result is not finite although {name} is ({describe(cost)}): the costs "
            f"overflow {cost.dtype}. Use smaller costs (e.g. normalised features){wider}."
        )
    param, value = temperature
    given = "" if value is None else f"={_scalar_text(value)}"
    raise ValueError(
        f"the result is not finite although {name} is ({describe(cost)}): the costs are too "
        f"large for {cost.dtype} once divided by {param}{given}. Use a larger {param}{wider}."
    )


def _scalar_text(value: Any) -> str:
    try:
        return f"{float(value):g}"
    except (TypeError, ValueError):
        return repr(value)


def split_grad_scalar(value: object, name: str) -> tuple[object, Tensor | None]:
    """``(value to validate, tensor to differentiate or None)`` for a scalar hyperparameter
    (ORCA's ``tau``, OT's ``reg``): a one-element floating tensor that requires grad (or
    carries a forward-mode tangent) is kept for autograd, so that its gradient (tangent) is
    computed; anything else is detached to be checked."""
    if isinstance(value, Tensor) and (
            (value.requires_grad and torch.is_grad_enabled()) or has_tangent(value)):
        if value.numel() != 1 or not value.dtype.is_floating_point:
            raise ValueError(
                f"{name} must be a floating one-element tensor to be differentiated, got "
                f"{describe(value)}."
            )
        return value.detach(), value
    return (value.detach() if isinstance(value, Tensor) else value), None


def transformed() -> bool:
    """Whether forward-mode AD (``torch.autograd.forward_ad``) or a ``torch.func``
    transform (``jvp``, ``vmap``, ``grad``, ...) is active: the C kernels carry no tangents
    and read raw memory, so such calls take the torch paths. Two cheap global reads."""
    from torch._C import _functorch
    from torch.autograd import forward_ad

    return forward_ad._current_level >= 0 or _functorch.peek_interpreter_stack() is not None


def has_tangent(*values: object) -> bool:
    """Whether a forward-mode tangent reaches one of ``values``: a dual tensor of
    ``torch.autograd.forward_ad``, or any tensor under ``torch.func.jvp``."""
    from torch._C import _functorch
    from torch.autograd import forward_ad

    top = _functorch.peek_interpreter_stack()
    if top is not None and top.key() == _functorch.TransformType.Jvp:
        return any(isinstance(v, Tensor) for v in values)
    if forward_ad._current_level < 0:
        return False
    return any(isinstance(v, Tensor) and forward_ad.unpack_dual(v).tangent is not None
               for v in values)


def refuse_forward_ad(what: str, why: str, *values: object) -> None:
    """Raises ``NotImplementedError`` when :func:`has_tangent`: ``what`` would give no (or a
    wrong) tangent, for the reason ``why``; reverse mode works."""
    if has_tangent(*values):
        raise NotImplementedError(
            f"{what} does not support forward-mode AD (torch.autograd.forward_ad / "
            f"torch.func.jvp): {why}, so the tangent would be missing or wrong. Use reverse "
            f"mode (loss.backward(), torch.autograd.grad or torch.func.vjp)."
        )

