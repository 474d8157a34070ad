"""The T-step continual protocol: the one place that knows the order of things.

For each domain t: build its DataModule; ``fit`` (a fresh Trainer, optimizer
and growing batch); at the boundary, the parts' ``on_domain_end`` (fusion,
memory updates of later methods), then evaluate every domain seen so far
(row t of R); write the protocol checkpoint and the progress file. At the end:
mR@1 and Forgetting by the paper's formulas, ``results.json``, plots.

Two levels of state make a run resumable: Lightning's ``last.ckpt`` within a
domain, and the protocol checkpoint between domains. On start the loop skips
finished domains and resumes the interrupted one. The run directory is
deterministic (SLURM job id, or a hash of the result-relevant config), so a
rerun finds its own checkpoints.
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import time
from pathlib import Path
from typing import Any

import lightning as L
import numpy as np
import torch
from hydra.utils import instantiate
from omegaconf import DictConfig, OmegaConf

from kdfplus_pl.callbacks import BatchExpansion, MemoryUpdate
from kdfplus_pl.config import domain_configs, validate_config
from kdfplus_pl.data.datamodule import DomainDataModule
from kdfplus_pl.data.prepare import prepare_domain
from kdfplus_pl.data.store import DomainStore
from kdfplus_pl.data.memory_data import MemoryDataset
from kdfplus_pl.errors import ConfigError
from kdfplus_pl.memory.buffer import MemoryBuffer
from kdfplus_pl.memory.policies import equal_shares
from kdfplus_pl.methods.compose import build_method
from kdfplus_pl.metrics import mean_recall_at_1, forgetting, multi_session_recall
from kdfplus_pl.module import ContinualLPRModule
from kdfplus_pl.report import format_recall_table, plot_curves, plot_recall_heatmap, write_results_json
from kdfplus_pl.utils import atomic_torch_save, atomic_write_text

log = logging.getLogger("kdfplus_pl")

# Keys that do not change a run's numbers; they are left out of the run-directory hash
# so that, e.g., a rerun without `protocol.stop_after` resumes the same run.
NON_RESULT_KEYS = ("output", "logger", "protocol.stop_after", "data.num_workers", "data.root", "trainer.enable_progress_bar", "eval.batch_size", "log_every_n_steps")


def _drop(d: dict, dotted: str) -> None:
    head, _, rest = dotted.partition(".")
    if head in d:
        if rest:
            if isinstance(d[head], dict):
                _drop(d[head], rest)
        else:
            del d[head]


def run_id(cfg: DictConfig) -> str:
    """Deterministic run name: the SLURM job (array task) id, else method-backbone-seed-confighash."""
    job = os.environ.get("SLURM_ARRAY_JOB_ID")
    if job:
        return f"slurm-{job}_{os.environ.get('SLURM_ARRAY_TASK_ID', '0')}"
    if os.environ.get("SLURM_JOB_ID"):
        return f"slurm-{os.environ['SLURM_JOB_ID']}"
    plain = OmegaConf.to_container(cfg, resolve=True)
    for key in NON_RESULT_KEYS:
        _drop(plain, key)
    digest = hashlib.sha256(json.dumps(plain, sort_keys=True, default=str).encode()).hexdigest()[:10]
    return f"{cfg.method.name}-{cfg.backbone.name}-seed{cfg.seed}-{digest}"


def resolve_run_dir(cfg: DictConfig) -> Path:
    if cfg.output.get("run_dir"):
        return Path(str(cfg.output.run_dir)).expanduser()
    return Path(str(cfg.output.root)).expanduser() / run_id(cfg)


def evaluate_domain(module: ContinualLPRModule, store: DomainStore, batch_size: int, progress: bool) -> dict[str, float]:
    """Cross-run Recall@1 / Recall@1% of one domain (the Oxford multi-session protocol)."""
    dm = DomainDataModule(store, 0, eval_batch_size=batch_size)
    emb = module.embed(dm.eval_dataloader(), progress=progress, desc=f"evaluating {store.name}")
    ev = store.eval_arrays()
    return multi_session_recall(emb, ev["positions"], ev["runs"], ev["is_query"], store.thresholds.test)


def build_module(cfg: DictConfig) -> ContinualLPRModule:
    backbone = instantiate(cfg.backbone.model)
    method = build_method(OmegaConf.to_container(cfg.method, resolve=True))
    return ContinualLPRModule(
        backbone,
        margin=cfg.loss.margin,
        lr=cfg.optim.lr,
        weight_decay=cfg.optim.weight_decay,
        lr_milestones=list(cfg.optim.lr_milestones),
        lr_gamma=cfg.optim.lr_gamma,
        augment=cfg.data.augment,
        seed=cfg.seed,
        method=method,
        log_every_n_steps=cfg.log_every_n_steps,
    )


def _make_loggers(cfg: DictConfig, run_dir: Path, resume_step: int | None) -> list:
    """One logger object per configured backend, shared by every domain's training."""
    loggers = []
    for name, spec in (cfg.get("logger") or {}).items():
        if spec is None:
            continue
        extra = {"keep_until_step": resume_step} if "ResumableCSVLogger" in str(spec.get("_target_", "")) else {}
        loggers.append(instantiate(spec, save_dir=str(run_dir), **extra))
    return loggers


