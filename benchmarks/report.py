"""Turn pytest-benchmark JSON files into a markdown table of times per rollout.

    python benchmarks/report.py benchmarks/results/orca_cpu.json [more.json ...]

For each size, every implementation's median time per rollout, and its speed-up over the
loop reference and ratio to the DRAM floor when those were measured in the same file.
"""

from __future__ import annotations

import json
import sys
from collections import defaultdict


def load(paths: list[str]) -> dict[tuple, dict[str, float]]:
    rows: dict[tuple, dict[str, float]] = defaultdict(dict)
    for path in paths:
        with open(path) as f:
            data = json.load(f)
        for bench in data["benchmarks"]:
            info = bench.get("extra_info", {})
            if "rollouts" not in info:
                continue
            key = (bench.get("group") or bench["name"].split("[")[0],)
            rows[key][info["impl"]] = bench["stats"]["median"] / info["rollouts"]
    return rows


def fmt_time(seconds: float) -> str:
    us = seconds * 1e6
    return f"{us / 1000:.2f} ms" if us >= 1000 else f"{us:.2f} us"


def table(rows: dict[tuple, dict[str, float]]) -> str:
    lines = [
        "| case | implementation | time per rollout | speed-up vs loop reference | x DRAM floor |",
        "|---|---|---|---|---|",
    ]
    for (group,), impls in rows.items():
        ref = impls.get("reference")
        floor = impls.get("floor")
        for impl, t in sorted(impls.items(), key=lambda kv: kv[1]):
            measured = impl not in ("reference", "floor")
            speed = f"{ref / t:.0f}x" if ref and measured else ""
            over = f"{t / floor:.1f}" if floor and measured else ""
            lines.append(f"| {group} | {impl} | {fmt_time(t)} | {speed} | {over} |")
    return "\n".join(lines)


if __name__ == "__main__":
    if len(sys.argv) < 2:
        sys.exit(__doc__)
    print(table(load(sys.argv[1:])))
