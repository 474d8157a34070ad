"""kdfplus-sweep: Optuna studies over protocol runs, one worker per process, any number of workers.

    kdfplus-sweep worker kdf_plus [hydra overrides...]      # ask → run the protocol in-process → tell
    kdfplus-sweep reap kdf_plus --grace 900                  # fail trials whose worker is gone, re-enqueue them
    kdfplus-sweep summary kdf_plus                           # best trials / Pareto front, plots

A study is described by ``sweeps/<name>.yaml``: objectives (numeric keys of results.json) and their
directions, sampler, pruner, the cheap-proxy overrides every trial gets, and the search space in
Hydra's override syntax (``interval(a, b)``, ``tag(log, interval(a, b))``, ``tag(int, interval(a, b))``,
``choice(...)``, ``range(...)``), parsed by Hydra's own override parser. A mistake in the spec is a
ConfigError naming the file and the key when the spec is loaded.

Optuna is used directly (not the Hydra Optuna sweeper plugin, whose last release needs Optuna < 3, has
no journal storage and waits for whole batches of trials). Storage: a journal file with its file lock
(local disk or a cluster's shared file system; the default) or any RDB URL. Workers never wait on one
another. ``reap`` and ``summary`` only open an existing study: a wrong ``--root`` is an error, not an
empty study.

Before its first trial a worker composes and checks one trial's config (the space's lower corner plus
the spec's and the command line's overrides): a typo in an override is an error (exit code 2) before
any trial exists, not a study full of failed trials. A worker also stops after ``--max-failures``
trials in a row failed. Each trial runs on one device in one process: a worker refuses
``trainer.devices`` > 1 (run more workers, e.g. more array tasks, for more trials at once).

Requeue safety: right after ``ask`` a worker writes its trial number and params into its worker folder
(named from the SLURM array task, so a requeued task finds it) and keeps a heartbeat file fresh while
the trial runs. A restarted worker finishes its own trial (the protocol resumes from its checkpoints in
the trial's run folder) instead of asking for a new one; ``reap`` fails only trials whose heartbeat is
older than a grace period and re-enqueues their params; a worker whose trial was reaped asks again and
so picks up those same params (a worker still alive when its trial was reaped notes it and goes on).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import re
import socket
import sys
import threading
import time
import zlib
from pathlib import Path
from typing import Any

import yaml

from kdfplus_pl.errors import ConfigError, KdfError
from kdfplus_pl.requeue import requeue_on_warning
from kdfplus_pl.utils import process_rank, slurm_job

FINISHED = ("COMPLETE", "PRUNED", "FAIL")
SPEC_KEYS = (
    "study_name",
    "objectives",
    "directions",
    "n_trials",
    "sampler",
    "pruner",
    "overrides",
    "params",
    "storage",
)
# The numeric results of a protocol run (its summary / results.json): report.write_results_json's metrics
# and protocol.results.finish's extras, ``val.<key>`` for the validation split's block. Neither module exposes
# them as a list, so this is the one place; test_local_sweep_three_trials_kdf_plus checks it against a
# real run's results.json.
TEST_OBJECTIVES = ("mean_recall_at_1", "forgetting", "forgetting_common")  # figures of the test sets
VAL_OBJECTIVES = tuple(f"val.{k}" for k in TEST_OBJECTIVES)  # the same figures on the validation split
OBJECTIVE_KEYS = (
    *VAL_OBJECTIVES,
    *TEST_OBJECTIVES,
    "wall_time_s",
    "eval_time_s",
    "train_steps",
    "completed_steps",
    "nonfinite_steps_skipped",
    "peak_rss_mb",
    "peak_rss_children_mb",
)
# The one way to rank trials on test figures; the study records that it was given.
TUNE_ON_TEST_FLAG = "--tune-on-test-sets"
DIRECTIONS = ("maximize", "minimize")


# --------------------------------------------------------------------------- search space
def _interval(key: str, value, where: str):
    import optuna.distributions as D

    tags = set(value.tags or ())
    if tags - {"log", "int"}:
        raise ConfigError(
            f"{where} {key}: unknown tag(s) {sorted(tags - {'log', 'int'})}; an interval takes log and int."
        )
    log, lo, hi = "log" in tags, value.start, value.end
    # Hydra parses interval bounds as floats: tag(int, ...) (or int(interval(...))) asks for integers.
    if "int" in tags or (isinstance(lo, int) and isinstance(hi, int)):
        if lo != int(lo) or hi != int(hi):
            raise ConfigError(f"{where} {key}: an integer interval needs whole bounds, got interval({lo}, {hi}).")
        lo, hi, kind = int(lo), int(hi), D.IntDistribution
    else:
        lo, hi, kind = float(lo), float(hi), D.FloatDistribution
    if lo > hi:
        raise ConfigError(f"{where} {key}: interval({lo}, {hi}) is reversed. Fix: interval({hi}, {lo}).")
    if log and lo <= 0:
        raise ConfigError(
            f"{where} {key}: a log interval needs a lower bound > 0, got interval({lo}, {hi}). "
            f"Fix: a positive lower bound (e.g. {hi / 100:g}) or drop the log tag."
        )
    return kind(lo, hi, log=log)


def _range(key: str, value, where: str) -> list[int]:
    bounds = (value.start, value.stop, value.step)
    # int() would truncate range(0.1, 0.5, 0.1) to range(0, 0, 0).
    if any(b != int(b) for b in bounds):
        raise ConfigError(
            f"{where} {key}: range() takes integers here, got range{bounds}. For floats use "
            "choice(...) or interval(...)."
        )
    values = list(range(*(int(b) for b in bounds)))
    if not values:
        raise ConfigError(f"{where} {key}: range{bounds} is empty. Fix: range(start, stop[, step]) with start < stop.")
    return values


def parse_space(params: dict[str, str], where: str = "sweep parameter") -> dict[str, Any]:
    """Optuna distributions from Hydra-override-like strings (via Hydra's override parser)."""
    import optuna.distributions as D
    from hydra.core.override_parser.overrides_parser import OverridesParser
    from hydra.core.override_parser.types import ChoiceSweep, IntervalSweep, RangeSweep

    if not isinstance(params, dict):
        raise ConfigError(f"{where}s: params is a mapping of config keys to sweeps, got {params!r}.")
    parser = OverridesParser.create()
    space = {}
    for key, expr in params.items():
        try:
            value = parser.parse_override(f"{key}={expr}").value()
        except Exception as exc:  # Hydra raises its own OverrideParseException
            raise ConfigError(f"{where} {key}: cannot parse {expr!r} ({exc}).") from exc
        if isinstance(value, (ChoiceSweep, RangeSweep)) and value.tags:
            raise ConfigError(f"{where} {key}: tags apply to interval() only, not to {expr!r}.")
        try:
            if isinstance(value, IntervalSweep):
                space[key] = _interval(key, value, where)
            elif isinstance(value, ChoiceSweep):
                space[key] = D.CategoricalDistribution(list(value.list))
            elif isinstance(value, RangeSweep):
                space[key] = D.CategoricalDistribution(_range(key, value, where))
            else:
                raise ConfigError(f"{where} {key}: {expr!r} is not a sweep (use interval(), choice() or range()).")
        except ValueError as exc:  # what Optuna's distributions refuse that the checks above missed
            raise ConfigError(f"{where} {key}: {expr!r}: {exc}") from exc
    return space


def _read_spec(path: Path) -> dict[str, Any]:
    try:
        spec = yaml.safe_load(path.read_text()) or {}
    except yaml.YAMLError as exc:
        raise ConfigError(f"{path}: not valid YAML ({exc}). Fix the syntax where it points.") from exc
    if not isinstance(spec, dict):
        raise ConfigError(
            f"{path}: a sweep spec is a mapping with the keys {list(SPEC_KEYS)}, not {type(spec).__name__}."
        )
    unknown = sorted(set(spec) - set(SPEC_KEYS))
    if unknown:  # a misspelt `params:` would otherwise sweep nothing
        raise ConfigError(f"{path}: unknown key(s) {unknown}; a sweep spec takes {list(SPEC_KEYS)}.")
    return spec


def _check_goals(path: Path, objectives, directions) -> None:
    """objectives: numeric keys of results.json; directions: one maximize/minimize each."""
    for key, items in (("objectives", objectives), ("directions", directions)):
        if not isinstance(items, list) or not items:
            raise ConfigError(f"{path}: {key} must be a non-empty list, got {items!r}.")
    bad = [o for o in objectives if o not in OBJECTIVE_KEYS]
    if bad:
        raise ConfigError(
            f"{path}: objectives {bad} are not numeric keys of a run's results.json. "
            f"Choose from {list(OBJECTIVE_KEYS)}."
        )
    bad = [d for d in directions if d not in DIRECTIONS]
    if bad:
        raise ConfigError(f"{path}: directions {bad}: each direction is one of {list(DIRECTIONS)}.")
    if len(objectives) != len(directions):
        raise ConfigError(f"{path}: objectives {objectives} and directions {directions} differ in length.")


def load_spec(name: str, sweeps_dir: str | Path | None = None) -> dict[str, Any]:
    path = Path(name)
    if not path.suffix:
        root = Path(sweeps_dir) if sweeps_dir else Path(__file__).resolve().parent.parent / "sweeps"
        path = root / f"{name}.yaml"
    if not path.exists():
        raise ConfigError(f"sweep spec {path} does not exist. Fix: name one of sweeps/*.yaml or give a path.")
    spec = _read_spec(path)
    spec.setdefault("study_name", path.stem)
    if not isinstance(spec["study_name"], str) or not spec["study_name"]:
        raise ConfigError(f"{path}: study_name={spec['study_name']!r} must be a non-empty string.")
    spec["path"] = str(path)  # for the messages of later errors
    objectives = spec.get("objectives") or ["val.mean_recall_at_1"]
    directions = spec.get("directions") or ["maximize"] * (len(objectives) if isinstance(objectives, list) else 1)
    _check_goals(path, objectives, directions)
    spec["objectives"], spec["directions"] = objectives, directions
    overrides = spec.get("overrides") or []
    if not isinstance(overrides, list) or not all(isinstance(o, str) for o in overrides):
        raise ConfigError(f"{path}: overrides must be a list of Hydra overrides (key=value), got {overrides!r}.")
    n = spec.get("n_trials", 20)
    if isinstance(n, bool) or not isinstance(n, int) or n < 1:
        raise ConfigError(f"{path}: n_trials={n!r} must be an integer >= 1.")
    spec["space"] = parse_space(spec.get("params") or {}, where=f"{path}: parameter")
    # Bad sampler / pruner settings fail here, naming the file, not when a worker opens the study.
    _sampler(spec)
    _pruner(spec)
    return spec


def _build(kinds: dict, cfg: dict, default: str, where: str):
    """``kinds[cfg['name']](**rest)``; an unknown name, keyword or value is a ConfigError naming ``where``."""
    cfg = dict(cfg)
    name = cfg.pop("name", default)
    if name not in kinds:
        raise ConfigError(f"{where}: name {name!r} is unknown. Choose one of {sorted(kinds)}.")
    try:
        return kinds[name](**cfg)
    except (TypeError, ValueError) as exc:  # an unknown keyword; a value Optuna refuses (population_size=1)
        raise ConfigError(
            f"{where}: {exc}. Fix: its keys besides name are the arguments of Optuna's {kinds[name].__name__}."
        ) from exc


def _sampler(spec: dict[str, Any]):
    import optuna

    cfg = spec.get("sampler") or {}
    where = f"{spec.get('path', 'sweep spec')}: sampler"
    if not isinstance(cfg, dict):
        raise ConfigError(f"{where} must be a mapping like {{name: tpe, seed: 0}}, got {cfg!r}.")
    cfg = dict(cfg)
    if cfg.get("seed") is not None:
        if isinstance(cfg["seed"], bool) or not isinstance(cfg["seed"], int):
            raise ConfigError(f"{where}: seed={cfg['seed']!r} must be an integer (or null).")
        # Each worker its own stream, or parallel workers would propose the same points.
        cfg["seed"] = cfg["seed"] + zlib.crc32(worker_id().encode()) % 10_000
    kinds = {
        "tpe": optuna.samplers.TPESampler,
        "nsga2": optuna.samplers.NSGAIISampler,
        "random": optuna.samplers.RandomSampler,
    }
    return _build(kinds, cfg, "tpe", where)


def _pruner(spec: dict[str, Any]):
    import optuna

    cfg = spec.get("pruner") or {"name": "none"}
    where = f"{spec.get('path', 'sweep spec')}: pruner"
    if not isinstance(cfg, dict):
        raise ConfigError(f"{where} must be a mapping like {{name: median, n_startup_trials: 4}}, got {cfg!r}.")
    pruner = _build({"none": optuna.pruners.NopPruner, "median": optuna.pruners.MedianPruner}, cfg, "none", where)
    if len(spec["objectives"]) > 1:
        return optuna.pruners.NopPruner()  # Optuna's pruners do not support multi-objective studies
    return pruner


def storage_target(spec: dict[str, Any], storage: str | None, root: Path) -> str:
    return storage or spec.get("storage") or str(root / f"{spec['study_name']}.journal")


def storage_for(spec: dict[str, Any], storage: str | None, root: Path, create: bool = True):
    """An RDB URL as given, else a journal file (default: <root>/<study>.journal) with its file lock.

    ``create=False`` (reap, summary): a journal file that does not exist is an error, not a new empty one."""
    from optuna.storages import JournalStorage
    from optuna.storages.journal import JournalFileBackend, JournalFileOpenLock

    target = storage_target(spec, storage, root)
    if "://" in target:
        return target
    if not create and not Path(target).exists():
        raise ConfigError(
            f"the journal {target} does not exist, so there is no study {spec['study_name']!r} to read. "
            "Fix: pass the sweep's --root (or --storage), the one its workers were started with."
        )
    Path(target).parent.mkdir(parents=True, exist_ok=True)
    return JournalStorage(JournalFileBackend(target, lock_obj=JournalFileOpenLock(target)))


def _storage_label(storage) -> str:
    if isinstance(storage, str):
        return storage
    # Optuna keeps the journal's path on its (private) backend; a message without it is still right.
    return getattr(getattr(storage, "_backend", None), "_file_path", None) or "the study's journal"


def open_study(spec: dict[str, Any], storage):
    """Create the study or join it (workers)."""
    import optuna

    return optuna.create_study(
        storage=storage,
        study_name=spec["study_name"],
        directions=spec["directions"],
        sampler=_sampler(spec),
        pruner=_pruner(spec),
        load_if_exists=True,
    )


def load_study(spec: dict[str, Any], storage):
    """An existing study (reap, summary): a wrong --root or --storage must not read as an empty sweep."""
    import optuna

    try:
        return optuna.load_study(
            storage=storage, study_name=spec["study_name"], sampler=_sampler(spec), pruner=_pruner(spec)
        )
    except KeyError as exc:  # Optuna's "no such study"
        raise ConfigError(
            f"no study {spec['study_name']!r} in {_storage_label(storage)}. Fix: pass the sweep's "
            "--root (or --storage), the one its workers were started with."
        ) from exc


# ------------------------------------------------------------------------------- workers
def worker_id() -> str:
    if os.environ.get("KDFPLUS_WORKER_ID"):
        return os.environ["KDFPLUS_WORKER_ID"]
    job = slurm_job()
    return f"slurm-{job}" if job else f"{socket.gethostname()}-{os.getpid()}"


class Heartbeat:
    """Touches a file every ``period`` seconds while a trial runs (what ``reap`` reads)."""

    def __init__(self, path: Path, period: float = 30.0):
        self.path, self.period = path, period
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._beat, daemon=True)

    def _beat(self) -> None:
        failing = False
        while not self._stop.is_set():
            try:
                self.path.parent.mkdir(parents=True, exist_ok=True)
                self.path.touch()
                failing = False
            except OSError as exc:
                # A shared file system's hiccup (stale NFS handle, quota) must not end the beat: reap would
                # then fail a live trial. Say so once per outage and try again next period.
                if not failing:
                    print(
                        f"[kdfplus-sweep] heartbeat {self.path}: {exc}; retrying every {self.period:g} s",
                        file=sys.stderr,
                        flush=True,
                    )
                failing = True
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


