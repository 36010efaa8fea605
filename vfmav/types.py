"""The types the core shares: the vehicle's state, the reference point, the limits and the
command the law makes. A leaf module (it imports nothing of vfmav): law, reference, model,
guidance and the service all speak these.

One frame for all of them: local NED (x north, y east, metres), headings clockwise from north
(rad), yaw rate positive turning right (rad/s), speeds in m/s; SI units throughout.

The per-step values (state, reference point, command, obstacle force) are values: nothing
changes one once made (``dataclasses.replace`` makes another). They are plain slotted
dataclasses, not ``frozen=True`` ones, because a frozen dataclass sets each field through
``object.__setattr__``: about three times the cost of making one (0.75 against 0.23 us for six
fields, Python 3.11), and a pose makes a dozen such values between the service and the SITL.
The same holds for the model's states, the closest point, the guidance step and the pose.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Literal


@dataclass(slots=True)
class ObstacleForce:
    """The repulsion of one step: which side, how far the push, the lateral force (NED)."""

    side: Literal["left", "right", "none"]
    push_m: float
    lateral_force: float
    nearest_m: float
    theta_left_rad: float
    theta_right_rad: float


@dataclass(slots=True)
class VehicleState:
    """Where the vehicle is: NED position (m), heading (rad), forward speed (m/s).

    ``course_rad`` and ``ground_speed_m_s`` are the direction and size of the measured
    velocity, when there is one; the paper's form ignores them (see
    :func:`vfmav.guidance.Guidance.step` for how the autopilot form uses them).
    """

    x_m: float
    y_m: float
    heading_rad: float
    speed_m_s: float
    course_rad: float | None = None
    ground_speed_m_s: float | None = None


@dataclass(slots=True)
class ReferencePoint:
    """The reference point P with its heading, speed, yaw rate and speed rate."""

    x_m: float
    y_m: float
    heading_rad: float
    speed_m_s: float
    yaw_rate_rad_s: float
    accel_m_s2: float = 0.0


@dataclass(frozen=True, slots=True)
class Saturation:
    """Which limits bound the command in one step."""

    speed_low: bool = False
    speed_high: bool = False
    accel: bool = False
    yaw_rate: bool = False

    @property
    def any(self) -> bool:
        return self.speed_low or self.speed_high or self.accel or self.yaw_rate


NO_SATURATION = Saturation()


Steering = Literal["unicycle", "skid", "ackermann"]

PIVOT_SPEED_M_S = 0.3
"""Below this forward speed a skid-steered vehicle is pivoting: its yaw rate is bounded by
``Limits.pivot_yaw_rate_max_rad_s`` (the tracks scrub; ArduPilot's skid rover turns at most
ATC_STR_RAT_MAX where it stands)."""


@dataclass(frozen=True, slots=True)
class Limits:
    """Vehicle limits, applied once to every command. Infinite = no limit.

    ``steering`` says how the vehicle turns: ``unicycle`` (the paper's: any yaw rate at any
    speed, up to ``yaw_rate_max_rad_s``), ``skid`` (pivots: below :data:`PIVOT_SPEED_M_S` at
    most ``pivot_yaw_rate_max_rad_s``) or ``ackermann`` (steered wheels: ``|omega| <= |v| /
    turn_radius_min_m``, no turn at rest). For every kind ``|omega| <= lateral_accel_max_m_s2
    / |v|`` as well: :meth:`yaw_rate_bound`.
    """

    speed_min_m_s: float = 0.0
    speed_max_m_s: float = math.inf
    yaw_rate_max_rad_s: float = math.inf
    accel_max_m_s2: float = math.inf
    steering: Steering = "unicycle"
    turn_radius_min_m: float = 0.0
    lateral_accel_max_m_s2: float = math.inf
    pivot_yaw_rate_max_rad_s: float = math.inf

    @property
    def can_pivot(self) -> bool:
        """Whether the vehicle can turn without moving."""
        return self.steering != "ackermann" or self.turn_radius_min_m <= 0.0

    @property
    def speed_bound(self) -> bool:
        """Whether the yaw-rate bound depends on the speed at all."""
        return self.steering != "unicycle" or not math.isinf(self.lateral_accel_max_m_s2)

    def yaw_rate_bound(self, speed_m_s: float) -> float:
        """The largest |yaw rate| the vehicle can turn at forward speed ``speed_m_s``."""
        w = self.yaw_rate_max_rad_s
        v = abs(speed_m_s)
        if v > 0.0 and self.lateral_accel_max_m_s2 < w * v:
            w = self.lateral_accel_max_m_s2 / v
        if self.steering == "ackermann" and self.turn_radius_min_m > 0.0:
            w = min(w, v / self.turn_radius_min_m)
        elif self.steering == "skid" and v < PIVOT_SPEED_M_S:
            w = min(w, self.pivot_yaw_rate_max_rad_s)
        return w

    def apply(
        self, speed_m_s: float, yaw_rate_rad_s: float, previous_speed_m_s: float, dt_s: float
    ) -> tuple[float, float, Saturation]:
        """Clamp a raw command; return (speed, yaw rate, what bound). The yaw rate is
        bounded at the commanded speed (:meth:`yaw_rate_bound`).

        The acceleration limit bounds the change from ``previous_speed_m_s``, the last speed
        commanded (or the measured speed when there is none): a slew limit on the setpoint.
        """
        v = speed_m_s
        accel = False
        dv_max = self.accel_max_m_s2 * dt_s
        if v > previous_speed_m_s + dv_max:
            v, accel = previous_speed_m_s + dv_max, True
        elif v < previous_speed_m_s - dv_max:
            v, accel = previous_speed_m_s - dv_max, True
        low = v < self.speed_min_m_s
        high = v > self.speed_max_m_s
        v = min(max(v, self.speed_min_m_s), self.speed_max_m_s)
        w_max = self.yaw_rate_bound(v) if self.speed_bound else self.yaw_rate_max_rad_s
        sat_w = abs(yaw_rate_rad_s) > w_max
        w = max(-w_max, min(w_max, yaw_rate_rad_s))
        if not (low or high or accel or sat_w):
            return v, w, NO_SATURATION
        return v, w, Saturation(low, high, accel and not (low or high), sat_w)


@dataclass(slots=True)
class Command:
    """What to send (speed, yaw rate) and how it was made."""

    speed_m_s: float
    yaw_rate_rad_s: float
    raw_speed_m_s: float
    raw_yaw_rate_rad_s: float
    saturation: Saturation
    spring: tuple[float, float] = (0.0, 0.0)
    drag: tuple[float, float] = (0.0, 0.0)
    centripetal: tuple[float, float] = (0.0, 0.0)
    force_forward: float = 0.0
    force_lateral: float = 0.0
    obstacle: ObstacleForce | None = None
    extra: dict[str, float] = field(default_factory=dict)
    speed_state_m_s: float | None = None
    """The autopilot form's internal speed state after this step (None in the paper form)."""
    creep_side: float = 0.0
    """+1 / -1: the step crept turning right / left (:func:`vfmav.law.creep`); 0: it did not."""

    @property
    def saturated(self) -> bool:
        return self.saturation.any
