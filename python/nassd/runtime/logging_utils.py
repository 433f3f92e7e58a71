"""Training logs: a CSV file always, TensorBoard when it is installed (written by rank 0 only)."""

from __future__ import annotations

import csv
import warnings
from pathlib import Path
from typing import Optional

from nassd.runtime.atomic import atomic_write, remove_stale_temporaries


class CsvLog:
    """Rows of scalars appended to a CSV file; the columns are fixed by the first row written.

    On resume from step s, rows after s (written after the checkpoint, before the crash) are
    dropped, so the file reads as one uninterrupted run; that rewrite is atomic (a kill during it
    leaves the old file). A log without a header (an empty file) starts afresh, with a warning.
    """

    def __init__(self, path: str | Path, resume_step: Optional[int] = None):
        self.path = Path(path)
        self.columns: Optional[list[str]] = None
        if resume_step is None or not self.path.is_file():
            self.path.unlink(missing_ok=True)
            return
        with open(self.path, newline="") as file:
            reader = csv.DictReader(file)
            self.columns = reader.fieldnames
            if self.columns is None or "step" not in self.columns:
                warnings.warn(f"{self.path} has no header row: starting it afresh", stacklevel=2)
                self.columns = None
                rows = []
            else:
                rows = [row for row in reader if int(row["step"]) <= resume_step]
        if self.columns is None:
            self.path.unlink()
        else:
            self._rewrite(rows)

    def write(self, row: dict) -> None:
        new = self.columns is None
        if new:
            self.columns = list(row)
        with open(self.path, "a", newline="") as file:
            writer = csv.DictWriter(file, self.columns, extrasaction="ignore")
            if new:
                writer.writeheader()
            writer.writerow(row)

    def _rewrite(self, rows: list[dict]) -> None:
        with atomic_write(self.path, "w") as file:
            writer = csv.DictWriter(file, self.columns)
            writer.writeheader()
            writer.writerows(rows)


def read_csv_log(path: str | Path) -> list[dict]:
    """The rows of a :class:`CsvLog` file, numbers as floats."""
    with open(path, newline="") as file:
        return [{k: float(v) for k, v in row.items()} for row in csv.DictReader(file)]


class TrainLogger:
    """CSV (``train_log.csv``) plus TensorBoard (``tensorboard/``) if the package is importable."""

    def __init__(self, out_dir: str | Path, resume_step: Optional[int] = None,
                 tensorboard: bool = True):
        out_dir = Path(out_dir)
        remove_stale_temporaries(out_dir)  # of log rewrites that were killed
        self.csv = CsvLog(out_dir / "train_log.csv", resume_step)
        self.val_csv = CsvLog(out_dir / "val_log.csv", resume_step)
        self.writer = None
        if tensorboard:
            try:
                from torch.utils.tensorboard import SummaryWriter
            except ImportError:  # tensorboard is optional: the CSV logs carry everything
                pass
            else:
                self.writer = SummaryWriter(str(out_dir / "tensorboard"),
                                            purge_step=resume_step + 1 if resume_step else None)

    def log(self, step: int, values: dict[str, float], validation: bool = False) -> None:
        (self.val_csv if validation else self.csv).write({"step": step, **values})
        if self.writer is not None:
            prefix = "val" if validation else "train"
            for key, value in values.items():
                self.writer.add_scalar(f"{prefix}/{key}", value, step)

    def close(self) -> None:
        if self.writer is not None:
            self.writer.close()
