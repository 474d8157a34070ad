"""kdfplus-report: tables and figures from results.json files (mean ± std over seeds).

    kdfplus-report outputs/results/*/results.json                 # print the markdown tables
    kdfplus-report --collect docs/results outputs/results/*/results.json   # also keep trimmed copies
    kdfplus-report docs/results/*.json --csv table.csv --figures docs/figures   # CSV + Fig. 1 / Fig. 3 PNGs
    kdfplus-report --collect docs/results/omega --tag _w0.01 RUN/results.json  # a variant of one preset
    kdfplus-report docs/results/v3/table2/*.json --paired finetune --split val   # paired by seed
    kdfplus-report --render docs/results.md          # regenerate every table block of a markdown file

Tables: the per-run detail (one row per method and backbone) and the paper's Table II layout (methods ×
backbones, mR@1 ↑ and F ↓, and an overall mean over backbones; best in bold); with ``--paired``, each
method minus the baseline seed by seed (the mean and spread of the differences); ``--tables fusion``:
the fusion weight each run fused with after each step.

``--render FILE`` fills every block of FILE written as
``<!-- kdfplus-report ARGS -->`` … ``<!-- /kdfplus-report -->`` with what ``kdfplus-report ARGS`` prints
(file patterns are expanded from the current folder), so tables in documents are generated, never typed;
``--check`` fails instead of writing when a block is out of date.

The trimmed copies (no resolved config, just what the tables need and the overrides that made the run)
are what docs/results/ accumulates.
"""

from __future__ import annotations

import argparse
import glob
import json
import re
import shlex
import statistics
import sys
from pathlib import Path
from typing import Any

from kdfplus_pl.utils import atomic_write_text

KEEP = (
    "domains",
    "recall_at_1",
    "mean_recall_at_1",
    "forgetting",
    "forgetting_common",
    "method",
    "backbone",
    "seed",
    "untrained_recall_at_1",
    "wall_time_s",
    "peak_rss_mb",
    # Another CPU or thread count trains on another trajectory (docs/choices.md): a kept run says which,
    # and on which code and benchmark generator (null for real data).
    "machine",
    "code_commit",
    "generator_version",
    "eval_split",
    "parts",
)
# The validation split's figures that a trimmed copy keeps (``--split val`` tabulates them).
VAL_KEEP = ("recall_at_1", "mean_recall_at_1", "forgetting", "forgetting_common", "untrained_recall_at_1")
SPLIT_KEYS = ("recall_at_1", "mean_recall_at_1", "forgetting", "forgetting_common", "untrained_recall_at_1")
# What the tables and figures read from every run; a file without them is refused by name.
REQUIRED = ("domains", "recall_at_1", "method", "backbone", "seed")  # mR@1 and F may be null (one step)


