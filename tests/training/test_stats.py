"""Statistics: IQM, stratified-bootstrap intervals, performance profiles, plots."""

from __future__ import annotations

import numpy as np
import pytest
from scipy import stats as sps

from orca_torch.training.stats import (
    Interval,
    aggregate_intervals,
    check_scores,
    default_taus,
    improvement_table,
    interval_table,
    iqm,
    performance_profile,
    plot_interval_estimates,
    plot_performance_profile,
    probability_of_improvement,
    stratified_bootstrap,
    task_intervals,
)


def _old_iqm(values):
    """The convention of training/evaluate.py's iqm: x[floor(n/4) : ceil(3n/4)]."""
    x = np.sort(np.asarray(values, dtype=np.float64))
    n = len(x)
    return float(x[int(np.floor(0.25 * n)) : int(np.ceil(0.75 * n))].mean())


def test_iqm_by_hand():
    assert iqm([0, 1, 2, 3, 100, -50, 4, 5]) == pytest.approx(2.5)  # keeps 1, 2, 3, 4
    assert iqm([3.0]) == 3.0
    assert iqm([1.0, 2.0, 9.0]) == pytest.approx(4.0)  # n < 4: nothing cut
    assert iqm([1, 2, 3, 4, 5]) == pytest.approx(3.0)  # cuts 1 each end: mean(2, 3, 4)
    assert iqm([1, 2, 3, 4, 5, 6, 7, 8, 9, 10]) == pytest.approx(5.5)  # cuts 2: mean(3..8)
    np.testing.assert_allclose(iqm(np.array([[1, 2, 3, 4], [0, 0, 10, 10]]), axis=1), [2.5, 5])
    with pytest.raises(ValueError, match="empty"):
        iqm([])


@pytest.mark.parametrize("n", range(1, 13))
def test_iqm_keeps_the_same_values_as_the_old_convention(n):
    x = np.random.default_rng(n).normal(size=n) ** 3  # skewed, so the cut matters
    assert iqm(x) == pytest.approx(_old_iqm(x), abs=1e-12)


def test_check_scores_messages():
    with pytest.raises(TypeError, match="must be a mapping method"):
        check_scores([[0.1, 0.2]])
    with pytest.raises(TypeError, match="need task names"):
        check_scores({"m": np.zeros((2, 3))})
    with pytest.raises(ValueError, match="scores is empty"):
        check_scores({})
    with pytest.raises(ValueError, match=r"scores\['m'\] has no task"):
        check_scores({"m": {}})
    with pytest.raises(ValueError, match=r"scores\['m'\]\['t'\] is empty"):
        check_scores({"m": {"t": []}})
    with pytest.raises(ValueError, match=r"1 non-finite value\(s\) \(first at run 1: nan\)"):
        check_scores({"m": {"t": [0.1, float("nan")]}})
    with pytest.raises(ValueError, match=r"1-D sequence .* got shape \(2, 2\)"):
        check_scores({"m": {"t": [[0.1, 0.2], [0.3, 0.4]]}})
    with pytest.raises(ValueError, match=r"'b' lacks \['y'\] and has \['z'\] that 'a' lacks"):
        check_scores({"a": {"x": [1.0], "y": [1.0]}, "b": {"x": [1.0], "z": [2.0]}})
    out = check_scores({"a": {"x": [1, 2], "y": [3]}, "b": {"y": [1.0], "x": [0.0, 1, 2]}})
    assert list(out["b"]) == ["x", "y"]  # the first method's task order, ragged seeds kept
    assert out["b"]["x"].dtype == np.float64 and out["b"]["x"].shape == (3,)


def test_stratification_never_mixes_tasks():
    # task a is all 0, task b all 1: a resample within tasks always holds four 0s and four
    # 1s, so every statistic is fixed; resampling the pooled runs would not be
    scores = {"m": {"a": [0.0] * 4, "b": [1.0] * 4}}
    agg = aggregate_intervals(scores, metrics=["iqm", "mean", "median"], n_resamples=2000)
    for metric in ("iqm", "mean", "median"):
        assert agg["m"][metric] == Interval(0.5, 0.5, 0.5), metric
    pooled = stratified_bootstrap([np.r_[np.zeros(4), np.ones(4)]], lambda x: x.mean(-1))
    assert pooled[2] - pooled[1] > 0.3  # the contrast: one stratum of the same runs

    seen = []

    def record(*samples):
        seen.append([np.unique(s) for s in samples])
        return np.zeros(samples[0].shape[0])

    a, b = np.array([1.0, 2.0, 3.0]), np.array([10.0, 20.0])
    stratified_bootstrap([a, b], record, n_resamples=500)
    (point_a, point_b), (res_a, res_b) = seen
    assert set(res_a) <= set(a) and set(res_b) <= set(b)  # each stratum its own values only
    assert len(res_a) == 3 and len(res_b) == 2  # and all of them get drawn somewhere


