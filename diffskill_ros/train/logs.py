"""Run logging: a CSV of every logged scalar, plus TensorBoard when installed."""

from __future__ import annotations

import csv
import os
from pathlib import Path
from typing import Mapping

CSV_NAME = "log.csv"
CSV_FIELDS = ("stage", "epoch", "split", "name", "value")


class RunLogger:
    """Append (stage, epoch, split, name, value) rows to ``run_dir/log.csv`` (and TensorBoard).

    Args:
        run_dir: the run directory.
        tensorboard: write ``run_dir/tb`` events if ``torch.utils.tensorboard`` imports.
    """

    def __init__(self, run_dir: str | os.PathLike, tensorboard: bool = True) -> None:
        self.path = Path(run_dir) / CSV_NAME
        new = not self.path.exists()
        self._f = open(self.path, "a", newline="")
        self._w = csv.writer(self._f)
        if new:
            self._w.writerow(CSV_FIELDS)
        self.tb = None
        if tensorboard:
            try:
                from torch.utils.tensorboard import SummaryWriter
                self.tb = SummaryWriter(str(Path(run_dir) / "tb"))
            except ImportError:
                self.tb = None

    def log(self, stage: str, epoch: int, split: str, values: Mapping[str, float]) -> None:
        """Log scalars of one epoch."""
        for name, v in values.items():
            self._w.writerow((stage, epoch, split, name, f"{float(v):.6g}"))
            if self.tb is not None:
                self.tb.add_scalar(f"{stage}/{split}/{name}", float(v), epoch)
        self._f.flush()

    def close(self) -> None:
        """Flush and close."""
        self._f.close()
        if self.tb is not None:
            self.tb.close()


def read_log(path: str | os.PathLike) -> list[dict[str, str]]:
    """Rows of a ``log.csv``."""
    with open(path, newline="") as f:
        return list(csv.DictReader(f))
