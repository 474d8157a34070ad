"""kdfplus-sweep: Optuna studies over protocol runs, one worker per process, any number of workers.

    kdfplus-sweep worker kdf_plus [hydra overrides...]      # ask → run the protocol in-process → tell
    kdfplus-sweep reap kdf_plus --grace 900                  # fail trials whose worker is gone, re-enqueue them
    kdfplus-sweep summary kdf_plus                           # best trials / Pareto front, plots

A study is described by ``sweeps/<name>.yaml``: objectives (keys of results.json) and their
directions, sampler, pruner, the cheap-proxy overrides every trial gets, and the search space in
Hydra's override syntax (``interval(a, b)``, ``tag(log, interval(a, b))``, ``choice(...)``,
``range(...)``), parsed by Hydra's own override parser.

Optuna is used directly (not the Hydra Optuna sweeper plugin, whose last release needs Optuna < 3, has
no journal storage and waits for whole batches of trials). Storage: a journal file with its file lock
(local disk or a cluster's shared file system; the default) or any RDB URL. Workers never wait on one
another.

Requeue safety: right after ``ask`` a worker writes its trial number and params into its worker folder
(named from the SLURM array task, so a requeued task finds it) and keeps a heartbeat file fresh while
the trial runs. A restarted worker finishes its own trial (the protocol resumes from its checkpoints in
the trial's run folder) instead of asking for a new one; ``reap`` fails only trials whose heartbeat is
older than a grace period and re-enqueues their params; a worker whose trial was reaped asks again and
so picks up those same params. Under DDP only rank 0 talks to Optuna; the other ranks read the trial
from rank 0's worker folder and share its run folder.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import socket
import sys
import threading
import time
import zlib
from pathlib import Path
from typing import Any

import yaml

from kdfplus_pl.errors import ConfigError, KdfError
from kdfplus_pl.utils import process_rank

FINISHED = ("COMPLETE", "PRUNED", "FAIL")


# --------------------------------------------------------------------------- search space
def parse_space(params: dict[str, str]) -> dict[str, Any]:
    """Optuna distributions from Hydra-override-like strings (via Hydra's override parser)."""
    import optuna.distributions as D
    from hydra.core.override_parser.overrides_parser import OverridesParser
    from hydra.core.override_parser.types import ChoiceSweep, IntervalSweep, RangeSweep

    parser = OverridesParser.create()
    space = {}
    for key, expr in params.items():
        try:
            value = parser.parse_override(f"{key}={expr}").value()
        except Exception as exc:  # Hydra raises its own OverrideParseException
            raise ConfigError(f"sweep parameter {key}: cannot parse {expr!r} ({exc}).") from exc
        if isinstance(value, IntervalSweep):
            log = "log" in (value.tags or set())
            lo, hi = value.start, value.end
            if isinstance(lo, int) and isinstance(hi, int) and not log:
                space[key] = D.IntDistribution(lo, hi)
            else:
                space[key] = D.FloatDistribution(float(lo), float(hi), log=log)
        elif isinstance(value, ChoiceSweep):
            space[key] = D.CategoricalDistribution(list(value.list))
        elif isinstance(value, RangeSweep):
            space[key] = D.CategoricalDistribution(list(range(int(value.start), int(value.stop), int(value.step))))
        else:
            raise ConfigError(f"sweep parameter {key}: {expr!r} is not a sweep (use interval(), choice() or range()).")
    return space


def load_spec(name: str, sweeps_dir: str | Path | None = None) -> dict[str, Any]:
    path = Path(name)
    if not path.suffix:
        root = Path(sweeps_dir) if sweeps_dir else Path(__file__).resolve().parent.parent / "sweeps"
        path = root / f"{name}.yaml"
    if not path.exists():
        raise ConfigError(f"sweep spec {path} does not exist. Fix: name one of sweeps/*.yaml or give a path.")
    spec = yaml.safe_load(path.read_text()) or {}
    spec.setdefault("study_name", path.stem)
    objectives = spec.get("objectives") or ["mean_recall_at_1"]
    directions = spec.get("directions") or ["maximize"] * len(objectives)
    if len(objectives) != len(directions):
        raise ConfigError(f"{path}: objectives {objectives} and directions {directions} differ in length.")
    spec["objectives"], spec["directions"] = objectives, directions
    spec["space"] = parse_space(spec.get("params") or {})
    return spec


def _sampler(spec: dict[str, Any]):
    import optuna

    cfg = dict(spec.get("sampler") or {})
    name = cfg.pop("name", "tpe")
    kinds = {"tpe": optuna.samplers.TPESampler, "nsga2": optuna.samplers.NSGAIISampler,
             "random": optuna.samplers.RandomSampler}
    if name not in kinds:
        raise ConfigError(f"sweep sampler {name!r} is unknown: choose one of {sorted(kinds)}.")
    if "seed" in cfg and cfg["seed"] is not None:
        # Each worker its own stream, or parallel workers would propose the same points.
        cfg["seed"] = int(cfg["seed"]) + zlib.crc32(worker_id().encode()) % 10_000
    return kinds[name](**cfg)


def _pruner(spec: dict[str, Any]):
    import optuna

    if len(spec["objectives"]) > 1:
        return optuna.pruners.NopPruner()  # Optuna's pruners do not support multi-objective studies
    cfg = dict(spec.get("pruner") or {"name": "none"})
    name = cfg.pop("name", "none")
    if name == "none":
        return optuna.pruners.NopPruner()
    if name == "median":
        return optuna.pruners.MedianPruner(**cfg)
    raise ConfigError(f"sweep pruner {name!r} is unknown: choose none or median.")


def storage_for(spec: dict[str, Any], storage: str | None, root: Path):
    """An RDB URL as given, else a journal file (default: <root>/<study>.journal) with its file lock."""
    from optuna.storages import JournalStorage
    from optuna.storages.journal import JournalFileBackend, JournalFileOpenLock

    target = storage or spec.get("storage") or str(root / f"{spec['study_name']}.journal")
    if "://" in target:
        return target
    Path(target).parent.mkdir(parents=True, exist_ok=True)
    return JournalStorage(JournalFileBackend(target, lock_obj=JournalFileOpenLock(target)))


def open_study(spec: dict[str, Any], storage):
    import optuna

    return optuna.create_study(storage=storage, study_name=spec["study_name"], directions=spec["directions"],
                               sampler=_sampler(spec), pruner=_pruner(spec), load_if_exists=True)


# ------------------------------------------------------------------------------- workers
def worker_id() -> str:
    if os.environ.get("KDFPLUS_WORKER_ID"):
        return os.environ["KDFPLUS_WORKER_ID"]
    if os.environ.get("SLURM_ARRAY_JOB_ID"):
        return f"slurm-{os.environ['SLURM_ARRAY_JOB_ID']}_{os.environ.get('SLURM_ARRAY_TASK_ID', '0')}"
    if os.environ.get("SLURM_JOB_ID"):
        return f"slurm-{os.environ['SLURM_JOB_ID']}"
    return f"{socket.gethostname()}-{os.getpid()}"


class Heartbeat:
    """Touches a file every ``period`` seconds while a trial runs (what ``reap`` reads)."""

    def __init__(self, path: Path, period: float = 30.0):
        self.path, self.period = path, period
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._beat, daemon=True)

    def _beat(self) -> None:
        while not self._stop.is_set():
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self.path.touch()
            self._stop.wait(self.period)

    def __enter__(self):
        self._thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self._stop.set()
        self._thread.join(timeout=5)


