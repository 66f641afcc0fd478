"""The misalignment protocol: trimming, sections, speed-ups, slow-downs, pauses."""

from __future__ import annotations

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from orca_torch.tasks import demo_meta, make_demo, misalign, misalign_index, pause
from orca_torch.tasks.misalign import trim_after_success, trim_index


def _toy_demo(n=60, first_success=30, horizon=100):
    success = torch.zeros(n, dtype=torch.bool)
    success[first_success:] = True
    state = torch.arange(n, dtype=torch.float32)[:, None].repeat(1, 3)
    return make_demo(state, success=success, action=torch.zeros(n, 2),
                     meta={"task": "toy", "horizon": horizon, "seed": 0})


@pytest.mark.parametrize("level", [1, 2, 3, 4, 5])
def test_fast_keeps_every_2_level_th_frame_and_the_last(level):
    n = 57
    index, plan = misalign_index(n, speed="fast", level=level, sections=1, seed=0)
    expected = list(range(0, n, 2 * level))
    if expected[-1] != n - 1:
        expected.append(n - 1)
    assert index.tolist() == expected
    assert plan == [{"start": 0, "stop": n, "change": "fast"}]


@pytest.mark.parametrize("level", [1, 2, 3, 4, 5])
def test_slow_repeats_each_frame_level_extra_times(level):
    n = 23
    index, _ = misalign_index(n, speed="slow", level=level, sections=1, seed=0)
    assert len(index) == n * (level + 1)
    assert index.tolist() == [i for i in range(n) for _ in range(level + 1)]


def _check_sections(n, index, plan, level):
    """Rebuilds the expected index section by section from the plan."""
    sizes = [p["stop"] - p["start"] for p in plan]
    assert sum(sizes) == n and max(sizes) - min(sizes) <= 1  # equal sections
    assert [p["start"] for p in plan][1:] == [p["stop"] for p in plan][:-1]
    expected = []
    for p in plan:
        frames = list(range(p["start"], p["stop"]))
        if p["change"] == "fast":
            frames = frames[:: 2 * level]
        elif p["change"] == "slow":
            frames = [f for f in frames for _ in range(level + 1)]
        expected += frames
    if expected[-1] != n - 1:
        expected.append(n - 1)
    assert index.tolist() == expected


@settings(max_examples=60, deadline=None)
@given(
    n=st.integers(5, 200),
    speed=st.sampled_from(["fast", "slow", "mixed"]),
    level=st.integers(1, 5),
    seed=st.integers(0, 10_000),
)
def test_index_map_follows_the_protocol(n, speed, level, seed):
    index, plan = misalign_index(n, speed=speed, level=level, sections=5, seed=seed)
    assert index.dtype == torch.int64
    assert index[0] == 0 and index[-1] == n - 1  # final frame kept
    assert (index[1:] >= index[:-1]).all()  # order preserved
    changed = [p["change"] for p in plan if p["change"]]
    assert 1 <= len(changed) <= 5
    if speed != "mixed":
        assert set(changed) == {speed}
    _check_sections(n, index, plan, level)
    again, _ = misalign_index(n, speed=speed, level=level, sections=5, seed=seed)
    assert torch.equal(index, again)  # deterministic by seed


def test_num_changed_and_seeds_vary_the_sections():
    picks = {
        tuple(p["change"] is not None for p in misalign_index(50, seed=s, num_changed=2)[1])
        for s in range(20)
    }
    assert len(picks) > 1 and all(sum(p) == 2 for p in picks)
    mixed = {
        p["change"]
        for s in range(20)
        for p in misalign_index(50, speed="mixed", num_changed=5, seed=s)[1]
    }
    assert mixed == {"fast", "slow"}


def test_trim_after_ten_percent_of_horizon_of_success():
    demo = _toy_demo(n=60, first_success=30, horizon=100)
    trimmed = trim_after_success(demo)
    assert trimmed.batch_size[0] == 40  # 10 consecutive successes: frames 30..39
    assert trim_index(torch.tensor([0, 1, 1, 0, 1, 1, 1]).bool(), 3) == 7
    assert trim_index(torch.tensor([0, 1, 0]).bool(), 3) == 3  # never held: keep all


def test_misalign_demo_records_index_map_and_meta():
    demo = _toy_demo()
    out = misalign(demo, speed="fast", level=3, seed=4)
    index, _ = misalign_index(40, speed="fast", level=3, seed=4)
    assert torch.equal(out["index"], index)
    torch.testing.assert_close(out["state"], demo["state"][index])
    assert out["success"][-1] and len(out) < 40
    meta = demo_meta(out)
    assert meta["kind"] == "misaligned" and meta["speed"] == "fast" and meta["level"] == 3
    assert meta["misalign_seed"] == 4 and meta["source_length"] == 40
    assert meta["task"] == "toy" and meta["changed"]
    assert "speed" not in demo_meta(demo)  # the source is left untouched


def test_index_maps_compose():
    demo = _toy_demo()
    slow = misalign(demo, speed="slow", level=2, seed=1)
    paused = pause(slow, at=5, length=4)
    torch.testing.assert_close(paused["state"][:, 0], paused["index"].float())
    assert len(paused) == len(slow) + 4


def test_pause_holds_a_frame():
    demo = _toy_demo(n=10, first_success=5, horizon=20)
    out = pause(demo, at=3, length=2)
    assert out["index"].tolist() == [0, 1, 2, 3, 3, 3, 4, 5, 6, 7, 8, 9]
    assert demo_meta(out)["pause_at"] == 3
    assert pause(demo, at=-1, length=1)["index"].tolist()[-2:] == [9, 9]
    assert torch.equal(pause(demo, at=2, length=0)["index"], torch.arange(10))


@pytest.mark.parametrize("kwargs, message", [
    (dict(speed="faster"), r"speed must be one of \('fast', 'slow', 'mixed'\), got 'faster'"),
    (dict(level=0), r"level must be one of \(1, 2, 3, 4, 5\), got 0"),
    (dict(level=6), r"level must be one of \(1, 2, 3, 4, 5\), got 6"),
    (dict(sections=100), r"sections must be at most the trimmed demo's length \(40\)"),
    (dict(num_changed=6), r"num_changed must be an int in 1..5, got 6"),
])
def test_misalign_errors(kwargs, message):
    with pytest.raises(ValueError, match=message):
        misalign(_toy_demo(), **kwargs)


def test_pause_and_demo_errors():
    demo = _toy_demo(n=10, first_success=5)
    with pytest.raises(ValueError, match=r"at must be a frame index in \[-10, 10\), got 10"):
        pause(demo, at=10, length=1)
    with pytest.raises(ValueError, match="length must be an int >= 0, got -1"):
        pause(demo, at=1, length=-1)
    with pytest.raises(TypeError, match="demo must be a TensorDict"):
        misalign({"state": torch.zeros(3, 1)})
    with pytest.raises(KeyError, match="demo is missing the keys"):
        misalign(demo.exclude("success"))
