"""Mission files: YAML mapped 1:1 onto frozen dataclasses, every error naming file and field.

Numbers may be written as constant expressions of the whitelist in :mod:`vfmav.expr`
(``c: 2*sqrt(0.1)``, ``heading_rad: pi/2``); a segment's ``yaw_rate_rad_s`` may be an
expression of the mission time ``t``. ``.inf`` means "no limit" where a field allows it.
Unknown keys, wrong types, out-of-range values and bad expressions raise
:class:`MissionError`, whose text is one line: ``FILE: dotted.field: what is wrong``.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import types
import typing
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import yaml

from vfmav import expr, planfile
from vfmav.world import Inclusion, Polygon

log = logging.getLogger(__name__)


class MissionError(ValueError):
    """A mission file is wrong; ``str()`` is one line naming the file and field."""

    def __init__(self, source: str, where: str, message: str) -> None:
        self.source, self.where, self.message = source, where, message
        location = f"{source}: {where}" if where else source
        super().__init__(f"{location}: {message}")


def num(
    default: float,
    lo: float | None = None,
    hi: float | None = None,
    *,
    lo_open: bool = False,
    inf: bool = False,
    doc: str = "",
) -> Any:
    """A float field with its range (and whether .inf is allowed)."""
    return field(
        default=default, metadata={"lo": lo, "hi": hi, "lo_open": lo_open, "inf": inf, "doc": doc}
    )


# -- the schema ----------------------------------------------------------------------------
@dataclass(frozen=True)
class PoseSpec:
    """A pose in the mission frame (NED): x north (m), y east (m), heading from north (rad)."""

    x_m: float = num(0.0)
    y_m: float = num(0.0)
    heading_rad: float = num(0.0)


@dataclass(frozen=True)
class SegmentSpec:
    """Eq. 2 over ``duration_s``: speed (m/s) and omega_r (rad/s, a number or f(t)).

    The last segment may leave ``duration_s`` out: it then lasts to the end of the mission."""

    duration_s: float | None = num(None, 0.0, 1e6, lo_open=True)  # type: ignore[arg-type]
    speed_m_s: float = num(1.0, 0.0, 1000.0)
    yaw_rate_rad_s: expr.Expression = field(default_factory=lambda: expr.parse("0"))


@dataclass(frozen=True)
class CircleSpec:
    centre_m: tuple[float, float] = (0.0, 0.0)
    radius_m: float = num(1.0, 0.0, 1e7, lo_open=True)
    clockwise: bool = True
    start_angle_rad: float = num(0.0)


@dataclass(frozen=True)
class ReferenceSpec:
    """What to track. ``mode: trajectory`` tracks Sr(t) (shape must be ``curve``);
    ``mode: path`` follows the closest point of a curve, waypoint list or circle."""

    mode: Literal["trajectory", "path"] = "trajectory"
    shape: Literal["curve", "waypoints", "circle"] = "curve"
    start: PoseSpec = PoseSpec()
    segments: tuple[SegmentSpec, ...] = ()
    waypoints_m: tuple[tuple[float, float], ...] = ()
    waypoints_deg: tuple[tuple[float, float], ...] = ()
    """Waypoints as (latitude, longitude) in degrees, projected about ``sitl.home`` offline
    and about the autopilot's home (GPS_GLOBAL_ORIGIN) live."""
    corner_radius_m: float = num(0.0, 0.0, 1e6)
    speed_m_s: float = num(0.0, 0.0, 1000.0)
    circle: CircleSpec | None = None
    spacing_m: float = num(0.5, 0.0, 100.0, lo_open=True)
    file: str = ""
    """A QGroundControl ``.plan`` or a QGC WPL 110 ``.waypoints`` file (relative to the
    mission file's folder) whose waypoints become ``waypoints_deg`` and whose geofence
    becomes obstacles (:mod:`vfmav.planfile`); mode and shape are then path and waypoints."""
    source: Literal["mission", "autopilot"] = "mission"
    """``autopilot``: the path is the autopilot's own mission, downloaded at start over the
    mission protocol (its geofence becomes obstacles, as a file's does); the YAML gives the
    rest. The speed is the mission's first DO_CHANGE_SPEED, else ``speed_m_s``, else the
    autopilot's cruise speed (ArduPilot's WP_SPEED). Only ``vfmav run`` has an autopilot to
    ask; until the download, the path is a stand-in 1 m ahead of ``vehicle.start``."""
    fence_deg: tuple[planfile.Fence, ...] = field(default=(), metadata={"internal": True})
    speed_given: bool = field(default=False, metadata={"internal": True})
    """``source: autopilot``: the YAML gave ``speed_m_s`` (else the stand-in's is not one)."""
    """The file's geofence in degrees, projected where the waypoints are
    (:func:`vfmav.guidance.build_world`)."""


@dataclass(frozen=True)
class VehicleStartSpec:
    x_m: float = num(0.0)
    y_m: float = num(0.0)
    heading_rad: float = num(0.0)
    speed_m_s: float = num(0.0, -1000.0, 1000.0)


@dataclass(frozen=True)
class LimitsSpec:
    speed_min_m_s: float = num(0.0, -1000.0, 1000.0)
    speed_max_m_s: float = num(math.inf, 0.0, inf=True, lo_open=True)
    yaw_rate_max_rad_s: float = num(math.inf, 0.0, lo_open=True, inf=True)
    accel_max_m_s2: float = num(math.inf, 0.0, lo_open=True, inf=True)
    turn_radius_min_m: float = num(0.0, 0.0, 1e4)
    """The least turn radius of a vehicle with ``steering: ackermann`` (m, > 0 for it)."""
    lateral_accel_max_m_s2: float = num(math.inf, 0.0, lo_open=True, inf=True)
    """|omega| <= this / |v| at any steering (ArduPilot's ATC_TURN_MAX_G times g)."""
    pivot_yaw_rate_max_rad_s: float = num(math.inf, 0.0, lo_open=True, inf=True)
    """The yaw-rate limit of a ``steering: skid`` vehicle turning where it stands."""


@dataclass(frozen=True)
class LagsSpec:
    speed_tau_s: float = num(0.0, 0.0, 100.0)
    yaw_rate_tau_s: float = num(0.0, 0.0, 100.0)


@dataclass(frozen=True)
class InnerLoopSpec:
    """The autopilot's loops beyond the lags (see :mod:`vfmav.model`); defaults are ideal."""

    speed_integrator_s: float = num(0.0, 0.0, 100.0)
    yaw_dead_time_s: float = num(0.0, 0.0, 5.0)
    yaw_accel_max_rad_s2: float = num(math.inf, 0.0, lo_open=True, inf=True)
    yaw_gain: float = num(1.0, 0.0, 10.0, lo_open=True)
    yaw_initial_gain: float = num(1.0, 0.0, 10.0, lo_open=True)
    yaw_recover_s: float = num(0.0, 0.0, 100.0)


