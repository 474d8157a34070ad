"""First-hit ray casting against the simulator's primitives, vectorised over rays x primitives.

A scene is a :class:`Primitives`: oriented boxes (buildings, cars, walls,
fences, hedges), vertical cylinders (poles, tree trunks), ellipsoids (tree
crowns, bushes) and the ground plane z = 0. :func:`cast` intersects every ray
of one origin with every primitive analytically (slab test, quadratics) and
keeps the nearest hit, so only the first surface along a ray is seen: a wall
hides what stands behind it. Foliage is porous: a ray entering a crown returns
from inside it with probability ``1 - porosity`` and passes through otherwise,
as LiDAR beams partly penetrate vegetation.

Cost is rays x primitives per call; the sensors keep it small by culling (a
spinning sensor casts one azimuth sector at a time against the primitives that
overlap it, a push-broom line only against those its scan plane cuts), see
:mod:`kdfplus_pl.sim.sensors`. No Python loop runs over rays or points.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

# Surface labels of a hit (useful for tests and for dropping returns from water).
NONE, GROUND, BOX, CYLINDER, CROWN = 0, 1, 2, 3, 4
_EPS = 1e-3


@dataclass(frozen=True)
class Primitives:
    """Arrays of primitives, one row each (float32).

    box:      cx, cy, cos(yaw), sin(yaw), half_length, half_width, z0, z1
    cylinder: cx, cy, radius, z0, z1
    crown:    cx, cy, cz, radius_xy, radius_z, porosity
    """

    box: np.ndarray
    cylinder: np.ndarray
    crown: np.ndarray

    @staticmethod
    def empty() -> Primitives:
        return Primitives(np.zeros((0, 8), np.float32), np.zeros((0, 5), np.float32), np.zeros((0, 6), np.float32))

    def __len__(self) -> int:
        return len(self.box) + len(self.cylinder) + len(self.crown)

    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """Bounding circles in xy of every primitive (boxes, then cylinders, then crowns): centres (M, 2), radii (M,)."""
        centres = np.concatenate([self.box[:, :2], self.cylinder[:, :2], self.crown[:, :2]])
        radii = np.concatenate([np.hypot(self.box[:, 4], self.box[:, 5]), self.cylinder[:, 2], self.crown[:, 3]])
        return centres, radii

    def take(self, keep: np.ndarray) -> Primitives:
        """The primitives where ``keep`` (a mask in :meth:`bounds` order) is true."""
        nb, nc = len(self.box), len(self.cylinder)
        return Primitives(self.box[keep[:nb]], self.cylinder[keep[nb : nb + nc]], self.crown[keep[nb + nc :]])


def _boxes(o: np.ndarray, d: np.ndarray, box: np.ndarray) -> np.ndarray:
    """Entry distance of each ray into each oriented box (inf where missed): (R, Mb)."""
    cx, cy, c, s, hx, hy, z0, z1 = box.T
    ox, oy = o[0] - cx, o[1] - cy
    lx, ly = ox * c + oy * s, -ox * s + oy * c  # origin in each box's frame (Mb,)
    dx, dy, dz = d[:, 0:1], d[:, 1:2], d[:, 2:3]
    ddx, ddy = dx * c + dy * s, -dx * s + dy * c  # directions in each box's frame (R, Mb)
    with np.errstate(divide="ignore", invalid="ignore"):
        ix, iy, iz = 1.0 / ddx, 1.0 / ddy, 1.0 / dz
        ax, bx = (-hx - lx) * ix, (hx - lx) * ix
        ay, by = (-hy - ly) * iy, (hy - ly) * iy
        az, bz = (z0 - o[2]) * iz, (z1 - o[2]) * iz
        # fmin/fmax ignore the NaN of 0 * inf (a ray exactly along a face).
        near = np.fmax(np.fmax(np.fmin(ax, bx), np.fmin(ay, by)), np.fmin(az, bz))
        far = np.fmin(np.fmin(np.fmax(ax, bx), np.fmax(ay, by)), np.fmax(az, bz))
    return np.where((near <= far) & (near > _EPS), near, np.inf)


def _cylinders(o: np.ndarray, d: np.ndarray, cyl: np.ndarray) -> np.ndarray:
    """Entry distance into each vertical cylinder's side (inf where missed): (R, Mc)."""
    cx, cy, r, z0, z1 = cyl.T
    px, py = o[0] - cx, o[1] - cy
    dx, dy, dz = d[:, 0:1], d[:, 1:2], d[:, 2:3]
    a = dx * dx + dy * dy
    b = 2.0 * (dx * px + dy * py)
    c = px * px + py * py - r * r
    disc = b * b - 4.0 * a * c
    with np.errstate(invalid="ignore", divide="ignore"):
        t = (-b - np.sqrt(disc)) / (2.0 * a)
    z = o[2] + t * dz
    return np.where((disc >= 0) & (t > _EPS) & (z >= z0) & (z <= z1), t, np.inf)


