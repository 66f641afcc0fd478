"""The benchmark suite's helpers on tiny inputs: quality metrics, tables, plots, slopes."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from benchmarks import plots, quality, scaling
from benchmarks import test_memory as memory


# ---------------------------------------------------------------------------- quality
def test_segment_bounds_and_hold():
    assert quality.segment_bounds(10, 5).tolist() == [0, 2, 4, 6, 8, 10]
    assert quality.segment_bounds(7, 3).tolist() == [0, 2, 5, 7]
    with pytest.raises(ValueError):
        quality.segment_bounds(3, 5)
    assert quality.hold_to(np.array([0, 1, 2]), 5).tolist() == [0, 1, 2, 2, 2]
    assert quality.hold_to(np.arange(6), 4).tolist() == [0, 1, 2, 3]


def test_progress_counts_segments_completed_in_order():
    bounds = quality.segment_bounds(20, 5)  # segments of 4 frames; second half: 2 frames
    assert quality.progress(np.arange(20), bounds) == 1.0
    assert quality.progress(quality.hold_to(np.arange(12), 30), bounds) == 0.6
    assert quality.progress(np.zeros(30, dtype=int), bounds) == 0.0
    # segment 1 played first, then 0, 2, 3, 4: only segment 0 counts before the order breaks
    # (segment 0 completes at step 7, after segment 1 was shown: 1 cannot complete any more)
    idx = quality.permuted_index(bounds, [1, 0, 2, 3, 4])
    assert quality.progress(idx, bounds) == 0.2
    # 3 is shown before 2: 0, 1, 2 complete in order, 3 only came too early
    assert quality.progress(quality.permuted_index(bounds, [0, 1, 3, 2, 4]), bounds) == 0.6
    assert quality.progress(quality.permuted_index(bounds, [4, 3, 2, 1, 0]), bounds) == 0.2
    # a sped-up copy skipping frames still completes every segment
    # (segments of 8: a 3x copy shows one of the last 4 frames of each)
    assert quality.progress(quality.speed_index(40, 3), quality.segment_bounds(40, 5)) == 1.0
    # slowed down 3x and cut at 30 steps: frames 0..9 shown, 2 segments done
    assert quality.progress(quality.hold_to(quality.speed_index(20, 1 / 3), 30), bounds) == 0.4


def test_index_builders():
    assert quality.speed_index(7, 2).tolist() == [0, 2, 4, 6]
    assert quality.speed_index(6, 4).tolist() == [0, 4, 5]
    assert quality.speed_index(3, 0.5).tolist() == [0, 0, 1, 1, 2, 2]
    assert quality.pause_index(4, 1, 2).tolist() == [0, 1, 1, 1, 2, 3]
    b = np.array([0, 2, 5])
    assert quality.permuted_index(b, [1, 0]).tolist() == [2, 3, 4, 0, 1]


def test_rankdata_and_spearman():
    assert quality.rankdata([10, 20, 20, 5]).tolist() == [2.0, 3.5, 3.5, 1.0]
    assert quality.spearman([1, 2, 3, 4], [10, 20, 30, 40]) == pytest.approx(1.0)
    assert quality.spearman([1, 2, 3, 4], [4, 3, 2, 1]) == pytest.approx(-1.0)
    assert math.isnan(quality.spearman([1, 1, 1], [1, 2, 3]))
    rng = np.random.default_rng(0)
    x, y = rng.integers(0, 5, 30), rng.normal(size=30)
    stats = pytest.importorskip("scipy.stats")
    assert quality.spearman(x, y) == pytest.approx(stats.spearmanr(x, y).statistic)


def _row(scores, kinds, progress, demo="aligned"):
    return {"task": "t", "demo": demo, "seed": 1, "tau": 1.0, "N": 3, "kinds": kinds,
            "labels": kinds, "progress": progress, "scores": scores}


def test_summarize_and_markdown():
    kinds = ["full", "order", "coverage", "speed", "random"]
    prog = [1.0, 0.2, 0.4, 1.0, 0.0]
    rows = [
        # good: full on top, then the speed copy, then by progress
        _row({"m": [5.0, 1.0, 2.0, 4.0, 0.0]}, kinds, prog),
        # misaligned demo: the order replay ties the full trajectory (a failure)
        _row({"m": [5.0, 5.0, 2.0, 4.0, 0.0]}, kinds, prog, demo="fast"),
    ]
    s = quality.summarize(rows)["m"]
    assert s["top1_order"] == 0.5 and s["top1_coverage"] == 1.0 and s["top1_random"] == 1.0
    assert s["top1_demo"] == 0.0  # only the misaligned-demo trial counts, and it tied
    assert s["top1_learner"] == 1.0  # the speed copy (4) beats every negative (max 2)
    assert s["spearman_aligned"] == pytest.approx(quality.spearman([5, 1, 2, 4, 0], prog))
    table = quality.markdown({"m": s})
    assert "| m | 50% | 100% | 0% | 100% | 100% |" in table


def test_quality_suite_measures_growth_and_spread():
    kinds = ["full", "order", "random", "random"]
    prog = [1.0, 0.2, 0.0, 0.0]
    row = {"task": "t", "demo": "aligned", "seed": 1, "tau": 1.0, "N": 3, "kinds": kinds,
           "labels": kinds, "progress": prog,
           "scores": {"m": [100.0, 1.0, 2.0, 0.5], "neg": [-1.0, -3.0, -4.0, -2.0],
                      "zero": [1.0, 0.5, 0.0, 0.0]}}
    s = quality.summarize([row, row])
    # growth: median over random rollouts of |full| / |random|: 50 and 200 -> sqrt in log
    assert s["m"]["log10_growth"] == pytest.approx(math.log10(100.0), rel=1e-12)
    assert s["m"]["log10_spread"] == pytest.approx(math.log10(4.0))
    assert s["neg"]["log10_growth"] == pytest.approx(math.log10(1 / math.sqrt(8)))
    assert math.isinf(s["zero"]["log10_growth"]) and s["zero"]["log10_spread"] == 0.0
    assert quality._ratio_text(math.log10(42.0)) == "42x"
    assert quality._ratio_text(math.log10(0.086)) == "0.086x"
    assert quality._ratio_text(28.76) == "5.8e28x"
    assert quality._ratio_text(math.inf) == "inf"
    lines = quality.markdown(s).splitlines()
    assert lines[0].endswith("| growth: in order / random | spread: random / random |")
    assert lines[2] == "| m | 100% | 100% | - | - | 100% | +0.63 | - | 100x | 4x |"
    assert lines[3].endswith("| 0.35x | 2x |") and lines[4].endswith("| inf | 1x |")


# ---------------------------------------------------------------------------- plots
def _bench(name, median, **info):
    return {"name": name, "group": None, "stats": {"median": median}, "extra_info": info}


def _speed_json(tmp_path):
    common = dict(dtype="float32", device="cpu", mode="eager")
    benches = [
        _bench("a", 2e-3, kind="reward", method="orca", impl="native", B=16, T=100, N=100,
               rollouts=16, **common),
        _bench("b", 8e-3, kind="reward", method="orca", impl="native", B=16, T=400, N=100,
               rollouts=16, **common),
        _bench("c", 16e-3, kind="reward", method="orca", impl="native", B=256, T=100, N=100,
               rollouts=256, **common),
        _bench("d", 1.6e-4, kind="floor", method="floor", impl="floor", B=16, T=100, N=100,
               rollouts=16, **common),
        _bench("e", 0.02, kind="reference", method="orca", impl="reference", B=2, T=100,
               N=100, rollouts=2, dtype="float64", device="cpu", mode="loop"),
        _bench("f", 1e-3, kind="cost", method="cost_matrix-cosine", impl="batched", B=16,
               T=100, N=100, F=64, rollouts=16, **common),
        _bench("g", 1e-4, kind="stream", method="orca_stream_step", impl="batched", B=16,
               T=1, N=100, rollouts=16, **common),
        {"name": "other", "stats": {"median": 1.0}, "extra_info": {"impl": "x"}},  # ignored
    ]
    path = tmp_path / "speed.json"
    path.write_text(json.dumps({"benchmarks": benches}))
    return path


def test_load_records_and_tables(tmp_path):
    recs = plots.load_records([_speed_json(tmp_path)])
    assert len(recs) == 7
    series = plots.reward_series(recs, "B", "float32", "cpu")
    assert series["orca (native)"] == {16: 2e-3 / 16, 256: 16e-3 / 256}
    assert series["orca (loop reference)"] == {16: 0.01, 256: 0.01}
    assert series["floor"] == {16: 1e-5}
    table = plots.series_table(series, "B", "t")
    # at the largest B: 0.01 / 62.5e-6 = 160x; floor only at B=16: 125e-6 / 1e-5 = 12.5
    assert "| orca (native) | 125 us | 62.5 us | 160x | 12 |" in table
    t_series = plots.reward_series(recs, "T", "float32", "cpu")
    assert t_series["orca (native)"] == {100: 2e-3 / 16, 400: 8e-3 / 16}
    text = plots.all_tables(recs)
    assert "cost_matrix" in text and "orca_stream_step" in text
    assert plots.fmt_time(1.5e-6) == "1.5 us" and plots.fmt_time(0.25) == "250 ms"
    assert plots.fmt_time(None) == "-" and plots.fmt_time(2.5e-9) == "2.5 ns"


def test_plot_writes_png(tmp_path):
    pytest.importorskip("matplotlib")
    recs = plots.load_records([_speed_json(tmp_path)])
    out = plots.plot(recs, tmp_path / "p.png")
    assert out is not None and out.stat().st_size > 1000
    assert plots.plot(recs, tmp_path / "q.png", dtype="float64") is None


# ---------------------------------------------------------------------------- scaling
def test_slopes():
    xs = [1, 2, 4, 8, 16]
    assert scaling.fit_slope(xs, [3 * x for x in xs]) == pytest.approx(1.0)
    assert scaling.fit_slope(xs, [x**2 for x in xs]) == pytest.approx(2.0)
    # overhead-dominated first (flat), then linear, then a cache cliff at 16
    ys = [1.0, 1.0, 2.0, 4.0, 16.0]
    assert scaling.local_slopes(xs, ys) == pytest.approx([0.0, 1.0, 1.0, 2.0])
    assert scaling.superlinear_at(xs, ys) == 16
    assert scaling.linear_from(xs, ys) is None  # the last step is not linear
    assert scaling.linear_from(xs[:4], ys[:4]) == 2
    assert math.isnan(scaling.fit_slope([4], [1.0]))


def test_scaling_markdown():
    s = scaling.summarize([1, 2, 4], [1.0, 2.0, 4.0])
    row = {"method": "m", "dim": "T", "x": [1, 2, 4], "seconds": [1, 2, 4], **s}
    assert "| m | T | 1..4 | 1.00 | 1.00 | 1 | - | 1.00 1.00 |" in scaling.markdown([row])


# ---------------------------------------------------------------------------- memory
def test_memory_cases_and_table():
    cs = memory.cases()
    assert {c["sweep"] for c in cs} == {"B", "T", "N", "F", "chunk_frames", "rollout_chunk"}
    c = {**memory.DEFAULTS, "B": 1024, "rollout_chunk": 64}
    assert memory.model_bytes(c) == 64 * 100 * 100 * 4
    row = {**c, "sweep": "rollout_chunk", "extra_bytes": 2 * 2**20,
           "model_bytes": memory.model_bytes(c)}
    table = memory.markdown([row])
    expected = ("| rollout_chunk | 1024x100x100x64 | cosine | auto | default | 64 | 25.0 | 2.0 "
                "| 2.4 | 0.82 |")
    assert expected in table


def test_memory_case_script_runs_in_process():
    """The per-case script (run in a subprocess on CPU, in-process on CUDA) runs and reports."""
    case = {**memory.DEFAULTS, "B": 2, "T": 5, "N": 4, "F": 3, "rollout_chunk": 1}
    assert memory.measure(case, "cpu", threads=1, in_process=True) >= 0


def test_rebuttal_table_columns_and_aggregate(tmp_path):
    from benchmarks import rebuttal_table

    def write(task, label, seed, x):
        d = tmp_path / task / label / f"seed{seed}"
        d.mkdir(parents=True)
        (d / "result.json").write_text(json.dumps(  # the fields every result.json has
            {"norm_return": x, "config": {}, "step": 50_000, "success_rate": 1.0}))
        (d / "config.json").write_text("{}")

    for s, x in enumerate((0.2, 0.4, 0.6)):
        for label, shift in (("gaifo", 0.0), ("temporal_ot", 0.1), ("orca", 0.3)):
            write("door-close-v3", label, s, x + shift)
    text = rebuttal_table.table(str(tmp_path))
    rows = text.splitlines()
    assert rows[0].count("(ours)") == 3  # no schedule column without its runs
    door = next(r for r in rows if r.startswith("| door-close-v3"))
    assert "0.70 (0.12); IQM 0.70" in door and "0.40 (0.12); IQM 0.40" in door
    assert "0.34 (0.04) / 0.19 (0.01) / 0.88 (0.01)" in door  # the rebuttal's numbers
    assert "| window-open-v3 | not run yet |" in text
    assert "aggregate over door-close-v3**" in text
    agg = next(r for r in rows if "aggregate" in r)
    for s, x in enumerate((0.2, 0.4, 0.6)):  # three rewards on a second task
        for label, shift in (("gaifo", 0.0), ("temporal_ot", 0.1), ("orca", 0.3)):
            write("button-press-v3", label, s, x + shift)
    for s, x in enumerate((1.0, 1.1, 1.2)):  # the schedule on the first task only
        write("door-close-v3", rebuttal_table.SCHEDULE, s, x)
    rows = rebuttal_table.table(str(tmp_path)).splitlines()
    assert rows[0].count("(ours)") == 4 and "TemporalOT 25k, then ORCA" in rows[0]
    assert all(r.count("|") == rows[0].count("|") for r in rows)  # every row has every column
    door = next(r for r in rows if r.startswith("| door-close-v3"))
    assert "1.10 (0.06); IQM 1.10" in door
    # the others' aggregate still spans both tasks; the schedule is not in it yet
    agg2 = next(r for r in rows if "aggregate" in r)
    assert "door-close-v3, button-press-v3" in agg2 and agg2 != agg
    assert "not 3 seeds on each of these tasks yet" in agg2
    for s, x in enumerate((1.0, 1.1, 1.2)):
        write("button-press-v3", rebuttal_table.SCHEDULE, s, x)
    agg3 = next(r for r in rebuttal_table.table(str(tmp_path)).splitlines() if "aggregate" in r)
    assert "not 3 seeds" not in agg3 and "mean 1.10" in agg3
