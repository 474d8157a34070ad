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
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import lightning as L
import torch
from hydra.utils import instantiate
from omegaconf import DictConfig, OmegaConf

from kdfplus_pl.callbacks import (
    BatchExpansion,
    CheckpointOnSigterm,
    FaultPoints,
    MemoryUpdate,
)
from kdfplus_pl.checkpoints import (
    AtomicCheckpointIO,
    DomainCheckpoint,
    load_checked,
    resume_checkpoint,
    save_checked,
)
from kdfplus_pl.config import domain_configs, is_joint, protocol_steps, validate_config
from kdfplus_pl.data.datamodule import DomainDataModule
from kdfplus_pl.data.memory_data import MemoryDataset
from kdfplus_pl.data.prepare import prepare_domain
from kdfplus_pl.data.store import DomainStore
from kdfplus_pl.errors import ConfigError
from kdfplus_pl.evaluation import (  # noqa: F401
    boundary_selection,
    domain_recall,
    evaluate_domain,
    evaluate_splits,
)
from kdfplus_pl.loggers import finish_loggers, log_config, log_recall_matrix
from kdfplus_pl.memory.buffer import MemoryBuffer
from kdfplus_pl.memory.policies import equal_shares
from kdfplus_pl.methods.compose import build_method
from kdfplus_pl.module import ContinualLPRModule
from kdfplus_pl.provenance import code_commit, generator_version, machine_info
from kdfplus_pl.report import (
    format_recall_table,
    plot_curves,
    plot_recall_heatmap,
    recall_summary,
    write_results_json,
)
from kdfplus_pl.requeue import RequeueOnWarning, requeue_active, requeue_on_warning
from kdfplus_pl.run_guard import (
    RunLock,
    check_config_unchanged,
    check_writable,
    checkpoint_bytes,
)
from kdfplus_pl.utils import atomic_write_text, process_rank, slurm_job

log = logging.getLogger("kdfplus_pl")

# Keys that do not change a run's numbers; they are left out of the run-directory hash
# so that, e.g., a rerun without `protocol.stop_after` resumes the same run.
NON_RESULT_KEYS = (
    "output",
    "logger",
    "sweep",
    "protocol.stop_after",
    "data.num_workers",
    "data.root",
    "trainer.enable_progress_bar",
    "eval.batch_size",
    "log_every_n_steps",
    "log_grad_norms",
    "checkpoint",
    "loss.max_nonfinite_steps",
)


# Keys added after runs were named by this hash: left out of it while they hold the value that gives the
# numbers of the runs named before them, so those runs' folders (and a resumed queue) keep their names.
LATER_KEYS = {"data.generator": 2, "backbone.lr_scale": 1.0}
LATER_SOURCE_KEYS = {"generator": 2}  # in every domain's source (protocol.domains.<name>.source)


def _drop_later_keys(plain: dict) -> None:
    for dotted, value in LATER_KEYS.items():
        head, _, key = dotted.rpartition(".")
        parent = plain.get(head) if head else plain
        if isinstance(parent, dict) and parent.get(key) == value:
            del parent[key]
    for domain in ((plain.get("protocol") or {}).get("domains") or {}).values():
        source = domain.get("source") if isinstance(domain, dict) else None
        for key, value in LATER_SOURCE_KEYS.items():
            if isinstance(source, dict) and source.get(key) == value:
                del source[key]


def _drop(d: dict, dotted: str) -> None:
    head, _, rest = dotted.partition(".")
    if head in d:
        if rest:
            if isinstance(d[head], dict):
                _drop(d[head], rest)
        else:
            del d[head]


def run_id(cfg: DictConfig) -> str:
    """Deterministic run name: method-backbone-seed-confighash, prefixed by the SLURM job id on a cluster.

    The job id makes a requeued job find its own folder; the config hash keeps two different runs
    started inside one allocation (salloc, a job running several commands) apart.
    """
    plain = OmegaConf.to_container(cfg, resolve=True)
    for key in NON_RESULT_KEYS:
        _drop(plain, key)
    _drop_later_keys(plain)
    digest = hashlib.sha256(json.dumps(plain, sort_keys=True, default=str).encode()).hexdigest()[:10]
    name = f"{cfg.method.name}-{cfg.backbone.name}-seed{cfg.seed}-{digest}"
    if is_joint(cfg):
        name = f"joint-{name}"
    job = slurm_job()
    return f"slurm-{job}-{name}" if job else name


def resolve_run_dir(cfg: DictConfig) -> Path:
    if cfg.output.get("run_dir"):
        return Path(str(cfg.output.run_dir)).expanduser()
    return Path(str(cfg.output.root)).expanduser() / run_id(cfg)


