"""Loader and thin wrappers for the C kernels behind ORCA, DTW, TemporalOT and the cost
matrix on CPU.

The kernels (``_csrc/*.c``) are plain C with no Python or torch headers. They are compiled
on first use with the system C compiler (``$CC``, else ``cc``/``gcc``/``clang``) into a cache
folder (``$ORCA_TORCH_CACHE``, else ``~/.cache/orca_torch``), keyed by the sources, the
flags and the machine, and called through :mod:`ctypes` (which releases the GIL). Each
kernel's C signature is written once, in :data:`_SIGNATURES`, and its ctypes declaration
follows from it.

The cache is safe against partial files: a build goes to a temporary name in the cache
folder and is renamed into place (atomic), next to a ``.sha256`` file with its digest. A
cached library is loaded only if its bytes match that digest (a truncated library would
otherwise be mapped and crash the process with a bus error on first use); one that does
not match, or fails to load, is rebuilt. Where no compiler works, :func:`available` is
False and ``backend="auto"`` falls back to the torch path with a one-time warning; set
``ORCA_TORCH_NATIVE=0`` to never try.

Every wrapper takes ``(M, T, N)`` contiguous CPU tensors in float32 or float64 (the
``*_one`` ones: ``(..., T, N)`` of one problem) and int64 lengths of shape ``(M,)`` (or
None). The kernels check the lengths against T and N themselves before touching memory
(error code 3), whatever the Python-side value checks.
"""

from __future__ import annotations

import ctypes
import errno
import hashlib
import math
import os
import platform
import shutil
import subprocess
import sys
import tempfile
import threading
import warnings
from dataclasses import dataclass
from pathlib import Path

import torch
from torch import Tensor

_CSRC = Path(__file__).with_name("_csrc")
_SOURCES = ("orca_kernel.c", "sinkhorn_band.c", "dist_kernel.c")
# the headers the sources include: they ship in the wheel beside them (pyproject's
# package-data), and a test checks this list against the #include lines
_HEADERS = ("common.h", "orca_hard_impl.h", "orca_smooth_impl.h", "orca_strip_f32.h")
# -fno-trapping-math: the kernels never read the floating-point exception flags, and without
# it GCC keeps the selects around exp/log1p as branches on CPUs without AVX-512 masks, which
# leaves the smooth loops unvectorised on AVX2 (benchmarks/smooth_isa.py). It changes no
# result: every operation still rounds as IEEE says (-ffp-contract=off: no fma).
_COMMON = [
    "-O3", "-fno-math-errno", "-fno-trapping-math", "-ffp-contract=off", "-fPIC", "-shared",
    "-pthread",
]


def _flag_sets() -> tuple[list[str], ...]:
    """The tuned build (``-march=native``, or ``$ORCA_TORCH_MARCH``), then the portable one.

    ``ORCA_TORCH_MARCH=x86-64-v3`` builds for any AVX2 CPU (a cluster of mixed machines, or
    timing the AVX2 code on an AVX-512 one); the value is checked so that it cannot smuggle
    other flags in.
    """
    march = os.environ.get("ORCA_TORCH_MARCH", "native").strip() or "native"
    if not all(c.isalnum() or c in "-_." for c in march):
        raise RuntimeError(
            f"ORCA_TORCH_MARCH={march!r} is not a -march value (expected e.g. native, "
            f"x86-64-v3 or znver4); unset it to build for this machine"
        )
    return ([f"-march={march}", *_COMMON], _COMMON)


_lock = threading.Lock()
_lib: ctypes.CDLL | None = None
_lib_path: Path | None = None
_build_command: str | None = None
_error: str | None = None
_tried = False

# What falling back to the torch paths costs, for the warning of an unavailable build (the
# figures are README's benchmark tables).
SLOWDOWN = (
    "which are 20-50x slower on a batch (ORCA at 256x100x100: 5 us a rollout natively, 113 us "
    "on torch) and up to 400x with gradients"
)

# Work (cost entries, weighted per kernel) from which a kernel is given torch's threads:
# below it, starting a thread costs more than the work it takes over.
THREAD_MIN_WORK = 1 << 18


def _threads(work: int) -> int:
    """The threads a kernel gets for ``work`` (see :data:`THREAD_MIN_WORK`)."""
    return torch.get_num_threads() if work >= THREAD_MIN_WORK else 1


_P, _I64, _INT = ctypes.c_void_p, ctypes.c_int64, ctypes.c_int
_F64 = ctypes.c_double
_REAL = "REAL"  # in _SIGNATURES: the float type of the kernel's suffix
# the suffix and the C float type of each kernel dtype
_FLOATS = {torch.float32: ("f32", ctypes.c_float), torch.float64: ("f64", ctypes.c_double)}

