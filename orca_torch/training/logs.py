"""A run's log: one ``log.csv`` table (read by ``protocol`` and ``plot``), written atomically,
plus an optional TorchRL logger (TensorBoard, wandb, MLflow) from
:func:`torchrl.record.loggers.get_logger`.

On resume the rows logged after the checkpoint are dropped: from ``log.csv`` and, for
TensorBoard, by reopening the writer with ``purge_step`` (TensorBoard then hides the later
events). wandb and MLflow keep what they received: after a resume they show the replayed
steps twice.
"""

from __future__ import annotations

import csv
import io
import math
from pathlib import Path
from typing import Any

from orca_torch.training.checkpoint import DamagedFileError, atomic_write_text

__all__ = ["LOG_FIELDS", "RunLogger", "check_log", "check_log_rows", "read_log"]

LOG_FIELDS = [
    "step", "episodes", "wall_s", "reward_method", "success_rate", "cum_success",
    "norm_return", "norm_iqm", "norm_se", "env_return", "train_reward", "train_success",
    "loss_actor", "loss_qvalue", "alpha", "exploration_std", "q_abs", "q_abs_max",
    "reward_scale", "disc_accuracy", "reward_ms_per_episode", "update_ms", "device_memory_mb",
]


#: the columns that measure the machine, not the run (a resumed run differs only there)
MACHINE_FIELDS = ("wall_s", "reward_ms_per_episode", "update_ms", "device_memory_mb")
#: the columns that hold text; every other column is a number or empty
_TEXT_FIELDS = {"reward_method"}
_LOG_FIX = ("Restore a good copy of it, or start the run afresh (train --overwrite; in a sweep, "
            "delete the run's directory to redo it).")


def read_log(path: str | Path, *, fix: str = _LOG_FIX) -> list[dict[str, str]]:
    """The rows of a ``log.csv``, checked: a damaged log is a
    :class:`~orca_torch.training.checkpoint.DamagedFileError` naming the file and ending with
    ``fix``, never an empty table or a cut number.

    Checked: the file is text and not empty; it ends with a line end (a file cut inside a
    line, in the header or in a number, does not); the header is a set of
    :data:`LOG_FIELDS` (an earlier version may have logged fewer) holding ``step``; every
    row has a value per column; ``step`` is an integer and every other column but the text
    ones is empty or a number.
    """
    path = Path(path)
    try:
        with path.open(newline="", encoding="utf-8") as f:
            text = f.read()
    except FileNotFoundError:
        raise
    except (OSError, UnicodeDecodeError) as err:
        raise DamagedFileError(
            f"cannot read the run log {path} ({type(err).__name__}: {err}). {fix}") from None

    def damaged(why: str) -> DamagedFileError:
        return DamagedFileError(f"the run log {path} is damaged: {why}. {fix}")

    if not text:
        raise damaged("it is empty (not even the header)")
    if not text.endswith("\n"):
        last = text.splitlines()[-1] if text.splitlines() else text
        raise damaged(f"its last line is cut off (no line end after {last[-40:]!r}): the "
                      f"file was truncated")
    try:
        lines = [row for row in csv.reader(io.StringIO(text, newline="")) if row]
    except csv.Error as err:
        raise damaged(f"not a CSV table ({err})") from None
    if not lines:
        raise damaged("it holds no header")
    header = lines[0]
    unknown = [c for c in header if c not in LOG_FIELDS]
    if unknown or "step" not in header or len(set(header)) != len(header):
        why = (f"unknown columns {unknown}" if unknown else
               "no 'step' column" if "step" not in header else "repeated columns")
        raise damaged(f"its header {','.join(header)[:80]!r} is not a log's ({why})")
    rows = []
    for number, values in enumerate(lines[1:], start=2):
        if len(values) != len(header):
            raise damaged(f"line {number} has {len(values)} values for {len(header)} columns")
        row = dict(zip(header, values, strict=True))
        for name, value in row.items():
            if name in _TEXT_FIELDS or (value == "" and name != "step"):
                continue
            try:
                x = float(value)
            except ValueError:
                raise damaged(f"line {number}: {name} is {value!r}, not a number") from None
            if name == "step" and not (math.isfinite(x) and x == int(x)):
                raise damaged(f"line {number}: step is {value!r}, not a whole number")
        rows.append(row)
    return rows


def _as_logged(row: dict[str, Any]) -> dict[str, str]:
    """A row as ``log.csv`` holds it once read back (every value as its CSV text)."""
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=LOG_FIELDS, extrasaction="ignore")
    w.writeheader()
    w.writerow({k: row.get(k, "") for k in LOG_FIELDS})
    return next(csv.DictReader(io.StringIO(buf.getvalue())))


