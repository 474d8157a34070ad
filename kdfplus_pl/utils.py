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


def slurm_job() -> str | None:
    """This process's SLURM job: ``<array job>_<task>`` for an array task, else the job id; None outside
    SLURM. It is unchanged when SLURM requeues the job (run folders, sweep workers and requeues use it)."""
    array = os.environ.get("SLURM_ARRAY_JOB_ID")
    if array:
        return f"{array}_{os.environ.get('SLURM_ARRAY_TASK_ID', '0')}"
    return os.environ.get("SLURM_JOB_ID") or None


def _umask() -> int:
    """The process's umask (reading it means setting it: put it straight back)."""
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


def _fsync_dir(folder: Path) -> None:
    """Persist a rename in ``folder`` (POSIX); best effort where a folder cannot be opened."""
    try:
        fd = os.open(folder, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def _atomic(path: Path, write, fault: bool = True) -> None:
    """The one atomic writer: ``write(f)`` into a temp file beside ``path``, fsync, rename, fsync the folder.

    A reader (or a crash) sees the old file or the new one, never half of one. The file gets the mode
    a plain ``open`` would give it (0666 less the umask; ``mkstemp`` alone makes 0600, which locks out a
    group reading runs on a shared file system). ``fault``: pass the ``checkpoint_write`` fault point
    between the fsync and the rename."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            write(f)
            f.flush()
            os.fsync(f.fileno())
        os.chmod(tmp, 0o666 & ~_umask())
        if fault:
            fault_point("checkpoint_write")
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
    _fsync_dir(path.parent)


def atomic_write(path: Path, write, fault: bool = False) -> None:
    """Write a file atomically through ``write(f)`` (a binary file object): see :func:`_atomic`."""
    _atomic(path, write, fault=fault)


def atomic_write_text(path: Path, text: str) -> None:
    _atomic(path, lambda f: f.write(text.encode()))


def atomic_write_bytes(path: Path, data: bytes, fault: bool = True) -> None:
    _atomic(path, lambda f: f.write(data), fault=fault)