def instantiate_backbone(cfg: DictConfig) -> torch.nn.Module:
    """The backbone of ``cfg``; a key it does not take is a ConfigError naming its preset."""
    from hydra.errors import InstantiationException

    try:
        return instantiate(cfg.backbone.model)
    except InstantiationException as e:
        raise ConfigError(
            f"backbone.model (backbone={cfg.backbone.name}): {e.__cause__ or e}. Check the keys "
            f"against conf/backbone/{cfg.backbone.name}.yaml."
        ) from e


def check_buildable(cfg: DictConfig) -> None:
    """The method and the backbone build from ``cfg``, and this machine has what it asks for
    (check_environment): a typo fails here, before hours of data preparation.

    The backbone is built on the meta device (no memory, no weights, no RNG state that matters: the run
    seeds itself right before building the real one).
    """
    build_method(OmegaConf.to_container(cfg.method, resolve=True))
    with torch.device("meta"):
        instantiate_backbone(cfg)
    check_environment(cfg)


def check_environment(cfg: DictConfig) -> None:
    """What this machine must have for ``cfg``: a CUDA GPU for trainer=gpu, the extras a logger needs.

    Otherwise Lightning and Hydra fail only at the first domain's training, after the data preparation
    and the untrained evaluation, with a traceback that does not say what to install.
    """
    accel = str(cfg.trainer.get("accelerator", "cpu"))
    if accel in ("gpu", "cuda"):
        if not torch.cuda.is_available():
            raise ConfigError(
                f"trainer.accelerator={accel}, but this torch ({torch.__version__}) sees no CUDA GPU. Fix: run on a "
                "GPU node with your cluster's CUDA build of torch 2.11-2.14 (docs/cluster.md, step 1; `make setup` "
                "installs the CPU build), or use trainer=default."
            )
        devices = cfg.trainer.get("devices", 1)
        if isinstance(devices, int) and devices > torch.cuda.device_count():
            raise ConfigError(
                f"trainer.devices={devices}, but only {torch.cuda.device_count()} CUDA GPU(s) are "
                "visible. Fix: lower trainer.devices or ask the scheduler for more GPUs."
            )
    for name, spec in (cfg.get("logger") or {}).items():
        if spec is not None and "wandb" in str(spec.get("_target_", "")).lower():
            try:
                import wandb  # noqa: F401
            except ImportError as exc:
                raise ConfigError(
                    f'logger={name} needs wandb ({exc}). Fix: pip install -e ".[wandb]", or use logger=csv.'
                ) from exc


def build_module(cfg: DictConfig) -> ContinualLPRModule:
    backbone = instantiate_backbone(cfg)
    method = build_method(OmegaConf.to_container(cfg.method, resolve=True))
    return ContinualLPRModule(
        backbone,
        margin=cfg.loss.margin,
        lr=cfg.optim.lr * float(cfg.backbone.get("lr_scale", 1.0)),  # a network's own step (conf/backbone)
        weight_decay=cfg.optim.weight_decay,
        lr_milestones=list(cfg.optim.lr_milestones),
        lr_gamma=cfg.optim.lr_gamma,
        augment=cfg.data.augment,
        seed=cfg.seed,
        method=method,
        log_every_n_steps=cfg.log_every_n_steps,
        log_grad_norms=bool(cfg.get("log_grad_norms", False)),
        max_nonfinite_steps=cfg.loss.get("max_nonfinite_steps", 10),
    )


def _make_loggers(cfg: DictConfig, run_dir: Path, resume: dict[str, Any]) -> list:
    """One logger object per configured backend, shared by every domain's training."""
    loggers = []
    for _name, spec in (cfg.get("logger") or {}).items():
        if spec is None:
            continue
        extra = resume if "ResumableCSVLogger" in str(spec.get("_target_", "")) else {}
        made = instantiate(spec, save_dir=str(run_dir), **extra)
        if made is not None:  # a backend may decline (WANDB_MODE=disabled)
            loggers.append(made)
    return loggers


def _progress(run_dir: Path) -> dict[str, Any]:
    path = run_dir / "progress.json"
    if path.exists():
        return json.loads(path.read_text())
    return {"completed": -1}


