"""Write few-run miniatures of the public dataset layouts into a temp dir (PointNetVLAD, MulRan, KITTI).

The files are in the real formats (float64 4096-point-style submaps with location CSVs; float32
x, y, z, intensity scans with nanosecond names and pose CSVs; KITTI velodyne + poses), only fewer
and smaller, so the real sources read them exactly as they would read a download.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

T0_NS = 1_567_000_000_000_000_000  # MulRan-like nanosecond timestamps


def write_pnv_run(
    run_dir: Path,
    folder: str,
    csv_name: str,
    positions: np.ndarray,
    points: int,
    seed: int,
    t0: int = 1_400_000_000_000_000,
) -> list[str]:
    """One run's submaps (float64 x, y, z in [-1, 1]) and its timestamp,northing,easting CSV."""
    (run_dir / folder).mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(seed)
    stamps = []
    lines = ["timestamp,northing,easting"]
    for i, (n, e) in enumerate(positions):
        ts = str(t0 + 1_000_000 * i)
        stamps.append(ts)
        rng.uniform(-1, 1, (points, 3)).astype("<f8").tofile(run_dir / folder / f"{ts}.bin")
        lines.append(f"{ts},{n:.6f},{e:.6f}")
    (run_dir / csv_name).write_text("\n".join(lines) + "\n")
    return stamps


def pnv_route(n: int, offset: float, origin=(5_735_000.0, 620_000.0), step: float = 8.0) -> np.ndarray:
    """A straight east-going route of n places, `step` m apart, shifted `offset` m north (UTM-sized)."""
    return np.column_stack([np.full(n, origin[0] + offset), origin[1] + step * np.arange(n)])


