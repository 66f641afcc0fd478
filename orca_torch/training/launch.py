"""Launchers: run a list of jobs through one function, in local processes or on Ray.

:func:`launch` runs ``fn(job)`` for every job and hands each :class:`JobResult` to an
``on_result`` callback *as it finishes* (so a sweep can write one result file per run and
resume after an interruption), then returns all of them in job order. A job that raises is
reported (its error and traceback in its result); the others run on.

Launchers:

- ``"local"`` (default): a ``ProcessPoolExecutor`` with the ``spawn`` start method, up to
  ``jobs_at_once`` processes (what ``orca-torch protocol`` has always used). ``fn`` and
  the jobs must pickle: a module-level function, plain data. Ctrl-C or ``kill`` of the
  launching process (SIGINT, SIGTERM) ends the running jobs' workers too, and so does its
  death by any other means (``kill -9``, a crash): each worker asks Linux for SIGKILL when
  its parent dies (``prctl(PR_SET_PDEATHSIG)``) and, on any platform, a watchdog thread in
  it exits within a second of its parent's pid changing. No job runs on, orphaned.
- ``"ray"``: each job is a Ray task with ``num_cpus=1`` (``pip install 'orca_torch[cluster]'``).
  With no ``address`` a local Ray instance is started for the call (``jobs_at_once`` CPUs,
  no dashboard, a 128 MiB object store, worker logs not forwarded) and shut down
  afterwards; with ``address`` (``"auto"``, ``"ray://host:10001"`` or ``"host:6379"``) the
  call connects to that cluster, keeps at most ``jobs_at_once`` tasks in flight (None: all),
  and disconnects afterwards. If Ray is already initialised in this process it is used
  as it is and left running.
- ``"serial"``: in this process, one after another (debugging, tests, tiny jobs).

Example:
    >>> import math
    >>> results = launch(math.sqrt, [4.0, 9.0, -1.0], launcher="serial")
    >>> [r.value for r in results]
    [2.0, 3.0, None]
    >>> results[2].error
    'ValueError: math domain error'
"""

from __future__ import annotations

import contextlib
import ctypes
import multiprocessing
import os
import pickle
import signal
import sys
import threading
import time
import traceback
from collections.abc import Callable, Iterable
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from dataclasses import dataclass
from typing import Any

__all__ = ["JobResult", "launch", "LAUNCHERS"]

LAUNCHERS = ("local", "ray", "serial")
#: the object store of a local Ray instance started by :func:`launch` (bytes; Ray's least)
RAY_OBJECT_STORE_BYTES = 128 * 1024**2


@dataclass
class JobResult:
    """The outcome of one job.

    Attributes:
        index: the job's position in the list given to :func:`launch`.
        job: the job itself.
        value: what ``fn(job)`` returned (None if it raised).
        error: ``"ExceptionType: message"`` if it raised, else None.
        traceback: the (remote) traceback text if it raised, else None.
    """

    index: int
    job: Any
    value: Any = None
    error: str | None = None
    traceback: str | None = None

    @property
    def ok(self) -> bool:
        """Whether the job returned."""
        return self.error is None


def _describe(err: BaseException) -> str:
    return f"{type(err).__name__}: {err}"


def _failed(index: int, job: Any, err: BaseException, tb: str | None = None) -> JobResult:
    if tb is None:
        # a ProcessPoolExecutor puts the worker's traceback text in __cause__
        cause = err.__cause__
        tb = getattr(cause, "tb", None) or "".join(traceback.format_exception(err))
    return JobResult(index, job, error=_describe(err), traceback=tb)


def _check_picklable(fn: Callable, launcher: str) -> None:
    try:
        pickle.dumps(fn)
    except Exception as err:
        raise TypeError(
            f"launcher={launcher!r} runs fn in other processes, so fn must pickle; "
            f"{fn!r} does not ({_describe(err)}). Define it at module level (no lambda or "
            f"local function), or use launcher='serial'."
        ) from err


def _run_serial(fn, jobs, emit) -> None:
    for i, job in enumerate(jobs):
        try:
            value = fn(job)
        except Exception as err:
            emit(_failed(i, job, err, "".join(traceback.format_exception(err))))
        else:
            emit(JobResult(i, job, value))


#: how often a local worker's watchdog checks that its parent is alive (seconds)
PARENT_WATCH_S = 1.0
_PR_SET_PDEATHSIG = 1  # <linux/prctl.h>


