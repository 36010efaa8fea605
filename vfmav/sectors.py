"""Sector readings fused over time: where a sector sensor's obstacle can be.

A DISTANCE_SENSOR reading (ArduPilot's proximity sends eight of them, 45 degrees each) says:
the nearest thing within this sector is at ``range_m``, or nothing is within ``max_m``. The
obstacle may be anywhere on that arc: at 17 m a 45-degree sector is 13 m wide, and the
paper's repulsion, which clears the leftmost or rightmost point, would swerve round all of
it. Readings taken from other poses narrow it down: a piece of an arc that another recent
reading saw as free (inside that reading's sector and nearer than its range) is not there.

:class:`SectorMap` keeps the arcs as cells of a grid in the local frame (the frame of the
poses it is given), and the readings of the last ``memory_s`` seconds as free space; the
points it gives the repulsion are the cells that no reading contradicts. It assumes the
world stands still over ``memory_s``, and that a reading is the nearest thing in its whole
sector (``free: sector``, the MAVLink definition, and what a scanning sensor behind
ArduPilot's proximity library reports) or, with ``free: ray``, only along its centre line.
With ``free: none`` a reading says nothing free: a search along one ray that may read past
what the ray crosses. ArduPilot's SITL proximity sensor is one: its bisection over 0-200 m
finds a boundary only where a midpoint falls beyond it, so a ray that crosses a 5 m exclusion
circle 15.2 m ahead can read the fence 30.0 m away (tests/test_sectors.py); its arcs then go
only when ``memory_s`` has passed (and the obstacle, seen on a few rays only, is taken to be
anywhere on each reading's arc: so wide that the vehicle keeps clear of it).
Bearings are positive to the right, as everywhere in :mod:`vfmav`. Pure.
"""

from __future__ import annotations

import collections
import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Literal

import numpy as np

CELL_M = 0.5
"""The grid's cell (m): arcs are kept as the cells they cross."""
FREE_MARGIN_M = 0.5
"""A cell is seen free by a reading when nearer than its range by more than this (m): the
cell's size and the pose's error between two readings."""
EDGE_RAD = math.radians(1.0)
"""A cell within this of a sector's edge belongs to its neighbour too and is not freed by it."""
SECTOR_POINTS = 5
"""A reading is this many points spread across the sensor's field of view at its range: the
obstacle may be anywhere in it."""
RAY_HALF_RAD = math.radians(2.0)
"""With ``free: ray``, a reading sees as free only this close to its sector's centre line."""
FreeSpace = Literal["sector", "ray", "none"]
"""What a reading says is free nearer than its range: its whole ``sector`` (the MAVLink
meaning: the nearest thing in the field of view, as a scanning sensor behind ArduPilot's
proximity library reports), only along the sector's centre ``ray`` (a single beam per
sector: rangefinders mapped to sectors), or ``none`` (a search along the centre line that can
read past what it crosses, as ArduPilot's SITL proximity sensor does)."""
READING_PERIOD_S = 0.2
"""Readings kept as free space at most this often per sector (they change slowly)."""


@dataclass(frozen=True, slots=True)
class Sector:
    """One sector reading: centre bearing and half its field of view (rad, positive right),
    the range of the nearest thing in it (m; inf when nothing is seen) and how far it looks."""

    bearing_rad: float
    half_fov_rad: float
    range_m: float
    max_m: float

    @property
    def free_m(self) -> float:
        """How far the sector is known to be free."""
        return self.range_m if math.isfinite(self.range_m) else self.max_m


def sector_points(s: Sector) -> list[tuple[float, float]]:
    """A sector reading as :data:`SECTOR_POINTS` points spread across its field of view at its
    range ([] when it sees nothing)."""
    if not math.isfinite(s.range_m):
        return []
    r, b, half = s.range_m, s.bearing_rad, s.half_fov_rad
    return [(r, b - half + 2.0 * half * i / (SECTOR_POINTS - 1)) for i in range(SECTOR_POINTS)]


