"""The paper's obstacle term (eqs. 17-18), converted to the project's bearing convention.

Input points are ``(range_m, bearing_rad)`` with the bearing measured from the nose,
POSITIVE TO THE RIGHT (the project's and MAVLink's convention). The paper's angle
``theta_o`` is counter-clockwise (positive to the LEFT): ``theta_o = -bearing``. Only here
does that angle exist.

With ``d theta`` read as the lateral offset of a point (left positive), the leftmost point
``(d_ol, theta_ol)`` and the rightmost ``(d_or, theta_or)`` decide the side: the vehicle passes
on the side with the smaller angle of view:

* ``theta_or + theta_ol > 0`` (more of the obstacle to the left): pass on the RIGHT, push
  ``2 d_saf - d_or theta_or`` if positive;
* otherwise pass on the LEFT, push ``2 d_saf + d_ol theta_ol`` if positive.

An obstacle seen about as much on both sides (``|theta_or + theta_ol|`` below
:data:`SIDE_HYSTERESIS_RAD`: a wall across the path, seen by sectors left and right of the
nose) has no smaller side: it is passed on the side taken before while the obstacle stays in
view (no flipping on a reading's noise), or, at first sight, on the ``prefer`` side (the
guidance passes the side its reference is on). Beyond the hysteresis the paper's rule holds.

``Fo = k_o * push``, lateral only; in NED a right push is a positive lateral force (a positive
yaw rate) and a left push a negative one. Only points with ``range <= R_d`` and
``|bearing| < pi/2`` (the front half-plane) count.

The term is lateral only: it cannot slow the vehicle. The autopilot form has a brake beside
it (:meth:`vfmav.guidance.Guidance._brake`): the nearest point in the corridor ahead,
``width_m`` wide (:func:`in_the_way`), caps the speed at the one from which the vehicle can
still stop ``stop_margin_m`` short of it (:func:`safe_speed`); when that cap falls to a crawl
the way is blocked, and :func:`picture` describes what the sensors saw, for the user.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Literal

import numpy as np
import numpy.typing as npt

from vfmav.types import ObstacleForce


@dataclass(frozen=True, slots=True)
class AvoidanceParams:
    """k_o: repulsion constant (1/s^2, >> k). d_saf_m: allowed clearance (m).
    range_m: detection radius R_d (m). width_m: the corridor ahead that must stay free (the
    vehicle's width and a margin, m); stop_margin_m: the free distance left when stopped (m).
    detour_max_m: see :func:`detour`."""

    k_o: float = 10.0
    d_saf_m: float = 5.0
    range_m: float = 200.0
    width_m: float = 1.5
    stop_margin_m: float = 1.0
    detour_max_m: float = 0.0
    """The detour (:func:`detour`) goes at most this far off the path; 0: no detour, the
    paper's term."""


SIDE_HYSTERESIS_RAD = math.radians(10.0)
"""Below this difference of the two angles of view neither side is the smaller (see the
module text)."""
Side = Literal["left", "right", "none"]


def repulsion(
    points: Sequence[tuple[float, float]],
    params: AvoidanceParams,
    previous: Side = "none",
    prefer: Side = "none",
) -> ObstacleForce:
    """Fo from the detected points (range_m, bearing_rad positive right); ``previous`` the
    side the last step passed on, ``prefer`` the side to take when neither is smaller.

    Points closer together than ``2 d_saf`` (consecutive in bearing) are one obstacle: the
    vehicle cannot pass between them. One obstacle gets the paper's term. With several, the
    nearest that asks for a push acts, together with those beside it (nearest points within
    ``d_saf`` of its range: their pushes add, so a gap between two of them is passed in its
    middle); one farther away acts once the nearer ones are cleared or passed."""
    half = math.pi / 2.0
    seen = sorted(
        ((rng, b) for rng, b in points if rng <= params.range_m and -half < b < half),
        key=lambda p: p[1],
    )
    if not seen:
        return ObstacleForce("none", 0.0, 0.0, math.inf, 0.0, 0.0)
    groups = _obstacles(seen, 2.0 * params.d_saf_m)
    if len(groups) == 1:
        return _repulsion(groups[0], params, previous, prefer)
    forces = sorted(
        (_repulsion(g, params, previous, prefer) for g in groups), key=lambda f: f.nearest_m
    )
    nearest = forces[0].nearest_m
    pushing = [f for f in forces if f.push_m > 0.0]
    if not pushing:
        left = max(f.theta_left_rad for f in forces)
        right = min(f.theta_right_rad for f in forces)
        return ObstacleForce(forces[0].side, 0.0, 0.0, nearest, left, right)
    first = pushing[0]
    acting = [f for f in pushing if f.nearest_m <= first.nearest_m + params.d_saf_m]
    lateral = sum(f.lateral_force for f in acting)
    side: Side = first.side if lateral == 0.0 else "right" if lateral > 0.0 else "left"
    return ObstacleForce(
        side,
        abs(lateral) / params.k_o,
        lateral,
        nearest,
        max(f.theta_left_rad for f in acting),
        min(f.theta_right_rad for f in acting),
    )


def _obstacles(seen: list[tuple[float, float]], gap_m: float) -> list[list[tuple[float, float]]]:
    """Points sorted by bearing, split where two consecutive ones are ``gap_m`` or more apart."""
    groups = [[seen[0]]]
    for prev, cur in itertools.pairwise(seen):
        r0, b0 = prev
        r1, b1 = cur
        apart = math.sqrt(max(r0 * r0 + r1 * r1 - 2.0 * r0 * r1 * math.cos(b1 - b0), 0.0))
        if apart >= gap_m:
            groups.append([cur])
        else:
            groups[-1].append(cur)
    return groups


def _repulsion(
    points: Sequence[tuple[float, float]], params: AvoidanceParams, previous: Side, prefer: Side
) -> ObstacleForce:
    """The paper's term for one obstacle (points in range and ahead)."""
    left: tuple[float, float] | None = None  # (d, theta) with the largest theta (leftmost)
    right: tuple[float, float] | None = None
    nearest = math.inf
    for rng, bearing in points:
        theta = -bearing
        nearest = min(nearest, rng)
        if left is None or theta > left[1]:
            left = (rng, theta)
        if right is None or theta < right[1]:
            right = (rng, theta)
    assert left is not None and right is not None
    d_ol, th_ol = left
    d_or, th_or = right
    asymmetry = th_or + th_ol
    if abs(asymmetry) >= SIDE_HYSTERESIS_RAD:
        go_right = asymmetry > 0.0
    elif previous != "none":
        go_right = previous == "right"
    elif prefer != "none":
        go_right = prefer == "right"
    else:
        go_right = asymmetry > 0.0
    if go_right:
        push = 2.0 * params.d_saf_m - d_or * th_or
        side: Side = "right"
        sign = 1.0
    else:
        push = 2.0 * params.d_saf_m + d_ol * th_ol
        side = "left"
        sign = -1.0
    if push <= 0.0:
        return ObstacleForce(side, 0.0, 0.0, nearest, th_ol, th_or)
    return ObstacleForce(side, push, sign * params.k_o * push, nearest, th_ol, th_or)


def detour(
    lateral_m: npt.ArrayLike,
    clearance_m: float,
    max_m: float,
    side: Side = "none",
) -> tuple[float, Side]:
    """The line to follow beside the path so that every point keeps ``clearance_m`` from it:
    the detour's offset from the path (m, positive right) and the side it passes on.

    ``lateral_m`` are the points' offsets from the path (positive right), of those ahead of
    the vehicle and beside it. Each point closes the band of lines within ``clearance_m`` of
    it; where the path itself is closed, the detour is the nearest open line on ``side``
    (kept from the steps before), or, at first sight, on the side whose open line is nearer
    (when both are as near, the side away from the points' mean). It goes at most ``max_m``
    off the path: an obstacle wider than that (a wall) is met on that line, where the brake
    stops the vehicle before it. Offset 0 and side "none" when the path is open."""
    lat = np.sort(np.asarray(lateral_m, float))
    if lat.size == 0:
        return 0.0, "none"
    reach = np.maximum.accumulate(lat + clearance_m)  # the run's upper end so far
    starts = np.flatnonzero(np.concatenate(([True], lat[1:] - clearance_m > reach[:-1])))
    # the run that closes the path, if one does: the last run starting below 0
    i = int(np.searchsorted(lat[starts] - clearance_m, 0.0, side="left")) - 1
    if i < 0:
        return 0.0, "none"
    end = starts[i + 1] - 1 if i + 1 < len(starts) else len(lat) - 1
    lo, hi = float(lat[starts[i]] - clearance_m), float(reach[end])
    if not hi > 0.0:
        return 0.0, "none"
    if side == "none":
        if abs(-lo - hi) > 1e-9:
            side = "left" if -lo < hi else "right"
        else:
            side = "left" if float(lat.mean()) >= 0.0 else "right"
    offset = max(lo, -max_m) if side == "left" else min(hi, max_m)
    return offset, side


def safe_speed(free_m: float, decel_m_s2: float, lag_s: float, margin_m: float) -> float:
    """The fastest a vehicle may go with the way free for ``free_m`` ahead and still stop
    ``margin_m`` short of what is there: the speed loop's lag ``lag_s`` at that speed, then
    braking at ``decel_m_s2`` (``margin + v lag + v^2 / (2 decel) = free``). 0 when the
    margin is already used; unbounded for an unbounded deceleration and no lag."""
    room = free_m - margin_m
    if room <= 0.0:
        return 0.0
    if not (decel_m_s2 > 0.0 and math.isfinite(decel_m_s2)):
        return room / lag_s if lag_s > 0.0 else math.inf
    return decel_m_s2 * (-lag_s + math.sqrt(lag_s * lag_s + 2.0 * room / decel_m_s2))


def in_the_way(
    points: Sequence[tuple[float, float]], width_m: float, distance_m: float
) -> tuple[float, float] | None:
    """The nearest point (range_m, bearing_rad) in the corridor ahead: within ``width_m / 2``
    of the line along the heading and at most ``distance_m`` ahead; None when it is free."""
    half = width_m / 2.0
    best: tuple[float, float] | None = None
    for rng, bearing in points:
        ahead = rng * math.cos(bearing)
        inside = 0.0 <= ahead <= distance_m and abs(rng * math.sin(bearing)) <= half
        if inside and (best is None or rng < best[0]):
            best = (rng, bearing)
    return best


PICTURE_SECTORS_DEG = (-135, -90, -45, 0, 45, 90, 135, 180)
"""The sectors :func:`picture` describes (centre bearings, 45 degrees wide, positive right)."""


def picture(points: Sequence[tuple[float, float]]) -> str:
    """What the sensors see, for a person: the nearest range in each 45-degree sector, from
    behind on the left (-135) round to behind (180), ``-`` where nothing is seen."""
    nearest = dict.fromkeys(PICTURE_SECTORS_DEG, math.inf)
    for rng, bearing in points:
        centre = 45 * round(math.degrees(math.remainder(bearing, 2.0 * math.pi)) / 45.0)
        centre = 180 if centre == -180 else centre
        nearest[centre] = min(nearest[centre], rng)
    return ", ".join(
        f"{c:+d} deg {r:.1f} m" if math.isfinite(r) else f"{c:+d} deg -" for c, r in nearest.items()
    )