def _trial_overrides(spec, params: dict[str, Any], number: int, overrides: list[str], root: Path) -> list[str]:
    """What a trial's config is composed from: the spec's overrides, the command line's, the trial's params."""
    run_dir = root / "trials" / f"{number:04d}"
    return [
        *(spec.get("overrides") or []),
        *overrides,
        *(_override(k, v) for k, v in params.items()),
        f"output.run_dir={run_dir}",
        f"+sweep.study={spec['study_name']}",
        f"+sweep.trial={number}",
    ]


def result_value(results: dict[str, Any], key: str) -> Any:
    """``results[key]``, with ``val.<key>`` read from the validation split's block (None where absent)."""
    if key.startswith("val."):
        return (results.get("val") or {}).get(key[4:])
    return results.get(key)


def tunes_on_test(spec: dict[str, Any]) -> list[str]:
    """The spec's objectives that are test-set figures."""
    return [o for o in spec["objectives"] if o in TEST_OBJECTIVES]


def pruning_split(spec: dict[str, Any]) -> str:
    """Which recall matrix the pruner reads: the validation split's, unless the objective is a test
    figure (allowed only with --tune-on-test-sets), so that pruning and ranking read the same split."""
    return "test" if tunes_on_test(spec) else "val"


def run_trial(spec, params: dict[str, Any], number: int, overrides: list[str], root: Path, trial=None) -> list[float]:
    """One protocol run for a trial; returns the objectives read from its results.json."""
    import optuna

    from kdfplus_pl.config import protocol_steps
    from kdfplus_pl.protocol import run

    cfg = _compose(_trial_overrides(spec, params, number, overrides, root))
    last = protocol_steps(cfg) - 1
    split = pruning_split(spec)

    def report(t: int, scores: dict[str, list]) -> None:
        if trial is None:
            return
        seen = [v for v in scores[split][t][: t + 1] if v is not None]
        trial.report(sum(seen) / len(seen), step=t)  # mR@1 over the domains seen so far
        # After the last step the run is finished: pruning it then would throw its result away.
        if t < last and trial.should_prune():
            raise optuna.TrialPruned(f"pruned after step {t + 1}")

    summary = run(cfg, on_step=report if len(spec["objectives"]) == 1 else None)
    values = [result_value(summary, k) for k in spec["objectives"]]
    # A metric the run's matrix cannot define is null in results.json (Forgetting after one domain).
    if any(v is None or math.isnan(v) or math.isinf(v) for v in values):
        raise ValueError(f"objective is not finite: {dict(zip(spec['objectives'], values))}")
    return [float(v) for v in values]