@dataclass(frozen=True)
class EstimateSpec:
    """What the autopilot reports: heading bias (rad, + = clockwise of the truth), the
    standard deviations of white noise on heading, each position and each velocity axis, and
    the bias of the velocity's direction against the track its positions draw (rad, + =
    clockwise), and the slow wander of heading and velocity direction against the track
    (standard deviation, rad, and correlation time, s: :class:`vfmav.model.Wander`) and of
    the velocity itself (each axis, m/s, with the velocity direction's time), and the
    time constant of the velocity's error from acceleration through the heading bias (s, 0 =
    none: :func:`vfmav.model.lateral_error`)."""

    heading_bias_rad: float = num(0.0, -math.pi, math.pi)
    heading_noise_rad: float = num(0.0, 0.0, 1.0)
    position_noise_m: float = num(0.0, 0.0, 100.0)
    velocity_noise_m_s: float = num(0.0, 0.0, 100.0)
    velocity_bias_rad: float = num(0.0, -math.pi, math.pi)
    heading_wander_rad: float = num(0.0, 0.0, 1.0)
    heading_wander_s: float = num(10.0, 0.0, 1000.0, lo_open=True)
    velocity_wander_rad: float = num(0.0, 0.0, 1.0)
    velocity_wander_s: float = num(3.0, 0.0, 1000.0, lo_open=True)
    velocity_wander_m_s: float = num(0.0, 0.0, 100.0)
    velocity_coupling_s: float = num(0.0, 0.0, 100.0)


PRESETS: dict[str, dict[str, Any]] = {
    "ideal": {},
    # ArduPilot Rover 4.7 (SITL, default tuning, --model rover: car-like) as measured through
    # GUIDED: the inner loops from step responses (the README's "the ardupilot-rover preset"
    # and tests/test_inner_loop.py for each figure), the steering by vfmav identify
    "ardupilot-rover": {
        "steering": "ackermann",
        "limits": {
            "speed_min_m_s": 0.0,
            "speed_max_m_s": 5.0,  # WP_SPEED (identify: 5.04)
            "yaw_rate_max_rad_s": math.radians(120.0),  # ATC_STR_RAT_MAX
            "accel_max_m_s2": 1.0,  # ATC_ACCEL_MAX
            "turn_radius_min_m": 0.907,  # identify (SIM_Rover: 1.8 m turning circle)
            "lateral_accel_max_m_s2": 5.51,  # identify (ATC_TURN_MAX_G 0.6 g = 5.88)
        },
        "lags": {"speed_tau_s": 0.65, "yaw_rate_tau_s": 0.01},
        "inner_loop": {
            "speed_integrator_s": 1.0,
            "yaw_dead_time_s": 0.1,
            "yaw_accel_max_rad_s2": math.radians(120.0),  # ATC_STR_ACC_MAX
            "yaw_gain": 0.975,
            "yaw_initial_gain": 0.85,
            "yaw_recover_s": 6.0,
        },
        "estimate": {
            "heading_bias_rad": math.radians(1.0),
            "heading_noise_rad": math.radians(0.2),
            "position_noise_m": 0.02,
            "velocity_noise_m_s": 0.03,
        },
    },
}
"""Vehicle presets: the blocks a ``vehicle.preset`` fills in; what the mission gives wins."""

# PX4 main SIH Ackermann rover (10045_sihsim_rover_ackermann) through the bearing form, by
# vfmav identify (its estimate's noise as identified: the SIH's is smooth on straight legs)
PRESETS["px4-rover-ackermann"] = {
    "steering": "ackermann",
    "limits": {
        "speed_min_m_s": 0.0,
        "speed_max_m_s": 3.0,  # RO_SPEED_LIM (identify: 3.07)
        "yaw_rate_max_rad_s": math.pi,  # RO_YAW_RATE_LIM 180 deg/s
        "accel_max_m_s2": 5.0,
        "turn_radius_min_m": 0.888,  # (RA_WHEEL_BASE / tan(RA_MAX_STR_ANG): 0.556)
        "lateral_accel_max_m_s2": 6.18,
    },
    "lags": {"speed_tau_s": 0.665, "yaw_rate_tau_s": 0.0401},
    "inner_loop": {
        "speed_integrator_s": 1.71,
        "yaw_dead_time_s": 0.0388,
        "yaw_accel_max_rad_s2": 3.03,
        "yaw_gain": 0.871,
        "yaw_initial_gain": 0.889,
        "yaw_recover_s": 0.296,
    },
    "estimate": {
        "heading_bias_rad": -0.0341,
        "heading_noise_rad": 0.000136,
        # read by index on PX4's uneven stream (16, 24 ms), so the speed times that jitter:
        # on the samples' own times identify now reads 0.15 mm (kept, so that the figures
        # flown with this preset hold)
        "position_noise_m": 0.0060,
        "velocity_noise_m_s": 0.0050,
    },
}
_GPS_NOISE = {  # a good RTK-less GPS and EKF (guesses: the SITLs' estimates are smooth)
    "heading_noise_rad": math.radians(0.2),
    "position_noise_m": 0.02,
    "velocity_noise_m_s": 0.03,
}
# ArduPilot Rover 4.7 SITL --model rover-skid (rover-skid.parm), by vfmav identify
PRESETS["ardupilot-rover-skid"] = {
    "steering": "skid",
    "limits": {
        "speed_min_m_s": 0.0,
        "speed_max_m_s": 3.0,  # WP_SPEED of rover-skid.parm (identify: 3.00)
        "yaw_rate_max_rad_s": 2.10,  # ATC_STR_RAT_MAX 120 deg/s
        "accel_max_m_s2": 0.982,
        "lateral_accel_max_m_s2": 4.60,
        "pivot_yaw_rate_max_rad_s": 2.10,
    },
    "lags": {"speed_tau_s": 0.237, "yaw_rate_tau_s": 0.0279},
    "inner_loop": {
        "speed_integrator_s": 1.32,
        "yaw_dead_time_s": 0.074,
        "yaw_accel_max_rad_s2": 2.19,
        "yaw_gain": 1.0,
        "yaw_initial_gain": 2.06,  # for 39 ms after a change: the rate loop's kick
        "yaw_recover_s": 0.0385,
    },
    "estimate": {"heading_bias_rad": 0.0141, **_GPS_NOISE},
}


@dataclass(frozen=True)
class VehicleSpec:
    """``preset`` fills steering, limits, lags, inner_loop and estimate; fields given
    override it. ``steering``: ``unicycle`` (turns at any speed, the paper's), ``skid``
    (pivots where it stands, up to ``limits.pivot_yaw_rate_max_rad_s``) or ``ackermann``
    (steered wheels: no turn at rest, ``|omega| <= |v| / limits.turn_radius_min_m``)."""

    preset: Literal["ideal", "ardupilot-rover", "ardupilot-rover-skid", "px4-rover-ackermann"] = (
        "ideal"
    )
    steering: Literal["unicycle", "skid", "ackermann"] = "unicycle"
    start: VehicleStartSpec = VehicleStartSpec()
    limits: LimitsSpec = LimitsSpec()
    lags: LagsSpec = LagsSpec()
    inner_loop: InnerLoopSpec = InnerLoopSpec()
    estimate: EstimateSpec = EstimateSpec()


