"""The virtual force guidance law (paper eqs. 3-7 and 19), as a pure function.

Frame and signs follow :mod:`vfmav` (NED works unchanged: lateral = right, omega > 0 turns
right). The vehicle is treated as a unit mass pulled by

* the spring ``Ft = k (P - V)`` toward the reference point P,
* the drag ``Fd = -c (vV - vP)`` on the velocity relative to P,
* the centripetal force ``Fc`` (only while ``centripetal`` is on and omega_r != 0), either the
  paper's ``vT**2 / l`` toward the reference centre O, or (``feedforward:
  reference-acceleration``, an option beyond the paper) the reference's own acceleration
  ``v_r omega_r`` along its normal plus ``dv_r/dt`` along its tangent,
* the obstacle force ``Fo`` of eqs. 17-18 (see :mod:`vfmav.obstacle`), lateral only,
* beyond the paper, the velocity-aware force of other vehicles and moving obstacles
  (:mod:`vfmav.traffic`), added to the first three (zero without traffic).

The command is ``omega_cmd = (Fl + Fo) / v`` and, in the paper's form, ``v_cmd = v + dT Ff``.
In the ``autopilot`` form (the default; see :class:`VFGains`) the speed channel keeps its own
speed state ``v_c``, integrated by ``dT Ff`` and held within ``speed_band_m_s`` of the measured
speed and within the speed limits (so it cannot wind up against a cap or an acceleration the
vehicle cannot make), and sends ``v_c + speed_lead_s Ff``: a speed loop with lag tau reaches
the acceleration Ff when its setpoint leads by tau Ff. (The course over ground and the yaw
lead are the caller's: :mod:`vfmav.guidance`.) Two guards stand in for the singularities,
each with a stated fallback:

* ``v -> 0``: the division uses ``max(|v|, |F| dT, turn_speed_floor)`` instead of ``v``: below
  the speed the force itself would add in one period, the heading turns by at most about
  ``asin(Fl/|F|)`` per period toward the force (a vehicle stopped facing away from its
  reference turns toward it instead of being commanded an unbounded rate);
* ``omega_r -> 0`` (``r -> infinity``): below :data:`MIN_REF_YAW_RATE_RAD_S` the paper's Fc
  is zero, as eq. 4 says for omega_r = 0; a vehicle at the centre O (``l -> 0``) gets no Fc.

Vehicle limits are applied once, at the end, by :meth:`Limits.apply`, and reported.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Literal

from vfmav.geometry import arc
from vfmav.obstacle import AvoidanceParams, Side, repulsion
from vfmav.types import (
    NO_SATURATION,
    Command,
    Limits,
    ObstacleForce,
    ReferencePoint,
    Saturation,
    VehicleState,
)

MIN_REF_YAW_RATE_RAD_S = 1e-9
"""Below this |omega_r| the reference radius is taken as infinite (no centripetal force)."""
MIN_CENTRE_DISTANCE_M = 1e-6
"""Closer than this to the reference centre O the paper's Fc is undefined and taken as 0."""

Feedforward = Literal["paper", "reference-acceleration"]
Form = Literal["autopilot", "paper"]
__all__ = [
    "NO_SATURATION",
    "Command",
    "Limits",
    "ObstacleForce",
    "ReferencePoint",
    "Saturation",
    "VFGains",
    "VehicleState",
    "guide",
    "predict",
]


@dataclass(frozen=True, slots=True)
class VFGains:
    """Gains of the law.

    k: spring constant (1/s^2, > 0). c: drag coefficient (1/s, > 0); c >= 2 sqrt(k) gives no
    overshoot on a line. centripetal: use Fc. feedforward: which Fc. turn_speed_floor_m_s: the
    least speed the yaw-rate division uses (m/s, > 0). form: ``paper`` (v_cmd = v + dT Ff) or
    ``autopilot`` (the speed channel above, with speed_lead_s and speed_band_m_s).
    turn_time_s: in the autopilot form, the least time over which the force's lateral part is
    turned into heading at low speed (the ``|F| dT`` of the guard below becomes
    ``|F| max(dT, turn_time_s)``): a yaw-rate loop with dead time and slew cannot follow a
    command that asks for the whole heading error in one period, and the command then jumps
    toward its limits step after step.
    creep_speed_m_s: in the autopilot form, for a vehicle that cannot pivot
    (:attr:`Limits.can_pivot`), the forward speed sent when the force points away from the
    heading and the law would ask for less: the speed at which the vehicle can turn (see
    :func:`creep`). 0 = never creep.
    """

    k: float = 0.1
    c: float = 2.0 * math.sqrt(0.1)
    centripetal: bool = True
    feedforward: Feedforward = "paper"
    turn_speed_floor_m_s: float = 0.1
    form: Form = "paper"
    speed_lead_s: float = 0.0
    speed_band_m_s: float = 0.5
    turn_time_s: float = 0.0
    creep_speed_m_s: float = 1.0


