"""Optuna sweeps: a local sweep, two workers on one journal, a killed worker, reaping, DDP ranks."""

import json
import os
import subprocess
import sys
import time
from pathlib import Path

import optuna
import pytest
import yaml
from conftest import TINY
from optuna.trial import TrialState

from kdfplus_pl import sweep

optuna.logging.set_verbosity(optuna.logging.WARNING)


def _spec(tmp_path, params, overrides, name="t", directions=("maximize",), objectives=("mean_recall_at_1",)):
    path = tmp_path / f"{name}.yaml"
    path.write_text(yaml.safe_dump({"study_name": name, "objectives": list(objectives), "directions": list(directions),
                                    "sampler": {"name": "random", "seed": 0}, "overrides": overrides, "params": params}))
    return path


def test_search_space_syntax():
    import optuna.distributions as D

    space = sweep.parse_space({"a": "tag(log, interval(0.005, 0.5))", "b": "interval(0.0, 0.4)",
                               "c": "choice(1, 2, 4)", "d": "range(1, 4)", "e": "int(interval(1, 5))"})
    assert space["a"] == D.FloatDistribution(0.005, 0.5, log=True)
    assert space["b"] == D.FloatDistribution(0.0, 0.4)
    assert space["c"] == D.CategoricalDistribution([1, 2, 4]) and space["d"] == D.CategoricalDistribution([1, 2, 3])
    assert space["e"] == D.IntDistribution(1, 5)


def test_shipped_specs_load():
    for name in ("kdf_plus", "kdf_plus_pareto"):
        spec = sweep.load_spec(name)
        assert set(spec["space"]) == {"method.rehearsal.weight", "method.rehearsal.margin", "method.loss_head.lr_scale"}
    assert sweep.load_spec("kdf_plus_pareto")["directions"] == ["maximize", "minimize"]


def test_local_sweep_three_trials_kdf_plus(tmp_path, data_root, tiny_stores):
    path = _spec(tmp_path, {"method.rehearsal.weight": "tag(log, interval(0.005, 0.5))",
                            "method.rehearsal.margin": "interval(0.0, 0.4)",
                            "method.loss_head.lr_scale": "tag(log, interval(0.1, 2.0))"},
                 ["method=kdf_plus", "method.memory.num_pairs=16", "protocol.stop_after=2", "eval.untrained=false"])
    spec = sweep.load_spec(str(path))
    storage = sweep.storage_for(spec, None, tmp_path / "sweep")
    ran = sweep.worker(spec, storage, tmp_path / "sweep", [*TINY, f"data.root={data_root}"], n_trials=3)
    assert ran == 3
    study = sweep.open_study(spec, storage)
    trials = study.get_trials(states=(TrialState.COMPLETE,))
    assert len(trials) == 3
    for t in trials:
        assert 0.005 <= t.params["method.rehearsal.weight"] <= 0.5
        assert 0.0 <= t.params["method.rehearsal.margin"] <= 0.4
        assert 0.1 <= t.params["method.loss_head.lr_scale"] <= 2.0
        res = json.loads((Path(t.user_attrs["run_dir"]) / "results.json").read_text())
        assert t.value == pytest.approx(res["mean_recall_at_1"])
        assert res["config"]["method"]["rehearsal"]["weight"] == pytest.approx(t.params["method.rehearsal.weight"])
        assert res["config"]["sweep"] == {"study": "t", "trial": t.number}
    out = sweep.summary(spec, storage, tmp_path / "sweep", None)
    assert out["best"] and all(Path(p).exists() for p in out["plots"])


def _worker_cmd(path, tmp_path, data_root, *extra):
    exe = Path(sys.executable).with_name("kdfplus-sweep")
    return [str(exe), "worker", str(path), "--storage", str(tmp_path / "study.journal"), "--root", str(tmp_path / "sweep"),
            *extra, *TINY, f"data.root={data_root}"]


def _env(**kw):
    return {**os.environ, "WANDB_MODE": "disabled", **kw}


def test_two_workers_on_one_journal_then_a_killed_worker_finishes_its_trial(tmp_path, data_root, tiny_stores):
    path = _spec(tmp_path, {"optim.lr": "tag(log, interval(1e-5, 1e-3))"}, ["protocol.stop_after=1", "eval.untrained=false"])
    procs = [subprocess.Popen(_worker_cmd(path, tmp_path, data_root, "--n-trials", "4"), env=_env(KDFPLUS_WORKER_ID=f"w{i}"),
                              stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True) for i in range(2)]
    logs = [p.communicate(timeout=300)[0] for p in procs]
    assert all(p.returncode == 0 for p in procs), logs
    spec = sweep.load_spec(str(path))
    storage = sweep.storage_for(spec, str(tmp_path / "study.journal"), tmp_path / "sweep")
    study = sweep.open_study(spec, storage)
    trials = study.get_trials()
    assert sorted(t.number for t in trials) == [0, 1, 2, 3] and all(t.state == TrialState.COMPLETE for t in trials)
    assert len({t.user_attrs["run_dir"] for t in trials}) == 4
    assert {t.user_attrs["worker"] for t in trials} <= {"w0", "w1"}

    # A worker killed mid-trial, restarted under the same id, finishes that same trial.
    killed = subprocess.run(_worker_cmd(path, tmp_path, data_root, "--n-trials", "5"), capture_output=True, text=True,
                            env=_env(KDFPLUS_WORKER_ID="w9", KDFPLUS_FAULT="train_step:2"), timeout=300)
    assert killed.returncode == -9
    running = sweep.open_study(spec, storage).get_trials(states=(TrialState.RUNNING,))
    assert [t.number for t in running] == [4]
    again = subprocess.run(_worker_cmd(path, tmp_path, data_root, "--n-trials", "5"), capture_output=True, text=True,
                           env=_env(KDFPLUS_WORKER_ID="w9"), timeout=300)
    assert again.returncode == 0, again.stdout + again.stderr
    assert "resuming trial 4" in again.stdout
    final = sweep.open_study(spec, storage).get_trials()
    assert len(final) == 5 and final[4].state == TrialState.COMPLETE


