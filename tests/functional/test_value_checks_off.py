"""With the value checks off, every backend gives the same, documented answer.

The rule (``orca_torch.functional._checks``): a problem whose valid costs hold a NaN or
``-inf`` gets NaN rewards at all its valid steps, and only that problem (its padded steps
keep 0, ``-inf`` for log rewards); ``+inf`` is a probability 0 / an infinitely bad match,
computed as the maths says; padding, NaN or not, changes nothing. Checked for ORCA hard and
smooth (native C, torch, triton in its CPU interpreter), DTW (native, torch), TemporalOT
(native, torch), OT, threshold, final frame and even, on batches wide enough for the native
lane blocks (70 float32 / 35 float64 problems: full blocks of 32 / 16 and 64 / 32 and the
problems done one by one), with ragged lengths.

Before: native DTW and threshold turned a NaN cost into finite rewards, native ORCA made
every problem of the call NaN for one bad problem, native ORCA gave NaN for a +inf cost,
native TemporalOT swallowed a NaN, native DTW could walk out of its grid on +inf costs,
TemporalOT's and OT's torch paths gave NaN to the row of a NaN off the band only (off-band
kernel entries are e^-80, not 0) and NaN to the padded rows of a bad problem, and streaming
ORCA gave NaN for a +inf cost (inf - inf in its cumsum trick).
"""

from __future__ import annotations

import importlib.util
import math
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest
import torch

from orca_torch.functional import (
    _native,
    dtw_rewards,
    even_rewards,
    final_frame_rewards,
    orca_coverage,
    orca_rewards,
    orca_stream_step,
    ot_rewards,
    temporal_ot_rewards,
    threshold_rewards,
    value_checks,
)
from orca_torch.testing.reference import orca_log_reference

ROOT = Path(__file__).resolve().parents[2]
T, N = 7, 6


def _width(dtype: torch.dtype) -> int:
    return 70 if dtype == torch.float32 else 35


def _bad_problems(dtype: torch.dtype) -> tuple[int, int]:
    return (3, 40) if dtype == torch.float32 else (3, 33)


