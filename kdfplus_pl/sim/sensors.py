"""LiDAR sensor models: spinning multi-beam scanners and a 2-D push-broom scanner.

A :class:`SensorSpec` fixes the beam pattern (rings x azimuth columns for a
spinning sensor; a fan of beams in the cross-track plane, swept along the
trajectory, for a push-broom one), the range limit, range noise and dropout.
Both scan functions return points in the vehicle frame (x forward, y left,
z up, origin at the sensor), as real scans are stored.

Culling keeps the ray casting cheap and exact: a primitive is cast against
only if it can hold a point within ``max_range`` of the ray origin, and (for a
spinning sensor) only against the rays of the azimuth sectors it overlaps; a
push-broom line is cast only against the primitives its scan plane cuts.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from kdfplus_pl.sim.raycast import GROUND, Primitives, cast

# Sectors of a spinning scan cast separately (more: less work per sector, more calls).
_SECTORS = 16

Water = Callable[[np.ndarray], np.ndarray]  # world xy (N, 2) -> True where the ground is water (no return)


@dataclass(frozen=True)
class SensorSpec:
    kind: str  # "spinning" or "pushbroom"
    range: float  # metres, the farthest return
    height: float  # metres above the ground
    noise: float  # range noise sigma, metres
    dropout: float  # share of returns lost at short range; grows with range
    beams: int  # spinning: rings; push-broom: beams in the fan
    columns: int = 0  # spinning: azimuth steps per revolution
    vfov: tuple[float, float] = (0.0, 0.0)  # spinning: elevation of the lowest and highest ring, degrees
    fan: tuple[float, float] = (0.0, 0.0)  # push-broom: fan limits in the cross-track plane, degrees from up (+ = left)
    lines: int = 0  # push-broom: scan lines accumulated into one submap
    submap_length: float = 0.0  # push-broom: metres of trajectory per submap

    def rays(self, ray_scale: float = 1.0) -> int:
        """Rays per scan (or per submap) at a given ray scale."""
        if self.kind == "spinning":
            return self.beams * _scaled(self.columns, ray_scale)
        return self.beams * _scaled(self.lines, ray_scale)


SENSORS: dict[str, SensorSpec] = {
    # SICK LMS-151 in push-broom (Oxford RobotCar's rear 2-D LiDAR): a 270 deg fan at 1 deg in the
    # vertical cross-track plane, 64 lines over 20 m of trajectory -> 17,344 rays per submap.
    "sick": SensorSpec(
        kind="pushbroom",
        range=50.0,
        height=1.6,
        noise=0.012,
        dropout=0.03,
        beams=271,
        fan=(-135.0, 135.0),
        lines=64,
        submap_length=20.0,
    ),
    # Ouster OS1-64 (MulRan's DCC and Riverside): 64 rings over +-16.6 deg, 256 columns -> 16,384 rays.
    "ouster64": SensorSpec(
        kind="spinning", range=120.0, height=1.9, noise=0.03, dropout=0.06, beams=64, columns=256, vfov=(-16.6, 16.6)
    ),
    # Velodyne HDL-32E-like: 32 rings from -30.67 to +10.67 deg, 512 columns -> 16,384 rays.
    "velodyne32": SensorSpec(
        kind="spinning", range=100.0, height=1.7, noise=0.02, dropout=0.08, beams=32, columns=512, vfov=(-30.67, 10.67)
    ),
}


def _scaled(n: int, scale: float) -> int:
    return max(int(round(n * scale)), 4)


def _rot(heading: float, pitch: float = 0.0, roll: float = 0.0) -> np.ndarray:
    """Vehicle-to-world rotation: yaw about z after pitch about y after roll about x."""
    cz, sz = math.cos(heading), math.sin(heading)
    cy, sy = math.cos(pitch), math.sin(pitch)
    cx, sx = math.cos(roll), math.sin(roll)
    rz = np.array([[cz, -sz, 0], [sz, cz, 0], [0, 0, 1]])
    ry = np.array([[cy, 0, sy], [0, 1, 0], [-sy, 0, cy]])
    rx = np.array([[1, 0, 0], [0, cx, -sx], [0, sx, cx]])
    return (rz @ ry @ rx).astype(np.float32)


def _degrade(
    spec: SensorSpec,
    t: np.ndarray,
    label: np.ndarray,
    hit_xy: np.ndarray,
    rng: np.random.Generator,
    water: Water | None,
) -> tuple[np.ndarray, np.ndarray]:
    """Dropout (more at long range), no return from water, range noise. Returns (kept mask, noisy range)."""
    ok = np.isfinite(t)
    p_drop = spec.dropout + (1.0 - spec.dropout) * 0.35 * np.minimum(np.where(ok, t, 0) / spec.range, 1.0) ** 2
    ok &= rng.random(len(t), dtype=np.float32) >= p_drop
    if water is not None:
        ground = ok & (label == GROUND)
        if ground.any():
            wet = np.zeros_like(ok)
            wet[ground] = water(hit_xy[ground])
            ok &= ~wet
    noisy = t + rng.normal(0.0, spec.noise, len(t)).astype(np.float32)
    return ok, noisy


def spinning_scan(
    spec: SensorSpec,
    prims: Primitives,
    pose: tuple[float, float, float],
    rng: np.random.Generator,
    max_range: float,
    ray_scale: float = 1.0,
    tilt_deg: float = 0.5,
    water: Water | None = None,
) -> np.ndarray:
    """One revolution from ``pose`` = (x, y, heading); returns (N, 3) float32 in the sensor frame."""
    x0, y0, heading = pose
    cols = _scaled(spec.columns, ray_scale)
    elev = np.radians(np.linspace(spec.vfov[0], spec.vfov[1], spec.beams, dtype=np.float32))
    step = 2 * math.pi / cols
    az = (np.arange(cols, dtype=np.float32) + rng.random(dtype=np.float32)) * step
    e, a = np.meshgrid(elev, az, indexing="ij")
    e, a = e.ravel(), a.ravel()
    d_sensor = np.stack([np.cos(e) * np.cos(a), np.cos(e) * np.sin(a), np.sin(e)], 1).astype(np.float32)
    tilt = np.radians(rng.normal(0.0, tilt_deg, 2))  # the vehicle pitches and rolls a little
    d_world = d_sensor @ _rot(heading, tilt[0], tilt[1]).T
    origin = np.array([x0, y0, spec.height], np.float32)
    reach = min(spec.range, max_range)

    centres, radii = prims.bounds()
    rel = centres - origin[:2]
    dist = np.hypot(rel[:, 0], rel[:, 1])
    near = dist - radii <= reach
    bearing = np.arctan2(rel[:, 1], rel[:, 0])
    half = np.where(dist > radii, np.arcsin(np.clip(radii / np.maximum(dist, 1e-6), 0, 1)), math.pi)
    width = 2 * math.pi / _SECTORS
    world_az = np.mod(a + heading, 2 * math.pi)
    sector = np.minimum((world_az / width).astype(np.int64), _SECTORS - 1)
    t = np.full(len(a), np.inf, np.float32)
    label = np.zeros(len(a), np.int8)
    for k in range(_SECTORS):
        rays = np.flatnonzero(sector == k)
        if not len(rays):
            continue
        mid = (k + 0.5) * width
        off = np.abs(np.angle(np.exp(1j * (bearing - mid))))
        # The tilt moves rays by a fraction of a degree off their sector: a small slack covers it.
        keep = near & (off <= half + width / 2 + 0.05)
        t[rays], label[rays] = cast(origin, d_world[rays], prims.take(keep), rng, reach)
    hit_xy = origin[:2] + d_world[:, :2] * np.where(np.isfinite(t), t, 0)[:, None]
    ok, noisy = _degrade(spec, t, label, hit_xy, rng, water)
    return (d_sensor[ok] * noisy[ok, None]).astype(np.float32)


def pushbroom_submap(
    spec: SensorSpec,
    prims: Primitives,
    line_poses: np.ndarray,
    centre_pose: tuple[float, float, float],
    rng: np.random.Generator,
    max_range: float,
    water: Water | None = None,
) -> np.ndarray:
    """Accumulate a 2-D scanner's lines taken at ``line_poses`` (L, 3: x, y, heading) into one submap.

    Each line is a fan of ``spec.beams`` rays in the plane normal to the travel direction. The
    submap is returned in the vehicle frame of ``centre_pose`` (N, 3) float32. ``max_range``
    is the crop radius about the submap centre: a line casts only as far as a point it could keep.
    """
    fan = np.radians(np.linspace(spec.fan[0], spec.fan[1], spec.beams, dtype=np.float32))
    d_vehicle = np.stack([np.zeros_like(fan), np.sin(fan), np.cos(fan)], 1).astype(np.float32)
    reach = min(spec.range, max_range + spec.submap_length / 2)
    centres, radii = prims.bounds()
    points = []
    for x, y, heading in np.asarray(line_poses, np.float32):
        origin = np.array([x, y, spec.height], np.float32)
        d_world = d_vehicle @ _rot(float(heading)).T
        rel = centres - origin[:2]
        along = rel[:, 0] * math.cos(heading) + rel[:, 1] * math.sin(heading)
        keep = (np.abs(along) <= radii + 0.05) & (np.hypot(rel[:, 0], rel[:, 1]) - radii <= reach)
        t, label = cast(origin, d_world, prims.take(keep), rng, reach)
        hit = origin + d_world * np.where(np.isfinite(t), t, 0)[:, None]
        ok, noisy = _degrade(spec, t, label, hit[:, :2], rng, water)
        points.append(origin + d_world[ok] * noisy[ok, None])
    world = np.concatenate(points) if points else np.zeros((0, 3), np.float32)
    xc, yc, hc = centre_pose
    local = (world - np.array([xc, yc, spec.height], np.float32)) @ _rot(hc)  # world -> centre vehicle frame
    return local.astype(np.float32)
