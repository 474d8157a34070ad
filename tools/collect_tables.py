"""Sort finished runs into the folders the tables of docs/results.md read, as trimmed summaries.

    .venv/bin/python tools/collect_tables.py OUT RUN_DIR [RUN_DIR ...]

OUT/table2: Table II's and Fig. 5's rows (and the joint model, ``joint``); OUT/table5: the
ablations of KDF+ (``kdf_plus_*`` presets); OUT/table4: KDF+ at another rehearsal weight ω, tagged
``_w<ω>`` (KDF+ at the paper's ω = 0.08 is the Table II row). Each goes through ``kdfplus-report
--collect``, so the copies are the same trimmed summaries it writes. A run without results.json (not
finished) is skipped and named.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from kdfplus_pl.summarize import main as report

PAPER_OMEGA = 0.08


def destination(result: dict) -> tuple[str, str | None]:
    """(table folder, method tag) of one results.json."""
    cfg = result["config"]
    method = cfg["method"]
    if (cfg.get("protocol") or {}).get("mode") == "joint":
        return "table2", None  # its results.json already names it "joint"
    if method["name"].startswith("kdf_plus_"):
        return "table5", None
    omega = ((method.get("rehearsal") or {}).get("weight")) if method["name"] == "kdf_plus" else None
    if omega is not None and omega != PAPER_OMEGA:
        return "table4", f"_w{omega:g}"
    return "table2", None


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("out", type=Path)
    ap.add_argument("runs", nargs="+", type=Path)
    args = ap.parse_args(argv)
    for run in args.runs:
        path = run / "results.json"
        if not path.exists():
            print(f"collect_tables: skipping {run}: no results.json (not finished)", file=sys.stderr)
            continue
        folder, tag = destination(json.loads(path.read_text()))
        extra = ["--tag", tag] if tag else []
        report([str(path), "--collect", str(args.out / folder), "--tables", "detail", *extra])


if __name__ == "__main__":
    main()
