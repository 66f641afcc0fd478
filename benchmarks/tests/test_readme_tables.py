"""README's evidence tables for docs/protocol, recomputed from the committed per-run files and
the rebuttal's means that benchmarks/rebuttal_table.py prints beside them, so that a table and
its sources cannot drift apart. Each table follows a marker line
"<!-- checked by benchmarks/tests/test_readme_tables.py: docs/protocol, KIND -->"."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np

from benchmarks.rebuttal_table import REBUTTAL, REBUTTAL_TOTAL
from orca_torch.training.protocol import read_result_tree, run_scores
from orca_torch.training.stats import (
    aggregate_intervals,
    probability_of_improvement,
    task_intervals,
)

README = Path(__file__).resolve().parents[2] / "README.md"
PROTOCOL = README.parent / "docs" / "protocol"
HELD_OUT = ("window-open-v3", "door-unlock-v3")
TUNING = ("door-close-v3", "button-press-v3")
EVIDENCE_COLUMNS = {
    "GAIfO": "gaifo",
    "TemporalOT": "temporal_ot",
    "the paper's ORCA (`first_episode`)": "orca_first_episode",
    "tuned ORCA (`progress`)": "orca",
    "the schedule with the tuned ORCA stage": "temporal_ot_25000+orca",
}
EVIDENCE_ROWS = {
    "window-open-v3 (held out)": ("window-open-v3",),
    "door-unlock-v3 (held out)": ("door-unlock-v3",),
    "held out: window-open, door-unlock (10 runs a column)": HELD_OUT,
    "door-close-v3 (tuning)": ("door-close-v3",),
    "button-press-v3 (tuning)": ("button-press-v3",),
    "tuning: door-close, button-press (10 runs a column)": TUNING,
    "pooled: the four tasks (20 runs a column)": HELD_OUT + TUNING,
}
REBUTTAL_COLUMN = "the rebuttal: GAIfO / TemporalOT / ORCA"
IMPROVEMENT_GROUPS = {"held out": HELD_OUT, "tuning": TUNING, "pooled": HELD_OUT + TUNING}
IMPROVEMENT_PAIRS = {
    "tuned ORCA > TemporalOT": ("orca", "temporal_ot"),
    "tuned ORCA > the paper's ORCA": ("orca", "orca_first_episode"),
    "TemporalOT > the paper's ORCA": ("temporal_ot", "orca_first_episode"),
    "the schedule > tuned ORCA": ("temporal_ot_25000+orca", "orca"),
    "the schedule > TemporalOT": ("temporal_ot_25000+orca", "temporal_ot"),
    "the paper's ORCA > GAIfO": ("orca_first_episode", "gaifo"),
}
METRIC_KINDS = ("norm_return", "success_rate")
_MARKER = re.compile(
    r"^<!-- checked by benchmarks/tests/test_readme_tables\.py: docs/protocol, (\w+) -->$", re.M)
_CI = r"(\d+\.\d\d) \[(\d+\.\d\d), (\d+\.\d\d)\]"


def _read_protocol_runs() -> dict[str, dict[str, dict[str, list[float]]]]:
    """``{metric: {label: {task: [value per seed]}}}`` read straight from the files: a
    finished run's result.json; a run a sanity check stopped (error.txt, no result.json)
    counts with the last evaluation of its log.csv."""
    import csv
    import json

    out: dict = {m: {} for m in METRIC_KINDS}
    runs = sorted(PROTOCOL.glob("*/*/seed*"), key=lambda d: (d.parent, int(d.name[4:])))
    for run in runs:  # in seed order, a stopped run in its place: the bootstrap is by position
        task, label = run.parent.parent.name, run.parent.name
        if (run / "result.json").exists():
            result = json.loads((run / "result.json").read_text())
            values = {m: float(result[m]) for m in METRIC_KINDS}
        else:
            assert (run / "error.txt").read_text().startswith("RewardSanityError"), run
            with open(run / "log.csv", newline="") as f:
                rows = [r for r in csv.DictReader(f) if all(r[m] != "" for m in METRIC_KINDS)]
            values = {m: float(rows[-1][m]) for m in METRIC_KINDS}
        for m in METRIC_KINDS:
            out[m].setdefault(label, {}).setdefault(task, []).append(values[m])
    return out


def _fmt(iv) -> str:
    return f"{iv.value:.2f} [{iv.low:.2f}, {iv.high:.2f}]"


_EXPECTED: dict = {}


def _expected_evidence() -> dict:
    """The strings README's evidence cells must hold, computed once: ``{(kind, row, column):
    text}`` and, for the metric tables, ``("runs", kind, row, column): number of runs``."""
    if _EXPECTED:
        return _EXPECTED
    scores = _read_protocol_runs()
    # the report's reader (which the table.md numbers come from) sees the same runs
    tree = read_result_tree(PROTOCOL)
    for m in METRIC_KINDS:
        via_report = {label: {task: [run_scores(v, v.get("_run_dir"))[m] for v in runs.values()]
                              for task, runs in tasks.items()} for label, tasks in tree.items()}
        assert via_report == scores[m]
    exp = _EXPECTED
    for m in METRIC_KINDS:
        for row, tasks in EVIDENCE_ROWS.items():
            for column, label in EVIDENCE_COLUMNS.items():
                per_task = {t: scores[m][label][t] for t in tasks}
                mean = float(np.mean([np.mean(x) for x in per_task.values()]))  # numpy alone
                if len(tasks) == 1:  # the report's per-task cell
                    iv = task_intervals({label: per_task}, metrics=("mean",))[label][tasks[0]]
                    iv = iv["mean"]
                else:  # the report's aggregate over tasks
                    iv = aggregate_intervals({label: per_task}, metrics=("mean",))[label]["mean"]
                assert abs(iv.value - mean) < 1e-12
                exp[m, row, column] = _fmt(iv)
                exp["runs", m, row, column] = sum(len(x) for x in per_task.values())
        for row, tasks in EVIDENCE_ROWS.items():
            if len(tasks) == 1 and tasks[0] in REBUTTAL:
                exp[m, row, REBUTTAL_COLUMN] = " / ".join(f"{x:.2f}" for x, _ in REBUTTAL[tasks[0]])
            elif row.startswith("pooled"):
                exp[m, row, REBUTTAL_COLUMN] = ("total over its 5 tasks: "
                                                + " / ".join(f"{x:.2f}" for x, _ in REBUTTAL_TOTAL))
            else:
                exp[m, row, REBUTTAL_COLUMN] = "-"
    for row, (a, b) in IMPROVEMENT_PAIRS.items():
        for column, tasks in IMPROVEMENT_GROUPS.items():
            cells = []
            for m in METRIC_KINDS:
                sub = {r: {t: scores[m][r][t] for t in tasks} for r in (a, b)}
                iv = probability_of_improvement(sub, a, b)
                # numpy alone: per task the fraction of pairs a wins, ties a half
                point = np.mean([np.mean(np.subtract.outer(sub[a][t], sub[b][t]) > 0)
                                 + 0.5 * np.mean(np.subtract.outer(sub[a][t], sub[b][t]) == 0)
                                 for t in tasks])
                assert abs(iv.value - point) < 1e-12
                cells.append(_fmt(iv))
            exp["improvement", row, column] = " / ".join(cells)
    return exp


def _evidence_tables(text: str) -> dict[str, list[list[str]]]:
    """``{kind: rows}`` of each marked table in ``text``, a row being its cells (the header
    first, the separator dropped)."""
    tables = {}
    lines = text.splitlines()
    for i, line in enumerate(lines):
        match = _MARKER.match(line)
        if not match:
            continue
        assert match[1] not in tables, f"two README tables marked {match[1]}"
        rows = []
        for row in lines[i + 1:]:
            if not row.startswith("|"):
                break
            if not re.fullmatch(r"\|(---\|)+", row):
                rows.append([c.strip() for c in row.strip("|").split(" | ")])
        tables[match[1]] = rows
    return tables


def _evidence_mismatches(text: str) -> list[str]:
    """What in ``text``'s evidence tables differs from the per-run files (empty: nothing)."""
    exp = _expected_evidence()
    tables = _evidence_tables(text)
    bad = []
    if sorted(tables) != sorted(METRIC_KINDS + ("improvement",)):
        return [f"marked tables {sorted(tables)}"]
    for kind, rows in tables.items():
        header, body = rows[0], rows[1:]
        names = [r[0] for r in body]
        want_rows = IMPROVEMENT_PAIRS if kind == "improvement" else EVIDENCE_ROWS
        if sorted(names) != sorted(want_rows) or len(names) != len(set(names)):
            bad.append(f"{kind}: rows {names}")
            continue
        want_cols = (list(IMPROVEMENT_GROUPS) if kind == "improvement"
                     else list(EVIDENCE_COLUMNS) + [REBUTTAL_COLUMN] * (kind == "norm_return"))
        if header[1:] != want_cols:
            bad.append(f"{kind}: columns {header[1:]}")
            continue
        for cells in body:
            if len(cells) != len(header):
                bad.append(f"{kind}: row {cells[0]} has {len(cells)} cells")
                continue
            bolds, plain = [], []
            for column, cell in zip(header[1:], cells[1:], strict=True):
                want = exp[kind, cells[0], column]
                if cell.replace("**", "") != want:
                    bad.append(f"{kind} / {cells[0]} / {column}: README {cell!r}, files {want!r}")
                if kind != "improvement" and column != REBUTTAL_COLUMN:
                    n = re.search(r"\((\d+) runs a column\)", cells[0])
                    if n and int(n[1]) != exp["runs", kind, cells[0], column]:
                        bad.append(f"{kind} / {cells[0]} / {column}: "
                                   f"{exp['runs', kind, cells[0], column]} runs")
                    ci = re.fullmatch(_CI, cell.replace("**", ""))
                    if ci:
                        (bolds if "**" in cell else plain).append(
                            (float(ci[2]), float(ci[3])))
            # bold only a leader whose CI is clear of every other cell's in its row
            for low, _ in bolds:
                if len(bolds) > 1 or any(high >= low for _, high in plain):
                    bad.append(f"{kind} / {cells[0]}: a bold cell whose CI overlaps another's")
    return bad


