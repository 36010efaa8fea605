"""References: time-parameterised trajectories (eq. 2) and arc-length paths.

A :class:`Trajectory` integrates eq. 2, ``x' = v_r cos psi_r, y' = v_r sin psi_r,
psi' = omega_r(t)``, from ``Sr(0)`` over a list of segments (duration, speed, omega_r
constant or an expression of mission time ``t``), on a fine grid aligned with the segment
boundaries (trapezoidal rule; the step is :data:`TRAJECTORY_STEP_S`). Between grid points the
state is interpolated linearly. Past its end a trajectory stays at its last point at speed 0.

A :class:`Path` is a polyline sampled by arc length with heading, signed curvature (positive =
turning right in NED, so ``omega = v kappa``) and nominal speed at each vertex. Its
:class:`PathCursor` answers closest-point queries by a windowed search around the last match
that slides while the best match sits at the window's edge: amortised O(1) along the way, and
never jumping to a far branch of a self-crossing path. Only the first query (no previous match)
searches the whole path.
"""

from __future__ import annotations

import bisect
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from vfmav.geometry import wrap_pi
from vfmav.types import ReferencePoint

FloatArray = npt.NDArray[np.float64]
TRAJECTORY_STEP_S = 0.005
"""Integration grid of trajectories (s)."""
PATH_SPACING_M = 0.5
"""Default arc-length spacing of path vertices (m)."""
MAX_PATH_VERTICES = 1_000_000
"""The most vertices a path is built with (500 km at the default spacing): past it, a typo
(a latitude's sign, a stray zero) rather than a mission, and the memory of a small computer."""


def _check_size(length_m: float, spacing_m: float) -> None:
    n = length_m / spacing_m
    if not n <= MAX_PATH_VERTICES:  # NaN and inf too
        raise ValueError(
            f"the path is {length_m:.6g} m long: {n:.3g} vertices at spacing_m {spacing_m:g} m, "
            f"more than {MAX_PATH_VERTICES:,} (a typo in a coordinate? else a larger spacing_m)"
        )


WINDOW_SEGMENTS = 4
"""Half-width of the closest-point search window (segments) around the last match."""


@dataclass(frozen=True)
class Segment:
    """One piece of a trajectory: ``duration_s`` at ``speed_m_s``, yaw rate ``omega_r(t)``."""

    duration_s: float
    speed_m_s: float
    yaw_rate: Callable[[float], float]


def _samples(f: Callable[[float], float], t: FloatArray) -> FloatArray:
    """``f`` at every ``t``: in one pass for a mission's expression, else one by one."""
    array = getattr(f, "array", None)
    if array is not None:
        values: FloatArray = array(t)
        return values
    return np.array([f(float(x)) for x in t])


@dataclass(frozen=True)
class Pose2D:
    x_m: float
    y_m: float
    heading_rad: float


