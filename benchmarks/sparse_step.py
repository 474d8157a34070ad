"""Median training-step time (forward, backward, Adam) of MinkLoc3D or CASSPR on the torch sparse engine.

One process prints one figure, so two commits are compared by alternating them (their worktrees on
``PYTHONPATH``), pair by pair, on the same machine:

    for r in 1 2 3; do for p in ../before .; do
        PYTHONPATH=$p OMP_NUM_THREADS=1 python benchmarks/sparse_step.py --batch 32 --points 512
    done; done
"""

from __future__ import annotations

import argparse
import statistics
import time

import torch

from kdfplus_pl.models.casspr import CASSPR
from kdfplus_pl.models.minkloc3d import MinkLoc3D


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--backbone", choices=("minkloc3d", "casspr"), default="minkloc3d")
    ap.add_argument("--batch", type=int, default=32)
    ap.add_argument("--points", type=int, default=512)
    ap.add_argument("--steps", type=int, default=5)
    ap.add_argument("--threads", type=int, default=1)
    args = ap.parse_args()
    torch.manual_seed(0)
    torch.set_num_threads(args.threads)
    model = (MinkLoc3D if args.backbone == "minkloc3d" else CASSPR)(engine="torch").train()
    g = torch.Generator().manual_seed(0)
    clouds = torch.rand(args.batch, args.points, 3, generator=g) * 2 - 1
    clouds[:, : args.points // 2, 2] = -0.5  # half the points on a ground plane, as scans are
    opt = torch.optim.Adam(model.parameters(), 1e-3)

    def step() -> float:
        t = time.perf_counter()
        opt.zero_grad()
        model(clouds)["embedding"].square().mean().backward()
        opt.step()
        return time.perf_counter() - t

    step()  # warm-up
    times = [step() for _ in range(args.steps)]
    print(
        f"{args.backbone} step, {args.batch} x {args.points} points, {args.threads} thread(s): "
        f"median {statistics.median(times):.3f} s"
    )


if __name__ == "__main__":
    main()
