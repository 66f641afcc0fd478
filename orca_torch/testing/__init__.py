"""Slow, obviously-correct float64 loop references written from ORCA_SPEC.md, one problem
at a time: what the tests check every vectorised path against, and what the benchmarks
time as "the paper's code style". Importable like ``torch.testing``; numpy only.

- :mod:`orca_torch.testing.reference`: ORCA (probability and log space), the cost matrix.
- :mod:`orca_torch.testing.baselines`: OT, TemporalOT, DTW, threshold, final frame, even.
"""