def trim(result: dict[str, Any]) -> dict[str, Any]:
    out = {k: result.get(k) for k in KEEP}
    val = result.get("val")
    out["val"] = {k: val.get(k) for k in VAL_KEEP} if isinstance(val, dict) else None
    cfg = result.get("config") or {}
    out["settings"] = {
        "epochs": (cfg.get("trainer") or {}).get("max_epochs"),
        "num_points": ((cfg.get("data") or {}).get("preprocess") or {}).get("num_points"),
        "preset": (cfg.get("data") or {}).get("preset"),
        "lr": (cfg.get("optim") or {}).get("lr"),
        "rehearsal_weight": ((cfg.get("method") or {}).get("rehearsal") or {}).get("weight"),
        # The whole method block (a few lines): a variant collected under a --tag shows what made it one.
        "method": cfg.get("method"),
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
    groups = _groups(results)
    lines = [
        "| method | backbone | seeds | mR@1 ↑ | F ↓ (paper) | F (common) | R@1 after training, per domain |",
        "|---|---|---|---|---|---|---|",
    ]
    for (method, backbone), rs in sorted(groups.items()):
        diag = [_fmt([r["recall_at_1"][t][t] for r in rs]) for t in range(len(rs[0]["domains"]))]
        lines.append(
            f"| {method} | {backbone} | {len(rs)} | {_fmt([r['mean_recall_at_1'] for r in rs])} | "
            f"{_fmt([r['forgetting'] for r in rs])} | {_fmt([r['forgetting_common'] for r in rs])} | "
            f"{' / '.join(diag)} |"
        )
    return "\n".join(lines)


def _groups(results):
    groups: dict[tuple[str, str], list[dict[str, Any]]] = {}
    for r in results:
        groups.setdefault((r["method"], r["backbone"]), []).append(r)
    return groups


def one_run_per_seed(results: list[dict[str, Any]], files: list[str], keep_newest: bool) -> list[dict[str, Any]]:
    """Refuse two runs of one (method, backbone, seed): averaged, they would count as two seeds.

    A stale run of an older config, or a variant such as another ω, lands there easily; ``keep_newest``
    keeps the file modified last instead, and says which it dropped.
    """
    chosen: dict[tuple, int] = {}
    for i, r in enumerate(results):
        key = (r["method"], r["backbone"], r["seed"])
        j = chosen.get(key)
        if j is None:
            chosen[key] = i
            continue
        if not keep_newest:
            raise SystemExit(
                f"kdfplus-report: error: {files[j]} and {files[i]} are both {key[0]} on {key[1]}, seed {key[2]}; "
                "pass one of them, --tag a variant apart (e.g. --tag _w0.01), or --keep-newest"
            )
        newer, older = (i, j) if Path(files[i]).stat().st_mtime >= Path(files[j]).stat().st_mtime else (j, i)
        print(
            f"kdfplus-report: keeping {files[newer]}, dropping {files[older]} (same method, backbone and seed)",
            file=sys.stderr,
        )
        chosen[key] = newer
    return [results[i] for i in sorted(chosen.values())]


def on_split(result: dict[str, Any], split: str, name: str) -> dict[str, Any]:
    """The run with its validation figures where the tables read the test ones (``--split val``)."""
    if split == "test":
        return result
    val = result.get("val")
    if not isinstance(val, dict) or val.get("recall_at_1") is None:
        raise SystemExit(
            f"kdfplus-report: error: {name} has no validation figures (a run without a validation "
            "split, or measured before it existed); drop it, or tabulate the test figures (--split test)"
        )
    return {**result, **{k: val.get(k) for k in SPLIT_KEYS}}


def mixed_provenance(results: list[dict[str, Any]]) -> list[str]:
    """Warnings for the rows of one backbone and seed that come from different machines (CPU, torch
    threads) or commits: their trajectories differ for reasons besides the method, so a paired
    comparison between them (one method minus another, seed by seed) mixes in that difference."""
    seen: dict[tuple[str, Any], dict[tuple, list[str]]] = {}
    for r in results:
        m = r.get("machine") or {}
        key = (m.get("cpu"), m.get("torch_threads"), r.get("code_commit"))
        seen.setdefault((r["backbone"], r["seed"]), {}).setdefault(key, []).append(r["method"])
    out = []
    for (backbone, seed), kinds in sorted(seen.items(), key=lambda kv: (kv[0][0], str(kv[0][1]))):
        if len(kinds) > 1:
            parts = "; ".join(
                f"{sorted(ms)} on {cpu or '?'}, {threads or '?'} thread(s), commit {(commit or '?')[:12]}"
                for (cpu, threads, commit), ms in kinds.items()
            )
            out.append(
                f"{backbone} seed {seed} mixes machines or commits: {parts}. Differences between these "
                "rows include the machine's or the code's, not only the method's."
            )
    return out


def _mean(values):
    values = [v for v in values if v is not None]
    return statistics.mean(values) if values else None


def paper_table(results: list[dict[str, Any]]) -> tuple[str, list[list[str]]]:
    """Table II layout: rows methods; per backbone mR@1 and F (mean ± std), then the overall mean; best bold."""
    groups = _groups(results)
    methods = sorted({m for m, _ in groups})
    backbones = sorted({b for _, b in groups})
    cols = [(b, k) for b in backbones for k in ("mean_recall_at_1", "forgetting")]
    means = {(m, b, k): _mean([r[k] for r in groups.get((m, b), [])]) for m in methods for b, k in cols}
    # The overall mean is over every backbone of the table, so only a method run on all of them has one:
    # a mean over a subset would rank it against others on easier columns (the paper's overall is over all three).
    per_backbone = {
        (m, k): [means[(m, b, k)] for b in backbones] for m in methods for k in ("mean_recall_at_1", "forgetting")
    }
    overall = {key: None if None in vals else statistics.mean(vals) for key, vals in per_backbone.items()}
    best = {}
    for key in [*cols, *[("overall", k) for k in ("mean_recall_at_1", "forgetting")]]:
        vals = {m: (overall[(m, key[1])] if key[0] == "overall" else means[(m, *key)]) for m in methods}
        vals = {m: v for m, v in vals.items() if v is not None}
        if vals:
            best[key] = (max if key[1] == "mean_recall_at_1" else min)(vals, key=vals.get)
    header = [
        "method",
        *[f"{b} {'mR@1 ↑' if k == 'mean_recall_at_1' else 'F ↓'}" for b, k in cols],
        "overall mR@1 ↑",
        "overall F ↓",
    ]
    rows = []
    for m in methods:
        row = [m]
        for b, k in cols:
            cell = _fmt([r[k] for r in groups.get((m, b), [])])
            row.append(f"**{cell}**" if best.get((b, k)) == m and cell != "—" else cell)
        for k in ("mean_recall_at_1", "forgetting"):
            v = overall[(m, k)]
            cell = "—" if v is None else f"{v:.2f}"
            row.append(f"**{cell}**" if best.get(("overall", k)) == m and v is not None else cell)
        rows.append(row)
    md = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)] + ["| " + " | ".join(r) + " |" for r in rows]
    return "\n".join(md), [header, *[[c.replace("**", "") for c in r] for r in rows]]


