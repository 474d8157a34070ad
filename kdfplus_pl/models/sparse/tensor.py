"""Sparse voxel tensors: coordinates held once per stride by a coordinate manager, features per layer.

Coordinates follow MinkowskiEngine's convention: integer voxel indices of the finest grid, so
a tensor at stride ``s`` has coordinates that are multiples of ``s``. Each row is
``[batch, x, y, z]``. All tensors of one forward pass share a :class:`CoordinateManager`,
which holds the coordinates of every stride and caches the kernel maps between them: a map
is built once per forward and reused by every layer that needs it (both convolutions of a
residual block, the transposed convolution that inverts a downsampling, self-attention).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import torch

__all__ = ["CoordinateManager", "SparseTensor", "quantize_batch"]

# Voxel keys pack (batch, x, y, z) into one int64: 16 bits per axis (±32767 voxels, i.e. ±327 in
# normalised units at the default 0.01 voxel) and 15 bits for the batch index.
AXIS_BITS = 16
AXIS_OFFSET = 1 << (AXIS_BITS - 1)
BATCH_BITS = 63 - 3 * AXIS_BITS


def encode(coords: torch.Tensor) -> torch.Tensor:
    """One sortable int64 key per ``[b, x, y, z]`` row (order: batch, then x, y, z)."""
    c = coords.long()
    xyz = c[:, 1:] + AXIS_OFFSET
    key = c[:, 0]
    for axis in range(3):
        key = (key << AXIS_BITS) | xyz[:, axis]
    return key


def decode(keys: torch.Tensor) -> torch.Tensor:
    """The ``[b, x, y, z]`` rows of packed keys (the inverse of :func:`encode`)."""
    mask = (1 << AXIS_BITS) - 1
    axes = [((keys >> (AXIS_BITS * (2 - a))) & mask) - AXIS_OFFSET for a in range(3)]
    return torch.stack([keys >> (3 * AXIS_BITS), *axes], dim=1)


def check_range(coords: torch.Tensor) -> None:
    if coords.numel() == 0:
        return
    xyz = coords[:, 1:]
    if int(xyz.min()) < -AXIS_OFFSET + 64 or int(xyz.max()) >= AXIS_OFFSET - 64:
        raise ValueError(
            f"voxel coordinates span [{int(xyz.min())}, {int(xyz.max())}], beyond the ±{AXIS_OFFSET - 64} a key holds: "
            "the clouds are not normalised, or the voxel size is too small for them (backbone.model.voxel_size)"
        )
    if int(coords[:, 0].max()) >= (1 << BATCH_BITS):
        raise ValueError(f"batch of {int(coords[:, 0].max()) + 1} clouds exceeds the {1 << BATCH_BITS} a key holds")


@dataclass(eq=False)
class CoordinateManager:
    """Coordinates per stride and the kernel maps between them, for one forward pass."""

    batch_size: int
    coords: dict[int, torch.Tensor] = field(default_factory=dict)
    cache: dict[Any, Any] = field(default_factory=dict)

    def sorted_keys(self, stride: int) -> tuple[torch.Tensor, torch.Tensor]:
        """Sorted voxel keys of a stride and the permutation that sorts them (a hash table by bisection)."""
        k = ("sorted", stride)
        if k not in self.cache:
            keys = encode(self.coords[stride])
            self.cache[k] = torch.sort(keys)
        return self.cache[k]

    def add_stride(self, stride: int, keys: torch.Tensor) -> None:
        """Register a stride's voxels from sorted unique keys (``torch.unique``'s output): the rows are in
        key order, so the bisection table is the keys themselves and needs no second sort."""
        self.coords[stride] = decode(keys)
        self.cache[("sorted", stride)] = (keys, torch.arange(len(keys), device=keys.device))

    def lookup(self, stride: int, query: torch.Tensor) -> torch.Tensor:
        """Row index at ``stride`` of each query coordinate, -1 where no voxel is there."""
        keys, order = self.sorted_keys(stride)
        q = encode(query)
        if keys.numel() == 0:
            return torch.full_like(q, -1)
        pos = torch.searchsorted(keys, q).clamp(max=keys.numel() - 1)
        return torch.where(keys[pos] == q, order[pos], torch.full_like(pos, -1))

    def batch_index(self, stride: int) -> torch.Tensor:
        return self.coords[stride][:, 0]


@dataclass(eq=False)
class SparseTensor:
    """Features of the occupied voxels at one stride; the coordinates live in the manager."""

    feats: torch.Tensor
    stride: int
    manager: CoordinateManager

    @property
    def coords(self) -> torch.Tensor:
        return self.manager.coords[self.stride]

    @property
    def batch_index(self) -> torch.Tensor:
        return self.manager.batch_index(self.stride)

    @property
    def batch_size(self) -> int:
        return self.manager.batch_size

    def replace(self, feats: torch.Tensor) -> SparseTensor:
        if feats.shape[0] != self.feats.shape[0]:
            raise ValueError(f"{feats.shape[0]} feature rows for {self.feats.shape[0]} voxels")
        return SparseTensor(feats, self.stride, self.manager)

    def __add__(self, other: SparseTensor) -> SparseTensor:
        if other.manager is not self.manager or other.stride != self.stride:
            raise ValueError("adding sparse tensors needs the same coordinates (manager and stride)")
        return self.replace(self.feats + other.feats)


def quantize_batch(
    clouds: torch.Tensor, voxel_size: float, features: str = "ones"
) -> tuple[SparseTensor, torch.Tensor]:
    """Quantise a batch of clouds ``(B, P, 3)`` into one sparse tensor, vectorised over the batch.

    One ``torch.unique`` over the packed keys of all B·P points finds the occupied voxels
    (sorted, so the result does not depend on the order of the points). ``features``:
    ``"ones"`` (MinkLoc3D: a constant 1 per voxel) or ``"mean"`` (the mean of the voxel's
    points, in normalised coordinates). Returns the tensor and, for every point, the row of
    its voxel (``(B, P)``), for code that maps voxel features back to points.
    """
    if clouds.dim() != 3 or clouds.shape[-1] != 3:
        raise ValueError(f"expected clouds (B, P, 3), got {tuple(clouds.shape)}")
    if voxel_size <= 0:
        raise ValueError(f"voxel_size must be positive, got {voxel_size}")
    b, p, _ = clouds.shape
    xyz = torch.floor(clouds.detach() / voxel_size).long().reshape(b * p, 3)
    batch = torch.arange(b, device=clouds.device).repeat_interleave(p)
    coords = torch.cat([batch[:, None], xyz], dim=1)
    check_range(coords)
    keys, inverse = torch.unique(encode(coords), return_inverse=True)
    manager = CoordinateManager(batch_size=b)
    manager.add_stride(1, keys)
    n = len(keys)
    if features == "ones":
        feats = torch.ones(n, 1, device=clouds.device, dtype=clouds.dtype)
    elif features == "mean":
        flat = clouds.reshape(b * p, 3)
        total = torch.zeros(n, 3, device=clouds.device, dtype=clouds.dtype).index_add_(0, inverse, flat)
        count = torch.bincount(inverse, minlength=n).to(clouds.dtype)
        feats = total / count[:, None]
    else:
        raise ValueError(f"voxel features must be 'ones' or 'mean', got {features!r}")
    return SparseTensor(feats, 1, manager), inverse.view(b, p)
