"""Moving obstacles from what a scanning sensor sees: clusters of scan points followed from
scan to scan in the NED frame; those that move become :class:`~vfmav.traffic.Track` s for
the velocity-aware repulsion. Pure: no clock, no I/O.

Each scan (points ``(range_m, bearing_rad)`` from the nose, bearing positive right) is put in
the NED frame from the vehicle's pose and split into clusters where consecutive points (by
bearing) are not on neighbouring beams, or are :attr:`TrackerParams.gap_m` or more apart (on a
coarse scan at range, :data:`SAME_BODY_BEAMS` beam spacings there). Only a cluster with empty
beams on both sides (something standing in open ground, not a piece of a wall the beams
sample sparsely, nor one at the edge of the field of view) is tracked. A cluster wider than
:attr:`TrackerParams.max_width_m` is structure (a wall, a building) and is not tracked. A
small one is taken for a round body seen from one side: its centre is the nearest point
moved half the cluster's width further along the line of sight, its radius half the width
(so a post driven past stands still, where the mean of its visible points would slide round
it). Centres are matched to the tracks' predicted positions (nearest within the gate); a
track's velocity is the slope of a straight line through its centres of the last
:attr:`TrackerParams.window_s` (a small body's centre jitters by a beam's width from scan to
scan, too much to difference); a track is reported once it has been seen for
:attr:`TrackerParams.confirm_s` and its speed is at least :attr:`TrackerParams.min_speed_m_s`,
and forgotten :attr:`TrackerParams.forget_s` after it was last seen. Clusters within
:attr:`TrackerParams.exclude_m` of a known track (another vehicle, heard by radio) are that
vehicle, not a new obstacle.
"""

from __future__ import annotations

import collections
import itertools
import math
from collections.abc import Sequence
from dataclasses import dataclass

from vfmav.traffic import Track

ISOLATED_BEAMS = 1.5
"""A cluster is tracked only when the beams beside it saw nothing: the bearing gap to the next
point on each side is at least this many beam steps."""


SAME_BODY_BEAMS = 1.5
"""Points of neighbouring beams closer than this many beam spacings (at their range) are one
body's: 72 bins of 2.5 degrees put a 2 m body's points 1.3 m apart at 30 m."""


@dataclass(frozen=True, slots=True)
class TrackerParams:
    gap_m: float = 1.0
    max_width_m: float = 6.0
    gate_m: float = 2.0
    window_s: float = 1.0
    """The velocity is the least-squares slope of the centres seen over this long."""
    confirm_s: float = 0.6
    min_speed_m_s: float = 0.7
    forget_s: float = 1.0
    exclude_m: float = 2.0


@dataclass(slots=True)
class _Blob:
    key: int
    first_s: float
    seen: collections.deque[tuple[float, float, float]]
    """(t, north, east) of the centres matched to it, over the window."""
    radius_m: float
    t_s: float = 0.0
    x_m: float = 0.0
    y_m: float = 0.0
    vn_m_s: float = 0.0
    ve_m_s: float = 0.0

    def fit(self) -> None:
        """Position at the newest sighting and velocity: a straight line through the window."""
        ts = [p[0] for p in self.seen]
        t_new = ts[-1]
        n = len(ts)
        mean_t = sum(ts) / n
        mean_x = sum(p[1] for p in self.seen) / n
        mean_y = sum(p[2] for p in self.seen) / n
        var = sum((t - mean_t) ** 2 for t in ts)
        if var > 0.0:
            self.vn_m_s = sum((p[0] - mean_t) * (p[1] - mean_x) for p in self.seen) / var
            self.ve_m_s = sum((p[0] - mean_t) * (p[2] - mean_y) for p in self.seen) / var
        self.t_s = t_new
        self.x_m = mean_x + self.vn_m_s * (t_new - mean_t)
        self.y_m = mean_y + self.ve_m_s * (t_new - mean_t)


