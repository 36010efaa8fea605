"""The world model shared by ``vfmav sim`` and the SITL: obstacles, ray casts, a 2-D scanner.

Obstacles are circles and simple polygons in the NED plane (the space inside them is taken),
and inclusion fences: a polygon whose inside is the free space and whose outside is taken, as
an autopilot's inclusion fence is. :class:`Scanner` models a planar
laser: ``beams`` rays spread evenly over ``fov_rad`` centred on the nose, each returning the
first hit within ``range_m``. Its points are ``(range_m, bearing_rad)``, bearing positive to
the right (see :mod:`vfmav`), which is the paper's point set ``Po`` in the project's
convention. Pure: no clock, no I/O.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import numpy.typing as npt

FloatArray = npt.NDArray[np.float64]


@dataclass(frozen=True)
class Circle:
    centre_x_m: float
    centre_y_m: float
    radius_m: float

    def distance(self, x: float, y: float) -> float:
        """Signed distance to the boundary (negative inside)."""
        return math.hypot(x - self.centre_x_m, y - self.centre_y_m) - self.radius_m

    def ray_cast(self, ox: float, oy: float, dx: FloatArray, dy: FloatArray) -> FloatArray:
        """Distance along unit directions (dx, dy) to the first hit (inf if none)."""
        fx, fy = ox - self.centre_x_m, oy - self.centre_y_m
        b = fx * dx + fy * dy
        c = fx * fx + fy * fy - self.radius_m**2
        disc = b * b - c
        out = np.full(dx.shape, np.inf)
        hit = disc >= 0.0
        root = np.sqrt(np.where(hit, disc, 0.0))
        t1 = -b - root
        if c <= 0.0:  # origin inside: the exit is where we are, so the range is 0
            return np.zeros(dx.shape)
        out = np.where(hit & (t1 >= 0.0), t1, out)
        return out


@dataclass(frozen=True)
class Polygon:
    vertices: tuple[tuple[float, float], ...]

    def __post_init__(self) -> None:
        if len(self.vertices) < 3:
            raise ValueError("a polygon needs at least three vertices")

    def _edges(self) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
        v = np.asarray(self.vertices, float)
        w = np.roll(v, -1, axis=0)
        return v[:, 0], v[:, 1], w[:, 0] - v[:, 0], w[:, 1] - v[:, 1]

    def contains(self, x: float, y: float) -> bool:
        inside = False
        pts = self.vertices
        n = len(pts)
        for i in range(n):
            (x1, y1), (x2, y2) = pts[i], pts[(i + 1) % n]
            if (y1 > y) != (y2 > y) and x < x1 + (y - y1) * (x2 - x1) / (y2 - y1):
                inside = not inside
        return inside

    def distance(self, x: float, y: float) -> float:
        ax, ay, ex, ey = self._edges()
        len2 = ex * ex + ey * ey
        u = np.clip(((x - ax) * ex + (y - ay) * ey) / np.where(len2 > 0, len2, 1.0), 0.0, 1.0)
        d = float(np.min(np.hypot(ax + u * ex - x, ay + u * ey - y)))
        return -d if self.contains(x, y) else d

    def ray_cast(self, ox: float, oy: float, dx: FloatArray, dy: FloatArray) -> FloatArray:
        if self.contains(ox, oy):
            return np.zeros(dx.shape)
        return self.edge_hits(ox, oy, dx, dy)

    def edge_hits(self, ox: float, oy: float, dx: FloatArray, dy: FloatArray) -> FloatArray:
        """Distance along each unit direction to the first edge crossed (inf if none),
        wherever the origin is."""
        ax, ay, ex, ey = self._edges()
        # solve o + t d = a + s e for every ray (rows) and edge (columns)
        ddx, ddy = dx[:, None], dy[:, None]
        denom = ddx * ey[None, :] - ddy * ex[None, :]
        qx, qy = ax[None, :] - ox, ay[None, :] - oy
        with np.errstate(divide="ignore", invalid="ignore"):
            t = (qx * ey[None, :] - qy * ex[None, :]) / denom
            s = (qx * ddy - qy * ddx) / denom
        ok = (np.abs(denom) > 1e-12) & (t >= 0.0) & (s >= 0.0) & (s <= 1.0)
        hits: FloatArray = np.where(ok, t, np.inf).min(axis=1)
        return hits


@dataclass(frozen=True)
class Inclusion:
    """An inclusion fence: the polygon's inside is free, everything outside it is taken."""

    polygon: Polygon

    @property
    def vertices(self) -> tuple[tuple[float, float], ...]:
        return self.polygon.vertices

    def distance(self, x: float, y: float) -> float:
        """Signed distance to the fence (positive inside, negative outside)."""
        return -self.polygon.distance(x, y)

    def ray_cast(self, ox: float, oy: float, dx: FloatArray, dy: FloatArray) -> FloatArray:
        """From inside, the distance to the fence along each direction; from outside, 0
        (the origin is in the taken space already)."""
        if not self.polygon.contains(ox, oy):
            return np.zeros(dx.shape)
        return self.polygon.edge_hits(ox, oy, dx, dy)


