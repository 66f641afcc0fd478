"""The loop references the baseline benchmarks compare against: one rollout at a time.

They are the float64 numpy loops of ``orca_torch/testing/baselines.py`` (written from ORCA_SPEC.md in
the style of the paper's code: numpy log-domain Sinkhorn with scipy-free logsumexp, a Python
double loop for DTW), run here on float32 costs, one (T, N) problem per call.
"""

from __future__ import annotations

import numpy as np

from orca_torch.testing import baselines as _ref

LOOPS = {
    "ot": _ref.ot,
    "temporal_ot": _ref.temporal_ot,
    "dtw": _ref.dtw,
    "threshold": _ref.threshold,
    "final_frame": _ref.final_frame,
    "even": _ref.even,
}


def run_loop(name: str, costs: np.ndarray) -> list[np.ndarray]:
    """Rewards of each rollout of ``costs`` (R, T, N), computed one rollout at a time."""
    fn = LOOPS[name]
    return [fn(c)[0] for c in costs]
