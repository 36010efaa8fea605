"""Distance sensors of the SITL, from the core's world model.

Angles here are bearings: clockwise from the nose, positive right (the project's and
MAVLink's convention), so no sign is flipped on the way to the wire.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import numpy as np

from vfmav.mavlink import codec as mc
from vfmav.mission import DistanceSensorSpec, ObstacleScanSpec
from vfmav.world import FloatArray, World

RAYS_PER_DEG = 1.0
RAYS_PER_BIN = 3


@dataclass(frozen=True)
class ConeReading:
    range_m: float | None  # None: nothing within max range


def cone_range(
    world: World,
    x: float,
    y: float,
    heading_rad: float,
    bearing_rad: float,
    fov_rad: float,
    max_m: float,
) -> float | None:
    """Nearest hit within a cone of ``fov_rad`` round ``bearing_rad``, or None."""
    n = max(3, math.ceil(math.degrees(fov_rad) * RAYS_PER_DEG) + 1)
    angles = heading_rad + bearing_rad + np.linspace(-fov_rad / 2, fov_rad / 2, n)
    r = float(np.min(world.ray_cast(x, y, angles, max_m)))
    return r if math.isfinite(r) else None


def distance_sensor_cm(
    spec: DistanceSensorSpec, world: World, x: float, y: float, heading_rad: float
) -> int:
    """DISTANCE_SENSOR.current_distance: nearest hit in cm, max+1 cm if nothing seen,
    the minimum if closer than it."""
    bearing = mc.sensor_orientation_bearing_rad(spec.orientation)
    assert bearing is not None
    r = cone_range(world, x, y, heading_rad, bearing, spec.fov_rad, spec.max_m)
    if r is None:
        return mc.m_to_cm_u16(spec.max_m) + 1
    return mc.m_to_cm_u16(max(r, spec.min_m))


def scan_bearings(spec: ObstacleScanSpec) -> FloatArray:
    """Centre bearing (rad, clockwise) of each bin: bin i at angle_offset + i * increment."""
    bearings: FloatArray = np.radians(
        spec.angle_offset_deg + spec.increment_deg * np.arange(spec.bins, dtype=float)
    )
    return bearings


def obstacle_distance_cm(
    spec: ObstacleScanSpec, world: World, x: float, y: float, heading_rad: float
) -> list[int]:
    """The 72 OBSTACLE_DISTANCE cells in cm: the nearest hit in each bin, max+1 for nothing
    seen, UINT16_MAX for bins not used."""
    if not world.obstacles:
        return list(_empty_scan(spec))
    half = math.radians(spec.increment_deg) / 2.0
    offsets = np.linspace(-half, half, RAYS_PER_BIN + 2)[1:-1]
    centres = scan_bearings(spec)
    angles = heading_rad + (centres[:, None] + offsets[None, :]).ravel()
    ranges = world.ray_cast(x, y, angles, spec.max_m).reshape(len(centres), RAYS_PER_BIN).min(1)
    none = mc.m_to_cm_u16(spec.max_m) + 1
    low = mc.m_to_cm_u16(spec.min_m)
    cells = [none if not math.isfinite(r) else max(mc.m_to_cm_u16(r), low) for r in ranges.tolist()]
    return cells + [mc.UINT16_MAX] * (72 - len(cells))


@functools.lru_cache(maxsize=8)
def _empty_scan(spec: ObstacleScanSpec) -> list[int]:
    """An empty world's scan: nothing seen in any bin (the same every time)."""
    used = min(spec.bins, 72)
    return [mc.m_to_cm_u16(spec.max_m) + 1] * used + [mc.UINT16_MAX] * (72 - used)
