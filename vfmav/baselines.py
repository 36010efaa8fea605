"""Baseline guidance laws for side-by-side runs: NLGL and pure pursuit.

Both follow a :class:`vfmav.reference.Path` (a trajectory is followed as the curve it traces),
hold the reference speed, and share the law's limits (applied once, at the end).

* NLGL (Park, Deyst and How 2004): the reference point is where a circle of radius ``L1``
  round the vehicle cuts the path ahead of the closest point; ``eta`` is the angle from the
  velocity to the line of sight; lateral acceleration ``2 v^2 / L1 sin(eta)``, so
  ``omega = 2 v sin(eta) / L1``. If the vehicle is more than L1 from the path, it aims at the
  closest point (the usual fallback).
* Pure pursuit: the goal is the path point ``lookahead_m`` of arc length past the closest
  point; ``omega = 2 v sin(alpha) / L`` with L the distance to it.
"""

from __future__ import annotations

import bisect
import math
from dataclasses import dataclass

from vfmav.geometry import wrap_pi
from vfmav.law import Command, Limits, VehicleState
from vfmav.reference import ClosestPoint, Path

MIN_SPEED_M_S = 0.1
"""Below this speed the baselines' rate is computed at this speed (their v -> 0 guard)."""


@dataclass(frozen=True, slots=True)
class NLGLParams:
    l1_m: float = 120.0


@dataclass(frozen=True, slots=True)
class PurePursuitParams:
    lookahead_m: float = 40.0


def _point_at(path: Path, s_m: float) -> tuple[float, float]:
    """The path point at arc length ``s_m`` (wrapped on a closed path, clamped otherwise)."""
    s = path.s
    s_m = s_m % path.length_m if path.closed else min(max(s_m, 0.0), path.length_m)
    i = min(max(bisect.bisect_right(path.s_list, s_m) - 1, 0), len(s) - 2)
    a = (s_m - s[i]) / (s[i + 1] - s[i]) if s[i + 1] > s[i] else 0.0
    return (
        float(path.x[i] + a * (path.x[i + 1] - path.x[i])),
        float(path.y[i] + a * (path.y[i + 1] - path.y[i])),
    )


def nlgl_target(
    path: Path, match: ClosestPoint, x: float, y: float, l1_m: float
) -> tuple[float, float]:
    """The point where the circle of radius L1 round (x, y) leaves the path, ahead."""
    if match.distance_m >= l1_m:
        return match.x_m, match.y_m
    n = path.n_segments
    j = match.index
    for _ in range(n):
        bx, by = float(path.x[j + 1]), float(path.y[j + 1])
        if math.hypot(bx - x, by - y) >= l1_m:
            ax, ay = float(path.x[j]), float(path.y[j])
            # the largest u in [0, 1] with |a + u (b - a) - p| = L1
            dx, dy = bx - ax, by - ay
            fx, fy = ax - x, ay - y
            qa = dx * dx + dy * dy
            qb = 2.0 * (fx * dx + fy * dy)
            qc = fx * fx + fy * fy - l1_m * l1_m
            u = (-qb + math.sqrt(max(qb * qb - 4.0 * qa * qc, 0.0))) / (2.0 * qa) if qa else 1.0
            u = min(max(u, 0.0), 1.0)
            return ax + u * dx, ay + u * dy
        if j == n - 1:
            if not path.closed:
                break
            j = 0
        else:
            j += 1
    return float(path.x[-1]), float(path.y[-1])


def _pursue(
    state: VehicleState,
    tx: float,
    ty: float,
    distance_m: float,
    speed_m_s: float,
    dt_s: float,
    limits: Limits,
    previous_speed_m_s: float | None = None,
) -> Command:
    course = state.heading_rad if state.course_rad is None else state.course_rad
    eta = wrap_pi(math.atan2(ty - state.y_m, tx - state.x_m) - course)
    v = max(state.speed_m_s, MIN_SPEED_M_S)
    raw_w = 2.0 * v * math.sin(eta) / max(distance_m, 1e-6)
    raw_v = speed_m_s
    prev = state.speed_m_s if previous_speed_m_s is None else previous_speed_m_s
    sp, w, sat = limits.apply(raw_v, raw_w, prev, dt_s)
    return Command(
        sp, w, raw_v, raw_w, sat, extra={"eta_rad": eta, "target_x_m": tx, "target_y_m": ty}
    )


def nlgl(
    state: VehicleState,
    path: Path,
    match: ClosestPoint,
    params: NLGLParams,
    dt_s: float,
    limits: Limits,
    previous_speed_m_s: float | None = None,
) -> Command:
    tx, ty = nlgl_target(path, match, state.x_m, state.y_m, params.l1_m)
    return _pursue(state, tx, ty, params.l1_m, match.speed_m_s, dt_s, limits, previous_speed_m_s)


def pure_pursuit(
    state: VehicleState,
    path: Path,
    match: ClosestPoint,
    params: PurePursuitParams,
    dt_s: float,
    limits: Limits,
    previous_speed_m_s: float | None = None,
) -> Command:
    tx, ty = _point_at(path, match.s_m + params.lookahead_m)
    dist = math.hypot(tx - state.x_m, ty - state.y_m)
    return _pursue(state, tx, ty, dist, match.speed_m_s, dt_s, limits, previous_speed_m_s)
