"""tools/queue.sh: a pool of slots over a file of runs, the done file, and the lock a running line holds.

The queue runs a stand-in for ``kdfplus-train`` (a shell script that records when each run starts and
ends) from a copy of the script in a folder laid out as the repository is, so no training runs.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import time
from pathlib import Path

import pytest

pytestmark = pytest.mark.slow  # orchestration: each test waits on real processes for a few seconds

QUEUE = Path(__file__).parents[2] / "tools" / "queue.sh"

# Records "start NAME t" and "end NAME t"; a run whose overrides say fail=1 exits 1, sleep=S sleeps S s.
FAKE_TRAIN = """#!/usr/bin/env bash
name=$(echo "$@" | grep -o 'method=[^ ]*' | cut -d= -f2)
secs=$(echo "$@" | grep -o 'sleep=[^ ]*' | cut -d= -f2)
echo "start $name $(date +%s.%N)" >> "$EVENTS"
sleep "${secs:-0.5}"
echo "end $name $(date +%s.%N)" >> "$EVENTS"
echo "$@" | grep -q 'fail=1' && exit 1
exit 0
"""


@pytest.fixture
def repo(tmp_path):
    """A folder with tools/queue.sh, the stand-in trainer in .venv/bin and the commit's worktree."""
    root = tmp_path / "repo"
    (root / "tools").mkdir(parents=True)
    shutil.copy(QUEUE, root / "tools" / "queue.sh")
    (root / ".venv" / "bin").mkdir(parents=True)
    train = root / ".venv" / "bin" / "kdfplus-train"
    train.write_text(FAKE_TRAIN)
    train.chmod(0o755)
    (root / ".worktrees" / "abc1234").mkdir(parents=True)
    return root


def _queue(repo: Path, lines: list[str], out: Path, slots: int = 2, wait: bool = True, poll: float = 0.2):
    qfile = repo / "queue.txt"
    qfile.write_text("# a comment line\n\n" + "\n".join(lines) + "\n")
    env = {**os.environ, "EVENTS": str(repo / "events.txt"), "SLOTS": str(slots), "QUEUE_POLL_S": str(poll)}
    cmd = ["bash", str(repo / "tools" / "queue.sh"), "abc1234", str(qfile), str(out)]
    if wait:
        return subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=120)
    return subprocess.Popen(cmd, env=env)


def _events(repo: Path) -> list[tuple[str, str, float]]:
    rows = (repo / "events.txt").read_text().split("\n")
    return [(k, n, float(t)) for k, n, t in (r.split() for r in rows if r)]


def _most_at_once(events) -> int:
    now = most = 0
    for kind, _, _ in sorted(events, key=lambda e: e[2]):
        now += 1 if kind == "start" else -1
        most = max(most, now)
    return most


@pytest.mark.skipif(shutil.which("flock") is None, reason="queue.sh needs flock (util-linux)")
def test_a_slot_is_refilled_as_soon_as_its_run_ends(repo, tmp_path):
    # One long run and three short ones on two slots: the short ones run one after another beside it.
    lines = ["method=long sleep=4", "method=a sleep=0.5", "method=b sleep=0.5", "method=c sleep=0.5"]
    res = _queue(repo, lines, tmp_path / "out")
    assert res.returncode == 0, res.stderr
    ev = _events(repo)
    assert _most_at_once(ev) == 2  # two slots, never more
    end_long = next(t for k, n, t in ev if k == "end" and n == "long")
    start_c = next(t for k, n, t in ev if k == "start" and n == "c")
    assert start_c < end_long  # the last short run did not wait for the long one
    assert sorted((repo / "queue.txt.done").read_text().split("\n")[:-1]) == sorted(lines)


@pytest.mark.skipif(shutil.which("flock") is None, reason="queue.sh needs flock (util-linux)")
def test_done_lines_are_skipped_and_a_failed_line_is_not_marked_done(repo, tmp_path):
    lines = ["method=a", "method=bad fail=1", "method=c"]
    (repo / "queue.txt.done").write_text("method=a\n")
    res = _queue(repo, lines, tmp_path / "out")
    assert res.returncode == 0, res.stderr
    assert sorted(n for k, n, _ in _events(repo) if k == "start") == ["bad", "c"]
    assert (repo / "queue.txt.done").read_text().split("\n")[:-1] == ["method=a", "method=c"]
    logs = sorted(p.name for p in (tmp_path / "out" / "logs").glob("*.log"))
    assert len(logs) == 2 and all(name.startswith(("bad-default-seed0-", "c-default-seed0-")) for name in logs)


@pytest.mark.skipif(shutil.which("flock") is None, reason="queue.sh needs flock (util-linux)")
def test_a_second_queue_skips_the_line_running_and_counts_it_against_its_slots(repo, tmp_path):
    out = tmp_path / "out"
    first = _queue(repo, ["method=long sleep=3"], out, slots=1, wait=False)
    deadline = time.time() + 30
    while not (repo / "events.txt").exists() and time.time() < deadline:
        time.sleep(0.1)
    # The second queue holds the running line and two more, on two slots: one slot is taken by the first
    # queue's run, so its own two run one after the other, and the running line is not started again.
    res = _queue(repo, ["method=long sleep=3", "method=a sleep=1", "method=b sleep=1"], out, slots=2)
    assert first.wait(timeout=60) == 0 and res.returncode == 0, res.stderr
    ev = _events(repo)
    assert [n for k, n, _ in ev if k == "start"].count("long") == 1
    assert _most_at_once(ev) == 2
    done = (repo / "queue.txt.done").read_text().split("\n")[:-1]
    assert sorted(done) == ["method=a sleep=1", "method=b sleep=1", "method=long sleep=3"]


@pytest.mark.skipif(shutil.which("flock") is None, reason="queue.sh needs flock (util-linux)")
def test_a_line_another_queue_finished_while_this_one_waited_is_not_run_again(repo, tmp_path):
    out = tmp_path / "out"
    lines = ["method=long sleep=2", "method=short sleep=0.3"]
    # The first queue polls often: when its long run ends it runs the short line at once. The second polls
    # slowly, waiting on the same slot, and finds the short line done when it looks again.
    first = _queue(repo, lines, out, slots=1, wait=False, poll=0.2)
    deadline = time.time() + 30
    while not (repo / "events.txt").exists() and time.time() < deadline:
        time.sleep(0.1)
    res = _queue(repo, lines, out, slots=1, poll=4)
    assert first.wait(timeout=60) == 0 and res.returncode == 0, res.stderr
    starts = [n for k, n, _ in _events(repo) if k == "start"]
    assert starts.count("short") == 1 and starts.count("long") == 1
    assert sorted((repo / "queue.txt.done").read_text().split("\n")[:-1]) == sorted(lines)


def test_without_flock_the_queue_says_what_to_install(repo, tmp_path):
    empty = tmp_path / "bin"
    empty.mkdir()
    res = subprocess.run(
        ["/bin/bash", str(repo / "tools" / "queue.sh"), "abc1234", str(repo / "queue.txt"), str(tmp_path / "out")],
        env={"PATH": str(empty)},
        capture_output=True,
        text=True,
        timeout=30,
    )
    assert res.returncode == 2 and "needs flock" in res.stderr and "util-linux" in res.stderr
