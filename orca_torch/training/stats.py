"""Aggregate statistics of RL runs with stratified-bootstrap confidence intervals.

The reporting of Agarwal et al. 2021 ("Deep RL at the edge of the statistical precipice"):
interquartile means (IQM), per-task and aggregate point estimates with 95% stratified
bootstrap confidence intervals, and performance profiles with CI bands. ``rliable``, the
authors' library, does not import in this environment (its ``arch`` dependency breaks with
current numpy/pandas), so this module implements the method on numpy alone (its trimmed
mean computes what ``scipy.stats.trim_mean`` does, in the same operations).

**Input.** One layout everywhere: ``scores[method][task]`` is a 1-D sequence of scores, one
per run (seed), e.g. final normalised returns. Tasks may have different numbers of seeds
(ragged), even between methods, but every method must cover the same tasks.
:func:`check_scores` validates it (non-empty, finite, 1-D, same tasks) and says what is
wrong.

**Bootstrap.** Stratified by task: each resample draws, *within every task*, as many runs
as that task has, with replacement, so a resample never moves a run to another task or
changes how many runs a task has. Intervals are percentile intervals of the resampled
statistic (rliable's default). The resampling is our own vectorised numpy
(:func:`stratified_bootstrap`) rather than ``scipy.stats.bootstrap``: scipy does resample
several samples independently (which is stratification), but it refuses samples with
fewer than two observations, and a task run with one seed is common here; and a
performance profile needs one statistic per threshold computed on the *same* resamples.
A task with one seed contributes a constant to every resample: its own intervals collapse
to the point, and an aggregate over tasks that all have one seed does too.

**Statistics.** ``iqm``: the mean of the middle 50% of the values, ``trim_mean(x, 0.25)``
(``floor(n / 4)`` values cut from each end; the same values as the older
``orca_torch.training.evaluate.iqm``, which kept ``x[floor(n/4) : ceil(3n/4)]``, but this
one raises on empty input instead of returning NaN). Aggregates over tasks x seeds:
``"iqm"`` and ``"median"`` pool all runs of all tasks; ``"mean"`` and the performance
profile average the per-task values, so every task weighs the same; with the same number
of seeds per task the two agree and both match rliable's definitions.

Example:
    >>> scores = {"orca": {"door-close": [0.9, 0.8, 1.0], "button-press": [0.6, 0.7, 0.5]},
    ...           "temporal_ot": {"door-close": [0.2, 0.3, 0.1], "button-press": [0.1, 0.2, 0.1]}}
    >>> agg = aggregate_intervals(scores, n_resamples=500)
    >>> print(agg["orca"]["iqm"])
    0.75 [0.68, 0.82]
    >>> task_intervals(scores, n_resamples=500)["orca"]["door-close"]["mean"].value
    0.9
"""

from __future__ import annotations

import os
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

__all__ = [
    "Interval",
    "Profile",
    "iqm",
    "check_scores",
    "stratified_bootstrap",
    "task_intervals",
    "aggregate_intervals",
    "performance_profile",
    "probability_of_improvement",
    "improvement_table",
    "default_taus",
    "interval_table",
    "plot_performance_profile",
    "plot_interval_estimates",
]

Scores = Mapping[str, Mapping[str, Sequence[float]]]
SeedLike = int | np.random.Generator | None


@dataclass(frozen=True)
class Interval:
    """A point estimate with its confidence interval ``[low, high]``."""

    value: float
    low: float
    high: float

    def __str__(self) -> str:
        return f"{self.value:.2f} [{self.low:.2f}, {self.high:.2f}]"


@dataclass(frozen=True)
class Profile:
    """A performance profile: ``fraction[i]`` of runs score above ``taus[i]``, CI band."""

    taus: np.ndarray  # (K,)
    fraction: np.ndarray  # (K,)
    low: np.ndarray  # (K,)
    high: np.ndarray  # (K,)


def trim_mean(x: np.ndarray, proportion: float, axis: int | None = None) -> np.ndarray:
    """The mean after cutting ``floor(proportion * n)`` values from each end along ``axis``.

    The operations of ``scipy.stats.trim_mean`` (a partition, then the mean of the middle
    slice), so the results agree bit for bit; numpy only, so the statistics need no scipy.
    """
    x = np.asarray(x)
    if axis is None:
        x, axis = x.ravel(), 0
    n = x.shape[axis]
    cut = int(proportion * n)
    if cut >= n - cut:
        raise ValueError(f"proportion {proportion} cuts all {n} values; use one below 0.5")
    part = np.partition(x, (cut, n - cut - 1), axis=axis)
    keep = [slice(None)] * x.ndim
    keep[axis] = slice(cut, n - cut)
    return np.mean(part[tuple(keep)], axis=axis)


