"""SLURM scripts under a fake srun/scontrol, the run-folder rule, one requeue owner, and preemption."""

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
from conftest import TINY

from kdfplus_pl.protocol import requeue_plugins, resolve_run_dir

REPO = Path(__file__).resolve().parents[1]
SCRIPTS = sorted((REPO / "slurm").glob("*.sh")) + sorted((REPO / "slurm").glob("*.sbatch"))
SHELLCHECK = Path(sys.executable).with_name("shellcheck")


@pytest.mark.parametrize("script", SCRIPTS, ids=lambda p: p.name)
def test_scripts_parse_and_pass_shellcheck(script):
    assert subprocess.run(["bash", "-n", str(script)]).returncode == 0
    proc = subprocess.run([str(SHELLCHECK), "-x", str(script)], capture_output=True, text=True, cwd=REPO)
    assert proc.returncode == 0, proc.stdout


def _fake_bin(tmp_path):
    bin_dir = tmp_path / "bin"
    bin_dir.mkdir()
    (bin_dir / "srun").write_text('#!/usr/bin/env bash\nprintf "%s\\n" "$@" > "$FAKE_LOG"\n')
    (bin_dir / "srun").chmod(0o755)
    return bin_dir


def _slurm_env(tmp_path, **kw):
    env = {k: v for k, v in os.environ.items() if not k.startswith("SLURM_")}
    env.update(PATH=f"{_fake_bin(tmp_path)}:{env['PATH']}", FAKE_LOG=str(tmp_path / "srun.log"), SLURM_SUBMIT_DIR=str(REPO),
               KDFPLUS_VENV=str(tmp_path / "no-venv"), KDFPLUS_OUTPUT=str(tmp_path / "out"), SLURM_JOB_ID="777", SLURM_NNODES="1")
    env.update(kw)
    return env


