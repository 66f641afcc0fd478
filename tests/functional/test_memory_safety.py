"""Memory safety: no input, flag or cache state makes a kernel touch memory outside its buffers.

Every dangerous call runs in a child process, so that a crash (segfault, double free, bus
error) fails the test instead of killing pytest. The children check the outcome themselves
and print OK; the parent checks the exit status and that OK was printed.
"""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

from orca_torch.functional import _native

pytestmark = pytest.mark.skipif(not _native.available(), reason="native kernels unavailable")
ROOT = Path(__file__).resolve().parents[2]


def _child(code: str, env: dict | None = None, timeout: float = 240) -> str:
    full_env = {**os.environ, "PYTHONPATH": str(ROOT), **(env or {})}
    proc = subprocess.run(
        [sys.executable, "-c", textwrap.dedent(code)],
        capture_output=True, text=True, env=full_env, timeout=timeout, cwd=ROOT,
    )
    assert proc.returncode == 0, (
        f"child exited with {proc.returncode} (negative: killed by that signal)\n"
        f"stdout: {proc.stdout[-2000:]}\nstderr: {proc.stderr[-3000:]}"
    )
    assert "OK" in proc.stdout, proc.stdout + proc.stderr
    return proc.stdout


def test_out_of_range_lengths_never_reach_memory_with_value_checks_off():
    _child("""
        import torch, pytest
        from orca_torch.functional import (orca_rewards, orca_coverage, dtw_rewards,
            temporal_ot_rewards, ot_rewards, value_checks)
        cost = torch.rand(5, 7, 6)
        bad = [torch.tensor([0, 6, 6, 6, 6]), torch.tensor([8, 1, 1, 1, 1]),  # T = 7, N = 6
               torch.tensor([-3, 2, 2, 2, 2]), torch.tensor([2**40, 2, 2, 2, 2]),
               torch.tensor([2**63 - 1, 2, 2, 2, 2])]
        fns = [
            lambda **k: orca_rewards(cost, **k),
            lambda **k: orca_rewards(cost, smooth=0.2, **k),
            lambda **k: orca_rewards(cost.requires_grad_(), log=True, **k).sum().backward(),
            lambda **k: orca_rewards(cost, backend="torch", **k),
            lambda **k: orca_coverage(cost, **k),
            lambda **k: dtw_rewards(cost, **k),
            lambda **k: temporal_ot_rewards(cost, **k),
            lambda **k: ot_rewards(cost, iters=5, **k),
        ]
        with value_checks(False):
            for lengths in bad:
                for name in ("demo_lengths", "learner_lengths"):
                    for fn in fns:
                        with pytest.raises(ValueError, match="must lie in"):
                            fn(**{name: lengths})
                        cost.requires_grad_(False)
        print("OK")
    """)


def test_kernels_refuse_bad_lengths_themselves():
    """The C entry points check every length before touching memory, whatever Python did."""
    _child("""
        import torch, pytest
        from orca_torch.functional import _native
        assert _native.available()
        for dt in (torch.float32, torch.float64):
            for M in (1, 5, 40):  # the rows kernel and the lane blocks
                cost = torch.rand(M, 9, 7, dtype=dt)
                for bad_n, bad_t in ((0, 0), (-1, -1), (8, 10), (2**40, 2**40), (-2**62, 2**62)):
                    n = torch.full((M,), 3, dtype=torch.long); n[-1] = bad_n  # N = 7
                    t = torch.full((M,), 4, dtype=torch.long); t[0] = bad_t  # T = 9
                    for kw in ({"n": n, "t": None}, {"n": None, "t": t}):
                        with pytest.raises(ValueError, match="refused its arguments"):
                            _native.orca_hard(cost, -1.0, kw["n"], kw["t"], want_exp=False,
                                              keep_choices=True)
                        smooth = [_native.orca_smooth]
                        if M == 1:  # and the one-rollout (anti-diagonal) kernels
                            smooth.append(_native.orca_smooth_wave)
                        for fn in smooth:
                            for keep in (True, False):
                                with pytest.raises(ValueError, match="refused its arguments"):
                                    fn(cost, 1.0, 0.3, kw["n"], kw["t"], want_exp=False,
                                       keep=keep)
                        with pytest.raises(ValueError, match="refused its arguments"):
                            _native.dtw_rewards(cost, kw["n"], kw["t"])
                    # the backward too, with valid forward state
                    _, ch, _ = _native.orca_hard(cost, -1.0, None, None, want_exp=False,
                                                 keep_choices=True)
                    with pytest.raises(ValueError, match="refused its arguments"):
                        _native.orca_hard_backward(torch.ones(M, 9, dtype=dt), n, None, -1.0,
                                                   ch, 7)
        # TemporalOT's band: runs must lie inside [0, N)
        cost = torch.rand(2, 6, 5)
        for start, width in ((-1, 2), (4, 2), (0, 6), (0, -1)):
            st = torch.zeros(6, dtype=torch.long); wd = torch.ones(6, dtype=torch.long)
            st[3], wd[3] = start, width
            with pytest.raises(ValueError, match="refused its arguments"):
                _native.temporal_ot_band(cost, st, wd, False, 0.01, 10)
        print("OK")
    """)