def _batch(dtype: torch.dtype, ragged: bool, seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    M = _width(dtype)
    cost = (torch.rand(M, T, N, generator=g, dtype=torch.float64) * 2).to(dtype)
    kw = {}
    if ragged:
        kw["learner_lengths"] = torch.randint(2, T + 1, (M,), generator=g)
        # (no more demo frames than learner frames + 2: TemporalOT's band then reaches
        # every demo frame, which its C kernel needs)
        kw["demo_lengths"] = torch.minimum(torch.randint(2, N + 1, (M,), generator=g),
                                           kw["learner_lengths"] + 2)
        for m in _bad_problems(dtype):  # the bad problems are ragged too
            kw["demo_lengths"][m], kw["learner_lengths"][m] = N - 1, T - 2
    return cost, kw


def _valid_rows(kw: dict, M: int) -> torch.Tensor:
    t = kw.get("learner_lengths")
    return torch.ones(M, T, dtype=torch.bool) if t is None else torch.arange(T) < t[:, None]


# ------------------------------------------------------------------ methods x backends
def _orca(smooth):
    def f(cost, backend, **kw):
        return orca_rewards(cost, tau=0.5, smooth=smooth, log=True, backend=backend, **kw)
    return f


def _native_or_torch(fn):
    def f(cost, backend, monkeypatch=None, **kw):
        return fn(cost, **kw)
    return f


METHODS = {
    "orca_hard": (_orca(0.0), ["native", "torch"], "log"),
    "orca_smooth": (_orca(0.3), ["native", "torch"], "log"),
    "dtw": (lambda c, b, **kw: dtw_rewards(c, **kw), ["native", "torch"], "zero"),
    "temporal_ot": (lambda c, b, **kw: temporal_ot_rewards(c, mask_k=2, **kw),
                    ["native", "torch"], "zero"),
    "ot": (lambda c, b, **kw: ot_rewards(c, iters=200, **kw), ["torch"], "zero"),
    "threshold": (lambda c, b, **kw: threshold_rewards(c, threshold=0.5, **kw), ["torch"],
                  "zero"),
    "final_frame": (lambda c, b, **kw: final_frame_rewards(c, **kw), ["torch"], "zero"),
    "even": (lambda c, b, **kw: even_rewards(c, mask_k=1, **kw), ["torch"], "zero"),
}
CASES = [(m, b) for m, (_, backends, _) in METHODS.items() for b in backends]


def _call(method, backend, cost, monkeypatch, **kw):
    fn, _, _ = METHODS[method]
    if backend == "torch" and not method.startswith("orca"):
        # DTW and TemporalOT take their C kernels on CPU whenever they can
        monkeypatch.setattr(_native, "available", lambda: False)
    with value_checks(False):
        out = fn(cost, backend, **kw)
    monkeypatch.undo()
    return out


@pytest.fixture(autouse=True)
def _needs_native(request):
    if "native" in request.node.name and not _native.available():
        pytest.skip(f"native kernels unavailable: {_native.unavailable_reason()}")


@pytest.mark.parametrize("ragged", [False, True], ids=["full", "ragged"])
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64], ids=["f32", "f64"])
@pytest.mark.parametrize("bad", [math.nan, -math.inf], ids=["nan", "minus_inf"])
@pytest.mark.parametrize("method,backend", CASES)
def test_a_bad_problem_is_nan_and_only_it(method, backend, bad, dtype, ragged, monkeypatch):
    cost, kw = _batch(dtype, ragged)
    clean = _call(method, backend, cost, monkeypatch, **kw)
    dirty = cost.clone()
    bads = _bad_problems(dtype)
    dirty[bads[0], 1, 2] = bad  # a cell every method reads from a valid row
    dirty[bads[1], T - 3, 0] = bad
    got = _call(method, backend, dirty, monkeypatch, **kw)
    rows = _valid_rows(kw, cost.shape[0])
    pad = -math.inf if METHODS[method][2] == "log" else 0.0
    others = torch.ones(cost.shape[0], dtype=torch.bool)
    others[list(bads)] = False
    assert torch.equal(got[others], clean[others])  # untouched, bit for bit
    for m in bads:
        assert torch.isnan(got[m][rows[m]]).all(), got[m]
        assert (got[m][~rows[m]] == pad).all(), got[m]


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64], ids=["f32", "f64"])
@pytest.mark.parametrize("method,backend", CASES)
def test_nan_in_padding_changes_nothing(method, backend, dtype, monkeypatch):
    cost, kw = _batch(dtype, ragged=True, seed=1)
    want = _call(method, backend, cost, monkeypatch, **kw)
    dirty = cost.clone()
    t, n = kw["learner_lengths"], kw["demo_lengths"]
    pad_rows = torch.arange(T)[None, :, None] >= t[:, None, None]
    pad_cols = torch.arange(N)[None, None, :] >= n[:, None, None]
    dirty[pad_rows.expand_as(dirty) | pad_cols.expand_as(dirty)] = math.nan
    assert torch.isnan(dirty).any()
    got = _call(method, backend, dirty, monkeypatch, **kw)
    assert torch.equal(got, want)


def _orca_reference(cost: torch.Tensor, smooth: float, kw: dict) -> torch.Tensor:
    """Log rewards by the float64 loop of ORCA_SPEC.md, problem by problem."""
    M = cost.shape[0]
    out = torch.full((M, T), -math.inf, dtype=torch.float64)
    for m in range(M):
        t = int(kw["learner_lengths"][m]) if kw else T
        n = int(kw["demo_lengths"][m]) if kw else N
        L = orca_log_reference(cost[m, :t, :n].double().numpy(), tau=0.5, smooth=smooth)
        out[m, :t] = torch.from_numpy(L[:, n - 1].copy())
    return out


