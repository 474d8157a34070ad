"""Training augmentations of InCloud / MinkLoc3D (aug_mode 1), vectorised over the batch.

Per cloud, in this order: jitter (sigma 0.001, clipped at 0.002), random point
removal (a share r ~ U[0, 0.1] set to the origin, so the point count stays
fixed), a random translation (0.01 * N(0, 1) per axis), random block removal
(p = 0.4; a rectangle of U[0.02, 0.33] of the xy bounding box area with aspect
U[0.3, 3.3], its points set to the origin). Then one set transform for the
whole batch: a rotation about z within ±5° and flips of x and y (p = 0.25 each).

They run on the device inside the training step with a generator seeded from
(seed, domain, step), so a resumed run draws exactly the same augmentations.
"""

from __future__ import annotations

import math

import torch


def augment_batch(clouds: torch.Tensor, generator: torch.Generator) -> torch.Tensor:
    b, n, _ = clouds.shape
    dev, dt = clouds.device, clouds.dtype

    def rand(*shape):
        return torch.rand(*shape, generator=generator, device=dev, dtype=dt)

    def randn(*shape):
        return torch.randn(*shape, generator=generator, device=dev, dtype=dt)

    x = clouds + (0.001 * randn(b, n, 3)).clamp(-0.002, 0.002)
    removed = rand(b, n) < 0.1 * rand(b, 1)
    x = x + 0.01 * randn(b, 1, 3)
    # Random block removal on the xy bounding box of each cloud.
    lo = x[..., :2].amin(dim=1)
    hi = x[..., :2].amax(dim=1)
    area = (hi - lo).prod(dim=1) * (0.02 + 0.31 * rand(b))
    log_aspect = math.log(0.3) + (math.log(3.3) - math.log(0.3)) * rand(b)
    aspect = log_aspect.exp()
    w = (area * aspect).sqrt()
    h = (area / aspect).sqrt()
    cx = lo[:, 0] + (hi[:, 0] - lo[:, 0]) * rand(b)
    cy = lo[:, 1] + (hi[:, 1] - lo[:, 1]) * rand(b)
    in_block = ((x[..., 0] - cx[:, None]).abs() <= w[:, None] / 2) & ((x[..., 1] - cy[:, None]).abs() <= h[:, None] / 2)
    in_block &= (rand(b) < 0.4)[:, None]
    x = torch.where((removed | in_block)[..., None], torch.zeros((), device=dev, dtype=dt), x)
    # One set transform for the whole batch.
    angle = (rand(1) * 2 - 1) * math.radians(5)
    c, s = torch.cos(angle), torch.sin(angle)
    rot = torch.stack([torch.cat([c, -s]), torch.cat([s, c])])
    xy = x[..., :2] @ rot.T
    flips = torch.where(rand(2) < 0.25, -1.0, 1.0).to(dt)
    xy = xy * flips
    return torch.cat([xy, x[..., 2:]], dim=-1)