@dataclass(frozen=True)
class NLGLSpec:
    l1_m: float = num(120.0, 0.0, 1e6, lo_open=True)


@dataclass(frozen=True)
class PurePursuitSpec:
    lookahead_m: float = num(40.0, 0.0, 1e6, lo_open=True)


@dataclass(frozen=True)
class GuidanceSpec:
    """The law and its gains. ``form: autopilot`` (the default) is the law as it works
    through a real autopilot: course over ground above ``course_min_speed_m_s``, the speed
    channel and the lead below; ``form: paper`` is the paper's exact law (eqs. 3-7).

    speed_lead_s: the speed loop's lag the speed setpoint leads by (s); speed_band_m_s: how far
    the internal speed state may run from the measured speed (anti-windup, m/s); yaw_lead_s:
    how far ahead (s) the law looks, along the arc of the yaw rates still in flight, for the
    yaw-rate loop's dead time and lag; turn_time_s: at low speed, the least time the law takes
    to turn the heading toward the force (see :class:`vfmav.law.VFGains`); course_filter_s:
    0 = the course over ground is the measured velocity's direction; > 0 = the reported
    heading plus the slow mean (first order, this time constant, s) of course minus heading:
    the heading's smoothness with the velocity's lack of bias, for estimators whose velocity
    direction is noisy (see :meth:`vfmav.guidance.Guidance.over_ground`).

    creep_speed_m_s: for a vehicle that cannot pivot (``vehicle.steering: ackermann``), the
    speed sent to turn toward a force well off the heading (0 = never; see
    :func:`vfmav.law.creep`). speed_follow: in path mode (autopilot form), the reference
    speed is the path's, but at most the vehicle's speed limit and the measured speed plus
    ``speed_band_m_s``, and the curvature feed-forward uses it (a vehicle held below the
    path's speed is not steered for a speed it does not have)."""

    law: Literal["vf", "nlgl", "pure-pursuit"] = "vf"
    form: Literal["autopilot", "paper"] = "autopilot"
    course_min_speed_m_s: float = num(1.0, 0.0, 100.0)
    course_filter_s: float = num(0.0, 0.0, 600.0)
    speed_lead_s: float = num(0.65, 0.0, 10.0)
    speed_band_m_s: float = num(0.5, 0.0, 100.0, lo_open=True)
    yaw_lead_s: float = num(0.15, 0.0, 5.0)
    turn_time_s: float = num(0.6, 0.0, 100.0)
    k: float = num(0.1, 0.0, 1e6, lo_open=True)
    c: float = num(2.0 * math.sqrt(0.1), 0.0, 1e6, lo_open=True)
    centripetal: bool = True
    feedforward: Literal["paper", "reference-acceleration"] = "paper"
    turn_speed_floor_m_s: float = num(0.1, 0.0, 100.0, lo_open=True)
    creep_speed_m_s: float = num(1.0, 0.0, 100.0)
    speed_follow: bool = True
    nlgl: NLGLSpec = NLGLSpec()
    pure_pursuit: PurePursuitSpec = PurePursuitSpec()


@dataclass(frozen=True)
class ScannerSpec:
    fov_rad: float = num(math.pi, 0.0, 2.0 * math.pi, lo_open=True)
    beams: int = 181
    range_m: float = num(200.0, 0.0, 1e5, lo_open=True)


@dataclass(frozen=True)
class VehiclesSpec:
    """Other vehicles (their GLOBAL_POSITION_INT, heard through a router) and moving
    obstacles (tracked from what the sensors see) get a velocity-aware repulsion
    (:mod:`vfmav.traffic`), with ``avoidance.k_o`` and ``avoidance.d_saf_m`` as the least
    separation; on whenever any is heard or seen, whether or not ``avoidance.enabled``
    (which is the paper's static repulsion). ``horizon_s``: how far ahead a closest approach
    counts; ``range_m``: farther vehicles are ignored; ``timeout_s``: a vehicle not heard for
    this long is forgotten; ``track_obstacles``: track what the sensors see and treat what
    moves as traffic (needs ``avoidance.enabled``, whose sensors it reads)."""

    enabled: bool = True
    horizon_s: float = num(6.0, 0.0, 600.0, lo_open=True)
    range_m: float = num(50.0, 0.0, 1e5, lo_open=True)
    timeout_s: float = num(2.0, 0.0, 600.0, lo_open=True)
    track_obstacles: bool = True


@dataclass(frozen=True)
class AvoidanceSpec:
    """The paper's repulsion (k_o, d_saf_m, the scanner's range as R_d) and, in the autopilot
    form, the brake beside it: the nearest obstacle in the corridor ``width_m`` wide ahead caps
    the speed at the one from which the vehicle stops ``stop_margin_m`` short of it; when the
    cap falls to a crawl, the vehicle is stopped and the run ends BLOCKED (see
    :meth:`vfmav.guidance.Guidance._brake`)."""

    enabled: bool = False
    k_o: float = num(10.0, 0.0, 1e6, lo_open=True)
    d_saf_m: float = num(5.0, 0.0, 1e5, lo_open=True)
    scanner: ScannerSpec = ScannerSpec()
    width_m: float = num(1.5, 0.0, 1e3)
    stop_margin_m: float = num(1.0, 0.0, 1e3)
    detour_max_m: float = num(0.0, 0.0, 1e3)
    """The autopilot form's detour: where what is seen closes the path, the spring pulls to
    the nearest open line beside it, at most this far off (m), instead of the paper's lateral
    push; 0 = the paper's term. See :func:`vfmav.obstacle.detour`."""
    sector_memory_s: float = num(3.0, 0.0, 600.0)
    """Sector readings (DISTANCE_SENSOR) are fused over this long (:mod:`vfmav.sectors`):
    each reading's arc, minus what the other recent readings saw free. 0 = each reading
    spread over its sector as it comes."""
    vehicles: VehiclesSpec = VehiclesSpec()
    sector_free: Literal["sector", "ray", "none"] = "sector"
    """What a sector reading says is free nearer than its range: its whole sector (the
    MAVLink meaning; a scanning sensor behind ArduPilot's proximity library), only its
    centre ``ray`` (one beam per sector: rangefinders mapped to sectors), or ``none`` (a
    search along the centre line that can read past what it crosses: ArduPilot's SITL
    proximity sensor; its arcs go only with ``sector_memory_s``). See :mod:`vfmav.sectors`."""


@dataclass(frozen=True)
class PolygonSpec:
    vertices_m: tuple[tuple[float, float], ...] = ()