def _restore_point(run_dir: Path) -> tuple[int, dict[str, Any] | None]:
    """The last finished step whose protocol checkpoint is intact, and that checkpoint.

    A damaged ``step_<t>.pt`` (its sha256 or a weights-only load fails) is moved to ``*.corrupt``, the
    user is told, and the step before is used: the rerun then redoes step t from its domain
    checkpoints, to the same numbers. An unreadable progress.json falls back to the checkpoints present.
    """
    try:
        completed = int(_progress(run_dir)["completed"])
    except (OSError, ValueError, KeyError, TypeError):
        found = [int(p.stem.split("_")[1]) for p in (run_dir / "protocol").glob("step_*.pt")]
        completed = max(found, default=-1)
        print(
            f"[kdfplus] warning: {run_dir / 'progress.json'} is unreadable; resuming from the protocol "
            f"checkpoints present (last: step {completed + 1})",
            flush=True,
        )
    for t in range(completed, -1, -1):
        path = run_dir / "protocol" / f"step_{t}.pt"
        try:
            return t, load_checked(path)
        except (ValueError, OSError) as exc:
            if path.exists():
                os.replace(path, path.with_name(path.name + ".corrupt"))
            msg = (
                f"protocol checkpoint {path} is damaged or missing ({exc}); it was set aside as "
                f"{path.name}.corrupt; "
                + (
                    f"trying step_{t - 1}.pt (step {t + 1} is then redone from its domain checkpoints)"
                    if t
                    else "the protocol starts from the beginning"
                )
            )
            log.warning(msg)
            print(f"[kdfplus] warning: {msg}", flush=True)
    return -1, None


def _check_memory_fits(cfg: DictConfig, stores: list[DomainStore]) -> None:
    """A memory smaller than the protocol, or a domain smaller than its share, fails before training."""
    mem = cfg.method.get("memory")
    if not mem:
        return
    num_pairs, T = int(mem.num_pairs), len(stores)
    if num_pairs < 1:
        raise ConfigError(
            f"method.memory.num_pairs={num_pairs} must be >= 1 (paper: 256 pairs = 512 clouds): "
            f"method '{cfg.method.name}' replays a memory. Use method=finetune for none."
        )
    if num_pairs < T:
        raise ConfigError(
            f"method.memory.num_pairs={num_pairs} is smaller than the number of domains ({T}): "
            "every domain needs at least one pair. Paper: 256 pairs (512 clouds)."
        )
    for t, store in enumerate(stores[:-1]):  # the last domain's pairs are never replayed
        share = max(equal_shares(num_pairs, t + 1)) if mem.policy == "equal_domain" else num_pairs // (t + 1)
        anchors = int((store.positives.counts() > 0).sum())
        if anchors < share:
            raise ConfigError(
                f"domain '{store.name}' has {anchors} training clouds with a positive but its memory share "
                f"is {share} pairs. Fix: lower method.memory.num_pairs or use a larger domain."
            )


def requeue_plugins() -> dict[str, Any]:
    """Exactly one requeue owner per launch path.

    sbatch (slurm/train.sbatch): the protocol owns SLURM's warning signal for the whole run
    (kdfplus_pl/requeue.py: a checkpoint between batches during training, then ``scontrol requeue``),
    so Lightning's SLURMEnvironment gets ``auto_requeue=False``: Lightning's handler would exist only
    inside fit. Hydra's submitit launcher requeues on its own (``KDFPLUS_REQUEUE_OWNER=submitit``, set
    by conf/hydra/launcher/slurm.yaml), so there neither requeues.
    """
    if os.environ.get("KDFPLUS_REQUEUE_OWNER") == "submitit" or requeue_active():
        from lightning.pytorch.plugins.environments import SLURMEnvironment

        return {"plugins": [SLURMEnvironment(auto_requeue=False)]}
    return {}


def eval_splits(cfg: DictConfig) -> tuple[str, ...]:
    """What is scored after each step (``eval.split``): the test sets, the validation split, or both."""
    return {"both": ("test", "val"), "test": ("test",), "val": ("val",)}[str(cfg.eval.get("split", "both"))]


@dataclass
class Scores:
    """One split's figures over the protocol (test sets or validation split)."""

    R: list[list[float | None]]  # Recall@1, row = after step, column = domain
    R1pct: list[list[float | None]]  # Recall@1%
    untrained: list[float | None] | None = None  # the initial network's Recall@1 per domain
    # Recall@1 of each set of domains that have several (In-house's regions, MulRan's sequences):
    # {step: {domain: {set: R@1}}}
    per_group: dict[str, dict[str, dict[str, float]]] = field(default_factory=dict)

    @classmethod
    def empty(cls, T: int) -> Scores:
        return cls(R=[[None] * T for _ in range(T)], R1pct=[[None] * T for _ in range(T)])

    def record(self, t: int, e: int, name: str, res: dict[str, Any]) -> None:
        self.R[t][e] = float(res["recall_at_1"])
        self.R1pct[t][e] = float(res["recall_at_1pct"])
        if len(res["per_group"]) > 1:
            self.per_group.setdefault(str(t), {})[name] = res["per_group"]

    def evaluated(self) -> bool:
        return any(v is not None for row in [*self.R, self.untrained or []] for v in row)

    def state_dict(self) -> dict[str, Any]:
        return {
            "recall_at_1": self.R,
            "recall_at_1pct": self.R1pct,
            "untrained_recall_at_1": self.untrained,
            "per_group": self.per_group,
        }

    def load_state_dict(self, saved: dict[str, Any]) -> None:
        """A split's saved figures; a split the checkpoint lacks (no validation split then) stays empty."""
        if "recall_at_1" in saved:
            self.R, self.R1pct = saved["recall_at_1"], saved["recall_at_1pct"]
        self.untrained = saved.get("untrained_recall_at_1")
        self.per_group = saved.get("per_group", {})


