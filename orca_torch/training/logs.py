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

from orca_torch.training.checkpoint import atomic_write_text

__all__ = ["LOG_FIELDS", "RunLogger", "read_log"]

LOG_FIELDS = [
    "step", "episodes", "wall_s", "reward_method", "success_rate", "cum_success",
    "norm_return", "norm_iqm", "norm_se", "env_return", "train_reward", "train_success",
    "loss_actor", "loss_qvalue", "alpha", "exploration_std", "q_abs", "q_abs_max",
    "reward_scale", "disc_accuracy",
]


def read_log(path: str | Path) -> list[dict[str, str]]:
    """The rows of a ``log.csv``; a clear error when it is unreadable."""
    path = Path(path)
    try:
        with path.open(newline="") as f:
            return list(csv.DictReader(f))
    except (OSError, csv.Error, UnicodeDecodeError) as err:
        raise ValueError(f"cannot read the run log {path}: {err}") from None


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

    def truncate(self, step: int) -> None:
        """Drops the rows logged after ``step`` (written after the checkpoint a resume uses)."""
        self.rows = [r for r in self.rows if int(float(r["step"])) <= step]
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
