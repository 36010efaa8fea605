"""Autopilot personalities of the built-in SITL: what an ArduPilot Rover and a PX4 rover look
like on the wire, and what each does with a companion's setpoint.

Both drive the same unicycle model; they differ in heartbeat, modes, parameter names, the
rules for entering the guided mode, and how SET_POSITION_TARGET_LOCAL_NED becomes the
model's speed and yaw-rate command:

* ArduPilot Rover (GUIDED): frames 1, 7, 8, 9; the acceleration-ignore bits required; speed
  = |(vx, vy)| signed by vx, capped by WP_SPEED; yaw rate followed. Stops after GUID_TIMEOUT
  without a setpoint.
* PX4 rover (OFFBOARD), as its mavlink receiver and ``AckermannOffboardMode`` do: frames 1 and
  8 only (others refused with a message); in the body frame any velocity-ignore bit drops the
  whole velocity ("invalid" without position, velocity or acceleration); the body velocity
  is rotated to NED by the estimated yaw; the speed setpoint is its norm, capped by
  RO_SPEED_LIM, and the yaw setpoint its bearing, steered to by a P loop (RO_YAW_P, limited
  by RO_YAW_RATE_LIM) at physics rate. **yaw_rate is ignored.** OFFBOARD (and arming in it)
  is refused until setpoints have streamed at > 2 Hz for :data:`PX4_OFFBOARD_STREAM_S`; a
  setpoint gap of COM_OF_LOSS_T in OFFBOARD is a failsafe to AUTO.LOITER (hold).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, ClassVar, Literal

from vfmav.mavlink import codec as mc

mav = mc.mav
Kind = Literal["ardupilot", "px4"]
PX4_OFFBOARD_STREAM_S = 1.0
"""PX4 enters OFFBOARD (or arms in it) only after setpoints have streamed this long."""
PX4_STREAM_GAP_S = 0.5
"""Setpoints further apart than this (slower than 2 Hz) do not make a stream."""
PX4_YAW_P = 5.0
"""RO_YAW_P of PX4's rover airframes."""
PX4_WHEEL_BASE_M = 0.321
"""RA_WHEEL_BASE of PX4's SIH Ackermann rover."""
STANDARD_GRAVITY = 9.80665


def _px4(main: int, sub: int = 0) -> int:
    return (main << 16) | (sub << 24)


@dataclass(slots=True)
class Target:
    """What a setpoint asks of the model: a speed and either a yaw rate or a bearing (NED,
    rad) that the personality steers to."""

    speed_m_s: float
    yaw_rate_rad_s: float = 0.0
    bearing_rad: float | None = None


@dataclass(frozen=True)
class Param:
    """A parameter as the personality names it: ``key`` is the model field it maps to,
    ``scale`` its unit over SI (deg/s over rad/s), ``fixed`` a read-only constant."""

    doc: str
    key: str = ""
    scale: float = 1.0
    fixed: float | None = None
    read_only: bool = False
    """Derived from the vehicle (its steering): served, never set."""


COMMON_PARAMS: dict[str, Param] = {
    "SIM_TURN_MAX": Param("yaw-rate limit (rad/s)", "yaw_rate_max"),
    "SIM_SPD_TAU": Param("speed lag time constant (s)", "speed_tau"),
    "SIM_YAW_TAU": Param("yaw-rate lag time constant (s)", "yaw_rate_tau"),
    "SIM_POS_NOISE": Param("position noise, standard deviation (m)", "position_noise"),
    "SIM_VEL_NOISE": Param("velocity noise, standard deviation (m/s)", "velocity_noise"),
    "SIM_HDG_NOISE": Param("heading noise, standard deviation (rad)", "heading_noise"),
    "SIM_HDG_BIAS": Param(
        "heading estimate bias, + = clockwise of the truth (rad)", "heading_bias"
    ),
}


