"""How a training step's time and memory grow with the batch size and the point count.

Each configuration runs in its own process, so its peak resident memory (``ru_maxrss``) is its own:
a fine-tuning step (forward, triplet-sized backward, Adam) of the demo's PointNetVLAD-small on random
clouds, batch 16 -> 256 at 1,024 points and 1,024 -> 4,096 points at batch 16 (the full grid's corner,
256 x 4,096, would hold ~18 GB of activations on the CPU). Printed as a table with the growth against
the smallest configuration. The peak memory of a whole protocol run is in its ``results.json``
(``peak_rss_mb``).

    python benchmarks/scaling.py                 # demo model, 2 threads
    python benchmarks/scaling.py --model paper   # PointNetVLAD as published (slower)
"""

from __future__ import annotations

import argparse
import json
import resource
import subprocess
import sys
import time

CONFIGS = [(16, 1024), (64, 1024), (128, 1024), (256, 1024), (16, 2048), (16, 4096)]


def demo_model_kwargs() -> dict:
    """The demo network's arguments, read from its config so that this benchmark follows it."""
    from pathlib import Path

    import yaml

    cfg = yaml.safe_load(
        (Path(__file__).resolve().parent.parent / "conf" / "backbone" / "pointnetvlad_small.yaml").read_text()
    )["model"]
    return {k: v for k, v in cfg.items() if k != "_target_"}


def one(batch: int, points: int, model: str, threads: int, reps: int) -> dict:
    import torch

    from kdfplus_pl.models.pointnetvlad import PointNetVLAD

    torch.set_num_threads(threads)
    torch.manual_seed(0)
    net = PointNetVLAD() if model == "paper" else PointNetVLAD(**demo_model_kwargs())
    opt = torch.optim.Adam(net.parameters(), lr=1e-4)
    clouds = torch.rand(batch, points, 3) * 2 - 1
    times = []
    for i in range(reps + 1):
        t = time.perf_counter()
        opt.zero_grad(set_to_none=True)
        net(clouds, gem_rows=False)["embedding"].square().mean().backward()
        opt.step()
        if i:  # the first step warms up allocators
            times.append(time.perf_counter() - t)
    return {
        "batch": batch,
        "points": points,
        "step_s": sorted(times)[len(times) // 2],
        "peak_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0,
    }


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--model", choices=["small", "paper"], default="small")
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--reps", type=int, default=2)
    p.add_argument("--one", nargs=2, type=int, help=argparse.SUPPRESS)  # internal: run one configuration
    args = p.parse_args(argv)
    if args.one:
        print(json.dumps(one(*args.one, args.model, args.threads, args.reps)))
        return
    rows = []
    for batch, points in CONFIGS:
        out = subprocess.run(
            [
                sys.executable,
                __file__,
                "--one",
                str(batch),
                str(points),
                "--model",
                args.model,
                "--threads",
                str(args.threads),
                "--reps",
                str(args.reps),
            ],
            check=True,
            capture_output=True,
            text=True,
        ).stdout
        rows.append(json.loads(out.strip().splitlines()[-1]))
    base = rows[0]
    print(f"PointNetVLAD ({args.model}), fine-tuning step, {args.threads} thread(s), median of {args.reps}")
    print("| batch | points | step (s) | clouds/s | time / (16 x 1024) | peak RSS (MB) | RSS / (16 x 1024) |")
    print("|---:|---:|---:|---:|---:|---:|---:|")
    for r in rows:
        print(
            f"| {r['batch']} | {r['points']} | {r['step_s']:.3f} | {r['batch'] / r['step_s']:.1f} "
            f"| {r['step_s'] / base['step_s']:.1f} | {r['peak_mb']:.0f} | {r['peak_mb'] / base['peak_mb']:.1f} |"
        )


if __name__ == "__main__":
    main()