def check_log_rows(path: Path, rows: list[dict[str, str]], step: int, *,
                   last_logged: int | None = None, last_row: dict[str, Any] | None = None,
                   exists: bool = True) -> None:
    """Checks the rows of a run's log up to a checkpoint's ``step`` against that checkpoint:
    their last one is its last evaluation (at ``last_logged``, or ``last_row["step"]``),
    holding the values of ``last_row`` when given, and with ``last_row == {}`` (no
    evaluation before the checkpoint) there is none. Otherwise the log lost rows (a
    truncated, deleted or older copy) or is another run's: a :class:`DamagedFileError`
    naming it, never a log rewritten without them or continued from another run's."""
    if last_row is not None and last_logged is None and last_row:
        last_logged = int(float(last_row["step"]))
    end = int(float(rows[-1]["step"])) if rows else None
    if last_logged is None:
        if last_row is not None and rows:
            raise DamagedFileError(
                f"the run log {path} holds rows up to step {end}, but the checkpoint (step "
                f"{step}) was written before any evaluation: the log of another run, or a "
                f"checkpoint of another run. {_LOG_FIX}"
            )
        return
    if end != int(last_logged):
        what = ("is missing" if not exists else
                "holds no row" if not rows else f"ends at step {end}")
        raise DamagedFileError(
            f"the run log {path} {what}, but the checkpoint's last evaluation was logged at "
            f"step {int(last_logged)}: rows were lost (a truncated, deleted or older copy). "
            f"{_LOG_FIX}"
        )
    if last_row:
        want = _as_logged(last_row)
        wrong = [k for k, v in rows[-1].items() if k in want and v != want[k]]
        if wrong:
            shown = ", ".join(f"{k} {rows[-1][k]!r} there, {want[k]!r} in the checkpoint"
                              for k in wrong[:3])
            raise DamagedFileError(
                f"the run log {path} is not this run's: its row at step {end} is not the "
                f"checkpoint's last evaluation ({shown}): a log of another run, or a "
                f"checkpoint of another run. {_LOG_FIX}"
            )


def check_log(path: str | Path, step: int, last_row: dict[str, Any]) -> None:
    """:func:`check_log_rows` on the log file ``path`` (read and checked by
    :func:`read_log`; a missing log holds no row) against a checkpoint at ``step`` whose
    last evaluation was ``last_row``."""
    path = Path(path)
    exists = path.exists()
    rows = [r for r in read_log(path) if int(float(r["step"])) <= step] if exists else []
    check_log_rows(path, rows, step, last_row=last_row, exists=exists)


class RunLogger:
    """``log.csv`` in ``run_dir`` plus an optional TorchRL logger.

    Args:
        run_dir: the run directory.
        backend: ``"csv"`` (log.csv only), ``"tensorboard"``, ``"wandb"`` or ``"mlflow"``.
        name: the experiment name given to the backend.
    """

    def __init__(self, run_dir: str | Path, backend: str = "csv", name: str = "run") -> None:
        self.run_dir = Path(run_dir)
        self.path = self.run_dir / "log.csv"
        self.rows: list[dict[str, Any]] = read_log(self.path) if self.path.exists() else []
        self.backend = backend
        self.name = name
        self.extra = None
        if backend != "csv":
            from torchrl.record.loggers import get_logger

            log_dir = str(self.run_dir / backend)
            self.extra = get_logger(backend, logger_name=log_dir, experiment_name=name)

    def truncate(self, step: int, last_logged: int | None = None,
                 last_row: dict[str, Any] | None = None) -> None:
        """Drops the rows logged after ``step`` (written after the checkpoint a resume uses).

        Args:
            step: the checkpoint's step.
            last_logged: the step of the last row logged before that checkpoint (its last
                evaluation), when known: a log that does not reach it lost rows (a truncated
                or older copy) and is a ``DamagedFileError``, not rewritten without them.
            last_row: that row itself, as the checkpoint holds it (``{}``: the checkpoint
                came before any evaluation); see :func:`check_log_rows`.
        """
        rows = [r for r in self.rows if int(float(r["step"])) <= step]
        if last_row is not None or last_logged is not None:
            check_log_rows(self.path, rows, step, last_logged=last_logged, last_row=last_row,
                           exists=self.path.exists())
        self.rows = rows
        self._flush()
        if self.backend == "tensorboard" and self.extra is not None:
            from torch.utils.tensorboard import SummaryWriter

            log_dir = self.extra.experiment.log_dir
            self.extra.experiment.close()
            self.extra.experiment = SummaryWriter(log_dir=log_dir, purge_step=step + 1)

    def write(self, row: dict[str, Any]) -> None:
        """Appends ``row`` (unknown keys are ignored by the CSV, kept by the backend)."""
        self.rows.append({k: row.get(k, "") for k in LOG_FIELDS})
        self._flush()
        if self.extra is not None:
            for key, value in row.items():
                if key != "step" and isinstance(value, (int, float)) and math.isfinite(value):
                    self.extra.log_scalar(key, float(value), step=int(row["step"]))

    def _flush(self) -> None:
        buf = io.StringIO()
        w = csv.DictWriter(buf, fieldnames=LOG_FIELDS, extrasaction="ignore")
        w.writeheader()
        w.writerows(self.rows)
        atomic_write_text(self.path, buf.getvalue())

    def close(self) -> None:
        exp = getattr(self.extra, "experiment", None)
        if exp is not None and hasattr(exp, "close"):
            exp.close()
