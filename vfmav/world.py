"""The world model shared by ``vfmav sim`` and the SITL: obstacles, ray casts, a 2-D scanner.

Obstacles are circles and simple polygons in the NED plane (the space inside them is taken),
and inclusion fences: a polygon whose inside is the free space and whose outside is taken, as
an autopilot's inclusion fence is. :class:`Scanner` models a planar
laser: ``beams`` rays spread evenly over ``fov_rad`` centred on the nose, each returning the
first hit within ``range_m``. Its points are ``(range_m, bearing_rad)``, bearing positive to
the right (see :mod:`vfmav`), which is the paper's point set ``Po`` in the project's
convention. A circle may move at a constant NED velocity: its centre is where it is at time
0, :meth:`World.at` is the world at an instant (the same object when nothing moves). Pure:
no clock, no I/O.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, replace
from typing import Any

import numpy as np
import numpy.typing as npt

FloatArray = npt.NDArray[np.float64]


@dataclass(frozen=True)
class Circle:
    centre_x_m: float
    centre_y_m: float
    radius_m: float
    velocity_n_m_s: float = 0.0
    """North velocity (m/s); the centre given is where the circle is at time 0."""
    velocity_e_m_s: float = 0.0

    @property
    def moving(self) -> bool:
        return self.velocity_n_m_s != 0.0 or self.velocity_e_m_s != 0.0

    @property
    def velocity(self) -> tuple[float, float]:
        """(north, east) in m/s."""
        return self.velocity_n_m_s, self.velocity_e_m_s

    def at(self, t_s: float) -> Circle:
        """The circle moved to time ``t_s`` (its velocity kept; itself when it stands)."""
        if not self.moving:
            return self
        return replace(
            self,
            centre_x_m=self.centre_x_m + self.velocity_n_m_s * t_s,
            centre_y_m=self.centre_y_m + self.velocity_e_m_s * t_s,
        )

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

    @functools.cached_property
    def moving(self) -> bool:
        """Whether any obstacle moves (a circle with a velocity)."""
        return any(isinstance(o, Circle) and o.moving for o in self.obstacles)

    def at(self, t_s: float) -> World:
        """The world at time ``t_s``: moving circles where they are then. Itself when nothing
        moves; the last instant asked for is kept, so vehicles sharing a world move it once."""
        if not self.moving:
            return self
        last = self.__dict__.get("_at")
        if last is not None and last[0] == t_s:
            moved: World = last[1]
            return moved
        moved = World(tuple(o.at(t_s) if isinstance(o, Circle) else o for o in self.obstacles))
        self.__dict__["_at"] = (t_s, moved)  # a cache, as cached_property keeps one
        return moved

    @functools.cached_property
    def _split(self) -> tuple[tuple[Circle, ...], FloatArray, tuple[Obstacle, ...]]:
        """The circles, also as one (3, n) array of centre x, centre y, radius (to be cast
        together), and the other obstacles."""
        circles = tuple(o for o in self.obstacles if isinstance(o, Circle))
        rest = tuple(o for o in self.obstacles if not isinstance(o, Circle))
        arr = np.array(
            [(c.centre_x_m, c.centre_y_m, c.radius_m) for c in circles], dtype=float
        ).T.reshape(3, len(circles))
        return circles, arr, rest

    def clearance(self, x: float, y: float) -> float:
        """Least signed distance to any obstacle boundary, negative in taken space (inside
        an obstacle, outside an inclusion fence); inf without obstacles."""
        return min((o.distance(x, y) for o in self.obstacles), default=math.inf)

    def ray_cast(
        self, ox: float, oy: float, angles_rad: FloatArray, max_range_m: float
    ) -> FloatArray:
        """Range along each world-frame angle to the first hit; inf beyond ``max_range_m``.
        Circles are cast all at once (rays by circles), those out of range not at all."""
        dx, dy = np.cos(angles_rad), np.sin(angles_rad)
        best = np.full(angles_rad.shape, np.inf)
        circles, arr, rest = self._split
        if len(circles) == 1:
            best = circles[0].ray_cast(ox, oy, dx, dy)
        elif circles:
            many = angles_rad.ndim == 1 and len(angles_rad) >= SPARSE_RAYS
            if many and angles_rad[-1] - angles_rad[0] < 2.0 * math.pi:
                many = bool(np.all(np.diff(angles_rad) >= 0.0))
            if many:
                best = _cast_circles_sparse(arr, ox, oy, angles_rad, dx, dy, max_range_m)
            else:
                best = _cast_circles(arr, ox, oy, angles_rad, dx, dy, max_range_m)
        for o in rest:
            best = np.minimum(best, o.ray_cast(ox, oy, dx, dy))
        return np.where(best <= max_range_m, best, np.inf)


def _cast_circles(
    circles: FloatArray,
    ox: float,
    oy: float,
    angles_rad: FloatArray,
    dx: FloatArray,
    dy: FloatArray,
    max_range_m: float,
) -> FloatArray:
    """:meth:`Circle.ray_cast` of every circle in ``circles`` (3, n), the least per ray (the
    same numbers). Left out first: circles wholly beyond ``max_range_m`` (they would give
    more than it) and, when the rays span less than a turn, circles whose angular extent
    seen from the origin misses that span (no ray can hit them)."""
    fx, fy = ox - circles[0], oy - circles[1]
    r = circles[2]
    d = np.hypot(fx, fy)
    keep = d - r <= max_range_m
    lo, hi = float(angles_rad.min()), float(angles_rad.max())
    if hi - lo < 1.9 * math.pi:
        mid, half = (lo + hi) * 0.5, (hi - lo) * 0.5
        off = np.abs(np.remainder(np.arctan2(-fy, -fx) - mid + math.pi, 2.0 * math.pi) - math.pi)
        seen = off <= half + np.arcsin(np.minimum(r / np.maximum(d, 1e-300), 1.0)) + 1e-6
        keep &= seen | (d <= r)
    if not keep.all():
        fx, fy, r = fx[keep], fy[keep], r[keep]
    if fx.size == 0:
        return np.full(dx.shape, np.inf)
    c = fx * fx + fy * fy - r * r
    if (c <= 0.0).any():  # inside a circle: every ray's range is 0
        return np.zeros(dx.shape)
    b = np.multiply.outer(dx, fx)
    b += np.multiply.outer(dy, fy)
    disc = b * b
    disc -= c
    hit = disc >= 0.0
    np.sqrt(disc, out=disc, where=hit)
    t1 = np.negative(b, out=b)
    t1 -= disc
    hit &= t1 >= 0.0
    t1[~hit] = np.inf
    out: FloatArray = t1.min(axis=1)
    return out


SPARSE_RAYS = 64
"""From this many rays (in ascending order, less than a turn), circles are cast only along
the rays within their angular extent (:func:`_cast_circles_sparse`); fewer, every ray
against every circle."""


def _cast_circles_sparse(
    circles: FloatArray,
    ox: float,
    oy: float,
    angles_rad: FloatArray,
    dx: FloatArray,
    dy: FloatArray,
    max_range_m: float,
) -> FloatArray:
    """:func:`_cast_circles` for many rays in ascending order spanning less than a turn (so
    a circle's extent shows one turn below, at or above it at most): each circle is cast only
    along the rays inside its angular extent seen from the origin (found by bisection, a
    micro-radian to spare), with the same arithmetic per ray and circle, so the same
    numbers."""
    fx, fy = ox - circles[0], oy - circles[1]
    r = circles[2]
    c = fx * fx + fy * fy - r * r
    if (c <= 0.0).any():  # inside a circle: every ray's range is 0
        return np.zeros(dx.shape)
    d = np.hypot(fx, fy)
    keep = np.flatnonzero(d - r <= max_range_m)
    out = np.full(dx.shape, np.inf)
    if keep.size == 0:
        return out
    lo = float(angles_rad[0])
    turn = 2.0 * math.pi
    centre = lo + np.remainder(np.arctan2(-fy[keep], -fx[keep]) - lo, turn)
    half = np.arcsin(r[keep] / d[keep]) + 1e-6
    centres = np.concatenate((centre - turn, centre, centre + turn))  # the rays may wrap
    halves = np.concatenate((half, half, half))
    starts = np.searchsorted(angles_rad, centres - halves, "left")
    counts = np.searchsorted(angles_rad, centres + halves, "right") - starts
    total = int(counts.sum())
    if total == 0:
        return out
    owner = np.repeat(np.concatenate((keep, keep, keep)), counts)
    ray = np.arange(total) + np.repeat(starts - (np.cumsum(counts) - counts), counts)
    b = dx[ray] * fx[owner] + dy[ray] * fy[owner]
    disc = b * b - c[owner]
    hit = disc >= 0.0
    t1 = -b - np.sqrt(np.where(hit, disc, 0.0))
    hit &= t1 >= 0.0
    np.minimum.at(out, ray[hit], t1[hit])
    return out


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
    ``circle`` (which may move: ``velocity_m_s``), ``polygon`` or ``inclusion`` set, as
    :class:`vfmav.mission.ObstacleSpec`)."""
    out: list[Obstacle] = []
    for o in specs:
        if o.circle is not None:
            c = o.circle
            vn, ve = c.velocity_m_s
            out.append(Circle(c.centre_m[0], c.centre_m[1], c.radius_m, float(vn), float(ve)))
        elif o.polygon is not None:
            out.append(polygon_from(o.polygon.vertices_m))
        elif o.inclusion is not None:
            out.append(Inclusion(polygon_from(o.inclusion.vertices_m)))
    return tuple(out)
