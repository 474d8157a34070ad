"""Read and preprocess a list of scan files into one cloud array: in parallel, with a progress bar, resumable.

Every real source (PointNetVLAD folders, MulRan, KITTI, legacy pickles) ends
here. The files are cut into chunks of ``CHUNK`` scans; each finished chunk is
saved under the store's work folder (``<store>.partial/``) with a name that
hashes its file list, reader and preprocessing, so a killed preparation picks
up the finished chunks on the next run and a changed config never reuses a
stale one. Each scan draws from its own generator seeded by (seed, its
relative path), so the output does not depend on the worker count, the chunk
size or which chunks were resumed.
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import time
import zlib
from concurrent.futures import ProcessPoolExecutor, as_completed
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass
from multiprocessing import get_context
from pathlib import Path

import numpy as np

from kdfplus_pl.data.preprocess import PreprocessConfig, normalise_unit, preprocess_scan
from kdfplus_pl.data.scans import READERS
from kdfplus_pl.errors import DataError
from kdfplus_pl.faults import fault_point

log = logging.getLogger(__name__)

CHUNK = 64  # scans per job: large enough to hide process overhead, small enough to lose little on a kill


@dataclass(frozen=True)
class ScanFile:
    """One scan to read: its absolute path and a stable key (its path relative to the dataset root)."""

    path: str
    key: str


def scan_rng(seed: int, key: str) -> np.random.Generator:
    return np.random.default_rng([int(seed), zlib.crc32(key.encode())])


def _load(reader: str, path: str, num_points: int) -> np.ndarray:
    if reader in ("pointnetvlad", "mulran_npy"):
        return READERS[reader](path, num_points)
    return READERS[reader](path)


def _chunk_job(files: list[ScanFile], reader: str, pre: PreprocessConfig | None, num_points: int,
               seed: int) -> np.ndarray:
    """Read (and preprocess, unless ``pre`` is None: the files are prepared clouds) one chunk of scans."""
    out = np.empty((len(files), num_points, 3), np.float32)
    for k, f in enumerate(files):
        pts = _load(reader, f.path, num_points)
        if pre is None:
            if len(pts) != num_points:
                raise DataError(f"scan {f.path} has {len(pts)} points, expected exactly {num_points} "
                                f"(data.preprocess.num_points): this source's files are already prepared clouds.")
            # Pre-processed MulRan .npy were scaled by 1/1000, not to [-1, 1]: normalise like every other domain.
            out[k] = normalise_unit(pts, f.path) if reader == "mulran_npy" else pts[:, :3]
        else:
            out[k] = preprocess_scan(pts, pre, scan_rng(seed, f.key), source=f.path)
    return out


def _digest(files: list[ScanFile], reader: str, pre: PreprocessConfig | None, num_points: int, seed: int) -> str:
    desc = {"files": [(f.key, f.path) for f in files], "reader": reader, "num_points": num_points,
            "pre": vars(pre) if pre is not None else None, "seed": seed}
    return hashlib.sha256(json.dumps(desc, sort_keys=True, default=str).encode()).hexdigest()[:16]


def save_chunk(path: Path, arr: np.ndarray) -> None:
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "wb") as f:
        np.save(f, arr, allow_pickle=False)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)  # a chunk file exists whole or not at all


def load_chunk(path: Path, shape: tuple[int, ...]) -> np.ndarray | None:
    try:
        arr = np.load(path, allow_pickle=False)
    except (OSError, ValueError, EOFError):
        return None  # a damaged cache file is simply redone
    return arr if arr.shape == shape and arr.dtype == np.float32 else None


def default_workers(n_files: int) -> int:
    """Processes pay off beyond their start-up (about 1 s each)."""
    return min(os.cpu_count() or 1, 8) if n_files >= 4 * CHUNK else 1


def preprocess_files(
    files: list[ScanFile],
    reader: str,
    pre: PreprocessConfig | None,
    num_points: int,
    *,
    seed: int = 0,
    work_dir: str | Path | None = None,
    workers: int | None = None,
    desc: str = "preparing scans",
) -> np.ndarray:
    """(len(files), num_points, 3) float32 clouds, chunk by chunk, reusing chunks saved in ``work_dir``."""
    from tqdm.auto import tqdm

    if not files:
        raise DataError(f"{desc}: no scan files to prepare. Fix: check the data root and the sequence / run names.")
    t0 = time.perf_counter()
    chunks = [files[a:a + CHUNK] for a in range(0, len(files), CHUNK)]
    out = np.empty((len(files), num_points, 3), np.float32)
    work = Path(work_dir) if work_dir is not None else None
    if work is not None:
        work.mkdir(parents=True, exist_ok=True)
    paths = [work / f"chunk-{k:05d}-{_digest(c, reader, pre, num_points, seed)}.npy" if work else None
             for k, c in enumerate(chunks)]
    todo, reused = [], 0
    for k, c in enumerate(chunks):
        arr = load_chunk(paths[k], (len(c), num_points, 3)) if paths[k] is not None and paths[k].exists() else None
        if arr is None:
            todo.append(k)
        else:
            out[k * CHUNK:k * CHUNK + len(c)] = arr
            reused += len(c)
    bar = tqdm(total=len(files), initial=reused, desc=desc, unit="scan", leave=False)

    def keep(k: int, arr: np.ndarray) -> None:
        out[k * CHUNK:k * CHUNK + len(arr)] = arr
        if paths[k] is not None:
            save_chunk(paths[k], arr)
        bar.update(len(arr))
        fault_point("prepare_chunk")

    n_workers = default_workers(len(todo) * CHUNK) if workers is None else max(int(workers), 1)
    done: set[int] = set()
    if n_workers > 1 and len(todo) > 1:
        try:
            # spawn, not fork: the parent may hold torch's thread pools, which do not survive a fork.
            with ProcessPoolExecutor(min(n_workers, len(todo)), mp_context=get_context("spawn")) as pool:
                futures = {pool.submit(_chunk_job, chunks[k], reader, pre, num_points, seed): k for k in todo}
                for fut in as_completed(futures):
                    keep(futures[fut], fut.result())
                    done.add(futures[fut])
        except BrokenProcessPool:
            log.warning("%s: worker processes failed; preparing the remaining scans in this process (guard a "
                        "script's top level with `if __name__ == \"__main__\":` to use workers)", desc)
    for k in todo:
        if k not in done:
            keep(k, _chunk_job(chunks[k], reader, pre, num_points, seed))
    bar.close()
    elapsed = time.perf_counter() - t0
    made = len(files) - reused
    msg = (f"{desc}: {len(files)} scans ({reused} resumed) in {elapsed:.1f} s, "
           f"{made / max(elapsed, 1e-9):.1f} scans/s with {n_workers} process(es)")
    tqdm.write(msg)
    log.info(msg)
    return out
