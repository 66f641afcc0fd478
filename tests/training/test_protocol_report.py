"""The protocol's report: every metric reviewers ask for, computed from the run files."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from orca_torch.training.logs import LOG_FIELDS
from orca_torch.training.protocol import tree_report
from orca_torch.training.stats import iqm, probability_of_improvement


def _run(d: Path, norms: list[float], successes: list[float]) -> None:
    """A finished run: one log row per evaluation, result.json from the last."""
    d.mkdir(parents=True)
    rows = [",".join(LOG_FIELDS)]
    for i, (n, s) in enumerate(zip(norms, successes, strict=True)):
        row = {"step": str(10_000 * (i + 1)), "norm_return": repr(n), "success_rate": repr(s)}
        rows.append(",".join(row.get(k, "") for k in LOG_FIELDS))
    (d / "log.csv").write_text("\n".join(rows) + "\n")
    (d / "result.json").write_text(json.dumps({
        "step": 10_000 * len(norms), "norm_return": norms[-1], "success_rate": successes[-1],
        "config": {}}))
    (d / "config.json").write_text("{}")


def _cell(line: str, column: int) -> str:
    return [c.strip() for c in line.strip("|").split("|")][column]


def _table(text: str, title: str) -> list[str]:
    block = text.split(f"**{title}**", 1)[1].strip().split("\n\n", 1)[0]
    return block.splitlines()


def test_report_gives_success_beside_return_last_evaluations_and_improvement(tmp_path):
    rng = np.random.default_rng(5)
    runs = {}
    for label in ("orca", "temporal_ot"):
        for task in ("a", "b"):
            for seed in range(4):
                norms = [float(x) for x in np.round(rng.random(5) * 1.3, 3)]
                succ = [float(x) for x in np.round(rng.random(5), 1)]
                _run(tmp_path / task / label / f"seed{seed}", norms, succ)
                runs[(label, task, seed)] = (norms, succ)
    text = tree_report(tmp_path, plots=False)
    for title, pick in [
        ("Final normalised return", lambda n, s: n[-1]),
        ("Final success rate", lambda n, s: s[-1]),
        ("Normalised return, mean of the last 3 evaluations", lambda n, s: np.mean(n[-3:])),
        ("Success rate, mean of the last 3 evaluations", lambda n, s: np.mean(s[-3:])),
    ]:
        lines = _table(text, title)
        assert lines[0] == "| task | orca | temporal_ot |", lines
        for col, label in ((1, "orca"), (2, "temporal_ot")):
            for line, task in zip(lines[2:4], ("a", "b"), strict=True):
                x = [pick(*runs[(label, task, s)]) for s in range(4)]
                cell = _cell(line, col)
                assert cell.startswith(f"{np.mean(x):.2f} [") and cell.endswith(" (4)")
                assert f"· IQM {iqm(x):.2f} [" in cell
            pooled = [pick(*runs[(label, t, s)]) for t in "ab" for s in range(4)]
            agg = _cell(lines[4], col)
            assert lines[4].startswith("| **all tasks** |")
            assert agg.startswith(f"{np.mean(pooled):.2f} [") and agg.endswith(" (8)")
    for title, key in [("final normalised return", 0), ("final success rate", 1)]:
        table = text.split(f"**Probability of improvement, {title}**", 1)[1]
        table = table.split("\n\n")[1].splitlines()
        scores = {lb: {t: [runs[(lb, t, s)][key][-1] for s in range(4)] for t in "ab"}
                  for lb in ("orca", "temporal_ot")}
        want = probability_of_improvement(scores, "orca", "temporal_ot")
        assert table[2] == (f"| orca | - | {want.value:.2f} [{want.low:.2f}, "
                            f"{want.high:.2f}] |"), table
    # per run: final success and the last-3 means
    norms, succ = runs[("orca", "a", 0)]
    assert (f"| a | orca | 0 | {norms[-1]:.2f} | {succ[-1]:.2f} | {np.mean(norms[-3:]):.2f} / "
            f"{np.mean(succ[-3:]):.2f} |") in text


def test_runs_with_fewer_evaluations_have_no_last_three_mean(tmp_path):
    _run(tmp_path / "a" / "orca" / "seed0", [0.5, 0.7], [1.0, 1.0])
    text = tree_report(tmp_path, plots=False)
    assert "mean of the last 3" not in text.split("Per run")[0]
    assert "| a | orca | 0 | 0.70 | 1.00 | - |" in text


def test_a_log_without_the_metric_is_not_averaged_as_zero(tmp_path):
    d = tmp_path / "a" / "orca" / "seed0"
    _run(d, [0.5, 0.7, 0.9], [1.0, 1.0, 1.0])
    lines = (d / "log.csv").read_text().splitlines()
    col = LOG_FIELDS.index("success_rate")
    blank = [lines[0]] + [",".join("" if i == col else v for i, v in enumerate(r.split(",")))
                          for r in lines[1:]]
    (d / "log.csv").write_text("\n".join(blank) + "\n")
    assert "| a | orca | 0 | 0.90 | 1.00 | - |" in tree_report(tmp_path, plots=False)


def test_pairs_sharing_more_tasks_get_their_own_improvement_table(tmp_path):
    """A task run for two labels only: the all-labels table leaves it out, the pairwise one
    compares those two over both tasks (and says how many)."""
    rng = np.random.default_rng(7)
    runs = {}
    for label, tasks in (("orca", "ab"), ("temporal_ot", "ab"), ("gaifo", "a")):
        for task in tasks:
            for seed in range(3):
                norms = [float(x) for x in np.round(rng.random(3), 3)]
                _run(tmp_path / task / label / f"seed{seed}", norms, [0.5, 0.5, 1.0])
                runs[(label, task, seed)] = norms[-1]
    text = tree_report(tmp_path, plots=False)
    title = "Probability of improvement, final normalised return, over the tasks both labels have"
    lines = text.split(f"**{title}**", 1)[1].split("\n\n")[1].splitlines()
    labels = [c.strip() for c in lines[0].strip("|").split("|")][1:]
    row = next(ln for ln in lines if ln.startswith("| orca |"))
    scores = {lb: {t: [runs[(lb, t, s)] for s in range(3)] for t in "ab"}
              for lb in ("orca", "temporal_ot")}
    want = probability_of_improvement(scores, "orca", "temporal_ot")
    assert _cell(row, 1 + labels.index("temporal_ot")) == (
        f"{want.value:.2f} [{want.low:.2f}, {want.high:.2f}] (2)")
    one = {lb: {"a": [runs[(lb, "a", s)] for s in range(3)]} for lb in ("orca", "gaifo")}
    want = probability_of_improvement(one, "orca", "gaifo")
    assert _cell(row, 1 + labels.index("gaifo")) == (
        f"{want.value:.2f} [{want.low:.2f}, {want.high:.2f}] (1)")
    # every label on every task: no such table
    import shutil

    shutil.rmtree(tmp_path / "b")
    text = tree_report(tmp_path, plots=False)
    assert "Probability of improvement, final normalised return** over a" in text
    assert "over the tasks both labels have" not in text


def test_a_run_a_sanity_check_stopped_counts_with_its_last_evaluation(tmp_path):
    """The method made it fail: that is an outcome of the method, so it counts (flagged);
    a run stopped by anything else is listed and not counted."""
    for seed, final in enumerate((0.8, 0.6)):
        _run(tmp_path / "a" / "orca" / f"seed{seed}", [0.1, final], [0.0, 1.0])
    stopped = tmp_path / "a" / "orca" / "seed2"
    _run(stopped, [0.3, 0.06], [0.5, 0.2])
    (stopped / "result.json").unlink()
    (stopped / "error.txt").write_text("RewardSanityError: reward 1.2e4 beyond reward_limit\n")
    crashed = tmp_path / "a" / "orca" / "seed3"
    _run(crashed, [0.9], [1.0])
    (crashed / "result.json").unlink()
    (crashed / "error.txt").write_text("OSError: could not write checkpoint.pt\n")
    early = tmp_path / "a" / "orca" / "seed4"  # stopped before its first evaluation
    early.mkdir()
    (early / "config.json").write_text("{}")
    (early / "error.txt").write_text("RewardSanityError: at once\n")
    text = tree_report(tmp_path, plots=False)
    cell = _cell(_table(text, "Final normalised return")[2], 1)
    assert cell.startswith(f"{np.mean([0.8, 0.6, 0.06, 0.0]):.2f} [") and cell.endswith("(4)")
    assert "2 runs stopped by a sanity check (orca on a, orca on a) count with their last " \
           "evaluations" in text
    assert "| a | orca | 2 | 0.06, counted: stopped (RewardSanityError) after step 20000, its " \
           "last evaluation | 0.20 |" in text
    assert "0.00, counted: stopped (RewardSanityError) before its first evaluation, as 0" in text
    assert "stopped (OSError) after step 10000; last 0.90; not counted" in text


def test_a_stopped_run_sits_in_seed_order_so_the_cis_do_not_depend_on_it(tmp_path):
    """The bootstrap resamples by position: a run counted from its log must take its seed's
    place, or the CIs of a task would change with which of its runs stopped."""
    values = (0.07, 0.13, 0.06, 0.0, 1.02, 0.4, 0.9, 0.2, 0.5, 0.3, 0.8)  # seeds 0..10
    for root, stop in (("all", None), ("one", 2)):
        for seed, v in enumerate(values):
            run = tmp_path / root / "a" / "orca" / f"seed{seed}"
            _run(run, [0.0, v], [0.0, v])
            if seed == stop:
                (run / "result.json").unlink()
                (run / "error.txt").write_text("RewardSanityError: reward beyond the limit\n")
    cells = [_cell(_table(tree_report(tmp_path / root, plots=False),
                          "Final normalised return")[2], 1) for root in ("all", "one")]
    assert cells[0] == cells[1] and cells[0].endswith(f"({len(values)})")


def test_the_report_splits_held_out_and_tuning_tasks(tmp_path):
    rng = np.random.default_rng(7)
    scores = {}
    for task in ("tune1", "held1", "held2"):
        for label in ("x", "y"):
            for seed in range(3):
                v = float(np.round(rng.random(), 3))
                _run(tmp_path / task / label / f"seed{seed}", [v], [v])
                scores.setdefault(label, {}).setdefault(task, []).append(v)
    (tmp_path / "roles.json").write_text(json.dumps({"tuned_on": ["tune1"]}))
    text = tree_report(tmp_path, plots=False)
    assert "held out (nothing was chosen on them): held1, held2; tuning" in text
    held = text.split("### Held-out tasks: held1, held2", 1)[1].split("### Tuning tasks", 1)[0]
    tuning = text.split("### Tuning tasks: tune1", 1)[1]
    agg = [line for line in _table(held, "Final normalised return") if "all tasks" in line][0]
    want = np.mean([np.mean(scores["x"][t]) for t in ("held1", "held2")])
    assert _cell(agg, 1).startswith(f"{want:.2f} [")
    iv = probability_of_improvement({"x": {t: scores["x"][t] for t in ("held1", "held2")},
                                     "y": {t: scores["y"][t] for t in ("held1", "held2")}},
                                    "x", "y")
    block = held.split("**Probability of improvement, final normalised return**", 1)[1]
    row = [line for line in block.splitlines() if line.startswith("| x |")][0]
    assert f"{iv.value:.2f} [{iv.low:.2f}, {iv.high:.2f}]" in row
    assert "| tune1 |" in tuning and "held1" not in tuning.split("Per run")[0]
    # --tuned-on overrides the file; none: no split
    assert "### Held-out tasks" not in tree_report(tmp_path, plots=False, tuned_on=[])