def test_readme_evidence_tables_match_the_per_run_files():
    """README's headline tables for docs/protocol (final normalised return, final success
    rate, probability of improvement; held out, tuning and pooled) hold the numbers the
    committed per-run files give, every run counted, to the printed digit."""
    assert _evidence_mismatches(README.read_text()) == []


def test_an_edited_readme_evidence_number_is_caught():
    text = README.read_text()
    tables = text[text.index("<!-- checked by benchmarks/tests/test_readme_tables.py"):]
    tables = tables[:tables.index("What the numbers show")]
    start = text.index(tables)
    numbers = list(re.finditer(r"\d+\.\d\d", tables))
    assert len(numbers) > 300
    for match in numbers[::7] + numbers[-3:]:
        i, j = start + match.start(), start + match.end()
        old = float(text[i:j])
        new = f"{old + 0.01:.2f}" if old < 1.3 else f"{old - 0.01:.2f}"
        assert _evidence_mismatches(text[:i] + new + text[j:]), (
            f"README edited at {text[i - 40:j + 10]!r} was not caught")
    # a bold leader whose CI overlaps the next one's is caught too
    row = next(line for line in text.splitlines()
               if line.startswith("| pooled: the four tasks") and "0.70 [0.60, 0.81]" in line)
    bold = row.replace("0.70 [0.60, 0.81]", "**0.70** [0.60, 0.81]")
    assert any("bold" in b for b in _evidence_mismatches(text.replace(row, bold)))