def _progress(run_dir: Path) -> dict[str, Any]:
    path = run_dir / "progress.json"
    if path.exists():
        return json.loads(path.read_text())
    return {"completed": -1}


def _load_protocol_checkpoint(path: Path) -> dict[str, Any]:
    # weights_only: a protocol checkpoint holds tensors and plain containers only, never pickled objects.
    return torch.load(path, map_location="cpu", weights_only=True)


def _check_memory_fits(cfg: DictConfig, stores: list[DomainStore]) -> None:
    """A memory smaller than the protocol, or a domain smaller than its share, fails before training."""
    mem = cfg.method.get("memory")
    if not mem:
        return
    num_pairs, T = int(mem.num_pairs), len(stores)
    if num_pairs < T:
        raise ConfigError(f"method.memory.num_pairs={num_pairs} is smaller than the number of domains ({T}): "
                          "every domain needs at least one pair. Paper: 256 pairs (512 clouds).")
    for t, store in enumerate(stores[:-1]):  # the last domain's pairs are never replayed
        share = max(equal_shares(num_pairs, t + 1)) if mem.policy == "equal_domain" else num_pairs // (t + 1)
        anchors = int((store.positives.counts() > 0).sum())
        if anchors < share:
            raise ConfigError(f"domain '{store.name}' has {anchors} training clouds with a positive but its memory share "
                              f"is {share} pairs. Fix: lower method.memory.num_pairs or use a larger domain.")


