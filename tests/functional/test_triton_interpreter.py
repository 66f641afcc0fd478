"""The Triton ORCA kernels (backend="triton") are exact, checked in Triton's CPU interpreter.

``TRITON_INTERPRET=1`` must be set before triton is imported, so the checks run in a child
process (tiny shapes: the interpreter is slow). Hard variant: forward and gradient bit for
bit equal to the torch column scan (integer upstream gradients, tied costs); smooth: equal
to a float64 torch reference to float tolerance; ragged lengths; float32 and float64.
Skipped when triton is not installed (``pip install -e .[triton]``).
"""

from __future__ import annotations

import importlib.util
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

pytestmark = pytest.mark.skipif(
    importlib.util.find_spec("triton") is None, reason="triton is not installed"
)
ROOT = Path(__file__).resolve().parents[2]

CHECKS = """
import numpy as np, torch
from orca_torch.functional import orca_rewards, _triton
assert _triton.available() and _triton.interpreted(), _triton.unavailable_reason()
rng = np.random.default_rng(0)

def run(cost, backend, g, **kw):
    c = cost.clone().requires_grad_()
    r = orca_rewards(c, backend=backend, log=True, **kw)
    r.backward(g)
    return r.detach(), c.grad

cases = [((1, 1, 1), False), ((2, 5, 1), True), ((3, 1, 4), False), ((4, 7, 5), True)]
for dtype in (torch.float64, torch.float32):
    for (M, T, N), ragged in cases:
        cost = torch.from_numpy(rng.integers(0, 3, size=(M, T, N)) * 0.5).to(dtype)  # ties
        kw = {}
        if ragged:
            kw = {"demo_lengths": torch.from_numpy(rng.integers(1, N + 1, size=M)),
                  "learner_lengths": torch.from_numpy(rng.integers(1, T + 1, size=M))}
        g = torch.from_numpy(rng.integers(-2, 3, size=(M, T))).to(dtype)
        ra, ga = run(cost, "triton", g, tau=0.6, **kw)
        rb, gb = run(cost, "torch", g, tau=0.6, **kw)
        assert torch.equal(ra, rb), ("hard forward", dtype, M, T, N)
        assert torch.equal(ga, gb), ("hard gradient", dtype, M, T, N)
        cost = torch.from_numpy(rng.random((M, T, N)) * 2).to(dtype)
        ra, ga = run(cost, "triton", g, tau=0.6, smooth=0.3, **kw)
        rb, gb = run(cost.double(), "torch", g.double(), tau=0.6, smooth=0.3, **kw)
        tol = 1e-5 if dtype == torch.float32 else 1e-12
        ok = torch.isfinite(rb)
        assert ((ra.double() - rb)[ok].abs().max() <= tol * (1 + rb[ok].abs().max())), "smooth"
        assert ((ga.double() - gb).abs().max() <= tol * (1e-30 + gb.abs().max())), "smooth grad"
# probability rewards and a differentiable tau
cost = torch.rand(2, 4, 3, dtype=torch.float64)
want = orca_rewards(cost, backend="torch")
torch.testing.assert_close(orca_rewards(cost, backend="triton"), want)
tau = torch.tensor(0.8, dtype=torch.float64, requires_grad=True)
(gt,) = torch.autograd.grad(orca_rewards(cost, tau=tau, backend="triton").sum(), tau)
(gr,) = torch.autograd.grad(orca_rewards(cost, tau=tau, backend="torch").sum(), tau)
torch.testing.assert_close(gt, gr)
print("OK")
"""


def test_triton_kernels_in_the_interpreter_match_the_torch_scan():
    env = {**os.environ, "TRITON_INTERPRET": "1", "PYTHONPATH": str(ROOT)}
    proc = subprocess.run(
        [sys.executable, "-c", textwrap.dedent(CHECKS)],
        capture_output=True, text=True, env=env, timeout=600, cwd=ROOT,
    )
    assert proc.returncode == 0 and "OK" in proc.stdout, proc.stdout + proc.stderr[-4000:]
