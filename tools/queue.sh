#!/usr/bin/env bash
# Run a list of kdfplus-train commands two at a time, one torch thread each, from a worktree at a fixed
# commit, so that edits in the main checkout never change the code a queued run executes.
#   tools/queue.sh COMMIT QUEUE_FILE OUT_ROOT      (QUEUE_FILE: one line of Hydra overrides per run)
# Each run's output goes under OUT_ROOT; a finished line is appended to QUEUE_FILE.done.
set -euo pipefail
commit=$1 queue=$2 out=$3
here=$(cd "$(dirname "$0")/.." && pwd)
tree=$here/.worktrees/$commit
[ -d "$tree" ] || git -C "$here" worktree add --detach "$tree" "$commit" >/dev/null
export OMP_NUM_THREADS=1 MKL_NUM_THREADS=1 WANDB_MODE=disabled PYTHONPATH=$tree
log_name() {  # method, backbone, seed and a digest of the whole line: short enough for any file system
  local words=" $1 "
  local m b s
  m=$(echo "$words" | grep -o ' method=[^ ]*' | head -1 | cut -d= -f2)
  b=$(echo "$words" | grep -o ' backbone=[^ ]*' | head -1 | cut -d= -f2)
  s=$(echo "$words" | grep -o ' seed=[^ ]*' | head -1 | cut -d= -f2)
  echo "${m:-run}-${b:-default}-seed${s:-0}-$(echo "$1" | sha1sum | cut -c1-10)"
}
run() {
  grep -qxF -- "$1" "$queue.done" 2>/dev/null && return 0
  (cd "$tree" && "$here/.venv/bin/kdfplus-train" $1 output.root="$out" data.root="$here/data_cache" logger=csv > "$out/logs/$(log_name "$1").log" 2>&1) \
    && echo "$1" >> "$queue.done"
}
mkdir -p "$out/logs"
mapfile -t lines < <(grep -v '^\s*#' "$queue" | sed '/^\s*$/d')
for ((i = 0; i < ${#lines[@]}; i += 2)); do
  run "${lines[i]}" &
  [ $((i + 1)) -lt ${#lines[@]} ] && run "${lines[i + 1]}" &
  wait
done
