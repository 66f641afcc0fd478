"""README's Python examples run as written (so the README stays true)."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from orca_torch.testing.reference import orca_log_reference

README = Path(__file__).resolve().parents[1] / "README.md"
BLOCKS = re.findall(r"```python\n(.*?)```", README.read_text(), flags=re.S)


def test_readme_has_python_examples():
    assert len(BLOCKS) >= 3


@pytest.mark.parametrize("index", range(len(BLOCKS)))
def test_readme_example_runs_and_checks_its_results(index):
    # an example that only runs would stay "passing" with wrong numbers: each one asserts
    assert re.search(r"^assert ", BLOCKS[index], flags=re.M), (
        f"README python block {index} asserts nothing about its results")
    namespace: dict = {}
    exec(compile(BLOCKS[index], f"README.md[python block {index}]", "exec"), namespace)


def test_readme_usage_example_values():
    """The values the usage block computes, against independent float64 computations."""
    ns: dict = {}
    exec(compile(BLOCKS[0], "README.md[python block 0]", "exec"), ns)
    rollouts, demo, demos = ns["rollouts"].double(), ns["demo"].double(), ns["demos"].double()
    # ORCA log rewards of the single demo: the float64 loop reference on the pairwise distance
    for b in (0, 7):
        want = orca_log_reference(torch.cdist(rollouts[b], demo).numpy(), tau=1.0)[:, -1]
        np.testing.assert_allclose(ns["log_rewards"][b].double().numpy(), want, rtol=1e-4)
    # the padded cost (default metric: cosine) is 1 - cos on valid columns, NaN on padding
    cos = F.cosine_similarity(rollouts[:, None, :, None], demos[None, :, None], dim=-1)
    cost = ns["cost"].double()
    for d, n in enumerate(ns["lengths"].tolist()):
        torch.testing.assert_close(cost[:, d, :, :n], 1 - cos[:, d, :, :n], atol=1e-5, rtol=0)
        assert torch.isnan(cost[:, d, :, n:]).all()
    # each rollout keeps the demo with the largest summed reward
    score = torch.logsumexp(ns["r"].double(), dim=-1)  # (B, D)
    assert torch.equal(ns["chosen"], score.argmax(-1))


def test_readme_test_command_is_the_one_ci_runs():
    """The quick start's test command is .ci/run's last line, and it tests both test folders
    (tests/ and benchmarks/tests/), as pyproject's testpaths do."""
    import tomllib

    root = README.parent
    quick_start = README.read_text().split("# 2. run the tests\n", 1)[1].splitlines()[0]
    ci_lines = [line for line in (root / ".ci" / "run").read_text().splitlines()
                if line.strip() and not line.startswith("#")]
    assert quick_start == ci_lines[-1], (quick_start, ci_lines[-1])
    testpaths = tomllib.loads((root / "pyproject.toml").read_text())["tool"]["pytest"][
        "ini_options"]["testpaths"]
    assert quick_start.split()[4:-1] == testpaths == ["tests", "benchmarks/tests"]
