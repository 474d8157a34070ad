"""The loss-aware memory selection over a 20,000-sample domain against one inference epoch over it.

Selection = the loss head's prediction for every training cloud (one eval-mode pass), the positivity
transform, successive sampling of the domain's share of anchors and their partners: what
``MemoryUpdate.on_domain_end`` runs at a boundary. The inference epoch is the evaluation's
``embed`` over the same clouds. Both read the same in-memory batches, so only compute differs.
Target: selection / inference epoch <= 1.1 (one pass, no Python loop over samples).

    python benchmarks/memory_update.py                    # demo model (PointNetVLAD-small, 512 points)
    python benchmarks/memory_update.py --n 4000           # quicker
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import torch
from hydra import compose, initialize_config_dir

from kdfplus_pl.cli import config_dir
from kdfplus_pl.data.tuples import neighbours_within
from kdfplus_pl.memory.sampling import loss_weights, select_pairs
from kdfplus_pl.protocol import build_module


def batches(clouds: torch.Tensor, size: int) -> list[dict[str, torch.Tensor]]:
    return [
        {"clouds": clouds[s : s + size], "index": torch.arange(s, min(s + size, len(clouds)))}
        for s in range(0, len(clouds), size)
    ]


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--n", type=int, default=20000)
    p.add_argument("--pairs", type=int, default=256)
    p.add_argument("--batch", type=int, default=64, help="eval batch size (the demo's)")
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--reps", type=int, default=1)
    p.add_argument("overrides", nargs="*", help="kdfplus-train overrides, e.g. backbone=minkloc3d")
    args = p.parse_args(argv)
    torch.set_num_threads(args.threads)
    with initialize_config_dir(config_dir=config_dir(), version_base="1.3"):
        cfg = compose("train", overrides=["experiment=demo", "method=kdf_plus", *args.overrides])
    torch.manual_seed(0)
    module = build_module(cfg)
    points = int(cfg.data.preprocess.num_points)
    clouds = torch.rand(args.n, points, 3) * 2 - 1
    loader = batches(clouds, args.batch)
    rng = np.random.default_rng(0)
    positives = neighbours_within(np.stack([np.arange(args.n) * 2.0, np.zeros(args.n)], 1), 10.0, include_self=False)

    def select():
        pred = module.predict_losses(loader).numpy()
        return select_pairs(positives, args.pairs, rng, loss_weights(pred))

    def infer():
        return module.embed(loader)

    module.embed(loader[:4])  # warm-up
    t_sel, t_inf = [], []
    for _ in range(args.reps):  # interleaved, so drift hits both alike
        t = time.perf_counter()
        infer()
        t_inf.append(time.perf_counter() - t)
        t = time.perf_counter()
        anchors, _partners = select()
        t_sel.append(time.perf_counter() - t)
    ti, ts = min(t_inf), min(t_sel)
    print(f"{cfg.backbone.name}, {args.n} clouds x {points} points, batch {args.batch}, {args.threads} thread(s)")
    print(f"  inference epoch (embed): {ti:.2f} s;  loss-aware selection of {len(anchors)} pairs: {ts:.2f} s")
    print(f"  selection / inference epoch = {ts / ti:.2f}  (target <= 1.1)")


if __name__ == "__main__":
    main()
