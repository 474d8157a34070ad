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

The package: ``spec`` (the spec and its search space), ``study`` (sampler, pruner, storage), ``trials``
(one trial's config, run and objectives), ``heartbeat``, ``checks`` (before the first trial), ``workers``
(worker and reap) and ``summaries``.
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

from kdfplus_pl.errors import KdfError
from kdfplus_pl.requeue import requeue_on_warning
from kdfplus_pl.sweep.checks import preflight
from kdfplus_pl.sweep.heartbeat import Heartbeat, worker_id
from kdfplus_pl.sweep.spec import OBJECTIVE_KEYS, TUNE_ON_TEST_FLAG, load_spec, parse_space
from kdfplus_pl.sweep.study import load_study, open_study, storage_for
from kdfplus_pl.sweep.summaries import summary
from kdfplus_pl.sweep.trials import pruning_split, result_value, run_trial
from kdfplus_pl.sweep.workers import reap, worker

# What scripts and tests use (``from kdfplus_pl import sweep``; ``sweep.worker(...)``).
__all__ = [
    "OBJECTIVE_KEYS",
    "TUNE_ON_TEST_FLAG",
    "Heartbeat",
    "load_spec",
    "load_study",
    "main",
    "open_study",
    "parse_space",
    "preflight",
    "pruning_split",
    "reap",
    "result_value",
    "run_trial",
    "storage_for",
    "summary",
    "worker",
    "worker_id",
]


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
