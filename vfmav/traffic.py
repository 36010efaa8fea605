"""Traffic: other vehicles and moving obstacles, and the velocity-aware repulsion that keeps
a vehicle clear of them. Pure: no clock, no I/O.

The paper's obstacle term (:mod:`vfmav.obstacle`) pushes away from where an obstacle is now.
Something that moves is avoided where it will be: for each :class:`Track` (NED position and
velocity at a time) the relative position ``r = p_j - p`` and velocity ``u = v_j - v`` give
the time of closest approach ``tau = clamp(-(r . u) / |u|^2, 0, horizon)`` and the miss vector
``m = r + u tau`` (where the other will be, seen from the vehicle, when they are closest). With
``D = d_saf`` the least separation and ``d = |m| - radius`` the predicted clearance:

* approaching (``r . u < 0``): push ``2 D - d`` metres, weighted by ``1 - tau / horizon`` (a
  conflict far ahead in time pushes gently, one about to happen fully);
* moving apart: push ``D - (|r| - radius)`` only while closer than ``D`` now.

The force is ``k_o * push * w`` along ``-m`` (away from where the other will be), so it steers
round the conflict and slows the vehicle when the other will be ahead of it. A vehicle that is
standing still gets the static form: ``m = r``, push ``2 D - d``. When the miss is (nearly)
dead ahead, ``m``'s part across the heading is ambiguous: the side is chosen once per track
and kept (:class:`TrafficSides`), toward the side the miss already leans to, or to the right
(starboard, the rule of the road for vessels meeting head on) when it leans to neither; two
vehicles meeting head on both keep right and pass port to port. A kept side is left only when
the miss leans clearly the other way (:data:`FLIP_SHARE`): the other is going to that side.

Frame: NED (:mod:`vfmav`); a force is ``(north, east)`` in m/s^2 on a unit mass, as the
law's other forces.
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from dataclasses import dataclass, field

SIDE_EPS_SHARE = 0.2
"""A miss whose part across the heading is under this share of ``D`` leans to no side."""
FLIP_SHARE = 0.5
"""A kept side gives way to the other once the miss leans that way by this share of ``D``
(the other clearly goes to that side: passing it there would cross its way) ..."""
FLIP_HOLD_S = 0.5
"""... and, for an obstacle tracked from the sensors, has done so for this long without a
break (its velocity, from a coarse scan, swings the predicted miss by metres for a fraction
of a second; a vehicle's own velocity, heard by radio, does not)."""
SIDE_MEMORY_S = 3.0
"""A track's side is forgotten this long after it last pushed."""


@dataclass(frozen=True, slots=True)
class Track:
    """Another vehicle (``key`` ``"vehicle N"``, N its system id) or a moving obstacle
    (``"obstacle N"``): its position (NED, m) at ``t_s`` (the observer's mission or autopilot
    time, as the caller keeps it), its velocity (m/s) and its extent beyond the point
    (``radius_m``: a vehicle's body; 0 for a point on a sensed surface)."""

    key: str
    t_s: float
    x_m: float
    y_m: float
    vn_m_s: float
    ve_m_s: float
    radius_m: float = 0.0

    @property
    def sensed(self) -> bool:
        """Tracked from this vehicle's sensors (its velocity an estimate from scans), not heard."""
        return self.key.startswith("obstacle")

    def at(self, t_s: float) -> Track:
        """Where it will be at ``t_s`` at its present velocity."""
        dt = t_s - self.t_s
        return Track(
            self.key,
            t_s,
            self.x_m + self.vn_m_s * dt,
            self.y_m + self.ve_m_s * dt,
            self.vn_m_s,
            self.ve_m_s,
            self.radius_m,
        )


@dataclass(frozen=True, slots=True)
class TrafficParams:
    """k_o: the repulsion constant (the paper's, 1/s^2); d_saf_m: the least separation D
    (clearance beyond the other's radius, m); horizon_s: how far ahead in time a closest
    approach counts; range_m: tracks farther than this are ignored."""

    k_o: float = 10.0
    d_saf_m: float = 5.0
    horizon_s: float = 6.0
    range_m: float = 50.0


@dataclass(frozen=True, slots=True)
class TrafficForce:
    """The summed force (NED, m/s^2), the least present clearance to any track (m, inf with
    none), and the track pushing hardest with its predicted clearance and time to it."""

    north: float = 0.0
    east: float = 0.0
    nearest_m: float = math.inf
    key: str = ""
    closest_m: float = math.inf
    t_closest_s: float = math.inf

    @property
    def any(self) -> bool:
        return self.north != 0.0 or self.east != 0.0


NO_TRAFFIC = TrafficForce()


@dataclass
class TrafficSides:
    """The side (+1 right, -1 left of the heading) each track is being passed on, and when
    it last pushed."""

    side: dict[str, float] = field(default_factory=dict)
    last_t: dict[str, float] = field(default_factory=dict)
    against_since: dict[str, float] = field(default_factory=dict)
    """Since when the miss has leaned clearly against the kept side, without a break."""

    def choose(self, key: str, t_s: float, lean: float, flip: bool, hold_s: float = 0.0) -> float:
        """The kept side of ``key``; at first push, ``lean`` decides (its sign; 0 = right),
        and later ``lean`` against the kept side when ``flip`` (it leans that way clearly) for
        ``hold_s`` without a break."""
        kept = self.side.get(key)
        fresh = kept is None or t_s - self.last_t.get(key, t_s) > SIDE_MEMORY_S
        side = 1.0 if lean >= 0.0 else -1.0
        if kept is not None and not fresh:
            if flip and lean * kept < 0.0:  # against the kept side: for how long?
                since = self.against_since.setdefault(key, t_s)
                if t_s - since < hold_s:
                    side = kept
            else:
                self.against_since.pop(key, None)
                side = kept
        if side != kept:
            self.against_since.pop(key, None)
        self.side[key] = side
        self.last_t[key] = t_s
        return side

    def forget(self, t_s: float) -> None:
        for key in [k for k, t in self.last_t.items() if t_s - t > SIDE_MEMORY_S]:
            del self.last_t[key]
            self.side.pop(key, None)
            self.against_since.pop(key, None)

    def reset(self) -> None:
        self.side.clear()
        self.last_t.clear()
        self.against_since.clear()


def repulsion(
    t_s: float,
    x_m: float,
    y_m: float,
    vn_m_s: float,
    ve_m_s: float,
    heading_rad: float,
    tracks: Iterable[Track],
    params: TrafficParams,
    sides: TrafficSides | None = None,
) -> TrafficForce:
    """The velocity-aware force on a vehicle at (x, y) moving at (vn, ve) with its nose at
    ``heading_rad``, from ``tracks`` brought to ``t_s`` (see the module text). ``sides``
    keeps each track's side between calls (None: chosen afresh every call)."""
    fx, fy = math.cos(heading_rad), math.sin(heading_rad)
    d_saf = params.d_saf_m
    eps = SIDE_EPS_SHARE * d_saf
    north = east = 0.0
    nearest = math.inf
    best = (0.0, "", math.inf, math.inf)  # (push, key, predicted clearance, time to it)
    for track in tracks:
        tr = track.at(t_s) if track.t_s != t_s else track
        rx, ry = tr.x_m - x_m, tr.y_m - y_m
        dist = math.hypot(rx, ry)
        if dist - tr.radius_m > params.range_m:
            continue
        now_clear = dist - tr.radius_m
        nearest = min(nearest, now_clear)
        ux, uy = tr.vn_m_s - vn_m_s, tr.ve_m_s - ve_m_s
        closing = rx * ux + ry * uy
        uu = ux * ux + uy * uy
        if closing < 0.0 and uu > 1e-9:
            tau = min(-closing / uu, params.horizon_s)
            mx, my = rx + ux * tau, ry + uy * tau
            clear = math.hypot(mx, my) - tr.radius_m
            push = (2.0 * d_saf - clear) * (1.0 - tau / params.horizon_s)
        else:
            tau, mx, my, clear = 0.0, rx, ry, now_clear
            push = d_saf - now_clear if uu > 1e-9 else 2.0 * d_saf - now_clear
        if push <= 0.0:
            continue
        # the miss in the body frame; its part across the heading on the track's kept side
        m_fwd = mx * fx + my * fy
        m_lat = -mx * fy + my * fx
        if sides is not None:
            lean = -m_lat if abs(m_lat) >= eps else 0.0  # miss on the left: pass right
            hold = FLIP_HOLD_S if tr.sensed else 0.0
            side = sides.choose(tr.key, t_s, lean, abs(m_lat) >= FLIP_SHARE * d_saf, hold)
            m_lat = -side * max(abs(m_lat), eps)
        elif abs(m_lat) < eps:
            m_lat = -eps  # pass it on the right
        norm = math.hypot(m_fwd, m_lat)
        f = params.k_o * push / norm
        f_fwd, f_lat = -m_fwd * f, -m_lat * f
        north += f_fwd * fx - f_lat * fy
        east += f_fwd * fy + f_lat * fx
        if push > best[0]:
            best = (push, tr.key, clear, tau)
    if sides is not None:
        sides.forget(t_s)
    if north == 0.0 and east == 0.0:
        return TrafficForce(nearest_m=nearest)
    return TrafficForce(north, east, nearest, best[1], best[2], best[3])