@pytest.mark.parametrize("ragged", [False, True], ids=["full", "ragged"])
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64], ids=["f32", "f64"])
@pytest.mark.parametrize("smooth", [0.0, 0.3], ids=["hard", "smooth"])
@pytest.mark.parametrize("backend", ["native", "torch"])
def test_orca_plus_inf_is_probability_zero(backend, smooth, dtype, ragged, monkeypatch):
    cost, kw = _batch(dtype, ragged, seed=2)
    cost[3, 0, 0] = math.inf  # P = 0 at the first subgoal's first chance: later ones count
    cost[5, :, 0] = math.inf  # the first subgoal is never reached: every reward is 0
    cost[40 if dtype == torch.float32 else 33, 2, :] = math.inf  # a whole learner frame
    cost[7, 0, 0] = cost[7, 1, 0] = math.inf  # from the first cell (smooth: -inf vs -inf)
    got = _call(f"orca_{'hard' if smooth == 0 else 'smooth'}", backend, cost, monkeypatch, **kw)
    want = _orca_reference(cost, smooth, kw)
    assert not torch.isnan(got).any()
    assert torch.isinf(got[5]).all() and (got[5] < 0).all()
    ok = torch.isfinite(want)
    assert torch.equal(torch.isfinite(got), ok)
    tol = 1e-5 if dtype == torch.float32 else 1e-11
    torch.testing.assert_close(got.double()[ok], want[ok], atol=tol, rtol=tol)
    # probability rewards: exp of the same (0 where the log reward is -inf)
    with value_checks(False):
        p = orca_rewards(cost, tau=0.5, smooth=smooth, backend=backend, **kw)
    torch.testing.assert_close(p.double(), want.exp(), atol=tol, rtol=tol)


@pytest.mark.parametrize("ragged", [False, True], ids=["full", "ragged"])
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64], ids=["f32", "f64"])
@pytest.mark.parametrize("smooth", [0.0, 0.3], ids=["hard", "smooth"])
def test_streaming_plus_inf_equals_offline(smooth, dtype, ragged):
    # the streaming recursion's cumsum trick gave inf - inf = NaN on a +inf cost
    cost, kw = _batch(dtype, ragged, seed=8)
    n = kw.get("demo_lengths")
    cost[3, 0, 0] = math.inf  # the first subgoal's first chance
    cost[5, :, 0] = math.inf  # the first subgoal never reached: -inf everywhere
    cost[6, 2, :] = math.inf  # a whole learner frame
    cost[7, 0, 0] = cost[7, 1, 0] = math.inf
    cost[8, 3, 1:4] = math.inf  # a run of columns of one frame (restarts in a row)
    cost[9, :, 2] = math.inf  # a column
    cost[10, 1, 1] = cost[10, 1, 3] = cost[10, 4, 2] = math.inf
    cost[11, :, N - 1 if n is None else int(n[11]) - 1] = math.inf  # the last demo frame
    if n is not None:
        cost[12, 2, int(n[12]) :] = math.inf  # padding: changes nothing
    with value_checks(False):
        want = orca_rewards(cost, tau=0.5, smooth=smooth, log=True, demo_lengths=n)
        state, got = None, []
        for t in range(T):
            r, state = orca_stream_step(state, cost[:, t], tau=0.5, smooth=smooth, log=True,
                                        demo_lengths=n)
            got.append(r)
        got = torch.stack(got, -1)
        p = [orca_stream_step(None, cost[:, 0], tau=0.5, smooth=smooth, demo_lengths=n)[0]]
    assert not torch.isnan(got).any()
    assert (got[5] == -math.inf).all() and (got[11] == -math.inf).all()
    ok = torch.isfinite(want)
    assert torch.equal(torch.isfinite(got), ok)
    assert (~ok).any() and ok[[3, 6, 7, 8, 9, 10]].any()
    tol = 1e-5 if dtype == torch.float32 else 1e-11
    torch.testing.assert_close(got[ok], want[ok], atol=tol, rtol=tol)
    torch.testing.assert_close(p[0], want[:, 0].exp(), atol=tol, rtol=tol)
    # with no +inf cost the value checks change nothing
    clean, _ = _batch(dtype, ragged, seed=8)
    for checks in (True, False):
        with value_checks(checks):
            r, s = orca_stream_step(None, clean[:, 0], tau=0.5, smooth=smooth, demo_lengths=n)
            r, s = orca_stream_step(s, clean[:, 1], tau=0.5, smooth=smooth, demo_lengths=n)
        if checks:
            on = (r, s)
        else:
            torch.testing.assert_close(r, on[0], atol=1e-12, rtol=1e-12)
            torch.testing.assert_close(s, on[1], atol=1e-12, rtol=1e-12)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64], ids=["f32", "f64"])
