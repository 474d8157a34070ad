"""The embedded benchmark: four simulated LiDAR domains standing in for Oxford, DCC, Riverside and In-house.

Each domain is a procedural world (:mod:`kdfplus_pl.sim.worlds`) along a
closed road loop, seen by a sensor model (:mod:`kdfplus_pl.sim.sensors`)
whose rays are cast against the scene (:mod:`kdfplus_pl.sim.raycast`), so
occlusion is real. The Oxford-like domain accumulates a 2-D push-broom
scanner's lines over 20 m of trajectory into submaps, as the Oxford benchmark
was built; the others are single spinning-LiDAR revolutions.

Several traversals drive the loop with revisits, reverse-direction stretches,
lane changes and lateral offsets of a few metres, heading noise, scans in the
vehicle frame, and the scene changes between traversals (parked cars, crowns,
removed and new objects), so positives are never near-copies. Test regions,
squares along the loop, are held out from training (with a buffer ring that
is neither training nor query), as the Oxford and In-house protocols hold out
theirs. Every scan then goes through the *same* preprocessing as real scans
(:func:`kdfplus_pl.data.preprocess.preprocess_scan`) and the result is an
ordinary domain store.

Deterministic by seed, whatever the number of worker processes: each scan
draws from its own generator seeded by (seed, traversal, scan).
"""

from __future__ import annotations

import hashlib
import json
import logging
import math
import os
import time
from dataclasses import asdict
from pathlib import Path
from typing import Any

import numpy as np

from kdfplus_pl.data.sources.files import run_chunks
from kdfplus_pl.errors import ConfigError
from kdfplus_pl.sim.sensors import SENSORS, SensorSpec, pushbroom_submap, spinning_scan
from kdfplus_pl.sim.worlds import LAYOUTS, World, make_world

log = logging.getLogger(__name__)

# Bump on any change to what the generator outputs: it is part of every store's fingerprint. Every
# earlier version stays selectable (``data.generator``, per domain ``source.generator``), so results
# measured on it stay reproducible.
GENERATOR_VERSION = 3

# Sizes and difficulty knobs. tiny: tests (fewer rays, built once per test session; 48 scans over 400 m
# leave each domain about 65 training clouds, four batches of 16, beside its validation split and ring;
# v3's 336 m loops, 7 m apart, leave 60-74);
# default: the demo and the results; large: users with time. Knobs (every preset, overridable per domain):
#   scene_change    scales every between-traversal change (cars, crowns, removals, new objects)
#   lateral_offset  sigma (m) of a traversal's offset from its lane (lanes are 3.5 m apart)
#   heading_noise   sigma (deg) of the vehicle's yaw about the road direction, per scan
#   reverse_every   every k-th traversal drives a stretch of the loop the other way
#   reverse_fraction share of the loop that stretch covers
#   reverse_pieces  that share split into this many stretches spread evenly round the loop (U-turns, detours)
#   ray_scale       rays per scan relative to the sensor's pattern (1 = >= 16k rays)
#   mount_yaw       degrees the sensor is turned about the vertical on its vehicle (0: x forward)
#   repeat_share    share of the loop rebuilt as copies of one stretch (look-alike places; World.repeat_stretches)
#   repeat_length   metres of that stretch
#   repeat_jitter   metres each copied object moves (heights and presence vary with it): alike, not equal
# and, not a preset entry: scan_spacing, the mean metres between a traversal's scans; where a version or a
# domain sets it the loop is scan_spacing x scans_per_traversal long (a domain's own route_length wins).
_KNOBS = {
    "scene_change": 0.5,
    "lateral_offset": 0.5,
    "heading_noise": 2.0,
    "reverse_every": 4,
    "reverse_fraction": 0.2,
    "reverse_pieces": 1,
    "ray_scale": 1.0,
    "mount_yaw": 0.0,
    "repeat_share": 0.0,
    "repeat_length": 60.0,
    "repeat_jitter": 1.5,
}
PRESETS: dict[str, dict[str, Any]] = {
    "tiny": {
        "traversals": 3,
        "scans_per_traversal": 48,
        "route_length": 400.0,
        "test_regions": 2,
        **_KNOBS,
        "reverse_every": 3,
        "ray_scale": 0.25,
    },
    "default": {"traversals": 4, "scans_per_traversal": 250, "route_length": 1000.0, "test_regions": 2, **_KNOBS},
    "large": {"traversals": 6, "scans_per_traversal": 500, "route_length": 2500.0, "test_regions": 4, **_KNOBS},
}
# What each version changes on top of the one before it, in every preset: "all" for every world, a world's
# name for that world alone (a domain's own settings win over both). Version 2 is PRESETS as they stand.
# A new version adds its entry here and becomes GENERATOR_VERSION.
GENERATOR_CHANGES: dict[int, dict[str, dict[str, Any]]] = {
    2: {},
    # v3 (docs/benchmark.md, "Generator version 3"): the reversed share in four stretches; the urban,
    # campus and riverside scans 7 m apart on loops 1.75x as long (v2: 4 m, so a positive was nearly the
    # same cloud; the Oxford benchmark's training submaps are 10 m apart). Suburb loops keep v2's spacing:
    # In-house-like is not learnt to 70 with its scans further apart.
    3: {
        "all": {"reverse_pieces": 4},
        "urban_blocks": {"scan_spacing": 7.0},
        "campus": {"scan_spacing": 7.0},
        "riverside": {"scan_spacing": 7.0},
    },
}
_DERIVED = ("scan_spacing",)  # knobs a version or a domain may set that resolve into preset entries


