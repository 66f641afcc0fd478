"""How an ORCA call reaches its kernels: every C kernel's signature written once in Python
and agreeing with its C definition, one route for every kind of call, the single rollout's
routes giving the bits of the general ones, what ``native_info()`` says, and the GIL
released while a kernel runs."""

from __future__ import annotations

import dataclasses
import itertools
import re
import subprocess
import threading
import time

import numpy as np
import pytest
import torch

from orca_torch.functional import NativeInfo, _native, native_info, orca_rewards
from orca_torch.functional import orca as orca_module

pytestmark = pytest.mark.skipif(not _native.available(), reason="native kernels unavailable")

_C_SCALARS = {"int64_t": _native._I64, "int": _native._INT, "double": _native._F64,
              "float": _native._FLOATS[torch.float32][1]}


def _c_definitions() -> dict[str, list[str]]:
    """The exported kernels' parameter lists, from the preprocessed sources (the macros
    expanded, with the library's own flags)."""
    flags = [f for f in _native._flag_sets()[0] if f not in ("-shared", "-fPIC", "-pthread")]
    defs = {}
    for src in _native._SOURCES:
        text = subprocess.run([_native._compiler(), *flags, "-E", "-P",
                               str(_native._CSRC / src)], capture_output=True, text=True,
                              check=True).stdout
        text = re.sub(r"\s+", " ", re.sub(r"#pragma[^\n]*", "", text))
        for name, params in re.findall(r"(?:^|[;}] )int (\w+)\(([^()]*)\) ?\{", text):
            defs[name] = [p.strip() for p in params.split(",")]
    return defs


def _ctype_of(param: str):
    if "*" in param:
        return _native._P
    return _C_SCALARS[param.replace("const ", "").split()[0]]


def test_every_kernel_signature_is_that_of_its_c_definition():
    defs = _c_definitions()
    for name, (restype, argtypes) in _native._SIGNATURES.items():
        assert restype is _native._INT
        kinds = _native._FLOATS.values() if "{}" in name else (("", None),)
        for suffix, real in kinds:
            params = defs[name.format(suffix)]
            want = [real if a is _native._REAL else a for a in argtypes]
            assert [_ctype_of(p) for p in params] == want, (name.format(suffix), params)


def test_the_loaded_kernels_are_declared_from_the_table():
    lib = _native._load()
    for (name, dtype), fn in _native._kernels.items():
        restype, argtypes = _native._SIGNATURES[name]
        real = None if dtype is None else _native._FLOATS[dtype][1]
        assert fn.restype is restype
        assert fn.argtypes == [real if a is _native._REAL else a for a in argtypes]
        suffix = "" if dtype is None else _native._FLOATS[dtype][0]
        assert getattr(lib, name.format(suffix)) is fn  # (the library's own function)
    pairs = sum(2 if "{}" in name else 1 for name in _native._SIGNATURES)
    assert len(_native._kernels) == pairs


def test_every_kind_of_call_has_a_route():
    table = orca_module._route_of_key()
    assert set(table) == set(itertools.product(*orca_module._KEY_VALUES))
    # each row of the table is the first match of some call (no row is shadowed)
    assert {id(r[-1]) for r in orca_module._ROUTES} == {id(f) for f in table.values()}


def _bits(x: torch.Tensor) -> bytes:
    return x.detach().contiguous().view(-1).view(torch.uint8).numpy().tobytes()


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_a_single_rollouts_routes_give_the_bits_of_the_general_ones(dtype):
    """A single rollout without lengths takes its own kernel entries and its checks inline;
    with full lengths, in a batch, as a strided view (copied) or with tau a tensor it takes
    the general ones: the same bits, hard and smooth, log and not."""
    rng = np.random.default_rng(3)
    for _ in range(12):
        T, N = int(rng.integers(1, 60)), int(rng.integers(1, 40))
        cost = torch.from_numpy(rng.random((T, N)) * 3).to(dtype)
        for smooth, log in itertools.product((0.0, 0.2), (False, True)):
            kw = dict(smooth=smooth, log=log, tau=0.7)
            one = orca_rewards(cost, **kw)
            assert one.shape == (T,) and one.dtype == dtype
            lengths = orca_rewards(cost, demo_lengths=torch.tensor(N),
                                   learner_lengths=torch.tensor(T), **kw)
            batch = orca_rewards(cost.expand(5, T, N).contiguous(), **kw)
            strided = orca_rewards(cost.t().contiguous().t(), **kw)
            lead = orca_rewards(cost[None, None], **kw)
            tau_tensor = orca_rewards(cost, **dict(kw, tau=torch.tensor(0.7, dtype=torch.float64)))
            for other in (lengths, batch[3], strided, lead[0, 0], tau_tensor):
                assert _bits(other) == _bits(one), (T, N, smooth, log)


def test_native_info_says_how_the_kernels_were_built():
    info = native_info()
    assert [f.name for f in dataclasses.fields(NativeInfo)] == [
        "available", "reason", "library", "build"]
    assert info.available and info.reason is None and info.backend == "native"
    assert info.library.is_file() and info.library.name.startswith("orca_kernel_")
    assert info.library == _native.library_path()
    assert "-O3" in info.build and "-ffp-contract=off" in info.build


def test_the_one_rollout_kernels_refuse_bad_sizes_and_write_nothing():
    lib = _native._load()
    out = torch.full((3,), 7.0)
    cost = torch.rand(3, 4)
    assert lib.orca_hard_fwd_one_f32(cost.data_ptr(), 0, 4, -1.0, out.data_ptr(), True) == 3
    assert lib.orca_smooth_fwd_one_f32_small(cost.data_ptr(), 3, 0, 1.0, 0.1, out.data_ptr(),
                                             True) == 3
    assert torch.equal(out, torch.full((3,), 7.0))


def test_a_long_call_releases_the_gil():
    """The main thread keeps running while another thread is inside a long kernel."""
    cost = torch.rand(3000, 3000)
    worker = threading.Thread(target=orca_rewards, args=(cost,))
    ticks = 0
    worker.start()
    while worker.is_alive():
        ticks += 1
        time.sleep(0)  # (a held GIL would keep this loop from running until the call ends)
    worker.join()
    assert ticks > 20, ticks