def test_single_seed_intervals_collapse_to_the_point():
    scores = {"m": {"a": [0.3], "b": [0.7]}}
    per_task = task_intervals(scores, n_resamples=200)
    assert per_task["m"]["a"]["mean"] == Interval(0.3, 0.3, 0.3)
    assert per_task["m"]["b"]["iqm"] == Interval(0.7, 0.7, 0.7)
    agg = aggregate_intervals(scores, n_resamples=200)
    assert agg["m"]["mean"] == Interval(0.5, 0.5, 0.5)
    # a one-seed task is a constant inside an aggregate whose other tasks vary
    mixed = aggregate_intervals({"m": {"a": [0.3], "b": [0.0, 1.0, 0.5]}}, metrics=["mean"])
    iv = mixed["m"]["mean"]
    assert iv.low >= (0.3 + 0.0) / 2 - 1e-12 and iv.high <= (0.3 + 1.0) / 2 + 1e-12


def test_intervals_cover_the_true_value():
    # 3 tasks x 8 seeds of noisy scores around known task means
    mu = {"a": 0.2, "b": 0.5, "c": 0.9}
    true_mean = np.mean(list(mu.values()))
    rng = np.random.default_rng(0)
    scores = {"m": {t: m + 0.1 * rng.normal(size=8) for t, m in mu.items()}}
    agg = aggregate_intervals(scores, n_resamples=4000)["m"]
    assert agg["mean"].low < true_mean < agg["mean"].high
    assert agg["mean"].high - agg["mean"].low < 0.1  # and informative


def test_interval_coverage_over_many_data_sets():
    # the 95% percentile intervals cover the truth in most synthetic data sets (a bit less
    # than 95% with 8 seeds, as percentile bootstraps do with few samples)
    mu = {"a": 0.2, "b": 0.5, "c": 0.9}
    true_mean = np.mean(list(mu.values()))
    big = np.concatenate([m + 0.1 * np.random.default_rng(9).normal(size=200_000)
                          for m in mu.values()])
    true_iqm = sps.trim_mean(big, 0.25)  # of the pooled mixture, by Monte Carlo
    hits = {"mean": 0, "iqm": 0, "task_iqm": 0}
    for k in range(200):
        r = np.random.default_rng(100 + k)
        data = {"m": {t: m + 0.1 * r.normal(size=8) for t, m in mu.items()}}
        agg = aggregate_intervals(data, n_resamples=500, seed=k)["m"]
        hits["mean"] += agg["mean"].low <= true_mean <= agg["mean"].high
        hits["iqm"] += agg["iqm"].low <= true_iqm <= agg["iqm"].high
        task = task_intervals(data, metrics=["iqm"], n_resamples=500, seed=k)["m"]["b"]["iqm"]
        hits["task_iqm"] += task.low <= mu["b"] <= task.high  # symmetric noise: IQM = mean
    for name, h in hits.items():
        assert 0.85 <= h / 200 <= 0.99, (name, h)


def test_single_task_interval_matches_scipy_percentile_bootstrap():
    x = np.random.default_rng(1).normal(0.5, 0.2, size=12)
    ours = task_intervals({"m": {"t": x}}, metrics=["mean"], n_resamples=20000)["m"]["t"]["mean"]
    ref = sps.bootstrap((x,), np.mean, n_resamples=20000, method="percentile",
                        rng=np.random.default_rng(2)).confidence_interval
    assert ours.value == pytest.approx(x.mean())
    assert ours.low == pytest.approx(ref.low, abs=0.01)
    assert ours.high == pytest.approx(ref.high, abs=0.01)