def lower_corner(space: dict[str, Any]) -> dict[str, Any]:
    """A point of the space: each interval's low, each choice's first value."""
    return {k: d.choices[0] if hasattr(d, "choices") else d.low for k, d in space.items()}


def _device_count(devices, accelerator: str) -> int | None:
    """How many devices Lightning would use for ``trainer.devices``; None for "all of this node's"."""
    if isinstance(devices, str):
        text = devices.strip()
        if text == "auto":
            return 1 if accelerator == "cpu" else None
        if "," in text:  # "0,1": device indices
            return len([d for d in text.split(",") if d.strip()])
        devices = int(text) if text.lstrip("-").isdigit() else devices
    if isinstance(devices, int):
        return None if devices == -1 else devices
    return len(devices)  # a list of device indices


def _check_one_process(cfg) -> None:
    """A trial runs in this one process on one device: under DDP the other ranks would not get the results
    (protocol.run returns them on rank 0 only) and would wait on rank 0's next trial forever."""
    trainer = cfg.trainer
    devices = trainer.get("devices", 1)
    n = _device_count(devices, str(trainer.get("accelerator", "auto")))
    if n is None or n > 1 or int(trainer.get("num_nodes", 1) or 1) > 1:
        raise ConfigError(
            f"trainer.devices={devices} (trainer.num_nodes={trainer.get('num_nodes', 1)}): a sweep runs "
            "one device per trial, in one process. Fix: trainer.devices=1 trainer.num_nodes=1, and run "
            "more workers (more array tasks: sbatch --array=0-N slurm/sweep_array.sbatch) for more "
            "trials at once."
        )
    if process_rank() > 0:
        raise ConfigError(
            f"this worker is process rank {process_rank()} (RANK / SLURM_PROCID): a worker is one process. "
            "Fix: launch one task per worker (srun --ntasks=1) and more array tasks for more workers."
        )


