"""Tests of the benchmark scripts (benchmarks/*.py): their helpers and command lines on tiny
inputs, run by CI beside tests/."""