def test_train_sbatch_command_line(tmp_path):
    env = _slurm_env(tmp_path, SLURM_NTASKS_PER_NODE="2", SLURM_GPUS_ON_NODE="2", SLURM_NNODES="2")
    proc = subprocess.run(["bash", str(REPO / "slurm" / "train.sbatch"), "method=kdf_plus", "seed=3"], env=env,
                          capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr
    args = (tmp_path / "srun.log").read_text().split("\n")
    assert args[:5] == ["kdfplus-train", "trainer=gpu", "trainer.devices=2", "trainer.num_nodes=2", "trainer.enable_progress_bar=false"]
    assert f"output.root={tmp_path / 'out'}" in args and args[-3:-1] == ["method=kdf_plus", "seed=3"]


def test_train_sbatch_fails_fast_on_task_gpu_mismatch(tmp_path):
    env = _slurm_env(tmp_path, SLURM_NTASKS_PER_NODE="1", SLURM_GPUS_ON_NODE="4")
    proc = subprocess.run(["bash", str(REPO / "slurm" / "train.sbatch")], env=env, capture_output=True, text=True)
    assert proc.returncode == 2 and "--ntasks-per-node (1) must equal the GPUs per node (4)" in proc.stderr
    assert not (tmp_path / "srun.log").exists()


def test_sweep_array_command_line(tmp_path):
    env = _slurm_env(tmp_path, SLURM_ARRAY_JOB_ID="900", SLURM_ARRAY_TASK_ID="3")
    proc = subprocess.run(["bash", str(REPO / "slurm" / "sweep_array.sbatch"), "kdf_plus", "--n-trials", "64"], env=env,
                          capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr
    args = (tmp_path / "srun.log").read_text().split("\n")
    assert args[:6] == ["kdfplus-sweep", "worker", "kdf_plus", "--root", str(tmp_path / "out" / "sweeps" / "kdf_plus"), "--n-trials"]
    assert "trainer=gpu" in args


def test_run_folder_rule(compose_cfg, monkeypatch, tmp_path):
    cfg = compose_cfg(f"output.root={tmp_path}")
    for k in ("SLURM_JOB_ID", "SLURM_ARRAY_JOB_ID", "SLURM_ARRAY_TASK_ID"):
        monkeypatch.delenv(k, raising=False)
    local = resolve_run_dir(cfg)
    assert local == resolve_run_dir(compose_cfg(f"output.root={tmp_path}", "protocol.stop_after=2"))  # same run
    assert local != resolve_run_dir(compose_cfg(f"output.root={tmp_path}", "seed=1"))
    monkeypatch.setenv("SLURM_JOB_ID", "4242")
    assert resolve_run_dir(cfg) == tmp_path / f"slurm-4242-{local.name}"  # a requeued job finds it again
    assert resolve_run_dir(compose_cfg(f"output.root={tmp_path}", "seed=1")).name.startswith("slurm-4242-")
    assert resolve_run_dir(compose_cfg(f"output.root={tmp_path}", "seed=1")) != resolve_run_dir(cfg)  # same allocation
    monkeypatch.setenv("SLURM_ARRAY_JOB_ID", "900")
    monkeypatch.setenv("SLURM_ARRAY_TASK_ID", "7")
    assert resolve_run_dir(cfg) == tmp_path / f"slurm-900_7-{local.name}"


def test_one_requeue_owner(monkeypatch):
    monkeypatch.delenv("KDFPLUS_REQUEUE_OWNER", raising=False)
    assert requeue_plugins() == {}  # sbatch path: Lightning's auto-detected SLURMEnvironment requeues
    monkeypatch.setenv("KDFPLUS_REQUEUE_OWNER", "submitit")
    (env,) = requeue_plugins()["plugins"]
    assert env.auto_requeue is False


COMMON = [*TINY, "trainer.limit_train_batches=4", "trainer.max_epochs=2", "protocol.stop_after=2",
          "eval.untrained=false", "logger=none"]


@pytest.fixture(scope="module")
def uninterrupted(compose_cfg, tiny_stores, data_root, tmp_path_factory):
    from kdfplus_pl.protocol import run

    return run(compose_cfg(*COMMON, f"data.root={data_root}", f"output.root={tmp_path_factory.mktemp('ref')}"))


@pytest.mark.parametrize("signal_name", ["USR1", "TERM"])
def test_preemption_signal_leaves_a_checkpoint_and_the_rerun_ends_the_same(uninterrupted, data_root, tmp_path, signal_name):
    common = [*COMMON, f"data.root={data_root}"]
    ref = uninterrupted

    bin_dir = tmp_path / "bin"
    bin_dir.mkdir()
    # SLURM would stop the job after `scontrol requeue`; the fake does the same to its caller.
    (bin_dir / "scontrol").write_text('#!/usr/bin/env bash\necho "$@" >> "$FAKE_LOG"\nkill -9 "$PPID"\n')
    (bin_dir / "scontrol").chmod(0o755)
    env = {k: v for k, v in os.environ.items() if not k.startswith("SLURM_")}
    env.update(PATH=f"{bin_dir}:{env['PATH']}", FAKE_LOG=str(tmp_path / "scontrol.log"), WANDB_MODE="disabled",
               SLURM_JOB_ID="4242", SLURM_NTASKS="1", SLURM_NTASKS_PER_NODE="1", SLURM_JOB_NAME="kdfplus", SLURM_NNODES="1",
               SLURM_NODEID="0", SLURM_PROCID="0", SLURM_LOCALID="0", SLURM_NODELIST="node1")
    cmd = [str(Path(sys.executable).with_name("kdfplus-train")), *common, f"output.root={tmp_path / 'slurm'}"]
    first = subprocess.run(cmd, env={**env, "KDFPLUS_FAULT": f"train_step:6:{signal_name}"},
                           capture_output=True, text=True, timeout=300)
    if signal_name == "USR1":  # Lightning saves hpc_ckpt_<n> and requeues; the fake scontrol stops the job
        assert first.returncode == -9, first.stdout[-2000:] + first.stderr[-2000:]
        assert (tmp_path / "scontrol.log").read_text().split() == ["requeue", "4242"]
    else:  # SIGTERM: a checkpoint at the next batch boundary, then exit 143
        assert first.returncode == 143, first.stdout[-2000:] + first.stderr[-2000:]
        assert "checkpoint written" in first.stderr
    (run_dir,) = (tmp_path / "slurm").glob("slurm-4242-*")
    hpc = list((run_dir / "domains").glob("*/hpc_ckpt_*.ckpt"))
    assert hpc, "no hpc checkpoint written on the preemption signal"
    second = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=300)
    assert second.returncode == 0, second.stdout[-2000:] + second.stderr[-2000:]
    res = json.loads((run_dir / "results.json").read_text())
    assert res["recall_at_1"] == ref["recall_at_1"]


def test_submitit_launcher_config_composes():
    from hydra import compose, initialize_config_dir
    from hydra.core.global_hydra import GlobalHydra

    from kdfplus_pl.cli import config_dir

    GlobalHydra.instance().clear()
    with initialize_config_dir(config_dir=config_dir(), version_base="1.3"):
        cfg = compose("train", overrides=["hydra/launcher=slurm"], return_hydra_config=True)
    GlobalHydra.instance().clear()
    launcher = cfg.hydra.launcher
    assert "submitit" in launcher._target_ and launcher.max_num_timeout == 3
    assert "export KDFPLUS_REQUEUE_OWNER=submitit" in list(launcher.setup)
