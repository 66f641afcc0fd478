"""The C-API entry points (``_csrc/pycall.c``) that single rollouts and small batches call
instead of ctypes: the same kernels, the same bits, the same argument rules, the GIL
released, and ctypes again where the Python headers are missing."""

from __future__ import annotations

import ctypes
import hashlib
import os
import subprocess
import sys
import sysconfig
import threading
import time
from pathlib import Path

import pytest
import torch

from orca_torch.functional import _native

pytestmark = pytest.mark.skipif(not _native.available(), reason="native kernels unavailable")
HEADERS = (Path(sysconfig.get_paths().get("include") or "/nonexistent") / "Python.h").is_file()
needs_headers = pytest.mark.skipif(not HEADERS, reason="no Python headers here")


def _module():
    """The extension module the loaded kernels' entry points belong to."""
    mod = getattr(_native._ONE32, "__self__", None)
    assert getattr(mod, "__name__", None) == "_orca_pycall", _native._ONE32
    return mod


def _ctypes_fn(name: str):
    """The same kernel through ctypes (the loaded library, with _native's argtypes)."""
    return getattr(_native._load(), name)


@needs_headers
def test_small_calls_go_through_the_c_api_where_the_headers_exist():
    assert _native.info().calls == "C-API"
    for fn in (_native._ONE32, _native._ONE64, _native._FWD32, _native._FWD64,
               _native._SMOOTH_ONE32, _native._SMOOTH_ONE64, _native._BWD32, _native._BWD64):
        assert type(fn).__name__ == "builtin_function_or_method", fn
        assert not isinstance(fn, ctypes._CFuncPtr)


def _cases(seed: int):
    g = torch.Generator().manual_seed(seed)
    for _ in range(6):
        T = int(torch.randint(1, 70, (1,), generator=g))
        N = int(torch.randint(1, 40, (1,), generator=g))
        for dtype in (torch.float32, torch.float64):
            cost = torch.rand(T, N, generator=g, dtype=dtype) * 3
            yield T, N, dtype, cost
    cost = torch.rand(20, 9, dtype=torch.float64)
    cost[7, 3] = float("nan")  # the kernels' "bad" return code 1
    yield 20, 9, torch.float64, cost
    yield 20, 9, torch.float32, cost.float()


@needs_headers
@pytest.mark.parametrize("seed", [0, 1])
def test_every_wrapped_kernel_gives_ctypes_bits_and_return_codes(seed):
    mod = _module()
    for T, N, dtype, cost in _cases(seed):
        suf = "f32" if dtype == torch.float32 else "f64"
        scale = -1.0 / 3.0  # rounded to float for float32 by both
        for want_exp in (True, False, 1, 0):
            outs = []
            for fn in (getattr(mod, f"orca_hard_fwd_one_{suf}"),
                       _ctypes_fn(f"orca_hard_fwd_one_{suf}")):
                out = torch.full((T,), 7.0, dtype=dtype)
                rc = fn(cost.data_ptr(), T, N, scale, out.data_ptr(), want_exp)
                outs.append((rc, out))
            assert outs[0][0] == outs[1][0] and outs[0][1].view(-1).numpy().tobytes() == \
                outs[1][1].view(-1).numpy().tobytes()
            outs = []
            for fn in (getattr(mod, f"orca_smooth_fwd_one_{suf}_small"),
                       _ctypes_fn(f"orca_smooth_fwd_one_{suf}_small")):
                out = torch.full((T,), 7.0, dtype=dtype)
                rc = fn(cost.data_ptr(), T, N, 0.7, 0.1, out.data_ptr(), want_exp)
                outs.append((rc, out))
            assert outs[0][0] == outs[1][0]
            assert outs[0][1].numpy().tobytes() == outs[1][1].numpy().tobytes()
        # the batch entry: a tail only (M = 5) and lane blocks with a tail (M = 37), with
        # lengths and without, both result kinds, 1 and 2 threads, and the backward
        for M in (5, 37):
            _check_batch(mod, suf, cost, M, scale)