def paired_table(results: list[dict[str, Any]], baseline: str) -> str:
    """Each method minus ``baseline`` on the same backbone and seed, then the mean ± std of those
    differences over the seeds both have: a difference larger than its spread separates beyond the seeds."""
    groups = _groups(results)
    if not any(m == baseline for m, _ in groups):
        raise SystemExit(f"kdfplus-report: error: --paired {baseline}: no run of {baseline} among the files")
    lines = [
        f"| method | backbone | seeds paired | Δ mR@1 vs {baseline} | Δ F vs {baseline} |",
        "|---|---|---|---|---|",
    ]
    for (method, backbone), rs in sorted(groups.items()):
        base = {r["seed"]: r for r in groups.get((baseline, backbone), [])}
        if method == baseline or not base:
            continue
        pairs = [(r, base[r["seed"]]) for r in rs if r["seed"] in base]
        deltas = {
            k: [a[k] - b[k] for a, b in pairs if a[k] is not None and b[k] is not None]
            for k in ("mean_recall_at_1", "forgetting")
        }
        lines.append(
            f"| {method} | {backbone} | {len(pairs)} | {_fmt(deltas['mean_recall_at_1'])} | "
            f"{_fmt(deltas['forgetting'])} |"
        )
    return "\n".join(lines)