# Every kernel's C signature: name -> (return type, argument types). A name with "{}" is a
# pair of kernels, "{}" being "f32" or "f64" and _REAL float or double; the others have no
# float type. All return an error code (0 ok, 1 a non-finite value, 2 no memory, 3 bad
# arguments, nothing read or written; 4 a case for another kernel) but orca_lanes.
_SIGNATURES = {
    # (cost, M, T, N, nlen, tlen, scale, out, choices, lane_end, want_exp, n_threads)
    "orca_hard_fwd_{}": (_INT, (_P, _I64, _I64, _I64, _P, _P, _REAL, _P, _P, _I64, _INT, _INT)),
    # (cost, T, N, scale, out, want_exp): one problem, no lengths, no choices
    "orca_hard_fwd_one_{}": (_INT, (_P, _I64, _I64, _REAL, _P, _INT)),
    # (gin, M, T, N, nlen, tlen, scale, choices, lane_end, grad, n_threads)
    "orca_hard_bwd_{}": (_INT, (_P, _I64, _I64, _I64, _P, _P, _REAL, _P, _I64, _P, _INT)),
    # (cost, M, T, N, nlen, tlen, tau, gamma, out, checkpoints, K, want_exp, n_threads)
    "orca_smooth_fwd_{}": (
        _INT, (_P, _I64, _I64, _I64, _P, _P, _REAL, _REAL, _P, _P, _I64, _INT, _INT)),
    "orca_smooth_fwd_{}_small": (
        _INT, (_P, _I64, _I64, _I64, _P, _P, _REAL, _REAL, _P, _P, _I64, _INT, _INT)),
    # (cost, M, T, N, nlen, tlen, tau, gamma, checkpoints, K, gin, grad, n_threads)
    "orca_smooth_bwd_{}": (
        _INT, (_P, _I64, _I64, _I64, _P, _P, _REAL, _REAL, _P, _I64, _P, _P, _INT)),
    "orca_smooth_bwd_{}_small": (
        _INT, (_P, _I64, _I64, _I64, _P, _P, _REAL, _REAL, _P, _I64, _P, _P, _INT)),
    # one problem by anti-diagonals: (cost, T, N, tl, nl, tau, gamma, out, want_exp)
    "orca_smooth_fwd_wave_{}_small": (_INT, (_P, _I64, _I64, _I64, _I64, _REAL, _REAL, _P, _INT)),
    # (cost, T, N, tau, gamma, out, want_exp): the same without lengths
    "orca_smooth_fwd_one_{}_small": (_INT, (_P, _I64, _I64, _REAL, _REAL, _P, _INT)),
    # (cost, T, N, tl, nl, tau, gamma, out, checkpoints, K)
    "orca_smooth_fwd_wave_keep_{}_small": (
        _INT, (_P, _I64, _I64, _I64, _I64, _REAL, _REAL, _P, _P, _I64)),
    # (cost, T, N, tl, nl, tau, gamma, checkpoints, K, gin, grad)
    "orca_smooth_bwd_wave_{}_small": (
        _INT, (_P, _I64, _I64, _I64, _I64, _REAL, _REAL, _P, _I64, _P, _P)),
    # (cost, B, T, N, nlen, mlen, out, n_threads)
    "dtw_rewards_{}": (_INT, (_P, _I64, _I64, _I64, _P, _P, _P, _INT)),
    # (cost, B, T, N, start, width, per_problem_stride, reg, iters, out, n_threads)
    "temporal_ot_band_{}": (_INT, (_P, _I64, _I64, _I64, _P, _P, _I64, _F64, _I64, _P, _INT)),
    # (x, R, y, C, F, recheck, mode, out, n_threads)
    "euclid_fwd_{}": (_INT, (_P, _I64, _P, _I64, _I64, _F64, _INT, _P, _INT)),
    # (x, R, y, C, F, w, gx, gy, n_threads)
    "euclid_bwd_{}": (_INT, (_P, _I64, _P, _I64, _I64, _P, _P, _P, _INT)),
    # (dtype_bits, smooth, small) -> problems per lane block
    "orca_lanes": (_INT, (_INT, _INT, _INT)),
}
# the loaded library's kernels, declared: (name of _SIGNATURES, dtype or None) -> function
_kernels: dict[tuple[str, torch.dtype | None], ctypes._CFuncPtr] = {}


def _cache_dir() -> Path:
    root = os.environ.get("ORCA_TORCH_CACHE")
    return Path(root) if root else Path.home() / ".cache" / "orca_torch"


def _compiler() -> str | None:
    for cand in (os.environ.get("CC"), "cc", "gcc", "clang"):
        if cand and shutil.which(cand):
            return cand
    return None


def _source_bytes() -> bytes:
    files = [_CSRC / name for name in (*_HEADERS, *_SOURCES)]
    return b"".join(f.name.encode() + b"\0" + f.read_bytes() for f in files)


def _digest_path(target: Path) -> Path:
    return target.with_name(target.name + ".sha256")


def _verified(target: Path) -> bool:
    """Whether a cached build is complete: its bytes match its digest file."""
    try:
        want = _digest_path(target).read_text().strip()
        data = target.read_bytes()
    except OSError:
        return False
    return hashlib.sha256(data).hexdigest() == want


def _load_verified(target: Path) -> ctypes.CDLL | None:
    """The cached library if it is complete (its digest matches) and loads, else None."""
    if not _verified(target):
        return None
    try:
        return ctypes.CDLL(str(target))
    except OSError:
        return None


