"""What the validation split costs a protocol run: its evaluation time against the run's wall time.

Each run records the seconds spent scoring each split (``eval_time_s`` in results.json: embedding the
clouds and the retrieval, untrained evaluation included). This script runs the protocol once per
backbone with ``eval.split=both`` and prints the validation split's share; target: <= 15% of a run.
It can also read finished runs instead.

    python benchmarks/validation_cost.py                                   # results preset, PointNetVLAD-small
    python benchmarks/validation_cost.py --backbones pointnetvlad_small minkloc3d_small
    python benchmarks/validation_cost.py --results outputs/results/*/results.json   # finished runs
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

TARGET = 0.15


def run_one(backbone: str, method: str, out: Path, extra: list[str]) -> Path:
    exe = Path(sys.executable).with_name("kdfplus-train")
    cmd = [str(exe), "experiment=results", f"backbone={backbone}", f"method={method}", "eval.split=both",
           f"output.root={out}", "logger=none", *extra]
    env = {**os.environ, "WANDB_MODE": "disabled"}
    subprocess.run(cmd, check=True, env=env, stdout=subprocess.DEVNULL)
    (path,) = out.glob("*/results.json")
    return path


def report(path: Path) -> float:
    res = json.loads(path.read_text())
    t = res.get("eval_time_s") or {}
    wall = float(res["wall_time_s"])
    share = t.get("val", 0.0) / wall
    print(f"{res['method']:>10} / {res['backbone']:<20} wall {wall:7.1f} s   test eval {t.get('test', 0.0):6.1f} s   "
          f"validation eval {t.get('val', 0.0):6.1f} s   validation / run = {share:.3f}"
          f"  ({'within' if share <= TARGET else 'ABOVE'} the {TARGET:.0%} target)")
    return share


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--backbones", nargs="+", default=["pointnetvlad_small"])
    ap.add_argument("--method", default="finetune")
    ap.add_argument("--results", nargs="+", help="read these results.json files instead of running")
    ap.add_argument("overrides", nargs="*", help="more Hydra overrides for the runs")
    args = ap.parse_args()
    if args.results:
        for p in args.results:
            report(Path(p))
        return
    for b in args.backbones:
        with tempfile.TemporaryDirectory() as tmp:
            report(run_one(b, args.method, Path(tmp), args.overrides))


if __name__ == "__main__":
    main()
