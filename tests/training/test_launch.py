"""Launchers: local process pool, Ray and serial run jobs, keep their order, report failures."""

from __future__ import annotations

import importlib.util
import math
import os
import sys

import pytest

from orca_torch.training.launch import JobResult, launch
from tests._launch_jobs import alive as _alive
from tests._launch_jobs import pid, square

HAS_RAY = importlib.util.find_spec("ray") is not None


def _check(results: list[JobResult], streamed: list[JobResult], jobs: list[int]) -> None:
    assert [r.index for r in results] == list(range(len(jobs)))
    assert [r.job for r in results] == jobs
    assert sorted(r.index for r in streamed) == list(range(len(jobs)))  # each reported once
    for r in results:
        if r.job < 0:
            assert not r.ok and r.value is None
            assert r.error == f"ValueError: negative job {r.job}"
            assert "_launch_jobs.py" in r.traceback and "negative job" in r.traceback
        else:
            assert r.ok and r.value == r.job * r.job and r.error is None


@pytest.mark.parametrize("launcher", ["serial", "local"])
def test_launch_runs_jobs_in_order_and_reports_failures(launcher):
    jobs = [3, -1, 5, 2]
    streamed: list[JobResult] = []
    results = launch(square, jobs, launcher=launcher, jobs_at_once=2, on_result=streamed.append)
    _check(results, streamed, jobs)


@pytest.mark.skipif(sys.version_info < (3, 11), reason="max_tasks_per_child needs 3.11")
def test_local_jobs_run_in_spawned_workers_fresh_ones_on_request():
    reused = {r.value for r in launch(pid, range(3), launcher="local", jobs_at_once=1)}
    assert len(reused) == 1 and os.getpid() not in reused
    fresh = launch(pid, range(3), launcher="local", jobs_at_once=1, fresh_worker=True)
    assert len({r.value for r in fresh}) == 3


@pytest.mark.skipif(not HAS_RAY, reason="ray is not installed (the 'cluster' extra)")
def test_launch_on_a_local_ray_instance():
    import ray

    jobs = [3, -1, 5, 2]
    streamed: list[JobResult] = []
    results = launch(square, jobs, launcher="ray", jobs_at_once=2, on_result=streamed.append)
    _check(results, streamed, jobs)
    assert not ray.is_initialized()  # the instance it started is shut down


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc")
@pytest.mark.parametrize("sig, job", [("SIGTERM", "sleep_forever"), ("SIGINT", "sleep_forever"),
                                      ("SIGTERM", "sleep_ignoring_sigterm")])
def test_killing_a_local_sweep_stops_its_running_workers(tmp_path, sig, job):
    """``kill PID`` (or an interrupt) of the launching process ends the jobs it runs instead
    of leaving them running, orphaned (SIGTERM), or waiting for them to finish (SIGINT);
    a job deaf to SIGTERM is killed."""
    import signal
    import subprocess
    import time

    script = ("import signal\n"  # Ctrl-C handling even where the runner ignores SIGINT
              "signal.signal(signal.SIGINT, signal.default_int_handler)\n"
              "from orca_torch.training.launch import launch\n"
              f"from tests._launch_jobs import {job}\n"
              f"launch({job}, [{str(tmp_path)!r}] * 3, launcher='local', "
              "jobs_at_once=2)\n")
    root = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
    env = {**os.environ, "PYTHONPATH": root + os.pathsep + os.environ.get("PYTHONPATH", "")}
    parent = subprocess.Popen([sys.executable, "-c", script], cwd=root, env=env,
                              stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 120
        while len(list(tmp_path.iterdir())) < 2:
            assert parent.poll() is None, parent.stderr.read()
            assert time.monotonic() < deadline, "the workers never started"
            time.sleep(0.1)
        workers = [int(p.name) for p in tmp_path.iterdir()]
        assert all(_alive(w) for w in workers)
        parent.send_signal(getattr(signal, sig))
        assert parent.wait(timeout=60) != 0
        deadline = time.monotonic() + 30
        while any(_alive(w) for w in workers) and time.monotonic() < deadline:
            time.sleep(0.1)
        assert not any(_alive(w) for w in workers), "workers outlived the killed sweep"
        assert len(list(tmp_path.iterdir())) == 2  # the third job never started
    finally:
        parent.kill()
        for w in (int(p.name) for p in tmp_path.iterdir()):
            if _alive(w):
                os.kill(w, signal.SIGKILL)


def test_callback_errors_propagate_and_stop_the_sweep():
    seen = []

    def stop(result):
        seen.append(result.index)
        raise RuntimeError("callback failed")

    with pytest.raises(RuntimeError, match="callback failed"):
        launch(math.sqrt, [1.0, 4.0, 9.0], launcher="serial", on_result=stop)
    assert seen == [0]


def test_launch_argument_errors():
    assert launch(square, [], launcher="local") == []
    with pytest.raises(ValueError, match="unknown launcher 'slurm'"):
        launch(square, [1], launcher="slurm")
    with pytest.raises(ValueError, match="jobs_at_once must be a positive int"):
        launch(square, [1], jobs_at_once=0)
    with pytest.raises(ValueError, match="needs a number of processes"):
        launch(square, [1], jobs_at_once=None)
    with pytest.raises(ValueError, match="is for launcher='ray'"):
        launch(square, [1], launcher="local", address="auto")
    with pytest.raises(TypeError, match="fn must be callable"):
        launch(3, [1])
    with pytest.raises(TypeError, match="must pickle"):
        launch(lambda x: x, [1], launcher="local")
