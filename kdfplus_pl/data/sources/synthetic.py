"""A first synthetic multi-domain benchmark (the embedded default).

Each domain is a procedural world laid along a closed road loop, driven by
several traversals with revisits, reverse passes, lateral offsets, heading
noise and scene changes between traversals (parked cars come and go,
vegetation moves). Scans are simulated in the vehicle frame by a sensor model
(range, beam rings over a vertical field of view, range noise, dropout), then
go through the *same* preprocessing as real scans
(:func:`kdfplus_pl.data.preprocess.preprocess_scan`) and are written as an
ordinary domain store. Test regions are squares along the loop held out from
training, as the Oxford and In-house protocols hold out theirs.

This first source has no occlusion; the realistic generator (ray casting,
push-broom accumulation, calibrated difficulty) replaces it later behind the
same ``build`` interface. Everything is vectorised per scan (no Python loop
over points).
"""

from __future__ import annotations

import hashlib
import json
import math
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np
from scipy.spatial import cKDTree

from kdfplus_pl.errors import ConfigError

GENERATOR_VERSION = 1


@dataclass(frozen=True)
class WorldSpec:
    """What lines the road: counts are per 100 m of road per side."""

    buildings: float
    building_height: tuple[float, float]
    building_length: tuple[float, float]
    setback: tuple[float, float]
    trees: float
    poles: float
    cars: float
    fences: float
    curviness: float  # amplitude of the loop's shape harmonics


@dataclass(frozen=True)
class SensorSpec:
    range: float  # metres
    beams: int
    vfov: tuple[float, float]  # degrees, lowest and highest beam
    height: float  # metres above ground
    noise: float  # range noise sigma, metres
    dropout: float  # fraction of returns lost


# Four worlds standing in for the paper's domains (Oxford, DCC, Riverside, In-house).
WORLDS: dict[str, WorldSpec] = {
    "urban_blocks": WorldSpec(buildings=9, building_height=(8, 20), building_length=(8, 20), setback=(1, 4),
                              trees=2, poles=6, cars=6, fences=0, curviness=0.10),
    "campus": WorldSpec(buildings=4, building_height=(6, 16), building_length=(15, 35), setback=(4, 12),
                        trees=7, poles=4, cars=3, fences=1, curviness=0.18),
    "riverside": WorldSpec(buildings=0.8, building_height=(4, 8), building_length=(6, 12), setback=(6, 20),
                           trees=12, poles=2, cars=1, fences=3, curviness=0.25),
    "suburb": WorldSpec(buildings=6, building_height=(4, 8), building_length=(8, 14), setback=(5, 9),
                        trees=5, poles=3, cars=4, fences=5, curviness=0.14),
}

SENSORS: dict[str, SensorSpec] = {
    # SICK LMS-like: few rings, narrow field, short range (Oxford's push-broom submaps are short-range).
    "sick": SensorSpec(range=30, beams=12, vfov=(-12, 6), height=1.8, noise=0.02, dropout=0.15),
    # Ouster OS1-64-like (MulRan): many rings, wide field, long range.
    "ouster64": SensorSpec(range=40, beams=64, vfov=(-22.5, 22.5), height=1.9, noise=0.03, dropout=0.05),
    # Velodyne HDL-32-like (In-house): 32 rings, asymmetric field.
    "velodyne32": SensorSpec(range=35, beams=32, vfov=(-30.7, 10.7), height=1.7, noise=0.02, dropout=0.08),
}

# Sizes: tiny for tests (built once per test session), default for the demo.
PRESETS: dict[str, dict[str, Any]] = {
    "tiny": {"traversals": 3, "scans_per_traversal": 36, "route_length": 360.0, "test_regions": 2, "density": 1.2},
    "default": {"traversals": 4, "scans_per_traversal": 150, "route_length": 900.0, "test_regions": 2, "density": 2.0},
    "large": {"traversals": 6, "scans_per_traversal": 400, "route_length": 2400.0, "test_regions": 4, "density": 3.0},
}