@pytest.mark.parametrize("method", ["dtw", "temporal_ot"])
def test_plus_inf_native_equals_torch(method, dtype, monkeypatch):
    cost, kw = _batch(dtype, ragged=True, seed=3)
    cost[3, 1, 1] = math.inf
    cost[4, :, 2] = math.inf  # a column the DTW path must cross somewhere: -inf on a row
    cost[6] = math.inf  # every cell: DTW walks the border cells of row and column 0
    cost[6, 0, 0] = math.inf
    native = _call(method, "native", cost, monkeypatch, **kw)
    torch_ = _call(method, "torch", cost, monkeypatch, **kw)
    if method == "dtw":
        assert not torch.isnan(native).any()
        assert torch.equal(native, torch_)
        rows = _valid_rows(kw, cost.shape[0])
        assert (native[6][rows[6]] == -math.inf).all()
        assert torch.isfinite(native[3]).all()  # the path goes around a single +inf cell
    else:
        # one +inf cell: -inf on its row (the plan's entries are clamped above 0, never 0);
        # a problem whose marginals must put mass on +inf cells is NaN on both (on its
        # valid rows; its padded rows keep 0)
        assert (native[3] == -math.inf).sum() == 1 and torch.isfinite(native[3]).sum() > 0
        rows = _valid_rows(kw, cost.shape[0])
        torch.testing.assert_close(native[rows], torch_[rows], atol=1e-5, rtol=1e-4,
                                   equal_nan=True)
        assert (native[~rows] == 0).all() and (torch_[~rows] == 0).all()


def test_dtw_on_plus_inf_costs_stays_in_its_grid():
    # every cell +inf: the ties went to the diagonal, off the grid at column 0 (the C
    # kernel read outside its buffers); the path now follows row and column 0 as the
    # reference does
    code = textwrap.dedent("""
        import math, torch
        from orca_torch.functional import dtw_rewards, value_checks
        c = torch.full((64, 9, 5), math.inf)
        with value_checks(False):
            r = dtw_rewards(c)
        assert (r == -math.inf).all(), r
        print("OK")
    """)
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                          cwd=ROOT, env={**os.environ, "PYTHONPATH": str(ROOT)}, timeout=300)
    assert proc.returncode == 0 and "OK" in proc.stdout, proc.stdout + proc.stderr[-2000:]


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64], ids=["f32", "f64"])
@pytest.mark.parametrize("backend", ["native", "torch"])
def test_temporal_ot_in_band_nan(backend, dtype, monkeypatch):
    cost, kw = _batch(dtype, ragged=False, seed=7)
    clean = _call("temporal_ot", backend, cost, monkeypatch)
    dirty = cost.clone()
    bads = _bad_problems(dtype)
    dirty[bads[0], 1, 2] = math.nan  # on the band (half-width 2 around the diagonal)
    dirty[bads[1], 4, 3] = -math.inf
    got = _call("temporal_ot", backend, dirty, monkeypatch)
    keep = torch.ones(cost.shape[0], dtype=torch.bool)
    keep[list(bads)] = False
    torch.testing.assert_close(got[keep], clean[keep], atol=0, rtol=0)
    assert torch.isnan(got[list(bads)]).all()


def test_threshold_never_advances_on_probability_zero():
    c = torch.tensor([[math.inf, 0.0], [0.0, 5.0], [5.0, 0.0]], dtype=torch.float64)
    with value_checks(False):
        r, a = threshold_rewards(c, threshold=0.0, return_assignment=True)
    # P[0, 0] = 0 is not > 0: stay at subgoal 0; then P = 1 > 0: advance
    assert a.argmax(-1).tolist() == [0, 0, 1]
    np.testing.assert_allclose(r.numpy(), [0.0, 0.5, 1.0])


