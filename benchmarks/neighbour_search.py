"""Time exact kNN: torch chunked cdist + topk vs faiss IndexFlatL2 (CPU).

    python benchmarks/neighbour_search.py [--queries 3000 --database 20000 --dim 256 --k 25 --repeats 5]

Both run on the same random float32 data with 2 threads. The neighbour sets are
compared allowing for ties: where they differ, every differing neighbour must be
(numerically) as far as the k-th neighbour, checked with float64 distances.
Exits 1 if a genuine mismatch is found.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time

import numpy as np
import torch

from kdfplus_pl.metrics import nearest_neighbours, nearest_neighbours_faiss


def _time_interleaved(fns: dict, repeats: int) -> tuple[dict, dict]:
    """Median seconds per function. Calls are interleaved (a, b, c, a, b, c, ...)
    so a change in machine load hits every contender alike."""
    outs = {name: fn() for name, fn in fns.items()}  # warm-up, not timed
    times: dict = {name: [] for name in fns}
    for _ in range(repeats):
        for name, fn in fns.items():
            t0 = time.perf_counter()
            outs[name] = fn()
            times[name].append(time.perf_counter() - t0)
    return {n: statistics.median(t) for n, t in times.items()}, outs


def _raw_torch(q: torch.Tensor, db: torch.Tensor, k: int, chunk: int = 4096):
    # plain cdist + topk, for the cost of nearest_neighbours' tie canonicalisation
    parts = [torch.cdist(q[s : s + chunk], db).topk(k, dim=1, largest=False) for s in range(0, len(q), chunk)]
    return torch.cat([p.values for p in parts]), torch.cat([p.indices for p in parts])


def compare_sets(q, db, idx_a, idx_b, rtol=1e-4):
    """(identical rows, rows differing only among (near-)ties, genuinely different rows)."""
    identical = ties = wrong = 0
    k = idx_a.shape[1]
    for i in range(len(q)):
        a, b = set(idx_a[i].tolist()), set(idx_b[i].tolist())
        if a == b:
            identical += 1
            continue
        d = np.linalg.norm(db.astype(np.float64) - q[i].astype(np.float64), axis=1)
        kth = np.partition(d, k - 1)[k - 1]
        diff = np.fromiter(a ^ b, dtype=np.int64)
        if np.all(np.abs(d[diff] - kth) <= rtol * kth + 1e-6):
            ties += 1
        else:
            wrong += 1
    return identical, ties, wrong


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--queries", type=int, default=3000)
    p.add_argument("--database", type=int, default=20000)
    p.add_argument("--dim", type=int, default=256)
    p.add_argument("--k", type=int, default=25)
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args(argv)

    import faiss

    torch.set_num_threads(args.threads)
    faiss.omp_set_num_threads(args.threads)
    rng = np.random.default_rng(args.seed)
    q = rng.standard_normal((args.queries, args.dim), dtype=np.float32)
    db = rng.standard_normal((args.database, args.dim), dtype=np.float32)
    qt, dbt = torch.from_numpy(q), torch.from_numpy(db)

    print(
        f"queries={args.queries} database={args.database} dim={args.dim} k={args.k} "
        f"repeats={args.repeats} threads={args.threads} torch={torch.__version__} faiss={faiss.__version__}"
    )

    med, outs = _time_interleaved(
        {
            "torch": lambda: nearest_neighbours(qt, dbt, args.k),
            "raw": lambda: _raw_torch(qt, dbt, args.k),
            "faiss": lambda: nearest_neighbours_faiss(q, db, args.k),
        },
        args.repeats,
    )
    t_torch, t_raw, t_faiss = med["torch"], med["raw"], med["faiss"]
    (d_t, i_t), (d_f, i_f) = outs["torch"], outs["faiss"]

    identical, ties, wrong = compare_sets(q, db, i_t.numpy(), i_f.numpy())
    max_dd = float((d_t - d_f).abs().max())

    print(f"torch nearest_neighbours (chunked cdist+topk): {t_torch * 1e3:9.1f} ms (median)")
    print(f"  of which raw cdist+topk, no tie handling:   {t_raw * 1e3:9.1f} ms (median)")
    print(f"faiss IndexFlatL2:                             {t_faiss * 1e3:9.1f} ms (median)")
    print(f"ratio faiss/torch = {t_faiss / t_torch:.2f}  (<1: faiss faster)")
    print(
        f"neighbour sets: {identical} identical, {ties} differ only by (near-)ties, {wrong} mismatched; "
        f"max |distance diff| = {max_dd:.2e}"
    )
    return 1 if wrong else 0


if __name__ == "__main__":
    sys.exit(main())
