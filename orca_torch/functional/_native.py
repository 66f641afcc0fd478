"""Loader for the optional C kernels behind ``orca_rewards`` and ``dtw_rewards`` on CPU.

The kernel (``_csrc/orca_kernel.c``) is plain C with no Python or torch headers. It is
compiled on first use with the system C compiler (``$CC``, else ``cc``/``gcc``) into a cache
folder (``$ORCA_TORCH_CACHE``, else ``~/.cache/orca_torch``), keyed by the source, the flags
and the machine, and called through :mod:`ctypes` (which releases the GIL). Where no compiler
works, :func:`available` is False and ``backend="auto"`` falls back to the torch path with a
one-time warning; set ``ORCA_TORCH_NATIVE=0`` to never try.
"""

from __future__ import annotations

import ctypes
import hashlib
import os
import platform
import shutil
import subprocess
import tempfile
import threading
import warnings
from pathlib import Path

import torch
from torch import Tensor

_SOURCE = Path(__file__).with_name("_csrc") / "orca_kernel.c"
_FLAG_SETS = (
    ["-O3", "-march=native", "-fno-math-errno", "-fPIC", "-shared", "-pthread"],
    ["-O3", "-fno-math-errno", "-fPIC", "-shared", "-pthread"],
)
_lock = threading.Lock()
_lib: ctypes.CDLL | None = None
_error: str | None = None
_tried = False


def _cache_dir() -> Path:
    root = os.environ.get("ORCA_TORCH_CACHE")
    return Path(root) if root else Path.home() / ".cache" / "orca_torch"


def _compiler() -> str | None:
    for cand in (os.environ.get("CC"), "cc", "gcc", "clang"):
        if cand and shutil.which(cand):
            return cand
    return None


def _build() -> ctypes.CDLL:
    cc = _compiler()
    if cc is None:
        raise RuntimeError("no C compiler found (set $CC or install gcc)")
    source = _SOURCE.read_bytes()
    errors = []
    for flags in _FLAG_SETS:
        key = hashlib.sha256(
            source + " ".join([cc, *flags, platform.machine(), platform.node()]).encode()
        ).hexdigest()[:16]
        target = _cache_dir() / f"orca_kernel_{key}.so"
        if not target.exists():
            target.parent.mkdir(parents=True, exist_ok=True)
            with tempfile.TemporaryDirectory(dir=target.parent) as tmp:
                tmp_so = Path(tmp) / target.name
                proc = subprocess.run(
                    [cc, *flags, str(_SOURCE), "-o", str(tmp_so), "-lm"],
                    capture_output=True,
                    text=True,
                )
                if proc.returncode != 0:
                    errors.append(f"{cc} {' '.join(flags)}: {proc.stderr.strip()[-500:]}")
                    continue
                os.replace(tmp_so, target)  # atomic: concurrent builders do not clash
        lib = ctypes.CDLL(str(target))
        for name, real in (("orca_log_rewards_f32", ctypes.c_float),
                           ("orca_log_rewards_f64", ctypes.c_double)):
            fn = getattr(lib, name)
            fn.restype = ctypes.c_int
            fn.argtypes = [
                ctypes.c_void_p, ctypes.c_int64, ctypes.c_int64, ctypes.c_int64,
                ctypes.c_void_p, ctypes.c_void_p, real, ctypes.c_void_p, ctypes.c_int,
            ]
        for name in ("dtw_rewards_f32", "dtw_rewards_f64"):
            fn = getattr(lib, name)
            fn.restype = ctypes.c_int
            fn.argtypes = [
                ctypes.c_void_p, ctypes.c_int64, ctypes.c_int64, ctypes.c_int64,
                ctypes.c_void_p, ctypes.c_void_p, ctypes.c_void_p, ctypes.c_int,
            ]
        return lib
    raise RuntimeError("compilation failed: " + " | ".join(errors))


