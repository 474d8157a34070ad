#!/usr/bin/env bash
# Run a list of kdfplus-train commands two at a time, one torch thread each, from a worktree at a fixed
# commit, so that edits in the main checkout never change the code a queued run executes.
#   tools/queue.sh COMMIT QUEUE_FILE OUT_ROOT      (QUEUE_FILE: one line of Hydra overrides per run)
# Each run's output goes under OUT_ROOT; a finished line is appended to QUEUE_FILE.done. A slot is refilled
# as soon as its run ends (runs of one queue can differ in cost several times over). Each running line
# holds a lock (OUT_ROOT/logs/NAME.lock, released when its process ends, killed or not), so a second queue
# over the same file skips the lines being run and counts them against its slots (SLOTS=2 by default;
# QUEUE_POLL_S, 15 by default, is how often a full queue looks for a free slot).
set -euo pipefail
command -v flock >/dev/null || { echo "tools/queue.sh needs flock, which util-linux provides (Debian: apt install util-linux)" >&2; exit 2; }
commit=$1 queue=$2 out=$3
slots=${SLOTS:-2} poll=${QUEUE_POLL_S:-15}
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
done_line() { grep -qxF -- "$1" "$queue.done" 2>/dev/null; }
running() { ! flock -n "$out/logs/$(log_name "$1").lock" true; }  # its lock is held by a live run
busy() {  # how many of the queue's lines are running now, in this queue or another
  local n=0 line
  for line in "${lines[@]}"; do running "$line" && n=$((n + 1)); done
  echo "$n"
}
run() {
  local name
  name=$(log_name "$1")
  exec {lock}>"$out/logs/$name.lock"
  flock -n "$lock" || return 0  # another queue took it meanwhile
  done_line "$1" && return 0  # or finished it while this one waited for a slot
  (cd "$tree" && "$here/.venv/bin/kdfplus-train" $1 output.root="$out" data.root="$here/data_cache" logger=csv > "$out/logs/$name.log" 2>&1) \
    && echo "$1" >> "$queue.done"
}
mkdir -p "$out/logs"
mapfile -t lines < <(grep -v '^\s*#' "$queue" | sed '/^\s*$/d')
for line in "${lines[@]}"; do
  if done_line "$line" || running "$line"; then continue; fi
  while [ "$(busy)" -ge "$slots" ]; do sleep "$poll"; done
  run "$line" &
  sleep 1  # its lock is taken before the slots are counted again
done
wait