@dataclass
class _State:
    """Everything a protocol run carries from one domain to the next (and into its checkpoint)."""

    names: list[str]
    test: Scores
    val: Scores
    done: int = -1
    step_offset: int = 0
    batch_history: dict[str, list[int]] = field(default_factory=dict)
    nonfinite_steps: int = 0  # training steps skipped for a NaN / infinite loss
    # Seconds spent evaluating (embedding and retrieval, every split): benchmarks/validation_cost.py compares
    # a run with eval.split=both against one with test only.
    eval_seconds: float = 0.0
    # The checkpoint a resume found for the interrupted domain (checked once: reading and hashing a
    # large checkpoint takes about a second); not saved.
    resume_found: dict[int, Path | None] = field(default_factory=dict)

    def checkpoint(self, module: ContinualLPRModule, buffer: MemoryBuffer | None) -> dict[str, Any]:
        return {
            "step": self.done,
            "module": module.student_state_dict(),
            "memory": buffer.state_dict() if buffer is not None else None,
            "parts": [p.state_dict() for p in module.parts],
            **self.test.state_dict(),  # the test figures at the top level, as before the validation split
            "val": self.val.state_dict(),
            "step_offset": self.step_offset,
            "batch_history": self.batch_history,
            "nonfinite_steps": self.nonfinite_steps,
            "eval_seconds": self.eval_seconds,
        }

    def restore(self, ckpt: dict[str, Any], module: ContinualLPRModule, buffer: MemoryBuffer | None) -> None:
        module.load_state_dict(ckpt["module"])
        if buffer is not None:
            buffer.load_state_dict(ckpt["memory"])
        for part, s in zip(module.parts, ckpt["parts"]):
            part.load_state_dict(s)
        self.done = int(ckpt["step"])
        self.step_offset = int(ckpt["step_offset"])
        self.batch_history = ckpt.get("batch_history", {})
        self.nonfinite_steps = int(ckpt.get("nonfinite_steps", 0))
        self.eval_seconds = float(ckpt.get("eval_seconds") or 0.0)
        self.test.load_state_dict(ckpt)
        self.val.load_state_dict(ckpt.get("val") or {})


def run(cfg: DictConfig, on_step: Callable[[int, dict[str, list]], None] | None = None) -> dict[str, Any]:
    """Run (or resume) the whole protocol; returns the summary written to results.json.

    ``on_step(t, {"test": R, "val": R_val})`` is called after each domain's evaluation with both
    recall matrices (``None`` where not evaluated); a sweep reports the validation figures there and
    may raise to prune the run.
    """
    t_start = time.perf_counter()
    validate_config(cfg)
    check_buildable(cfg)  # before the run folder exists: a typo leaves nothing behind
    domains = domain_configs(cfg)
    run_dir = resolve_run_dir(cfg)
    check_writable(run_dir, checkpoint_bytes(0, False))  # a read-only or full disk fails here, not mid-run
    # A second run on this folder refuses to start. Only the launching process (rank 0) locks: the
    # other DDP ranks of the same run share the folder on purpose.
    lock = RunLock(run_dir).acquire() if process_rank() == 0 else None
    try:
        with requeue_on_warning():  # SLURM's warning signal at any moment of the run requeues the job
            return _run_locked(cfg, run_dir, domains, on_step, t_start)
    finally:
        if lock is not None:
            lock.release()