def _compose(overrides: list[str]):
    from hydra import compose, initialize_config_dir
    from hydra.core.global_hydra import GlobalHydra

    from kdfplus_pl.cli import config_dir

    GlobalHydra.instance().clear()
    with initialize_config_dir(config_dir=config_dir(), version_base="1.3"):
        cfg = compose("train", overrides=overrides)
    GlobalHydra.instance().clear()
    return cfg


def _override(key: str, value: Any) -> str:
    return f"{key}={json.dumps(value) if isinstance(value, str) else value}"


def run_trial(spec, params: dict[str, Any], number: int, overrides: list[str], root: Path, trial=None) -> list[float]:
    """One protocol run for a trial; returns the objectives read from its results.json."""
    import optuna

    from kdfplus_pl.protocol import run

    run_dir = root / "trials" / f"{number:04d}"
    cfg = _compose([*(spec.get("overrides") or []), *overrides, *(_override(k, v) for k, v in params.items()),
                    f"output.run_dir={run_dir}", f"+sweep.study={spec['study_name']}", f"+sweep.trial={number}"])

    def report(t: int, R: list) -> None:
        if trial is None:
            return
        seen = [v for v in R[t][: t + 1] if v is not None]
        trial.report(sum(seen) / len(seen), step=t)  # mR@1 over the domains seen so far
        if trial.should_prune():
            raise optuna.TrialPruned(f"pruned after step {t + 1}")

    summary = run(cfg, on_step=report if len(spec["objectives"]) == 1 else None)
    values = [float(summary[k]) for k in spec["objectives"]]
    if any(math.isnan(v) or math.isinf(v) for v in values):
        raise ValueError(f"objective is not finite: {dict(zip(spec['objectives'], values))}")
    return values