def _culprits(text: str, sources: list[tuple[str, str]]) -> list[str]:
    """The overrides whose whole key the error message names (``method`` is not named by ``method.x``)."""
    keys = [(src, o, o.split("=", 1)[0].lstrip("+~")) for src, o in sources]
    return [f"{o!r} ({src})" for src, o, key in keys if re.search(rf"(?<![\w.]){re.escape(key)}(?![\w.])", text)]


def preflight(spec, overrides: list[str], root: Path):
    """Compose and check one trial's config before any trial exists, with the checks protocol.run starts with.

    A wrong override fails every trial in seconds; caught per trial, that would be a study full of FAIL
    trials that eat the budget, and a worker that exits 0."""
    from hydra.errors import HydraException
    from omegaconf.errors import OmegaConfBaseException

    from kdfplus_pl.config import validate_config
    from kdfplus_pl.protocol import check_buildable

    point = lower_corner(spec["space"])

    def refuse(exc: BaseException) -> ConfigError:
        sources = [
            *((spec["path"], o) for o in spec.get("overrides") or []),
            *(("command line", o) for o in overrides),
            *((f"{spec['path']} params", _override(k, v)) for k, v in point.items()),
        ]
        text = f"{exc} ({exc.__cause__})" if exc.__cause__ else str(exc)  # Hydra keeps the reason in the cause
        named = _culprits(text, sources)
        return ConfigError(
            f"a trial's config does not compose or validate: {type(exc).__name__}: {text}\n"
            + (
                f"The override(s) at fault: {', '.join(named)}. "
                if named
                else f"Overrides: {spec.get('overrides') or []} from {spec['path']}, {overrides} from the command line. "
            )
            + f"Checked at the space's lower corner {point}. Fix the key or value (a key the config lacks needs a "
            "leading '+'); no trial was created."
        )

    # TypeError / ValueError: a value of the wrong type meeting a check (optim.lr=abc).
    errors = (HydraException, OmegaConfBaseException, KdfError, TypeError, ValueError)
    try:
        cfg = _compose(_trial_overrides(spec, point, 0, overrides, root))
    except errors as exc:
        raise refuse(exc) from exc
    _check_one_process(cfg)  # first: a sweep's own rule, before what the machine lacks (trainer=gpu here)
    try:
        validate_config(cfg)
        check_buildable(cfg)
    except errors as exc:
        raise refuse(exc) from exc
    _check_reads_validation(spec, cfg)
    return cfg