@dataclass(frozen=True)
class ObstacleCircleSpec:
    """A circular obstacle; ``velocity_m_s`` [vn, ve] makes it move (``centre_m`` is where it
    is at mission time 0), in the SITL and offline."""

    centre_m: tuple[float, float] = (0.0, 0.0)
    radius_m: float = num(1.0, 0.0, 1e7, lo_open=True)
    velocity_m_s: tuple[float, float] = (0.0, 0.0)


@dataclass(frozen=True)
class ObstacleSpec:
    """Exactly one of ``circle``, ``polygon`` (both exclusion: their inside is taken) or
    ``inclusion`` (an inclusion fence: its inside is the free space, its outside taken)."""

    circle: ObstacleCircleSpec | None = None
    polygon: PolygonSpec | None = None
    inclusion: PolygonSpec | None = None


@dataclass(frozen=True)
class SimSpec:
    rate_hz: float = num(50.0, 0.0, 1000.0, lo_open=True)
    duration_s: float = num(90.0, 0.0, 1e6, lo_open=True)
    seed: int = 0
    """Seed of the estimate's noise offline (the SITL's is ``sitl.seed``)."""


@dataclass(frozen=True)
class HomeSpec:
    """Geodetic origin of the local frame (deg, deg, m AMSL)."""

    lat_deg: float = num(-35.363261, -90.0, 90.0)
    lon_deg: float = num(149.165230, -180.0, 180.0)
    alt_m: float = num(584.0, -1000.0, 10000.0)


@dataclass(frozen=True)
class DistanceSensorSpec:
    """A DISTANCE_SENSOR: orientation 0-7 (45-degree steps clockwise from the nose)."""

    orientation: int = 0
    fov_rad: float = num(0.5236, 0.0, math.pi, lo_open=True)
    min_m: float = num(0.2, 0.0, 600.0)
    max_m: float = num(40.0, 0.0, 650.0, lo_open=True)
    rate_hz: float = num(10.0, 0.0, 100.0, lo_open=True)


@dataclass(frozen=True)
class ObstacleScanSpec:
    """An OBSTACLE_DISTANCE scan: ``bins`` (<= 72) of ``increment_deg`` from
    ``angle_offset_deg`` (clockwise from the nose)."""

    enabled: bool = True
    bins: int = 72
    increment_deg: float = num(2.5, 0.0, 90.0, lo_open=True)
    angle_offset_deg: float = num(-88.75, -180.0, 180.0)
    min_m: float = num(0.2, 0.0, 600.0)
    max_m: float = num(200.0, 0.0, 650.0, lo_open=True)
    rate_hz: float = num(10.0, 0.0, 100.0, lo_open=True)


@dataclass(frozen=True)
class SitlSpec:
    """The built-in SITL: home, sensors, guided timeout, physics rate, noise seed (the noise
    itself is the vehicle's: ``vehicle.estimate``)."""

    home: HomeSpec = HomeSpec()
    distance_sensors: tuple[DistanceSensorSpec, ...] = ()
    obstacle_distance: ObstacleScanSpec = ObstacleScanSpec()
    guided_timeout_s: float = num(3.0, 0.0, 600.0, lo_open=True)
    physics_rate_hz: float = num(200.0, 10.0, 5000.0)
    seed: int = 0
    proximity: Literal["none", "ardupilot"] = "none"
    """``ardupilot``: the ArduPilot personality reports obstacles as its proximity library
    does (PRX1_TYPE 10): eight 45-degree sectors as DISTANCE_SENSOR ids 10-17, orientations
    0-7, 0-200 m, max_distance when a sector sees nothing, plus an upward one (id 19,
    orientation 24), in the EXTRA3 group; no OBSTACLE_DISTANCE (denied, as ArduPilot has
    none). ``distance_sensors`` and ``obstacle_distance`` are then unused."""
    loop_rate_hz: float = num(0.0, 0.0, 1000.0)
    """The ArduPilot personality's scheduler rate (SCHED_LOOP_RATE): a stream faster than it
    can keep is denied as ArduPilot denies it (0 = any rate)."""


@dataclass(frozen=True)
class ServiceSpec:
    """The live service.

    anchor: ``origin`` = the mission's coordinates are the autopilot's local NED;
    ``start`` = the mission frame is placed at the vehicle's pose when the mission starts.
    telemetry_rate_hz: the rate asked for the pose messages. stale_pose_s: a pose older than
    this stops the vehicle. failsafe_mode: the mode asked for after a stop.
    obstacle_expiry_s: sensor readings older than this are forgotten.
    after_failsafe: once the pose is healthy again after a stale-pose stop, ``resume``
    (with ``--set-mode`` the service asks for the guided mode again; without it, it waits for
    the pilot), ``wait`` (always wait for the pilot) or ``abort`` (end the run).
    after_restart: an autopilot that restarted mid-mission: ``abort`` or ``resume``.
    link_warn_loss: warn when more than this share of pose frames go missing (over 5 s).
    loop_delay_warn_s / loop_delay_max_s: the age of the loop (a pose's autopilot time to
    the autopilot's clock when our answer reaches it, measured with TIMESYNC): past the first
    a warning, past the second a fail-safe stop, as for a stale pose.
    tolerance_m: a run ends on track when the vehicle reached its reference, ends within
    this distance of it, and the cross-track RMS from then on is within it too (else exit 4).
    not_following_s: how long a setpoint channel (yaw rate, speed) may go unfollowed, beyond
    what the autopilot's limits explain, before ``NOT FOLLOWING``; on_not_following: then
    ``warn`` (go on, exit 4 at the end) or ``failsafe`` (stop as for a stale pose).
    """

    anchor: Literal["origin", "start"] = "origin"
    telemetry_rate_hz: float = num(50.0, 1.0, 200.0)
    stale_pose_s: float = num(0.5, 0.0, 10.0, lo_open=True)
    failsafe_mode: Literal["HOLD", "MANUAL", "NONE"] = "HOLD"
    obstacle_expiry_s: float = num(0.5, 0.0, 10.0, lo_open=True)
    status_period_s: float = num(5.0, 0.1, 3600.0)
    after_failsafe: Literal["resume", "wait", "abort"] = "resume"
    after_restart: Literal["resume", "abort"] = "abort"
    link_warn_loss: float = num(0.2, 0.0, 1.0)
    loop_delay_warn_s: float = num(0.08, 0.0, 10.0, lo_open=True)
    loop_delay_max_s: float = num(0.25, 0.0, 10.0, lo_open=True)
    tolerance_m: float = num(1.0, 0.0, 1e6, lo_open=True)
    not_following_s: float = num(3.0, 0.5, 600.0)
    on_not_following: Literal["warn", "failsafe"] = "warn"
    gcs_rate_hz: float = num(2.0, 0.0, 50.0)
    """Guidance values for a ground station (NAMED_VALUE_FLOAT: xtrack, trk_err, f_fwd,
    f_lat, f_obs, obst_m) at this rate of mission time; 0 = none."""
    gcs_text: bool = True
    """Phase changes, fail-safes and warnings also go to the ground station as STATUSTEXT."""