def worker(spec, storage, root: Path, overrides: list[str], n_trials: int, max_trials: int | None = None) -> int:
    """Ask → run → tell until the study holds ``n_trials`` trials; returns how many this worker ran."""
    import optuna
    from optuna.trial import TrialState

    study = open_study(spec, storage)
    wdir = root / "workers" / worker_id()
    record = wdir / "current_trial.json"
    if process_rank() > 0:  # DDP ranks > 0: follow rank 0's trial, never talk to Optuna
        for _ in range(600):
            if record.exists():
                rec = json.loads(record.read_text())
                run_trial(spec, rec["params"], rec["number"], overrides, root)
                return 0
            time.sleep(1)
        raise KdfError(f"rank {process_rank()}: no trial record appeared in {wdir} within 10 minutes.")
    ran = 0
    while max_trials is None or ran < max_trials:
        trial = None
        if record.exists():
            rec = json.loads(record.read_text())
            frozen = study._storage.get_trial(study._storage.get_trial_id_from_study_id_trial_number(study._study_id, rec["number"]))
            if frozen.state == TrialState.RUNNING:
                trial = optuna.trial.Trial(study, frozen._trial_id)  # our own trial, after a requeue: finish it
                print(f"[kdfplus-sweep] resuming trial {rec['number']}", flush=True)
            record.unlink()  # finished elsewhere or reaped: ask again (reaped params were re-enqueued)
        if trial is None:
            counted = [t for t in study.get_trials(deepcopy=False) if t.state != TrialState.WAITING]
            if len(counted) >= n_trials:
                break
            trial = study.ask(spec["space"])
        params = {k: trial.params[k] for k in spec["space"]}
        wdir.mkdir(parents=True, exist_ok=True)
        record.write_text(json.dumps({"number": trial.number, "params": params}))
        trial.set_user_attr("run_dir", str(root / "trials" / f"{trial.number:04d}"))
        trial.set_user_attr("worker", worker_id())
        try:
            with Heartbeat(root / "heartbeats" / f"trial_{trial.number:04d}"):
                values = run_trial(spec, params, trial.number, overrides, root, trial)
            study.tell(trial.number, values if len(values) > 1 else values[0])
            print(f"[kdfplus-sweep] trial {trial.number} {params} → {values}", flush=True)
        except optuna.TrialPruned as exc:
            study.tell(trial.number, state=TrialState.PRUNED)
            print(f"[kdfplus-sweep] trial {trial.number} {exc}", flush=True)
        except Exception as exc:  # a crash or NaN fails this trial; the study goes on
            study.tell(trial.number, state=TrialState.FAIL)
            print(f"[kdfplus-sweep] trial {trial.number} failed: {type(exc).__name__}: {exc}", file=sys.stderr, flush=True)
        record.unlink(missing_ok=True)
        ran += 1
    return ran