def _die_with_parent(parent_pid: int) -> None:
    """The local launcher's worker initializer: the worker ends when the process that
    launched it does, however that dies. On Linux the kernel sends it SIGKILL at once
    (``prctl(PR_SET_PDEATHSIG)``); everywhere a daemon thread checks every
    :data:`PARENT_WATCH_S` seconds that its parent pid is still ``parent_pid``."""
    if sys.platform.startswith("linux"):
        try:
            libc = ctypes.CDLL(None, use_errno=True)
            libc.prctl(_PR_SET_PDEATHSIG, int(signal.SIGKILL), 0, 0, 0)
        except (OSError, AttributeError):
            pass  # the watchdog below still ends it
    if os.getppid() != parent_pid:  # the parent died before the request above
        os._exit(1)
    threading.Thread(target=_watch_parent, args=(parent_pid,), daemon=True,
                     name="orca-torch-parent-watch").start()


def _watch_parent(parent_pid: int) -> None:
    while True:
        time.sleep(PARENT_WATCH_S)
        if os.getppid() != parent_pid:  # orphaned: re-parented to init or a subreaper
            os._exit(1)


def _run_local(fn, jobs, emit, jobs_at_once: int, fresh_worker: bool) -> None:
    kwargs: dict[str, Any] = {"max_workers": jobs_at_once,
                              "mp_context": multiprocessing.get_context("spawn"),
                              "initializer": _die_with_parent, "initargs": (os.getpid(),)}
    if fresh_worker:
        if sys.version_info < (3, 11):
            raise ValueError("fresh_worker=True with launcher='local' needs Python 3.11+.")
        kwargs["max_tasks_per_child"] = 1
    with sigterm_as_exit(), ProcessPoolExecutor(**kwargs) as pool:
        futures: dict[Future, int] = {}
        try:
            for i, job in enumerate(jobs):
                futures[pool.submit(fn, job)] = i
            pending = set(futures)
            while pending:
                done, pending = wait(pending, return_when=FIRST_COMPLETED)
                for fut in sorted(done, key=futures.__getitem__):
                    i = futures[fut]
                    try:
                        value = fut.result()
                    except Exception as err:  # the job raised, or its worker died
                        emit(_failed(i, jobs[i], err))
                    else:
                        emit(JobResult(i, jobs[i], value))
        except BaseException:
            # a failing callback, Ctrl-C or kill: end the running jobs (the pool's exit would
            # wait for them) and start no others
            _terminate_workers(pool)
            for fut in futures:
                fut.cancel()
            raise


@contextlib.contextmanager
def sigterm_as_exit():
    """SIGTERM (``kill PID``) raises SystemExit in the main thread, so the pool's workers
    are stopped with it instead of running on, orphaned. Signals reach only the main
    thread: a launch from another thread keeps the process's own SIGTERM handling."""
    previous = None
    if threading.current_thread() is threading.main_thread():
        previous = signal.getsignal(signal.SIGTERM)
    if previous is None:  # another thread, or a handler not set from Python
        yield
        return

    def handler(signum, _frame):
        raise SystemExit(128 + signum)

    signal.signal(signal.SIGTERM, handler)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)


def _terminate_workers(pool: ProcessPoolExecutor, grace_s: float = 5.0) -> None:
    """Ends the pool's worker processes: SIGTERM, then SIGKILL for any still alive after
    ``grace_s`` (a job may catch SIGTERM). Jobs that checkpoint resume from their last
    checkpoint. ``ProcessPoolExecutor`` has no public way to do this before Python 3.14
    (``terminate_workers``), hence its private ``_processes``."""
    procs = list((getattr(pool, "_processes", None) or {}).values())
    for proc in procs:
        if proc.is_alive():
            proc.terminate()
    deadline = time.monotonic() + grace_s
    for proc in procs:
        proc.join(timeout=max(0.0, deadline - time.monotonic()))
        if proc.is_alive():
            proc.kill()
            proc.join(timeout=grace_s)


def _import_ray():
    try:
        import ray
    except ImportError as err:
        raise ImportError(
            "launcher='ray' needs Ray: pip install 'orca_torch[cluster]' (or 'ray>=2.9')."
        ) from err
    return ray