def _check_batch(mod, suf: str, cost: torch.Tensor, M: int, scale: float) -> None:
    T, N = cost.shape
    dtype = cost.dtype
    end = _native._lane_end(M, dtype)
    batch = cost.expand(M, T, N).contiguous() * torch.linspace(0.5, 1.5, M,
                                                                dtype=dtype)[:, None, None]
    nlen = torch.randint(1, N + 1, (M,), dtype=torch.int64)
    tlen = torch.randint(1, T + 1, (M,), dtype=torch.int64)
    for lens in ((None, None), (nlen, tlen)):
        ptrs = [None if x is None else x.data_ptr() for x in lens]
        for want_exp, threads in ((True, 1), (False, 2), (False, 1), (True, 2)):
            outs = []
            for fn in (getattr(mod, f"orca_hard_fwd_{suf}"), _ctypes_fn(f"orca_hard_fwd_{suf}")):
                out = torch.full((M, T), 7.0, dtype=dtype)
                choices = torch.zeros(_native.choice_bytes(M, T, N, dtype), dtype=torch.uint8)
                rc = fn(batch.data_ptr(), M, T, N, *ptrs, scale, out.data_ptr(),
                        choices.data_ptr(), end, want_exp, threads)
                outs.append((rc, out, choices))
            assert outs[0][0] == outs[1][0]
            assert outs[0][1].numpy().tobytes() == outs[1][1].numpy().tobytes()
            assert torch.equal(outs[0][2], outs[1][2])
        # the backward from the kept choices, both ways
        choices = outs[1][2]
        gin = torch.randn(M, T, dtype=dtype)
        grads = []
        for fn in (getattr(mod, f"orca_hard_bwd_{suf}"), _ctypes_fn(f"orca_hard_bwd_{suf}")):
            grad = torch.full((M, T, N), 7.0, dtype=dtype)
            rc = fn(gin.data_ptr(), M, T, N, *ptrs, scale, choices.data_ptr(), end,
                    grad.data_ptr(), 2)
            grads.append((rc, grad))
        assert grads[0][0] == grads[1][0] == 0
        assert grads[0][1].numpy().tobytes() == grads[1][1].numpy().tobytes()


@needs_headers
def test_bad_sizes_get_the_kernels_refusal_and_nothing_is_written():
    mod = _module()
    out = torch.full((3,), 7.0)
    cost = torch.rand(3, 4)
    for fn in (mod.orca_hard_fwd_one_f32, _ctypes_fn("orca_hard_fwd_one_f32")):
        assert fn(cost.data_ptr(), 0, 4, -1.0, out.data_ptr(), True) == 3
    assert torch.equal(out, torch.full((3,), 7.0))
    bad_len = torch.tensor([9], dtype=torch.int64)  # > N
    assert mod.orca_hard_fwd_f32(cost.data_ptr(), 1, 3, 4, bad_len.data_ptr(), None, -1.0,
                                 out.data_ptr(), None, 0, True, 1) == 3
    assert torch.equal(out, torch.full((3,), 7.0))


@needs_headers
def test_wrong_arguments_are_type_errors_that_name_the_argument_before_any_call():
    mod = _module()
    out = torch.full((3,), 7.0)
    cost = torch.rand(3, 4)
    p, q = cost.data_ptr(), out.data_ptr()
    with pytest.raises(TypeError, match="takes 6 arguments .5 given"):
        mod.orca_hard_fwd_one_f32(p, 3, 4, -1.0, q)
    with pytest.raises(TypeError, match="argument 2: expected an int, got float"):
        mod.orca_hard_fwd_one_f32(p, 3.0, 4, -1.0, q, True)
    with pytest.raises(TypeError, match="argument 1: expected an int address or None, got str"):
        mod.orca_hard_fwd_one_f32("p", 3, 4, -1.0, q, True)
    with pytest.raises(TypeError, match="argument 4: expected a number, got str"):
        mod.orca_hard_fwd_one_f32(p, 3, 4, "x", q, True)
    with pytest.raises(OverflowError, match="argument 6"):
        mod.orca_hard_fwd_one_f32(p, 3, 4, -1.0, q, 1 << 40)
    with pytest.raises(OverflowError):
        mod.orca_smooth_fwd_one_f32_small(p, 1 << 70, 4, 1.0, 0.1, q, True)
    with pytest.raises(OverflowError):  # (not "expected a number")
        mod.orca_smooth_fwd_one_f32_small(p, 3, 4, 10 ** 400, 0.1, q, True)
    with pytest.raises(TypeError, match="init expects a tuple of 8"):
        mod.init((1, 2))
    assert torch.equal(out, torch.full((3,), 7.0))


