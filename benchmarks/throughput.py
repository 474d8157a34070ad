"""Training throughput (clouds/s) and the share of step time spent waiting on data.

Runs real training steps of the protocol's module on the first domain's store,
through Lightning, and times each step from the callback hooks: the gap
between one batch's end and the next batch's start is data loading (fetch +
collation); the rest is compute. Prints one line per configuration.

    python benchmarks/throughput.py                       # demo-sized settings
    python benchmarks/throughput.py backbone=pointnetvlad data.preprocess.num_points=4096

Any Hydra override of `kdfplus-train` is accepted.
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

import torch
from hydra import compose, initialize_config_dir

from kdfplus_pl.cli import config_dir
from kdfplus_pl.config import domain_configs
from kdfplus_pl.data.datamodule import DomainDataModule
from kdfplus_pl.data.prepare import prepare_domain
from kdfplus_pl.protocol import build_module

sys.path.insert(0, str(Path(__file__).parent))
from _timing import fit_timed


def main(overrides: list[str]) -> None:
    torch.set_num_threads(max(torch.get_num_threads(), 1))
    with initialize_config_dir(config_dir=config_dir(), version_base="1.3"):
        cfg = compose("train", overrides=["experiment=demo", *overrides])
    store = prepare_domain(domain_configs(cfg)[0], cfg.data)
    module = build_module(cfg)
    batch_size = int(cfg.batch.get("benchmark_size", 32))
    dm = DomainDataModule(store, 0, batch_start=batch_size, seed=cfg.seed, num_workers=cfg.data.num_workers)
    timer = fit_timed(module, dm)
    total = timer.compute + timer.wait
    # The loader alone (fetch + collation, no model), for information: how far it outruns training.
    dm.setup("fit")
    loader = dm.train_dataloader()
    t0, clouds = time.perf_counter(), 0
    for i, batch in enumerate(loader):
        clouds += len(batch["clouds"])
        if i == 40:
            break
    loader_rate = clouds / (time.perf_counter() - t0)
    print(
        f"backbone={cfg.backbone.name} points={store.num_points} batch={batch_size} threads={torch.get_num_threads()}: "
        f"{timer.clouds / total:.1f} clouds/s, data wait {100 * timer.wait / total:.1f}% of step time "
        f"({timer.steps} timed steps); the loader alone: {loader_rate:.0f} clouds/s "
        f"(num_workers={cfg.data.num_workers})"
    )


if __name__ == "__main__":
    main(sys.argv[1:])