def reap(spec, storage, root: Path, grace: float) -> list[int]:
    """Fail RUNNING trials whose heartbeat is older than ``grace`` seconds; re-enqueue their params."""
    from optuna.trial import TrialState

    study = open_study(spec, storage)
    reaped = []
    now = time.time()
    for t in study.get_trials(deepcopy=False, states=(TrialState.RUNNING,)):
        beat = root / "heartbeats" / f"trial_{t.number:04d}"
        age = now - beat.stat().st_mtime if beat.exists() else now - t.datetime_start.timestamp()
        if age > grace:
            study.tell(t.number, state=TrialState.FAIL)
            study.enqueue_trial(t.params, user_attrs={"reaped_from": t.number})
            reaped.append(t.number)
    return reaped


def summary(spec, storage, root: Path, storage_arg: str | None) -> dict[str, Any]:
    """Print the best trial(s) or the Pareto front; write plots next to the study."""
    import matplotlib

    matplotlib.use("Agg")
    import optuna
    from optuna.trial import TrialState
    from optuna.visualization import matplotlib as vis

    study = open_study(spec, storage)
    complete = study.get_trials(deepcopy=False, states=(TrialState.COMPLETE,))
    counts = {s.name: len(study.get_trials(deepcopy=False, states=(s,))) for s in TrialState}
    print(f"study {spec['study_name']}: " + ", ".join(f"{k.lower()}={v}" for k, v in counts.items() if v))
    out = {"counts": counts, "best": []}
    for t in study.best_trials if complete else []:
        print(f"  trial {t.number}: {dict(zip(spec['objectives'], t.values))}  params {t.params}")
        out["best"].append({"number": t.number, "values": t.values, "params": t.params})
    plots = root / "plots"
    plots.mkdir(parents=True, exist_ok=True)
    figures = []
    if len(spec["objectives"]) == 1 and complete:
        figures.append(("optimization_history", lambda: vis.plot_optimization_history(study)))
        if len(complete) >= 2:
            figures.append(("param_importances", lambda: vis.plot_param_importances(study)))
    elif complete:
        figures.append(("pareto_front", lambda: vis.plot_pareto_front(study, target_names=spec["objectives"])))
    import warnings

    for name, make in figures:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", optuna.exceptions.ExperimentalWarning)
            ax = make()
        ax.figure.savefig(plots / f"{name}.png", dpi=120, bbox_inches="tight")
        out.setdefault("plots", []).append(str(plots / f"{name}.png"))
    target = storage_arg or spec.get("storage") or str(root / f"{spec['study_name']}.journal")
    print(f"plots: {plots}\nto browse: pip install optuna-dashboard && optuna-dashboard {target}")
    return out


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(prog="kdfplus-sweep", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("command", choices=["worker", "reap", "summary"])
    ap.add_argument("study", help="a sweeps/<name>.yaml name or a path to one")
    ap.add_argument("--storage", help="RDB URL or journal file path (default: <root>/<study>.journal)")
    ap.add_argument("--root", help="sweep folder (default: outputs/sweeps/<study>)")
    ap.add_argument("--n-trials", type=int, help="stop asking once the study holds this many trials")
    ap.add_argument("--max-trials", type=int, help="this worker runs at most this many trials")
    ap.add_argument("--grace", type=float, default=900.0, help="reap: heartbeat age in seconds (default 900)")
    args, overrides = ap.parse_known_args(argv)
    os.environ.setdefault("WANDB_MODE", "offline")
    try:
        spec = load_spec(args.study)
        root = Path(args.root or Path("outputs") / "sweeps" / spec["study_name"])
        storage = storage_for(spec, args.storage, root)
        if args.command == "worker":
            worker(spec, storage, root, overrides, args.n_trials or int(spec.get("n_trials", 20)), args.max_trials)
        elif args.command == "reap":
            print(f"reaped trials: {reap(spec, storage, root, args.grace)}")
        else:
            summary(spec, storage, root, args.storage)
    except KdfError as exc:
        print(f"kdfplus-sweep: error: {exc}", file=sys.stderr)
        sys.exit(2)


if __name__ == "__main__":
    main()