def _check_reads_validation(spec, cfg) -> None:
    """A study that ranks or prunes on validation figures needs runs that score the validation split."""
    from kdfplus_pl.config import domain_configs

    ranks_on_val = any(o in VAL_OBJECTIVES for o in spec["objectives"])
    pruner = (spec.get("pruner") or {}).get("name", "none")
    prunes_on_val = len(spec["objectives"]) == 1 and pruner != "none" and pruning_split(spec) == "val"
    if not (ranks_on_val or prunes_on_val):
        return
    if str(cfg.eval.get("split", "both")) == "test":
        raise ConfigError(
            f"{spec['path']}: the study reads the validation split ({spec['objectives']}, and its pruner), "
            "but the trials' config has eval.split=test. Fix: eval.split=both (the default) or val."
        )
    data_fraction = (cfg.data.get("validation") or {}).get("fraction", 0.1)
    off = [
        d["name"]
        for d in domain_configs(cfg)
        if float((d.get("validation") or {}).get("fraction", data_fraction)) == 0.0
    ]
    if off:
        raise ConfigError(
            f"{spec['path']}: the study reads the validation split, but the domain(s) {off} are prepared "
            "without one (validation.fraction=0). Fix: data.validation.fraction=0.1 (the default)."
        )


def _refuse_test_objective(spec) -> None:
    """A study that ranks trials on test figures is refused unless --tune-on-test-sets is given."""
    bad = tunes_on_test(spec)
    raise ConfigError(
        f"{spec['path']}: objectives {bad} are test-set figures: ranking (and pruning) trials on them tunes the "
        "settings on the test sets, and the best trial's test figures then overstate what the settings do on "
        f"new data. Fix: use {[f'val.{o}' for o in bad]} (the validation split, held-out places of each "
        f"training region). To rank on test figures anyway, pass {TUNE_ON_TEST_FLAG}; the study records it."
    )


