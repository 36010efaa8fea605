"""Geodetic <-> local NED: an azimuthal equidistant projection about a home point.

Distances and bearings from home are kept exactly on a sphere of radius
:data:`EARTH_RADIUS_M` (the projection PX4 uses for its local frame); at 1 km from home the
difference from an ellipsoidal computation is centimetres. Pure functions, SI units.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

EARTH_RADIUS_M = 6_371_000.0


@dataclass(frozen=True, slots=True)
class Home:
    """The origin of the local frame: latitude/longitude (deg), altitude AMSL (m)."""

    lat_deg: float
    lon_deg: float
    alt_m: float = 0.0


def to_ned(home: Home, lat_deg: float, lon_deg: float) -> tuple[float, float]:
    """(north, east) in m of a point given in degrees."""
    lat0, lon0 = math.radians(home.lat_deg), math.radians(home.lon_deg)
    lat, lon = math.radians(lat_deg), math.radians(lon_deg)
    cos_c = math.sin(lat0) * math.sin(lat) + math.cos(lat0) * math.cos(lat) * math.cos(lon - lon0)
    cos_c = max(-1.0, min(1.0, cos_c))
    c = math.acos(cos_c)
    k = c / math.sin(c) if c > 1e-12 else 1.0
    north = k * (
        math.cos(lat0) * math.sin(lat) - math.sin(lat0) * math.cos(lat) * math.cos(lon - lon0)
    )
    east = k * math.cos(lat) * math.sin(lon - lon0)
    return north * EARTH_RADIUS_M, east * EARTH_RADIUS_M


def from_ned(home: Home, north_m: float, east_m: float) -> tuple[float, float]:
    """(lat, lon) in degrees of a local point."""
    lat0, lon0 = math.radians(home.lat_deg), math.radians(home.lon_deg)
    x, y = north_m / EARTH_RADIUS_M, east_m / EARTH_RADIUS_M
    c = math.hypot(x, y)
    if c < 1e-15:
        return home.lat_deg, home.lon_deg
    sin_c, cos_c = math.sin(c), math.cos(c)
    lat = math.asin(cos_c * math.sin(lat0) + x * sin_c * math.cos(lat0) / c)
    lon = lon0 + math.atan2(y * sin_c, c * math.cos(lat0) * cos_c - x * math.sin(lat0) * sin_c)
    return math.degrees(lat), (math.degrees(lon) + 540.0) % 360.0 - 180.0
