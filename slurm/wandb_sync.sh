#!/usr/bin/env bash
# Upload offline wandb runs from a login node (compute nodes often have no network).
#   bash slurm/wandb_sync.sh [outputs folder]        (default: ./outputs)
set -euo pipefail
root=${1:-outputs}
found=0
while IFS= read -r -d '' run; do
  found=1
  echo "syncing $run"
  wandb sync "$run"
done < <(find "$root" -type d -name 'offline-run-*' -print0)
[ "$found" = 1 ] || echo "no offline wandb runs under $root"
