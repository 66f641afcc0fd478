"""Module-level jobs for tests/training/test_launch.py, kept free of heavy imports: launcher workers
import this module to unpickle them."""


def square(x: int) -> int:
    """``x * x``; raises ValueError for a negative ``x`` (a failing job)."""
    if x < 0:
        raise ValueError(f"negative job {x}")
    return x * x


def pid(_job) -> int:
    """The id of the process that ran the job."""
    import os

    return os.getpid()


def sleep_forever(pid_dir: str) -> None:
    """Writes the worker's pid to ``pid_dir/<pid>`` and sleeps (a job that never ends)."""
    import os
    import time
    from pathlib import Path

    (Path(pid_dir) / str(os.getpid())).touch()
    while True:
        time.sleep(0.1)


def sleep_ignoring_sigterm(pid_dir: str) -> None:
    """:func:`sleep_forever`, deaf to SIGTERM (a job with its own handling of it)."""
    import signal

    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    sleep_forever(pid_dir)


def alive(pid: int) -> bool:
    """Whether process ``pid`` runs (a zombie does not: it has exited, unreaped)."""
    try:
        with open(f"/proc/{pid}/status") as f:
            return "\tZ" not in next(line for line in f if line.startswith("State:"))
    except (FileNotFoundError, StopIteration):
        return False