class SyntheticSource:
    """Generates one domain; ``build`` returns the arrays a store is written from."""

    kind = "synthetic"

    def __init__(self, world: str, sensor: str, preset: str = "default", seed: int = 0, **overrides: Any):
        for key, table in (("world", WORLDS), ("sensor", SENSORS), ("preset", PRESETS)):
            value = {"world": world, "sensor": sensor, "preset": preset}[key]
            if value not in table:
                raise ConfigError(
                    f"synthetic source: {key}={value!r} is unknown. Choose one of {sorted(table)}."
                )
        self.world = WORLDS[world]
        self.sensor = SENSORS[sensor]
        self.sizes = {**PRESETS[preset], **overrides}
        unknown = set(overrides) - set(PRESETS["default"])
        if unknown:
            raise ConfigError(f"synthetic source: unknown override(s) {sorted(unknown)}; allowed: {sorted(PRESETS['default'])}.")
        if self.sizes["traversals"] < 2:
            raise ConfigError("synthetic source: traversals must be >= 2 (evaluation retrieves across traversals).")
        self.names = {"world": world, "sensor": sensor, "preset": preset}
        self.seed = int(seed)

    def describe(self) -> dict[str, Any]:
        return {"kind": self.kind, **self.names, "seed": self.seed, "sizes": self.sizes,
                "world_spec": asdict(self.world), "sensor_spec": asdict(self.sensor),
                "generator_version": GENERATOR_VERSION}

    def fingerprint(self) -> str:
        return hashlib.sha256(json.dumps(self.describe(), sort_keys=True).encode()).hexdigest()

    @property
    def max_range(self) -> float:
        return self.sensor.range

    # ---------------------------------------------------------------- world
    def _route(self, rng: np.random.Generator):
        """A smooth closed loop of the requested length: returns (points (K,2), arc-length (K,))."""
        phi = np.linspace(0, 2 * math.pi, 2048, endpoint=False)
        radius = np.ones_like(phi)
        for k in (2, 3, 4):
            radius += self.world.curviness / k * rng.normal() * np.cos(k * phi + rng.uniform(0, 2 * math.pi))
        pts = np.stack([radius * np.cos(phi), radius * np.sin(phi)], 1)
        seg = np.linalg.norm(np.roll(pts, -1, 0) - pts, axis=1)
        scale = self.sizes["route_length"] / seg.sum()
        pts *= scale
        arc = np.concatenate([[0.0], np.cumsum(seg * scale)[:-1]])
        return pts, arc

    def _frame(self, route, arc, s):
        """Position and unit tangent/normal of the route at arc-lengths s (vectorised)."""
        length = self.sizes["route_length"]
        s = np.mod(s, length)
        i = np.searchsorted(arc, s, side="right") - 1
        j = (i + 1) % len(arc)
        seg_len = np.where(j == 0, length - arc[i], arc[j] - arc[i])
        t = ((s - arc[i]) / seg_len)[:, None]
        pos = route[i] * (1 - t) + route[j] * t
        tangent = route[j] - route[i]
        tangent /= np.linalg.norm(tangent, axis=1, keepdims=True)
        normal = np.stack([-tangent[:, 1], tangent[:, 0]], 1)
        return pos, tangent, normal

    def _objects(self, rng, route, arc) -> list[dict]:
        """Objects along both sides of the road; each gets an id for scene changes."""
        length = self.sizes["route_length"]
        w = self.world
        objs: list[dict] = []
        per100 = length / 100.0 * 2  # both sides

        def place(kind, count, setback):
            n = rng.poisson(count * per100)
            s = rng.uniform(0, length, n)
            side = rng.choice([-1.0, 1.0], n)
            off = 5.0 + rng.uniform(*setback, n)  # road half-width 5 m
            pos, tangent, normal = self._frame(route, arc, s)
            centre = pos + normal * (side * off)[:, None]
            for k in range(n):
                objs.append({"kind": kind, "centre": centre[k], "axis": tangent[k], "side": side[k], "id": len(objs)})

        place("building", w.buildings, w.setback)
        place("tree", w.trees, (0.5, 8))
        place("pole", w.poles, (0.2, 1.0))
        place("car", w.cars, (-2.5, -1.5))  # parked at the kerb
        place("fence", w.fences, (0.5, 3))
        for o in objs:
            kind = o["kind"]
            if kind == "building":
                o["size"] = (rng.uniform(*w.building_length), rng.uniform(6, 14), rng.uniform(*w.building_height))
            elif kind == "tree":
                r_c = rng.uniform(1.5, 3.5)
                o["size"] = (r_c, r_c + rng.uniform(2, 6))  # canopy radius, height (trunk below the crown)
            elif kind == "pole":
                o["size"] = (0.15, rng.uniform(4, 9))
            elif kind == "car":
                o["size"] = (rng.uniform(3.8, 4.8), 1.8, rng.uniform(1.4, 1.9))
            else:
                o["size"] = (rng.uniform(8, 25), 0.1, rng.uniform(1.0, 2.0))
        return objs

    def _surface_points(self, obj, rng, density) -> np.ndarray:
        """Points on the visible surfaces of one object (vectorised sampling)."""
        cx, cy = obj["centre"]
        ax = obj["axis"]
        if obj["kind"] in ("building", "car", "fence"):
            length, depth, height = obj["size"]
            # Four vertical walls of an oriented box.
            perim = 2 * (length + depth)
            n = max(int(perim * height * density), 8)
            u = rng.uniform(0, perim, n)
            z = rng.uniform(0, height, n)
            along = np.where(u < length, u - length / 2,
                     np.where(u < length + depth, length / 2,
                     np.where(u < 2 * length + depth, length / 2 - (u - length - depth), -length / 2)))
            across = np.where(u < length, -depth / 2,
                      np.where(u < length + depth, -depth / 2 + (u - length),
                      np.where(u < 2 * length + depth, depth / 2, depth / 2 - (u - 2 * length - depth))))
        elif obj["kind"] == "tree":
            r, h = obj["size"]
            n_trunk = max(int(2 * math.pi * 0.2 * h * density), 4)
            n_crown = max(int(4 * math.pi * r * r * density * 0.5), 8)
            a = rng.uniform(0, 2 * math.pi, n_trunk)
            trunk = np.stack([0.2 * np.cos(a), 0.2 * np.sin(a), rng.uniform(0, max(h - r, 0.5), n_trunk)], 1)
            v = rng.normal(size=(n_crown, 3))
            v /= np.linalg.norm(v, axis=1, keepdims=True)
            crown = v * r * rng.uniform(0.7, 1.0, (n_crown, 1)) + np.array([0, 0, h - r / 2])
            local = np.concatenate([trunk, crown])
            along, across, z = local[:, 0], local[:, 1], local[:, 2]
        else:  # pole
            r, h = obj["size"]
            n = max(int(2 * math.pi * r * h * density * 4), 8)
            a = rng.uniform(0, 2 * math.pi, n)
            along, across, z = r * np.cos(a), r * np.sin(a), rng.uniform(0, h, n)
        x = cx + along * ax[0] - across * ax[1]
        y = cy + along * ax[1] + across * ax[0]
        return np.stack([x, y, z], 1)

    def _traversal_world(self, objs, traversal, density) -> np.ndarray:
        """The world as seen on one traversal: static objects fixed, the rest changed."""
        pts = []
        for o in objs:
            # Static geometry samples from the object's own seed: identical in every traversal.
            orng = np.random.default_rng([self.seed, o["id"], 0])
            trng = np.random.default_rng([self.seed, o["id"], traversal + 1])
            if o["kind"] == "car":
                if trng.random() < 0.45:  # parked cars come and go
                    continue
                o = {**o, "centre": o["centre"] + o["axis"] * trng.uniform(-4, 4)}
                orng = trng
            elif o["kind"] == "tree":
                o = {**o, "size": (o["size"][0] * trng.uniform(0.8, 1.2), o["size"][1])}
                orng = trng
            elif trng.random() < 0.04:  # a few objects removed (construction, seasonal)
                continue
            pts.append(self._surface_points(o, orng, density))
        return np.concatenate(pts) if pts else np.zeros((0, 3))

    # ------------------------------------------------------------------ scans
    def _scan(self, tree, world, pose, rng) -> np.ndarray:
        """Simulated returns in the vehicle frame (x forward, z up from the sensor)."""
        s = self.sensor
        x0, y0, heading = pose
        idx = tree.query_ball_point([x0, y0], r=s.range)
        p = world[idx] - np.array([x0, y0, s.height])
        # Ground returns: denser near the sensor, as a spinning lidar's rings are.
        n_ground = int(len(p) * 0.6) + 200
        r = s.range * rng.random(n_ground) ** 1.5
        a = rng.uniform(0, 2 * math.pi, n_ground)
        ground = np.stack([r * np.cos(a), r * np.sin(a), np.full(n_ground, -s.height)], 1)
        p = np.concatenate([p, ground])
        # Beam rings: keep returns close to one of the beams' elevation angles.
        dist = np.linalg.norm(p, axis=1) + 1e-6
        elev = np.degrees(np.arcsin(np.clip(p[:, 2] / dist, -1, 1)))
        beams = np.linspace(s.vfov[0], s.vfov[1], s.beams)
        spacing = (s.vfov[1] - s.vfov[0]) / max(s.beams - 1, 1)
        nearest = np.abs(elev[:, None] - beams[None, :]).min(axis=1)
        keep = (nearest < 0.35 * spacing + 0.2) & (elev >= s.vfov[0] - 0.5) & (elev <= s.vfov[1] + 0.5)
        keep &= rng.random(len(p)) > s.dropout
        p, dist = p[keep], dist[keep]
        p = p * (1 + rng.normal(0, s.noise, (len(p), 1)) / dist[:, None])  # range noise along the ray
        c, sn = math.cos(-heading), math.sin(-heading)
        rot = np.array([[c, -sn, 0], [sn, c, 0], [0, 0, 1]])
        return (p @ rot.T).astype(np.float32)

    def build(self, preprocess) -> dict[str, np.ndarray]:
        """Simulate all traversals and preprocess every scan. Returns store arrays and masks."""
        from tqdm.auto import tqdm

        from kdfplus_pl.data.preprocess import preprocess_scan

        rng = np.random.default_rng([self.seed, 12345])
        route, arc = self._route(rng)
        objs = self._objects(rng, route, arc)
        sz = self.sizes
        length = sz["route_length"]
        n_scan = sz["scans_per_traversal"]
        # Test regions: squares centred on evenly spread points of the loop.
        region_s = (np.arange(sz["test_regions"]) + rng.uniform(0.2, 0.8)) * length / sz["test_regions"]
        region_c, _, _ = self._frame(route, arc, region_s)
        half = 0.03 * length + 8.0  # about 15% of the loop held out in 2 regions

        clouds, positions, runs, stamps = [], [], [], []
        bar = tqdm(total=sz["traversals"] * n_scan, desc=f"simulating {self.names['world']}", leave=False)
        for t in range(sz["traversals"]):
            trng = np.random.default_rng([self.seed, 777, t])
            world = self._traversal_world(objs, t, sz["density"])
            tree = cKDTree(world[:, :2])
            reverse = t % 4 == 3  # one reverse pass in four traversals
            spacing = length / n_scan
            s = trng.uniform(0, length) + np.cumsum(spacing * trng.uniform(0.8, 1.2, n_scan)) * (-1 if reverse else 1)
            pos, tangent, normal = self._frame(route, arc, s)
            lateral = trng.normal(0, 1.2) + 0.8 * np.sin(s / 37.0 + trng.uniform(0, 6.3))
            pos = pos + normal * lateral[:, None]
            heading = np.arctan2(tangent[:, 1], tangent[:, 0]) + (math.pi if reverse else 0.0)
            heading = heading + np.radians(trng.normal(0, 6, n_scan))
            for i in range(n_scan):
                raw = self._scan(tree, world, (pos[i, 0], pos[i, 1], heading[i]), trng)
                clouds.append(preprocess_scan(raw, preprocess, trng, source=f"{self.names['world']}/run{t}/scan{i}"))
                bar.update()
            positions.append(pos)
            runs.append(np.full(n_scan, t))
            stamps.append(t * 1e5 + np.arange(n_scan) * 1.0)
        bar.close()
        positions = np.concatenate(positions)
        in_test = (np.abs(positions[:, None, :] - region_c[None]).max(axis=2) <= half).any(axis=1)
        return {
            "clouds": np.stack(clouds),
            "positions": positions,
            "runs": np.concatenate(runs),
            "timestamps": np.concatenate(stamps),
            "train_mask": ~in_test,
            "eval_mask": np.ones(len(positions), bool),  # database: every scan of every run
            "query_mask": in_test,  # queries: the scans inside the held-out regions
        }
