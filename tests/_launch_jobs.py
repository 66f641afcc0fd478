"""Module-level jobs for tests/test_launch.py, kept free of heavy imports: launcher workers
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