def _compile(cc: str, flags: list[str], target: Path) -> str | None:
    """Builds the kernel sources into a temporary file and renames it (and its digest) into
    place.

    Returns None on success, else the compiler's complaint.
    """
    try:
        target.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix=target.name + ".", suffix=".tmp", dir=target.parent)
    except OSError as err:
        raise RuntimeError(
            f"cannot write the kernel cache folder {target.parent} ({err}); set "
            f"ORCA_TORCH_CACHE to a writable folder"
        ) from err
    os.close(fd)
    try:
        proc = subprocess.run(
            [cc, *flags, *(str(_CSRC / s) for s in _SOURCES), "-o", tmp, "-lm"],
            capture_output=True,
            text=True,
        )
        if proc.returncode != 0:
            if "No space left" in proc.stderr or "Disk quota" in proc.stderr:
                raise RuntimeError(_no_space(target.parent))
            return f"{cc} {' '.join(flags)} failed: {_compiler_complaint(proc.stderr)}"
        digest = hashlib.sha256(Path(tmp).read_bytes()).hexdigest()
        fd2, tmp_digest = tempfile.mkstemp(
            prefix=target.name + ".", suffix=".sha.tmp", dir=target.parent
        )
        try:
            with os.fdopen(fd2, "w") as f:
                f.write(digest + "\n")
        except OSError as err:
            Path(tmp_digest).unlink(missing_ok=True)
            if err.errno in (errno.ENOSPC, errno.EDQUOT):
                raise RuntimeError(_no_space(target.parent)) from err
            raise
        os.replace(tmp_digest, _digest_path(target))
        os.replace(tmp, target)  # atomic: readers see the old file or the whole new one
        return None
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)


def _no_space(folder: Path) -> str:
    try:
        free = f"{shutil.disk_usage(folder).free / 2**20:.0f} MiB free"
    except OSError:
        free = "free space unknown"
    return (f"the kernel cache folder {folder} is full ({free}): the kernels (a few MB) could "
            f"not be written; free some space there, or set ORCA_TORCH_CACHE to a folder with "
            f"room")


def _remove_stale(folder: Path, max_age_s: float = 3600.0) -> None:
    """Removes temporaries (``*.tmp``) that a compile killed midway left in the cache."""
    import time

    try:
        entries = list(folder.glob("*.tmp"))
    except OSError:
        return
    now = time.time()
    for p in entries:
        try:
            if now - p.stat().st_mtime > max_age_s:
                p.unlink()
        except OSError:
            pass


def _compiler_complaint(stderr: str) -> str:
    """The compiler's error lines (the first few), else the tail of what it printed."""
    errors = [line.strip() for line in stderr.splitlines() if "error" in line.lower()]
    return " / ".join(errors[:3]) if errors else stderr.strip()[-500:]


# the compiler's ISA macros and the /proc/cpuinfo flag each needs (x86-64)
_ISA_FLAGS = {
    "__SSE4_1__": "sse4_1", "__SSE4_2__": "sse4_2", "__SSSE3__": "ssse3",
    "__POPCNT__": "popcnt", "__AVX__": "avx", "__AVX2__": "avx2", "__FMA__": "fma",
    "__F16C__": "f16c", "__BMI__": "bmi1", "__BMI2__": "bmi2", "__MOVBE__": "movbe",
    "__AVX512F__": "avx512f", "__AVX512BW__": "avx512bw", "__AVX512CD__": "avx512cd",
    "__AVX512DQ__": "avx512dq", "__AVX512VL__": "avx512vl", "__AVX512VNNI__": "avx512_vnni",
    "__AVX512BF16__": "avx512_bf16", "__AVX512VBMI__": "avx512vbmi",
    "__AVX512FP16__": "avx512_fp16",
}


def _cpu_flags() -> set[str] | None:
    """This CPU's feature flags (Linux /proc/cpuinfo), or None where they cannot be read."""
    try:
        text = Path("/proc/cpuinfo").read_text()
    except OSError:
        return None
    for line in text.splitlines():
        if line.startswith("flags"):
            return set(line.split(":", 1)[1].split())
    return None


def _march_problem(cc: str, march: str) -> str | None:
    """Why kernels built with ``-march=march`` cannot run on this CPU (an instruction set it
    enables that the CPU lacks: the process would die of SIGILL), or None. Read from the
    compiler's predefined macros; only checked on x86-64 Linux (elsewhere None)."""
    if platform.machine() not in ("x86_64", "AMD64"):
        return None
    have = _cpu_flags()
    if have is None:
        return None
    try:
        proc = subprocess.run([cc, f"-march={march}", "-dM", "-E", "-x", "c", os.devnull],
                              capture_output=True, text=True, timeout=60)
    except (OSError, subprocess.SubprocessError):
        return None
    if proc.returncode != 0:
        return (f"ORCA_TORCH_MARCH={march!r} is not a -march value {cc} knows "
                f"({_compiler_complaint(proc.stderr)})")
    macros = {line.split()[1] for line in proc.stdout.splitlines() if line.startswith("#define")}
    lacking = sorted({flag for macro, flag in _ISA_FLAGS.items()
                      if macro in macros and flag not in have})
    if lacking:
        return (f"ORCA_TORCH_MARCH={march!r} uses instructions this CPU lacks "
                f"({', '.join(lacking)} are not in /proc/cpuinfo): the kernels would stop the "
                f"process with an illegal instruction")
    return None


