#!/usr/bin/env bash
# Upload offline wandb runs from a login node (compute nodes often have no network).
#   bash slurm/wandb_sync.sh [outputs folder]        (default: ./outputs)
# A requeued or resumed offline run leaves one offline-run-<time>-<id> folder per restart, all with
# the run's id (kept in wandb_id.txt). Each id's pieces go to one `wandb sync --id` call, oldest
# first, so they land in one wandb run in the order they ran (wandb syncs one run's files in order
# of start time); syncing the pieces one by one would leave whichever came last.
set -euo pipefail
root=${1:-outputs}
# Sorted by path: one run's pieces share its wandb/ folder, and their names start with the start time.
mapfile -d '' pieces < <(find "$root" -type d -name 'offline-run-*' -print0 | sort -z)
if [ "${#pieces[@]}" = 0 ]; then
  echo "no offline wandb runs under $root"
  exit 0
fi
declare -A by_id=()
for piece in "${pieces[@]}"; do
  name=$(basename "$piece")
  id=${name##*-}
  by_id[$id]+="$piece"$'\n'
done
mapfile -t ids < <(printf '%s\n' "${!by_id[@]}" | sort)
for id in "${ids[@]}"; do
  mapfile -t run < <(printf '%s' "${by_id[$id]}")
  echo "syncing wandb run $id (${#run[@]} piece(s))"
  wandb sync --id "$id" "${run[@]}"
done