def run(cfg: DictConfig) -> dict[str, Any]:
    """Run (or resume) the whole protocol; returns the summary written to results.json."""
    t_start = time.perf_counter()
    validate_config(cfg)
    domains = domain_configs(cfg)
    names = [d["name"] for d in domains]
    T = len(domains)
    stop_after = cfg.protocol.get("stop_after") or T
    run_dir = resolve_run_dir(cfg)
    run_dir.mkdir(parents=True, exist_ok=True)
    progress_bar = bool(cfg.trainer.get("enable_progress_bar", True))
    log.info("run directory: %s", run_dir)
    atomic_write_text(run_dir / "config.yaml", OmegaConf.to_yaml(cfg, resolve=True))

    # All stores first: a bad folder or an empty domain fails before any training.
    stores = []
    for d in domains:
        print(f"[kdfplus] preparing domain '{d['name']}'", flush=True)
        stores.append(prepare_domain(d, cfg.data))

    _check_memory_fits(cfg, stores)
    # The initial weights come from the seed alone, whatever ran before in this process.
    L.seed_everything(cfg.seed, workers=True, verbose=False)
    module = build_module(cfg)
    R: list[list[float | None]] = [[None] * T for _ in range(T)]
    R1pct: list[list[float | None]] = [[None] * T for _ in range(T)]
    step_offset = 0
    batch_history: dict[str, list[int]] = {}
    method = module.method
    buffer = MemoryBuffer(method.num_pairs) if method.uses_memory else None
    memory_update = MemoryUpdate(method, buffer, cfg.seed) if buffer is not None else None
    done = _progress(run_dir)["completed"]
    if done >= 0:
        state = _load_protocol_checkpoint(run_dir / "protocol" / f"step_{done}.pt")
        module.load_state_dict(state["module"])
        if buffer is not None:
            buffer.load_state_dict(state["memory"])
        for part, s in zip(module.parts, state["parts"]):
            part.load_state_dict(s)
        R, R1pct = state["recall_at_1"], state["recall_at_1pct"]
        step_offset = int(state["step_offset"])
        batch_history = state.get("batch_history", {})
        print(f"[kdfplus] resuming after step {done + 1}/{T} ({names[done]}) from {run_dir}", flush=True)

    if done < 0:
        untrained = None
        if cfg.eval.untrained:
            # The initial network's scores: the floor that training must lift (docs/choices.md).
            untrained = [float(evaluate_domain(module, st, cfg.eval.batch_size, progress_bar)["recall_at_1"]) for st in stores]
            print("[kdfplus] untrained R@1: " + ", ".join(f"{n}={u:.1f}" for n, u in zip(names, untrained)), flush=True)
    else:
        untrained = state.get("untrained_recall_at_1")

    loggers = _make_loggers(cfg, run_dir, resume_step=step_offset if done >= 0 else None)
    module.protocol_loggers = loggers
    for t in range(done + 1, min(stop_after, T)):
        t_dom = time.perf_counter()
        print(f"[kdfplus] step {t + 1}/{T}: training on '{names[t]}'", flush=True)
        # Seeding per domain makes a resumed run draw the same numbers as an uninterrupted one.
        L.seed_everything(cfg.seed * 100 + t, workers=True, verbose=False)
        module.domain_id = t
        module.step_offset = step_offset
        if method.needs_teacher and t > 0:
            module.snapshot_teacher()  # the previous step's (fused) model, frozen
        for part in module.parts:
            part.on_domain_start(module, t)
        memory = MemoryDataset(stores, buffer) if buffer is not None and len(buffer) else None
        dm = DomainDataModule(
            stores[t], t, batch_start=cfg.batch.start, seed=cfg.seed,
            num_workers=cfg.data.num_workers, eval_batch_size=cfg.eval.batch_size,
            memory=memory, replay=method.replay,
        )
        expansion = BatchExpansion(dm.sampler, start=cfg.batch.start, rate=cfg.batch.rate, limit=cfg.batch.limit, threshold=cfg.batch.threshold)
        ckpt_dir = run_dir / "domains" / f"{t}_{names[t]}"
        checkpoint = L.pytorch.callbacks.ModelCheckpoint(
            dirpath=ckpt_dir, save_last=True, save_top_k=0, every_n_epochs=1,
            every_n_train_steps=cfg.checkpoint.every_n_train_steps,
        )
        trainer = instantiate(
            cfg.trainer, callbacks=[expansion, checkpoint], logger=False,
            default_root_dir=str(ckpt_dir), reload_dataloaders_every_n_epochs=1,
        )
        last = ckpt_dir / "last.ckpt"
        trainer.fit(module, datamodule=dm, ckpt_path=str(last) if last.exists() and not trainer.fast_dev_run else None)
        if trainer.interrupted:
            raise KeyboardInterrupt("training interrupted; rerun the same command to resume")
        step_offset += int(trainer.global_step)
        # The boundary, in this order: fusion (a part's on_domain_end) → evaluate → memory update.
        for part in module.parts:
            part.on_domain_end(module, trainer, t)

        eval_domains = range(T) if cfg.eval.all_domains else range(t + 1)
        for e in eval_domains:
            res = evaluate_domain(module, stores[e], cfg.eval.batch_size, progress_bar)
            R[t][e] = float(res["recall_at_1"])
            R1pct[t][e] = float(res["recall_at_1pct"])
        batch_history[names[t]] = expansion.history
        row = {f"recall_at_1/{names[e]}": R[t][e] for e in eval_domains}
        if not trainer.fast_dev_run:
            for lg in loggers:
                lg.log_metrics({"step": float(t + 1), **row}, step=step_offset)
                lg.save()
        print(f"[kdfplus] after step {t + 1}: " + ", ".join(f"{names[e]} R@1={R[t][e]:.1f}" for e in eval_domains)
              + f"  ({time.perf_counter() - t_dom:.0f} s)", flush=True)
        if memory_update is not None:
            memory_update.on_domain_end(trainer, module, dm, t)
            print(f"[kdfplus] memory after step {t + 1}: " + ", ".join(f"{names[d]}={c}" for d, c in buffer.counts().items())
                  + " pairs", flush=True)

        ckpt = {
            "step": t,
            "module": module.student_state_dict(),
            "memory": buffer.state_dict() if buffer is not None else None,
            "parts": [p.state_dict() for p in module.parts],
            "recall_at_1": R,
            "recall_at_1pct": R1pct,
            "step_offset": step_offset,
            "batch_history": batch_history,
            "untrained_recall_at_1": untrained,
        }
        atomic_torch_save(ckpt, run_dir / "protocol" / f"step_{t}.pt")
        atomic_write_text(run_dir / "progress.json", json.dumps({"completed": t, "domains": names}))
        done = t

    for lg in loggers:
        lg.finalize("success")
    finished = done + 1
    summary: dict[str, Any] = {"run_dir": str(run_dir), "completed_steps": finished, "domains": names}
    if finished == T:
        results = write_results_json(
            run_dir / "results.json",
            domains=names,
            recall_at_1=R,
            recall_at_1pct=R1pct,
            method=cfg.method.name,
            backbone=cfg.backbone.name,
            seed=int(cfg.seed),
            config=OmegaConf.to_container(cfg, resolve=True),
            extra={"batch_size_history": batch_history, "run_dir": str(run_dir), "untrained_recall_at_1": untrained,
                   "wall_time_s": time.perf_counter() - t_start},
        )
        summary.update(results)
        plot_recall_heatmap(names, R, run_dir / "recall_matrix.png", title=f"{cfg.method.name} / {cfg.backbone.name}: Recall@1")
        plot_curves(names, R, run_dir / "curves.png")
        print(format_recall_table(names, R), flush=True)
        print(f"[kdfplus] results: {run_dir / 'results.json'}  heatmap: {run_dir / 'recall_matrix.png'}", flush=True)
    else:
        print(f"[kdfplus] stopped after step {finished}/{T} (protocol.stop_after); rerun without it to continue.", flush=True)
        sub = [row[:finished] for row in R[:finished]]
        summary["recall_at_1"] = R
        summary["mean_recall_at_1"] = mean_recall_at_1(sub)
        summary["forgetting"] = forgetting(sub) if finished > 1 else float("nan")
    summary["wall_time_s"] = time.perf_counter() - t_start
    print(f"[kdfplus] wall time {summary['wall_time_s']:.0f} s", flush=True)
    return summary
