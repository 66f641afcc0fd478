"""Speed-suite JSON -> README tables (markdown) and log-log plots of time against T and B.

    python benchmarks/plots.py benchmarks/results/speed_cpu.json [more.json ...] \\
        --out benchmarks/results/speed_cpu

writes ``<out>.md`` (every table) and ``<out>_<dtype>_<device>.png`` (time per rollout
against T at B=16, N=100 and against B at T=N=100, log-log, one colour per method; the loop
reference dashed in the same colour, the DRAM floor dotted black), and prints the tables.
Several JSON files merge (e.g. a CPU run holding the loop references and a CUDA run).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from collections.abc import Iterable
from pathlib import Path

B_FIXED, T_FIXED, N_FIXED = 16, 100, 100


def load_records(paths: Iterable[str | Path]) -> list[dict]:
    """One dict per benchmark: its ``extra_info``, ``median`` (s) and ``per_rollout`` (s)."""
    out = []
    for path in paths:
        data = json.loads(Path(path).read_text())
        for bench in data.get("benchmarks", []):
            info = dict(bench.get("extra_info", {}))
            if "kind" not in info or "rollouts" not in info:
                continue  # not a speed-suite case (e.g. the ORCA issue's own benchmark)
            med = float(bench["stats"]["median"])
            info.update(median=med, per_rollout=med / max(1, int(info["rollouts"])),
                        name=bench.get("name", ""))
            out.append(info)
    return out


def fmt_time(seconds: float | None) -> str:
    """``1.23 ns`` / ``4.56 us`` / ``7.89 ms`` / ``1.2 s``; ``-`` when missing."""
    if seconds is None or (isinstance(seconds, float) and math.isnan(seconds)):
        return "-"
    us = seconds * 1e6
    if us < 1:
        return f"{us * 1000:.3g} ns"
    if us < 1000:
        return f"{us:.3g} us"
    if us < 1e6:
        return f"{us / 1000:.3g} ms"
    return f"{us / 1e6:.3g} s"


def _num(v: float) -> str:
    """Two significant digits below 10, none above: ``0.42``, ``3.1``, ``250``."""
    return f"{v:.2g}" if v < 10 else f"{v:.0f}"


def _find(records: list[dict], **match) -> dict | None:
    hits = [r for r in records if all(r.get(k) == v for k, v in match.items())]
    return min(hits, key=lambda r: r["per_rollout"]) if hits else None


def _label(method: str, impl: str) -> str:
    return method if impl in ("batched", "reference", "floor") else f"{method} ({impl})"


def reward_series(records: list[dict], vary: str, dtype: str, device: str) -> dict:
    """``{label: {x: per-rollout seconds}}`` for the batched methods, their references and
    the floor, along ``vary`` (``"B"``, ``"T"`` or ``"N"``) with the other two fixed."""
    fixed = {"B": B_FIXED, "T": T_FIXED, "N": N_FIXED}
    fixed.pop(vary)
    series: dict[str, dict[int, float]] = {}
    for r in records:
        if r["kind"] not in ("reward", "floor") or r["dtype"] != dtype or r["device"] != device:
            continue
        if any(r.get(k) != v for k, v in fixed.items()):
            continue
        series.setdefault(_label(r["method"], r["impl"]), {})[r[vary]] = r["per_rollout"]
    xs = sorted({x for s in series.values() for x in s})
    for r in records:  # references are per rollout and independent of B
        if r["kind"] != "reference":
            continue
        ref_fixed = {k: v for k, v in fixed.items() if k != "B"}
        if any(r.get(k) != v for k, v in ref_fixed.items()):
            continue
        label = f"{r['method']} (loop reference)"
        if vary == "B":
            series[label] = {x: r["per_rollout"] for x in xs}
        else:
            series.setdefault(label, {})[r[vary]] = r["per_rollout"]
    return series


def series_table(series: dict, vary: str, title: str) -> str:
    """Markdown: one row per series, one column per x, then speed-up over the reference and
    ratio to the floor at the largest x where both were measured."""
    xs = sorted({x for s in series.values() for x in s})
    if not xs:
        return ""
    lines = [f"**{title}** (time per rollout)", "",
             "| method | " + " | ".join(f"{vary}={x}" for x in xs)
             + " | speed-up vs loop (largest " + vary + ") | x DRAM floor |",
             "|---" * (len(xs) + 3) + "|"]
    floor = series.get("floor", {})
    for label in sorted(series, key=lambda s: (s == "floor", s)):
        row = series[label]
        cells = [fmt_time(row.get(x)) for x in xs]
        method = label.split(" (")[0]
        ref = series.get(f"{method} (loop reference)", {})
        speed = over = ""
        if "reference" not in label and label != "floor":
            both = [x for x in xs if x in row and x in ref]
            if both:
                speed = f"{_num(ref[both[-1]] / row[both[-1]])}x"
            with_floor = [x for x in xs if x in row and x in floor]
            if with_floor:
                over = _num(row[with_floor[-1]] / floor[with_floor[-1]])
        lines.append(f"| {label} | " + " | ".join(cells) + f" | {speed} | {over} |")
    return "\n".join(lines)


def cost_table(records: list[dict]) -> str:
    rows = [r for r in records if r["kind"] in ("cost", "cost_reference")]
    if not rows:
        return ""
    lines = ["**cost_matrix** (time per rollout, N=100 demo frames; the loop reference at "
             "T=N=50)", "",
             "| metric | dtype | device | B x T x N x F | time per rollout | per (t, j) pair |",
             "|---|---|---|---|---|---|"]
    for r in sorted(rows, key=lambda r: (r["method"], r["kind"], r["dtype"], r["device"],
                                         r["F"], r["B"])):
        metric = r["method"].split("-", 1)[1]
        if r["kind"] == "cost_reference":
            metric += " (loop reference)"
        pair = r["per_rollout"] / (r["T"] * r["N"])
        lines.append(f"| {metric} | {r['dtype']} | {r['device']} | "
                     f"{r['B']}x{r['T']}x{r['N']}x{r['F']} | {fmt_time(r['per_rollout'])} | "
                     f"{fmt_time(pair)} |")
    return "\n".join(lines)


def stream_table(records: list[dict]) -> str:
    rows = [r for r in records if r["kind"] in ("stream", "stream_reference")]
    if not rows:
        return ""
    lines = ["**orca_stream_step** (one learner frame for B parallel envs)", "",
             "| impl | device | B | N | time per step | per env |", "|---|---|---|---|---|---|"]
    for r in sorted(rows, key=lambda r: (r["impl"], r["device"], r["N"], r["B"])):
        lines.append(f"| {r['impl']} | {r['device']} | {r['B']} | {r['N']} | "
                     f"{fmt_time(r['median'])} | {fmt_time(r['per_rollout'])} |")
    return "\n".join(lines)


def encoder_table(records: list[dict]) -> str:
    rows = [r for r in records if r["kind"] == "encoder"]
    if not rows:
        return ""
    lines = ["**encoders** (time per frame)", "", "| encoder | device | frames per call | F | "
             "time per frame |", "|---|---|---|---|---|"]
    for r in sorted(rows, key=lambda r: (r["impl"], r["device"], r["B"])):
        lines.append(f"| {r['impl']} | {r['device']} | {r['B']} | {r['F']} | "
                     f"{fmt_time(r['per_rollout'])} |")
    return "\n".join(lines)


def compile_table(records: list[dict]) -> str:
    rows = [r for r in records if r["kind"] == "compile"]
    if not rows:
        return ""
    keys = sorted({(r["method"], r["device"], r["B"], r["T"], r["N"]) for r in rows})
    lines = ["**torch.compile** (float32, value checks off, time per rollout)", "",
             "| method | device | B x T x N | eager | compiled | speed-up | compile time |",
             "|---|---|---|---|---|---|---|"]
    for m, dev, B, T, N in keys:
        e = _find(rows, method=m, device=dev, mode="eager", B=B)
        c = _find(rows, method=m, device=dev, mode="compiled", B=B)
        sp = f"{e['per_rollout'] / c['per_rollout']:.2f}x" if e and c else ""
        cs = f"{c['compile_s']:.0f} s" if c and "compile_s" in c else ""
        lines.append(f"| {m} | {dev} | {B}x{T}x{N} | {fmt_time(e and e['per_rollout'])} | "
                     f"{fmt_time(c and c['per_rollout'])} | {sp} | {cs} |")
    return "\n".join(lines)


def all_tables(records: list[dict]) -> str:
    parts = []
    combos = sorted({(r["dtype"], r["device"]) for r in records if r["kind"] == "reward"})
    for dtype, device in combos:
        for vary, title in (("B", f"T=N={T_FIXED}"), ("T", f"B={B_FIXED}, N={N_FIXED}"),
                            ("N", f"B={B_FIXED}, T={T_FIXED}")):
            t = series_table(reward_series(records, vary, dtype, device), vary,
                             f"rewards, {dtype}, {device}, {title}")
            if t:
                parts.append(t)
    for t in (cost_table(records), stream_table(records), encoder_table(records),
              compile_table(records)):
        if t:
            parts.append(t)
    return "\n\n".join(parts)


def plot(records: list[dict], path: str | Path, dtype: str = "float32",
         device: str = "cpu") -> Path | None:
    """Log-log time per rollout against T and against B; None when nothing to draw."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    panels = [("T", f"B={B_FIXED}, N={N_FIXED}"), ("B", f"T=N={T_FIXED}")]
    data = [reward_series(records, vary, dtype, device) for vary, _ in panels]
    if not any("reference" not in lab and lab != "floor" for s in data for lab in s):
        return None  # nothing measured at this dtype and device
    fig, axes = plt.subplots(1, 2, figsize=(13, 5))
    methods = sorted({lab for s in data for lab in s if "reference" not in lab and lab != "floor"})
    colors = {m: plt.cm.tab10(i % 10) for i, m in enumerate(methods)}
    for ax, (vary, title), series in zip(axes, panels, data, strict=True):
        for label, pts in sorted(series.items()):
            xs = sorted(pts)
            ys = [pts[x] for x in xs]
            if label == "floor":
                ax.plot(xs, ys, ":", color="black", lw=2, label="DRAM floor (one read)")
            elif "reference" in label:
                base = label.split(" (")[0]
                col = next((colors[m] for m in methods if m.split(" (")[0] == base), "grey")
                ax.plot(xs, ys, "--", color=col, alpha=0.7, label=label)
            else:
                ax.plot(xs, ys, "o-", color=colors[label], label=label)
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_xlabel(vary)
        ax.set_ylabel("time per rollout (s)")
        ax.set_title(f"{dtype} {device}, {title}")
        ax.grid(True, which="both", alpha=0.3)
    handles, labels = axes[0].get_legend_handles_labels()
    h2, l2 = axes[1].get_legend_handles_labels()
    seen = dict(zip(labels, handles, strict=True)) | dict(zip(l2, h2, strict=True))
    fig.legend(seen.values(), seen.keys(), loc="center right", fontsize=7)
    fig.tight_layout(rect=(0, 0, 0.78, 1))
    path = Path(path)
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return path


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description="speed-suite JSON -> tables and plots")
    p.add_argument("json", nargs="+")
    p.add_argument("--out", default=None, help="prefix of the .md and .png outputs")
    args = p.parse_args(argv)
    records = load_records(args.json)
    if not records:
        print("no speed-suite records in", args.json, file=sys.stderr)
        return 1
    text = all_tables(records)
    print(text)
    if args.out:
        out = Path(args.out)
        out.parent.mkdir(parents=True, exist_ok=True)
        out.with_suffix(".md").write_text(text + "\n")
        for dtype, device in sorted({(r["dtype"], r["device"]) for r in records
                                     if r["kind"] == "reward"}):
            png = plot(records, f"{out}_{dtype}_{device}.png", dtype, device)
            if png:
                print(f"wrote {png}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
