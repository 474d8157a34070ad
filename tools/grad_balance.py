"""How the loss terms share the step: each term's mean gradient norm per domain, from a run's metrics.csv.

    .venv/bin/python tools/grad_balance.py RUN_DIR [RUN_DIR ...]

Reads the ``grad_norm/<term>`` columns that a run trained with ``log_grad_norms=true`` logs (‖∂term/∂θ‖
over the backbone, each term with its weight, at every logged step) and prints, per domain, their means
and each term's share of L_PR's (``pr``). A run without those columns is named and skipped.
"""

from __future__ import annotations

import argparse
import csv
import statistics
import sys
from pathlib import Path


def balance(metrics_csv: Path) -> dict[int, dict[str, float]]:
    """{domain: {term: mean gradient norm}} over the logged steps of each domain."""
    rows = list(csv.DictReader(metrics_csv.read_text().splitlines()))
    terms = sorted({k.removeprefix("grad_norm/") for r in rows for k in r if k.startswith("grad_norm/")})
    out: dict[int, dict[str, float]] = {}
    for domain in sorted({int(float(r["domain"])) for r in rows if r.get("domain")}):
        mine = [r for r in rows if r.get("domain") and int(float(r["domain"])) == domain]
        means = {}
        for term in terms:
            values = [float(r[f"grad_norm/{term}"]) for r in mine if r.get(f"grad_norm/{term}")]
            if values:
                means[term] = statistics.mean(values)
        if means:
            out[domain] = means
    return out


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("runs", nargs="+", type=Path)
    args = ap.parse_args(argv)
    for run in args.runs:
        table = balance(run / "logs" / "metrics.csv") if (run / "logs" / "metrics.csv").exists() else {}
        if not table:
            print(f"grad_balance: {run} has no grad_norm/ columns (train it with log_grad_norms=true)", file=sys.stderr)
            continue
        print(f"{run.name}")
        for domain, means in table.items():
            pr = means.get("pr")
            cells = [
                f"{t} {v:.3f}" + (f" ({v / pr:.2f} × pr)" if pr and t != "pr" else "") for t, v in sorted(means.items())
            ]
            print(f"  domain {domain + 1}: " + ", ".join(cells))


if __name__ == "__main__":
    main()