def iqm(values: Sequence[float] | np.ndarray, axis: int | None = None) -> float | np.ndarray:
    """Interquartile mean: the mean of the middle 50%, ``scipy.stats.trim_mean(x, 0.25)``.

    ``floor(0.25 n)`` values are cut from each end (none for ``n < 4``, so IQM is the mean
    of 1-3 values).

    Args:
        values: the values (any shape).
        axis: the axis to reduce; None (default) pools all values.

    Returns:
        A float (``axis=None``) or the array of IQMs along ``axis``.

    Example:
        >>> iqm([0, 1, 2, 3, 100, -50, 4, 5])  # keeps 1, 2, 3, 4
        2.5
    """
    x = np.asarray(values, dtype=np.float64)
    if x.size == 0:
        raise ValueError("iqm of an empty set of values is undefined; pass at least one value.")
    out = trim_mean(x, 0.25, axis=axis)
    return float(out) if axis is None else out


def check_scores(scores: Scores) -> dict[str, dict[str, np.ndarray]]:
    """Validates ``scores[method][task] = [score per run]`` and returns float64 arrays.

    Args:
        scores: a mapping method -> mapping task -> 1-D sequence of run scores.

    Returns:
        ``{method: {task: (n_runs,) float64 array}}``, methods in the given order and tasks
        in the first method's order.

    Raises:
        TypeError: ``scores`` or an entry is not a mapping.
        ValueError: no method, a method with no task, a task with no score, scores that are
            not 1-D or not finite, or methods that cover different tasks.
    """
    if not isinstance(scores, Mapping):
        raise TypeError(
            f"scores must be a mapping method -> {{task: [score per seed]}}, got "
            f"{type(scores).__name__}."
        )
    if len(scores) == 0:
        raise ValueError("scores is empty: give at least one method.")
    out: dict[str, dict[str, np.ndarray]] = {}
    for method, tasks in scores.items():
        if not isinstance(tasks, Mapping):
            raise TypeError(
                f"scores[{method!r}] must be a mapping task -> [score per seed], got "
                f"{type(tasks).__name__}; arrays (tasks, seeds) need task names: "
                f"{{task: row for task, row in zip(names, array)}}."
            )
        if len(tasks) == 0:
            raise ValueError(f"scores[{method!r}] has no task.")
        out[method] = {}
        for task, vals in tasks.items():
            try:
                x = np.asarray(vals, dtype=np.float64)
            except (TypeError, ValueError) as err:
                raise ValueError(
                    f"scores[{method!r}][{task!r}] must be numbers, got {vals!r}."
                ) from err
            if x.ndim != 1:
                raise ValueError(
                    f"scores[{method!r}][{task!r}] must be a 1-D sequence (one score per "
                    f"seed), got shape {x.shape}."
                )
            if x.size == 0:
                raise ValueError(f"scores[{method!r}][{task!r}] is empty: it needs a run.")
            bad = np.flatnonzero(~np.isfinite(x))
            if bad.size:
                raise ValueError(
                    f"scores[{method!r}][{task!r}] holds {bad.size} non-finite value(s) "
                    f"(first at run {bad[0]}: {x[bad[0]]}); drop or fix failed runs first."
                )
            out[method][task] = x
    methods = list(out)
    ref = list(out[methods[0]])
    for method in methods[1:]:
        missing = [t for t in ref if t not in out[method]]
        extra = [t for t in out[method] if t not in out[methods[0]]]
        if missing or extra:
            raise ValueError(
                f"every method must cover the same tasks: {method!r} lacks {missing} and has "
                f"{extra} that {methods[0]!r} lacks."
            )
        out[method] = {t: out[method][t] for t in ref}
    return out


def _check_common(n_resamples: int, confidence: float) -> None:
    if not isinstance(n_resamples, int) or n_resamples < 1:
        raise ValueError(f"n_resamples must be a positive int, got {n_resamples!r}.")
    if not (isinstance(confidence, float) and 0.0 < confidence < 1.0):
        raise ValueError(f"confidence must be a float in (0, 1), got {confidence!r}.")


