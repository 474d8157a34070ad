"""Picture of one simulated scan per domain, top-down and side views (docs/benchmark.md).

    .venv/bin/python tools/benchmark_scans_figure.py docs/figures/benchmark_scans.png [--preset default] [--scan 40]

Draws the raw returns (before preprocessing, in metres, vehicle frame) of the
domains of the 4-step protocol, coloured by height, so a reader sees how the
worlds and sensors differ.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

# The protocol's four domains: (title, world, sensor, seed) as in conf/domain/synthetic_*.yaml.
DOMAINS = [
    ("Oxford-like: urban blocks, push-broom SICK", "urban_blocks", "sick", 101),
    ("DCC-like: campus, Ouster OS1-64", "campus", "ouster64", 202),
    ("Riverside-like: river and vegetation, Ouster OS1-64", "riverside", "ouster64", 303),
    ("In-house-like: suburb, Velodyne-32", "suburb", "velodyne32", 404),
]


def raw_scan(
    world_name: str, sensor: str, seed: int, preset: str, scan: int, traversal: int = 0, max_range: float = 25.0
) -> np.ndarray:
    from kdfplus_pl.data.sources.synthetic import SyntheticSource

    src = SyntheticSource(world_name, sensor, preset=preset, seed=seed)
    world = src.world()
    traj = src.trajectory(world, traversal)
    scene = world.scene(seed, traversal, float(src.sizes["scene_change"]))
    pts = src.simulate(world, scene, traj, scan, src.scan_rng(traversal, scan), max_range)
    return pts[np.linalg.norm(pts[:, :2], axis=1) <= max_range]


def draw(out: Path, preset: str = "default", scan: int = 40) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(2, len(DOMAINS), figsize=(4.2 * len(DOMAINS), 7.5), gridspec_kw={"height_ratios": [3, 1]})
    for col, (title, world_name, sensor, seed) in enumerate(DOMAINS):
        p = raw_scan(world_name, sensor, seed, preset, scan)
        top, side = axes[0, col], axes[1, col]
        top.scatter(p[:, 0], p[:, 1], c=p[:, 2], s=0.3, cmap="viridis", vmin=-2, vmax=8, rasterized=True)
        top.set_aspect("equal")
        top.set_xlim(-25, 25)
        top.set_ylim(-25, 25)
        top.set_title(f"{title}\n{len(p)} returns within 25 m", fontsize=9)
        top.set_xlabel("x forward (m)")
        top.set_ylabel("y left (m)")
        side.scatter(p[:, 0], p[:, 2], c=p[:, 2], s=0.3, cmap="viridis", vmin=-2, vmax=8, rasterized=True)
        side.set_xlim(-25, 25)
        side.set_ylim(-3, 15)
        side.set_xlabel("x forward (m)")
        side.set_ylabel("z (m)")
    fig.tight_layout()
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=80)
    plt.close(fig)
    return out


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("out", type=Path)
    ap.add_argument("--preset", default="default")
    ap.add_argument("--scan", type=int, default=40)
    args = ap.parse_args(argv)
    print(draw(args.out, args.preset, args.scan))


if __name__ == "__main__":
    main()
