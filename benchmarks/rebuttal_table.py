"""README's comparison table: our results under a report directory beside the rebuttal's.

    python benchmarks/rebuttal_table.py docs/protocol

Per task: mean (SE), IQM [95% stratified-bootstrap CI] and seeds for gaifo, temporal_ot and
orca, and for the schedule with the tuned ORCA stage (TemporalOT for the first half of the
steps, then ORCA with the `progress` scale) when the directory has it; then the rebuttal's mean (SE) (misaligned, pixels, 1M steps); then
the aggregate over the tasks where every reward has 3 seeds.
"""

from __future__ import annotations

import sys

from orca_torch.training.evaluate import summarise
from orca_torch.training.protocol import read_result_tree
from orca_torch.training.stats import aggregate_intervals, task_intervals

# the rebuttal's (mean, SE) of GAIfO, TemporalOT, ORCA
REBUTTAL = {
    "door-close-v3": ((0.34, 0.04), (0.19, 0.01), (0.88, 0.01)),
    "button-press-v3": ((0.12, 0.04), (0.10, 0.02), (0.62, 0.11)),
    "window-open-v3": ((0.27, 0.09), (0.26, 0.05), (0.85, 0.16)),
    "door-open-v3": ((0.22, 0.05), (0.08, 0.01), (0.89, 0.13)),
    "lever-pull-v3": ((0.10, 0.03), (0.07, 0.03), (0.28, 0.09)),
}
REBUTTAL_TOTAL = ((0.21, 0.03), (0.14, 0.01), (0.70, 0.05))
LABELS = ("gaifo", "temporal_ot", "orca")
TITLES = {"gaifo": "GAIfO", "temporal_ot": "TemporalOT", "orca": "ORCA"}
SCHEDULE = "temporal_ot_25000+orca"  # TemporalOT for half of our 50k steps, then tuned ORCA
TASKS = ("door-close-v3", "button-press-v3", "window-open-v3")


def _pair(ms: tuple[float, float]) -> str:
    return f"{ms[0]:.2f} ({ms[1]:.2f})"


def _cell(x: list[float], label: str, task: str) -> str:
    if not x:
        return "not run yet"
    iqm = task_intervals({label: {task: x}}, metrics=("iqm",))[label][task]["iqm"]
    s = summarise(x)
    return (f"{s['norm_return']:.2f} ({s['norm_se']:.2f}); IQM {iqm.value:.2f} [{iqm.low:.2f}, "
            f"{iqm.high:.2f}]; {len(x)} seed{'s' * (len(x) != 1)}")


def table(root: str) -> str:
    results = read_result_tree(root)
    labels = LABELS + ((SCHEDULE,) if SCHEDULE in results else ())
    titles = {**TITLES, SCHEDULE: "TemporalOT 25k, then ORCA"}
    scores = {r: {t: [v["norm_return"] for v in runs.values()]
                  for t, runs in results.get(r, {}).items()} for r in labels}
    lines = ["| task | " + " | ".join(f"{titles[r]} (ours)" for r in labels)
             + " | rebuttal GAIfO / TemporalOT / ORCA |", "|---|" + "---|" * (len(labels) + 1)]
    for t in TASKS:
        cells = [_cell(scores[r].get(t, []), r, t) for r in labels]
        lines.append(f"| {t} | " + " | ".join(cells) + " | "
                     + " / ".join(map(_pair, REBUTTAL[t])) + " |")
    # the aggregate spans the tasks where the three rewards have 3 seeds; the schedule joins
    # it only where it has them on every one of those tasks (never narrowing the others')
    full = [t for t in TASKS if all(len(scores[r].get(t, [])) >= 3 for r in LABELS)]
    if full:
        agg_labels = [r for r in labels
                      if all(len(scores[r].get(t, [])) >= 3 for t in full)]
        agg = aggregate_intervals({r: {t: scores[r][t] for t in full} for r in agg_labels},
                                  metrics=("iqm", "mean"))
        cells = [f"IQM {agg[r]['iqm'].value:.2f} [{agg[r]['iqm'].low:.2f}, "
                 f"{agg[r]['iqm'].high:.2f}], mean {agg[r]['mean'].value:.2f}" if r in agg
                 else "not 3 seeds on each of these tasks yet" for r in labels]
        lines.append(f"| **aggregate over {', '.join(full)}** | " + " | ".join(cells)
                     + " | total " + " / ".join(map(_pair, REBUTTAL_TOTAL)) + " |")
    return "\n".join(lines)


if __name__ == "__main__":
    print(table(sys.argv[1] if len(sys.argv) > 1 else "docs/protocol"))
