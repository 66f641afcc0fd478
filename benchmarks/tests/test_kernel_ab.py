"""benchmarks/kernel_ab.py: two revisions' kernels timed side by side, each from its own copy."""

import shutil
import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]

pytestmark = pytest.mark.skipif(
    shutil.which("git") is None or not (ROOT / ".git").exists()
    or subprocess.run(["git", "rev-parse", "HEAD"], cwd=ROOT, capture_output=True).returncode,
    reason="needs a git checkout")


def _head() -> str:
    return subprocess.run(["git", "rev-parse", "HEAD"], cwd=ROOT, capture_output=True,
                          text=True).stdout.strip()


def test_an_ab_times_both_sides_from_their_own_copies(tmp_path):
    """A real A/B at tiny sizes: A from its git archive, B from this checkout, each child
    importing its own copy and building its own kernels; the command names the commit."""
    from orca_torch.functional import _native

    if not _native.available():
        pytest.skip(f"native kernels unavailable: {_native.unavailable_reason()}")
    from benchmarks.kernel_ab import main

    out = tmp_path / "ab.json"
    res = main(["--a", "HEAD", "--b", "WORKTREE", "--paths", "hard fwd 1x125x50",
                "--rounds", "2", "--min-time", "0.001", "--threads", "1", "--out", str(out)])
    (row,) = res["rows"]
    assert row["path"] == "hard fwd 1x125x50" and row["us_A"] > 0 and row["us_B"] > 0
    a, b = res["sides"]["A"], res["sides"]["B"]
    assert a["commit"] == _head() and b["commit"].startswith(f"WORKTREE at {_head()}")
    assert Path(a["imported"]).parent.name == "src_A"  # the archive, not this checkout
    assert Path(b["imported"]) == ROOT / "orca_torch"
    assert a["machine"]["native_build"] and b["machine"]["native_build"]
    assert f"--a {_head()} --b WORKTREE" in res["command"]
    assert out.exists() and "ratio_B_over_A" in out.read_text()


def test_the_ratio_is_b_over_a_paired_by_round_in_alternating_order(monkeypatch):
    """With the children replaced by stubs: B about twice as fast gives about 0.5 (each
    round's B / A, paired by round); rounds run AB, BA, ..."""
    import benchmarks.kernel_ab as ab

    order, rounds = [], iter(range(100))

    def fake_child(tree, cache, args, paths):
        side = "A" if tree.endswith("src_A") else "B"
        order.append(side)
        k = next(rounds)
        us = (2.0 if side == "A" else 1.0) * (1 + k)  # drift between rounds
        return {"us_per_rollout": {p: us for p in paths}, "machine": {"cpu": "x", "isa": [],
                "threads": 1, "torch": "t"}, "orca_torch": tree + "/orca_torch"}

    monkeypatch.setattr(ab, "_run_child", fake_child)
    res = ab.main(["--a", "HEAD", "--b", "HEAD", "--paths", "hard fwd 1x125x50",
                   "--rounds", "4"])
    assert order[2:] == list("ABBAABBA")  # after one build call per side
    (row,) = res["rows"]
    # each round's ratio is B / A of that round; the drift between the sides of a round
    # makes the ratios differ from 0.5, so a swap or a mispairing would show
    assert row["ratio_min"] < row["ratio_B_over_A"] < row["ratio_max"] < 1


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