def _run_ray(fn, jobs, emit, jobs_at_once, address, fresh_worker, ray_init) -> None:
    ray = _import_ray()
    started = False
    if not ray.is_initialized():
        if address is None:
            opts = dict(include_dashboard=False, object_store_memory=RAY_OBJECT_STORE_BYTES,
                        log_to_driver=False, num_cpus=jobs_at_once)
        else:
            opts = dict(address=address, log_to_driver=False)
        opts.update(ray_init or {})
        ray.init(**opts)
        started = True
    try:
        options: dict[str, Any] = {"num_cpus": 1, "max_retries": 0}
        if fresh_worker:
            options["max_calls"] = 1
        task = ray.remote(**options)(fn)
        in_flight: dict[Any, int] = {}
        cap = len(jobs) if jobs_at_once is None else jobs_at_once
        queue = iter(range(len(jobs)))
        try:
            for i in queue:
                in_flight[task.remote(jobs[i])] = i
                if len(in_flight) >= cap:
                    break
            while in_flight:
                ready, _ = ray.wait(list(in_flight), num_returns=1)
                for ref in ready:
                    i = in_flight.pop(ref)
                    try:
                        value = ray.get(ref)
                    except Exception as err:  # RayTaskError wraps the job's exception
                        cause = getattr(err, "cause", None)
                        shown = cause if isinstance(cause, BaseException) else err
                        emit(JobResult(i, jobs[i], error=_describe(shown), traceback=str(err)))
                    else:
                        emit(JobResult(i, jobs[i], value))
                    nxt = next(queue, None)
                    if nxt is not None:
                        in_flight[task.remote(jobs[nxt])] = nxt
        except BaseException:
            for ref in in_flight:
                ray.cancel(ref)
            raise
    finally:
        if started:
            ray.shutdown()


def launch(
    fn: Callable[[Any], Any],
    jobs: Iterable[Any],
    *,
    launcher: str = "local",
    jobs_at_once: int | None = 2,
    address: str | None = None,
    on_result: Callable[[JobResult], None] | None = None,
    fresh_worker: bool = False,
    ray_init: dict[str, Any] | None = None,
) -> list[JobResult]:
    """Runs ``fn(job)`` for every job; streams results to ``on_result``; returns them in order.

    Args:
        fn: the function of one job. For ``"local"`` and ``"ray"`` it runs in other
            processes: a module-level function (Ray also takes what ``cloudpickle`` can
            ship), whose module the workers can import.
        jobs: the jobs (picklable), e.g. one ``TrainConfig`` per (task, reward, seed).
        launcher: ``"local"`` (default), ``"ray"`` or ``"serial"`` (see the module doc).
        jobs_at_once: how many jobs run at once: processes for ``"local"``, CPUs of a
            local Ray instance and tasks in flight for ``"ray"`` (None: every job at once,
            for a cluster that schedules them). Default 2.
        address: a Ray cluster to connect to (``launcher="ray"`` only); None starts a
            local instance.
        on_result: called in this process with each :class:`JobResult` as its job
            finishes (completion order). If it raises, jobs not yet started are cancelled,
            running ``"local"`` jobs are ended (their worker processes terminated) and the
            exception propagates; so are they when this process gets Ctrl-C or SIGTERM.
        fresh_worker: run every job in a new worker process (no state kept between jobs;
            costs an interpreter start per job). Default False.
        ray_init: extra ``ray.init`` keyword arguments (override the defaults).

    Returns:
        One :class:`JobResult` per job, in the order of ``jobs``; failed jobs have
        ``error`` and ``traceback`` set and ``value`` None.

    Raises:
        ValueError: an unknown launcher, ``jobs_at_once < 1``, or ``address`` without Ray.
        TypeError: ``fn`` is not callable, or cannot be pickled for ``"local"``.
        ImportError: ``launcher="ray"`` without Ray installed.

    Example:
        >>> import math
        >>> done = []
        >>> out = launch(math.factorial, [3, 4], launcher="serial", on_result=done.append)
        >>> [r.value for r in out], len(done)
        ([6, 24], 2)
    """
    if launcher not in LAUNCHERS:
        raise ValueError(f"unknown launcher {launcher!r}; choose one of {list(LAUNCHERS)}.")
    if not callable(fn):
        raise TypeError(f"fn must be callable, got {type(fn).__name__}.")
    if jobs_at_once is not None and (not isinstance(jobs_at_once, int) or jobs_at_once < 1):
        raise ValueError(f"jobs_at_once must be a positive int or None, got {jobs_at_once!r}.")
    if jobs_at_once is None and launcher == "local":
        raise ValueError("launcher='local' needs a number of processes: set jobs_at_once.")
    if address is not None and launcher != "ray":
        raise ValueError(f"address={address!r} is for launcher='ray', not {launcher!r}.")
    jobs = list(jobs)
    results: list[JobResult | None] = [None] * len(jobs)

    def emit(result: JobResult) -> None:
        results[result.index] = result
        if on_result is not None:
            on_result(result)

    if not jobs:
        return []
    if launcher == "serial":
        _run_serial(fn, jobs, emit)
    elif launcher == "local":
        _check_picklable(fn, launcher)
        _run_local(fn, jobs, emit, jobs_at_once, fresh_worker)
    else:
        _run_ray(fn, jobs, emit, jobs_at_once, address, fresh_worker, ray_init)
    return [r for r in results if r is not None]