def centripetal_force(
    state: VehicleState, ref: ReferencePoint, vx: float, vy: float, mode: Feedforward
) -> tuple[float, float]:
    """Fc in the world frame for vehicle velocity (vx, vy)."""
    w_r = ref.yaw_rate_rad_s
    if mode == "reference-acceleration":
        c, s = math.cos(ref.heading_rad), math.sin(ref.heading_rad)
        a_n = ref.speed_m_s * w_r
        a_t = ref.accel_m_s2
        return a_t * c - a_n * s, a_t * s + a_n * c
    if abs(w_r) < MIN_REF_YAW_RATE_RAD_S:
        return 0.0, 0.0
    r = ref.speed_m_s / abs(w_r)
    side = ref.heading_rad + math.copysign(math.pi / 2.0, w_r)
    ox = ref.x_m + r * math.cos(side)
    oy = ref.y_m + r * math.sin(side)
    dx, dy = ox - state.x_m, oy - state.y_m
    dist = math.hypot(dx, dy)
    if dist < MIN_CENTRE_DISTANCE_M:
        return 0.0, 0.0
    ux, uy = dx / dist, dy / dist
    v_t = -vx * uy + vy * ux  # velocity component normal to V->O
    magnitude = v_t * v_t / dist
    return magnitude * ux, magnitude * uy


CREEP_ANGLE_RAD = math.radians(30.0)
"""The force this far or more off the heading asks a vehicle that cannot pivot to creep."""
CREEP_MIN_OFFSET_M = 0.5
"""A force below the spring's pull at this offset (``k * 0.5 m``) never makes a vehicle creep
(a car stopped at the end of its path a few centimetres off it stays stopped)."""
BEHIND_RAD = math.radians(150.0)
"""A force this far or more off the heading is behind the vehicle: its lateral part is noise,
so a creeping vehicle keeps turning the way it turned before (no flipping between sides)."""


CREEP_MAX_S = 10.0
"""A vehicle still creeping after this long has not turned toward its force (a vehicle that
ignores the yaw-rate channel, or a trap): it is stopped instead (:func:`stop`), until the
force comes within :data:`CREEP_ANGLE_RAD` of its heading. At 1 m/s that bounds the creep to
10 m; a car at its least radius turns round in about 3 s of it."""


def stop(cmd: Command, limits: Limits, previous_speed_m_s: float, dt_s: float) -> Command:
    """``cmd`` replaced by a stop (speed and yaw rate 0, through the limits), marked
    ``extra["creep_stopped"]``."""
    speed, yaw_rate, sat = limits.apply(0.0, 0.0, previous_speed_m_s, dt_s)
    return dataclasses.replace(
        cmd,
        speed_m_s=speed,
        yaw_rate_rad_s=yaw_rate,
        raw_speed_m_s=0.0,
        raw_yaw_rate_rad_s=0.0,
        saturation=sat,
        extra={**cmd.extra, "creep_stopped": 1.0},
    )


def brake(cmd: Command) -> Command:
    """``cmd`` replaced by a stop sent at once (speed and yaw rate 0, not slewed by the
    acceleration limit: the autopilot brakes as hard as it is set to), marked
    ``extra["blocked"]``: the way ahead is blocked (:func:`vfmav.obstacle.in_the_way`)."""
    return dataclasses.replace(
        cmd,
        speed_m_s=0.0,
        yaw_rate_rad_s=0.0,
        raw_speed_m_s=0.0,
        raw_yaw_rate_rad_s=0.0,
        saturation=NO_SATURATION,
        extra={**cmd.extra, "blocked": 1.0},
    )


def creep(
    raw_v: float,
    raw_w: float,
    f_fwd: float,
    f_lat: float,
    gains: VFGains,
    limits: Limits,
    side: float,
) -> tuple[float, float, float]:
    """A vehicle that cannot turn where it stands, asked to turn toward a force well off its
    heading (more than :data:`CREEP_ANGLE_RAD`) at less than ``gains.creep_speed_m_s``: send
    that speed instead (within the speed limits), and with the force beside or behind the
    vehicle (more than 90 degrees off) turn at full lock toward it, on the side it turned
    before when the force is behind (:data:`BEHIND_RAD`). Returns (speed, yaw rate, side);
    side 0 = not creeping."""
    off = math.atan2(f_lat, f_fwd)
    if (
        gains.creep_speed_m_s <= 0.0
        or limits.can_pivot
        or raw_v >= gains.creep_speed_m_s
        or abs(off) < CREEP_ANGLE_RAD
        or math.hypot(f_fwd, f_lat) < gains.k * CREEP_MIN_OFFSET_M
    ):
        return raw_v, raw_w, 0.0
    v = min(gains.creep_speed_m_s, limits.speed_max_m_s)
    turn = math.copysign(1.0, f_lat) if f_lat != 0.0 else (side or 1.0)
    if abs(off) >= BEHIND_RAD and side != 0.0:
        turn = side
    if abs(off) > math.pi / 2.0:
        return v, turn * limits.yaw_rate_bound(v), turn
    return v, raw_w, turn