class Trajectory:
    """A reference trajectory ``Sr(t)`` built by integrating eq. 2."""

    def __init__(self, start: Pose2D, segments: Sequence[Segment]) -> None:
        if not segments:
            raise ValueError("a trajectory needs at least one segment")
        ts: list[FloatArray] = []
        ws: list[FloatArray] = []
        vs: list[FloatArray] = []
        t0 = 0.0
        for seg in segments:
            if seg.duration_s <= 0.0:
                raise ValueError("segment duration must be positive")
            n = max(1, math.ceil(seg.duration_s / TRAJECTORY_STEP_S))
            t = np.linspace(t0, t0 + seg.duration_s, n + 1)
            ts.append(t)
            ws.append(_samples(seg.yaw_rate, t))
            vs.append(np.full(n + 1, seg.speed_m_s))
            t0 += seg.duration_s
        # Each segment's grid starts where the previous ended: duplicate knots carry the jump.
        t_all = np.concatenate(ts)
        w_all = np.concatenate(ws)
        v_all = np.concatenate(vs)
        dt = np.diff(t_all)
        same_seg = np.concatenate([[True] * (len(t) - 1) + [False] for t in ts])[:-1]
        # trapezoid within a segment; zero-length steps at the knots add nothing
        dpsi = np.where(same_seg, 0.5 * (w_all[:-1] + w_all[1:]) * dt, 0.0)
        psi = start.heading_rad + np.concatenate([[0.0], np.cumsum(dpsi)])
        vx = v_all * np.cos(psi)
        vy = v_all * np.sin(psi)
        dx = np.where(same_seg, 0.5 * (vx[:-1] + vx[1:]) * dt, 0.0)
        dy = np.where(same_seg, 0.5 * (vy[:-1] + vy[1:]) * dt, 0.0)
        self.start = start
        self.duration_s = t0
        self._t = t_all
        self._x = start.x_m + np.concatenate([[0.0], np.cumsum(dx)])
        self._y = start.y_m + np.concatenate([[0.0], np.cumsum(dy)])
        self._psi = psi
        self._w = w_all
        self._v = v_all
        self._tl: list[float] = t_all.tolist()
        self._xl: list[float] = self._x.tolist()
        self._yl: list[float] = self._y.tolist()
        self._pl: list[float] = psi.tolist()
        self._wl: list[float] = w_all.tolist()
        self._vl: list[float] = v_all.tolist()

    def sample(self, t_s: float) -> ReferencePoint:
        """The reference at mission time ``t_s`` (clamped at 0; at rest past the end)."""
        tl = self._tl
        if t_s >= self.duration_s:
            return ReferencePoint(self._xl[-1], self._yl[-1], self._pl[-1], 0.0, 0.0)
        t_s = max(t_s, 0.0)
        i = bisect.bisect_right(tl, t_s) - 1
        while tl[i + 1] == tl[i]:  # at a knot, use the later segment
            i += 1
        a = (t_s - tl[i]) / (tl[i + 1] - tl[i])
        b = 1.0 - a
        xl, yl, pl, wl, vl = self._xl, self._yl, self._pl, self._wl, self._vl
        return ReferencePoint(
            b * xl[i] + a * xl[i + 1],
            b * yl[i] + a * yl[i + 1],
            b * pl[i] + a * pl[i + 1],
            b * vl[i] + a * vl[i + 1],
            b * wl[i] + a * wl[i + 1],
        )

    def to_path(self, spacing_m: float = PATH_SPACING_M) -> Path:
        """The curve the trajectory traces, as an arc-length path."""
        keep = np.concatenate([[True], np.diff(self._t) > 0.0])
        x, y, psi, v, w = (a[keep] for a in (self._x, self._y, self._psi, self._v, self._w))
        seg = np.hypot(np.diff(x), np.diff(y))
        s = np.concatenate([[0.0], np.cumsum(seg)])
        if s[-1] <= 0.0:
            raise ValueError("the trajectory has zero length")
        _check_size(float(s[-1]), spacing_m)
        n = max(2, math.ceil(s[-1] / spacing_m) + 1)
        s_new = np.linspace(0.0, s[-1], n)
        speed = np.interp(s_new, s, v)
        with np.errstate(divide="ignore", invalid="ignore"):
            kappa = np.where(v > 0.0, w / np.where(v > 0.0, v, 1.0), 0.0)
        return Path(
            np.interp(s_new, s, x),
            np.interp(s_new, s, y),
            np.interp(s_new, s, psi),
            np.interp(s_new, s, kappa),
            speed,
        )


@dataclass(slots=True)
class ClosestPoint:
    """A closest-point match: segment index, arc length, point, heading, curvature, distance.

    ``cross_track_m`` is signed: positive when the vehicle is to the right of the path.
    ``at_end``: the match is the end of an open path (its speed and yaw rate are then 0).
    """

    index: int
    s_m: float
    x_m: float
    y_m: float
    heading_rad: float
    curvature_1_m: float
    speed_m_s: float
    distance_m: float
    cross_track_m: float
    at_end: bool = False

    def reference(self) -> ReferencePoint:
        """The path-following reference point (paper Sec. 3.3): the closest point."""
        v = self.speed_m_s
        return ReferencePoint(self.x_m, self.y_m, self.heading_rad, v, v * self.curvature_1_m)


