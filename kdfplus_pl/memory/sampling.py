"""Which pairs of a finished domain enter the memory.

``random`` (every baseline): anchors drawn uniformly without replacement.

``loss_aware`` (KDF+): anchors drawn without replacement with per-draw
probability p_i = L̂_i / Σ_j L̂_j over the anchors not yet chosen, L̂ the loss
head's prediction. Successive sampling of that kind is exactly the
Gumbel-top-k trick (Efraimidis & Spirakis): keys log L̂_i + Gumbel noise, keep
the k largest — one vectorised draw instead of k renormalisations. L̂ is the
prediction itself, clipped at 0 (the head's output is unbounded) and floored at
``floor`` × its mean: most triplet targets are exactly 0, and a cloud whose
prediction is 0 would otherwise never be drawn, so the floor keeps every cloud
reachable without flattening the paper's proportionality above it. (A softplus of
the predictions, tried before, maps triplet losses of 0–0.5 to 0.69–0.97, a
near-uniform draw: docs/methods.md.)

The stored partner of a chosen anchor is a random true positive (seeded),
preferring clouds not already chosen, as InCloud never reuses a cloud.
"""

from __future__ import annotations

import numpy as np

from kdfplus_pl.data.tuples import Csr


def loss_weights(predicted: np.ndarray, floor: float = 0.01) -> np.ndarray:
    """Sampling weights ∝ the predicted losses (clipped at 0), floored at ``floor`` × their mean.

    All predictions ≤ 0 (an untrained head) leave nothing to be proportional to: the draw is uniform.
    """
    w = np.clip(np.asarray(predicted, np.float64), 0.0, None)
    mean = w.mean() if w.size else 0.0
    if not mean > 0:
        return np.ones_like(w)
    return np.maximum(w, floor * mean)


def successive_sample(weights: np.ndarray, k: int, rng: np.random.Generator) -> np.ndarray:
    """k indices without replacement, each draw ∝ weight among those left (Gumbel-top-k), in draw order."""
    weights = np.asarray(weights, np.float64)
    k = min(int(k), int((weights > 0).sum()))
    keys = np.log(np.where(weights > 0, weights, 1.0)) + rng.gumbel(size=len(weights))
    keys[weights <= 0] = -np.inf
    order = np.argsort(-keys, kind="stable")
    return order[:k]


def choose_partners(anchors: np.ndarray, positives: Csr, rng: np.random.Generator) -> np.ndarray:
    used = {int(a) for a in anchors}
    partners = []
    for a in anchors:
        pos = positives.row(int(a))
        free = [int(p) for p in pos if int(p) not in used]
        p = free[rng.integers(len(free))] if free else int(pos[rng.integers(len(pos))])
        used.add(p)
        partners.append(p)
    return np.asarray(partners, np.int64)


def select_pairs(
    positives: Csr, k: int, rng: np.random.Generator, weights: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """k (anchor, positive) pairs among anchors that have a positive; ``weights`` None → uniform."""
    has_pos = positives.counts() > 0
    w = np.where(has_pos, 1.0 if weights is None else weights, 0.0)
    anchors = successive_sample(w, k, rng)
    return anchors, choose_partners(anchors, positives, rng)