@pytest.mark.parametrize("backend", ["native", "torch"])
@pytest.mark.parametrize("smooth", [0.0, 0.3], ids=["hard", "smooth"])
def test_gradients_of_the_other_problems_are_untouched(backend, smooth):
    cost, kw = _batch(torch.float64, ragged=True, seed=4)
    g = torch.randn(cost.shape[0], T, generator=torch.Generator().manual_seed(5),
                    dtype=torch.float64)

    def grad(c):
        c = c.clone().requires_grad_()
        with value_checks(False):
            r = orca_rewards(c, tau=0.5, smooth=smooth, log=True, backend=backend, **kw)
        (torch.where(torch.isfinite(r), r, 0.0) * g).sum().backward()
        return c.grad

    dirty = cost.clone()
    dirty[3, 1, 1] = math.nan
    a, b = grad(cost), grad(dirty)
    keep = torch.arange(cost.shape[0]) != 3
    assert torch.equal(a[keep], b[keep])


def test_coverage_of_a_bad_problem_is_nan_on_its_valid_cells():
    cost, kw = _batch(torch.float64, ragged=True, seed=6)
    cost[3, 2, 1] = math.nan
    with value_checks(False):
        L = orca_coverage(cost, **kw)
    n, t = int(kw["demo_lengths"][3]), int(kw["learner_lengths"][3])
    assert torch.isnan(L[3, :t, :n]).all()
    assert (L[3, t:] == -math.inf).all() and (L[3, :, n:] == -math.inf).all()
    assert not torch.isnan(L[torch.arange(cost.shape[0]) != 3]).any()


# ------------------------------------------------------------------ triton (interpreter)
TRITON_CHECKS = """
import math, torch
from orca_torch.functional import orca_rewards, value_checks, _triton
assert _triton.available() and _triton.interpreted(), _triton.unavailable_reason()
g = torch.Generator().manual_seed(0)
for dtype in (torch.float32, torch.float64):
    cost = (torch.rand(5, 5, 4, generator=g, dtype=torch.float64) * 2).to(dtype)
    kw = {"demo_lengths": torch.tensor([4, 3, 4, 2, 4]),
          "learner_lengths": torch.tensor([5, 4, 5, 5, 3])}
    cost[1, 4:] = math.nan  # learner padding
    cost[3, :, 2:] = math.nan  # demo padding
    for smooth in (0.0, 0.3):
        for bad in (math.nan, -math.inf, math.inf):
            c = cost.clone()
            c[2, 1, 1] = bad
            c[4, 0, 0] = math.inf
            with value_checks(False):
                a = orca_rewards(c, tau=0.5, smooth=smooth, log=True, backend="triton", **kw)
                b = orca_rewards(c, tau=0.5, smooth=smooth, log=True, backend="torch", **kw)
            tol = 1e-5 if dtype == torch.float32 else 1e-12
            assert torch.equal(torch.isnan(a), torch.isnan(b)), (smooth, bad, a, b)
            assert torch.equal(torch.isinf(a), torch.isinf(b)), (smooth, bad, a, b)
            ok = torch.isfinite(b)
            assert ((a - b)[ok].abs() <= tol * (1 + b[ok].abs())).all(), (smooth, bad)
            if bad != math.inf:
                assert torch.isnan(a[2]).all() and not torch.isnan(a[[0, 1, 3, 4]]).any()
            else:
                assert not torch.isnan(a).any()
print("OK")
"""


@pytest.mark.skipif(importlib.util.find_spec("triton") is None, reason="triton not installed")
def test_triton_in_its_interpreter_follows_the_same_rule():
    env = {**os.environ, "TRITON_INTERPRET": "1", "PYTHONPATH": str(ROOT)}
    proc = subprocess.run([sys.executable, "-c", textwrap.dedent(TRITON_CHECKS)],
                          capture_output=True, text=True, env=env, timeout=600, cwd=ROOT)
    assert proc.returncode == 0 and "OK" in proc.stdout, proc.stdout + proc.stderr[-4000:]