class Path:
    """A polyline with heading, signed curvature and nominal speed at each vertex."""

    def __init__(
        self,
        x: FloatArray,
        y: FloatArray,
        heading: FloatArray,
        curvature: FloatArray,
        speed: FloatArray,
        closed: bool = False,
    ) -> None:
        if len(x) < 2:
            raise ValueError("a path needs at least two vertices")
        self.x, self.y = np.asarray(x, float), np.asarray(y, float)
        self.heading = np.unwrap(np.asarray(heading, float))
        self.curvature = np.asarray(curvature, float)
        self.speed = np.asarray(speed, float)
        self.closed = closed
        seg = np.hypot(np.diff(self.x), np.diff(self.y))
        self.s = np.concatenate([[0.0], np.cumsum(seg)])
        self.length_m = float(self.s[-1])
        self.s_list: list[float] = self.s.tolist()
        dx, dy = np.diff(self.x), np.diff(self.y)
        len2 = dx * dx + dy * dy
        inv = np.divide(1.0, len2, out=np.zeros_like(len2), where=len2 > 0.0)
        self._xl: list[float] = self.x.tolist()
        self._yl: list[float] = self.y.tolist()
        self._hl: list[float] = self.heading.tolist()
        self._kl: list[float] = self.curvature.tolist()
        self._vl: list[float] = self.speed.tolist()
        self._dx: list[float] = dx.tolist()
        self._dy: list[float] = dy.tolist()
        self._inv: list[float] = inv.tolist()
        self.n_segments = len(dx)

    def with_stop_at_end(self, decel_m_s2: float) -> Path:
        """The same path with its speed capped so a vehicle braking at ``decel_m_s2`` stops
        at the end (an open path only): ``v(s) <= sqrt(2 a (L - s))``."""
        if self.closed or not math.isfinite(decel_m_s2):
            return self
        cap = np.sqrt(2.0 * decel_m_s2 * np.maximum(self.length_m - self.s, 0.0))
        return Path(
            self.x, self.y, self.heading, self.curvature, np.minimum(self.speed, cap), self.closed
        )

    def __len__(self) -> int:
        return len(self.x)

    # -- closest point ---------------------------------------------------------------------
    def match(self, j: int, u: float, px: float, py: float) -> ClosestPoint:
        """The match on segment ``j`` at fraction ``u`` for the point (px, py)."""
        b = 1.0 - u
        x = self._xl[j] + u * self._dx[j]
        y = self._yl[j] + u * self._dy[j]
        hl, kl, vl, sl = self._hl, self._kl, self._vl, self.s_list
        h = b * hl[j] + u * hl[j + 1]
        k = b * kl[j] + u * kl[j + 1]
        v = b * vl[j] + u * vl[j + 1]
        s = b * sl[j] + u * sl[j + 1]
        ex, ey = px - x, py - y
        cross = -ex * math.sin(h) + ey * math.cos(h)
        at_end = not self.closed and j == self.n_segments - 1 and u >= 1.0
        if at_end:  # past the end of an open path the reference is its end point, at rest
            v = k = 0.0
        return ClosestPoint(j, s, x, y, wrap_pi(h), k, v, math.hypot(ex, ey), cross, at_end)

    def closest_brute(self, px: float, py: float) -> ClosestPoint:
        """Global closest point by checking every segment (O(n), vectorised)."""
        d2, u = self._all_segments(np.array([px]), np.array([py]))
        j = int(np.argmin(d2[0]))
        return self.match(j, float(u[0, j]), px, py)

    def _all_segments(self, px: FloatArray, py: FloatArray) -> tuple[FloatArray, FloatArray]:
        ax, ay = self.x[:-1][None, :], self.y[:-1][None, :]
        dx, dy = np.diff(self.x)[None, :], np.diff(self.y)[None, :]
        inv = np.asarray(self._inv)[None, :]
        u = np.clip(((px[:, None] - ax) * dx + (py[:, None] - ay) * dy) * inv, 0.0, 1.0)
        ex = ax + u * dx - px[:, None]
        ey = ay + u * dy - py[:, None]
        return ex * ex + ey * ey, u

    def distances(self, px: FloatArray, py: FloatArray, chunk: int = 64) -> FloatArray:
        """Distance from each point to the nearest point of the whole path.

        Exact: segments are grouped in chunks with a bounding circle each; for each block of
        points, only the chunks whose lower bound beats some point's best upper bound are
        searched segment by segment.
        """
        n = self.n_segments
        starts = np.arange(0, n, chunk)
        ends = np.minimum(starts + chunk, n)  # segment ranges [start, end)
        cx = np.array([self.x[a : b + 1].mean() for a, b in zip(starts, ends, strict=True)])
        cy = np.array([self.y[a : b + 1].mean() for a, b in zip(starts, ends, strict=True)])
        rad = np.array(
            [
                np.hypot(self.x[a : b + 1] - x0, self.y[a : b + 1] - y0).max()
                for a, b, x0, y0 in zip(starts, ends, cx, cy, strict=True)
            ]
        )
        ax, ay = self.x[:-1], self.y[:-1]
        dx, dy = np.diff(self.x), np.diff(self.y)
        inv = np.asarray(self._inv)
        px, py = np.asarray(px, dtype=float), np.asarray(py, dtype=float)
        out = np.empty(len(px))
        block = 64  # points searched together: a run's neighbours share their candidates
        for b0 in range(0, len(px), block):
            qx, qy = px[b0 : b0 + block, None], py[b0 : b0 + block, None]
            dc = np.hypot(cx[None, :] - qx, cy[None, :] - qy)
            upper = np.min(dc + rad[None, :], axis=1, keepdims=True)
            cand = np.nonzero(np.any(dc - rad[None, :] <= upper, axis=0))[0]
            idx = np.concatenate([np.arange(starts[c], ends[c]) for c in cand])
            u = np.clip(((qx - ax[idx]) * dx[idx] + (qy - ay[idx]) * dy[idx]) * inv[idx], 0, 1)
            ex = ax[idx] + u * dx[idx] - qx
            ey = ay[idx] + u * dy[idx] - qy
            out[b0 : b0 + block] = np.sqrt(np.min(ex * ex + ey * ey, axis=1))
        return out

    def cursor(self) -> PathCursor:
        return PathCursor(self)


