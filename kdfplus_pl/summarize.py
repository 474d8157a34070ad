"""kdfplus-report: tables from results.json files (mean ± std over seeds, one row per method).

    kdfplus-report outputs/results/*/results.json                 # print a markdown table
    kdfplus-report --collect docs/results outputs/results/*/results.json   # also keep trimmed copies

The trimmed copies (no resolved config, just what the tables need and the overrides that made the run)
are what docs/results/ accumulates across sessions.
"""

from __future__ import annotations

import argparse
import json
import statistics
from pathlib import Path
from typing import Any

KEEP = ("domains", "recall_at_1", "mean_recall_at_1", "forgetting", "forgetting_common", "method", "backbone",
        "seed", "untrained_recall_at_1", "wall_time_s")


def trim(result: dict[str, Any]) -> dict[str, Any]:
    out = {k: result.get(k) for k in KEEP}
    cfg = result.get("config") or {}
    out["settings"] = {
        "epochs": (cfg.get("trainer") or {}).get("max_epochs"),
        "num_points": ((cfg.get("data") or {}).get("preprocess") or {}).get("num_points"),
        "preset": (cfg.get("data") or {}).get("preset"),
        "lr": (cfg.get("optim") or {}).get("lr"),
    }
    return out


def _fmt(values: list[float]) -> str:
    values = [v for v in values if v is not None]
    if not values:
        return "—"
    if len(values) == 1:
        return f"{values[0]:.2f}"
    return f"{statistics.mean(values):.2f} ± {statistics.stdev(values):.2f}"


def table(results: list[dict[str, Any]]) -> str:
    groups: dict[tuple[str, str], list[dict[str, Any]]] = {}
    for r in results:
        groups.setdefault((r["method"], r["backbone"]), []).append(r)
    lines = ["| method | backbone | seeds | mR@1 ↑ | F ↓ (paper) | F (common) | R@1 after training, per domain |",
             "|---|---|---|---|---|---|---|"]
    for (method, backbone), rs in sorted(groups.items()):
        diag = [_fmt([r["recall_at_1"][t][t] for r in rs]) for t in range(len(rs[0]["domains"]))]
        lines.append(f"| {method} | {backbone} | {len(rs)} | {_fmt([r['mean_recall_at_1'] for r in rs])} | "
                     f"{_fmt([r['forgetting'] for r in rs])} | {_fmt([r['forgetting_common'] for r in rs])} | "
                     f"{' / '.join(diag)} |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("files", nargs="+", help="results.json files")
    ap.add_argument("--collect", help="folder to keep trimmed copies in (named method-backbone-seedN.json)")
    args = ap.parse_args(argv)
    results = []
    for f in args.files:
        r = json.loads(Path(f).read_text())
        results.append(trim(r) if "config" in r else r)
    if args.collect:
        out = Path(args.collect)
        out.mkdir(parents=True, exist_ok=True)
        for r in results:
            (out / f"{r['method']}-{r['backbone']}-seed{r['seed']}.json").write_text(json.dumps(r, indent=1) + "\n")
    print(table(results))


if __name__ == "__main__":
    main()
