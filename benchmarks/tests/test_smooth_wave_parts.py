"""benchmarks/smooth_wave_parts.py: the one-rollout smooth kernel's parts, timed in C."""

import json

import pytest

from orca_torch.functional import _native

pytestmark = pytest.mark.skipif(not _native.available(), reason="native kernels unavailable")


def test_the_harness_builds_from_the_library_source_and_times_every_part(tmp_path):
    from benchmarks.smooth_wave_parts import PARTS, main

    out = tmp_path / "parts.json"
    res = main(["--T", "6", "--N", "4", "--rounds", "2", "--out", str(out)])
    assert set(res["us"]) == set(PARTS)
    vec = res["us"].pop("diagonals, vectors")  # None: a build without AVX2 and FMA
    assert all(v > 0 for v in res["us"].values()) and (vec is None or vec > 0)
    assert all(len(v) == 2 for v in res["us_by_round"].values())
    assert "-ffp-contract=off" in res["flags"] and "-shared" not in res["flags"]
    assert json.loads(out.read_text())["size"] == "1x6x4"


def test_bad_sizes_are_refused():
    from benchmarks.smooth_wave_parts import main

    with pytest.raises(SystemExit, match="--N >= 2"):
        main(["--N", "1"])