class Personality:
    kind: Kind
    autopilot: int
    modes: ClassVar[dict[int, str]]
    initial_mode: int
    guided_mode: int
    hold_mode: int
    params: ClassVar[dict[str, Param]]
    """Parameters served, in PARAM_REQUEST_LIST order."""
    guided_timeout_s: float | None = None
    """The personality's own setpoint timeout (None: the mission's sitl.guided_timeout_s)."""

    def mode_from_command(self, param1: float, param2: float, param3: float) -> int:
        """The custom_mode DO_SET_MODE asks for."""
        raise NotImplementedError

    def setpoint(self, msg: Any, heading_est_rad: float) -> Target | str:
        """A setpoint's target, or why it is ignored (a STATUSTEXT, or "" for silently)."""
        raise NotImplementedError

    def command(
        self, target: Target, heading_est_rad: float, yaw_rate_limit_deg_s: float
    ) -> tuple[float, float]:
        """The model's (speed, yaw rate) for a target with a bearing, at physics rate."""
        return target.speed_m_s, target.yaw_rate_rad_s


class ArduPilotRover(Personality):
    kind: Kind = "ardupilot"
    autopilot = mc.MAV_AUTOPILOT_ARDUPILOTMEGA
    modes: ClassVar[dict[int, str]] = {0: "MANUAL", 4: "HOLD", 15: "GUIDED"}
    initial_mode = 4
    guided_mode = 15
    hold_mode = 4
    accepted_frames = (mc.MAV_FRAME_LOCAL_NED, 7, mc.MAV_FRAME_BODY_NED, 9)
    """Frames Rover reads speed + yaw rate in; others are dropped silently, as Rover does."""
    params: ClassVar[dict[str, Param]] = {
        "WP_SPEED": Param("speed limit (m/s)", "speed_max"),
        "ATC_ACCEL_MAX": Param("acceleration limit (m/s^2)", "accel_max"),
        "ATC_STR_ACC_MAX": Param(
            "yaw-rate slew limit (deg/s^2); 0: none", "yaw_accel_max", math.degrees(1.0)
        ),
        "ATC_TURN_MAX_G": Param(
            "lateral acceleration limit (g); 0: none", "lateral_accel", 1.0 / STANDARD_GRAVITY
        ),
        "TURN_RADIUS": Param("least turn radius (m); 0: pivots", "turn_radius", read_only=True),
        "GUID_TIMEOUT": Param("stop after this long without a setpoint (s)", "guided_timeout"),
        "AVOID_ENABLE": Param(
            "Rover's own avoidance (bitmask: 1 fence, 2 proximity; ArduPilot's default 3); "
            "the built-in SITL itself avoids nothing",
            "avoid_enable",
        ),
        "PRX1_TYPE": Param(
            "proximity sensor type: 10 = SITL (sitl.proximity: ardupilot), 0 = none",
            "prx_type",
            read_only=True,
        ),
        **COMMON_PARAMS,
        # output functions as Rover's: ThrottleLeft 73 / ThrottleRight 74 on a skid-steered
        # one (and the unicycle, which pivots as one does), GroundSteering 26 / Throttle 70
        # on a car
        **{
            f"SERVO{i}_FUNCTION": Param("output function (read-only)", f"servo{i}", read_only=True)
            if i in (1, 3)
            else Param("output function (read-only)", fixed=0.0)
            for i in range(1, 9)
        },
    }

    def mode_from_command(self, param1: float, param2: float, param3: float) -> int:
        return int(param2)

    def setpoint(self, msg: Any, heading_est_rad: float) -> Target | str:
        mask = int(msg.type_mask)
        if int(msg.coordinate_frame) not in self.accepted_frames:
            return ""
        if mask & mc.TYPE_MASK_ACCEL_IGNORE != mc.TYPE_MASK_ACCEL_IGNORE:
            return "Ignoring SET_POSITION_TARGET_LOCAL_NED; set ACC_IGNORE in mask"
        if mask & 0b011000 or not mask & mc.TYPE_MASK_POSITION_IGNORE:
            return ""  # velocity ignored (vx or vy ignore bit), or a position target
        vx, vy = float(msg.vx), float(msg.vy)
        if not (math.isfinite(vx) and math.isfinite(vy) and math.isfinite(msg.yaw_rate)):
            return ""
        speed = math.copysign(math.hypot(vx, vy), vx if vx != 0.0 else 1.0)
        rate = 0.0 if mask & mc.TYPE_MASK_YAW_RATE_IGNORE else float(msg.yaw_rate)
        return Target(speed, rate)


