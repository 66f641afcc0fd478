"""benchmarks/call_overhead.py: what it times and writes."""


def test_the_call_overhead_benchmark_times_the_call_and_its_kernel():
    from benchmarks.call_overhead import SIZES, WAYS, measure

    res = measure(2, 0.001)
    assert set(res["us"]) == set(res["python_us"]) == {f"1x{T}x{N}" for T, N in SIZES}
    for us in res["us"].values():
        assert set(us) == set(WAYS) and all(v > 0 for v in us.values())
    assert res["machine"]["cpu"]