@dataclass(frozen=True)
class Mission:
    name: str = "mission"
    description: str = ""
    reference: ReferenceSpec = ReferenceSpec()
    vehicle: VehicleSpec = VehicleSpec()
    guidance: GuidanceSpec = GuidanceSpec()
    avoidance: AvoidanceSpec = AvoidanceSpec()
    obstacles: tuple[ObstacleSpec, ...] = ()
    sim: SimSpec = SimSpec()
    sitl: SitlSpec = SitlSpec()
    service: ServiceSpec = ServiceSpec()
    source: str = field(default="<mission>", metadata={"internal": True})


def _check_polygon(loader: _Loader, where: str, vertices: Sequence[Sequence[float]]) -> None:
    """At least three vertices enclosing some area."""
    if len(vertices) < 3:
        raise loader.fail(where, "a polygon needs at least three vertices")
    area = 0.5 * sum(
        vertices[i][0] * vertices[(i + 1) % len(vertices)][1]
        - vertices[(i + 1) % len(vertices)][0] * vertices[i][1]
        for i in range(len(vertices))
    )
    if abs(area) < 1e-9:
        raise loader.fail(
            where,
            "the vertices enclose no area (all on one line, or a figure eight whose halves cancel)",
        )


# -- the loader ----------------------------------------------------------------------------
def _type_name(value: object) -> str:
    return "null" if value is None else type(value).__name__


class _Loader:
    def __init__(self, source: str) -> None:
        self.source = source

    def fail(self, where: str, message: str) -> MissionError:
        return MissionError(self.source, where, message)

    def number(self, value: object, where: str, meta: Mapping[str, Any]) -> float:
        if isinstance(value, bool) or not isinstance(value, int | float | str):
            raise self.fail(where, f"expected a number, got {_type_name(value)}")
        if isinstance(value, str):
            try:
                x = expr.constant(value)
            except expr.ExpressionError as exc:
                raise self.fail(where, str(exc)) from None
        else:
            try:
                x = float(value)
            except OverflowError:
                raise self.fail(where, f"too large a number ({str(value)[:12]}...)") from None
        if math.isnan(x):
            raise self.fail(where, "must be a number, not NaN")
        if math.isinf(x) and not (meta.get("inf") and x > 0):
            raise self.fail(where, "must be finite")
        lo, hi = meta.get("lo"), meta.get("hi")
        if lo is not None and (x <= lo if meta.get("lo_open") else x < lo):
            raise self.fail(
                where, f"must be {'>' if meta.get('lo_open') else '>='} {lo:g} (got {x:g})"
            )
        if hi is not None and x > hi:
            raise self.fail(where, f"must be <= {hi:g} (got {x:g})")
        return x

    def value(self, tp: Any, value: object, where: str, meta: Mapping[str, Any]) -> Any:
        origin = typing.get_origin(tp)
        if origin in (types.UnionType, typing.Union):
            members = [a for a in typing.get_args(tp) if a is not type(None)]
            if value is None:
                return None
            return self.value(members[0], value, where, meta)
        if origin is Literal:
            choices = typing.get_args(tp)
            if value not in choices:
                raise self.fail(
                    where, f"must be one of {', '.join(map(str, choices))} (got {value!r})"
                )
            return value
        if origin is tuple:
            args = typing.get_args(tp)
            if not isinstance(value, list | tuple):
                raise self.fail(where, f"expected a list, got {_type_name(value)}")
            if len(args) == 2 and args[1] is Ellipsis:
                return tuple(
                    self.value(args[0], v, f"{where}[{i}]", {}) for i, v in enumerate(value)
                )
            if len(value) != len(args):
                raise self.fail(where, f"expected {len(args)} values, got {len(value)}")
            return tuple(
                self.value(a, v, f"{where}[{i}]", {})
                for i, (a, v) in enumerate(zip(args, value, strict=True))
            )
        if tp is float:
            return self.number(value, where, meta)
        if tp is int:
            if isinstance(value, bool) or not isinstance(value, int):
                raise self.fail(where, f"expected a whole number, got {_type_name(value)}")
            return value
        if tp is bool:
            if not isinstance(value, bool):
                raise self.fail(where, f"expected true or false, got {_type_name(value)}")
            return value
        if tp is str:
            if not isinstance(value, str):
                raise self.fail(where, f"expected text, got {_type_name(value)}")
            return value
        if tp is expr.Expression:
            if isinstance(value, bool) or not isinstance(value, int | float | str):
                raise self.fail(
                    where, f"expected a number or an expression of t, got {_type_name(value)}"
                )
            try:
                parsed = expr.parse(str(value))
                parsed(0.0)
            except expr.ExpressionError as exc:
                raise self.fail(where, str(exc)) from None
            return parsed
        if dataclasses.is_dataclass(tp):
            return self.record(typing.cast(type, tp), value, where)
        raise TypeError(f"unsupported schema type {tp!r}")  # a bug in the schema, not input

    def record(self, cls: type, value: object, where: str) -> Any:
        if value is None:
            value = {}
        if not isinstance(value, Mapping):
            raise self.fail(where or "(top level)", f"expected a mapping, got {_type_name(value)}")
        hints = typing.get_type_hints(cls)
        fields = {f.name: f for f in dataclasses.fields(cls) if not f.metadata.get("internal")}
        for key in value:
            if key not in fields:
                known = ", ".join(fields)
                raise self.fail(
                    f"{where}.{key}" if where else str(key), f"unknown key (known: {known})"
                )
        kwargs = {}
        for name, f in fields.items():
            if name in value:
                path = f"{where}.{name}" if where else name
                kwargs[name] = self.value(hints[name], value[name], path, f.metadata)
        try:
            return cls(**kwargs)
        except ValueError as exc:  # a check in __post_init__
            raise self.fail(where, str(exc)) from None


class _UniqueKeyLoader(yaml.SafeLoader):
    """YAML's safe loader, but a key given twice in one mapping is an error (YAML would keep
    the last one without a word: a field set twice, one of them not flown)."""

    def construct_mapping(self, node: yaml.MappingNode, deep: bool = False) -> dict[Any, Any]:
        seen: set[Any] = set()
        for key_node, _ in node.value:
            key = self.construct_object(key_node, deep=deep)
            try:
                hash(key)
            except TypeError:
                continue  # the loader itself refuses an unhashable key, in its words
            if key in seen:
                raise yaml.constructor.ConstructorError(
                    None, None, f"key {key!r} given twice", key_node.start_mark
                )
            seen.add(key)
        return super().construct_mapping(node, deep=deep)


def load_yaml(text: str) -> Any:
    """A YAML document (safe, keys unique); raises :class:`yaml.YAMLError`."""
    return yaml.load(text, Loader=_UniqueKeyLoader)  # a SafeLoader: no arbitrary objects


