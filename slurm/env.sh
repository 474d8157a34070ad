#!/usr/bin/env bash
# Environment set-up sourced by train.sbatch and sweep_array.sbatch. Edit for your cluster
# (modules, the virtual environment, shared folders). Everything here can be overridden from the
# environment of `sbatch`.
# shellcheck disable=SC2034  # variables are read by the scripts that source this file

# Where the repository lives (the sbatch scripts run from a spool copy, so not from $0).
KDFPLUS_REPO=${KDFPLUS_REPO:-${SLURM_SUBMIT_DIR:-$PWD}}
# A virtual environment with the package installed (make setup, or pip install -e ".[dev]").
KDFPLUS_VENV=${KDFPLUS_VENV:-$KDFPLUS_REPO/.venv}
# Shared file system folders: outputs (run folders, checkpoints), prepared data, sweep journals.
KDFPLUS_OUTPUT=${KDFPLUS_OUTPUT:-$KDFPLUS_REPO/outputs}
export KDFPLUS_DATA=${KDFPLUS_DATA:-$KDFPLUS_REPO/data_cache}

# module load cuda/12.4   # e.g., if your cluster uses environment modules
if [ -f "$KDFPLUS_VENV/bin/activate" ]; then
  # shellcheck disable=SC1091
  source "$KDFPLUS_VENV/bin/activate"
fi
# Compute nodes often have no network: wandb logs offline, slurm/wandb_sync.sh uploads later.
export WANDB_MODE=${WANDB_MODE:-offline}
export PYTHONUNBUFFERED=1