def _build() -> ctypes.CDLL:
    cc = _compiler()
    if cc is None:
        raise RuntimeError(
            "no C compiler found (tried $CC, cc, gcc and clang on PATH); install one "
            "(Debian/Ubuntu: apt-get install gcc) or point $CC at it"
        )
    missing = [name for name in (*_SOURCES, *_HEADERS) if not (_CSRC / name).is_file()]
    if missing:
        raise RuntimeError(
            f"the kernel sources {', '.join(missing)} are missing from {_CSRC}: this install "
            f"of orca_torch is incomplete; reinstall it from a complete wheel or checkout"
        )
    source = _source_bytes()
    errors = []
    _remove_stale(_cache_dir())
    flag_sets = _flag_sets()
    march = os.environ.get("ORCA_TORCH_MARCH", "").strip()
    if march and march != "native":
        problem = _march_problem(cc, march)
        if problem is not None:
            warnings.warn(f"{problem}; building the generic kernels instead (slower). "
                          f"Unset ORCA_TORCH_MARCH to build for this CPU.", RuntimeWarning,
                          stacklevel=3)
            flag_sets = flag_sets[1:]
    for i, flags in enumerate(flag_sets):
        key = hashlib.sha256(
            source + " ".join([cc, *flags, platform.machine(), platform.node()]).encode()
        ).hexdigest()[:16]
        target = _cache_dir() / f"orca_kernel_{key}.so"
        lib = _load_verified(target)
        if lib is None:  # missing, partial, damaged or unloadable: build it again
            if i == 0:
                sys.stderr.write(
                    f"orca_torch: compiling the C kernels for this CPU (first use; cached in "
                    f"{_cache_dir()}): about 15 s on a quiet 2-core machine, minutes under "
                    f"load\n")
                sys.stderr.flush()
            err = _compile(cc, flags, target)
            if err is not None:
                errors.append(err)
                if march and i == 0 and len(flag_sets) > 1:
                    warnings.warn(f"ORCA_TORCH_MARCH={march!r} did not build ({err}); "
                                  f"building the generic kernels instead (slower).",
                                  RuntimeWarning, stacklevel=3)
                continue
            try:
                lib = ctypes.CDLL(str(target))
            except OSError as e:
                errors.append(f"{target}: {e}")
                continue
        _declare(lib)
        global _lib_path, _build_command
        _lib_path = target
        _build_command = " ".join([cc, *flags])
        return lib
    raise RuntimeError("compilation failed: " + " | ".join(errors))


def library_path() -> Path | None:
    """The file of the loaded library (None if none is loaded)."""
    _load()
    return _lib_path


def _declare(lib: ctypes.CDLL) -> None:
    """Declares every kernel of ``lib`` from :data:`_SIGNATURES` (into :data:`_kernels`) and
    checks that its lane widths are those of :func:`lanes`."""
    global _kernels, _SMOOTH_LANES32
    kernels = {}
    for name, (restype, argtypes) in _SIGNATURES.items():
        kinds = _FLOATS.items() if "{}" in name else ((None, ("", None)),)
        for dtype, (suffix, real) in kinds:
            fn = getattr(lib, name.format(suffix))
            fn.restype = restype
            fn.argtypes = [real if a is _REAL else a for a in argtypes]
            kernels[name, dtype] = fn
    _kernels = kernels
    count = lib.orca_lanes(32, 1, 0)
    if count not in (32, 64):
        raise RuntimeError(f"unexpected smooth lane count {count} of the C kernels")
    _SMOOTH_LANES32 = count
    for dtype in _FLOATS:  # the Python side agrees
        for smooth in (0, 1):
            for small in (0, 1):
                bits = 64 if dtype == torch.float64 else 32
                if lib.orca_lanes(bits, smooth, small) != lanes(dtype, bool(small),
                                                                bool(smooth)):
                    raise RuntimeError("lane counts of the C kernels and _native.py differ")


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
                    f"orca_torch: the native C kernels are unavailable: {_error}. ORCA, DTW, "
                    f"TemporalOT and cost_matrix fall back to the torch paths, {SLOWDOWN}. Fix "
                    f"the cause above, then check with orca_torch.functional.native_info(); set "
                    f"ORCA_TORCH_NATIVE=0 to choose the torch paths without this warning.",
                    RuntimeWarning,
                    stacklevel=3,
                )
        _tried = True
    return _lib


@dataclass(frozen=True)
class NativeInfo:
    """Whether the C kernels are in use on CPU, and how they were built.

    Attributes:
        available: True when the kernels are compiled and loaded: ``backend="auto"`` then
            runs ORCA, DTW, TemporalOT and cost_matrix in C on CPU tensors.
        reason: why they are not (None when available).
        library: the compiled library's path in the cache folder.
        build: the compiler and flags it was built with (``-march=native``, or the value of
            ``$ORCA_TORCH_MARCH``, when the tuned build worked, else the portable flags).
    """

    available: bool
    reason: str | None
    library: Path | None
    build: str | None

    @property
    def backend(self) -> str:
        """The CPU backend that ``backend="auto"`` chooses: ``"native"`` or ``"torch"``."""
        return "native" if self.available else "torch"


def info() -> NativeInfo:
    """:class:`NativeInfo` of this process (compiles the kernels on the first call)."""
    lib = _load()
    return NativeInfo(lib is not None, _error, _lib_path, _build_command)


def available() -> bool:
    """Whether the C kernels are compiled and loaded (compiles them on the first call)."""
    return _load() is not None


def unavailable_reason() -> str | None:
    """Why :func:`available` is False (None when it is True)."""
    _load()
    return _error


# ------------------------------------------------------------------------------ big buffers
#: buffers at least this large are advised onto transparent huge pages (Linux)
HUGE_MIN_BYTES = 8 << 20
_HUGE = 2 << 20
_MADV_HUGEPAGE = 14
_madvise = None


def _madvise_fn():
    """libc's ``madvise`` (False where there is none or ``ORCA_TORCH_HUGEPAGES=0``)."""
    global _madvise
    if _madvise is None:
        _madvise = False
        if platform.system() == "Linux" and os.environ.get("ORCA_TORCH_HUGEPAGES", "1") != "0":
            try:
                fn = ctypes.CDLL(None, use_errno=True).madvise
                fn.argtypes, fn.restype = [_P, ctypes.c_size_t, _INT], _INT
                _madvise = fn
            except (OSError, AttributeError):
                pass
    return _madvise