def set_dotted(data: dict[str, Any], dotted: str, raw: str) -> None:
    """Apply ``--set dotted.key=value``; the value is read as a YAML scalar."""
    try:
        value = yaml.safe_load(raw) if raw != "" else ""
    except yaml.YAMLError:
        value = raw
    parts = dotted.split(".")
    node: Any = data
    for part in parts[:-1]:
        if isinstance(node, list):
            node = node[_index(part)]
            continue
        node = node.setdefault(part, {})
        if node is None:
            node = {}
    last = parts[-1]
    if isinstance(node, list):
        node[_index(last)] = value
    else:
        node[last] = value


def _index(part: str) -> int:
    """A list's place in a dotted key: 0, 1, ... (not -1: Python's last is no place to name)."""
    i = int(part)
    if i < 0:
        raise IndexError(part)
    return i


def load(path: str | Path, overrides: Sequence[str] = ()) -> Mission:
    """Read, apply ``key=value`` overrides, validate. Raises :class:`MissionError`."""
    source = str(path)
    try:
        text = Path(path).read_text(encoding="utf-8")
    except OSError as exc:
        raise MissionError(source, "", f"cannot read: {exc.strerror or exc}") from None
    except UnicodeDecodeError as exc:
        raise MissionError(source, "", f"not UTF-8 text (byte {exc.start})") from None
    try:
        data = load_yaml(text)
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        at = f"line {mark.line + 1}" if mark is not None else ""
        problem = getattr(exc, "problem", None) or "invalid YAML"
        raise MissionError(source, at, f"bad YAML: {problem}") from None
    if data is None:
        data = {}
    if not isinstance(data, dict):
        raise MissionError(source, "", "expected a mapping at the top level")
    if isinstance(data.get("vehicles"), list):
        raise MissionError(
            source,
            "vehicles",
            "a fleet file, not a mission: fly it with vfmav sim or vfmav fleet-demo",
        )
    for item in overrides:
        key, sep, raw = item.partition("=")
        if not sep or not key:
            raise MissionError(source, "--set", f"expected dotted.key=value, got {item!r}")
        try:
            set_dotted(data, key, raw)
        except (AttributeError, IndexError, ValueError, TypeError):
            raise MissionError(
                source, key, "cannot be set (no such place in the mission)"
            ) from None
    return from_dict(data, source)


def _with_preset(data: Mapping[str, Any]) -> Mapping[str, Any]:
    """The data with ``vehicle.preset``'s blocks filled in under what the mission gives."""
    vehicle = data.get("vehicle")
    if not isinstance(vehicle, Mapping):
        return data
    name = vehicle.get("preset", "ideal")
    preset = PRESETS.get(name) if isinstance(name, str) else None
    if not preset:
        return data  # ideal, or a wrong name the loader reports
    merged = dict(vehicle)
    for block, values in preset.items():
        given = vehicle.get(block)
        if not isinstance(values, Mapping):  # a scalar such as steering
            merged.setdefault(block, values)
        elif given is None:
            merged[block] = dict(values)
        elif isinstance(given, Mapping):
            merged[block] = {**values, **given}
    return {**data, "vehicle": merged}


def from_dict(data: Mapping[str, Any], source: str = "<mission>") -> Mission:
    loader = _Loader(source)
    data = _with_preset(data)
    mission: Mission = loader.record(Mission, data, "")
    mission = dataclasses.replace(mission, source=source)
    notes: tuple[str, ...] = ()
    if mission.reference.source == "autopilot":
        mission = _from_autopilot(mission, data["reference"], loader)
    elif mission.reference.file:
        mission, notes = _with_file(mission, data["reference"], loader)
    _check(mission, loader)
    for note in notes:  # once the mission is known good: an error stays the only line
        log.warning("%s", note)
    return mission


def _from_autopilot(m: Mission, given: Mapping[str, Any], loader: _Loader) -> Mission:
    """``reference.source: autopilot``: the checks, and the stand-in path until the download
    (:func:`with_plan` puts the autopilot's mission in)."""
    for key in ("file", "waypoints_m", "waypoints_deg", "segments", "circle"):
        if key in given:
            raise loader.fail(
                f"reference.{key}",
                "give reference.source: autopilot or the reference's own path, not both",
            )
    for key, want in (("mode", "path"), ("shape", "waypoints")):
        if key in given and getattr(m.reference, key) != want:
            raise loader.fail(
                f"reference.{key}",
                f"must be {want} with reference.source: autopilot "
                f"(got {getattr(m.reference, key)})",
            )
    if m.service.anchor != "origin":
        raise loader.fail(
            "service.anchor",
            "must be origin with reference.source: autopilot: its positions are geographic",
        )
    s0 = m.vehicle.start
    ahead = (s0.x_m + math.cos(s0.heading_rad), s0.y_m + math.sin(s0.heading_rad))
    ref = dataclasses.replace(
        m.reference,
        mode="path",
        shape="waypoints",
        waypoints_m=((s0.x_m, s0.y_m), ahead),
        speed_m_s=m.reference.speed_m_s if "speed_m_s" in given else 1.0,
        speed_given="speed_m_s" in given,
    )
    return dataclasses.replace(m, reference=ref)


def with_plan(m: Mission, plan: planfile.Plan, cruise_m_s: float | None) -> Mission:
    """``m`` with the autopilot's mission in: its waypoints, fence and speed (its first
    DO_CHANGE_SPEED, else the YAML's ``reference.speed_m_s``, else ``cruise_m_s``). Raises
    MissionError when none sets a speed."""
    ref = m.reference
    given = ref.speed_m_s if ref.speed_given else None
    speed = plan.speed_m_s or given or cruise_m_s
    if not speed:
        raise MissionError(
            plan.source,
            "",
            "no speed: the mission has no DO_CHANGE_SPEED, the YAML no reference.speed_m_s, "
            "and the autopilot no cruise speed",
        )
    ref = dataclasses.replace(
        ref, waypoints_m=(), waypoints_deg=plan.waypoints_deg, speed_m_s=speed,
        fence_deg=plan.fences,
    )  # fmt: skip
    return dataclasses.replace(m, reference=ref)


