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
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Literal

from vfmav.types import ObstacleForce


@dataclass(frozen=True, slots=True)
class AvoidanceParams:
    """k_o: repulsion constant (1/s^2, >> k). d_saf_m: allowed clearance (m).
    range_m: detection radius R_d (m)."""

    k_o: float = 10.0
    d_saf_m: float = 5.0
    range_m: float = 200.0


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
    side the last step passed on, ``prefer`` the side to take when neither is smaller."""
    half = math.pi / 2.0
    left: tuple[float, float] | None = None  # (d, theta) with the largest theta (leftmost)
    right: tuple[float, float] | None = None
    nearest = math.inf
    for rng, bearing in points:
        if not (rng <= params.range_m and -half < bearing < half):
            continue
        theta = -bearing
        nearest = min(nearest, rng)
        if left is None or theta > left[1]:
            left = (rng, theta)
        if right is None or theta < right[1]:
            right = (rng, theta)
    if left is None or right is None:
        return ObstacleForce("none", 0.0, 0.0, math.inf, 0.0, 0.0)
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