def _record_test_tuning(spec, study) -> None:
    """Say loudly that the study ranks on test figures, and record it in the study."""
    print(
        f"[kdfplus-sweep] WARNING: {TUNE_ON_TEST_FLAG}: this study ranks trials on the TEST sets "
        f"({tunes_on_test(spec)}); its best trials' test figures are not an unbiased estimate. Recorded in the "
        "study as user attribute 'tuned_on_test_sets'.",
        file=sys.stderr,
        flush=True,
    )
    study.set_user_attr("tuned_on_test_sets", True)


def _tell(study, trial, outcome: str, values=None, state=None) -> bool:
    """Tell the study how the trial ended; False (with a note) when ``reap`` failed it meanwhile.

    reap fails a trial whose heartbeat went stale (a slow shared file system, a suspended job) although its
    worker is alive. Optuna then refuses a second tell, which would kill this worker."""
    if study._storage.get_trial(trial._trial_id).state.is_finished():
        print(
            f"[kdfplus-sweep] trial {trial.number} had been reaped meanwhile (its heartbeat was older than reap's "
            f"--grace): {outcome} is not recorded; its params were re-enqueued. Going on.",
            file=sys.stderr,
            flush=True,
        )
        return False
    study.tell(trial.number, values, state=state, skip_if_finished=True)  # reap may still come in between
    return True