def test_performance_profile_values_and_band():
    scores = {"good": {"a": [0.8, 0.9, 1.0], "b": [0.6, 0.7, 0.9]},
              "bad": {"a": [0.1, 0.2, 0.0], "b": [0.3, 0.1, 0.2]}}
    taus = np.array([-0.1, 0.15, 0.5, 0.85, 2.0])
    prof = performance_profile(scores, taus, n_resamples=1000)
    np.testing.assert_allclose(prof["good"].fraction, [1, 1, 1, (2 / 3 + 1 / 3) / 2, 0])
    np.testing.assert_allclose(prof["bad"].fraction, [1, (1 / 3 + 2 / 3) / 2, 0, 0, 0])
    for p in prof.values():
        assert np.all(np.diff(p.fraction) <= 0)
        assert np.all(p.low <= p.fraction + 1e-12) and np.all(p.fraction <= p.high + 1e-12)
    assert prof["good"].high[3] > prof["good"].low[3]  # a real band where runs straddle tau
    taus = default_taus(scores, num=11)
    assert taus[0] == 0.0 and taus[-1] == 1.0 and len(taus) == 11
    with pytest.raises(ValueError, match="taus must be"):
        performance_profile(scores, [])


def test_table_and_plots_are_written(tmp_path):
    pytest.importorskip("matplotlib")
    scores = {"orca": {"a": [0.9, 0.8, 1.0], "b": [0.5, 0.6, 0.7]},
              "gaifo": {"a": [0.2, 0.3, 0.1], "b": [0.1, 0.2]}}
    per_task = task_intervals(scores, n_resamples=300)
    agg = aggregate_intervals(scores, n_resamples=300)
    table = interval_table(per_task, agg, metric="iqm")
    assert table.splitlines()[0] == "| task | orca | gaifo |"
    assert table.splitlines()[2].startswith("| a | 0.90 [")
    assert "**all tasks (iqm)**" in table.splitlines()[-1]
    png = b"\x89PNG\r\n\x1a\n"
    out = plot_performance_profile(performance_profile(scores, n_resamples=300),
                                   tmp_path / "plots" / "profile.png", title="test")
    assert out.read_bytes()[:8] == png and out.stat().st_size > 5000
    out = plot_interval_estimates(agg, tmp_path / "intervals.png")
    assert out.read_bytes()[:8] == png and out.stat().st_size > 5000


def test_bad_arguments():
    scores = {"m": {"a": [0.1, 0.2]}}
    with pytest.raises(ValueError, match="unknown metrics"):
        aggregate_intervals(scores, metrics=["optimality_gap"])
    with pytest.raises(ValueError, match="confidence must be"):
        aggregate_intervals(scores, confidence=95)
    with pytest.raises(ValueError, match="n_resamples must be"):
        task_intervals(scores, n_resamples=0)


def test_intervals_do_not_depend_on_the_order_tasks_are_listed_in():
    # the protocol's report lists tasks as found on disk, benchmarks/rebuttal_table.py in
    # the rebuttal's order: the same runs must give the same CI in both tables
    rng = np.random.default_rng(3)
    tasks = {t: rng.random(n) for t, n in zip("cab", (3, 4, 5), strict=True)}
    reordered = {t: tasks[t] for t in reversed(list(tasks))}
    assert list(reordered) != list(tasks)
    assert aggregate_intervals({"m": tasks}) == aggregate_intervals({"m": reordered})
    p, q = performance_profile({"m": tasks})["m"], performance_profile({"m": reordered})["m"]
    np.testing.assert_array_equal(p.low, q.low)
    np.testing.assert_array_equal(p.high, q.high)


@pytest.mark.parametrize("shape,axis", [((1,), None), ((7,), None), ((3, 9), 1), ((4, 5, 6), 0),
                                        ((200, 13), -1), ((8,), 0)])
def test_trim_mean_is_scipys_bit_for_bit(shape, axis):
    """The numpy trimmed mean behind iqm equals scipy.stats.trim_mean exactly."""
    from orca_torch.training.stats import trim_mean

    x = np.random.default_rng(sum(shape)).standard_normal(shape)
    assert np.array_equal(trim_mean(x, 0.25, axis), sps.trim_mean(x, 0.25, axis=axis))
    with pytest.raises(ValueError, match="cuts all 4 values"):
        trim_mean(np.arange(4.0), 0.5)


def _slow_improvement(scores, x, y):
    per_task = []
    for task in scores[x]:
        wins = [1.0 if a > b else 0.5 if a == b else 0.0
                for a in scores[x][task] for b in scores[y][task]]
        per_task.append(sum(wins) / len(wins))
    return sum(per_task) / len(per_task)