def preset_sizes(preset: str, generator: int, world: str) -> dict[str, Any]:
    """A preset's sizes and knobs as generator version ``generator`` sets them for ``world``."""
    sizes = dict(PRESETS[preset])
    for version in sorted(GENERATOR_CHANGES):
        if version <= generator:
            sizes.update(GENERATOR_CHANGES[version].get("all", {}))
            sizes.update(GENERATOR_CHANGES[version].get(world, {}))
    return sizes


def resolve_sizes(sizes: dict[str, Any], overrides: dict[str, Any]) -> dict[str, Any]:
    """``sizes`` with the derived knobs resolved: scan_spacing sets route_length unless the domain set it."""
    out = dict(sizes)
    spacing = out.pop("scan_spacing", None)
    if spacing is not None and not ("route_length" in overrides and "scan_spacing" not in overrides):
        out["route_length"] = float(spacing) * int(out["scans_per_traversal"])
    return out


_LANE = 1.75  # metres from the centreline to the middle of a lane (keep right)
_BUFFER = 10.0  # metres around each test region that are neither training nor query


class SyntheticSource:
    """Generates one domain; ``build`` returns the arrays a store is written from."""

    kind = "synthetic"

    def __init__(
        self,
        world: str,
        sensor: str,
        preset: str = "default",
        seed: int = 0,
        workers: int | None = None,
        generator: int | None = None,
        **overrides: Any,
    ):
        for key, table in (("world", LAYOUTS), ("sensor", SENSORS), ("preset", PRESETS)):
            value = {"world": world, "sensor": sensor, "preset": preset}[key]
            if value not in table:
                raise ConfigError(f"synthetic source: {key}={value!r} is unknown. Choose one of {sorted(table)}.")
        allowed = set(PRESETS["default"]) | set(_DERIVED)
        unknown = set(overrides) - allowed
        if unknown:
            raise ConfigError(f"synthetic source: unknown override(s) {sorted(unknown)}; allowed: {sorted(allowed)}.")
        generator = GENERATOR_VERSION if generator is None else generator  # None: the newest
        if generator not in GENERATOR_CHANGES:
            raise ConfigError(
                f"synthetic source: generator={generator!r} is unknown. Choose one of "
                f"{sorted(GENERATOR_CHANGES)} (data.generator, or source.generator per domain)."
            )
        self.generator = int(generator)
        self.sensor: SensorSpec = SENSORS[sensor]
        self.sizes = resolve_sizes({**preset_sizes(preset, self.generator, world), **overrides}, overrides)
        if self.sizes["traversals"] < 2:
            raise ConfigError("synthetic source: traversals must be >= 2 (evaluation retrieves across traversals).")
        if int(self.sizes["scans_per_traversal"]) < 8:
            raise ConfigError("synthetic source: scans_per_traversal must be >= 8.")
        if float(self.sizes["route_length"]) <= 0:
            raise ConfigError(
                f"synthetic source: route_length={self.sizes['route_length']!r} must be > 0 "
                "(it is scan_spacing x scans_per_traversal where scan_spacing is set): set a positive "
                "route_length or scan_spacing."
            )
        if not 0.0 <= float(self.sizes["reverse_fraction"]) <= 1.0:
            raise ConfigError("synthetic source: reverse_fraction must be within [0, 1].")
        if not (isinstance(self.sizes["reverse_pieces"], int) and self.sizes["reverse_pieces"] >= 1):
            raise ConfigError(
                f"synthetic source: reverse_pieces={self.sizes['reverse_pieces']!r} must be an integer "
                ">= 1 (how many stretches share reverse_fraction of the loop)."
            )
        self.names = {"world": world, "sensor": sensor, "preset": preset}
        self.seed = int(seed)
        self.workers = workers  # not part of the fingerprint: the output does not depend on it

    def describe(self) -> dict[str, Any]:
        return {
            "kind": self.kind,
            **self.names,
            "seed": self.seed,
            "sizes": self.sizes,
            "sensor_spec": asdict(self.sensor),
            "generator_version": self.generator,
        }

    def fingerprint(self) -> str:
        return hashlib.sha256(json.dumps(self.describe(), sort_keys=True).encode()).hexdigest()

    @property
    def max_range(self) -> float:
        return self.sensor.range

    # ---------------------------------------------------------------- layout
    def world(self) -> World:
        world = make_world(
            self.names["world"], float(self.sizes["route_length"]), np.random.default_rng([self.seed, 12345])
        )
        if float(self.sizes["repeat_share"]) > 0:  # its own generator: without copies the world is unchanged
            world.repeat_stretches(
                np.random.default_rng([self.seed, 31337]),
                float(self.sizes["repeat_share"]),
                float(self.sizes["repeat_length"]),
                float(self.sizes["repeat_jitter"]),
            )
        return world

    def trajectory(self, world: World, t: int) -> dict[str, np.ndarray]:
        """Scan poses of traversal ``t``: arc-length, position (n, 2), heading (n,), lateral (n,), reversed (n,)."""
        sz = self.sizes
        L, n = world.route.length, int(sz["scans_per_traversal"])
        rng = np.random.default_rng([self.seed, 777, t])
        s = rng.uniform(0, L) + np.cumsum(L / n * rng.uniform(0.8, 1.2, n))
        reversed_ = np.zeros(n, bool)
        k = int(sz["reverse_every"])
        if k > 0 and t % k == k - 1 and sz["reverse_fraction"] > 0:
            start = rng.uniform(0, L)
            pieces = int(sz["reverse_pieces"])
            starts = start + np.arange(pieces) * L / pieces
            reversed_ = (np.mod(s[:, None] - starts[None], L) <= sz["reverse_fraction"] * L / pieces).any(axis=1)
        lane = np.where(reversed_, -1.0, 1.0) * -_LANE  # keep right: the other lane when driving the other way
        lateral = (
            lane
            + rng.normal(0, sz["lateral_offset"])
            + 0.5 * sz["lateral_offset"] * np.sin(s / 37.0 + rng.uniform(0, 2 * math.pi))
        )
        pos, tangent, normal = world.route.frame(s)
        heading = np.arctan2(tangent[:, 1], tangent[:, 0]) + np.where(reversed_, math.pi, 0.0)
        heading = heading + np.radians(rng.normal(0, sz["heading_noise"], n))
        return {
            "s": s,
            "position": pos + normal * lateral[:, None],
            "heading": heading,
            "lateral": lateral,
            "reversed": reversed_,
        }

    def test_regions(self, world: World) -> tuple[np.ndarray, float]:
        """Centres (k, 2) of the held-out squares and their half-side (m)."""
        sz = self.sizes
        L = world.route.length
        rng = np.random.default_rng([self.seed, 999])
        region_s = (np.arange(sz["test_regions"]) + rng.uniform(0.2, 0.8)) * L / sz["test_regions"]
        centres, _, _ = world.route.frame(region_s)
        return centres, 0.03 * L + 8.0  # two regions hold out about 15% of the loop

    # ------------------------------------------------------------------ scans
    def scan_rng(self, t: int, i: int) -> np.random.Generator:
        """Scan i of traversal t draws from its own generator: the output does not depend on the workers."""
        return np.random.default_rng([self.seed, 777, t, i])

    def simulate(
        self, world: World, scene, traj: dict[str, np.ndarray], i: int, rng: np.random.Generator, max_range: float
    ) -> np.ndarray:
        """Raw scan ``i`` of a trajectory (N, 3) in metres, in the vehicle frame."""
        spec, sz = self.sensor, self.sizes
        pose = (float(traj["position"][i, 0]), float(traj["position"][i, 1]), float(traj["heading"][i]))
        if spec.kind == "spinning":
            return self.mount(
                spinning_scan(spec, scene, pose, rng, max_range, ray_scale=float(sz["ray_scale"]), water=world.water)
            )
        # Push-broom: lines every submap_length / lines metres along the direction of travel.
        n_lines = max(int(round(spec.lines * float(sz["ray_scale"]))), 4)
        direction = -1.0 if traj["reversed"][i] else 1.0
        ds = np.linspace(-spec.submap_length / 2, spec.submap_length / 2, n_lines) * direction
        s_line = traj["s"][i] + ds
        p, tangent, normal = world.route.frame(s_line)
        p = p + normal * traj["lateral"][i]
        road = np.arctan2(tangent[:, 1], tangent[:, 0]) + (math.pi if direction < 0 else 0.0)
        yaw_noise = math.remainder(float(pose[2] - road[n_lines // 2]), 2 * math.pi)  # arctan2 wraps at +-pi
        line_poses = np.column_stack([p, road + 0.3 * yaw_noise])
        return self.mount(pushbroom_submap(spec, scene, line_poses, pose, rng, max_range, water=world.water))

    def mount(self, points: np.ndarray) -> np.ndarray:
        """Vehicle frame -> sensor frame: the sensor is mounted ``mount_yaw`` degrees about the vertical.

        Real rigs differ so (MulRan's Ouster and the In-house Velodyne are not mounted like Oxford's
        submap frame), and a network that is not rotation-invariant must relearn a scene seen turned;
        that is what makes sequential domains interfere (docs/benchmark.md)."""
        yaw = math.radians(float(self.sizes["mount_yaw"]))
        if yaw == 0.0:
            return points
        c, s = math.cos(yaw), math.sin(yaw)
        out = points.copy()
        out[:, 0], out[:, 1] = c * points[:, 0] + s * points[:, 1], -s * points[:, 0] + c * points[:, 1]
        return out

    def build(self, preprocess, work_dir=None) -> dict[str, np.ndarray]:
        """Simulate all traversals and preprocess every scan. Returns store arrays and masks."""
        from tqdm.auto import tqdm

        sz = self.sizes
        t0 = time.perf_counter()
        world = self.world()
        n_trav, n_scan = int(sz["traversals"]), int(sz["scans_per_traversal"])
        trajs = [self.trajectory(world, t) for t in range(n_trav)]
        scenes = [world.scene(self.seed, t, float(sz["scene_change"])) for t in range(n_trav)]
        workers = self.workers
        if workers is None:  # processes only pay off beyond their start-up (~1 s each)
            workers = min(os.cpu_count() or 1, 4) if n_trav * n_scan >= 400 else 1
        chunk = max(n_scan // 5, 1)
        jobs = [(t, list(range(a, min(a + chunk, n_scan)))) for t in range(n_trav) for a in range(0, n_scan, chunk)]
        # Finished chunks are kept in the store's work folder (its name carries the fingerprint), so a
        # killed generation resumes with them.
        work = Path(work_dir) if work_dir is not None else None
        if work is not None:
            work.mkdir(parents=True, exist_ok=True)
        results, _ = run_chunks(
            _simulate_chunk,
            [(self, world, scenes[t], trajs[t], t, idx, preprocess) for t, idx in jobs],
            [len(idx) for _, idx in jobs],
            (preprocess.num_points, 3),
            [work / f"sim-{k:04d}.npy" if work is not None else None for k in range(len(jobs))],
            workers,
            f"simulating {self.names['world']} ({self.names['sensor']})",
        )
        clouds = np.zeros((n_trav * n_scan, preprocess.num_points, 3), np.float32)
        for (t, idx), out in zip(jobs, results):
            clouds[t * n_scan + np.asarray(idx)] = out
        positions = np.concatenate([tr["position"] for tr in trajs])
        centres, half = self.test_regions(world)
        box = np.abs(positions[:, None, :] - centres[None]).max(axis=2)
        in_test = (box <= half).any(axis=1)
        near_test = (box <= half + _BUFFER).any(axis=1)
        elapsed = time.perf_counter() - t0
        msg = (
            f"simulated {self.names['world']} / {self.names['sensor']}: {len(positions)} scans of "
            f"{self.sensor.rays(float(sz['ray_scale']))} rays in {elapsed:.1f} s ({workers} process(es))"
        )
        tqdm.write(msg)
        log.info(msg)
        return {
            "clouds": clouds,
            "positions": positions,
            "runs": np.repeat(np.arange(n_trav), n_scan),
            "timestamps": np.concatenate([t * 1e5 + np.arange(n_scan) * 1.0 for t in range(n_trav)]),
            "train_mask": ~near_test,
            "eval_mask": np.ones(len(positions), bool),  # database: every scan of every run
            "query_mask": in_test,  # queries: the scans inside the held-out regions
        }


def _simulate_chunk(source: SyntheticSource, world: World, scene, traj, t: int, idx: list[int], preprocess):
    """Simulate and preprocess scans ``idx`` of traversal ``t`` (a worker's job)."""
    from kdfplus_pl.data.preprocess import preprocess_scan

    out = np.empty((len(idx), preprocess.num_points, 3), np.float32)
    for k, i in enumerate(idx):
        rng = source.scan_rng(t, i)
        raw = source.simulate(world, scene, traj, i, rng, preprocess.max_range)
        out[k] = preprocess_scan(raw, preprocess, rng, source=f"{source.names['world']}/run{t}/scan{i}")
    return out
