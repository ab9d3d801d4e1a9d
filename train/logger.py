"""Metrics output of a run: `metrics.csv` plus TensorBoard events if available."""

from __future__ import annotations

import csv
import math
import os

LEAD_COLUMNS = ("update", "env_steps", "wall_s", "steps_per_s")


class MetricsLogger:
    """Appends one row per log interval to `<out_dir>/metrics.csv`.

    On resume, rows after the resumed update are dropped first (they belong to the
    part of the old run that the checkpoint does not cover).

    Args:
        out_dir: run folder.
        resume_update: update index the run continues from (None: new file).
        tensorboard: also write TensorBoard events when tensorboardX imports.
    """

    def __init__(self, out_dir: str, resume_update: int | None = None, tensorboard: bool = True):
        os.makedirs(out_dir, exist_ok=True)
        self.path = os.path.join(out_dir, "metrics.csv")
        self.columns: list[str] | None = None
        self.rows: list[dict[str, float]] = []
        if resume_update is not None and os.path.exists(self.path):
            self._truncate(resume_update)
        elif os.path.exists(self.path):
            os.remove(self.path)
        self.tb = None
        if tensorboard:
            try:
                from tensorboardX import SummaryWriter

                self.tb = SummaryWriter(os.path.join(out_dir, "tb"))
            except ImportError:
                self.tb = None

    def _truncate(self, resume_update: int) -> None:
        with open(self.path, newline="") as f:
            reader = csv.DictReader(f)
            self.columns = list(reader.fieldnames or [])
            kept = [r for r in reader if int(float(r["update"])) <= resume_update]
        self.rows = [{k: float(v) for k, v in r.items()} for r in kept]
        with open(self.path, "w", newline="") as f:
            writer = csv.DictWriter(f, fieldnames=self.columns)
            writer.writeheader()
            writer.writerows(kept)

    def write(self, row: dict[str, float]) -> None:
        """Appends a row (its columns are fixed by the first row of the file)."""
        if self.columns is None:
            rest = sorted(k for k in row if k not in LEAD_COLUMNS)
            self.columns = [*LEAD_COLUMNS, *rest]
            with open(self.path, "w", newline="") as f:
                csv.DictWriter(f, fieldnames=self.columns).writeheader()
        with open(self.path, "a", newline="") as f:
            writer = csv.DictWriter(f, fieldnames=self.columns, extrasaction="ignore")
            writer.writerow({k: repr(float(row.get(k, math.nan))) for k in self.columns})
        self.rows.append(dict(row))
        if self.tb is not None:
            step = int(row["env_steps"])
            for k, v in row.items():
                if k not in ("update", "env_steps") and not math.isnan(v):
                    self.tb.add_scalar(k, v, step)

    def close(self) -> None:
        """Flushes TensorBoard."""
        if self.tb is not None:
            self.tb.close()


def read_metrics(path: str) -> list[dict[str, float]]:
    """Reads a metrics.csv (a file or a run folder) into a list of float dicts."""
    if os.path.isdir(path):
        path = os.path.join(path, "metrics.csv")
    with open(path, newline="") as f:
        return [{k: float(v) for k, v in r.items()} for r in csv.DictReader(f)]