class PX4Rover(Personality):
    kind: Kind = "px4"
    autopilot = mc.MAV_AUTOPILOT_PX4
    modes: ClassVar[dict[int, str]] = {
        _px4(1): "MANUAL",
        _px4(3): "POSCTL",
        _px4(4, 3): "AUTO.LOITER",
        _px4(6): "OFFBOARD",
    }
    initial_mode = _px4(4, 3)
    guided_mode = _px4(6)
    hold_mode = _px4(4, 3)
    guided_timeout_s = 1.0  # COM_OF_LOSS_T's default
    params: ClassVar[dict[str, Param]] = {
        "RO_SPEED_LIM": Param("speed limit (m/s)", "speed_max"),
        "RO_ACCEL_LIM": Param("acceleration limit (m/s^2)", "accel_max"),
        "RO_YAW_RATE_LIM": Param("yaw-rate limit (deg/s)", "yaw_rate_max", math.degrees(1.0)),
        "RO_YAW_ACCEL_LIM": Param(
            "yaw-rate slew limit (deg/s^2); 0: none", "yaw_accel_max", math.degrees(1.0)
        ),
        "RO_YAW_P": Param("heading loop gain (1/s)", fixed=PX4_YAW_P),
        "RA_WHEEL_BASE": Param("wheel base (m)", fixed=PX4_WHEEL_BASE_M),
        "RA_MAX_STR_ANG": Param(
            "largest steering angle (rad); 90 degrees: pivots", "steer_angle", read_only=True
        ),
        "COM_OF_LOSS_T": Param("offboard loss timeout (s)", "guided_timeout"),
        **COMMON_PARAMS,
    }

    def mode_from_command(self, param1: float, param2: float, param3: float) -> int:
        return _px4(int(param2), int(param3))

    def setpoint(self, msg: Any, heading_est_rad: float) -> Target | str:
        frame, mask = int(msg.coordinate_frame), int(msg.type_mask)
        name = "SET_POSITION_TARGET_LOCAL_NED"
        vx, vy = float(msg.vx), float(msg.vy)
        if frame == mc.MAV_FRAME_BODY_NED:
            if mask & mc.TYPE_MASK_VELOCITY_IGNORE:
                return f"{name} invalid"  # no velocity, and no position in the body frame
            c, s = math.cos(heading_est_rad), math.sin(heading_est_rad)
            vn, ve = c * vx - s * vy, s * vx + c * vy
        elif frame == mc.MAV_FRAME_LOCAL_NED:
            if not mask & mc.TYPE_MASK_POSITION_IGNORE or mask & 0b11000:
                return ""  # position control: not modelled
            vn, ve = vx, vy
        else:
            return f"{name} frame {frame} unsupported"  # PX4 says "coordinate frame": 50 chars
        if not (math.isfinite(vn) and math.isfinite(ve)):
            return ""
        return Target(math.hypot(vn, ve), 0.0, math.atan2(ve, vn))

    def command(
        self, target: Target, heading_est_rad: float, yaw_rate_limit_deg_s: float
    ) -> tuple[float, float]:
        assert target.bearing_rad is not None
        err = math.remainder(target.bearing_rad - heading_est_rad, 2.0 * math.pi)
        rate = PX4_YAW_P * err
        if 0.0 < yaw_rate_limit_deg_s < math.inf:
            limit = math.radians(yaw_rate_limit_deg_s)
            rate = max(-limit, min(limit, rate))
        return target.speed_m_s, rate


PERSONALITIES: dict[str, type[Personality]] = {"ardupilot": ArduPilotRover, "px4": PX4Rover}
