"""Recall@1 over a 20,000 x 20,000 query/database set against the bare neighbour searches.

The package's ``recall_at_k`` (exact search with canonical tie order, then the hit count against each
query's true matches) is timed on random 256-d descriptors, against the faster of two bare searches on
the same arrays: faiss's flat (brute-force) L2 index and a chunked ``torch.cdist`` + ``topk``. The
truth lists (places within 25 m along a 20 km route) are built once, before timing, as the protocol
builds them from positions. Target: recall / fastest bare search <= 1.2. The protocol's per-domain
scoring (``multi_session_recall``: a radius search for the truths, then the same search per pair of
runs) is timed on the same arrays, split into 4 runs, for information.

    python benchmarks/evaluation_speed.py                       # 20k x 20k, 2 threads
    python benchmarks/evaluation_speed.py --n 5000 --repeats 2  # quicker
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
import torch

from kdfplus_pl.data.tuples import neighbours_within
from kdfplus_pl.metrics import _hit_counts, multi_session_recall, recall_at_k

sys.path.insert(0, str(Path(__file__).parent))
from _timing import median_time


def bare_torch(q: torch.Tensor, db: torch.Tensor, chunk: int = 4096) -> torch.Tensor:
    return torch.cat(
        [torch.cdist(q[s : s + chunk], db).topk(1, dim=1, largest=False).indices for s in range(0, len(q), chunk)]
    )


def set_hit_count(neighbours: np.ndarray, positives) -> int:
    """The hit test as first written, one Python set per query (the "before" of docs/benchmarks.md)."""
    sets = [set(np.asarray(p).tolist()) for p in positives]
    return sum(1 for row, pos in zip(neighbours.tolist(), sets) if row[0] in pos)


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--n", type=int, default=20000, help="queries = database size")
    p.add_argument("--dim", type=int, default=256)
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--threads", type=int, default=2)
    args = p.parse_args(argv)
    torch.set_num_threads(args.threads)
    rng = np.random.default_rng(0)
    n = args.n
    # Database and queries: two traversals of one route, 1 m apart; descriptors noisy copies of a place code.
    along = np.sort(rng.uniform(0, n, n))
    place = rng.standard_normal((n, args.dim)).astype(np.float32)
    db = place + 0.5 * rng.standard_normal((n, args.dim)).astype(np.float32)
    q = place[rng.permutation(n)] + 0.5 * rng.standard_normal((n, args.dim)).astype(np.float32)
    pos_db = np.stack([along, np.zeros(n)], 1)
    pos_q = pos_db[rng.permutation(n)] + rng.normal(0, 2.0, (n, 2))
    truth = neighbours_within(np.concatenate([pos_db, pos_q]), 25.0, include_self=False)
    positives = [truth.row(n + i)[truth.row(n + i) < n] for i in range(n)]
    qt, dbt = torch.from_numpy(q), torch.from_numpy(db)

    timings = {
        "recall_at_k (R@1)": lambda: recall_at_k(qt, dbt, positives, 1),
        "bare torch cdist+topk": lambda: bare_torch(qt, dbt),
    }
    try:
        import faiss

        faiss.omp_set_num_threads(args.threads)

        def bare_faiss():
            index = faiss.IndexFlatL2(args.dim)
            index.add(db)
            return index.search(q, 1)

        timings["bare faiss IndexFlatL2"] = bare_faiss
    except ImportError:
        print("faiss is not installed: comparing against torch alone")
    nn1 = bare_torch(qt, dbt).numpy()
    timings["hit test only, vectorised (now)"] = lambda: _hit_counts(nn1, positives, [1])
    timings["hit test only, Python sets (before)"] = lambda: set_hit_count(nn1, positives)
    med = {name: median_time(fn, args.repeats) for name, fn in timings.items()}
    print(f"{n} queries x {n} database, {args.dim}-d, {args.threads} thread(s), median of {args.repeats}")
    for name, t in med.items():
        print(f"  {name:28s} {t:8.3f} s")
    bare = min(t for name, t in med.items() if name.startswith("bare"))
    print(
        f"  Recall@1 / fastest bare search = {med['recall_at_k (R@1)'] / bare:.2f}  (target <= 1.2); "
        f"with the earlier set-based hit test it would be "
        f"{(med['recall_at_k (R@1)'] - med['hit test only, vectorised (now)'] + med['hit test only, Python sets (before)']) / bare:.2f}"
    )
    assert _hit_counts(nn1, positives, [1])[0] == set_hit_count(nn1, positives)

    # The protocol's scoring of one domain: 4 runs of n/2 scans (half of them queries), all pairs.
    emb = torch.cat([dbt[: n // 2], qt[: n // 2]])
    runs = np.repeat(np.arange(4), len(emb) // 4 + 1)[: len(emb)]
    positions = np.concatenate([pos_db[: n // 2], pos_q[: n // 2]])
    is_query = rng.random(len(emb)) < 0.5
    t_ms = median_time(lambda: multi_session_recall(emb, positions, runs, is_query, 25.0), 1)
    print(f"  for information: multi_session_recall over {len(emb)} scans in 4 runs (12 pairs): {t_ms:.3f} s")


if __name__ == "__main__":
    main()