class ObstacleTracker:
    def __init__(self, params: TrackerParams = TrackerParams()) -> None:
        self.p = params
        self.blobs: list[_Blob] = []
        self._next = 1

    def reset(self) -> None:
        self.blobs.clear()

    def clusters(
        self,
        x_m: float,
        y_m: float,
        heading_rad: float,
        points: Sequence[tuple[float, float]],
        fov_rad: float = math.pi,
    ) -> list[tuple[float, float, float]]:
        """The small, isolated clusters of a scan over ``fov_rad`` (centred on the nose) as
        round bodies: (north, east, radius)."""
        seen = sorted(points, key=lambda p: p[1])
        world = [
            (x_m + r * math.cos(heading_rad + b), y_m + r * math.sin(heading_rad + b), r, b)
            for r, b in seen
        ]
        if len(world) < 2:
            return []
        step = min((b[3] - a[3] for a, b in itertools.pairwise(world) if b[3] > a[3]), default=0.0)
        groups = [[0]]
        for i in range(1, len(world)):
            prev, cur = world[i - 1], world[i]
            # neighbouring beams hit one body when their points are nearer than the gap, or
            # than the beams' own spacing out there (a coarse scan at range)
            gap = max(self.p.gap_m, SAME_BODY_BEAMS * step * min(prev[2], cur[2]))
            adjacent = cur[3] - prev[3] < ISOLATED_BEAMS * step
            if not adjacent or math.hypot(cur[0] - prev[0], cur[1] - prev[1]) >= gap:
                groups.append([i])
            else:
                groups[-1].append(i)
        out = []
        for g in groups:
            first, last = g[0], g[-1]
            # isolated: a beam that saw nothing on each side (open ground, not a wall's piece)
            before = world[first - 1][3] if first > 0 else -fov_rad / 2.0
            after = world[last + 1][3] if last + 1 < len(world) else fov_rad / 2.0
            if step <= 0.0 or world[first][3] - before < ISOLATED_BEAMS * step:
                continue
            if after - world[last][3] < ISOLATED_BEAMS * step:
                continue
            a, b = world[first], world[last]
            width = math.hypot(a[0] - b[0], a[1] - b[1])
            if width > self.p.max_width_m:
                continue
            near = min((world[i] for i in g), key=lambda p: p[2])
            half = width / 2.0
            ang = heading_rad + near[3]
            out.append((near[0] + half * math.cos(ang), near[1] + half * math.sin(ang), half))
        return out

    def update(
        self,
        t_s: float,
        x_m: float,
        y_m: float,
        heading_rad: float,
        points: Sequence[tuple[float, float]],
        known: Sequence[Track] = (),
        fov_rad: float = math.pi,
    ) -> list[Track]:
        """Take one scan (over ``fov_rad``) at ``t_s`` from the pose; return the moving
        obstacles as tracks."""
        p = self.p
        found = [
            c
            for c in self.clusters(x_m, y_m, heading_rad, points, fov_rad)
            if all(
                math.hypot(c[0] - k.at(t_s).x_m, c[1] - k.at(t_s).y_m) > p.exclude_m + k.radius_m
                for k in known
            )
        ]
        free = list(self.blobs)
        for cx, cy, radius in found:
            best: _Blob | None = None
            best_d = math.inf
            for b in free:
                dt = t_s - b.t_s
                px, py = b.x_m + b.vn_m_s * dt, b.y_m + b.ve_m_s * dt
                d = math.hypot(cx - px, cy - py)
                if d < best_d and d <= p.gate_m:
                    best, best_d = b, d
            if best is None:
                blob = _Blob(self._next, t_s, collections.deque([(t_s, cx, cy)]), radius)
                blob.fit()
                self.blobs.append(blob)
                self._next += 1
                continue
            free.remove(best)
            if t_s <= best.t_s:
                continue
            best.seen.append((t_s, cx, cy))
            while best.seen[0][0] < t_s - p.window_s:
                best.seen.popleft()
            best.fit()
            best.radius_m = max(best.radius_m * 0.8 + radius * 0.2, radius)
        return self.tracks(t_s)

    def tracks(self, t_s: float) -> list[Track]:
        """The moving obstacles at ``t_s`` without a new scan: between two scans (a sensor
        slower than the poses) the last one is not taken again, whose points, seen from a
        newer pose, would be where the obstacle is not."""
        p = self.p
        self.blobs = [b for b in self.blobs if t_s - b.t_s <= p.forget_s]
        return [
            Track(f"obstacle {b.key}", b.t_s, b.x_m, b.y_m, b.vn_m_s, b.ve_m_s, b.radius_m)
            for b in self.blobs
            if t_s - b.first_s >= p.confirm_s and math.hypot(b.vn_m_s, b.ve_m_s) >= p.min_speed_m_s
        ]


def apart_from(
    x_m: float,
    y_m: float,
    heading_rad: float,
    points: Sequence[tuple[float, float]],
    tracks: Sequence[Track],
    margin_m: float,
) -> list[tuple[float, float]]:
    """The scan points that are none of ``tracks`` (farther than its radius and ``margin_m``
    from each one's centre): what is left for the static repulsion."""
    out = []
    for rng, bearing in points:
        a = heading_rad + bearing
        px, py = x_m + rng * math.cos(a), y_m + rng * math.sin(a)
        if all(math.hypot(px - t.x_m, py - t.y_m) > t.radius_m + margin_m for t in tracks):
            out.append((rng, bearing))
    return out
