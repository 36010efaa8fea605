"""Autopilot profiles: how each autopilot names its modes, wants to be streamed to, says
what it allows (its parameters), and which setpoint form it honours.

Two setpoint forms, both SET_POSITION_TARGET_LOCAL_NED in MAV_FRAME_BODY_NED:

* ``yaw-rate`` (ArduPilot Rover, and the built-in SITL's ArduPilot personality): vx = the
  forward speed, vy = vz = 0, yaw_rate = the law's yaw rate (type_mask 1479). Rover's GUIDED
  steers to the yaw rate and drives the speed.
* ``bearing`` (PX4's rovers): PX4's OFFBOARD velocity mode ignores yaw_rate. Its
  mavlink receiver rotates the body-frame velocity by its current yaw; its rover module
  (``AckermannOffboardMode``) makes ``|v|`` the speed setpoint and ``atan2(v_east, v_north)``
  the yaw setpoint; its attitude loop (``AckermannAttControl``) turns the yaw error e into a
  yaw-rate setpoint ``RO_YAW_P * e``. So the law's yaw rate omega becomes a velocity of the
  law's speed rotated by ``omega * horizon`` from the nose, with
  ``horizon = 1 / RO_YAW_P + period / 2``: the first term makes PX4's loop ask for exactly
  omega; the second makes up for the vehicle turning on by ``omega * period`` before the next
  setpoint replaces the held one (the mean yaw error over a period is ``delta - omega period / 2``).
  The velocity never shrinks below :data:`BEARING_MIN_SPEED_M_S`, because a zero velocity has
  no bearing and PX4 would steer toward north.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Literal

from vfmav.mavlink import codec as mc

SetpointForm = Literal["yaw-rate", "bearing"]
STANDARD_GRAVITY_M_S2 = 9.80665
BEARING_MIN_SPEED_M_S = 0.01
"""The least velocity the bearing form sends: below every rover's speed threshold
(PX4's RO_SPEED_TH is 0.1 m/s), enough to carry a bearing."""
BEARING_MAX_OFFSET_RAD = 1.0
"""The bearing form never points the velocity further than this from the nose (a larger
offset would ask PX4 for a turn its P loop then saturates anyway)."""
PX4_DEFAULT_YAW_P = 5.0
"""RO_YAW_P of PX4's rover airframes (used when the parameter cannot be read)."""
ARDUPILOT_SKID_FUNCTIONS = (73, 74)
"""SERVOn_FUNCTION ThrottleLeft / ThrottleRight: ArduPilot Rover is skid-steered."""
ARDUPILOT_SERVOS = tuple(f"SERVO{i}_FUNCTION" for i in range(1, 9))
AVOID_ENABLE_BITS = 1 | 2 | 4
"""AVOID_ENABLE's fence (1), proximity (2) and beacon-fence (4) bits: Rover's simple
avoidance, which acts in GUIDED on speed and yaw-rate setpoints too."""
CAR_STANDSTILL_M_S = 0.2
"""Below this measured speed a car is taken to stand still (no turn possible): velocity
noise makes a standing car seem to creep, and PX4 zeroes an Ackermann rover's steering below
RO_SPEED_TH (0.1 m/s by default)."""


@dataclass(frozen=True)
class AutopilotLimits:
    """What the autopilot itself lets the vehicle do, from its parameters (None = unknown).

    ``sources`` names the parameter and value each figure came from, for messages."""

    speed_max_m_s: float | None = None
    accel_max_m_s2: float | None = None
    yaw_rate_max_rad_s: float | None = None
    yaw_accel_max_rad_s2: float | None = None
    lateral_accel_max_m_s2: float | None = None
    turn_radius_min_m: float | None = None
    skid_steer: bool | None = None
    yaw_p: float | None = None
    own_avoidance: str | None = None
    """The autopilot's own obstacle avoidance when it runs one in the guided mode (what its
    parameters say, for messages); None when it has none, or it is off, or unknown."""
    sources: dict[str, str] = field(default_factory=dict)

    def yaw_rate_possible(self, speed_m_s: float) -> float:
        """The largest yaw rate the autopilot lets the vehicle turn at ``speed_m_s``:
        its yaw-rate limit, its lateral acceleration limit (a / |v|) and, for a vehicle
        that cannot pivot, its least turn radius (|v| / R)."""
        v = abs(speed_m_s)
        w = math.inf if self.yaw_rate_max_rad_s is None else self.yaw_rate_max_rad_s
        if self.lateral_accel_max_m_s2 is not None and v > 0.0:
            w = min(w, self.lateral_accel_max_m_s2 / v)
        radius = self.turn_radius_min_m
        if not self.skid_steer and radius is not None and radius > 0.0:
            w = min(w, v / radius if v >= CAR_STANDSTILL_M_S else 0.0)
        return w

    def describe(self) -> str:
        return ", ".join(self.sources.values()) if self.sources else "no limits known"


def _positive(values: dict[str, float], name: str) -> float | None:
    v = values.get(name)
    return v if v is not None and math.isfinite(v) and v > 0.0 else None


def _note(sources: dict[str, str], key: str, name: str, value: float) -> None:
    sources[key] = f"{name} {value:g}"


def ardupilot_limits(values: dict[str, float]) -> AutopilotLimits:
    """Rover's GUIDED limits: WP_SPEED caps the speed, ATC_ACCEL_MAX the acceleration,
    ATC_STR_ACC_MAX (deg/s^2) how fast the yaw rate may change, ATC_TURN_MAX_G the lateral
    acceleration; TURN_RADIUS is the car's least turn radius; a
    ThrottleLeft/Right output function means skid steering."""
    src: dict[str, str] = {}
    speed = _positive(values, "WP_SPEED")
    accel = _positive(values, "ATC_ACCEL_MAX")
    slew_deg = _positive(values, "ATC_STR_ACC_MAX")
    g = _positive(values, "ATC_TURN_MAX_G")
    radius = values.get("TURN_RADIUS")
    if speed is not None:
        _note(src, "speed_max_m_s", "WP_SPEED", speed)
    if accel is not None:
        _note(src, "accel_max_m_s2", "ATC_ACCEL_MAX", accel)
    if slew_deg is not None:
        _note(src, "yaw_accel_max_rad_s2", "ATC_STR_ACC_MAX", slew_deg)
    if g is not None:
        _note(src, "lateral_accel_max_m_s2", "ATC_TURN_MAX_G", g)
    if radius is not None:
        _note(src, "turn_radius_min_m", "TURN_RADIUS", radius)
    avoid = values.get("AVOID_ENABLE")
    own = None
    if avoid is not None and round(avoid) & AVOID_ENABLE_BITS:
        prx = values.get("PRX1_TYPE")
        sensor = f", PRX1_TYPE {prx:g}" if prx is not None else ""
        own = f"AVOID_ENABLE {avoid:g}{sensor}"
    servos = [values[n] for n in ARDUPILOT_SERVOS if n in values]
    skid = any(round(f) in ARDUPILOT_SKID_FUNCTIONS for f in servos) if servos else None
    if skid is not None:
        src["skid_steer"] = "skid-steered" if skid else "steered (car-like)"
    return AutopilotLimits(
        speed_max_m_s=speed,
        accel_max_m_s2=accel,
        yaw_accel_max_rad_s2=math.radians(slew_deg) if slew_deg is not None else None,
        lateral_accel_max_m_s2=g * STANDARD_GRAVITY_M_S2 if g is not None else None,
        turn_radius_min_m=radius if radius is not None and radius >= 0.0 else None,
        skid_steer=skid,
        own_avoidance=own,
        sources=src,
    )


def px4_limits(values: dict[str, float]) -> AutopilotLimits:
    """PX4 rover limits: RO_SPEED_LIM, RO_ACCEL_LIM, RO_YAW_RATE_LIM (deg/s),
    RO_YAW_ACCEL_LIM (deg/s^2); an Ackermann
    rover's least turn radius is RA_WHEEL_BASE / tan(RA_MAX_STR_ANG); RO_YAW_P is its
    heading loop's gain (the bearing form's horizon)."""
    src: dict[str, str] = {}
    speed = _positive(values, "RO_SPEED_LIM")
    accel = _positive(values, "RO_ACCEL_LIM")
    rate_deg = _positive(values, "RO_YAW_RATE_LIM")
    slew_deg = _positive(values, "RO_YAW_ACCEL_LIM")
    yaw_p = _positive(values, "RO_YAW_P")
    base = _positive(values, "RA_WHEEL_BASE")
    steer = _positive(values, "RA_MAX_STR_ANG")
    for key, name, value in (
        ("speed_max_m_s", "RO_SPEED_LIM", speed),
        ("accel_max_m_s2", "RO_ACCEL_LIM", accel),
        ("yaw_rate_max_rad_s", "RO_YAW_RATE_LIM", rate_deg),
        ("yaw_accel_max_rad_s2", "RO_YAW_ACCEL_LIM", slew_deg),
        ("yaw_p", "RO_YAW_P", yaw_p),
    ):
        if value is not None:
            _note(src, key, name, value)
    radius: float | None = None
    if base is not None and steer is not None and steer < math.pi / 2.0:
        radius = base / math.tan(steer)
        src["turn_radius_min_m"] = f"RA_WHEEL_BASE {base:g} / tan(RA_MAX_STR_ANG {steer:g})"
    return AutopilotLimits(
        speed_max_m_s=speed,
        accel_max_m_s2=accel,
        yaw_rate_max_rad_s=math.radians(rate_deg) if rate_deg is not None else None,
        yaw_accel_max_rad_s2=math.radians(slew_deg) if slew_deg is not None else None,
        turn_radius_min_m=radius,
        skid_steer=False if radius is not None else None,
        yaw_p=yaw_p,
        sources=src,
    )


@dataclass(frozen=True)
class Profile:
    """guided_mode/hold_mode/manual_mode: custom_mode values (with DO_SET_MODE params).
    prestream_s: how long setpoints must stream before the mode request (PX4: > 1 s).
    min_rate_hz: the least setpoint rate the autopilot needs while guided.
    params: the parameters read at start (:meth:`limits` turns them into limits).
    setpoint_form: how the law's speed and yaw rate are sent (see the module text)."""

    name: str
    guided_mode: int
    hold_mode: int
    manual_mode: int
    prestream_s: float
    min_rate_hz: float
    params: tuple[str, ...]
    setpoint_form: SetpointForm

    def is_guided(self, custom_mode: int) -> bool:
        return self.main_mode(custom_mode) == self.main_mode(self.guided_mode)

    def main_mode(self, custom_mode: int) -> int:
        if self.name == "px4":
            return (custom_mode >> 16) & 0xFF
        return custom_mode

    def mode_name(self, custom_mode: int) -> str:
        if self.is_guided(custom_mode):
            return "OFFBOARD" if self.name == "px4" else "GUIDED"
        if self.name == "px4":
            main, sub = self.main_mode(custom_mode), (custom_mode >> 24) & 0xFF
            if main == 4:
                return {2: "AUTO.TAKEOFF", 3: "AUTO.LOITER", 4: "AUTO.MISSION", 5: "AUTO.RTL"}.get(
                    sub, "AUTO"
                )
            return {
                1: "MANUAL",
                2: "ALTCTL",
                3: "POSCTL",
                5: "ACRO",
                7: "STABILIZED",
            }.get(main, f"mode {custom_mode}")
        return {0: "MANUAL", 4: "HOLD", 10: "AUTO", 11: "RTL", 15: "GUIDED"}.get(
            custom_mode, f"mode {custom_mode}"
        )

    def set_mode_params(self, custom_mode: int) -> tuple[float, float, float]:
        """DO_SET_MODE param1..3."""
        base = float(mc.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED)
        if self.name == "px4":
            return base, float((custom_mode >> 16) & 0xFF), float((custom_mode >> 24) & 0xFF)
        return base, float(custom_mode), 0.0

    def failsafe_mode(self, name: str) -> int | None:
        return {"HOLD": self.hold_mode, "MANUAL": self.manual_mode}.get(name)

    def limits(self, values: dict[str, float]) -> AutopilotLimits:
        return px4_limits(values) if self.name == "px4" else ardupilot_limits(values)

    def bearing_horizon_s(self, limits: AutopilotLimits, period_s: float) -> float:
        """The bearing form's horizon: ``1 / RO_YAW_P + period / 2`` (module text)."""
        yaw_p = limits.yaw_p if limits.yaw_p is not None else PX4_DEFAULT_YAW_P
        return 1.0 / yaw_p + 0.5 * period_s


ARDUPILOT = Profile(
    "ardupilot",
    guided_mode=15,
    hold_mode=4,
    manual_mode=0,
    prestream_s=0.0,
    min_rate_hz=5.0,
    params=(
        "WP_SPEED",
        "ATC_ACCEL_MAX",
        "ATC_STR_ACC_MAX",
        "ATC_TURN_MAX_G",
        "TURN_RADIUS",
        *ARDUPILOT_SERVOS,
        "AVOID_ENABLE",
        "PRX1_TYPE",
    ),
    setpoint_form="yaw-rate",
)
PX4 = Profile(
    "px4",
    guided_mode=6 << 16,
    hold_mode=(4 << 16) | (3 << 24),
    manual_mode=1 << 16,
    prestream_s=1.2,
    min_rate_hz=2.0,
    params=(
        "RO_SPEED_LIM",
        "RO_ACCEL_LIM",
        "RO_YAW_RATE_LIM",
        "RO_YAW_ACCEL_LIM",
        "RO_YAW_P",
        "RA_WHEEL_BASE",
        "RA_MAX_STR_ANG",
    ),
    setpoint_form="bearing",
)
PROFILES = {"ardupilot": ARDUPILOT, "px4": PX4}


def for_heartbeat(autopilot: int) -> Profile:
    return PX4 if autopilot == mc.MAV_AUTOPILOT_PX4 else ARDUPILOT