def _with_file(
    m: Mission, given: Mapping[str, Any], loader: _Loader
) -> tuple[Mission, tuple[str, ...]]:
    """The mission with ``reference.file`` read in: its path as ``waypoints_deg``, its speed,
    its fence; and the lines naming what it skipped.

    The path's speed is the file's first MAV_CMD_DO_CHANGE_SPEED (the autopilot flies it),
    else ``reference.speed_m_s`` when given, else a ``.plan``'s ``mission.cruiseSpeed``
    (QGroundControl's planning speed, which is not sent to the vehicle)."""
    ref = m.reference
    if "shape" in given and ref.shape != "waypoints":
        raise loader.fail(
            "reference.shape", f"must be waypoints with reference.file (got {ref.shape})"
        )
    if "mode" in given and ref.mode != "path":
        raise loader.fail(
            "reference.mode",
            f"must be path with reference.file: its waypoints are a path (got {ref.mode})",
        )
    for key in ("waypoints_m", "waypoints_deg", "segments", "circle"):
        if key in given:
            raise loader.fail(
                f"reference.{key}", "give reference.file or the reference's own geometry, not both"
            )
    if m.service.anchor != "origin":
        raise loader.fail(
            "service.anchor",
            "must be origin with reference.file: its positions are geographic, "
            f"projected about the autopilot's origin (got {m.service.anchor})",
        )
    path = Path(m.source).parent / ref.file
    try:
        plan = planfile.read(path)
    except planfile.PlanError as exc:
        raise MissionError(exc.source, exc.where, exc.message) from None
    except OSError as exc:
        raise loader.fail("reference.file", f"cannot read {path}: {exc.strerror or exc}") from None
    except ValueError as exc:
        raise loader.fail("reference.file", str(exc)) from None
    for i, (a, b) in enumerate(zip(plan.waypoints_deg, plan.waypoints_deg[1:], strict=False)):
        if a == b:  # the path's builder would blame the mission's reference
            raise MissionError(
                str(path), "", f"waypoints {i} and {i + 1} coincide (at {a[0]:g}, {a[1]:g})"
            )
    notes = list(plan.notes)
    if plan.speed_m_s is not None:
        speed = plan.speed_m_s
        if ref.speed_m_s > 0.0 and ref.speed_m_s != speed:
            notes.append(
                f"{m.source}: reference.speed_m_s: {ref.speed_m_s:g} m/s is not used: "
                f"{path}'s {plan.speed_from} (DO_CHANGE_SPEED) sets {speed:g} m/s"
            )
    elif ref.speed_m_s > 0.0:
        speed = ref.speed_m_s
    elif plan.cruise_speed_m_s is not None:
        speed = plan.cruise_speed_m_s
    else:
        raise loader.fail(
            "reference.speed_m_s",
            f"must be given (> 0): {path} sets no speed (no MAV_CMD_DO_CHANGE_SPEED)",
        )
    from vfmav import geo  # the start is checked against the fence as the offline build has it

    h = m.sitl.home
    home = geo.Home(h.lat_deg, h.lon_deg, h.alt_m)
    s0 = m.vehicle.start
    for fence, ob in zip(plan.fences, planfile.fence_obstacles(plan.fences, home), strict=True):
        if isinstance(ob, Inclusion) and not ob.polygon.contains(s0.x_m, s0.y_m):
            source, _, where = fence.where.rpartition(": ")
            raise MissionError(
                source,
                where,
                f"the vehicle starts outside this inclusion fence (vehicle.start at "
                f"{s0.x_m:g}, {s0.y_m:g} m from sitl.home)",
            )
    ref = dataclasses.replace(
        ref,
        mode="path",
        shape="waypoints",
        waypoints_deg=plan.waypoints_deg,
        speed_m_s=speed,
        fence_deg=plan.fences,
    )
    return dataclasses.replace(m, reference=ref), tuple(notes)


NAME_MAX = 100
"""The longest mission (or vehicle) name: file names are made of it."""


def check_file_name(name: str, where: str, fail: Callable[[str, str], Exception]) -> None:
    """A name files are named after: no path in it, nothing a file system refuses."""
    if (
        not name
        or name.startswith(".")
        or len(name) > NAME_MAX
        or any(ch in "/\\" or ord(ch) < 32 for ch in name)
    ):
        raise fail(
            where,
            f"must be usable as a file name (1-{NAME_MAX} characters, no / or \\, no control "
            f"characters, not starting with .), got {name!r}",
        )