class PathCursor:
    """Stateful closest-point query along a path (windowed search from the last match)."""

    def __init__(self, path: Path, window: int = WINDOW_SEGMENTS) -> None:
        self.path = path
        self.window = window
        self.last: int | None = None

    def closest(self, px: float, py: float) -> ClosestPoint:
        path = self.path
        n = path.n_segments
        if self.last is None:
            m = path.closest_brute(px, py)
            self.last = m.index
            return m
        xl, yl, dxl, dyl, inv = path._xl, path._yl, path._dx, path._dy, path._inv
        closed = path.closed
        w = self.window
        centre = self.last
        best_j, best_u, best_d, best_at = centre, 0.0, math.inf, centre
        lo, hi = centre - w, centre + w
        searched = 0
        while True:
            for j in range(lo, hi + 1):
                jj = j % n if closed else j
                if not 0 <= jj < n:
                    continue
                dx, dy = dxl[jj], dyl[jj]
                ex, ey = px - xl[jj], py - yl[jj]
                u = (ex * dx + ey * dy) * inv[jj]  # projection onto the segment, clamped
                u = 0.0 if u < 0.0 else (1.0 if u > 1.0 else u)
                ex -= u * dx
                ey -= u * dy
                d = ex * ex + ey * ey
                if d < best_d:
                    best_j, best_u, best_d, best_at = jj, u, d, j
            searched += hi - lo + 1
            # slide while the best match sits on the window's edge (and the path goes on)
            if searched > n:
                break
            if best_at == hi and (closed or hi < n - 1):
                lo, hi = hi + 1, hi + w
            elif best_at == lo and (closed or lo > 0):
                lo, hi = lo - w, lo - 1
            else:
                break
        self.last = best_j
        return path.match(best_j, best_u, px, py)


# -- path builders -------------------------------------------------------------------------
def _sample_primitives(
    prims: Sequence[tuple[str, tuple[float, ...]]], speed_m_s: float, spacing_m: float
) -> Path:
    _check_size(
        sum(
            math.hypot(p[2] - p[0], p[3] - p[1]) if kind == "line" else abs(p[4]) * p[2]
            for kind, p in prims
        ),
        spacing_m,
    )
    xs: list[float] = []
    ys: list[float] = []
    hs: list[float] = []
    ks: list[float] = []
    for kind, p in prims:
        if kind == "line":
            x0, y0, x1, y1 = p
            length = math.hypot(x1 - x0, y1 - y0)
            h = math.atan2(y1 - y0, x1 - x0)
            n = max(1, math.ceil(length / spacing_m))
            for i in range(n):
                a = i / n
                xs.append(x0 + a * (x1 - x0))
                ys.append(y0 + a * (y1 - y0))
                hs.append(h)
                ks.append(0.0)
        else:  # arc: centre, radius, start angle, signed sweep (positive = right turn)
            cx, cy, r, a0, sweep = p
            n = max(1, math.ceil(abs(sweep) * r / spacing_m))
            sign = 1.0 if sweep > 0 else -1.0
            for i in range(n):
                a = a0 + sweep * i / n
                xs.append(cx + r * math.cos(a))
                ys.append(cy + r * math.sin(a))
                hs.append(a + sign * math.pi / 2.0)
                ks.append(sign / r)
    last_kind, last = prims[-1]
    if last_kind == "line":
        xs.append(last[2])
        ys.append(last[3])
        hs.append(hs[-1])
    else:
        cx, cy, r, a0, sweep = last
        sign = 1.0 if sweep > 0 else -1.0
        xs.append(cx + r * math.cos(a0 + sweep))
        ys.append(cy + r * math.sin(a0 + sweep))
        hs.append(a0 + sweep + sign * math.pi / 2.0)
    ks.append(ks[-1])
    n = len(xs)
    return Path(np.array(xs), np.array(ys), np.array(hs), np.array(ks), np.full(n, speed_m_s))