def write_pnv_benchmark(root: Path, runs: int = 3, places: int = 12, points: int = 64, layout: str = "oxford") -> dict:
    """A PointNetVLAD-format folder of ``runs`` runs driving one route; returns its settings.

    ``oxford``: pointcloud_20m_10overlap / pointcloud_20m with locations CSVs; ``inhouse``: the
    25 m folders and centroid CSVs, runs named business_run1.., residential_run1...
    """
    names = {
        "oxford": (
            "pointcloud_20m_10overlap",
            "pointcloud_locations_20m_10overlap.csv",
            "pointcloud_20m",
            "pointcloud_locations_20m.csv",
        ),
        "inhouse": (
            "pointcloud_25m_10",
            "pointcloud_centroids_10.csv",
            "pointcloud_25m_25",
            "pointcloud_centroids_25.csv",
        ),
    }[layout]
    run_names = (
        [f"2014-05-{12 + r:02d}-13-59-30" for r in range(runs)]
        if layout == "oxford"
        else [f"{region}_run{r + 1}" for region in ("business", "residential", "university") for r in range(runs)]
    )
    info = {
        "runs": run_names,
        "train_folder": names[0],
        "train_csv": names[1],
        "test_folder": names[2],
        "test_csv": names[3],
    }
    for k, run in enumerate(run_names):
        rng = np.random.default_rng(k)
        pos = pnv_route(places, offset=rng.normal(0, 1.0)) + rng.normal(0, 0.5, (places, 2))
        write_pnv_run(root / run, names[0], names[1], pos, points, seed=100 + k)
        write_pnv_run(root / run, names[2], names[3], pos[::2] + 1.0, points, seed=200 + k)
    # one test region around the route's middle (the 12-place route spans 88 m east)
    info["test_regions"] = [[5_735_000.0, 620_000.0 + 8.0 * (places // 2)]]
    info["region_half_width"] = 20.0
    return info


def toy_scan(rng: np.random.Generator, n_ground: int = 1500, n_wall: int = 1500) -> np.ndarray:
    """A LiDAR-like scan in metres: a ground plane plus a few walls and a pole, with intensity."""
    ang = rng.uniform(0, 2 * math.pi, n_ground)
    r = np.sqrt(rng.uniform(1, 30**2, n_ground))
    ground = np.column_stack([r * np.cos(ang), r * np.sin(ang), rng.normal(-1.8, 0.02, n_ground)])
    walls = []
    for _ in range(4):
        c, length, yaw = rng.uniform(-15, 15, 2), rng.uniform(4, 12), rng.uniform(0, math.pi)
        s = rng.uniform(-length / 2, length / 2, n_wall // 4)
        walls.append(
            np.column_stack([c[0] + s * math.cos(yaw), c[1] + s * math.sin(yaw), rng.uniform(-1.8, 3.0, n_wall // 4)])
        )
    pts = np.concatenate([ground, *walls])
    return np.column_stack([pts, rng.uniform(0, 255, len(pts))]).astype("<f4")


def loop_positions(n: int, laps_frames: int, radius: float = 60.0) -> np.ndarray:
    """Positions of n frames driving a circle once every ``laps_frames`` frames (revisits after a lap)."""
    a = 2 * math.pi * np.arange(n) / laps_frames
    return np.column_stack([radius * np.cos(a), radius * np.sin(a)])


def pose_rows(pos: np.ndarray) -> np.ndarray:
    """3x4 row-major poses (identity rotation) with translation x, y = pos, z = 0 -> (n, 12)."""
    rows = np.tile(np.eye(3, 4).reshape(-1), (len(pos), 1))
    rows[:, 3], rows[:, 7] = pos[:, 0], pos[:, 1]
    return rows


def write_mulran(
    root: Path,
    env: str = "DCC",
    sequences=("01", "02", "03"),
    frames: int = 40,
    period_s: float = 5.0,
    layout: str = "official",
    seed: int = 0,
) -> dict[str, np.ndarray]:
    """MulRan sequences of ``frames`` scans, ``period_s`` apart, driving a loop twice (revisits after 90 s).

    official: <root>/<env><seq>/Ouster/<ns>.bin + global_pose.csv (poses 5 ms off the scan times,
    plus unrelated rows in between); incloud: <root>/<env>/<env>_<seq>/Ouster + scan_poses.csv
    (one row per scan). Returns each sequence's true positions.
    """
    out = {}
    for q, seq in enumerate(sequences):
        d = root / f"{env}{seq}" if layout == "official" else root / env / f"{env}_{seq}"
        (d / "Ouster").mkdir(parents=True, exist_ok=True)
        rng = np.random.default_rng([seed, q])
        pos = loop_positions(frames, laps_frames=frames // 2) + rng.normal(0, 0.3, (frames, 2))
        stamps = T0_NS + q * 10**12 + (np.arange(frames) * period_s * 1e9).astype(np.int64)
        for ts in stamps:
            toy_scan(rng).tofile(d / "Ouster" / f"{ts}.bin")
        rows = pose_rows(pos)
        if layout == "official":
            t_pose = np.concatenate([stamps + 5_000_000, stamps + int(period_s * 0.5e9)])
            rows = np.concatenate([rows, pose_rows(pos + 1000.0)])  # mid-interval rows far away: never nearest
            order = np.argsort(t_pose)
            table = np.column_stack([t_pose[order].astype(np.float64), rows[order]])
            lines = [f"{int(r[0])}," + ",".join(f"{v:.6f}" for v in r[1:]) for r in table]
            (d / "global_pose.csv").write_text("\n".join(lines) + "\n")
        else:
            lines = [f"{int(t)}," + ",".join(f"{v:.6f}" for v in r) for t, r in zip(stamps, rows)]
            (d / "scan_poses.csv").write_text("\n".join(lines) + "\n")
        out[seq] = pos
    return out


def write_kitti(root: Path, sequences=("00", "05"), frames: int = 40, seed: int = 0, times: bool = True) -> dict:
    """KITTI odometry layout: sequences/<seq>/velodyne/<frame>.bin, poses/<seq>.txt (camera frame:
    the ground plane is x and z), sequences/<seq>/times.txt at 0.2 Hz so a lap takes 100 s."""
    (root / "poses").mkdir(parents=True, exist_ok=True)
    out = {}
    for q, seq in enumerate(sequences):
        vel = root / "sequences" / seq / "velodyne"
        vel.mkdir(parents=True, exist_ok=True)
        rng = np.random.default_rng([seed, 7, q])
        pos = loop_positions(frames, laps_frames=frames // 2) + rng.normal(0, 0.3, (frames, 2))
        for i in range(frames):
            toy_scan(rng).tofile(vel / f"{i:06d}.bin")
        rows = np.tile(np.eye(3, 4).reshape(-1), (frames, 1))
        rows[:, 3], rows[:, 7], rows[:, 11] = pos[:, 0], rng.normal(0, 0.1, frames), pos[:, 1]  # y is height
        (root / "poses" / f"{seq}.txt").write_text("\n".join(" ".join(f"{v:.6e}" for v in r) for r in rows) + "\n")
        if times:
            (root / "sequences" / seq / "times.txt").write_text(
                "\n".join(f"{5.0 * i:.6e}" for i in range(frames)) + "\n"
            )
        out[seq] = pos
    return out
