"""The worker loop (ask → run the protocol in-process → tell; a restarted worker finishes its own trial) and
``reap`` (fail trials whose worker is gone and re-enqueue their params)."""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path

from kdfplus_pl.errors import ConfigError, KdfError
from kdfplus_pl.sweep.checks import _record_test_tuning, _refuse_test_objective, preflight
from kdfplus_pl.sweep.heartbeat import Heartbeat, worker_id
from kdfplus_pl.sweep.study import _storage_label, load_study, open_study
from kdfplus_pl.sweep.trials import run_trial, tunes_on_test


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
