"""Procedural worlds along a closed road loop, and how they change between traversals.

Four layouts stand in for the paper's domains:

- ``urban_blocks`` (Oxford-like): continuous rows of tall buildings close to
  the kerb, cross streets, street lamps, dense kerbside parking, few trees;
- ``campus`` (DCC-like): large buildings set far back, tree rows and clusters
  on lawns, parking lots, lamp posts, low walls;
- ``riverside`` (Riverside-like): a river on the outer side of most of the
  loop (water gives no return) behind a railing, dense trees and bushes on the
  land side, open ground, a few sheds: sparse and mostly vegetation;
- ``suburb`` (In-house-like): detached houses on regular lots, garages, front
  fences and hedges, garden trees, cars in driveways, utility poles.

A :class:`World` is the static layout of one domain. :meth:`World.scene`
returns the primitives one traversal sees: parked cars come and go and move,
crowns grow or shrink and change porosity with the season, a few objects are
removed and some construction objects appear, scaled by ``change``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from kdfplus_pl.sim.raycast import Primitives

# Object kinds (boxes); removal probabilities per traversal at change = 1.
BUILDING, CAR, WALL, HEDGE, SMALL = 0, 1, 2, 3, 4
_REMOVE = {BUILDING: 0.01, WALL: 0.04, HEDGE: 0.04, SMALL: 0.15}


class Route:
    """A smooth, star-shaped closed loop of a given length, driven counter-clockwise (left = inside)."""

    def __init__(self, length: float, curviness: float, rng: np.random.Generator, samples: int = 4096):
        self.length = float(length)
        self.amp = [curviness / k * rng.normal() for k in (2, 3, 4)]
        self.phase = [rng.uniform(0, 2 * math.pi) for _ in (2, 3, 4)]
        phi = np.linspace(0, 2 * math.pi, samples, endpoint=False)
        pts = np.stack([np.cos(phi), np.sin(phi)], 1) * self._shape(phi)[:, None]
        seg = np.linalg.norm(np.roll(pts, -1, 0) - pts, axis=1)
        self.scale = self.length / seg.sum()
        self.points = pts * self.scale
        self.arc = np.concatenate([[0.0], np.cumsum(seg * self.scale)[:-1]])

    def _shape(self, phi: np.ndarray) -> np.ndarray:
        r = np.ones_like(phi)
        for k, a, p in zip((2, 3, 4), self.amp, self.phase):
            r = r + a * np.cos(k * phi + p)
        return r

    def radius_at(self, phi: np.ndarray) -> np.ndarray:
        """Distance from the loop's centre to the road at polar angle ``phi``."""
        return self._shape(phi) * self.scale

    def frame(self, s: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Position (n, 2), unit tangent (n, 2) and left normal (n, 2) at arc-lengths ``s``."""
        s = np.mod(np.asarray(s, np.float64), self.length)
        i = np.searchsorted(self.arc, s, side="right") - 1
        j = (i + 1) % len(self.arc)
        seg = np.where(j == 0, self.length - self.arc[i], self.arc[j] - self.arc[i])
        w = ((s - self.arc[i]) / seg)[:, None]
        pos = self.points[i] * (1 - w) + self.points[j] * w
        tangent = self.points[j] - self.points[i]
        tangent /= np.linalg.norm(tangent, axis=1, keepdims=True)
        normal = np.stack([-tangent[:, 1], tangent[:, 0]], 1)
        return pos, tangent, normal


@dataclass
class World:
    """Static layout of one domain. Rows as in :class:`~kdfplus_pl.sim.raycast.Primitives`."""

    route: Route
    road_half_width: float
    boxes: list = field(default_factory=list)  # (rows (n, 8), kind)
    cylinders: list = field(default_factory=list)  # (rows (n, 5), tree id or -1)
    crowns: list = field(default_factory=list)  # (rows (n, 6), tree id or -1)
    water_band: tuple[float, float] | None = None  # outer-side lateral offsets that are water
    water_arc: tuple[float, float] | None = None  # polar angles (start, extent) where the river runs
    _trees: int = 0

    # --------------------------------------------------------------- placement
    def _place(self, s, side, offset):
        pos, tangent, normal = self.route.frame(s)
        lateral = np.broadcast_to(np.asarray(side, np.float64) * np.asarray(offset, np.float64), (len(pos),))
        centre = pos + normal * lateral[:, None]
        return centre, np.arctan2(tangent[:, 1], tangent[:, 0])

    def add_boxes(self, kind: int, s, side, offset, length, depth, height, yaw_extra=0.0, z0=0.0) -> None:
        s = np.atleast_1d(np.asarray(s, np.float64))
        if not len(s):
            return
        n = len(s)
        centre, yaw = self._place(s, side, offset)
        yaw = yaw + np.broadcast_to(yaw_extra, (n,))
        rows = np.stack(
            [
                centre[:, 0],
                centre[:, 1],
                np.cos(yaw),
                np.sin(yaw),
                np.broadcast_to(length, (n,)) / 2,
                np.broadcast_to(depth, (n,)) / 2,
                np.broadcast_to(z0, (n,)),
                np.broadcast_to(z0, (n,)) + np.broadcast_to(height, (n,)),
            ],
            1,
        )
        self.boxes.append((rows.astype(np.float32), kind))

    def add_cars(self, rng, s, side, offset, yaw_extra=0.0) -> None:
        """Parked cars: 3.8-4.9 m long, 1.8 m wide, 1.4-1.9 m tall."""
        n = len(np.atleast_1d(s))
        self.add_boxes(
            CAR, s, side, offset, rng.uniform(3.8, 4.9, n), 1.8, rng.uniform(1.4, 1.9, n), yaw_extra=yaw_extra
        )

    def add_poles(self, s, side, offset, radius, height) -> None:
        s = np.atleast_1d(np.asarray(s, np.float64))
        if not len(s):
            return
        n = len(s)
        centre, _ = self._place(s, side, offset)
        rows = np.stack(
            [centre[:, 0], centre[:, 1], np.broadcast_to(radius, (n,)), np.zeros(n), np.broadcast_to(height, (n,))], 1
        )
        self.cylinders.append((rows.astype(np.float32), np.full(n, -1)))

    def add_trees(self, rng, s, side, offset, crown=(1.5, 3.5), trunk=(2.0, 5.0)) -> None:
        s = np.atleast_1d(np.asarray(s, np.float64))
        if not len(s):
            return
        n = len(s)
        centre, _ = self._place(s, side, offset)
        r = rng.uniform(*crown, n)
        rz = r * rng.uniform(0.8, 1.4, n)
        base = rng.uniform(*trunk, n)
        ids = self._trees + np.arange(n)
        self._trees += n
        trunks = np.stack([centre[:, 0], centre[:, 1], rng.uniform(0.12, 0.35, n), np.zeros(n), base + rz * 0.5], 1)
        crowns = np.stack([centre[:, 0], centre[:, 1], base + rz, r, rz, np.full(n, 0.5)], 1)
        self.cylinders.append((trunks.astype(np.float32), ids))
        self.crowns.append((crowns.astype(np.float32), ids))

    def add_bushes(self, rng, s, side, offset, radius=(0.6, 1.8)) -> None:
        s = np.atleast_1d(np.asarray(s, np.float64))
        if not len(s):
            return
        n = len(s)
        centre, _ = self._place(s, side, offset)
        r = rng.uniform(*radius, n)
        rz = r * rng.uniform(0.5, 0.9, n)
        rows = np.stack([centre[:, 0], centre[:, 1], rz * 0.8, r, rz, np.full(n, 0.35)], 1)
        self.crowns.append((rows.astype(np.float32), np.full(n, -1)))

    # ------------------------------------------------------------- look-alike stretches
    def route_coordinates(self, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Arc-length s and signed lateral offset (left +) of world points (N, 2) from the nearest road point."""
        from scipy.spatial import cKDTree

        _, i = cKDTree(self.route.points).query(np.asarray(xy, np.float64))
        _, tangent, normal = self.route.frame(self.route.arc[i])
        d = np.asarray(xy, np.float64) - self.route.points[i]
        s = self.route.arc[i] + (d * tangent).sum(1)
        return np.mod(s, self.route.length), (d * normal).sum(1)

    def repeat_stretches(
        self, rng: np.random.Generator, share: float, length: float, jitter: float = 0.0
    ) -> list[tuple[float, float]]:
        """Rebuild ``share`` of the loop as copies of one stretch of ``length`` metres: look-alike places.

        Every primitive of a target stretch is replaced by the source stretch's, carried along the road by
        arc length (its lateral offset and its yaw relative to the road kept). ``jitter`` (metres) makes
        each copy alike rather than equal, as one builder's rows of houses are: every copied object moves by
        N(0, jitter) along and across the road, its height scales by U(1 - 0.1 jitter, 1 + 0.1 jitter), and
        it is left out with probability 0.1 jitter. Returns the (source, target) arc-lengths of each copy."""
        L = self.route.length
        n = int(round(share * L / length))
        if n <= 0:
            return []
        n = min(n, int(L // length) - 1)  # the source and its copies must not overlap
        src = float(rng.uniform(0, L))
        # The copies spread evenly over the rest of the loop (one stretch after another when share is high).
        gap = (L - length) / n
        pairs = [(src, float((src + length + k * gap) % L)) for k in range(n)]

        def replaced(rows: np.ndarray, yaw: bool) -> tuple[np.ndarray, np.ndarray]:
            """The rows outside every target stretch, then the copies; and which source row each came from."""
            s, lat = self.route_coordinates(rows[:, :2])
            keep = np.ones(len(rows), bool)
            for _, t in pairs:
                keep &= np.mod(s - t, L) >= length
            parts, origin = [rows[keep]], [np.flatnonzero(keep)]
            for s0, t in pairs:
                sel = np.flatnonzero(np.mod(s - s0, L) < length)
                sel = sel[rng.random(len(sel)) >= min(0.1 * jitter, 0.5)]
                moved = self._carry(
                    rows[sel],
                    s[sel] + rng.normal(0, jitter, len(sel)),
                    lat[sel] + rng.normal(0, jitter, len(sel)),
                    t - s0,
                    yaw,
                )
                if moved.shape[1] in (8, 5):  # boxes and cylinders: the height above their base (crowns keep theirs)
                    z0, z1 = (6, 7) if moved.shape[1] == 8 else (3, 4)
                    scale = rng.uniform(1 - 0.1 * jitter, 1 + 0.1 * jitter, len(sel))
                    moved[:, z1] = moved[:, z0] + (moved[:, z1] - moved[:, z0]) * scale
                parts.append(moved)
                origin.append(sel)
            return np.concatenate(parts).astype(np.float32), np.concatenate(origin)

        self.boxes = [(replaced(rows, yaw=True)[0], kind) for rows, kind in self.boxes]
        for attr in ("cylinders", "crowns"):  # rows keep their tree ids (a copy's, renumbered below)
            lists = []
            for rows, ids in getattr(self, attr):
                new_rows, origin = replaced(rows, yaw=False)
                lists.append((new_rows, ids[origin]))
            setattr(self, attr, lists)
        self._renumber_trees()
        return pairs

    def _carry(self, rows: np.ndarray, s: np.ndarray, lateral: np.ndarray, shift: float, yaw: bool) -> np.ndarray:
        """Rows moved ``shift`` metres along the road, same lateral offset; boxes keep their yaw to the road."""
        pos, tangent, normal = self.route.frame(s + shift)
        out = rows.copy()
        out[:, :2] = pos + normal * lateral[:, None]
        if yaw:
            _, before, _ = self.route.frame(s)
            turn = np.arctan2(tangent[:, 1], tangent[:, 0]) - np.arctan2(before[:, 1], before[:, 0])
            c, si = np.cos(turn), np.sin(turn)
            out[:, 2], out[:, 3] = c * rows[:, 2] - si * rows[:, 3], si * rows[:, 2] + c * rows[:, 3]
        return out

    def _renumber_trees(self) -> None:
        """Every tree (its trunk and its crown, which share an id and a centre) gets an id of its own, copies
        included, so World.scene fells each on its own."""
        fresh: dict[tuple[int, float, float], int] = {}

        def renumber(rows: np.ndarray, ids: np.ndarray) -> np.ndarray:
            new = np.full(len(ids), -1)
            for j in np.flatnonzero(ids >= 0):
                new[j] = fresh.setdefault((int(ids[j]), float(rows[j, 0]), float(rows[j, 1])), len(fresh))
            return new

        self.cylinders = [(rows, renumber(rows, ids)) for rows, ids in self.cylinders]
        self.crowns = [(rows, renumber(rows, ids)) for rows, ids in self.crowns]
        self._trees = len(fresh)

    # ------------------------------------------------------------------ water
    def water(self, xy: np.ndarray) -> np.ndarray:
        """True where world points (N, 2) lie on the river (outer side, within the band and arc)."""
        if self.water_band is None:
            return np.zeros(len(xy), bool)
        phi = np.arctan2(xy[:, 1], xy[:, 0])
        outer = np.hypot(xy[:, 0], xy[:, 1]) - self.route.radius_at(phi)
        start, extent = self.water_arc
        in_arc = np.mod(phi - start, 2 * math.pi) <= extent
        return in_arc & (outer >= self.water_band[0]) & (outer <= self.water_band[1])

    # ------------------------------------------------------------------ scene
    def scene(self, seed: int, traversal: int, change: float) -> Primitives:
        """The primitives seen on one traversal (deterministic in seed and traversal)."""
        rng = np.random.default_rng([seed, 4242, traversal])
        road = self.road_half_width
        boxes = []
        for rows, kind in self.boxes:
            n = len(rows)
            if kind == CAR:
                keep = rng.random(n) >= 0.4 * change  # parked cars come and go...
                rows = rows[keep].copy()
                shift = rng.normal(0, 1.5 * change, len(rows))  # ...and the rest park a little elsewhere
                rows[:, 0] += shift * rows[:, 2]
                rows[:, 1] += shift * rows[:, 3]
            else:
                rows = rows[rng.random(n) >= _REMOVE[kind] * change]
            boxes.append(rows)
        # New parked cars and construction objects (skips, containers, site fences, vans).
        length = self.route.length
        n_new = rng.poisson(2.0 * change * length / 100.0)
        if n_new:
            s = rng.uniform(0, length, n_new)
            side = rng.choice([-1.0, 1.0], n_new)
            kind = rng.integers(0, 4, n_new)
            dims = np.array([[4.4, 1.8, 1.6], [6.0, 2.4, 2.6], [4.0, 2.0, 1.5], [10.0, 0.1, 2.0]])[kind]
            dims = dims * rng.uniform(0.9, 1.1, (n_new, 3))
            centre, yaw = self._place(s, side, road - 1.2 + np.where(kind == 3, 2.5, 0.0))
            boxes.append(
                np.stack(
                    [
                        centre[:, 0],
                        centre[:, 1],
                        np.cos(yaw),
                        np.sin(yaw),
                        dims[:, 0] / 2,
                        dims[:, 1] / 2,
                        np.zeros(n_new),
                        dims[:, 2],
                    ],
                    1,
                ).astype(np.float32)
            )
        # Trees: removed together with their trunk; crowns change size and porosity (season).
        n_trees = self._trees
        felled = rng.random(max(n_trees, 1)) < 0.02 * change
        season = rng.uniform(-0.15, 0.15) * change
        cyl = []
        for rows, ids in self.cylinders:
            keep = np.where(ids >= 0, ~felled[np.maximum(ids, 0)], rng.random(len(rows)) >= 0.02 * change)
            cyl.append(rows[keep])
        crowns = []
        for rows, ids in self.crowns:
            keep = np.where(ids >= 0, ~felled[np.maximum(ids, 0)], rng.random(len(rows)) >= 0.05 * change)
            rows = rows[keep].copy()
            grow = 1.0 + rng.uniform(-0.15, 0.15, len(rows)) * change
            rows[:, 3] *= grow
            rows[:, 4] *= grow
            rows[:, 5] = np.clip(rows[:, 5] + season + rng.normal(0, 0.05 * change, len(rows)), 0.05, 0.9)
            crowns.append(rows)

        def cat(parts, width):
            parts = [p for p in parts if len(p)]
            return np.concatenate(parts).astype(np.float32) if parts else np.zeros((0, width), np.float32)

        return Primitives(cat(boxes, 8), cat(cyl, 5), cat(crowns, 6))


# ---------------------------------------------------------------------- layouts
def _rows(rng, length, frontage, gap, start=0.0):
    """Consecutive frontages along [start, length): returns (centres s, lengths)."""
    n_max = int(length / max(frontage[0] + gap[0], 1.0)) + 2
    lens = rng.uniform(*frontage, n_max)
    gaps = rng.uniform(*gap, n_max)
    ends = start + np.cumsum(lens + gaps)
    s0 = ends - lens - gaps
    keep = ends <= length + start
    return (s0 + lens / 2)[keep], lens[keep]


def _every(rng, length, spacing, jitter=0.2):
    n = int(length / spacing)
    return (np.arange(n) + 0.5) * spacing + rng.uniform(-jitter, jitter, n) * spacing


def _poisson_s(rng, length, per100):
    return rng.uniform(0, length, rng.poisson(per100 * length / 100.0))


def _urban_blocks(rng, route) -> World:
    w = World(route, road_half_width=6.0)
    L = route.length
    crossings = np.cumsum(rng.uniform(50, 120, int(L / 50) + 1))
    crossings = crossings[crossings < L]
    for side in (-1.0, 1.0):
        s, lens = _rows(rng, L, (6, 28), (0.0, 2.0))
        open_gap = rng.random(len(s)) < 0.25  # alleys, courtyards, car parks between buildings
        clear = np.abs(s[:, None] - crossings[None]).min(axis=1, initial=np.inf) > lens / 2 + 7  # cross streets
        s, lens = s[clear & ~open_gap], lens[clear & ~open_gap]
        n = len(s)
        setback = rng.uniform(1.0, 7.0, n)
        depth = rng.uniform(10, 20, n)
        height = rng.uniform(6, 24, n)
        w.add_boxes(BUILDING, s, side, 6.0 + 2.0 + setback + depth / 2, lens, depth, height)
        tower = rng.random(n) < 0.3  # a taller set-back section on some buildings
        w.add_boxes(
            BUILDING,
            s[tower],
            side,
            8.0 + setback[tower] + depth[tower] * 0.75,
            lens[tower] * 0.6,
            depth[tower] * 0.5,
            height[tower] + rng.uniform(4, 12, tower.sum()),
        )
        porch = rng.random(n) < 0.35  # porches, shop fronts and bays in front of the facade
        w.add_boxes(
            BUILDING,
            s[porch] + rng.uniform(-0.3, 0.3, porch.sum()) * lens[porch],
            side,
            8.0 + setback[porch] - 0.9,
            rng.uniform(2, 6, porch.sum()),
            1.8,
            rng.uniform(2.5, 4, porch.sum()),
        )
        railings = _poisson_s(rng, L, 2.0)
        w.add_boxes(
            WALL, railings, side, 7.6, rng.uniform(3, 12, len(railings)), 0.1, rng.uniform(0.8, 1.2, len(railings))
        )
        lamps = _every(rng, L, 25.0)
        w.add_poles(lamps, side, 6.6, 0.12, rng.uniform(6, 8, len(lamps)))
        signs = _poisson_s(rng, L, 3.0)
        w.add_poles(signs, side, 6.8, 0.05, rng.uniform(2.2, 3.0, len(signs)))
        cars = _poisson_s(rng, L, 6.0)
        w.add_cars(rng, cars, side, 6.0 - 1.1)
        trees = _poisson_s(rng, L, 3.0)
        w.add_trees(rng, trees, side, 7.2, crown=(1.2, 2.8), trunk=(2.0, 3.5))
        kiosks = _poisson_s(rng, L, 0.6)
        w.add_boxes(SMALL, kiosks, side, 7.5, 3.0, 1.5, 2.5)
    return w


def _campus(rng, route) -> World:
    w = World(route, road_half_width=4.0)
    L = route.length
    for side in (-1.0, 1.0):
        s, lens = _rows(rng, L, (20, 60), (10, 45))
        n = len(s)
        depth = rng.uniform(12, 30, n)
        w.add_boxes(BUILDING, s, side, 4.0 + rng.uniform(8, 28, n) + depth / 2, lens, depth, rng.uniform(6, 18, n))
        wing = rng.random(n) < 0.4  # an annex at an angle
        w.add_boxes(
            BUILDING,
            s[wing] + lens[wing] * 0.4,
            side,
            4.0 + rng.uniform(8, 14, wing.sum()),
            rng.uniform(8, 16, wing.sum()),
            rng.uniform(8, 14, wing.sum()),
            rng.uniform(4, 9, wing.sum()),
            yaw_extra=rng.uniform(-0.5, 0.5, wing.sum()),
        )
        rows_on = rng.random() < 0.8
        if rows_on:  # an avenue of trees along this side
            ts = _every(rng, L, rng.uniform(8, 14), jitter=0.1)
            ts = ts[rng.random(len(ts)) < 0.75]
            w.add_trees(rng, ts, side, rng.uniform(6, 8), crown=(1.8, 3.5), trunk=(2.5, 4.5))
        lawn = _poisson_s(rng, L, 4.0)
        w.add_trees(rng, lawn, side, rng.uniform(10, 35, len(lawn)), crown=(2, 4.5), trunk=(2.5, 5))
        lamps = _every(rng, L, 30.0)
        w.add_poles(lamps, side, 5.0, 0.1, rng.uniform(4, 5, len(lamps)))
        walls = _poisson_s(rng, L, 0.6)
        w.add_boxes(WALL, walls, side, 5.2, rng.uniform(10, 30, len(walls)), 0.4, rng.uniform(0.6, 1.2, len(walls)))
        for lot in _poisson_s(rng, L, 0.35):  # parking lots: rows of cars
            n_cols = int(rng.integers(6, 13))
            along = lot + (np.arange(n_cols) - n_cols / 2) * 2.6
            for row_off in (rng.uniform(8, 12), rng.uniform(14, 18)):
                w.add_cars(rng, along, side, row_off, yaw_extra=math.pi / 2)
        kerb = _poisson_s(rng, L, 1.5)
        w.add_cars(rng, kerb, side, 4.0 - 1.1)
        small = _poisson_s(rng, L, 2.0)
        w.add_boxes(
            SMALL,
            small,
            side,
            rng.uniform(5, 9, len(small)),
            rng.uniform(1, 3, len(small)),
            0.8,
            rng.uniform(1, 1.5, len(small)),
        )
    return w


def _riverside(rng, route) -> World:
    w = World(route, road_half_width=3.5)
    L = route.length
    # The river: on the outer (right, side = -1) side of a long arc of the loop, 9-200 m off the road.
    w.water_band = (9.0, 200.0)
    w.water_arc = (rng.uniform(0, 2 * math.pi), rng.uniform(0.55, 0.7) * 2 * math.pi)
    s = np.linspace(0, L, 4096, endpoint=False)
    pos, _, _ = route.frame(s)
    phi = np.arctan2(pos[:, 1], pos[:, 0])
    on_river = np.mod(phi - w.water_arc[0], 2 * math.pi) <= w.water_arc[1]

    def riverbank(sv):
        return on_river[np.clip((np.mod(sv, L) / L * len(s)).astype(int), 0, len(s) - 1)]

    # Railing along the bank in segments, bank trees; inland of the arc, open fields.
    rails, rl = _rows(rng, L, (15, 40), (1, 6))
    ok = riverbank(rails)
    w.add_boxes(WALL, rails[ok], -1.0, 7.5, rl[ok], 0.1, 1.1)
    bank = _poisson_s(rng, L, 5.0)
    bank = bank[riverbank(bank)]
    w.add_trees(rng, bank, -1.0, rng.uniform(5, 7.5, len(bank)), crown=(2, 4), trunk=(1.5, 4))
    field_trees = _poisson_s(rng, L, 2.0)
    field_trees = field_trees[~riverbank(field_trees)]
    w.add_trees(rng, field_trees, -1.0, rng.uniform(6, 30, len(field_trees)), crown=(2, 4.5), trunk=(2, 5))
    for side, per100, reach in ((1.0, 9.0, 25.0), (-1.0, 2.0, 8.0)):
        trees = _poisson_s(rng, L, per100)
        w.add_trees(rng, trees, side, rng.uniform(5, reach, len(trees)), crown=(1.8, 4.5), trunk=(1.5, 5))
    bushes = _poisson_s(rng, L, 14.0)
    w.add_bushes(rng, bushes, 1.0, rng.uniform(4.5, 15, len(bushes)))
    bushes = _poisson_s(rng, L, 4.0)
    w.add_bushes(rng, bushes, -1.0, rng.uniform(4.5, 7, len(bushes)))
    sheds = _poisson_s(rng, L, 0.6)
    w.add_boxes(
        BUILDING,
        sheds,
        1.0,
        rng.uniform(9, 22, len(sheds)),
        rng.uniform(4, 9, len(sheds)),
        rng.uniform(3, 6, len(sheds)),
        rng.uniform(2.5, 5, len(sheds)),
        yaw_extra=rng.uniform(-0.4, 0.4, len(sheds)),
    )
    poles = _every(rng, L, 45.0)
    w.add_poles(poles, 1.0, 4.5, 0.15, rng.uniform(7, 9, len(poles)))
    benches = _poisson_s(rng, L, 1.5)
    w.add_boxes(SMALL, benches, rng.choice([-1.0, 1.0], len(benches)), 5.0, 1.8, 0.6, 0.9)
    cars = _poisson_s(rng, L, 0.8)
    w.add_cars(rng, cars, 1.0, 3.5 - 1.0)
    return w


def _suburb(rng, route) -> World:
    w = World(route, road_half_width=4.5)
    L = route.length
    for side in (-1.0, 1.0):
        s, lot = _rows(rng, L, (16, 26), (0, 0.5))
        built = rng.random(len(s)) >= 0.08  # a few empty lots
        s, lot = s[built], lot[built]
        n = len(s)
        house_l = np.minimum(rng.uniform(8, 14, n), lot - 3)
        depth = rng.uniform(8, 12, n)
        setback = rng.uniform(5, 9, n)
        off = 4.5 + 1.8 + setback + depth / 2
        shift = rng.uniform(-2, 2, n)
        w.add_boxes(
            BUILDING, s + shift, side, off, house_l, depth, rng.uniform(5, 8.5, n), yaw_extra=rng.normal(0, 0.05, n)
        )
        garage = rng.random(n) < 0.35
        w.add_boxes(
            BUILDING,
            s[garage] + shift[garage] + house_l[garage] / 2 + 2.2,
            side,
            4.5 + 1.8 + setback[garage] + 3.0,
            4.0,
            6.0,
            3.0,
        )
        boundary = rng.random(n)
        fence, hedge = boundary < 0.45, (boundary >= 0.45) & (boundary < 0.7)
        w.add_boxes(WALL, s[fence] + 1.5, side, 4.5 + 1.8, lot[fence] - 3.5, 0.08, rng.uniform(1.0, 1.5, fence.sum()))
        w.add_boxes(HEDGE, s[hedge] + 1.5, side, 4.5 + 2.0, lot[hedge] - 3.5, 0.8, rng.uniform(1.2, 2.0, hedge.sum()))
        garden = _poisson_s(rng, L, 6.0)
        w.add_trees(rng, garden, side, rng.uniform(7, 22, len(garden)), crown=(1.8, 4), trunk=(2, 4.5))
        drive = rng.random(n) < 0.5  # cars in driveways, nose to the street
        w.add_cars(
            rng, s[drive] - lot[drive] / 2 + 2.0, side, rng.uniform(7.5, 9.5, drive.sum()), yaw_extra=math.pi / 2
        )
        street = _poisson_s(rng, L, 2.5)
        w.add_cars(rng, street, side, 4.5 - 1.1)
        boxes = _poisson_s(rng, L, 3.0)
        w.add_poles(boxes, side, 5.8, 0.08, 1.2)  # mailboxes / bollards
    poles = _every(rng, L, 40.0)
    w.add_poles(poles, 1.0, 5.6, 0.15, rng.uniform(8, 10, len(poles)))
    return w


LAYOUTS = {"urban_blocks": _urban_blocks, "campus": _campus, "riverside": _riverside, "suburb": _suburb}
CURVINESS = {"urban_blocks": 0.10, "campus": 0.18, "riverside": 0.25, "suburb": 0.14}


def make_world(name: str, length: float, rng: np.random.Generator) -> World:
    """The static layout of world ``name`` along a new loop of ``length`` metres."""
    return LAYOUTS[name](rng, Route(length, CURVINESS[name], rng))