def _run_locked(cfg: DictConfig, run_dir: Path, domains: list[dict], on_step, t_start: float) -> dict[str, Any]:
    names = [d["name"] for d in domains]
    T = len(domains)
    progress_bar = bool(cfg.trainer.get("enable_progress_bar", True))
    log.info("run directory: %s", run_dir)
    check_config_unchanged(run_dir, OmegaConf.to_container(cfg, resolve=True), NON_RESULT_KEYS)
    # DDP: every rank runs this whole function on the same model; only rank 0 writes the run's files.
    writer = process_rank() == 0
    if writer:
        atomic_write_text(run_dir / "config.yaml", OmegaConf.to_yaml(cfg, resolve=True))

    # All stores first: a bad folder or an empty domain fails before any training.
    stores = []
    for d in domains:
        print(f"[kdfplus] preparing domain '{d['name']}'", flush=True)
        stores.append(prepare_domain(d, cfg.data))
    _check_memory_fits(cfg, stores)
    _check_validation(cfg, stores)

    # The initial weights come from the seed alone, whatever ran before in this process.
    L.seed_everything(cfg.seed, workers=True, verbose=False)
    module = build_module(cfg)
    _check_boundary_choices(module, stores)
    check_writable(
        run_dir, checkpoint_bytes(sum(p.numel() for p in module.parameters()), module.method.needs_teacher, T)
    )
    buffer = MemoryBuffer(module.method.num_pairs) if module.method.uses_memory else None
    state = _State(names=names, test=Scores.empty(T), val=Scores.empty(T))
    completed, ckpt = _restore_point(run_dir)
    if completed >= 0:
        state.restore(ckpt, module, buffer)
        print(f"[kdfplus] resuming after step {completed + 1}/{T} ({names[completed]}) from {run_dir}", flush=True)
    elif cfg.eval.untrained:
        # The initial network's scores: the floor that training must lift (docs/choices.md).
        untrained = [_timed_eval(state, module, st, cfg, progress_bar) for st in stores]
        for split in eval_splits(cfg):
            if split == "val" and not any(st.has_validation for st in stores):
                continue  # eval.split=both on stores prepared without one (validation.fraction=0)
            scores = getattr(state, split)
            scores.untrained = [float(u[split]["recall_at_1"]) if split in u else None for u in untrained]
            print(
                f"[kdfplus] untrained R@1 ({_SPLIT_LABEL[split]}): "
                + ", ".join(f"{n}={_num(u)}" for n, u in zip(names, scores.untrained)),
                flush=True,
            )

    loggers = _make_loggers(cfg, run_dir, _log_resume_point(state, run_dir, completed)) if writer else []
    module.protocol_loggers = loggers
    log_config(loggers, OmegaConf.to_container(cfg, resolve=True))
    try:
        # Joint training (the upper bound) is one stage on every domain's clouds at once.
        for t in range(state.done + 1, protocol_steps(cfg)):
            _train_domain(cfg, t, state, stores, module, buffer, run_dir, progress_bar)
            log_recall_matrix(loggers, names, state.test.R)
            if state.val.evaluated():
                log_recall_matrix(loggers, names, state.val.R, prefix="val/")
            if on_step is not None:
                on_step(t, {"test": state.test.R, "val": state.val.R})
        summary = (
            _finish(cfg, state, stores, module.parts, run_dir, loggers, t_start)
            if writer
            else {"run_dir": str(run_dir)}
        )
    except BaseException:
        finish_loggers(loggers, "failed")
        raise
    finish_loggers(loggers, "success")
    return summary


def _log_resume_point(state: _State, run_dir: Path, completed: int) -> dict[str, Any]:
    """Which logged rows a resumed run keeps: those of the finished steps, and those of the interrupted
    domain before the training step its checkpoint holds (training goes on from there, not redoing them)."""
    t = state.done + 1
    path = resume_checkpoint(run_dir / "domains" / f"{t}_{state.names[t]}") if t < len(state.names) else None
    state.resume_found[t] = path
    steps = 0
    if path is not None:
        steps = int(torch.load(path, map_location="cpu", weights_only=True, mmap=True).get("global_step", 0))
    return {
        "keep_until_step": state.step_offset if completed >= 0 else None,
        "resumed_domain": t,
        "resumed_before_step": state.step_offset + steps,
    }


