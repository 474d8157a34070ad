"""Step time of KDF+ against plain experience replay on the same current and memory batches.

Plain ER: the same student forward over one current and one memory mini-batch and the same L_PR,
but no teacher, no distillation, no rehearsal, no loss head. KDF+ adds one teacher forward on the
memory half (its embeddings serve both L_KD and L_Rehearsal) and the head: target ratio <= 1.3.
Also prints KDF+ against fine-tuning on the current batch alone, for information.

    python benchmarks/step_time.py                 # demo-sized settings
    python benchmarks/step_time.py backbone=pointnetvlad data.preprocess.num_points=4096
"""

from __future__ import annotations

import sys
from pathlib import Path

import lightning as L
import numpy as np
from hydra import compose, initialize_config_dir
from omegaconf import OmegaConf

from kdfplus_pl.cli import config_dir
from kdfplus_pl.config import domain_configs
from kdfplus_pl.data.datamodule import DomainDataModule
from kdfplus_pl.data.memory_data import MemoryDataset
from kdfplus_pl.data.prepare import prepare_domain
from kdfplus_pl.memory.buffer import MemoryBuffer
from kdfplus_pl.memory.sampling import select_pairs
from kdfplus_pl.protocol import build_module

sys.path.insert(0, str(Path(__file__).parent))
from _timing import fit_timed  # noqa: E402


def main(overrides: list[str]) -> None:
    with initialize_config_dir(config_dir=config_dir(), version_base="1.3"):
        cfg = compose("train", overrides=["experiment=demo", "method=kdf_plus", *overrides])
    stores = [prepare_domain(d, cfg.data) for d in domain_configs(cfg)[:2]]
    buffer = MemoryBuffer(128)
    a, p = select_pairs(stores[0].positives, 128, np.random.default_rng(0))
    buffer.add(0, a, p)
    batch = 32

    def timed(method_overrides: dict | None, with_memory: bool, teacher: bool) -> float:
        c = cfg.copy()
        if method_overrides is not None:
            OmegaConf.set_struct(c, False)
            c.method = OmegaConf.create(method_overrides)
        L.seed_everything(0, verbose=False)
        module = build_module(c)
        module.domain_id = 1
        if teacher:
            module.snapshot_teacher()
        memory = MemoryDataset(stores, buffer) if with_memory else None
        dm = DomainDataModule(stores[1], 1, batch_start=batch, seed=0, memory=memory, replay="er" if with_memory else "none")
        return fit_timed(module, dm).step_time

    plain_er = {"name": "er", "replay": "er", "sampling": "random", "memory": {"policy": "equal_domain", "num_pairs": 256}}
    t_kdf = timed(None, with_memory=True, teacher=True)
    t_er = timed(plain_er, with_memory=True, teacher=False)
    t_ft = timed({"name": "finetune"}, with_memory=False, teacher=False)
    print(f"backbone={cfg.backbone.name} points={stores[0].num_points} batch={batch}+{batch} memory clouds")
    print(f"step time: KDF+ {t_kdf * 1e3:.0f} ms, plain ER {t_er * 1e3:.0f} ms, fine-tuning (current only) {t_ft * 1e3:.0f} ms")
    print(f"KDF+ / plain ER = {t_kdf / t_er:.2f}  (target <= 1.3)")
    print(f"KDF+ / fine-tuning on the current batch alone = {t_kdf / t_ft:.2f}  (for information)")


if __name__ == "__main__":
    main(sys.argv[1:])
