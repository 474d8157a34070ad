"""What the validation split costs a protocol run: the same run with ``eval.split=both`` against ``test``.

Both runs train on the same trajectory (evaluation draws no random numbers), so what differs is the
evaluation: each records its seconds of evaluation (``eval_time_s`` in results.json: the embedding
passes, one per domain over the union of the splits, and the retrieval). The extra evaluation time of
``both`` over ``test`` is the validation split's cost; target <= 15% of a run.

    python benchmarks/validation_cost.py                                   # results preset, PointNetVLAD-small
    python benchmarks/validation_cost.py --backbones pointnetvlad_small minkloc3d_small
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


def run_one(backbone: str, method: str, split: str, out: Path, extra: list[str]) -> dict:
    exe = Path(sys.executable).with_name("kdfplus-train")
    cmd = [
        str(exe),
        "experiment=results",
        f"backbone={backbone}",
        f"method={method}",
        f"eval.split={split}",
        f"output.root={out}",
        "logger=none",
        *extra,
    ]
    subprocess.run(cmd, check=True, env={**os.environ, "WANDB_MODE": "disabled"}, stdout=subprocess.DEVNULL)
    (path,) = out.glob("*/results.json")
    return json.loads(path.read_text())


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--backbones", nargs="+", default=["pointnetvlad_small"])
    ap.add_argument("--method", default="finetune")
    ap.add_argument("overrides", nargs="*", help="more Hydra overrides for the runs")
    args = ap.parse_args()
    # "--backbones a b key=value" leaves the overrides in the backbone list: move them where they belong.
    args.overrides += [b for b in args.backbones if "=" in b]
    args.backbones = [b for b in args.backbones if "=" not in b]
    for b in args.backbones:
        with tempfile.TemporaryDirectory() as tmp:
            test = run_one(b, args.method, "test", Path(tmp) / "test", args.overrides)
            both = run_one(b, args.method, "both", Path(tmp) / "both", args.overrides)
        same = test["recall_at_1"] == both["recall_at_1"]
        extra = both["eval_time_s"] - test["eval_time_s"]
        share = extra / test["wall_time_s"]
        print(
            f"{args.method} / {b}: run {test['wall_time_s']:.1f} s with the test sets, {both['wall_time_s']:.1f} s "
            f"with both; evaluation {test['eval_time_s']:.1f} s -> {both['eval_time_s']:.1f} s: the validation "
            f"split adds {extra:.1f} s = {share:.1%} of a run ({'within' if share <= TARGET else 'ABOVE'} the "
            f"{TARGET:.0%} target); test recalls identical: {same}"
        )


if __name__ == "__main__":
    main()