def _own_trial(study, record: Path):
    """Our trial after a requeue (the worker folder's record, still RUNNING), to finish it; else None."""
    import optuna
    from optuna.trial import TrialState

    if not record.exists():
        return None
    rec = json.loads(record.read_text())
    frozen = study._storage.get_trial(
        study._storage.get_trial_id_from_study_id_trial_number(study._study_id, rec["number"])
    )
    record.unlink()  # finished elsewhere or reaped: ask again (reaped params were re-enqueued)
    if frozen.state != TrialState.RUNNING:
        return None
    print(f"[kdfplus-sweep] resuming trial {rec['number']}", flush=True)
    return optuna.trial.Trial(study, frozen._trial_id)


def _budget_spent(study, n_trials: int) -> bool:
    """Whether the study holds ``n_trials`` trials, a reaped trial not counted.

    A reaped trial is replaced by its re-enqueued copy (user attr reaped_from), which counts once it runs:
    counting both would spend the budget twice on one point and leave the copy WAITING for ever near the
    end. (Asking whenever a WAITING trial exists would also run trials a user enqueued beyond n_trials.)"""
    from optuna.trial import TrialState

    trials = study.get_trials(deepcopy=False)
    reaped = {t.user_attrs.get("reaped_from") for t in trials}
    return sum(t.state != TrialState.WAITING and t.number not in reaped for t in trials) >= n_trials


def worker(
    spec,
    storage,
    root: Path,
    overrides: list[str],
    n_trials: int,
    max_trials: int | None = None,
    max_failures: int = 3,
    tune_on_test: bool = False,
) -> int:
    """Ask → run → tell until the study holds ``n_trials`` trials; returns how many this worker ran.

    A spec whose objective is a test figure is refused unless ``tune_on_test`` (``--tune-on-test-sets``)."""
    import optuna
    from optuna.trial import TrialState

    if max_failures < 1:
        raise ConfigError(f"--max-failures {max_failures} must be >= 1.")
    if tunes_on_test(spec) and not tune_on_test:
        _refuse_test_objective(spec)  # before anything is created
    preflight(spec, overrides, root)
    study = open_study(spec, storage)
    if tunes_on_test(spec):
        _record_test_tuning(spec, study)
    wdir = root / "workers" / worker_id()
    record = wdir / "current_trial.json"
    ran, failures = 0, 0
    while max_trials is None or ran < max_trials:
        trial = _own_trial(study, record)
        if trial is None:
            if _budget_spent(study, n_trials):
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
            failures = 0
            if _tell(study, trial, f"its result {values}", values if len(values) > 1 else values[0]):
                print(f"[kdfplus-sweep] trial {trial.number} {params} → {values}", flush=True)
        except optuna.TrialPruned as exc:
            failures = 0
            if _tell(study, trial, "its pruning", state=TrialState.PRUNED):
                print(f"[kdfplus-sweep] trial {trial.number} {exc}", flush=True)
        except Exception as exc:  # a crash or NaN fails this trial; the study goes on
            failures, last = failures + 1, exc
            _tell(study, trial, "its failure", state=TrialState.FAIL)
            print(
                f"[kdfplus-sweep] trial {trial.number} failed: {type(exc).__name__}: {exc}", file=sys.stderr, flush=True
            )
        record.unlink(missing_ok=True)
        ran += 1
        if failures >= max_failures:
            raise KdfError(
                f"{failures} trials in a row failed (--max-failures {max_failures}), the last with "
                f"{type(last).__name__}: {last}. This worker stopped so failures do not eat the budget; "
                f"the study's journal {_storage_label(storage)} still holds the failed trials. Fix the cause "
                "(the trials' run folders and the log above), then start the worker again."
            )
    return ran