def fusion_table(results: list[dict[str, Any]]) -> str:
    """The fusion weight α each run fused with after each step (``parts.fusion.alpha``), seed by seed:
    for ``fusion.alpha: auto`` the weight its search chose on the memory and the validation split."""
    groups = {k: rs for k, rs in _groups(results).items() if any((r.get("parts") or {}).get("fusion") for r in rs)}
    if not groups:
        return "No run among the files fuses (no parts.fusion in their results)."
    steps = sorted(
        {
            int(t)
            for rs in groups.values()
            for r in rs
            for t in ((r.get("parts") or {}).get("fusion") or {}).get("alpha", {})
        }
    )
    lines = [
        "| method | backbone | mode | " + " | ".join(f"α after step {t}" for t in steps) + " |",
        "|---|---|---|" + "---|" * len(steps),
    ]
    for (method, backbone), rs in sorted(groups.items()):
        rs = sorted(rs, key=lambda r: r["seed"])
        fus = [(r.get("parts") or {}).get("fusion") or {} for r in rs]
        modes = sorted({f.get("mode", "?") for f in fus})
        cells = [" / ".join(f"{f.get('alpha', {}).get(str(t), float('nan')):g}" for f in fus) for t in steps]
        lines.append(f"| {method} | {backbone} | {', '.join(modes)} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n\n(one value a seed, in the order of the seeds)"


def mean_matrix(rs: list[dict[str, Any]]) -> list[list[float | None]]:
    T = len(rs[0]["domains"])
    return [[_mean([r["recall_at_1"][l][t] for r in rs]) for t in range(T)] for l in range(T)]


def figures(results: list[dict[str, Any]], out: Path) -> list[Path]:
    """Fig. 3 (heat-map grid, mean over seeds) and Fig. 1 (first-domain R@1 and Forgetting per step)."""
    from kdfplus_pl.report import plot_first_domain_curves, plot_heatmap_grid

    out.mkdir(parents=True, exist_ok=True)
    groups = _groups(results)
    cells = {key: (rs[0]["domains"], mean_matrix(rs)) for key, rs in groups.items()}
    paths = [plot_heatmap_grid(cells, out / "recall_matrices.png")]
    for backbone in sorted({b for _, b in groups}):
        curves = {}
        for (m, b), (_domains, R) in cells.items():
            if b == backbone:
                first = [row[0] for row in R]
                # Forgetting of the first domain after step l: its best score so far minus its current one.
                forget = [None] + [
                    max(v for v in first[: l + 1] if v is not None) - first[l] for l in range(1, len(first))
                ]
                curves[m] = (first, forget)
        first = next(d for (m, b), (d, _) in cells.items() if b == backbone)[0]
        paths.append(plot_first_domain_curves(curves, out / f"first_domain_curves_{backbone}.png", domain=first))
    return paths


def _parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(
        prog="kdfplus-report", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("files", nargs="*", help="results.json files")
    ap.add_argument("--collect", help="folder to keep trimmed copies in (named method-backbone-seedN.json)")
    ap.add_argument(
        "--tag",
        help="appended to each run's method name, to keep variants of one preset apart "
        "(e.g. --tag _w0.01 for a run with method.rehearsal.weight=0.01)",
    )
    ap.add_argument(
        "--keep-newest",
        action="store_true",
        help="of two runs with the same method, backbone and seed keep the newer file (default: refuse)",
    )
    ap.add_argument("--csv", help="also write the Table II layout as CSV here")
    ap.add_argument("--figures", help="folder for the heat-map grid and the first-domain curves (PNG)")
    ap.add_argument(
        "--split",
        choices=("test", "val"),
        default="test",
        help="tabulate the test sets' figures (default) or the validation split's",
    )
    ap.add_argument("--paired", metavar="BASELINE", help="also tabulate each method minus BASELINE, seed by seed")
    ap.add_argument(
        "--tables",
        default="detail,paper",
        help="which tables to print, comma-separated: detail, paper, paired, fusion (the α each run fused "
        "with after each step) (default: detail,paper; --paired adds paired)",
    )
    ap.add_argument("--render", metavar="FILE", help="regenerate every kdfplus-report block of a markdown file")
    ap.add_argument("--check", action="store_true", help="with --render: fail if a block is out of date, write nothing")
    return ap


def _load(ap: argparse.ArgumentParser, files: list[str], tag: str | None) -> list[dict[str, Any]]:
    results = []
    for f in files:
        try:
            r = json.loads(Path(f).read_text())
        except FileNotFoundError:
            ap.error(
                f"{f} does not exist. A run writes results.json when it ends (or stops at "
                "protocol.stop_after); pass only finished runs' files."
            )
        except (json.JSONDecodeError, UnicodeDecodeError) as exc:
            ap.error(f"{f} is not a results.json ({exc}). Rerun that run's command to rewrite it.")
        except OSError as exc:  # a folder, an unreadable file
            ap.error(f"{f} cannot be read ({exc.strerror}). Pass the run's results.json, e.g. {f}/results.json.")
        if not isinstance(r, dict) or "recall_at_1" not in r:
            ap.error(f"{f} holds no recall_at_1: it is not a kdfplus-train results.json.")
        r = trim(r) if "config" in r else r
        missing = [k for k in REQUIRED if r.get(k) is None]
        if missing:
            ap.error(
                f"{f} lacks {', '.join(missing)}: it is not a whole kdfplus-train results.json. "
                "Rerun that run's command to rewrite it."
            )
        if tag:
            r["method"] = f"{r['method']}{tag}"
        results.append(r)
    return results


def report(args: argparse.Namespace, ap: argparse.ArgumentParser) -> tuple[str, list[str]]:
    """What kdfplus-report prints for ``args``, and its warnings."""
    results = one_run_per_seed(_load(ap, args.files, args.tag), args.files, args.keep_newest)
    if args.collect:
        out = Path(args.collect)
        out.mkdir(parents=True, exist_ok=True)
        for r in results:
            (out / f"{r['method']}-{r['backbone']}-seed{r['seed']}.json").write_text(json.dumps(r, indent=1) + "\n")
    results = [on_split(r, args.split, f"{r['method']} / {r['backbone']} seed {r['seed']}") for r in results]
    tables = [t.strip() for t in args.tables.split(",") if t.strip()]
    if args.paired and "paired" not in tables:
        tables.append("paired")
    unknown = sorted(set(tables) - {"detail", "paper", "paired", "fusion"})
    if unknown:
        ap.error(f"--tables {args.tables}: unknown {', '.join(unknown)} (use detail, paper, paired and/or fusion)")
    if "paired" in tables and not args.paired:
        ap.error("--tables paired needs --paired BASELINE (the method every other is compared with)")
    text = ["Validation split (held-out places of each training region)"] if args.split == "val" else []
    md, rows = paper_table(results)
    make = {
        "detail": lambda: table(results),
        "paper": lambda: md,
        "paired": lambda: paired_table(results, args.paired),
        "fusion": lambda: fusion_table(results),
    }
    text += [make[name]() for name in tables]
    if args.csv:
        import csv

        with open(args.csv, "w", newline="") as f:
            csv.writer(f).writerows(rows)
    if args.figures:
        text += [f"figure: {p}" for p in figures(results, Path(args.figures))]
    return "\n\n".join(text), mixed_provenance(results)


BLOCK = re.compile(r"(<!-- kdfplus-report (?P<args>.*?) -->\n)(?P<body>.*?)(<!-- /kdfplus-report -->)", re.S)


def render(path: str, check: bool) -> int:
    """Regenerate every kdfplus-report block of the markdown file ``path``; with ``check``, only say
    which are out of date (exit status 1)."""
    ap = _parser()
    text = Path(path).read_text()
    stale = []

    def fill(m: re.Match) -> str:
        words = shlex.split(m.group("args"))
        expanded = []
        for w in words:
            hits = sorted(glob.glob(w)) if any(c in w for c in "*?[") else [w]
            if not hits:
                ap.error(f"{path}: the block `kdfplus-report {m.group('args')}` matches no file for {w}")
            expanded += hits
        args = ap.parse_args(expanded)
        if args.render or args.collect or args.csv or args.figures:
            ap.error(
                f"{path}: a block may only print tables (no --render, --collect, --csv, --figures): {m.group('args')}"
            )
        body, warnings = report(args, ap)
        body += "".join(f"\n\n> kdfplus-report: warning: {w}" for w in warnings)
        new = f"{m.group(1)}{body}\n{m.group(4)}"
        if new != m.group(0):
            stale.append(m.group("args"))
        return new

    new_text = BLOCK.sub(fill, text)
    if check:
        for a in stale:
            print(f"kdfplus-report: {path}: out of date: kdfplus-report {a}", file=sys.stderr)
        return 1 if stale else 0
    if stale:
        atomic_write_text(Path(path), new_text)  # a kill mid-write never leaves a half document
    print(f"kdfplus-report: {path}: {len(stale)} block(s) regenerated")
    return 0


def main(argv: list[str] | None = None) -> None:
    ap = _parser()
    args = ap.parse_args(argv)
    if args.render:
        if args.files:
            ap.error("--render FILE takes no results files: each block names its own")
        raise SystemExit(render(args.render, args.check))
    if args.check:
        ap.error("--check goes with --render FILE")
    if not args.files:
        ap.error("the following arguments are required: files")
    text, warnings = report(args, ap)
    for warning in warnings:
        print(f"kdfplus-report: warning: {warning}", file=sys.stderr)
    print(text)


if __name__ == "__main__":
    main()
