"""benchmarks/kernel_ab.py: two revisions' kernels timed side by side, each from its own copy."""

import shutil
import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]

pytestmark = pytest.mark.skipif(
    shutil.which("git") is None or not (ROOT / ".git").exists()
    or subprocess.run(["git", "rev-parse", "HEAD"], cwd=ROOT, capture_output=True).returncode,
    reason="needs a git checkout")


def test_an_ab_times_both_sides_from_their_own_copies(tmp_path):
    from orca_torch.functional import _native

    if not _native.available():
        pytest.skip(f"native kernels unavailable: {_native.unavailable_reason()}")
    from benchmarks.kernel_ab import main

    out = tmp_path / "ab.json"
    res = main(["--a", "HEAD", "--b", "WORKTREE", "--paths", "hard fwd 1x125x50",
                "--rounds", "2", "--min-time", "0.001", "--threads", "1", "--out", str(out)])
    (row,) = res["rows"]
    assert row["path"] == "hard fwd 1x125x50"
    assert row["us_A"] > 0 and row["us_B"] > 0
    assert row["ratio_min"] <= row["ratio_B_over_A"] <= row["ratio_max"]
    head = subprocess.run(["git", "rev-parse", "HEAD"], cwd=ROOT, capture_output=True,
                          text=True).stdout.strip()
    assert res["sides"]["A"]["commit"] == head and res["sides"]["B"]["commit"] == "WORKTREE"
    assert res["sides"]["A"]["machine"]["native_build"]  # each side built its kernels
    assert out.exists() and "ratio_B_over_A" in out.read_text()


def test_an_ab_refuses_unknown_revisions_and_cases():
    from benchmarks.kernel_ab import main

    with pytest.raises(SystemExit, match="is not a revision"):
        main(["--a", "no-such-rev-xyz", "--paths", "hard fwd 1x125x50"])
    with pytest.raises(SystemExit, match="unknown"):
        main(["--paths", "hard fwd 3x3x3"])


def test_the_child_refuses_a_copy_it_was_not_given(tmp_path):
    from benchmarks.kernel_ab import child

    with pytest.raises(SystemExit, match="not from"):
        child(str(tmp_path), ["hard fwd 1x125x50"], 1, 0.001)