def waypoint_path(
    points: Sequence[tuple[float, float]],
    corner_radius_m: float,
    speed_m_s: float,
    spacing_m: float = PATH_SPACING_M,
) -> Path:
    """Straight legs between waypoints with each corner rounded to an arc of the radius."""
    pts = [(float(x), float(y)) for x, y in points]
    if len(pts) < 2:
        raise ValueError("a waypoint path needs at least two waypoints")
    for i in range(len(pts) - 1):
        if math.hypot(pts[i + 1][0] - pts[i][0], pts[i + 1][1] - pts[i][1]) == 0.0:
            raise ValueError(f"waypoints {i} and {i + 1} coincide")
    prims: list[tuple[str, tuple[float, ...]]] = []
    cur = pts[0]
    used_after = [0.0] * len(pts)  # tangent length taken from each leg's start
    for i in range(1, len(pts) - 1):
        (x0, y0), (x1, y1), (x2, y2) = pts[i - 1], pts[i], pts[i + 1]
        h_in = math.atan2(y1 - y0, x1 - x0)
        h_out = math.atan2(y2 - y1, x2 - x1)
        turn = wrap_pi(h_out - h_in)
        if abs(turn) < 1e-9 or corner_radius_m <= 0.0:
            prims.append(("line", (cur[0], cur[1], x1, y1)))
            cur = (x1, y1)
            continue
        tangent = corner_radius_m * math.tan(abs(turn) / 2.0)
        leg_in = math.hypot(x1 - x0, y1 - y0) - used_after[i - 1]
        leg_out = math.hypot(x2 - x1, y2 - y1)
        if tangent > leg_in + 1e-9 or tangent > leg_out / (1.0 if i == len(pts) - 2 else 2.0):
            raise ValueError(f"corner radius {corner_radius_m} m does not fit at waypoint {i}")
        used_after[i] = tangent
        ax, ay = x1 - tangent * math.cos(h_in), y1 - tangent * math.sin(h_in)
        sign = 1.0 if turn > 0 else -1.0
        cx = ax + corner_radius_m * math.cos(h_in + sign * math.pi / 2)
        cy = ay + corner_radius_m * math.sin(h_in + sign * math.pi / 2)
        a0 = math.atan2(ay - cy, ax - cx)
        prims.append(("line", (cur[0], cur[1], ax, ay)))
        prims.append(("arc", (cx, cy, corner_radius_m, a0, turn)))
        cur = (x1 + tangent * math.cos(h_out), y1 + tangent * math.sin(h_out))
    prims.append(("line", (cur[0], cur[1], pts[-1][0], pts[-1][1])))
    prims = [
        p for p in prims if p[0] == "arc" or math.hypot(p[1][2] - p[1][0], p[1][3] - p[1][1]) > 0
    ]
    return _sample_primitives(prims, speed_m_s, spacing_m)


def circle_path(
    centre: tuple[float, float],
    radius_m: float,
    speed_m_s: float,
    clockwise: bool = True,
    start_angle_rad: float = 0.0,
    spacing_m: float = PATH_SPACING_M,
) -> Path:
    """A closed circle; clockwise seen from above (NED) is a right turn (positive omega)."""
    if radius_m <= 0.0:
        raise ValueError("circle radius must be positive")
    sweep = 2.0 * math.pi if clockwise else -2.0 * math.pi
    p = _sample_primitives(
        [("arc", (centre[0], centre[1], radius_m, start_angle_rad, sweep))], speed_m_s, spacing_m
    )
    return Path(p.x, p.y, p.heading, p.curvature, p.speed, closed=True)
