"""Batch-hard triplet margin loss on geometric masks, with per-sample values.

Place recognition has no class labels: positives are scans within the positive
threshold of the anchor, negatives are scans beyond the negative threshold, and
the band in between is ignored. So mining works on boolean masks built from
poses (see :mod:`kdfplus_pl.data.datamodule`), and the loss itself is
pytorch-metric-learning's ``TripletMarginLoss`` fed with the mined triplets
(InCloud / MinkLoc3D: margin 0.2, ``swap=True``, unnormalised Euclidean
distance, mean over the non-zero terms).

Later methods need more than the scalar: the loss-prediction head regresses each
anchor's own loss, and the rehearsal loss compares the teacher's and the
student's loss *on the same triple*. Hence :class:`TripletResult` carries the
per-sample values and the mined ``(anchor, positive, negative)`` indices, and
:func:`triplet_losses` scores given triples.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from pytorch_metric_learning import distances, losses, reducers

from kdfplus_pl.errors import ConfigError


@dataclass
class TripletResult:
    loss: torch.Tensor  # scalar, mean over non-zero triplets (0 with a graph if none)
    per_sample: torch.Tensor  # (B,) loss of each anchor's mined triplet, 0 where invalid
    valid: torch.Tensor  # (B,) bool: anchor had at least one positive and one negative
    anchors: torch.Tensor  # (M,) long, indices into the batch
    positives: torch.Tensor  # (M,)
    negatives: torch.Tensor  # (M,)
    num_triplets: int
    num_nonzero: int

    @property
    def nonzero_fraction(self) -> float:
        return self.num_nonzero / self.num_triplets if self.num_triplets else 0.0


def pairwise_distances(embeddings: torch.Tensor) -> torch.Tensor:
    """Euclidean distance matrix (B, B), unnormalised embeddings as in MinkLoc3D."""
    return torch.cdist(embeddings, embeddings)


def mine_batch_hard(
    dist: torch.Tensor, pos_mask: torch.Tensor, neg_mask: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """Hardest positive (farthest) and hardest negative (closest) per anchor.

    Returns ``(valid, anchors, positives, negatives)``; anchors without a
    positive or without a negative in the batch are dropped.
    """
    with torch.no_grad():
        pos_mask = pos_mask.bool()
        neg_mask = neg_mask.bool()
        if dist.shape[0] == 0:  # e.g. a `mix` batch made only of memory samples: no current anchor
            empty = torch.zeros(0, dtype=torch.long, device=dist.device)
            return torch.zeros(0, dtype=torch.bool, device=dist.device), empty, empty, empty
        # Non-positives at -1 so argmax never picks them (distances are >= 0).
        hardest_pos = torch.where(pos_mask, dist, dist.new_full((), -1.0)).argmax(dim=1)
        hardest_neg = torch.where(neg_mask, dist, dist.new_full((), float("inf"))).argmin(dim=1)
        valid = pos_mask.any(dim=1) & neg_mask.any(dim=1)
        anchors = torch.nonzero(valid, as_tuple=False).squeeze(1)
    return valid, anchors, hardest_pos[anchors], hardest_neg[anchors]


class BatchHardTripletLoss:
    """Batch-hard triplet margin loss (margin 0.2, swap) with per-sample values."""

    def __init__(self, margin: float = 0.2, swap: bool = True):
        if margin < 0:
            raise ConfigError(
                f"loss.margin={margin} is negative: the triplet margin must be >= 0 "
                "(the paper and InCloud use 0.2). Fix: set loss.margin=0.2."
            )
        self.margin = float(margin)
        self.swap = bool(swap)
        self._pml = losses.TripletMarginLoss(
            margin=self.margin,
            swap=self.swap,
            distance=distances.LpDistance(normalize_embeddings=False, p=2, power=1),
            reducer=reducers.DoNothingReducer(),
        )

    def triplet_losses(
        self, embeddings: torch.Tensor, anchors: torch.Tensor, positives: torch.Tensor, negatives: torch.Tensor
    ) -> torch.Tensor:
        """Loss of each given triple (M,), e.g. the student's loss on the teacher's triples."""
        if anchors.numel() == 0:
            return embeddings.sum() * 0.0 + embeddings.new_zeros(0)
        out = self._pml(embeddings, indices_tuple=(anchors, positives, negatives))
        return out["loss"]["losses"]

    def __call__(self, embeddings: torch.Tensor, pos_mask: torch.Tensor, neg_mask: torch.Tensor) -> TripletResult:
        dist = pairwise_distances(embeddings.detach())
        valid, a, p, n = mine_batch_hard(dist, pos_mask, neg_mask)
        per_triplet = self.triplet_losses(embeddings, a, p, n)
        nonzero = per_triplet > 0
        num_nonzero = int(nonzero.sum())
        if num_nonzero:
            loss = per_triplet[nonzero].mean()
        else:
            # Keep the graph so a batch of easy triplets still backpropagates (zero) cleanly.
            loss = embeddings.sum() * 0.0
        per_sample = embeddings.new_zeros(embeddings.shape[0])
        per_sample = per_sample.index_put((a,), per_triplet)
        return TripletResult(
            loss=loss,
            per_sample=per_sample,
            valid=valid,
            anchors=a,
            positives=p,
            negatives=n,
            num_triplets=int(a.numel()),
            num_nonzero=num_nonzero,
        )