def empty_big(shape: tuple[int, ...], dtype: torch.dtype) -> Tensor:
    """``torch.empty(shape, dtype=dtype)`` that the kernel will write whole: a large one
    (>= :data:`HUGE_MIN_BYTES`) is advised onto transparent huge pages first.

    A fresh large CPU tensor is new memory from the OS, and writing it takes one page fault
    per 4 KiB page: for a large backward's gradient those faults can take most of its time,
    and 2 MiB pages take far fewer (``benchmarks/huge_pages.py``; README has the figures).
    Only the page-aligned interior is advised; where THP is off or ``madvise`` fails, the
    tensor is simply used as it is.
    """
    out = torch.empty(shape, dtype=dtype, device=_CPU)
    nbytes = out.numel() * out.element_size()
    if nbytes >= HUGE_MIN_BYTES:
        fn = _madvise_fn()
        if fn:
            start = (out.data_ptr() + _HUGE - 1) & ~(_HUGE - 1)
            end = (out.data_ptr() + nbytes) & ~(_HUGE - 1)
            if end > start:
                fn(start, end - start, _MADV_HUGEPAGE)  # advice only: its result is not needed
    return out


def _ptr(x: Tensor | None) -> int | None:
    """The data pointer of a contiguous tensor (the kernels read it densely)."""
    if x is None:
        return None
    if not x.is_contiguous():
        raise ValueError("internal error: a native kernel was given a strided tensor")
    return x.data_ptr()


def _check_inputs(what: str, *tensors: Tensor | None) -> torch.dtype:
    """The float dtype shared by ``tensors`` (None skipped): the kernels read each one
    densely through its data pointer, as CPU floats of one dtype (float32 or float64) or
    int64 lengths/indices, so a view, another dtype or device would read the wrong bytes or
    out of bounds. A ``ValueError`` (a bug of the caller) otherwise; no copy is made here."""
    dtype = None
    for x in tensors:
        if x is None:
            continue
        # (a negative or conjugate view is contiguous, but its memory holds the other sign)
        ok = x.is_contiguous() and x.is_cpu and not x.is_neg() and not x.is_conj()
        if x.dtype.is_floating_point:
            ok = ok and x.dtype in (torch.float32, torch.float64) and dtype in (None, x.dtype)
            dtype = x.dtype
        else:  # lengths (int64); the hard backward's choices (uint8)
            ok = ok and x.dtype in (torch.int64, torch.uint8)
        if not ok:
            raise ValueError(
                f"internal error: the native {what} kernel was given a {x.dtype} tensor of "
                f"shape {tuple(x.shape)}, strides {x.stride()} on {x.device}: it reads "
                f"contiguous CPU tensors (float32 or float64, one dtype; int64 lengths). "
                f"Please report this with the call that led here."
            )
    return dtype


def _check_rc(rc: int, what: str) -> None:
    """Raises for the kernels' error codes 2 (no memory) and 3 (bad arguments)."""
    if rc == 2:
        raise MemoryError(f"the native {what} kernel could not allocate its scratch buffers")
    if rc == 3:
        raise ValueError(
            f"the native {what} kernel refused its arguments: a length outside [1, T] or "
            f"[1, N], or a size out of range. Nothing was read or written."
        )


# ------------------------------------------------------------------------------ kernels
# every buffer a kernel writes is made on the CPU explicitly: under
# torch.set_default_device("cuda") (or "meta") a bare torch.empty is not, and a kernel
# writing through its pointer would crash
_CPU = torch.device("cpu")
_modes = torch._C._len_torch_function_stack  # active torch function modes (0 normally)


def _kernel(name: str, dtype: torch.dtype) -> ctypes._CFuncPtr:
    """The declared kernel ``name`` (a key of :data:`_SIGNATURES`) for ``dtype``, the
    library loaded on first use."""
    if not _kernels:
        _load()
        if not _kernels:
            raise RuntimeError(f"the native kernels are unavailable: {_error}")
    return _kernels[name, dtype]


def _empty_out(dtype: torch.dtype, *size: int) -> Tensor:
    """An uninitialised CPU result of ``size`` (ints): torch.empty of ints without a dtype
    or device argument where the default dtype is ``dtype`` and no torch function mode
    (such as ``torch.set_default_device``'s) is active, so that it is a CPU tensor (the
    cheapest way torch makes a tensor; a single rollout's call is dominated by such
    overheads); else both given explicitly."""
    if dtype is torch.get_default_dtype() and not _modes():
        return torch.empty(*size)
    return torch.empty(size, dtype=dtype, device=_CPU)


# ------------------------------------------------------------------------------ lane blocks
# float32's smooth lane blocks: 64 problems where the library was built with AVX-512, 32
# otherwise (read from the loaded library by _declare; 64 until it is loaded)
_SMOOTH_LANES32 = 64


def lanes(dtype: torch.dtype, small: bool = False, smooth: bool = False) -> int:
    """Problems per lane block of the kernels for ``dtype`` (the narrow blocks if small;
    the smooth kernels' wide blocks are twice the hard ones, to hide exp/log1p latency,
    except float32's on a build without AVX-512, which are as wide as the hard ones). The
    one place the Python side knows the widths; :func:`_declare` checks them against the
    library's ``orca_lanes``."""
    f64 = dtype == torch.float64
    if small:
        return 4 if f64 else 8
    if f64:
        return 32 if smooth else 16
    if smooth:  # the loaded library's count (its callers run after it is loaded)
        return _SMOOTH_LANES32
    return 32