def _train_domain(cfg, t, state: _State, stores, module, buffer, run_dir: Path, progress_bar: bool) -> None:
    """Domain t: fit, then the boundary (fusion → evaluate → memory update), then the checkpoint."""
    names, T, method = state.names, len(state.names), module.method
    t_dom = time.perf_counter()
    joint = is_joint(cfg)
    if joint:
        print(f"[kdfplus] joint training on all {T} domains at once: {', '.join(names)}", flush=True)
    else:
        print(f"[kdfplus] step {t + 1}/{T}: training on '{names[t]}'", flush=True)
    # Seeding per domain makes a resumed run draw the same numbers as an uninterrupted one.
    L.seed_everything(cfg.seed * 100 + t, workers=True, verbose=False)
    module.domain_id = t
    module.step_offset = state.step_offset
    if method.needs_teacher and t > 0:
        module.snapshot_teacher()  # the previous step's (fused) model, frozen
    for part in module.parts:
        part.on_domain_start(module, t)
    memory = MemoryDataset(stores, buffer) if buffer is not None and len(buffer) else None
    dm = DomainDataModule(
        stores[t],
        t,
        batch_start=cfg.batch.start,
        seed=cfg.seed,
        num_workers=cfg.data.num_workers,
        eval_batch_size=cfg.eval.batch_size,
        memory=memory,
        replay=method.replay,
        joint_stores=stores[1:] if joint else (),
    )
    expansion = BatchExpansion(
        dm.sampler, start=cfg.batch.start, rate=cfg.batch.rate, limit=cfg.batch.limit, threshold=cfg.batch.threshold
    )
    ckpt_dir = run_dir / "domains" / f"{t}_{names[t]}"
    steps = cfg.checkpoint.every_n_train_steps
    # last.ckpt every `steps` steps (and at each epoch end, which Lightning always does for save_last),
    # or once per epoch; Lightning refuses both intervals on one callback.
    checkpoint = DomainCheckpoint(
        dirpath=ckpt_dir,
        save_last=True,
        save_top_k=0,
        every_n_epochs=None if steps else 1,
        every_n_train_steps=steps,
    )
    callbacks = [expansion, CheckpointOnSigterm(), checkpoint, *([RequeueOnWarning()] if requeue_active() else [])]
    if os.environ.get("KDFPLUS_FAULT") or os.environ.get("KDFPLUS_FAULT_TRACE"):
        callbacks.append(FaultPoints())
    # Checkpoints are written atomically with a checksum and a previous copy (kdfplus_pl/checkpoints.py).
    plugins = [AtomicCheckpointIO(), *requeue_plugins().get("plugins", [])]
    trainer = instantiate(
        cfg.trainer,
        callbacks=callbacks,
        logger=False,
        default_root_dir=str(ckpt_dir),
        reload_dataloaders_every_n_epochs=1,
        plugins=plugins,
        # Our pair sampler splits each epoch over DDP ranks itself (data/sampler.py); Lightning's
        # DistributedSampler cannot be put into a batch sampler.
        use_distributed_sampler=False,
    )
    if trainer.fast_dev_run:
        resume_from = None
    elif t in state.resume_found:
        resume_from = state.resume_found.pop(t)
    else:
        resume_from = resume_checkpoint(ckpt_dir)
    if resume_from:  # inside the domain: say from where, as the protocol says after which step
        print(f"[kdfplus] resuming '{names[t]}' from {resume_from}", flush=True)
    trainer.fit(module, datamodule=dm, ckpt_path=str(resume_from) if resume_from else None)
    if trainer.interrupted:
        raise KeyboardInterrupt("training interrupted; rerun the same command to resume")
    if trainer.world_size > 1:
        sync_buffers(module)
    state.step_offset += int(trainer.global_step)
    state.nonfinite_steps += module.nonfinite_steps
    module.nonfinite_steps = 0

    # The boundary, in this order: choices on held-out data → fusion (a part's on_domain_end) → evaluate →
    # memory update. A choice reads only what the continual setting allows (evaluation.boundary_selection).
    choosers = [p for p in module.parts if p.chooses_at_boundary] if module.teacher is not None else []
    if choosers:
        selection = boundary_selection(stores, t, buffer)
        for part in choosers:
            chosen = part.choose(module, selection, t, cfg.eval.batch_size)
            print(f"[kdfplus] {part.part_name} at step {t + 1}: {chosen}", flush=True)
    for part in module.parts:
        part.on_domain_end(module, trainer, t)
    eval_domains = range(T) if cfg.eval.all_domains or joint else range(t + 1)
    for e in eval_domains:
        for split, res in _timed_eval(state, module, stores[e], cfg, progress_bar).items():
            getattr(state, split).record(t, e, names[e], res)
            if len(res["per_group"]) > 1:
                print(
                    f"[kdfplus]   {names[e]} ({_SPLIT_LABEL[split]}): "
                    + ", ".join(f"{g}={v:.1f}" for g, v in res["per_group"].items()),
                    flush=True,
                )
    if joint:
        # The joint model stands for every step of the protocol: each row of R is its scores, so
        # mR@1 (the last row's mean) is its mean Recall@1 and Forgetting is 0 by construction.
        for scores in (state.test, state.val):
            scores.R = [list(scores.R[0]) for _ in range(T)]
            scores.R1pct = [list(scores.R1pct[0]) for _ in range(T)]
        t = T - 1
    state.batch_history[names[t]] = expansion.history
    if not trainer.fast_dev_run:
        row = {f"recall_at_1/{names[e]}": state.test.R[t][e] for e in eval_domains if state.test.R[t][e] is not None}
        row.update(
            {f"val/recall_at_1/{names[e]}": state.val.R[t][e] for e in eval_domains if state.val.R[t][e] is not None}
        )
        for lg in module.protocol_loggers:
            lg.log_metrics({"step": float(t + 1), **row}, step=state.step_offset)
            lg.save()
    print(
        f"[kdfplus] after step {t + 1}: "
        + ", ".join(_step_line(names[e], state.test.R[t][e], state.val.R[t][e]) for e in eval_domains)
        + f"  ({time.perf_counter() - t_dom:.0f} s)",
        flush=True,
    )
    if buffer is not None:
        MemoryUpdate(method, buffer, cfg.seed).on_domain_end(trainer, module, dm, t)
        print(
            f"[kdfplus] memory after step {t + 1}: "
            + ", ".join(f"{names[d]}={c}" for d, c in buffer.counts().items())
            + " pairs",
            flush=True,
        )

    state.done = t
    if trainer.is_global_zero:
        save_checked(state.checkpoint(module, buffer), run_dir / "protocol" / f"step_{t}.pt")
        atomic_write_text(run_dir / "progress.json", json.dumps({"completed": t, "domains": names}))
        if not cfg.checkpoint.get("keep_domain_checkpoints", False):
            for k in range(t):  # every earlier domain: a kill right after a step file leaves one behind
                prune_domain_checkpoints(run_dir / "domains" / f"{k}_{names[k]}")
    if trainer.world_size > 1:
        trainer.strategy.barrier("protocol step saved")  # no rank starts the next step before the file is there