def _check(m: Mission, loader: _Loader) -> None:
    """Cross-field checks, each naming the field it is about."""
    from itertools import pairwise

    from vfmav import geo  # waypoints in degrees are projected as the offline build does

    check_file_name(m.name, "name", loader.fail)
    for key, pose in (("reference.start", m.reference.start), ("vehicle.start", m.vehicle.start)):
        turn = pose.heading_rad
        if abs(turn) > 2.0 * math.pi + 1e-9:
            raise loader.fail(
                f"{key}.heading_rad",
                f"{turn:g} rad is more than a turn: degrees? ({turn:g} degrees is "
                f"{math.radians(turn):.4g} rad; write {turn:g}*pi/180)",
            )
    for key, seed in (("sim.seed", m.sim.seed), ("sitl.seed", m.sitl.seed)):
        if seed < 0:
            raise loader.fail(key, f"must be >= 0 (got {seed})")
    svc = m.service
    if svc.loop_delay_warn_s > svc.loop_delay_max_s:
        raise loader.fail(
            "service.loop_delay_warn_s",
            f"is above loop_delay_max_s ({svc.loop_delay_warn_s:g} > "
            f"{svc.loop_delay_max_s:g} s): the warning would never come before the stop",
        )
    if m.avoidance.enabled and m.avoidance.scanner.range_m <= m.avoidance.d_saf_m:
        raise loader.fail(
            "avoidance.scanner.range_m",
            f"must be above avoidance.d_saf_m ({m.avoidance.scanner.range_m:g} <= "
            f"{m.avoidance.d_saf_m:g} m): the repulsion acts only within the range it sees",
        )
    if m.sim.duration_s * m.sim.rate_hz < 1.0:
        raise loader.fail(
            "sim.rate_hz",
            f"{m.sim.rate_hz:g} Hz over sim.duration_s {m.sim.duration_s:g} s is not one step",
        )
    if m.avoidance.detour_max_m > 0.0 and m.guidance.form == "paper":
        raise loader.fail(
            "avoidance.detour_max_m",
            "needs guidance.form: autopilot (the paper's form keeps the paper's push)",
        )
    ref = m.reference
    if ref.mode == "trajectory" and ref.shape != "curve":
        raise loader.fail("reference.shape", "a trajectory must be a curve (give segments)")
    # the largest |omega_r| of a reference that moves (for eq. 16 below), and where it is
    omega_max, omega_where = 0.0, ""
    if ref.shape == "curve":
        if not ref.segments:
            raise loader.fail("reference.segments", "a curve needs at least one segment")
        t0 = 0.0
        for i, seg in enumerate(ref.segments):
            if seg.duration_s is None and i != len(ref.segments) - 1:
                raise loader.fail(
                    f"reference.segments[{i}].duration_s",
                    "only the last segment may leave its duration out",
                )
            if seg.duration_s is None and t0 >= m.sim.duration_s:
                raise loader.fail(
                    f"reference.segments[{i}].duration_s",
                    f"left out, but the segments before it already fill "
                    f"sim.duration_s ({m.sim.duration_s:g} s)",
                )
            t1 = t0 + (seg.duration_s if seg.duration_s is not None else m.sim.duration_s - t0)
            # sampled every <= 0.05 s (at most 2001 samples), ends and midpoint included
            n = 2 * min(1000, max(16, math.ceil((t1 - t0) / 0.1)))
            try:
                peak = max(abs(seg.yaw_rate_rad_s(t0 + (t1 - t0) * j / n)) for j in range(n + 1))
            except expr.ExpressionError as exc:
                raise loader.fail(f"reference.segments[{i}].yaw_rate_rad_s", str(exc)) from None
            if seg.speed_m_s > 0.0 and peak > omega_max:  # at speed 0 there is no circle
                omega_max, omega_where = peak, f"reference.segments[{i}]"
            t0 = t1
        if all(seg.speed_m_s == 0.0 for seg in ref.segments):
            raise loader.fail(
                "reference.segments", "every segment has speed 0: the curve has no length"
            )
    elif ref.shape == "waypoints":
        if ref.waypoints_m and ref.waypoints_deg:
            raise loader.fail(
                "reference.waypoints_deg", "give waypoints_m or waypoints_deg, not both"
            )
        key = "waypoints_deg" if ref.waypoints_deg else "waypoints_m"
        if len(ref.waypoints_deg or ref.waypoints_m) < 2:
            raise loader.fail(f"reference.{key}", "a waypoint path needs at least two waypoints")
        for i, (lat, lon) in enumerate(ref.waypoints_deg):
            if not -90.0 <= lat <= 90.0:
                raise loader.fail(
                    f"reference.waypoints_deg[{i}]",
                    f"latitude must be within -90..90 (got {lat:g})",
                )
            if not -180.0 <= lon <= 180.0:
                raise loader.fail(
                    f"reference.waypoints_deg[{i}]",
                    f"longitude must be within -180..180 (got {lon:g})",
                )
        if ref.speed_m_s <= 0.0:
            raise loader.fail("reference.speed_m_s", "must be > 0 for a waypoint path")
        if ref.waypoints_deg and m.service.anchor != "origin":
            raise loader.fail(
                "service.anchor",
                "must be origin with reference.waypoints_deg: its positions are geographic",
            )
        if ref.corner_radius_m > 0.0:  # a rounded corner is an arc at omega_r = v / radius
            h = m.sitl.home
            home = geo.Home(h.lat_deg, h.lon_deg, h.alt_m)
            pts = ref.waypoints_m or tuple(geo.to_ned(home, *p) for p in ref.waypoints_deg)
            legs = [(b[0] - a[0], b[1] - a[1]) for a, b in pairwise(pts) if a != b]
            if any(
                abs(math.remainder(math.atan2(v[1], v[0]) - math.atan2(u[1], u[0]), math.tau))
                >= 1e-9
                for u, v in pairwise(legs)
            ):
                omega_max = ref.speed_m_s / ref.corner_radius_m
                omega_where = "the corners (reference.corner_radius_m)"
    elif ref.shape == "circle":
        if ref.circle is None:
            raise loader.fail("reference.circle", "a circle path needs centre_m and radius_m")
        if ref.speed_m_s <= 0.0:
            raise loader.fail("reference.speed_m_s", "must be > 0 for a circle path")
        omega_max, omega_where = ref.speed_m_s / ref.circle.radius_m, "reference.circle"
    # eq. 16: without Fc the vehicle holds a circle at the steady offset
    # r_s = r omega_r^2 / (k - omega_r^2), which exists only for k > omega_r^2
    g = m.guidance
    if not g.centripetal and omega_max > 0.0 and g.k <= omega_max**2:
        raise loader.fail(
            "guidance.k",
            f"k must exceed omega_r^2 = {omega_max**2:.4g} (eq. 16) when guidance.centripetal "
            f"is false (got {g.k:g}; |omega_r| reaches {omega_max:.4g} rad/s in {omega_where})",
        )
    lim = m.vehicle.limits
    if m.vehicle.steering == "ackermann" and lim.turn_radius_min_m <= 0.0:
        raise loader.fail(
            "vehicle.limits.turn_radius_min_m",
            "must be > 0 for steering: ackermann (the least turn radius, m)",
        )
    if lim.speed_min_m_s > lim.speed_max_m_s:
        raise loader.fail(
            "vehicle.limits.speed_min_m_s",
            f"is above speed_max_m_s ({lim.speed_min_m_s:g} > {lim.speed_max_m_s:g})",
        )
    if not 1 <= m.avoidance.scanner.beams <= 10000:
        raise loader.fail(
            "avoidance.scanner.beams", f"must be 1..10000 (got {m.avoidance.scanner.beams})"
        )
    for i, ob in enumerate(m.obstacles):
        kinds = [k for k in ("circle", "polygon", "inclusion") if getattr(ob, k) is not None]
        if len(kinds) != 1:
            raise loader.fail(
                f"obstacles[{i}]",
                "give exactly one of circle or polygon (exclusion) or inclusion"
                + (f" (got {' and '.join(kinds)})" if kinds else ""),
            )
        for kind in ("polygon", "inclusion"):
            poly = getattr(ob, kind)
            if poly is not None:
                _check_polygon(loader, f"obstacles[{i}].{kind}.vertices_m", poly.vertices_m)
    s0 = m.vehicle.start
    for i, ob in enumerate(m.obstacles):
        c = ob.circle
        if c is not None and math.hypot(s0.x_m - c.centre_m[0], s0.y_m - c.centre_m[1]) < (
            c.radius_m
        ):
            raise loader.fail(
                f"obstacles[{i}].circle",
                f"the vehicle starts inside this obstacle (at {s0.x_m:g}, {s0.y_m:g} m)",
            )
        if ob.polygon is not None and Polygon(ob.polygon.vertices_m).contains(s0.x_m, s0.y_m):
            raise loader.fail(
                f"obstacles[{i}].polygon.vertices_m",
                f"the vehicle starts inside this obstacle (at {s0.x_m:g}, {s0.y_m:g} m)",
            )
        if ob.inclusion is not None and not Polygon(ob.inclusion.vertices_m).contains(
            s0.x_m, s0.y_m
        ):
            raise loader.fail(
                f"obstacles[{i}].inclusion.vertices_m",
                f"the vehicle starts outside this inclusion fence (at {s0.x_m:g}, {s0.y_m:g} m)",
            )
    for i, ds in enumerate(m.sitl.distance_sensors):
        if not 0 <= ds.orientation <= 7:
            raise loader.fail(
                f"sitl.distance_sensors[{i}].orientation",
                f"must be 0..7 (45-degree steps clockwise from the nose), got {ds.orientation}",
            )
        if ds.min_m >= ds.max_m:
            raise loader.fail(f"sitl.distance_sensors[{i}].min_m", "must be below max_m")
    scan = m.sitl.obstacle_distance
    if not 1 <= scan.bins <= 72:
        raise loader.fail("sitl.obstacle_distance.bins", f"must be 1..72 (got {scan.bins})")
    if scan.min_m >= scan.max_m:
        raise loader.fail("sitl.obstacle_distance.min_m", "must be below max_m")
    if scan.bins * scan.increment_deg > 360.0:
        raise loader.fail(
            "sitl.obstacle_distance.increment_deg", "bins * increment_deg exceeds 360"
        )
    if m.sim.duration_s * m.sim.rate_hz > 5e7:
        raise loader.fail("sim.duration_s", "too many steps (duration_s * rate_hz > 5e7)")