def _load() -> ctypes.CDLL | None:
    global _lib, _error, _tried
    if _tried:
        return _lib
    with _lock:
        if _tried:
            return _lib
        if os.environ.get("ORCA_TORCH_NATIVE", "1") == "0":
            _error = "disabled by ORCA_TORCH_NATIVE=0"
        else:
            try:
                _lib = _build()
            except Exception as err:  # noqa: BLE001 - any failure means: use torch
                _error = str(err)
                warnings.warn(
                    f"orca_torch: the native ORCA kernel is unavailable ({_error}); using the "
                    f"slower torch path.",
                    RuntimeWarning,
                    stacklevel=3,
                )
        _tried = True
    return _lib


def available() -> bool:
    """Whether the C kernel is compiled and loaded (compiles it on the first call)."""
    return _load() is not None


def unavailable_reason() -> str | None:
    """Why :func:`available` is False (None when it is True)."""
    _load()
    return _error


def orca_log_rewards(
    cost: Tensor, scale: float, n: Tensor | None, t: Tensor | None
) -> tuple[Tensor, bool]:
    """Log ORCA rewards ``(..., T)`` of ``log P = cost * (-scale)`` by the C kernel.

    Args:
        cost: ``(..., T, N)`` CPU floating tensor (float64 is computed in float64, any
            other float dtype in float32).
        scale: ``1 / tau``.
        n, t: int64 demo/learner lengths of shape ``cost.shape[:-2]`` or None.

    Returns:
        ``(log_rewards, bad)``; ``bad`` is True when a valid entry of ``-cost * scale`` was
        NaN or inf (the rewards are then meaningless). Padded learner steps hold 0.
    """
    lib = _load()
    assert lib is not None, "call available() first"
    dtype = torch.float64 if cost.dtype == torch.float64 else torch.float32
    *lead, T, N = cost.shape
    c = cost.to(dtype).reshape(-1, T, N).contiguous()
    M = c.shape[0]
    out = torch.empty((M, T), dtype=dtype)
    nl = None if n is None else n.reshape(-1).to(torch.int64).contiguous()
    tl = None if t is None else t.reshape(-1).to(torch.int64).contiguous()
    fn = lib.orca_log_rewards_f64 if dtype == torch.float64 else lib.orca_log_rewards_f32
    work = M * T * N
    threads = torch.get_num_threads() if work >= 1 << 16 else 1
    bad = fn(
        c.data_ptr(), M, T, N,
        None if nl is None else nl.data_ptr(),
        None if tl is None else tl.data_ptr(),
        -scale, out.data_ptr(), threads,
    )
    if bad == 2:
        raise MemoryError("the native ORCA kernel could not allocate its scratch buffers")
    return out.reshape(*lead, T), bool(bad)


def dtw_rewards(cost: Tensor, n: Tensor | None, m: Tensor | None) -> Tensor:
    """DTW rewards ``(B, T)`` of a ``(B, T, N)`` CPU cost by the C kernel (same float ops as
    the torch wavefront). ``n``/``m``: int64 ``(B,)`` demo / learner lengths or None; the
    cost's padding must be finite (it is not read for the result)."""
    lib = _load()
    assert lib is not None, "call available() first"
    B, T, N = cost.shape
    c = cost.contiguous()
    out = torch.empty((B, T), dtype=c.dtype)
    nl = None if n is None else n.reshape(-1).to(torch.int64).contiguous()
    ml = None if m is None else m.reshape(-1).to(torch.int64).contiguous()
    fn = lib.dtw_rewards_f64 if c.dtype == torch.float64 else lib.dtw_rewards_f32
    threads = torch.get_num_threads() if B * T * N >= 1 << 16 else 1
    bad = fn(
        c.data_ptr(), B, T, N,
        None if nl is None else nl.data_ptr(),
        None if ml is None else ml.data_ptr(),
        out.data_ptr(), threads,
    )
    if bad:
        raise MemoryError("the native DTW kernel could not allocate its scratch buffers")
    return out
