"""The datasets a domain store is read through: training pairs (one domain, or several for joint
training), evaluation clouds, the geometric masks of a mixed batch, and the batch helpers they share.

A training batch is a dict of tensors built in one vectorised fetch (``__getitems__``): ``clouds``
(B, P, 3), ``positions`` (B, 2), ``domain`` (B,), ``is_memory`` (B,), ``index`` (B,) (train-local id),
and per-sample thresholds ``pos_th`` / ``neg_th``. The positive / negative masks are built from poses by
:func:`geometric_masks` *after* batches are combined, so current-domain and memory samples get the right
masks (positives only within one domain; other domains are always negatives) without any per-pair
Python work.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
import torch
from torch.utils.data import Dataset

from kdfplus_pl.data.store import DomainStore, EvalSet


def geometric_masks(batch: dict[str, torch.Tensor]) -> tuple[torch.Tensor, torch.Tensor]:
    """(positive, negative) masks (B, B) from positions, domains and per-sample thresholds.

    positive: same domain, within the anchor's positive threshold, not itself.
    negative: another domain, or beyond the anchor's negative threshold.
    Equal to the store's CSR tuples for clouds of one domain (tested).
    """
    pos = batch["positions"].to(torch.float64)
    dist = torch.cdist(pos, pos)
    same = batch["domain"][:, None] == batch["domain"][None, :]
    eye = torch.eye(len(pos), dtype=torch.bool, device=pos.device)
    positive = same & (dist <= batch["pos_th"][:, None]) & ~eye
    negative = ~same | (dist > batch["neg_th"][:, None])
    return positive, negative


class PairDataset(Dataset):
    """Training clouds of one domain, fetched a whole batch at a time."""

    def __init__(self, store: DomainStore, domain_id: int, is_memory: bool = False):
        self.store = store
        self.domain_id = int(domain_id)
        self.is_memory = bool(is_memory)
        th = store.thresholds
        self.pos_th, self.neg_th = float(th.train_positive), float(th.train_negative)

    def __len__(self) -> int:
        return len(self.store.train_idx)

    def __getitems__(self, indices: list[int]) -> dict[str, torch.Tensor]:
        local = np.asarray(indices, dtype=np.int64)
        rows = self.store.train_idx[local]
        order = np.argsort(rows)  # sorted reads are faster on a memory map
        clouds = np.empty((len(rows), *self.store.clouds.shape[1:]), np.float32)
        clouds[order] = self.store.clouds[rows[order]]
        b = len(rows)
        return {
            "clouds": torch.from_numpy(clouds),
            "positions": torch.from_numpy(np.asarray(self.store.positions[rows], np.float64)),
            "domain": torch.full((b,), self.domain_id, dtype=torch.long),
            "is_memory": torch.full((b,), self.is_memory, dtype=torch.bool),
            "index": torch.from_numpy(local),
            "pos_th": torch.full((b,), self.pos_th, dtype=torch.float64),
            "neg_th": torch.full((b,), self.neg_th, dtype=torch.float64),
        }

    def __getitem__(self, i: int) -> dict[str, torch.Tensor]:
        return {k: v[0] for k, v in self.__getitems__([i]).items()}


class EvalDataset(Dataset):
    """The clouds of one domain's test set (databases of every run) or validation split, in their order."""

    def __init__(self, store: DomainStore, split: str | EvalSet = "test"):
        self.store = store
        self.idx = store.split(split).idx

    def __len__(self) -> int:
        return len(self.idx)

    def __getitems__(self, indices: list[int]) -> dict[str, torch.Tensor]:
        local = np.asarray(indices, dtype=np.int64)
        rows = self.idx[local]
        return {
            "clouds": torch.from_numpy(np.ascontiguousarray(self.store.clouds[rows])),
            "index": torch.from_numpy(local),
        }


def gather_by_part(parts, which: np.ndarray, local: np.ndarray) -> dict[str, torch.Tensor]:
    """One batch from several PairDatasets: sample i is ``parts[which[i]]``'s clouds ``local[i]``, in order.

    ``parts`` is anything indexed by the ids in ``which`` (a list, or a dict by domain id). Each part
    is read once, with one vectorised fetch, and the samples are put back in the requested order.
    """
    batches, order = [], []
    for k in np.unique(which):
        sel = np.flatnonzero(which == k)
        batches.append(parts[int(k)].__getitems__(local[sel].tolist()))
        order.append(sel)
    batch = {key: torch.cat([b[key] for b in batches]) for key in batches[0]}
    inverse = torch.from_numpy(np.argsort(np.concatenate(order)))
    return {key: v[inverse] for key, v in batch.items()}


class ConcatPairDataset(Dataset):
    """Several domains' training clouds in one index space (joint training)."""

    def __init__(self, parts: Sequence[PairDataset]):
        self.parts = list(parts)
        self.offsets = np.cumsum([0] + [len(p) for p in self.parts])

    def __len__(self) -> int:
        return int(self.offsets[-1])

    def __getitems__(self, indices: list[int]) -> dict[str, torch.Tensor]:
        idx = np.asarray(indices, np.int64)
        which = np.searchsorted(self.offsets, idx, side="right") - 1
        batch = gather_by_part(self.parts, which, idx - self.offsets[which])
        batch["index"] = torch.from_numpy(idx)  # ids in the joint index space
        return batch


def identity_collate(batch: Any) -> Any:
    """The batches arrive whole from ``__getitems__``: nothing to collate."""
    return batch