Obstacle = Circle | Polygon | Inclusion


@dataclass(frozen=True)
class World:
    obstacles: tuple[Obstacle, ...] = ()

    def clearance(self, x: float, y: float) -> float:
        """Least signed distance to any obstacle boundary, negative in taken space (inside
        an obstacle, outside an inclusion fence); inf without obstacles."""
        return min((o.distance(x, y) for o in self.obstacles), default=math.inf)

    def ray_cast(
        self, ox: float, oy: float, angles_rad: FloatArray, max_range_m: float
    ) -> FloatArray:
        """Range along each world-frame angle to the first hit; inf beyond ``max_range_m``."""
        dx, dy = np.cos(angles_rad), np.sin(angles_rad)
        best = np.full(angles_rad.shape, np.inf)
        for o in self.obstacles:
            best = np.minimum(best, o.ray_cast(ox, oy, dx, dy))
        return np.where(best <= max_range_m, best, np.inf)


@dataclass(frozen=True)
class Scanner:
    """A planar laser: ``beams`` rays over ``fov_rad`` centred on the nose, up to ``range_m``."""

    fov_rad: float = math.pi
    beams: int = 181
    range_m: float = 200.0

    def bearings(self) -> FloatArray:
        """Beam bearings (rad, positive right), from left to right."""
        half = self.fov_rad / 2.0
        if self.beams == 1:
            return np.zeros(1)
        return np.linspace(-half, half, self.beams)

    def scan(self, world: World, x: float, y: float, heading_rad: float) -> FloatArray:
        """Range of every beam (inf where nothing is hit)."""
        return world.ray_cast(x, y, heading_rad + self.bearings(), self.range_m)

    def points(
        self, world: World, x: float, y: float, heading_rad: float
    ) -> list[tuple[float, float]]:
        """The detected points ``(range_m, bearing_rad)`` (the paper's Po)."""
        ranges = self.scan(world, x, y, heading_rad)
        bearings = self.bearings()
        hit = np.isfinite(ranges)
        return list(zip(ranges[hit].tolist(), bearings[hit].tolist(), strict=True))


def polygon_from(points: Sequence[Sequence[float]]) -> Polygon:
    return Polygon(tuple((float(p[0]), float(p[1])) for p in points))


def obstacles_from(specs: Iterable[Any]) -> tuple[Obstacle, ...]:
    """The world's obstacles from a mission's ``obstacles`` entries (each with one of
    ``circle``, ``polygon`` or ``inclusion`` set, as :class:`vfmav.mission.ObstacleSpec`)."""
    out: list[Obstacle] = []
    for o in specs:
        if o.circle is not None:
            out.append(Circle(o.circle.centre_m[0], o.circle.centre_m[1], o.circle.radius_m))
        elif o.polygon is not None:
            out.append(polygon_from(o.polygon.vertices_m))
        elif o.inclusion is not None:
            out.append(Inclusion(polygon_from(o.inclusion.vertices_m)))
    return tuple(out)
