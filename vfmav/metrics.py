"""Error metrics of a run, with one definition each (shared by ``sim`` and ``demo``).

* tracking error = |p - p_ref| (trajectory: p_ref(t); path: the closest point);
* cross-track = distance to the nearest point of the whole reference curve;
* overshoot_m: e = p_ref - p written in the reference's frame (along, cross); for each
  component that starts non-zero (|e| > :data:`START_EPS_M`), the largest value of the
  opposite sign it later reaches; the larger of the two, 0 if none;
* settling_time_s: the first time after which the tracking error stays under
  :data:`SETTLE_M` (None if never);
* min_obstacle_clearance_m: least distance to any obstacle boundary (None without obstacles);
* collisions: entries into an obstacle (clearance going from >= 0 to < 0);
* saturated_fraction: share of steps in which a vehicle limit bound the command;
* mean_speed_m_s: the mean forward speed;
* on_track (see :func:`on_track`): whether the run ended on its reference, judged against
  the mission's ``service.tolerance_m``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
import numpy.typing as npt

from vfmav.reference import Path

FloatArray = npt.NDArray[np.float64]
SETTLE_M = 1.0
START_EPS_M = 1e-3


@dataclass(frozen=True)
class Series:
    """The time series the metrics need (NED, SI)."""

    t: FloatArray
    x: FloatArray
    y: FloatArray
    ref_x: FloatArray
    ref_y: FloatArray
    ref_heading: FloatArray
    clearance: FloatArray | None
    saturated: npt.NDArray[np.bool_]
    speed: FloatArray | None = None
    avoiding: npt.NDArray[np.bool_] | None = None
    """Steps in which the obstacle force pushed the vehicle off its reference (on purpose)."""


def overshoot(ex_along: FloatArray, ex_cross: FloatArray) -> float:
    worst = 0.0
    for comp in (ex_along, ex_cross):
        if len(comp) == 0 or abs(comp[0]) <= START_EPS_M:
            continue
        opposite = -math.copysign(1.0, float(comp[0])) * comp
        worst = max(worst, float(np.max(opposite)))
    return max(worst, 0.0)


def on_track(
    t: FloatArray,
    err: FloatArray,
    cross_track: FloatArray,
    tolerance_m: float,
    avoiding: npt.NDArray[np.bool_] | None = None,
) -> dict[str, Any]:
    """The honest outcome of a run. The vehicle *acquires* its reference the first time the
    tracking error is within ``tolerance_m`` (at once for a run that starts on it); the run
    is on track when it acquired it, ends within the tolerance, and the cross-track RMS from
    acquisition on is within it too. A swerve round an obstacle is the law working, not the
    track lost: from each step in which the obstacle force pushes (``avoiding``) until the
    tracking error is back within the tolerance, steps are left out of that RMS (a vehicle
    that never gets back ends off track anyway)."""
    n = len(t)
    keep = np.zeros(n, dtype=bool)
    tracking = False
    acquired: float | None = None
    for i in range(n):
        if avoiding is not None and avoiding[i]:
            tracking = False
        elif not tracking and err[i] <= tolerance_m:
            tracking = True
            if acquired is None:
                acquired = float(t[i])
        keep[i] = tracking
    if acquired is None:
        return {"on_track": False, "acquired_s": None, "rms_cross_track_acquired_m": None}
    xt = cross_track[keep]
    rms = float(np.sqrt(np.mean(xt * xt))) if len(xt) else 0.0
    ok = bool(err[-1] <= tolerance_m and rms <= tolerance_m)
    return {"on_track": ok, "acquired_s": acquired, "rms_cross_track_acquired_m": rms}


def compute(series: Series, path: Path, tolerance_m: float = SETTLE_M) -> dict[str, Any]:
    s = series
    ex, ey = s.ref_x - s.x, s.ref_y - s.y
    c, sn = np.cos(s.ref_heading), np.sin(s.ref_heading)
    along = ex * c + ey * sn
    cross = -ex * sn + ey * c
    err = np.hypot(ex, ey)
    xt = path.distances(s.x, s.y)
    above = np.nonzero(err >= SETTLE_M)[0]
    if len(above) == 0:
        settling: float | None = float(s.t[0])
    elif above[-1] == len(err) - 1:
        settling = None
    else:
        settling = float(s.t[above[-1] + 1])
    clearance: float | None = None
    collisions = 0
    if s.clearance is not None and len(s.clearance):
        clearance = float(np.min(s.clearance))
        inside = s.clearance < 0.0
        collisions = int(inside[0]) + int(np.count_nonzero(inside[1:] & ~inside[:-1]))
    return {
        "duration_s": float(s.t[-1] - s.t[0]) if len(s.t) else 0.0,
        "max_cross_track_m": float(np.max(xt)),
        "rms_cross_track_m": float(np.sqrt(np.mean(xt * xt))),
        "max_tracking_error_m": float(np.max(err)),
        "final_tracking_error_m": float(err[-1]),
        "overshoot_m": overshoot(along, cross),
        "settling_time_s": settling,
        "min_obstacle_clearance_m": clearance,
        "collisions": collisions,
        "saturated_fraction": float(np.mean(s.saturated)) if len(s.saturated) else 0.0,
        "mean_speed_m_s": float(np.mean(s.speed)) if s.speed is not None else None,
        "tolerance_m": tolerance_m,
        **on_track(s.t, err, xt, tolerance_m, s.avoiding),
    }