def reap(spec, storage, root: Path, grace: float) -> list[int]:
    """Fail RUNNING trials whose heartbeat is older than ``grace`` seconds; re-enqueue their params."""
    from optuna.trial import TrialState

    study = load_study(spec, storage)
    running = study.get_trials(deepcopy=False, states=(TrialState.RUNNING,))
    beats = root / "heartbeats"
    if running and not beats.is_dir():
        # Without heartbeats every trial would look as old as its start: a wrong --root would reap live trials.
        raise ConfigError(
            f"{beats} does not exist, yet the study has {len(running)} RUNNING trial(s): {root} is not "
            "this sweep's folder. Fix: pass the sweep's --root, the one its workers were started with."
        )
    reaped = []
    now = time.time()
    for t in running:
        beat = beats / f"trial_{t.number:04d}"
        age = now - beat.stat().st_mtime if beat.exists() else now - t.datetime_start.timestamp()
        if age > grace:
            if study.tell(t.number, state=TrialState.FAIL, skip_if_finished=True).state != TrialState.FAIL:
                continue  # its worker told the result in between: nothing to run again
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

    study = load_study(spec, storage)
    complete = study.get_trials(deepcopy=False, states=(TrialState.COMPLETE,))
    counts = {s.name: len(study.get_trials(deepcopy=False, states=(s,))) for s in TrialState}
    print(f"study {spec['study_name']}: " + ", ".join(f"{k.lower()}={v}" for k, v in counts.items() if v))
    tuned_on_test = bool(study.user_attrs.get("tuned_on_test_sets"))
    if tuned_on_test:
        print(
            f"  WARNING: this study ranked its trials on the test sets ({TUNE_ON_TEST_FLAG} was given): the test "
            "figures below are not an unbiased estimate."
        )
    out: dict[str, Any] = {"counts": counts, "best": [], "tuned_on_test_sets": tuned_on_test}
    for t in study.best_trials if complete else []:
        test = _test_figures(t.user_attrs.get("run_dir"))
        print(f"  trial {t.number}: {dict(zip(spec['objectives'], t.values))}  params {t.params}")
        if test is not None:
            print(
                "    its test figures (read from its results.json, not used for ranking): "
                + ", ".join(f"{k}={'n/a' if v is None else f'{v:.2f}'}" for k, v in test.items())
            )
        out["best"].append({"number": t.number, "values": t.values, "params": t.params, "test": test})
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
    target = storage_target(spec, storage_arg, root)
    print(f"plots: {plots}\nto browse: pip install optuna-dashboard && optuna-dashboard {target}")
    return out


def _test_figures(run_dir: str | None) -> dict[str, float | None] | None:
    """A finished trial's test figures (mR@1, Forgetting), read from its results.json; None if it has none."""
    path = Path(run_dir) / "results.json" if run_dir else None
    if path is None or not path.is_file():
        return None
    try:
        results = json.loads(path.read_text())
    except (OSError, ValueError):
        return None
    return {k: results.get(k) for k in TEST_OBJECTIVES[:2]}


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(
        prog="kdfplus-sweep", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("command", choices=["worker", "reap", "summary"])
    ap.add_argument("study", help="a sweeps/<name>.yaml name or a path to one")
    ap.add_argument("--storage", help="RDB URL or journal file path (default: <root>/<study>.journal)")
    ap.add_argument("--root", help="sweep folder (default: outputs/sweeps/<study>)")
    ap.add_argument("--n-trials", type=int, help="stop asking once the study holds this many trials")
    ap.add_argument("--max-trials", type=int, help="this worker runs at most this many trials")
    ap.add_argument(
        "--max-failures", type=int, default=3, help="worker: stop after this many trials in a row failed (default 3)"
    )
    ap.add_argument("--grace", type=float, default=900.0, help="reap: heartbeat age in seconds (default 900)")
    ap.add_argument(
        TUNE_ON_TEST_FLAG,
        dest="tune_on_test",
        action="store_true",
        help="worker: allow objectives that are test-set figures (mean_recall_at_1, forgetting, ...). "
        "This tunes the settings on the test sets; the study records that it was given",
    )
    args, overrides = ap.parse_known_args(argv)
    os.environ.setdefault("WANDB_MODE", "offline")
    try:
        spec = load_spec(args.study)
        root = Path(args.root or Path("outputs") / "sweeps" / spec["study_name"])
        # Only a worker creates the study: reap and summary on a wrong --root must not leave an empty one.
        storage = storage_for(spec, args.storage, root, create=args.command == "worker")
        if args.command == "worker":
            # SLURM's warning signal between trials (ask, tell) requeues the job too (kdfplus_pl/requeue.py).
            with requeue_on_warning():
                worker(
                    spec,
                    storage,
                    root,
                    overrides,
                    args.n_trials or spec.get("n_trials", 20),
                    args.max_trials,
                    args.max_failures,
                    args.tune_on_test,
                )
        elif args.command == "reap":
            print(f"reaped trials: {reap(spec, storage, root, args.grace)}")
        else:
            summary(spec, storage, root, args.storage)
    except KdfError as exc:
        print(f"kdfplus-sweep: error: {exc}", file=sys.stderr)
        sys.exit(2)


if __name__ == "__main__":
    main()
