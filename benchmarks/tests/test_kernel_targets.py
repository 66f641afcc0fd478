"""benchmarks/kernel_targets.py: the rows it times (all, or those --paths names)."""

import pytest

from orca_torch.functional import _native


def test_paths_select_rows_by_name_and_unknown_names_are_refused():
    from benchmarks.kernel_targets import CONTEXT, TARGETS, _rows

    assert _rows(None) == TARGETS + CONTEXT
    picked = _rows(["hard fwd 1x125x50", "autograd floor 1x125x50"])
    assert picked == [("hard fwd", 1, 125, 50, 500), ("autograd floor", 1, 125, 50, None)]
    with pytest.raises(SystemExit, match="unknown --paths"):
        _rows(["hard fwd 2x125x50"])


@pytest.mark.skipif(not _native.available(), reason="native kernels unavailable")
def test_a_child_times_only_the_named_rows():
    from benchmarks.kernel_targets import child

    res = child([1], 0.001, 1, ["hard fwd 1x125x50"])
    assert list(res["us_per_rollout"]) == ["hard fwd 1x125x50 t1"]
    assert res["x_hard_loop"]["hard fwd 1x125x50 t1"] > 0