class SectorMap:
    """Arcs of sector readings as grid cells, minus the free space of the recent readings.

    ``memory_s``: how long a cell and a reading are kept; ``range_m``: arcs farther than this
    are not kept (the repulsion's detection radius)."""

    def __init__(self, memory_s: float, range_m: float, free: FreeSpace = "sector") -> None:
        self.memory_s = memory_s
        self.range_m = range_m
        self.free = free
        self.cells: dict[tuple[int, int], float] = {}
        """Cell -> the last time an arc crossed it."""
        self._free: collections.deque[tuple[float, float, float, float, float, float]] = (
            collections.deque()
        )
        """(time, x, y, world bearing of the centre, half fov, free range) of recent readings."""
        self._kept: dict[tuple[float, float], float] = {}
        """Sector (bearing, half fov) -> when a reading of it was last kept as free space."""

    def reset(self) -> None:
        self.cells.clear()
        self._free.clear()
        self._kept.clear()

    def update(
        self, t_s: float, x_m: float, y_m: float, heading_rad: float, sectors: Sequence[Sector]
    ) -> None:
        """Readings taken at pose (x, y, heading) at time ``t_s``."""
        old = t_s - self.memory_s
        while self._free and self._free[0][0] < old:
            self._free.popleft()
        self.cells = {c: t for c, t in self.cells.items() if t >= old}
        new: list[tuple[float, float, float, float, float, float]] = []
        arcs: dict[tuple[int, int], float] = {}
        for s in sectors:
            centre = heading_rad + s.bearing_rad
            if self.free != "none":  # under none a reading sees nothing free
                seen_free = s.half_fov_rad if self.free == "sector" else RAY_HALF_RAD + EDGE_RAD
                new.append((t_s, x_m, y_m, centre, seen_free, s.free_m))
            if not (math.isfinite(s.range_m) and s.range_m <= self.range_m):
                continue
            n = max(2, math.ceil(2.0 * s.half_fov_rad * s.range_m / CELL_M) + 1)
            step = 2.0 * s.half_fov_rad / (n - 1)
            for i in range(n):
                a = centre - s.half_fov_rad + i * step
                cx = x_m + s.range_m * math.cos(a)
                cy = y_m + s.range_m * math.sin(a)
                arcs[(round(cx / CELL_M), round(cy / CELL_M))] = t_s
        if self.free == "none":  # nothing is seen free: the cells go with their age alone
            for k in arcs:
                self.cells[k] = t_s
            return
        # the cells known so far that these readings see as free go; new arc cells that a
        # recent reading saw as free are not there
        if self.cells and new:
            keys = list(self.cells)
            gone = _seen_free(np.asarray(keys, float) * CELL_M, new)
            for k, g in zip(keys, gone.tolist(), strict=True):
                if g:
                    del self.cells[k]
        # a cell already kept has been checked against every reading since it was first
        # kept and the recent ones before: crossed again, it is only refreshed
        fresh = []
        for k in arcs:
            if k in self.cells:
                self.cells[k] = t_s
            else:
                fresh.append(k)
        if fresh:
            history = list(self._free) + new
            gone = _seen_free(np.asarray(fresh, float) * CELL_M, history)
            for k, g in zip(fresh, gone.tolist(), strict=True):
                if not g:
                    self.cells[k] = t_s
        for row, s in zip(new, sectors, strict=True):
            key = (s.bearing_rad, s.half_fov_rad)
            if t_s - self._kept.get(key, -math.inf) >= READING_PERIOD_S:
                self._kept[key] = t_s
                self._free.append(row)

    def points(self, x_m: float, y_m: float, heading_rad: float) -> list[tuple[float, float]]:
        """The cells as points (range_m, bearing_rad) from pose (x, y, heading)."""
        if not self.cells:
            return []
        c = np.asarray(list(self.cells), float) * CELL_M
        dx, dy = c[:, 0] - x_m, c[:, 1] - y_m
        rng = np.hypot(dx, dy)
        bearing = np.remainder(np.arctan2(dy, dx) - heading_rad + math.pi, 2.0 * math.pi) - math.pi
        return list(zip(rng.tolist(), bearing.tolist(), strict=True))


def _seen_free(
    cells: np.ndarray, readings: Sequence[tuple[float, float, float, float, float, float]]
) -> np.ndarray:
    """For each cell (rows of x, y), whether some reading saw it as free."""
    r = np.asarray(readings, float)
    dx = cells[:, 0:1] - r[None, :, 1]
    dy = cells[:, 1:2] - r[None, :, 2]
    rng = np.hypot(dx, dy)
    off = np.abs(
        np.remainder(np.arctan2(dy, dx) - r[None, :, 3] + math.pi, 2.0 * math.pi) - math.pi
    )
    free = (off < r[None, :, 4] - EDGE_RAD) & (rng < r[None, :, 5] - FREE_MARGIN_M)
    out: np.ndarray = free.any(axis=1)
    return out