def predict(state: VehicleState, yaw_rate_rad_s: float, ahead_s: float) -> VehicleState:
    """Where the vehicle will be ``ahead_s`` from now holding its speed and ``yaw_rate_rad_s``
    (along the arc they describe)."""
    v = state.speed_m_s
    x, y, psi = arc(state.x_m, state.y_m, state.heading_rad, v, yaw_rate_rad_s, ahead_s)
    return VehicleState(x, y, psi, v)


def guide(
    state: VehicleState,
    ref: ReferencePoint,
    gains: VFGains,
    dt_s: float,
    limits: Limits,
    obstacle_points: Sequence[tuple[float, float]] = (),
    avoidance: AvoidanceParams | None = None,
    previous_speed_m_s: float | None = None,
    speed_state_m_s: float | None = None,
    creep_side: float = 0.0,
    obstacle_side: Side = "none",
    traffic: tuple[float, float] = (0.0, 0.0),
) -> Command:
    """One step of the law: forces, raw command, then limits (once).

    ``previous_speed_m_s`` is the last speed commanded, for the acceleration limit;
    ``speed_state_m_s`` the autopilot form's speed state from the last step (None: start
    from the measured speed); ``creep_side`` the side (+1 right, -1 left, 0 none) the last
    step's creep turned to (:func:`creep`); ``obstacle_side`` the side the last step passed
    an obstacle on (:func:`vfmav.obstacle.repulsion` keeps it while neither side is smaller,
    and at first sight takes the side the rest of the force points to); ``traffic`` the
    velocity-aware force of other vehicles and moving obstacles (NED, :mod:`vfmav.traffic`),
    added to the spring, drag and centripetal forces.
    """
    psi = state.heading_rad
    fx, fy = math.cos(psi), math.sin(psi)
    v = state.speed_m_s
    course = psi if state.course_rad is None or gains.form == "paper" else state.course_rad
    vx, vy = v * math.cos(course), v * math.sin(course)
    ref_c, ref_s = math.cos(ref.heading_rad), math.sin(ref.heading_rad)

    k, c = gains.k, gains.c
    ft = (k * (ref.x_m - state.x_m), k * (ref.y_m - state.y_m))
    fd = (-c * (vx - ref.speed_m_s * ref_c), -c * (vy - ref.speed_m_s * ref_s))
    fc = (
        centripetal_force(state, ref, vx, vy, gains.feedforward)
        if gains.centripetal
        else (0.0, 0.0)
    )
    total_x = ft[0] + fd[0] + fc[0] + traffic[0]
    total_y = ft[1] + fd[1] + fc[1] + traffic[1]
    f_fwd = total_x * fx + total_y * fy
    f_lat = -total_x * fy + total_y * fx

    obstacle: ObstacleForce | None = None
    f_obs = 0.0
    if avoidance is not None and obstacle_points:
        prefer: Side = "right" if f_lat > 0.0 else "left" if f_lat < 0.0 else "none"
        obstacle = repulsion(obstacle_points, avoidance, obstacle_side, prefer)
        f_obs = obstacle.lateral_force

    turn_time = dt_s if gains.form == "paper" else max(dt_s, gains.turn_time_s)
    divisor = max(abs(v), math.hypot(total_x, total_y) * turn_time, gains.turn_speed_floor_m_s)
    v_state: float | None = None
    if gains.form == "paper":
        raw_v = v + dt_s * f_fwd
    else:
        base = v if speed_state_m_s is None else speed_state_m_s
        band = gains.speed_band_m_s
        v_state = min(max(base + dt_s * f_fwd, v - band), v + band)
        v_state = min(max(v_state, limits.speed_min_m_s), limits.speed_max_m_s)
        raw_v = v_state + gains.speed_lead_s * f_fwd
    # reversing flips the turn; a speed within the floor (noise about a standstill) does not
    backwards = v < -gains.turn_speed_floor_m_s
    raw_w = (-1.0 if backwards else 1.0) * (f_lat + f_obs) / divisor
    side = 0.0
    if gains.form != "paper" and not limits.can_pivot:
        raw_v, raw_w, side = creep(raw_v, raw_w, f_fwd, f_lat + f_obs, gains, limits, creep_side)
    prev = v if previous_speed_m_s is None else previous_speed_m_s
    speed, yaw_rate, sat = limits.apply(raw_v, raw_w, prev, dt_s)
    return Command(
        speed,
        yaw_rate,
        raw_v,
        raw_w,
        sat,
        ft,
        fd,
        fc,
        f_fwd,
        f_lat,
        obstacle,
        speed_state_m_s=v_state,
        creep_side=side,
    )