def test_random_lengths_fuzz_never_crashes():
    _child("""
        import numpy as np, torch
        from orca_torch.functional import orca_rewards, dtw_rewards, value_checks
        rng = np.random.default_rng(0)
        with value_checks(False):
            for i in range(300):
                M, T, N = (int(v) for v in rng.integers(1, 40, size=3))
                cost = torch.rand(M, T, N)
                n = torch.from_numpy(rng.integers(-2, N + 3, size=M))
                t = torch.from_numpy(rng.integers(-2, T + 3, size=M))
                ok = bool(((n >= 1) & (n <= N)).all() and ((t >= 1) & (t <= T)).all())
                for fn in (lambda: orca_rewards(cost, demo_lengths=n, learner_lengths=t),
                           lambda: orca_rewards(cost, demo_lengths=n, learner_lengths=t,
                                                smooth=0.1),
                           lambda: dtw_rewards(cost, demo_lengths=n, learner_lengths=t)):
                    try:
                        fn()
                        assert ok
                    except ValueError:
                        assert not ok
        print("OK")
    """)


def test_a_damaged_kernel_in_the_cache_is_rebuilt(tmp_path):
    """A truncated library used to give a bus error in every later process: now it is
    refused (its digest does not match) and rebuilt."""
    import shutil

    env = {"ORCA_TORCH_CACHE": str(tmp_path)}
    probe = """
        import torch
        from orca_torch.functional import _native, orca_rewards
        assert _native.available(), _native.unavailable_reason()
        c = torch.rand(3, 9, 6, dtype=torch.float64)
        assert torch.equal(orca_rewards(c, backend="native", log=True),
                           orca_rewards(c, backend="torch", log=True))
        print("OK", _native.library_path())
    """
    # seed the cache with the library this process built (no compile)
    built = _native.library_path()
    lib = tmp_path / built.name
    shutil.copy(built, lib)
    shutil.copy(built.with_name(built.name + ".sha256"), lib.with_name(lib.name + ".sha256"))
    assert str(lib) in _child(probe, env)
    good = lib.read_bytes()
    lib.write_bytes(good[: len(good) // 2])  # truncated: mapped, it would crash on first use
    assert str(lib) in _child(probe, env)
    assert lib.read_bytes() != good[: len(good) // 2] and len(lib.read_bytes()) > len(good) // 2
    # garbage and no digest (as an older cache left it): rebuilt as well
    lib.with_name(lib.name + ".sha256").unlink()
    lib.write_bytes(b"\x7fELF" + os.urandom(512))
    _child(probe, env)
    assert lib.with_name(lib.name + ".sha256").exists()
    assert not list(tmp_path.glob("*.tmp"))  # no temporary files are left behind


# ------------------------------------------------------------------ huge-page advice
def test_big_buffers_are_advised_on_their_aligned_interior_only(monkeypatch):
    import torch

    calls = []
    monkeypatch.setattr(_native, "_madvise", lambda p, n, advice: calls.append((p, n, advice)))
    small = _native.empty_big((1000,), torch.float32)
    assert small.shape == (1000,) and small.dtype == torch.float32 and calls == []
    big = _native.empty_big((3, 1000, 1000), torch.float64)  # 24 MB
    assert big.shape == (3, 1000, 1000) and big.dtype == torch.float64
    (p, n, advice), = calls
    lo, hi = big.data_ptr(), big.data_ptr() + big.numel() * 8
    assert advice == 14 and p % (2 << 20) == 0 and n % (2 << 20) == 0
    assert lo <= p and p + n <= hi and n >= hi - lo - 2 * (2 << 20)
    big.fill_(1.5)  # the memory is the tensor's, whole
    assert float(big.sum()) == 1.5 * big.numel()


def test_huge_page_advice_can_be_turned_off_and_never_changes_results(monkeypatch):
    import torch

    from orca_torch.functional import orca_rewards

    monkeypatch.setattr(_native, "HUGE_MIN_BYTES", 1)  # advise every buffer of this test
    cost = (torch.rand(3, 40, 30, dtype=torch.float64) * 2).requires_grad_(True)
    grads = {}
    for flag in ("1", "0"):
        monkeypatch.setenv("ORCA_TORCH_HUGEPAGES", flag)
        monkeypatch.setattr(_native, "_madvise", None)  # read the variable again
        for smooth in (0.0, 0.1):
            cost.grad = None
            orca_rewards(cost, log=True, smooth=smooth).sum().backward()
            grads[flag, smooth] = cost.grad.clone()
        assert bool(_native._madvise_fn()) == (flag == "1" and sys.platform == "linux")
    for smooth in (0.0, 0.1):
        assert torch.equal(grads["1", smooth], grads["0", smooth])
