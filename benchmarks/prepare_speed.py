"""Preparation rate of a MulRan-sized sequence: raw Ouster-format scans -> a domain store.

    python benchmarks/prepare_speed.py [--scans 2000 --points 60000 --workers 1 2]

Writes ``--scans`` float32 x, y, z, intensity scans of ``--points`` points each (a ground
plane, walls and poles, each scan a rotated and jittered copy of one of 20 base scans) in
MulRan's official layout under a temp dir, with a global_pose.csv. Then it prepares them
(0.1-80 m, ground removal, <= 25 m, voxel downsampling to 4096 points, normalisation) once
per worker count and prints scans/s and the ratio to one worker. The outputs must be equal
whatever the worker count; the script exits 1 if they are not.
"""

from __future__ import annotations

import argparse
import math
import shutil
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from kdfplus_pl.data.prepare import prepare_domain


def base_scan(rng: np.random.Generator, n: int) -> np.ndarray:
    """An Ouster-like scan: half ground (out to 80 m, denser near), half walls and poles."""
    n_ground = n // 2
    r = 80 * rng.uniform(0, 1, n_ground) ** 2 + 1
    a = rng.uniform(0, 2 * math.pi, n_ground)
    ground = np.column_stack([r * np.cos(a), r * np.sin(a), rng.normal(-1.8, 0.03, n_ground)])
    parts = [ground]
    left = n - n_ground
    for _ in range(12):
        k = left // 12
        c, length, yaw = rng.uniform(-40, 40, 2), rng.uniform(5, 30), rng.uniform(0, math.pi)
        s = rng.uniform(-length / 2, length / 2, k)
        parts.append(np.column_stack([c[0] + s * math.cos(yaw), c[1] + s * math.sin(yaw), rng.uniform(-1.8, 8, k)]))
    pts = np.concatenate(parts)[:n]
    if len(pts) < n:
        pts = np.concatenate([pts, pts[: n - len(pts)]])
    return np.column_stack([pts, rng.uniform(0, 1000, n)]).astype("<f4")


def write_sequence(root: Path, scans: int, points: int) -> None:
    d = root / "DCC01"
    (d / "Ouster").mkdir(parents=True)
    rng = np.random.default_rng(0)
    bases = [base_scan(rng, points) for _ in range(20)]
    t0 = 1_567_000_000_000_000_000
    lines = []
    for i in range(scans):
        yaw = rng.uniform(0, 2 * math.pi)
        c, s = math.cos(yaw), math.sin(yaw)
        pts = bases[i % 20].copy()
        pts[:, :2] = pts[:, :2] @ np.array([[c, -s], [s, c]], np.float32).T
        pts[:, :3] += rng.normal(0, 0.02, (points, 3)).astype(np.float32)
        ts = t0 + i * 100_000_000
        pts.tofile(d / "Ouster" / f"{ts}.bin")
        x, y = 200 * math.cos(i / 300), 200 * math.sin(i / 300)
        lines.append(f"{ts},1,0,0,{x:.3f},0,1,0,{y:.3f},0,0,1,0")
    (d / "global_pose.csv").write_text("\n".join(lines) + "\n")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scans", type=int, default=2000)
    ap.add_argument("--points", type=int, default=60000)
    ap.add_argument("--workers", type=int, nargs="+", default=[1, 2])
    args = ap.parse_args()
    tmp = Path(tempfile.mkdtemp(prefix="kdfplus-prepare-bench-"))
    try:
        t = time.perf_counter()
        write_sequence(tmp / "MulRan", args.scans, args.points)
        print(f"wrote {args.scans} scans of {args.points} points in {time.perf_counter() - t:.1f} s")
        rates, clouds = {}, {}
        for w in args.workers:
            dom = {
                "name": "dcc_bench",
                "thresholds": {"train_positive": 10, "train_negative": 20, "test": 10},
                "preprocess": {"ground_range": 80, "max_range": 25},
                "source": {
                    "kind": "mulran",
                    "root": str(tmp),
                    "environment": "DCC",
                    "train_sequences": ["01"],
                    "test_sequences": ["01"],
                    "exclusion_s": 0.0,
                    "workers": w,
                },
            }
            t = time.perf_counter()
            try:
                store = prepare_domain(dom, {"root": str(tmp / f"stores-{w}"), "preprocess": {"num_points": 4096}})
            except Exception as exc:  # the toy trajectory may have no revisit; the rate is what is measured
                print(f"workers={w}: {type(exc).__name__}: {exc}")
                return 1
            dt = time.perf_counter() - t
            rates[w] = args.scans / dt
            clouds[w] = np.asarray(store.clouds)
            print(f"workers={w}: {dt:.1f} s, {rates[w]:.1f} scans/s")
        base = args.workers[0]
        for w in args.workers[1:]:
            same = np.array_equal(clouds[w], clouds[base])
            print(f"ratio workers={w} / workers={base}: {rates[w] / rates[base]:.2f}x; identical output: {same}")
            if not same:
                return 1
        return 0
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    sys.exit(main())