def test_reap_fails_stale_trials_and_reenqueues_their_params(tmp_path):
    path = _spec(tmp_path, {"optim.lr": "interval(0.1, 0.2)"}, [])
    spec = sweep.load_spec(str(path))
    root = tmp_path / "sweep"
    storage = sweep.storage_for(spec, None, root)
    study = sweep.open_study(spec, storage)
    stale, fresh = study.ask(spec["space"]), study.ask(spec["space"])
    for t, age in ((stale, 3600), (fresh, 0)):
        beat = root / "heartbeats" / f"trial_{t.number:04d}"
        beat.parent.mkdir(parents=True, exist_ok=True)
        beat.touch()
        os.utime(beat, (time.time() - age, time.time() - age))
    assert sweep.reap(spec, storage, root, grace=600) == [stale.number]
    trials = sweep.open_study(spec, storage).get_trials()
    assert trials[stale.number].state == TrialState.FAIL and trials[fresh.number].state == TrialState.RUNNING
    waiting = [t for t in trials if t.state == TrialState.WAITING]
    assert len(waiting) == 1 and waiting[0].system_attrs["fixed_params"] == stale.params  # asked next


def test_ddp_rank_above_zero_follows_rank_zero_and_never_asks(tmp_path, monkeypatch):
    path = _spec(tmp_path, {"optim.lr": "interval(0.1, 0.2)"}, [])
    spec = sweep.load_spec(str(path))
    root = tmp_path / "sweep"
    storage = sweep.storage_for(spec, None, root)
    monkeypatch.setenv("KDFPLUS_WORKER_ID", "job7")
    monkeypatch.setenv("RANK", "1")
    record = root / "workers" / "job7" / "current_trial.json"
    record.parent.mkdir(parents=True)
    record.write_text(json.dumps({"number": 3, "params": {"optim.lr": 0.15}}))
    calls = []
    monkeypatch.setattr(sweep, "run_trial", lambda spec, params, number, overrides, root, trial=None: calls.append((number, params)))
    assert sweep.worker(spec, storage, root, [], n_trials=5) == 0
    assert calls == [(3, {"optim.lr": 0.15})]
    assert sweep.open_study(spec, storage).get_trials() == []


def test_single_objective_trials_are_pruned_on_per_domain_values(tmp_path, monkeypatch):
    import kdfplus_pl.protocol as protocol

    path = _spec(tmp_path, {"optim.lr": "interval(0.1, 0.2)"}, [])
    spec = sweep.load_spec(str(path))
    spec["pruner"] = {"name": "median", "n_startup_trials": 2, "n_warmup_steps": 0}
    study = sweep.open_study(spec, sweep.storage_for(spec, None, tmp_path / "s"))
    for value in (80.0, 90.0):  # two finished trials with good per-domain values
        t = study.ask(spec["space"])
        t.report(value, step=0)
        study.tell(t, value)

    def fake_run(cfg, on_step=None):
        on_step(0, [[10.0, None], [None, None]])  # a poor first domain
        return {"mean_recall_at_1": 10.0}

    monkeypatch.setattr(protocol, "run", fake_run)
    monkeypatch.setattr(sweep, "_compose", lambda overrides: None)
    trial = study.ask(spec["space"])
    with pytest.raises(optuna.TrialPruned):
        sweep.run_trial(spec, trial.params, trial.number, [], tmp_path, trial)


def test_a_crashed_or_nan_trial_is_failed_and_the_worker_goes_on(tmp_path, monkeypatch):
    path = _spec(tmp_path, {"optim.lr": "interval(0.1, 0.2)"}, [])
    spec = sweep.load_spec(str(path))
    storage = sweep.storage_for(spec, None, tmp_path / "s")
    outcomes = iter([RuntimeError("boom"), float("nan"), 42.0])

    def fake_trial(spec, params, number, overrides, root, trial=None):
        o = next(outcomes)
        if isinstance(o, Exception):
            raise o
        if o != o:
            raise ValueError("objective is not finite")  # what run_trial raises for NaN
        return [o]

    monkeypatch.setattr(sweep, "run_trial", fake_trial)
    assert sweep.worker(spec, storage, tmp_path / "s", [], n_trials=3) == 3
    states = [t.state for t in sweep.open_study(spec, storage).get_trials()]
    assert states == [TrialState.FAIL, TrialState.FAIL, TrialState.COMPLETE]