_SPLIT_LABEL = {"test": "test", "val": "validation"}


def _timed_eval(state: _State, module, store: DomainStore, cfg: DictConfig, progress: bool) -> dict[str, dict]:
    """The splits ``eval.split`` names that this store has, from one embedding pass (evaluate_splits)."""
    splits = [s for s in eval_splits(cfg) if s == "test" or store.has_validation]
    t0 = time.perf_counter()
    res = evaluate_splits(module, store, cfg.eval.batch_size, progress, splits)
    state.eval_seconds += time.perf_counter() - t0
    return res


def _num(v: float | None) -> str:
    return "—" if v is None else f"{v:.1f}"


def _step_line(name: str, test: float | None, val: float | None) -> str:
    """``oxford R@1=80.1 (val 78.4)``: the test figure, and the validation one beside it."""
    parts = [f"R@1={_num(test)}"] if test is not None else []
    if val is not None:
        parts.append(f"(val {_num(val)})" if parts else f"val R@1={_num(val)}")
    return f"{name} " + " ".join(parts)


def _check_validation(cfg: DictConfig, stores: list[DomainStore]) -> None:
    """eval.split=val needs every domain's validation split; say which store lacks one before training."""
    if "val" in eval_splits(cfg) and "test" not in eval_splits(cfg):
        missing = [st.name for st in stores if not st.has_validation]
        if missing:
            raise ConfigError(
                f"eval.split=val, but the domain(s) {missing} have no validation split (prepared with "
                "validation.fraction=0). Fix: data.validation.fraction=0.1 (the default), or "
                "eval.split=test."
            )


def _check_boundary_choices(module: ContinualLPRModule, stores: list[DomainStore]) -> None:
    """A part that chooses at the boundaries (method.fusion.alpha=auto) reads each later domain's
    validation split: a store without one fails before training, naming the fix."""
    choosers = [p.part_name for p in module.parts if p.chooses_at_boundary]
    missing = [st.name for st in stores[1:] if not st.has_validation]
    if choosers and missing:
        raise ConfigError(
            f"method '{module.method.name}': {choosers} choose a setting at each boundary on the "
            f"validation split, but the domain(s) {missing} have none (validation.fraction=0). Fix: "
            "data.validation.fraction=0.1 (the default), or a fixed setting (method.fusion.alpha=0.5)."
        )


def prune_domain_checkpoints(ckpt_dir: Path) -> None:
    """Delete a finished domain's Lightning checkpoints once the next step's protocol checkpoint exists.

    Resuming never reads them again: the protocol resumes from ``step_<t>.pt``, and a damaged latest
    step file falls back one step, which needs only the latest finished domain's ``last.ckpt``. A run
    of full PointNetVLAD with KDF+ kept about 0.6 GB of them per domain (``last.ckpt`` and its ``.prev``, with
    Adam's moments and the teacher); an Optuna sweep multiplies that by its trials.
    ``checkpoint.keep_domain_checkpoints=true`` keeps them (tools/fusion_probe.py reads them).
    """
    for f in ckpt_dir.iterdir() if ckpt_dir.is_dir() else ():
        # Files set aside as damaged (``*.corrupt``) stay for the user to inspect.
        if f.is_file() and f.name.endswith((".ckpt", ".ckpt.prev", ".sha256", ".tmp")):
            f.unlink(missing_ok=True)


