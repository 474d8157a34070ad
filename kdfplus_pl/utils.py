"""Small file helpers: atomic writes so an interrupted run never leaves a half file."""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

from kdfplus_pl.faults import fault_point


def process_rank() -> int:
    """This process's global DDP rank from the launcher's environment (Lightning's RANK / LOCAL_RANK,
    srun's SLURM_PROCID), known before any Trainer exists; 0 for a single process."""
    for key in ("RANK", "SLURM_PROCID", "LOCAL_RANK"):
        if os.environ.get(key):
            return int(os.environ[key])
    return 0


def _atomic(path: Path, write, fault: bool = True) -> None:
    """Write through ``write(f)`` into a temp file beside ``path``, fsync it, rename it into place.

    ``fault``: pass the ``checkpoint_write`` fault point between the fsync and the rename."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            write(f)
            f.flush()
            os.fsync(f.fileno())
        if fault:
            fault_point("checkpoint_write")
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def atomic_write_text(path: Path, text: str) -> None:
    _atomic(path, lambda f: f.write(text.encode()))


def atomic_write_bytes(path: Path, data: bytes, fault: bool = True) -> None:
    _atomic(path, lambda f: f.write(data), fault=fault)