def stratified_bootstrap(
    strata: Sequence[np.ndarray],
    statistic: Callable[..., np.ndarray],
    *,
    n_resamples: int = 5000,
    confidence: float = 0.95,
    seed: SeedLike = 0,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Percentile bootstrap interval of a statistic, resampling within each stratum.

    Each resample draws ``n_i`` values with replacement from stratum ``i`` (its own values
    only), for every stratum, all resamples at once.

    Args:
        strata: ``S`` 1-D arrays (one per task), sizes ``n_i`` may differ.
        statistic: ``statistic(*samples)`` with ``samples[i]`` of shape ``(R, n_i)`` returns
            ``(R,)`` or ``(R, K)`` values, one row per resample.
        n_resamples: ``R``. Default 5000.
        confidence: the interval's coverage. Default 0.95.
        seed: an int, a ``numpy.random.Generator``, or None. Default 0 (reproducible).

    Returns:
        ``(point, low, high)``: the statistic on the data and the
        ``(1 - confidence) / 2`` and ``(1 + confidence) / 2`` quantiles of its resampled
        values, each ``()`` or ``(K,)``.

    Example:
        >>> a, b = np.zeros(4), np.ones(4)  # every resample keeps 4 zeros and 4 ones
        >>> point, low, high = stratified_bootstrap(
        ...     [a, b], lambda x, y: np.concatenate([x, y], -1).mean(-1))
        >>> float(point), float(low), float(high)
        (0.5, 0.5, 0.5)
    """
    _check_common(n_resamples, confidence)
    strata = [np.asarray(s, dtype=np.float64) for s in strata]
    if not strata or any(s.ndim != 1 or s.size == 0 for s in strata):
        raise ValueError("strata must be a non-empty list of non-empty 1-D arrays.")
    rng = np.random.default_rng(seed)
    point = np.asarray(statistic(*(s[None] for s in strata)))[0]
    samples = [s[rng.integers(0, s.size, size=(n_resamples, s.size))] for s in strata]
    dist = np.asarray(statistic(*samples))  # (R,) or (R, K)
    alpha = (1.0 - confidence) / 2.0
    low, high = np.quantile(dist, [alpha, 1.0 - alpha], axis=0)
    return point, low, high


# statistics of S strata (R, n_i) -> (R,); tasks equally weighted where they decompose
def _pooled(*samples: np.ndarray) -> np.ndarray:
    return np.concatenate(samples, axis=-1)


def _stat_iqm(*samples: np.ndarray) -> np.ndarray:
    return trim_mean(_pooled(*samples), 0.25, axis=-1)


def _stat_median(*samples: np.ndarray) -> np.ndarray:
    return np.median(_pooled(*samples), axis=-1)


def _stat_mean(*samples: np.ndarray) -> np.ndarray:
    return np.mean([s.mean(-1) for s in samples], axis=0)


_METRICS: dict[str, Callable[..., np.ndarray]] = {
    "iqm": _stat_iqm,
    "mean": _stat_mean,
    "median": _stat_median,
}


def _metric_fns(metrics: Sequence[str]) -> dict[str, Callable[..., np.ndarray]]:
    if isinstance(metrics, str):
        metrics = (metrics,)
    unknown = [m for m in metrics if m not in _METRICS]
    if unknown or not metrics:
        raise ValueError(
            f"unknown metrics {unknown or list(metrics)}; choose from {list(_METRICS)}."
        )
    return {m: _METRICS[m] for m in metrics}


def _interval(strata, fn, n_resamples, confidence, seed) -> Interval:
    point, low, high = stratified_bootstrap(
        strata, fn, n_resamples=n_resamples, confidence=confidence, seed=seed
    )
    return Interval(float(point), float(low), float(high))


def task_intervals(
    scores: Scores,
    *,
    metrics: Sequence[str] = ("mean", "iqm"),
    n_resamples: int = 5000,
    confidence: float = 0.95,
    seed: int = 0,
) -> dict[str, dict[str, dict[str, Interval]]]:
    """Per task: point estimates over seeds with bootstrap CIs (seeds resampled).

    Args:
        scores: ``scores[method][task] = [score per seed]`` (see :func:`check_scores`).
        metrics: any of ``"mean"``, ``"iqm"``, ``"median"``. Default mean and IQM.
        n_resamples: bootstrap resamples. Default 5000.
        confidence: CI coverage. Default 0.95.
        seed: the resampling seed (the same for every cell, so results are reproducible).

    Returns:
        ``{method: {task: {metric: Interval}}}``; a task with one seed gets
        ``Interval(x, x, x)``.

    Example:
        >>> iv = task_intervals({"m": {"t": [0.1, 0.5, 0.9, 0.3]}}, metrics=["iqm"])
        >>> iv["m"]["t"]["iqm"].value  # IQM of 4 values: the middle two
        0.4
    """
    data = check_scores(scores)
    fns = _metric_fns(metrics)
    return {
        method: {
            task: {m: _interval([x], fn, n_resamples, confidence, seed) for m, fn in fns.items()}
            for task, x in tasks.items()
        }
        for method, tasks in data.items()
    }


def _strata(tasks: dict[str, np.ndarray]) -> list[np.ndarray]:
    # by task name, so a method's resamples (and its CI) do not depend on the order the
    # caller listed its tasks in: two tables of the same runs agree to the digit
    return [tasks[t] for t in sorted(tasks)]


def aggregate_intervals(
    scores: Scores,
    *,
    metrics: Sequence[str] = ("iqm", "mean"),
    n_resamples: int = 5000,
    confidence: float = 0.95,
    seed: int = 0,
) -> dict[str, dict[str, Interval]]:
    """Aggregates over tasks x seeds with stratified-bootstrap CIs (seeds resampled per task).

    ``"iqm"`` and ``"median"`` pool every run of every task; ``"mean"`` is the mean over
    tasks of each task's mean (the same as pooling when every task has as many seeds).

    Args:
        scores: ``scores[method][task] = [score per seed]`` (see :func:`check_scores`).
        metrics: any of ``"iqm"``, ``"mean"``, ``"median"``. Default IQM and mean.
        n_resamples: bootstrap resamples. Default 5000.
        confidence: CI coverage. Default 0.95.
        seed: the resampling seed.

    Returns:
        ``{method: {metric: Interval}}``.

    Example:
        >>> agg = aggregate_intervals({"m": {"a": [0.0, 0.0], "b": [1.0, 1.0]}})
        >>> agg["m"]["iqm"]  # resampling within tasks keeps two 0s and two 1s
        Interval(value=0.5, low=0.5, high=0.5)
    """
    data = check_scores(scores)
    fns = _metric_fns(metrics)
    return {
        method: {
            m: _interval(_strata(tasks), fn, n_resamples, confidence, seed)
            for m, fn in fns.items()
        }
        for method, tasks in data.items()
    }


def _pairwise_improvement(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """P(X > Y) of one task: the fraction of (run of X, run of Y) pairs that X wins, a tie
    counting a half; ``x`` ``(R, n)``, ``y`` ``(R, k)`` -> ``(R,)``."""
    a, b = x[..., :, None], y[..., None, :]
    return ((a > b).mean((-2, -1)) + 0.5 * (a == b).mean((-2, -1)))


def probability_of_improvement(
    scores: Scores,
    x: str,
    y: str,
    *,
    n_resamples: int = 5000,
    confidence: float = 0.95,
    seed: int = 0,
) -> Interval:
    """The probability that method ``x`` beats method ``y`` on a task (Agarwal et al. 2021).

    ``P(X > Y) = mean over tasks of P(X_t > Y_t)``, where ``P(X_t > Y_t)`` is the fraction of
    pairs (a run of ``x``, a run of ``y``) on task ``t`` in which ``x`` scores higher, a tie
    counting a half (the Mann-Whitney U statistic over ``n * k``). 0.5: neither is better;
    a CI that excludes 0.5 says which is. The interval is the stratified bootstrap: the runs
    of ``x`` and of ``y`` are resampled independently within each task.

    Args:
        scores: ``scores[method][task] = [score per seed]`` (see :func:`check_scores`); the
            tasks the two methods share are compared (every method covers the same tasks).
        x, y: the two methods.
        n_resamples, confidence, seed: as in :func:`aggregate_intervals`.

    Returns:
        ``Interval(P(X > Y), low, high)``.

    Example:
        >>> s = {"a": {"t": [1.0, 2.0]}, "b": {"t": [0.0, 2.0]}}
        >>> probability_of_improvement(s, "a", "b").value  # pairs: 1>0, 1<2, 2>0, 2=2
        0.625
    """
    data = check_scores(scores)
    for name in (x, y):
        if name not in data:
            raise ValueError(f"no method {name!r} in the scores; they have {list(data)}.")
    if x == y:
        raise ValueError(f"compare two different methods, got {x!r} twice.")
    tasks = sorted(data[x])
    strata = [arr for t in tasks for arr in (data[x][t], data[y][t])]

    def stat(*samples: np.ndarray) -> np.ndarray:
        return np.mean([_pairwise_improvement(samples[i], samples[i + 1])
                        for i in range(0, len(samples), 2)], axis=0)

    return _interval(strata, stat, n_resamples, confidence, seed)


def improvement_table(scores: Scores, *, digits: int = 2, **kwargs: Any) -> str:
    """A markdown table of :func:`probability_of_improvement` for every ordered pair: the
    row's method against the column's, ``P [low, high]`` (kwargs go to it)."""
    methods = list(check_scores(scores))
    lines = ["| P(row > column) | " + " | ".join(methods) + " |",
             "|---|" + "---|" * len(methods)]
    for a in methods:
        cells = []
        for b in methods:
            if a == b:
                cells.append("-")
                continue
            iv = probability_of_improvement(scores, a, b, **kwargs)
            cells.append(f"{iv.value:.{digits}f} [{iv.low:.{digits}f}, {iv.high:.{digits}f}]")
        lines.append(f"| {a} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def default_taus(scores: Scores, num: int = 101) -> np.ndarray:
    """``num`` thresholds from ``min(0, lowest score)`` to the highest score of any method."""
    data = check_scores(scores)
    allx = np.concatenate([x for tasks in data.values() for x in tasks.values()])
    lo, hi = min(0.0, float(allx.min())), float(allx.max())
    if hi <= lo:
        hi = lo + 1.0
    return np.linspace(lo, hi, num)


def performance_profile(
    scores: Scores,
    taus: Sequence[float] | np.ndarray | None = None,
    *,
    n_resamples: int = 2000,
    confidence: float = 0.95,
    seed: int = 0,
) -> dict[str, Profile]:
    """Score distributions: the fraction of runs scoring above each threshold ``tau``.

    ``fraction(tau) = mean over tasks of (fraction of that task's runs with score > tau)``
    (the fraction of all runs when every task has as many seeds), with a pointwise
    stratified-bootstrap band; all thresholds share the same resamples.

    Args:
        scores: ``scores[method][task] = [score per seed]`` (see :func:`check_scores`).
        taus: ``(K,)`` increasing thresholds; default :func:`default_taus` (101 points
            spanning every method's scores, so profiles share one axis).
        n_resamples: bootstrap resamples. Default 2000.
        confidence: band coverage. Default 0.95.
        seed: the resampling seed.

    Returns:
        ``{method: Profile(taus, fraction, low, high)}``, arrays ``(K,)``.

    Example:
        >>> p = performance_profile({"m": {"a": [0.2, 0.6], "b": [0.9, 0.9]}}, [0.5])
        >>> float(p["m"].fraction[0])  # task a: 1/2 above 0.5, task b: 2/2
        0.75
    """
    data = check_scores(scores)
    taus = default_taus(scores) if taus is None else np.asarray(taus, dtype=np.float64)
    if taus.ndim != 1 or taus.size == 0 or not np.all(np.isfinite(taus)):
        raise ValueError(f"taus must be a non-empty 1-D array of finite thresholds, got {taus}.")

    def above(*samples: np.ndarray) -> np.ndarray:  # (R, n_i) each -> (R, K)
        per_task = [(s[..., None, :] > taus[:, None]).mean(-1) for s in samples]
        return np.mean(per_task, axis=0)

    out = {}
    for method, tasks in data.items():
        point, low, high = stratified_bootstrap(
            _strata(tasks), above, n_resamples=n_resamples, confidence=confidence,
            seed=seed,
        )
        out[method] = Profile(taus.copy(), point, low, high)
    return out


def interval_table(
    per_task: Mapping[str, Mapping[str, Mapping[str, Interval]]],
    aggregate: Mapping[str, Mapping[str, Interval]] | None = None,
    *,
    metric: str = "iqm",
    digits: int = 2,
) -> str:
    """A markdown table of one metric: a row per task, a column per method, and an
    aggregate row, each cell ``value [low, high]``.

    Args:
        per_task: :func:`task_intervals`'s output.
        aggregate: :func:`aggregate_intervals`'s output, or None for no aggregate row.
        metric: which metric to show. Default ``"iqm"``.
        digits: decimals. Default 2.

    Returns:
        The table as a string.
    """
    methods = list(per_task)
    tasks = list(per_task[methods[0]])

    def cell(iv: Interval) -> str:
        return f"{iv.value:.{digits}f} [{iv.low:.{digits}f}, {iv.high:.{digits}f}]"

    lines = ["| task | " + " | ".join(methods) + " |", "|---|" + "---|" * len(methods)]
    for task in tasks:
        lines.append(
            f"| {task} | " + " | ".join(cell(per_task[m][task][metric]) for m in methods) + " |"
        )
    if aggregate is not None:
        lines.append(
            f"| **all tasks ({metric})** | "
            + " | ".join(cell(aggregate[m][metric]) for m in methods)
            + " |"
        )
    return "\n".join(lines)


# ------------------------------------------------------------------------------ plots
def _figure(figsize: tuple[float, float]):
    try:
        from matplotlib.backends.backend_agg import FigureCanvasAgg
        from matplotlib.figure import Figure
    except ImportError as err:  # pragma: no cover - matplotlib is in the plot/dev extras
        raise ImportError(
            "plots need matplotlib: pip install 'orca_torch[plot]'."
        ) from err
    fig = Figure(figsize=figsize)
    FigureCanvasAgg(fig)  # the Agg canvas, without touching pyplot's global backend
    return fig


def _save(fig: Any, path: str | os.PathLike) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.tight_layout()
    fig.savefig(path, dpi=150)
    return path


def plot_performance_profile(
    profiles: Mapping[str, Profile],
    path: str | os.PathLike,
    *,
    title: str | None = None,
    xlabel: str = r"normalised return $\tau$",
    ylabel: str = r"fraction of runs with score $> \tau$",
) -> Path:
    """Plots :func:`performance_profile`'s curves with their CI bands to a PNG.

    Args:
        profiles: ``{method: Profile}``.
        path: the image file (its folder is created).
        title: an optional title.
        xlabel: x-axis label.
        ylabel: y-axis label.

    Returns:
        ``path``.
    """
    if not profiles:
        raise ValueError("profiles is empty: nothing to plot.")
    fig = _figure((5.0, 3.6))
    ax = fig.add_subplot()
    for method, p in profiles.items():
        (line,) = ax.plot(p.taus, p.fraction, label=method)
        ax.fill_between(p.taus, p.low, p.high, color=line.get_color(), alpha=0.2, lw=0)
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    ax.set_ylim(-0.02, 1.02)
    ax.grid(alpha=0.3)
    ax.legend(frameon=False)
    if title:
        ax.set_title(title)
    return _save(fig, path)


def plot_interval_estimates(
    intervals: Mapping[str, Mapping[str, Interval]],
    path: str | os.PathLike,
    *,
    title: str | None = None,
    xlabel: str = "normalised return",
) -> Path:
    """Plots :func:`aggregate_intervals`'s output: a panel per metric, a bar per method.

    Args:
        intervals: ``{method: {metric: Interval}}``.
        path: the image file (its folder is created).
        title: an optional title.
        xlabel: x-axis label.

    Returns:
        ``path``.
    """
    if not intervals:
        raise ValueError("intervals is empty: nothing to plot.")
    methods = list(intervals)
    metrics = list(intervals[methods[0]])
    fig = _figure((2.6 * len(metrics) + 1.2, 0.45 * len(methods) + 1.2))
    y = np.arange(len(methods))
    for j, metric in enumerate(metrics):
        ax = fig.add_subplot(1, len(metrics), j + 1)
        for i, method in enumerate(methods):
            iv = intervals[method][metric]
            color = f"C{i % 10}"
            ax.barh(i, iv.high - iv.low, left=iv.low, height=0.6, color=color, alpha=0.6)
            ax.plot([iv.value, iv.value], [i - 0.3, i + 0.3], color="k", lw=1.5)
        ax.set_yticks(y, methods if j == 0 else [""] * len(methods))
        ax.invert_yaxis()  # the first method on top
        ax.set_title(metric.upper() if metric == "iqm" else metric)
        ax.set_xlabel(xlabel)
        ax.grid(axis="x", alpha=0.3)
    if title:
        fig.suptitle(title)
    return _save(fig, path)

