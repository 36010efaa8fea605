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
from vfmav.world import FloatArray, Inclusion, World

RAYS_PER_DEG = 1.0
RAYS_PER_BIN = 3
PROXIMITY_MAX_M = 200.0
"""The range of ArduPilot's SITL proximity sensor (AP_Proximity_SITL): 0-200 m."""
PROXIMITY_ACCURACY_M = 0.1
"""Where AP_Proximity_SITL's bisection stops: the bracket is at most this wide."""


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


def fence_search(world: World, x: float, y: float, angle_rad: float) -> float:
    """AP_Proximity_SITL::get_distance_to_fence along the world-frame ``angle_rad``: a
    bisection over 0-200 m of "is this point breached" (outside the inclusion fence or inside
    an exclusion zone: :meth:`World.clearance` below 0), kept on the near half when the
    midpoint is breached, the far half when not, until the bracket is 0.1 m wide; the near
    end is the reading. It finds a boundary the ray crosses once: an exclusion zone is found
    only when a midpoint falls in it (so usually when the fence is just behind it), nothing
    found reads 199.9 m, and outside the fence every ray reads 0."""
    dx, dy = math.cos(angle_rad), math.sin(angle_rad)
    lo, hi = 0.0, PROXIMITY_MAX_M
    while hi - lo > PROXIMITY_ACCURACY_M:
        mid = (lo + hi) * 0.5
        if world.clearance(x + mid * dx, y + mid * dy) < 0.0:
            hi = mid
        else:
            lo = mid
    return lo


def has_fence(world: World) -> bool:
    """Whether the world has an inclusion fence (AP_Proximity_SITL reads nothing without)."""
    return any(isinstance(o, Inclusion) for o in world.obstacles)


def proximity_sectors(world: World, x: float, y: float, heading_rad: float) -> list[float | None]:
    """ArduPilot's proximity sectors 0-7 (45 degrees apart clockwise from the nose), in m:
    with an inclusion fence, one :func:`fence_search` ray each at heading + 45 degrees times
    the sector, as AP_Proximity_SITL; without one (where the real SITL sensor has no data),
    the nearest hit within each 45-degree sector, as ArduPilot reports a 360-degree lidar
    through the same library, None where nothing is within 200 m."""
    if has_fence(world):
        return [fence_search(world, x, y, heading_rad + i * math.pi / 4) for i in range(8)]
    return [
        cone_range(world, x, y, heading_rad, i * math.pi / 4, math.pi / 4, PROXIMITY_MAX_M)
        for i in range(8)
    ]


def proximity_cm(range_m: float | None) -> int:
    """A sector's DISTANCE_SENSOR.current_distance: truncated to cm as GCS_MAVLINK does,
    max_distance (20000) for a sector without a reading."""
    if range_m is None:
        return mc.m_to_cm_u16(PROXIMITY_MAX_M)
    return max(0, min(mc.UINT16_MAX - 1, int(range_m * 100.0)))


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
    rays = _scan_rays(spec)
    ranges = world.ray_cast(x, y, heading_rad + rays, spec.max_m)
    ranges = ranges.reshape(len(rays) // RAYS_PER_BIN, RAYS_PER_BIN).min(1)
    none = mc.m_to_cm_u16(spec.max_m) + 1
    low = mc.m_to_cm_u16(spec.min_m)
    # mc.m_to_cm_u16 of each range (rounded half to even as round() is; below 650 m, never
    # clipped), the minimum where nearer, max + 1 where nothing was seen
    seen = np.isfinite(ranges)
    cm = np.maximum(np.rint(np.where(seen, ranges, 0.0) * 100.0), low)
    cells: list[int] = np.where(seen, cm, none).astype(np.int64).tolist()
    return cells + [mc.UINT16_MAX] * (72 - len(cells))


@functools.lru_cache(maxsize=8)
def _scan_rays(spec: ObstacleScanSpec) -> FloatArray:
    """Every ray's bearing (rad) relative to the nose: RAYS_PER_BIN spread inside each bin."""
    half = math.radians(spec.increment_deg) / 2.0
    offsets = np.linspace(-half, half, RAYS_PER_BIN + 2)[1:-1]
    rays: FloatArray = (scan_bearings(spec)[:, None] + offsets[None, :]).ravel()
    rays.setflags(write=False)  # shared by every call
    return rays


@functools.lru_cache(maxsize=8)
def _empty_scan(spec: ObstacleScanSpec) -> list[int]:
    """An empty world's scan: nothing seen in any bin (the same every time)."""
    used = min(spec.bins, 72)
    return [mc.m_to_cm_u16(spec.max_m) + 1] * used + [mc.UINT16_MAX] * (72 - used)
