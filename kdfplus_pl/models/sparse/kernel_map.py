"""Kernel maps of the pure-PyTorch engine: which input voxel feeds which output voxel, per kernel offset.

Everything is vectorised over voxels and offsets (one ``searchsorted`` for all columns of a
kernel) and cached on the coordinate manager, so the two 3³ convolutions of a block and the
self-attention that follows reuse one map per forward.
"""

from __future__ import annotations

import itertools

import torch

from kdfplus_pl.models.sparse.tensor import CoordinateManager, encode

__all__ = ["cached_pairs", "downsample", "kernel_offsets", "neighbour_table"]


def kernel_offsets(kernel_size: int, device=None) -> torch.Tensor:
    """Offsets ``(K³, 3)`` of an odd kernel, in the order of a dense ``conv3d`` weight's flattened (kx, ky, kz)."""
    if kernel_size % 2 != 1:
        raise ValueError(f"a same-coordinate sparse convolution needs an odd kernel, got {kernel_size}")
    c = kernel_size // 2
    rng = range(-c, c + 1)
    return torch.tensor(list(itertools.product(rng, rng, rng)), dtype=torch.long, device=device)


def neighbour_table(manager: CoordinateManager, stride: int, kernel_size: int) -> torch.Tensor:
    """``(K³, N)``: for output voxel j and offset d, the input row at ``coords[j] + d·stride``, or -1.

    Input and output coordinates are the same set (a generalised sparse convolution with
    stride 1, as MinkowskiEngine's and spconv's submanifold convolutions compute).

    One bisection per (dx, dy) column instead of one per offset (K² instead of K³: 25 instead of 125
    for MinkLoc3D's first kernel): keys sort by (batch, x, y, z), so the voxels of one column with z in
    [z − c·s, z + c·s] are the (at most K) consecutive keys from the first one at or above z − c·s.
    Each of those K candidates is kept when its key lies within c·s of the column's centre key.
    """
    keys, order = manager.sorted_keys(stride)
    k, c, n = kernel_size, kernel_size // 2, keys.numel()
    offsets = kernel_offsets(kernel_size, keys.device) * stride
    if n == 0:
        return keys.new_full((len(offsets), 0), -1)
    zero = encode(torch.zeros(1, 4, dtype=torch.long, device=keys.device))
    # The (dx, dy, 0) offsets, one per column, in kernel order (offset d = column·K + dz + c).
    column = offsets[c::k]
    centre_delta = encode(torch.cat([torch.zeros_like(column[:, :1]), column], 1)) - zero
    # Keys are linear in the coordinates, so a neighbour's key is the voxel's key plus the offset's:
    # queries built from the sorted keys are sorted too, which makes the bisection cache-friendly.
    centre = keys[None, :] + centre_delta[:, None]  # (K², N)
    reach = c * stride
    first = torch.searchsorted(keys, centre - reach)  # (K², N)
    cand = first[:, None, :] + torch.arange(k, device=keys.device)[None, :, None]  # (K², K, N)
    inside = cand < n
    cand = cand.clamp(max=n - 1)
    diff = keys[cand] - centre[:, None, :]
    col, j, voxel = torch.nonzero(inside & (diff >= -reach) & (diff <= reach), as_tuple=True)
    # The hit's offset index from its column and z distance; different candidates of a voxel's column
    # are different keys, so no two land on the same (offset, voxel).
    d = col * k + torch.div(diff[col, j, voxel] + reach, stride, rounding_mode="floor")
    table = keys.new_full((k**3, n), -1)
    table[d, order[voxel]] = order[cand[col, j, voxel]]  # back to the voxels' own row order
    return table


def cached_pairs(
    manager: CoordinateManager, stride: int, kernel_size: int
) -> list[tuple[int, torch.Tensor, torch.Tensor]]:
    """Per offset with any match: (offset index, input rows, output rows), built once per forward."""
    key = ("pairs", stride, kernel_size)
    if key not in manager.cache:
        table = neighbour_table(manager, stride, kernel_size)
        # One nonzero over the whole table (row-major, so grouped by offset), split by the offsets' counts.
        d, o = torch.nonzero(table >= 0, as_tuple=True)
        counts = torch.bincount(d, minlength=table.shape[0]).tolist()
        rows = table[d, o]
        found = [(k, i, j) for k, (i, j, n) in enumerate(zip(rows.split(counts), o.split(counts), counts)) if n]
        manager.cache[key] = found
    return manager.cache[key]


def downsample(manager: CoordinateManager, stride: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Halve the resolution: for each voxel at ``stride``, its parent row at ``2·stride`` and its offset 0..7.

    The parent of ``c`` is ``floor(c / 2s)·2s`` (MinkowskiEngine's kernel-2, stride-2 output);
    its coordinates are registered in the manager. Offset index ``4·dx + 2·dy + dz``, each
    ``d ∈ {0, 1}``, matches a dense kernel-2 ``conv3d`` weight flattened over (kx, ky, kz).
    """
    key = ("down", stride)
    if key not in manager.cache:
        coords = manager.coords[stride]
        coarse = coords.clone()
        coarse[:, 1:] = torch.div(coords[:, 1:], 2 * stride, rounding_mode="floor") * (2 * stride)
        if 2 * stride in manager.coords:
            parent = manager.lookup(2 * stride, coarse)
        else:
            # One unique gives both the coarse voxels (sorted) and each fine voxel's parent row.
            keys, parent = torch.unique(encode(coarse), return_inverse=True)
            manager.add_stride(2 * stride, keys)
        delta = torch.div(coords[:, 1:] - coarse[:, 1:], stride, rounding_mode="floor")
        offset = delta[:, 0] * 4 + delta[:, 1] * 2 + delta[:, 2]
        manager.cache[key] = (parent, offset)
    return manager.cache[key]
