"""One writer per run directory.

A run holds an exclusive ``fcntl.flock`` on ``RUN_DIR/run.lock`` for its whole lifetime
(:func:`holds_run_dir` around :func:`~orca_torch.training.loop.train`). The lock belongs to
the open file, so the kernel drops it when the process ends in any way, ``kill -9``
included: a stale lock file never blocks a later run. A second writer of the same directory
(another ``train``, a second sweep, a sweep's orphaned worker) fails at once with
:class:`RunDirLocked`, which names the directory and the holder's pid, before it reads or
clears anything. The lock file holds the holder's pid, host and start time (for that
message); it is removed when the holder releases it, and never while it is held.

The lock is advisory and local to one machine's kernel (and to file systems that support
``flock``, as local disks and NFS on Linux do); on a platform without ``fcntl`` it is a
no-op.

Example:
    >>> import tempfile
    >>> d = tempfile.mkdtemp()
    >>> with RunLock(d):
    ...     try:
    ...         RunLock(d).acquire()
    ...     except RunDirLocked as err:
    ...         print("refused:", err.pid == os.getpid())
    refused: True
"""

from __future__ import annotations

import functools
import json
import os
import socket
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

try:
    import fcntl
except ImportError:  # not POSIX
    fcntl = None  # type: ignore[assignment]

__all__ = ["LOCK_NAME", "RunDirLocked", "RunLock", "holds_run_dir"]

#: the lock file in a run directory
LOCK_NAME = "run.lock"


class RunDirLocked(RuntimeError):
    """Another process (``pid``) is writing the run directory ``run_dir``."""

    def __init__(self, run_dir: Path, holder: dict[str, Any]):
        self.run_dir, self.holder = Path(run_dir), holder
        self.pid = holder.get("pid")
        who = f"pid {self.pid}" if self.pid is not None else "a process (pid not yet written)"
        if holder.get("host") and holder.get("host") != socket.gethostname():
            who += f" on {holder['host']}"
        since = f", since {holder['started']}" if holder.get("started") else ""
        stop = f" (kill {self.pid})" if self.pid is not None else ""
        super().__init__(
            f"{self.run_dir} is being written by another process: {who}{since} holds its "
            f"lock {self.run_dir / LOCK_NAME}. A run directory has one writer: wait for that "
            f"run to finish or stop it{stop}, or choose another --out."
        )


def _read_holder(fd: int) -> dict[str, Any]:
    try:
        data = os.pread(fd, 4096, 0)
        holder = json.loads(data.decode())
        return holder if isinstance(holder, dict) else {}
    except (OSError, UnicodeDecodeError, json.JSONDecodeError):
        return {}


class RunLock:
    """The exclusive lock of a run directory (created if missing); a context manager.

    Args:
        run_dir: the run directory.
    """

    def __init__(self, run_dir: str | Path) -> None:
        self.run_dir = Path(run_dir)
        self.path = self.run_dir / LOCK_NAME
        self._fd: int | None = None
        self._made: list[Path] = []  # the folders acquire() made, innermost first

    @property
    def held(self) -> bool:
        """Whether this object holds the lock now."""
        return self._fd is not None

    def acquire(self) -> RunLock:
        """Takes the lock, or raises :class:`RunDirLocked` at once (it never waits)."""
        if self._fd is not None:
            raise RuntimeError(f"this RunLock already holds {self.path}.")
        missing = [d for d in (self.run_dir, *self.run_dir.parents) if not d.exists()]
        self.run_dir.mkdir(parents=True, exist_ok=True)
        self._made = missing
        if fcntl is None:
            self._fd = -1
            return self
        while True:
            fd = os.open(self.path, os.O_RDWR | os.O_CREAT | os.O_CLOEXEC, 0o666)
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                holder = _read_holder(fd)
                os.close(fd)
                raise RunDirLocked(self.run_dir, holder) from None
            except BaseException:
                os.close(fd)
                raise
            # a holder removes the file as it lets go: the file locked must still be the
            # one at the path, or another process may lock a new one beside it
            try:
                same = os.stat(self.path).st_ino == os.fstat(fd).st_ino
            except FileNotFoundError:
                same = False
            if same:
                break
            os.close(fd)
        info = {"pid": os.getpid(), "host": socket.gethostname(),
                "started": time.strftime("%Y-%m-%d %H:%M:%S")}
        data = json.dumps(info).encode()
        os.ftruncate(fd, 0)
        os.pwrite(fd, data, 0)
        self._fd = fd
        return self

    def release(self) -> None:
        """Lets go of the lock (removing the lock file first) and removes the folders
        :meth:`acquire` made that are still empty (a run that stopped before writing)."""
        fd, self._fd = self._fd, None
        if fd is None:
            return
        if fd >= 0:
            try:
                self.path.unlink(missing_ok=True)
            finally:
                os.close(fd)
        made, self._made = self._made, []
        for folder in made:
            try:
                folder.rmdir()  # only if empty
            except OSError:
                break

    def __enter__(self) -> RunLock:
        return self.acquire()

    def __exit__(self, *exc: object) -> None:
        self.release()

    def __del__(self) -> None:  # a lost object must not keep the lock
        if getattr(self, "_fd", None) is not None:
            self.release()


def holds_run_dir(fn: Callable[..., Any]) -> Callable[..., Any]:
    """Decorates ``fn(cfg, ...)`` (``cfg`` with a ``run_dir``) to run while holding that
    directory's :class:`RunLock`: a second caller for the same directory gets
    :class:`RunDirLocked` before ``fn`` starts."""

    @functools.wraps(fn)
    def wrapper(cfg, *args: Any, **kwargs: Any) -> Any:
        with RunLock(cfg.run_dir):
            return fn(cfg, *args, **kwargs)

    return wrapper