def _lane_end(M: int, dtype: torch.dtype) -> int:
    """Problems ``[0, lane_end)`` go through the hard kernels' lane blocks, the rest one by
    one."""
    W = lanes(dtype)
    return (M // W) * W


def choice_bytes(M: int, T: int, N: int, dtype: torch.dtype) -> int:
    """Bytes of the hard backward's saved choices: one bit per cell in full lane blocks,
    one byte per cell for the problems done one by one."""
    end = _lane_end(M, dtype)
    return (end // lanes(dtype)) * T * N * 4 + (M - end) * T * N


# ------------------------------------------------------------------------------ ORCA, hard
def orca_hard_one(cost: Tensor, scale: float, want_exp: bool) -> tuple[Tensor, bool]:
    """Hard ORCA of ONE problem without lengths (``orca_hard_fwd_one``): ``cost`` a
    contiguous ``(..., T, N)`` float32/float64 CPU tensor whose leading dims hold one
    problem. Returns ``(out, bad)``, ``out`` of shape ``(..., T)``; no other check is made
    (this is the single rollout's route, whose Python costs as much as its kernel)."""
    shape = cost.shape
    out = _empty_out(cost.dtype, *shape[:-1]) if len(shape) > 2 else _empty_out(
        cost.dtype, shape[0])
    rc = _kernel("orca_hard_fwd_one_{}", cost.dtype)(
        cost.data_ptr(), shape[-2], shape[-1], scale, out.data_ptr(), want_exp)
    if rc > 1:
        _check_rc(rc, "ORCA")
    return out, rc == 1


def orca_hard(
    cost: Tensor,
    scale: float,
    n: Tensor | None,
    t: Tensor | None,
    *,
    want_exp: bool,
    keep_choices: bool,
) -> tuple[Tensor, Tensor | None, bool]:
    """Hard ORCA of ``log P = cost * scale`` (``scale = -1 / tau``), ``orca_hard_fwd``.

    Returns ``(out, choices, bad)``: ``out`` ``(M, T)`` log rewards, or rewards with
    ``want_exp``, padded steps ``-inf`` (0); ``choices`` the backward's uint8 buffer (or
    None); ``bad`` True when a valid entry of ``cost * scale`` or a result was not finite.
    """
    _check_inputs("ORCA", cost, n, t)
    M, T, N = cost.shape
    out = _empty_out(cost.dtype, M, T)
    ch = None
    if keep_choices:
        ch = empty_big((choice_bytes(M, T, N, cost.dtype),), torch.uint8)
    rc = _kernel("orca_hard_fwd_{}", cost.dtype)(
        cost.data_ptr(), M, T, N, _ptr(n), _ptr(t), scale, out.data_ptr(), _ptr(ch),
        _lane_end(M, cost.dtype), want_exp, _threads(M * T * N),
    )
    _check_rc(rc, "ORCA")
    return out, ch, rc == 1


def orca_hard_backward(
    grad_out: Tensor, n: Tensor | None, t: Tensor | None, scale: float, choices: Tensor, N: int
) -> Tensor:
    """Gradient ``(M, T, N)`` of the cost from the log rewards' gradient ``(M, T)``."""
    _check_inputs("ORCA backward", grad_out, n, t, choices)
    M, T = grad_out.shape
    grad = empty_big((M, T, N), grad_out.dtype)
    rc = _kernel("orca_hard_bwd_{}", grad_out.dtype)(
        grad_out.data_ptr(), M, T, N, _ptr(n), _ptr(t), scale, choices.data_ptr(),
        _lane_end(M, grad_out.dtype), grad.data_ptr(), _threads(M * T * N),
    )
    _check_rc(rc, "ORCA backward")
    return grad


# ------------------------------------------------------------------------------ ORCA, smooth
def _smooth_layout(M: int, T: int, N: int, dtype: torch.dtype) -> tuple[bool, int, int]:
    """(small, lanes, K): narrow blocks below a full wide block; segments of K rows, about
    sqrt(T), long enough that the checkpoints (the state before every segment but the
    first) take at most one byte per cost entry."""
    small = M < lanes(dtype, smooth=True)
    W = lanes(dtype, small, smooth=True)
    blocks = -(-M // W)
    elem = 8 if dtype == torch.float64 else 4
    # (ceil(T / K) - 1) * blocks * W * N * elem <= M * T * N
    cmax = (M * T) // (blocks * W * elem)
    K = max(-(-T // (cmax + 1)), math.isqrt(max(T - 1, 0)) + 1)
    return small, W, min(K, T)


def _wave_layout(T: int, N: int, tl: int, nl: int, elem: int) -> tuple[int, int]:
    """(K, count) of a lone rollout's smooth forward for a gradient: it keeps the state of
    every K-th of its D = tl + nl - 2 anti-diagonals (``count`` of them, nl - 1 values each),
    about sqrt(D) of them and at most one byte per cost entry; the backward recomputes K
    diagonals at a time from them."""
    D, W = tl + nl - 2, nl - 1
    cmax = (T * N) // (W * elem)  # checkpoints that fit in T * N bytes
    K = max(-(-D // (cmax + 1)), math.isqrt(max(D - 1, 0)) + 1)
    K = min(K, D)
    return K, -(-D // K) - 1


def smooth_checkpoint_numel(M: int, T: int, N: int, dtype: torch.dtype) -> int:
    small, W, K = _smooth_layout(M, T, N, dtype)
    return -(-M // W) * (-(-T // K) - 1) * N * W


def orca_smooth_one(cost: Tensor, tau: float, gamma: float, want_exp: bool
                    ) -> tuple[Tensor, bool]:
    """Smooth ORCA (temperature ``gamma``) of ONE problem without lengths by the
    anti-diagonal kernel (``orca_smooth_fwd_one``): ``cost`` a contiguous ``(..., T, N)``
    float32/float64 CPU tensor whose leading dims hold one problem. Returns ``(out, bad)``,
    ``out`` of shape ``(..., T)``; no other check is made (the single rollout's route)."""
    shape = cost.shape
    out = _empty_out(cost.dtype, *shape[:-1]) if len(shape) > 2 else _empty_out(
        cost.dtype, shape[0])
    rc = _kernel("orca_smooth_fwd_one_{}_small", cost.dtype)(
        cost.data_ptr(), shape[-2], shape[-1], tau, gamma, out.data_ptr(), want_exp)
    if rc > 1:
        _check_rc(rc, "smooth ORCA")
    return out, rc == 1


def orca_smooth_wave(
    cost: Tensor, tau: float, gamma: float, n: Tensor | None, t: Tensor | None, *,
    want_exp: bool, keep: bool,
) -> tuple[Tensor, Tensor | None, bool]:
    """Smooth ORCA of ONE ``(1, T, N)`` problem by the anti-diagonal kernels
    (``orca_smooth_fwd_wave``, ``orca_smooth_fwd_wave_keep``); returns ``(out, checkpoints
    or None, bad)`` as :func:`orca_smooth`, the checkpoints being every K-th diagonal,
    ``(count, nl - 1)`` (2-D). The cases the keeping kernel leaves to the lane kernels (a
    demo of one frame, a non-finite scaled cost, a demo much longer than the rollout; and
    rewards rather than log rewards) go to :func:`orca_smooth`."""
    _check_inputs("smooth ORCA", cost, n, t)
    M, T, N = cost.shape
    tl = T if t is None else int(t[0])
    nl = N if n is None else int(n[0])
    if not keep:
        out = torch.empty((M, T), dtype=cost.dtype, device=_CPU)
        rc = _kernel("orca_smooth_fwd_wave_{}_small", cost.dtype)(
            cost.data_ptr(), T, N, tl, nl, tau, gamma, out.data_ptr(), int(want_exp))
        _check_rc(rc, "smooth ORCA")
        return out, None, rc == 1
    if not (1 <= tl <= T and 1 <= nl <= N):
        _check_rc(3, "smooth ORCA")  # (before sizing its buffer by them)
    if nl >= 2 and not want_exp:  # (a gradient's forward: log rewards)
        out = torch.empty((M, T), dtype=cost.dtype, device=_CPU)
        K, count = _wave_layout(T, N, tl, nl, cost.element_size())
        ck = torch.empty((max(count, 1), nl - 1), dtype=cost.dtype, device=_CPU)
        rc = _kernel("orca_smooth_fwd_wave_keep_{}_small", cost.dtype)(
            cost.data_ptr(), T, N, tl, nl, tau, gamma, out.data_ptr(), ck.data_ptr(), K)
        if rc != 4:  # (4: a case for the lane kernels)
            _check_rc(rc, "smooth ORCA")
            return out, ck, rc == 1
    return orca_smooth(cost, tau, gamma, n, t, want_exp=want_exp, keep=keep)


def orca_smooth(
    cost: Tensor, tau: float, gamma: float, n: Tensor | None, t: Tensor | None, *,
    want_exp: bool, keep: bool,
) -> tuple[Tensor, Tensor | None, bool]:
    """Smooth ORCA (temperature ``gamma``) of ``(M, T, N)`` by the lane kernels
    (``orca_smooth_fwd``, narrow blocks below a full wide one); returns ``(out,
    checkpoints or None, bad)``: with ``keep``, what :func:`orca_smooth_backward` needs, at
    most one byte per cost entry (the state before every segment of K rows, 1-D)."""
    _check_inputs("smooth ORCA", cost, n, t)
    M, T, N = cost.shape
    out = torch.empty((M, T), dtype=cost.dtype, device=_CPU)
    small, _, K = _smooth_layout(M, T, N, cost.dtype)
    ck = None
    if keep:  # (at least one element, so that a buffer pointer exists)
        ck = empty_big((max(1, smooth_checkpoint_numel(M, T, N, cost.dtype)),), cost.dtype)
    name = "orca_smooth_fwd_{}_small" if small else "orca_smooth_fwd_{}"
    rc = _kernel(name, cost.dtype)(
        cost.data_ptr(), M, T, N, _ptr(n), _ptr(t), tau, gamma, out.data_ptr(), _ptr(ck), K,
        int(want_exp), _threads(M * T * N * 8),
    )
    _check_rc(rc, "smooth ORCA")
    return out, ck, rc == 1


def orca_smooth_backward(
    cost: Tensor, tau: float, gamma: float, n: Tensor | None, t: Tensor | None,
    checkpoints: Tensor, grad_out: Tensor,
) -> Tensor:
    """Gradient ``(M, T, N)`` of the cost from the log rewards' gradient ``(M, T)``, by the
    kernels whose forward kept ``checkpoints``: the anti-diagonal ones' (2-D, one problem)
    or the lane kernels' (1-D)."""
    _check_inputs("smooth ORCA backward", cost, n, t, checkpoints, grad_out)
    M, T, N = cost.shape
    grad = empty_big((M, T, N), cost.dtype)
    if checkpoints.dim() == 2:  # one rollout's diagonals (orca_smooth_wave)
        tl = T if t is None else int(t[0])
        nl = N if n is None else int(n[0])
        K, _ = _wave_layout(T, N, tl, nl, cost.element_size())
        rc = _kernel("orca_smooth_bwd_wave_{}_small", cost.dtype)(
            cost.data_ptr(), T, N, tl, nl, tau, gamma, checkpoints.data_ptr(), K,
            grad_out.data_ptr(), grad.data_ptr())
        _check_rc(rc, "smooth ORCA backward")
        return grad
    small, _, K = _smooth_layout(M, T, N, cost.dtype)
    name = "orca_smooth_bwd_{}_small" if small else "orca_smooth_bwd_{}"
    rc = _kernel(name, cost.dtype)(
        cost.data_ptr(), M, T, N, _ptr(n), _ptr(t), tau, gamma, checkpoints.data_ptr(), K,
        grad_out.data_ptr(), grad.data_ptr(), _threads(M * T * N * 8),
    )
    _check_rc(rc, "smooth ORCA backward")
    return grad


# ------------------------------------------------------------------------------ DTW
def dtw_rewards(cost: Tensor, n: Tensor | None, m: Tensor | None) -> Tensor:
    """DTW rewards ``(B, T)`` of a ``(B, T, N)`` CPU cost by the C kernel (same float ops as
    the torch wavefront). ``n``/``m``: int64 ``(B,)`` demo / learner lengths or None; the
    cost's padding must be finite (it is not read for the result)."""
    B, T, N = cost.shape
    c = cost.resolve_neg().contiguous()
    out = torch.empty((B, T), dtype=c.dtype, device=_CPU)
    nl = None if n is None else n.reshape(-1).to(torch.int64).contiguous()
    ml = None if m is None else m.reshape(-1).to(torch.int64).contiguous()
    _check_inputs("DTW", c, nl, ml)
    rc = _kernel("dtw_rewards_{}", c.dtype)(
        c.data_ptr(), B, T, N, _ptr(nl), _ptr(ml), out.data_ptr(), _threads(B * T * N))
    _check_rc(rc, "DTW")
    return out


# ------------------------------------------------------------------------------ TemporalOT
def temporal_ot_band(
    cost: Tensor, start: Tensor, width: Tensor, per_problem: bool, reg: float, iters: int
) -> Tensor:
    """TemporalOT rewards ``(B, T)`` on the band only (see ``_csrc/sinkhorn_band.c``).

    ``start`` / ``width``: int64 first band column and band width of every row, ``(T,)``
    shared by all problems or ``(B, T)`` when ``per_problem``.
    """
    _check_inputs("TemporalOT", cost, start, width)
    B, T, N = cost.shape
    out = torch.empty((B, T), dtype=cost.dtype, device=_CPU)
    rc = _kernel("temporal_ot_band_{}", cost.dtype)(
        cost.data_ptr(), B, T, N, start.data_ptr(), width.data_ptr(), T if per_problem else 0,
        reg, iters, out.data_ptr(), _threads(B * T * N * 4),
    )
    _check_rc(rc, "TemporalOT")
    return out


# ------------------------------------------------------------------------------ distances
def euclid(x: Tensor, y: Tensor, *, mode: str, recheck: float = 0.0) -> Tensor:
    """Distances ``(R, C)`` between the rows of ``x`` ``(R, F)`` and ``y`` ``(C, F)`` from
    the differences, in the inputs' dtype (see ``_csrc/dist_kernel.c``).

    ``mode``: ``"squared"`` (``|x - y|^2``), ``"root"`` (``|x - y|``) or ``"cosine"``
    (``1 - cos = |u - v|^2 / 2`` of the unit rows, which the kernel computes from the
    rows, scaled by the caller into the safe range; clamped to [0, 2], 1 where a row is
    zero). ``recheck``: pairs whose fast sum is below it are recomputed in double.
    """
    _check_inputs("distance", x, y)
    R, F = x.shape
    C = y.shape[0]
    out = torch.empty((R, C), dtype=x.dtype, device=_CPU)
    rc = _kernel("euclid_fwd_{}", x.dtype)(
        _ptr(x), R, _ptr(y), C, F, recheck, _DIST_MODES[mode], out.data_ptr(),
        _threads(R * C * F // 8))
    _check_rc(rc, "distance")
    return out


_DIST_MODES = {"squared": 0, "root": 1, "cosine": 2}


def euclid_backward(x: Tensor, y: Tensor, w: Tensor) -> tuple[Tensor, Tensor]:
    """``(gx, gy)``: ``gx[r] = sum_c w[r, c] (x_r - y_c)`` and
    ``gy[c] = sum_r w[r, c] (y_c - x_r)``."""
    _check_inputs("distance backward", x, y, w)
    R, F = x.shape
    C = y.shape[0]
    gx = torch.empty((R, F), dtype=x.dtype, device=_CPU)
    gy = torch.empty((C, F), dtype=x.dtype, device=_CPU)
    rc = _kernel("euclid_bwd_{}", x.dtype)(
        _ptr(x), R, _ptr(y), C, F, _ptr(w), gx.data_ptr(), gy.data_ptr(),
        _threads(R * C * F // 8))
    _check_rc(rc, "distance backward")
    return gx, gy