def sync_buffers(module: torch.nn.Module) -> None:
    """Rank 0's buffers (BatchNorm statistics) on every rank after a domain's fit.

    DDP keeps the parameters equal but each rank's BatchNorm statistics move on its own batches after
    DDP's last broadcast, so without this the ranks would fuse, evaluate and snapshot slightly
    different models (measured: up to 1.9 R@1 apart on the tiny protocol).
    """
    import torch.distributed as dist

    for b in module.buffers():
        dist.broadcast(b.data, src=0)


def peak_memory_mb() -> dict[str, float]:
    """Peak resident memory of this process and of its largest finished child (data workers, generation)."""
    import resource
    import sys

    kb = 1024.0**2 if sys.platform == "darwin" else 1024.0  # ru_maxrss: bytes on macOS, kilobytes on Linux
    return {
        "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / kb,
        "peak_rss_children_mb": resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / kb,
    }


def _finish(
    cfg: DictConfig,
    state: _State,
    stores: list[DomainStore],
    module_parts: list,
    run_dir: Path,
    loggers: list,
    t_start: float,
) -> dict[str, Any]:
    """results.json over the completed steps (test figures at the top level, the validation split's in
    its ``val`` block), plots and the printed tables."""
    names, T = state.names, len(state.names)
    k = state.done + 1
    # The joint upper bound is its own row in the tables ("Joint" in the paper's), not fine-tuning.
    method = "joint" if is_joint(cfg) else cfg.method.name

    # A run stopped early (protocol.stop_after) reports the protocol of its first k domains.
    def first_k(M: list[list[float | None]]) -> list[list[float | None]]:
        return [row[:k] for row in M[:k]]

    def first(v: list | None) -> list | None:
        return None if v is None else v[:k]

    R, R_val = first_k(state.test.R), first_k(state.val.R)
    val = None
    if state.val.evaluated():
        val = {
            **recall_summary(names[:k], R_val, first_k(state.val.R1pct)),
            "untrained_recall_at_1": first(state.val.untrained),
            "recall_at_1_per_group": state.val.per_group,
        }
    results = write_results_json(
        run_dir / "results.json",
        domains=names[:k],
        recall_at_1=R,
        recall_at_1pct=first_k(state.test.R1pct),
        method=method,
        backbone=cfg.backbone.name,
        seed=int(cfg.seed),
        config=OmegaConf.to_container(cfg, resolve=True),
        extra={
            "val": val,
            "eval_split": str(cfg.eval.get("split", "both")),
            "batch_size_history": state.batch_history,
            "run_dir": str(run_dir),
            "untrained_recall_at_1": first(state.test.untrained),
            "wall_time_s": time.perf_counter() - t_start,
            "completed_steps": k,
            "protocol_domains": names,
            "train_steps": state.step_offset,
            "recall_at_1_per_group": state.test.per_group,
            "nonfinite_steps_skipped": state.nonfinite_steps,
            "parts": {p.part_name: p.summary() for p in module_parts if p.summary()},
            "eval_time_s": state.eval_seconds,
            "machine": machine_info(),
            "code_commit": code_commit(),
            "generator_version": generator_version([st.manifest for st in stores]),
            **peak_memory_mb(),
        },
    )
    tested = state.test.evaluated()
    heatmap = None
    if tested:
        heatmap = plot_recall_heatmap(
            names[:k], R, run_dir / "recall_matrix.png", title=f"{method} / {cfg.backbone.name}: Recall@1, test sets"
        )
        plot_curves(names[:k], R, run_dir / "curves.png")
    if val is not None:
        val_heatmap = plot_recall_heatmap(
            names[:k],
            R_val,
            run_dir / "recall_matrix_val.png",
            title=f"{method} / {cfg.backbone.name}: Recall@1, validation split",
        )
        log_recall_matrix(loggers, names[:k], R_val, heatmap_png=val_heatmap, prefix="val/")
        heatmap = heatmap or val_heatmap
    log_recall_matrix(loggers, names[:k], R, heatmap_png=heatmap if tested else None, summary=results)
    if tested:
        print(format_recall_table(names[:k], R, title="test sets (the published protocol)"), flush=True)
    if val is not None:
        print(format_recall_table(names[:k], R_val, title="validation split (what settings are chosen on)"), flush=True)
    if k < T:
        print(f"[kdfplus] stopped after step {k}/{T} (protocol.stop_after); rerun without it to continue.", flush=True)
    print(f"[kdfplus] results: {run_dir / 'results.json'}  heatmap: {heatmap}", flush=True)
    print(
        f"[kdfplus] wall time {results['wall_time_s']:.0f} s, peak memory {results['peak_rss_mb']:.0f} MB "
        f"(largest child process {results['peak_rss_children_mb']:.0f} MB)",
        flush=True,
    )
    return {"run_dir": str(run_dir), **results}