def test_probability_of_improvement_is_the_mean_over_tasks_of_pairwise_wins():
    rng = np.random.default_rng(3)
    for _ in range(20):
        tasks = [f"t{i}" for i in range(rng.integers(1, 4))]
        # ragged seeds, rounded so that ties happen
        scores = {m: {t: list(np.round(rng.random(rng.integers(1, 6)), 1)) for t in tasks}
                  for m in ("a", "b")}
        ab = probability_of_improvement(scores, "a", "b", n_resamples=200)
        ba = probability_of_improvement(scores, "b", "a", n_resamples=200)
        assert ab.value == pytest.approx(_slow_improvement(scores, "a", "b"), abs=1e-12)
        assert ab.value + ba.value == pytest.approx(1.0, abs=1e-12)
        assert ab.low <= ab.value <= ab.high


def test_probability_of_improvement_is_mann_whitney_on_one_task_and_its_ci_decides():
    rng = np.random.default_rng(0)
    a, b = rng.normal(1.0, 0.3, 7), rng.normal(0.0, 0.3, 5)
    iv = probability_of_improvement({"a": {"t": a}, "b": {"t": b}}, "a", "b")
    assert iv.value == pytest.approx(sps.mannwhitneyu(a, b).statistic / (7 * 5))
    assert iv.low > 0.5  # clearly better: the CI excludes 0.5
    same = {"a": {"t": a, "u": b}, "b": {"t": a, "u": b}}
    tie = probability_of_improvement(same, "a", "b")
    assert tie.value == 0.5 and tie.low < 0.5 < tie.high
    with pytest.raises(ValueError, match="no method 'c'"):
        probability_of_improvement(same, "a", "c")
    table = improvement_table({"a": {"t": a}, "b": {"t": b}})
    assert table.splitlines()[2].startswith(f"| a | - | {iv.value:.2f} [{iv.low:.2f}, ")


def test_performance_profile_is_strictly_above_at_thresholds_equal_to_scores():
    # the docstring: fraction(tau) = mean over tasks of the fraction of runs with score > tau
    scores = {"m": {"a": [0.2, 0.6], "b": [0.5, 0.9, 0.9]}}
    taus = [0.2, 0.5, 0.6, 0.9]
    p = performance_profile(scores, taus, n_resamples=50)["m"]
    # a: 0.6 > 0.2 (not 0.2 itself); b: all three > 0.2 ... at 0.9 nothing is above
    expected = [(1 / 2 + 3 / 3) / 2, (1 / 2 + 2 / 3) / 2, (0 / 2 + 2 / 3) / 2, 0.0]
    np.testing.assert_allclose(p.fraction, expected, rtol=0, atol=1e-15)
    np.testing.assert_array_equal(p.taus, taus)
    below = performance_profile(scores, [0.2 - 1e-12], n_resamples=50)["m"]
    assert float(below.fraction[0]) == 1.0


def test_default_taus_on_all_positive_scores_start_at_zero():
    scores = {"m": {"a": [2.0, 3.0], "b": [5.0]}, "n": {"a": [4.0], "b": [2.5, 3.5]}}
    taus = default_taus(scores)
    # from min(0, lowest score) = 0 (not the lowest score, 2) to the highest score, 5
    np.testing.assert_array_equal(taus, np.linspace(0.0, 5.0, 101))
    assert taus[0] == 0.0 and taus[-1] == 5.0 and len(taus) == 101
    np.testing.assert_array_equal(default_taus(scores, num=11), np.linspace(0.0, 5.0, 11))
    profiles = performance_profile(scores, n_resamples=50)
    for p in profiles.values():
        np.testing.assert_array_equal(p.taus, taus)
        assert p.fraction[0] == 1.0 and p.fraction[-1] == 0.0  # all > 0, none > the max
    # at tau = 2.0 (taus[40]) the profile of "m" counts a's 3.0 and b's 5.0: (1/2 + 1) / 2
    assert taus[40] == 2.0 and profiles["m"].fraction[40] == 0.75
    # all scores 0: the range cannot be empty, it is [0, 1]
    np.testing.assert_array_equal(default_taus({"m": {"a": [0.0, 0.0]}}), np.linspace(0, 1, 101))