def _crowns(o: np.ndarray, d: np.ndarray, crown: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Return distance from each porous ellipsoid (inf where missed or passed through): (R, Mv)."""
    cx, cy, cz, r, rz, porosity = crown.T
    k = r / rz  # scale z so the ellipsoid becomes a sphere of radius r
    px, py, pz = o[0] - cx, o[1] - cy, (o[2] - cz) * k
    dx, dy, dz = d[:, 0:1], d[:, 1:2], d[:, 2:3] * k
    a = dx * dx + dy * dy + dz * dz
    b = 2.0 * (dx * px + dy * py + dz * pz)
    c = px * px + py * py + pz * pz - r * r
    disc = b * b - 4.0 * a * c
    hit = disc >= 0
    with np.errstate(invalid="ignore"):
        root = np.sqrt(np.where(hit, disc, 0.0))
    t0 = np.maximum((-b - root) / (2.0 * a), _EPS)
    t1 = (-b + root) / (2.0 * a)
    hit &= t1 > _EPS
    out = np.full(hit.shape, np.inf, np.float32)
    rows, cols = np.nonzero(hit)  # draws only for the pairs that meet a crown
    if len(rows):
        u = rng.random((2, len(rows)), dtype=np.float32)
        returned = u[0] >= porosity[cols]
        depth = (t1[rows, cols] - t0[rows, cols]) * 0.5 * u[1] ** 2  # returns cluster near the crown's skin
        out[rows[returned], cols[returned]] = (t0[rows, cols] + depth)[returned]
    return out


def cast(
    origin: np.ndarray, dirs: np.ndarray, prims: Primitives, rng: np.random.Generator, max_range: float
) -> tuple[np.ndarray, np.ndarray]:
    """Nearest hit of each ray from one ``origin`` (3,) along unit ``dirs`` (R, 3).

    Returns (range (R,) float32, inf where nothing is hit within ``max_range``;
    surface label (R,) int8: NONE / GROUND / BOX / CYLINDER / CROWN).
    """
    o = np.asarray(origin, np.float32)
    d = np.asarray(dirs, np.float32)
    best = np.full(len(d), np.inf, np.float32)
    label = np.full(len(d), NONE, np.int8)
    with np.errstate(divide="ignore"):
        ground = np.where(d[:, 2] < 0, -o[2] / d[:, 2], np.inf).astype(np.float32)
    candidates = [(GROUND, ground[:, None])]
    if len(prims.box):
        candidates.append((BOX, _boxes(o, d, prims.box)))
    if len(prims.cylinder):
        candidates.append((CYLINDER, _cylinders(o, d, prims.cylinder)))
    if len(prims.crown):
        candidates.append((CROWN, _crowns(o, d, prims.crown, rng)))
    for kind, t in candidates:
        t = t.min(axis=1)
        closer = t < best
        best = np.where(closer, t, best)
        label = np.where(closer, kind, label).astype(np.int8)
    beyond = best > max_range
    best[beyond] = np.inf
    label[beyond] = NONE
    return best, label
