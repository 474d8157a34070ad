"""Loggers that survive a resume.

Lightning's CSVLogger deletes an existing ``metrics.csv`` when it starts, so a
resumed protocol would lose the curves of the domains it skips. The logger
here appends instead, keeping the rows up to the step the run resumes from
(later rows belong to work that is being redone).
"""

from __future__ import annotations

import csv
import os

from lightning.pytorch.loggers import CSVLogger
from lightning.pytorch.loggers.csv_logs import ExperimentWriter


class _AppendingWriter(ExperimentWriter):
    def __init__(self, log_dir: str, keep_until_step: int | None):
        self._keep_until_step = keep_until_step
        super().__init__(log_dir=log_dir)

    def _check_log_dir_exists(self) -> None:
        path = self.metrics_file_path
        if not os.path.isfile(path):
            return
        with open(path, newline="") as f:
            reader = csv.DictReader(f)
            header = list(reader.fieldnames or [])
            rows = [r for r in reader if self._keep_until_step is not None and r.get("step") not in (None, "")
                    and int(float(r["step"])) <= self._keep_until_step]
        if not rows:
            os.remove(path)
            return
        self.metrics_keys = sorted(header)
        with open(path, "w", newline="") as f:
            writer = csv.DictWriter(f, fieldnames=self.metrics_keys)
            writer.writeheader()
            writer.writerows(rows)


class ResumableCSVLogger(CSVLogger):
    """A CSVLogger whose file continues across protocol resumes (see the module docstring)."""

    def __init__(self, *args, keep_until_step: int | None = None, **kwargs):
        super().__init__(*args, **kwargs)
        self._keep_until_step = keep_until_step

    @property
    def experiment(self) -> ExperimentWriter:
        if self._experiment is None:
            os.makedirs(self.root_dir, exist_ok=True)
            self._experiment = _AppendingWriter(self.log_dir, self._keep_until_step)
        return self._experiment