@needs_headers
@pytest.mark.parametrize("value", [-(1 << 40), 1 << 40, -(1 << 31) - 1, 1 << 31])
def test_an_int_argument_beyond_a_c_int_either_way_is_an_overflow_error(value):
    """(Truncated to 32 bits, -(1 << 40) would be want_exp = 0: the other result kind.)"""
    mod = _module()
    out = torch.full((3,), 7.0)
    cost = torch.rand(3, 4)
    with pytest.raises(OverflowError, match=rf"argument 6: {value} does not fit a C int"):
        mod.orca_hard_fwd_one_f32(cost.data_ptr(), 3, 4, -1.0, out.data_ptr(), value)
    with pytest.raises(OverflowError, match=rf"argument 7: {value} does not fit a C int"):
        mod.orca_smooth_fwd_one_f32_small(cost.data_ptr(), 3, 4, 1.0, 0.1, out.data_ptr(),
                                          value)
    assert torch.equal(out, torch.full((3,), 7.0))
    for fine in (-(1 << 31), (1 << 31) - 1):  # the bounds themselves are C ints
        assert mod.orca_hard_fwd_one_f32(cost.data_ptr(), 3, 4, -1.0, out.data_ptr(),
                                         fine) == 0


@needs_headers
def test_a_call_with_too_many_or_too_few_arguments_is_a_type_error():
    mod = _module()
    out = torch.full((3,), 7.0)
    cost = torch.rand(3, 4)
    args = (cost.data_ptr(), 3, 4, -1.0, out.data_ptr(), True)
    for extra in (args + (0,), args + (0, 0), args[:-1], ()):
        with pytest.raises(TypeError, match=rf"orca_hard_fwd_one_f32 takes 6 arguments "
                                            rf"\({len(extra)} given\)"):
            mod.orca_hard_fwd_one_f32(*extra)
    with pytest.raises(TypeError, match=r"orca_hard_fwd_f32 takes 12 arguments \(13 given\)"):
        mod.orca_hard_fwd_f32(*([0] * 13))
    assert torch.equal(out, torch.full((3,), 7.0))


@needs_headers
def test_integers_with_an_index_are_ints_as_for_ctypes():
    import numpy as np

    mod = _module()
    cost = torch.rand(9, 4)
    outs = []
    for T, N in ((9, 4), (np.int64(9), torch.tensor(4))):
        out = torch.full((9,), 7.0)
        assert mod.orca_hard_fwd_one_f32(cost.data_ptr(), T, N, -0.5, out.data_ptr(),
                                         True) == 0
        outs.append(out)
    assert torch.equal(outs[0], outs[1]) and not torch.equal(outs[0], torch.full((9,), 7.0))


@needs_headers
def test_a_long_call_releases_the_gil():
    """The main thread keeps running while another thread is inside a ~0.1 s kernel."""
    T = N = 3000
    cost = torch.rand(T, N)
    out = torch.empty(T)
    fn = _native._ONE32
    t0 = time.perf_counter()
    fn(cost.data_ptr(), T, N, -1.0, out.data_ptr(), True)
    alone = time.perf_counter() - t0
    worker = threading.Thread(target=fn, args=(cost.data_ptr(), T, N, -1.0, out.data_ptr(), True))
    ticks = 0
    worker.start()
    while worker.is_alive():
        ticks += 1
        time.sleep(0)  # (a held GIL would keep this loop from running until the call ends)
    worker.join()
    assert ticks > 20, (ticks, alone)


def _child(code: str, env: dict) -> str:
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env,
                          timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
    return proc.stdout


