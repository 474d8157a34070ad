"""Which worker this process is (named from the SLURM array task, so a requeued task finds its folder), and
the heartbeat file a worker keeps fresh while its trial runs."""

from __future__ import annotations

import os
import socket
import sys
import threading
from pathlib import Path

from kdfplus_pl.utils import slurm_job


def worker_id() -> str:
    if os.environ.get("KDFPLUS_WORKER_ID"):
        return os.environ["KDFPLUS_WORKER_ID"]
    job = slurm_job()
    return f"slurm-{job}" if job else f"{socket.gethostname()}-{os.getpid()}"


class Heartbeat:
    """Touches a file every ``period`` seconds while a trial runs (what ``reap`` reads)."""

    def __init__(self, path: Path, period: float = 30.0):
        self.path, self.period = path, period
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._beat, daemon=True)

    def _beat(self) -> None:
        failing = False
        while not self._stop.is_set():
            try:
                self.path.parent.mkdir(parents=True, exist_ok=True)
                self.path.touch()
                failing = False
            except OSError as exc:
                # A shared file system's hiccup (stale NFS handle, quota) must not end the beat: reap would
                # then fail a live trial. Say so once per outage and try again next period.
                if not failing:
                    print(
                        f"[kdfplus-sweep] heartbeat {self.path}: {exc}; retrying every {self.period:g} s",
                        file=sys.stderr,
                        flush=True,
                    )
                failing = True
            self._stop.wait(self.period)

    def __enter__(self):
        self._thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self._stop.set()
        self._thread.join(timeout=5)
