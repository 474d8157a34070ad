"""Training tuples from poses: positives and non-negatives by distance.

The CL-LPR convention (InCloud's generators, PointNetVLAD's benchmark):
positives of a scan are the other scans within ``positive`` metres; its
non-negatives are the scans within ``negative`` metres (itself included);
everything else is a negative, and the band between the two thresholds is
neither. Lists are kept as CSR arrays (``ptr``, ``idx``) so a store holds them
as two flat ``.npy`` files instead of a pickle of Python lists.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree


@dataclass(frozen=True)
class Csr:
    """Variable-length integer lists: row i is ``idx[ptr[i]:ptr[i+1]]`` (sorted)."""

    ptr: np.ndarray
    idx: np.ndarray

    def row(self, i: int) -> np.ndarray:
        return self.idx[self.ptr[i] : self.ptr[i + 1]]

    def counts(self) -> np.ndarray:
        return np.diff(self.ptr)

    def __len__(self) -> int:
        return len(self.ptr) - 1

    @classmethod
    def from_lists(cls, lists) -> Csr:
        counts = np.fromiter((len(x) for x in lists), dtype=np.int64, count=len(lists))
        ptr = np.zeros(len(lists) + 1, dtype=np.int64)
        np.cumsum(counts, out=ptr[1:])
        idx = (
            np.concatenate([np.sort(np.asarray(x, dtype=np.int64)) for x in lists])
            if len(lists)
            else np.zeros(0, np.int64)
        )
        return cls(ptr=ptr, idx=idx.astype(np.int64, copy=False))


def neighbours_within(positions: np.ndarray, radius: float, include_self: bool) -> Csr:
    """For each position, the sorted indices of positions within ``radius`` (<=)."""
    tree = cKDTree(np.asarray(positions, dtype=np.float64))
    lists = tree.query_ball_point(positions, r=radius)
    if not include_self:
        lists = [[j for j in row if j != i] for i, row in enumerate(lists)]
    return Csr.from_lists(lists)


def build_tuples(positions: np.ndarray, positive: float, negative: float) -> tuple[Csr, Csr]:
    """(positives excluding self, non-negatives including self) for training scans."""
    return (
        neighbours_within(positions, positive, include_self=False),
        neighbours_within(positions, negative, include_self=True),
    )