PROBE = (
    "import torch, hashlib\n"
    "from orca_torch.functional import orca_rewards, native_info\n"
    "g = torch.Generator().manual_seed(3)\n"
    "c = [torch.rand(1, 40, 17, generator=g), torch.rand(6, 40, 17, generator=g,\n"
    "      dtype=torch.float64), torch.rand(40, 17, generator=g)]\n"
    "r = [orca_rewards(c[0]), orca_rewards(c[1], log=True), orca_rewards(c[2], smooth=0.1),\n"
    "     orca_rewards(c[0].double(), smooth=0.2, log=True)]\n"
    "print('CALLS', native_info().calls)\n"
    "print('BITS', hashlib.sha256(b''.join(x.numpy().tobytes() for x in r)).hexdigest())\n"
)


def _parse(out: str) -> tuple[str, str]:
    lines = dict(line.split(" ", 1) for line in out.splitlines() if " " in line)
    return lines["CALLS"], lines["BITS"]


@needs_headers
def test_without_headers_or_when_disabled_the_same_rewards_come_through_ctypes(tmp_path):
    env = dict(os.environ, ORCA_TORCH_CACHE=str(tmp_path / "cache"))
    env.pop("ORCA_TORCH_PYCALL", None)
    calls, bits = _parse(_child(PROBE, env))
    assert calls == "C-API"
    calls_off, bits_off = _parse(_child(PROBE, dict(env, ORCA_TORCH_PYCALL="0")))
    assert calls_off == "ctypes (disabled by ORCA_TORCH_PYCALL=0)" and bits_off == bits
    no_headers = (
        "import sysconfig\n"
        "_real = sysconfig.get_paths\n"
        f"sysconfig.get_paths = lambda *a, **k: dict(_real(*a, **k), include={str(tmp_path)!r})\n"
    )
    calls_nh, bits_nh = _parse(_child(no_headers + PROBE, env))
    assert calls_nh.startswith("ctypes (no Python.h in ") and "python3-dev" in calls_nh
    assert bits_nh == bits


@needs_headers
def test_a_damaged_cached_module_is_rebuilt(tmp_path):
    env = dict(os.environ, ORCA_TORCH_CACHE=str(tmp_path))
    env.pop("ORCA_TORCH_PYCALL", None)
    assert _parse(_child(PROBE, env))[0] == "C-API"
    built, = tmp_path.glob("orca_pycall_*.so")
    digest = built.with_name(built.name + ".sha256")
    good = built.read_bytes()
    assert digest.read_text().strip() == hashlib.sha256(good).hexdigest()
    built.write_bytes(good[: len(good) // 2])  # truncated: loaded, it could crash
    assert _parse(_child(PROBE, env))[0] == "C-API"
    assert hashlib.sha256(built.read_bytes()).hexdigest() == digest.read_text().strip()
    assert len(built.read_bytes()) > len(good) // 2
    assert not list(tmp_path.glob("*.tmp"))


def test_info_says_how_small_calls_are_made():
    calls = _native.info().calls
    assert calls == "C-API" or calls.startswith("ctypes ("), calls


def test_any_failure_of_the_extension_leaves_the_kernels_on_ctypes(monkeypatch):
    """An unexpected error while building, loading or initialising the extension (here an
    OSError of the build) is no error of the kernels: they stay available through ctypes."""
    def broken(cc):
        raise OSError("[Errno 21] Is a directory: 'orca_pycall_x.so'")

    monkeypatch.setattr(_native, "_pycall_module", broken)
    monkeypatch.setattr(_native, "_calls", _native._calls)  # restored afterwards
    before = _native._ONE32
    _native._use_pycall(_native._load(), "cc")  # (returns: nothing raised)
    assert _native._calls == "ctypes ([Errno 21] Is a directory: 'orca_pycall_x.so')"
    assert _native._ONE32 is before and _native.available()


@needs_headers
def test_the_call_overhead_benchmark_times_both_ways():
    from benchmarks.call_overhead import SIZES, measure

    res = measure(2, 0.001)
    assert set(res["us"]) == {f"1x{T}x{N}" for T, N in SIZES}
    for us in res["us"].values():
        assert set(us) == {"ctypes", "C-API"} and all(v > 0 for v in us.values())
    assert res["machine"]["cpu"]
