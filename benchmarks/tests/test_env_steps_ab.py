"""benchmarks/env_steps_ab.py: a protocol run's env steps per second at two revisions."""

import json
import shutil
import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]

pytestmark = pytest.mark.skipif(
    shutil.which("git") is None or not (ROOT / ".git").exists()
    or subprocess.run(["git", "rev-parse", "HEAD"], cwd=ROOT, capture_output=True).returncode,
    reason="needs a git checkout")


def test_the_speedup_is_a_over_b_of_the_step_cost_by_round(monkeypatch, tmp_path):
    """With train replaced by a stub: a learning step's cost is the wall time difference of
    the two lengths over their step difference (setup cancels); B twice as fast gives 2,
    paired by round under drift; the rounds alternate AB, BA; the sides are git archives."""
    import benchmarks.env_steps_ab as ab

    calls, drift = [], iter(range(1000))

    def fake_train(tree, cache, steps, out):
        side = "A" if "src_A" in tree else "B"
        calls.append((side, steps))
        k = 1 + max(0, next(drift) - 2) // 4  # the machine slows between rounds (after the
        # two warm-up runs, 4 runs a round)
        per_step = (0.010 if side == "A" else 0.005) * k
        return 30.0 + per_step * steps, {"update_ms": 1.0}  # 30 s of setup either way

    monkeypatch.setattr(ab, "_train", fake_train)
    out = tmp_path / "ab.json"
    res = ab.main(["--a", "HEAD", "--b", "HEAD", "--rounds", "2", "--lo", "2500", "--hi",
                   "3500", "--out", str(out)])
    assert res["speedup_B_over_A"] == pytest.approx(2.0, rel=0.3)
    sides = [s for s, _ in calls[2:]]  # after each side's warm-up run
    assert sides == ["A", "A", "B", "B", "B", "B", "A", "A"]
    assert {s for _, s in calls[2:]} == {2500, 3500}
    assert Path(res["sides"]["A"]["imported"]).parent.parent.name == "src_A"
    assert json.loads(out.read_text())["ms_per_step"]["B"][0] > 0


@pytest.mark.parametrize("argv", [["--lo", "1500"], ["--lo", "3000", "--hi", "3000"],
                                  ["--rounds", "0"]])
def test_bad_lengths_and_rounds_are_refused(argv):
    from benchmarks.env_steps_ab import main

    with pytest.raises(SystemExit, match="--lo|--rounds"):
        main(["--a", "HEAD", *argv])
