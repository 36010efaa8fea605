"""The SITL's autopilot, sans I/O: an ArduPilot-Rover-like (or, with the ``px4``
personality, a PX4-rover-like) MAVLink vehicle; :mod:`sitl.personality` says how they differ.

:class:`Autopilot` owns simulated time (integer microseconds), the vehicle (the core's
:class:`~vfmav.model.Unicycle`), the world, the mode and arming state, the telemetry
schedule and the parameters. ``handle(msg, peer)`` takes one decoded message; ``step()``
advances physics one period and queues what is due (``move()`` then ``settle()``, which a
fleet calls apart so that every vehicle has moved before any senses). Everything it wants
to send is put in :attr:`outbox` as ``(message, peer or None for everyone)``; the server
does the I/O. Its :attr:`world` is the mission's at the present time (moving obstacles
moved); :attr:`bodies`, when set, adds other bodies (a fleet's other vehicles) to what its
sensors see.
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace
from typing import Any

import numpy as np

from sitl import sensors
from sitl.missions import MissionStore
from sitl.personality import (
    PERSONALITIES,
    PX4_OFFBOARD_STREAM_S,
    PX4_STREAM_GAP_S,
    PX4_WHEEL_BASE_M,
    Param,
    Target,
)
from vfmav.geo import Home
from vfmav.geometry import arc
from vfmav.mavlink import codec as mc
from vfmav.mavlink.link import Peer
from vfmav.mission import DistanceSensorSpec, ObstacleScanSpec
from vfmav.model import (
    NO_WANDER,
    Estimate,
    Unicycle,
    UnicycleState,
    Wander,
    lateral_error,
    measure,
)
from vfmav.world import Circle, World, obstacles_from

log = logging.getLogger(__name__)
mav = mc.mav

CONTROL_WARN_S = 5.0
"""At most one "ignoring setpoints" STATUSTEXT per source (or per reason) in this much
simulated time."""

# message ids and their default intervals (us); 0 = only on request
ID = {
    name: getattr(mav, f"MAVLINK_MSG_ID_{name}")
    for name in (
        "HEARTBEAT",
        "SYS_STATUS",
        "GPS_RAW_INT",
        "ATTITUDE",
        "GLOBAL_POSITION_INT",
        "LOCAL_POSITION_NED",
        "HOME_POSITION",
        "GPS_GLOBAL_ORIGIN",
        "DISTANCE_SENSOR",
        "OBSTACLE_DISTANCE",
    )
}
DEFAULT_INTERVAL_US = {
    "HEARTBEAT": 1_000_000,
    "SYS_STATUS": 1_000_000,
    "GPS_RAW_INT": 200_000,
    "ATTITUDE": 100_000,
    "GLOBAL_POSITION_INT": 200_000,
    "LOCAL_POSITION_NED": 200_000,
    "HOME_POSITION": 0,
    "GPS_GLOBAL_ORIGIN": 0,
    "DISTANCE_SENSOR": 100_000,
    "OBSTACLE_DISTANCE": 100_000,  # when asked for (sitl.obstacle_distance.rate_hz)
}
ORDER = (
    "HEARTBEAT",
    "SYS_STATUS",
    "GPS_RAW_INT",
    "GLOBAL_POSITION_INT",
    "DISTANCE_SENSOR",
    "OBSTACLE_DISTANCE",
    "ATTITUDE",
    "LOCAL_POSITION_NED",
)
"""Within one instant ATTITUDE precedes LOCAL_POSITION_NED: the pose frame ends a burst."""
STREAM_GROUPS = {  # REQUEST_DATA_STREAM groups as ArduPilot maps them
    mav.MAV_DATA_STREAM_EXTENDED_STATUS: ("SYS_STATUS", "GPS_RAW_INT"),
    mav.MAV_DATA_STREAM_POSITION: ("GLOBAL_POSITION_INT", "LOCAL_POSITION_NED"),
    mav.MAV_DATA_STREAM_EXTRA1: ("ATTITUDE",),
    mav.MAV_DATA_STREAM_EXTRA3: ("DISTANCE_SENSOR", "OBSTACLE_DISTANCE"),
}
PARAM_REAL32 = mav.MAV_PARAM_TYPE_REAL32
SERVO_FUNCTIONS = {
    "car": {"servo1": 26.0, "servo3": 70.0},  # GroundSteering, Throttle
    "skid": {"servo1": 73.0, "servo3": 74.0},  # ThrottleLeft, ThrottleRight (and a unicycle)
}
"""SERVO1/3_FUNCTION as ArduPilot Rover sets them for each steering."""
PROXIMITY_MAX_M = sensors.PROXIMITY_MAX_M

_DRAWS: dict[tuple[int, int], tuple[float, ...]] = {}


def noise_draws(seed: int, t_us: int, index: int = 0, of: int = 1) -> tuple[float, ...]:
    """The estimate's five standard-normal draws at simulated instant ``t_us`` (x, y, vx, vy,
    heading), from ``(seed, t_us)`` alone: the same in every run whatever came before. The
    vehicles of a fleet that share a seed (``of`` of them) step together and each reads its
    own five (the ``index``-th) of one draw of the instant, so their errors are independent
    for the price of one generator (seeding one costs about 16 us; the last few instants are
    kept); the first five are a lone vehicle's."""
    key = (seed, t_us)
    draws = _DRAWS.get(key)
    if draws is None or len(draws) < 5 * of:
        if len(_DRAWS) >= 256:
            _DRAWS.clear()
        # the first draws of a longer run of them are those of a shorter one
        draws = _DRAWS[key] = tuple(np.random.default_rng(key).standard_normal(5 * of).tolist())
    return draws[5 * index : 5 * index + 5]


@dataclass(frozen=True)
class VehicleConfig:
    vehicle: Unicycle
    start: UnicycleState
    world: World
    home: Home
    distance_sensors: tuple[DistanceSensorSpec, ...]
    scan: ObstacleScanSpec
    estimate: Estimate
    guided_timeout_s: float
    physics_rate_hz: float
    seed: int
    system_id: int = 1
    autopilot: str = "ardupilot"
    """The personality: ``ardupilot`` or ``px4`` (:mod:`sitl.personality`)."""
    proximity: str = "none"
    """``ardupilot``: sectors as ArduPilot's proximity library reports them (see
    :class:`vfmav.mission.SitlSpec`)."""
    loop_rate_hz: float = 0.0
    """ArduPilot's SCHED_LOOP_RATE: a message interval under 1.25 loop periods is denied, as
    ArduPilot's cap_message_interval does (50 Hz at a 50 Hz loop); 0 = any rate."""
    noise_stream: tuple[int, int] = (0, 1)
    """This vehicle's place among the vehicles of a fleet that share its ``seed``, and how
    many they are: each reads errors of its own (:func:`noise_draws`, :class:`Wander`)."""


Outgoing = tuple[Any, Peer | None]
Measured = tuple[float, float, float, float, float]
"""The reported x, y, vx, vy (m, m/s) and heading (rad)."""
Bodies = Callable[["Autopilot", float], tuple[Circle, ...]]
"""Other bodies the vehicle's sensors see within a range (m) of it, at its present time."""


class Autopilot:
    def __init__(self, cfg: VehicleConfig, codec: mc.Codec) -> None:
        self.cfg = cfg
        self.codec = codec
        self.m = codec.mav
        self.dt_us = max(1, round(1e6 / cfg.physics_rate_hz))
        self.t_us = 0
        self.state = cfg.start
        self.vehicle = cfg.vehicle
        self._exact_for: Unicycle | None = None
        self._exact = False
        self.noise = cfg.estimate
        self._noise_at: tuple[int, tuple[float, ...]] = (-1, ())
        self._wander: tuple[Estimate, Wander] | None = None
        self._lateral = 0.0  # the velocity's lateral error from acceleration (m/s)
        self._measured: tuple[int, UnicycleState, Estimate, Measured] | None = None
        self.persona = PERSONALITIES[cfg.autopilot]()
        self.guided_timeout_s = self.persona.guided_timeout_s or cfg.guided_timeout_s
        self.params: dict[str, Param] = self.persona.params
        self.armed = False
        self.mode = self.persona.initial_mode
        self.target = Target(0.0)
        self.last_setpoint_us: int | None = None
        self.stream_since_us: int | None = None
        """PX4: when the present stream of valid setpoints (> 2 Hz, any mode) began."""
        self._stream_last_us: int | None = None
        self._text_warned: dict[str, int] = {}
        self.timed_out = False
        self.world = cfg.world
        """The world at the present time: ``cfg.world`` moved to it when anything moves (for
        the sensors and the collisions)."""
        self._world_moves = cfg.world.moving
        self.bodies: Bodies | None = None
        """Set by a fleet: the other vehicles as circles, which the sensors see too (they
        collide by the fleet's rule, not as obstacles)."""
        self.colliding = [False] * len(cfg.world.obstacles)
        self.collisions = 0
        self.avoid_enable = 3.0  # ArduPilot Rover's AVOID_ENABLE default
        self.default_interval_us = dict(DEFAULT_INTERVAL_US)
        """Each stream's rate when asked for at its default (interval 0)."""
        self.default_interval_us["OBSTACLE_DISTANCE"] = round(1e6 / cfg.scan.rate_hz)
        self.interval_us = dict(self.default_interval_us)
        # no autopilot streams OBSTACLE_DISTANCE unasked (ArduPilot has none at all): the scan
        # and its ray casts only once a client asks for it (vfmav run does when avoiding)
        self.interval_us["OBSTACLE_DISTANCE"] = 0
        if cfg.distance_sensors:
            self.interval_us["DISTANCE_SENSOR"] = round(
                1e6 / max(s.rate_hz for s in cfg.distance_sensors)
            )
        if cfg.proximity == "ardupilot":  # SR0_EXTRA3's 1 Hz; no OBSTACLE_DISTANCE at all
            self.interval_us["DISTANCE_SENSOR"] = 1_000_000
            self.interval_us["OBSTACLE_DISTANCE"] = -1
        self.next_due = {k: 0 for k in self.interval_us}
        self._next_any = 0
        """The earliest time any stream is due (telemetry is checked every physics step)."""
        self.outbox: list[Outgoing] = []
        self.counters = {
            "setpoints": 0,
            "setpoints_ignored": 0,  # not armed in GUIDED, or a setpoint Rover cannot follow
            "setpoints_not_in_control": 0,  # from a source other than the controlling one
            "commands": 0,
            "foreign": 0,
        }
        self.controller: tuple[int, int] | None = None
        """(system, component) whose setpoints steer the vehicle: the first to send an
        accepted one after it was armed in GUIDED; released when it leaves GUIDED or is
        disarmed. Every other source's setpoints are ignored (with a STATUSTEXT)."""
        self._control_warned: dict[tuple[int, int], int] = {}
        self._peers_seen: set[Peer] = set()
        self.missions = MissionStore(codec, self.send, time.monotonic)
        """Missions, fences and rally points as uploaded (the mission protocol)."""
        self.on_setpoint: Callable[[], None] | None = None
        self.hold_start = False
        """Keep the vehicle in its start state (speed included) while time runs, until it is
        first armed in the guided mode: the PX4 personality's lockstep (see
        :attr:`loop_closed`), so that its mission starts as the ArduPilot one does."""
        self.end_s: float | None = None
        """Simulated time the run stops at (the server's ``duration_s``): merged steps end
        there as a step taken period by period would."""
        self._boot()

    # -- helpers ----------------------------------------------------------------------------
    @property
    def t_s(self) -> float:
        return self.t_us / 1e6

    @property
    def time_boot_ms(self) -> int:
        return (self.t_us // 1000) & 0xFFFFFFFF

    @property
    def guided_active(self) -> bool:
        return self.armed and self.mode == self.persona.guided_mode

    @property
    def loop_closed(self) -> bool:
        """Lockstep's frozen time may start: once the vehicle is armed in GUIDED (ArduPilot);
        at once for PX4, whose OFFBOARD can only be entered after a setpoint stream on
        simulated time (its runs then repeat only from the moment it is armed)."""
        return self.guided_active or self.persona.kind == "px4"

    @property
    def streaming(self) -> bool:
        """PX4's offboard signal: setpoints at > 2 Hz for at least the last second."""
        if self.stream_since_us is None or self._stream_last_us is None:
            return False
        fresh = self.t_us - self._stream_last_us <= PX4_STREAM_GAP_S * 1e6
        return fresh and self._stream_last_us - self.stream_since_us >= PX4_OFFBOARD_STREAM_S * 1e6

    def heading_estimate(self) -> float:
        """The heading the autopilot's own loops steer with: the truth plus its bias."""
        return self.state.heading_rad + self.noise.heading_bias_rad

    def send(self, msg: Any, peer: Peer | None = None) -> None:
        self.outbox.append((msg, peer))

    def statustext(self, severity: int, text: str) -> None:
        log.info("STATUSTEXT %s", text)
        self.send(self.m.statustext_encode(severity, text.encode()[:50]))

    def _announce(self) -> None:
        """A heartbeat at once on a change of mode or arming (and its 1 Hz ones go on)."""
        self.send(self._telemetry("HEARTBEAT")[0])

    def _boot(self) -> None:
        self.statustext(
            mav.MAV_SEVERITY_INFO, f"vfmav-sitl: unicycle rover ready ({self.persona.kind})"
        )
        self.send(self._origin())
        self.send(self._home())

    # -- inputs -----------------------------------------------------------------------------
    def greet(self, peer: Peer) -> None:
        """A new link hears who we are at once, not within 1 s."""
        if peer not in self._peers_seen:
            self._peers_seen.add(peer)
            self.send(self._telemetry("HEARTBEAT")[0], peer)

    def handle(self, msg: Any, peer: Peer) -> None:
        self.greet(peer)
        kind = msg.get_type()
        target = getattr(msg, "target_system", None)
        if target is not None and target not in (0, self.cfg.system_id):
            self.counters["foreign"] += 1
            return
        tc = getattr(msg, "target_component", None)
        if tc is not None and tc not in (0, mc.MAV_COMP_ID_AUTOPILOT1):
            return
        handler = getattr(self, f"_on_{kind.lower()}", None)
        if handler is not None:
            handler(msg, peer)

    def _ack(self, msg: Any, peer: Peer, result: int) -> None:
        self.send(
            self.m.command_ack_encode(
                msg.command, result, 0, 0, msg.get_srcSystem(), msg.get_srcComponent()
            ),
            peer,
        )

    def _on_command_long(self, msg: Any, peer: Peer) -> None:
        self.counters["commands"] += 1
        cmd = int(msg.command)
        ok, denied = mav.MAV_RESULT_ACCEPTED, mav.MAV_RESULT_DENIED
        if cmd == mav.MAV_CMD_COMPONENT_ARM_DISARM:
            want = msg.param1 > 0.5
            if want and not self.armed and not self._offboard_ready():
                self.statustext(mav.MAV_SEVERITY_CRITICAL, "Arming denied: no offboard signal")
                self._ack(msg, peer, denied)
                return
            if want != self.armed:
                self.armed = want
                self.statustext(
                    mav.MAV_SEVERITY_INFO, "Arming motors" if want else "Disarming motors"
                )
                self._announce()
                if want:
                    self.timed_out = False
                    self.last_setpoint_us = None
                else:
                    self._release_control()
            self._ack(msg, peer, ok)
        elif cmd == mav.MAV_CMD_DO_SET_MODE:
            mode = self.persona.mode_from_command(msg.param1, msg.param2, msg.param3)
            self._ack(msg, peer, ok if self.set_mode(mode) else denied)
        elif cmd == mav.MAV_CMD_SET_MESSAGE_INTERVAL:
            self._ack(msg, peer, ok if self.set_interval(int(msg.param1), msg.param2) else denied)
        elif cmd == mav.MAV_CMD_REQUEST_MESSAGE:
            name = self._name(int(msg.param1))
            if name is None:
                self._ack(msg, peer, denied)
            else:
                self._ack(msg, peer, ok)
                for out in self._telemetry(name):
                    self.send(out, peer)
        elif cmd == mav.MAV_CMD_GET_HOME_POSITION:
            self._ack(msg, peer, ok)
            self.send(self._home(), peer)
        else:
            self._ack(msg, peer, mav.MAV_RESULT_UNSUPPORTED)

    def _on_mission_count(self, msg: Any, peer: Peer) -> None:
        self.missions.on_count(msg, peer)

    def _on_mission_item_int(self, msg: Any, peer: Peer) -> None:
        self.missions.on_item(msg, peer)

    def _on_mission_request_list(self, msg: Any, peer: Peer) -> None:
        self.missions.on_request_list(msg, peer)

    def _on_mission_request_int(self, msg: Any, peer: Peer) -> None:
        self.missions.on_request(msg, peer)

    def _on_mission_request(self, msg: Any, peer: Peer) -> None:
        self.missions.on_request(msg, peer)  # answered with MISSION_ITEM_INT, as ArduPilot does

    def _on_mission_clear_all(self, msg: Any, peer: Peer) -> None:
        self.missions.on_clear_all(msg, peer)

    def _on_timesync(self, msg: Any, peer: Peer) -> None:
        if int(msg.tc1) == 0:  # a request: answer with our clock (ns since boot), echo ts1
            self.send(self.m.timesync_encode(self.t_us * 1000, int(msg.ts1)), peer)

    def _on_set_mode(self, msg: Any, peer: Peer) -> None:
        self.set_mode(int(msg.custom_mode))

    def _on_request_data_stream(self, msg: Any, peer: Peer) -> None:
        rate = int(msg.req_message_rate)
        groups = (
            STREAM_GROUPS.values()
            if msg.req_stream_id == mav.MAV_DATA_STREAM_ALL
            else [STREAM_GROUPS.get(int(msg.req_stream_id), ())]
        )
        for names in groups:
            for name in names:
                if name == "OBSTACLE_DISTANCE" and self.cfg.proximity == "ardupilot":
                    continue  # ArduPilot has no such stream
                if not msg.start_stop or rate <= 0:
                    self.interval_us[name] = -1
                else:
                    self._schedule(name, round(1e6 / rate))

    def _on_param_request_list(self, msg: Any, peer: Peer) -> None:
        for i, name in enumerate(self.params):
            self.send(self._param_value(name, i), peer)

    def _on_param_request_read(self, msg: Any, peer: Peer) -> None:
        names = list(self.params)
        name = _param_name(msg.param_id)
        if msg.param_index >= 0 and msg.param_index < len(names) and not name:
            name = names[msg.param_index]
        if name in self.params:
            self.send(self._param_value(name, names.index(name)), peer)

    def _on_param_set(self, msg: Any, peer: Peer) -> None:
        name = _param_name(msg.param_id)
        spec = self.params.get(name)
        if spec is None:
            self.statustext(mav.MAV_SEVERITY_WARNING, f"unknown parameter {name}"[:50])
            return
        value = float(msg.param_value)
        if spec.fixed is not None or spec.read_only:
            self.statustext(mav.MAV_SEVERITY_WARNING, f"{name} is read-only here"[:50])
        elif not math.isfinite(value) or value < 0.0:
            self.statustext(mav.MAV_SEVERITY_WARNING, f"{name}: bad value {value}"[:50])
        else:
            self.set_param(name, value)
        names = list(self.params)
        self.send(self._param_value(name, names.index(name)))

    def _on_set_position_target_local_ned(self, msg: Any, peer: Peer) -> None:
        if self.persona.kind == "ardupilot" and not self.guided_active:
            self.counters["setpoints_ignored"] += 1  # Rover reads setpoints only in GUIDED
            return
        target = self.persona.setpoint(msg, self.heading_estimate())
        if isinstance(target, str):
            self.counters["setpoints_ignored"] += 1
            if target:
                self._say_once(target)
            return
        self._stream_setpoint()
        if not self.guided_active:
            self.counters["setpoints_ignored"] += 1
            return
        source = (int(msg.get_srcSystem()), int(msg.get_srcComponent()))
        if self.controller is not None and source != self.controller:
            self._not_in_control(source)
            return
        if self.controller is None:
            self.controller = source
            log.info("%s: %d/%d has control", self.mode_name, *source)
        self.target = target
        self.last_setpoint_us = self.t_us
        self.timed_out = False
        self.counters["setpoints"] += 1
        if self.on_setpoint is not None:
            self.on_setpoint()

    def _stream_setpoint(self) -> None:
        """A valid setpoint arrived (in any mode): PX4 counts it toward its offboard signal."""
        last = self._stream_last_us
        if last is None or self.t_us - last > PX4_STREAM_GAP_S * 1e6:
            self.stream_since_us = self.t_us
        self._stream_last_us = self.t_us

    def _offboard_ready(self) -> bool:
        """PX4 enters OFFBOARD, or arms in it, only with a live setpoint stream."""
        if self.persona.kind != "px4" or self.mode != self.persona.guided_mode:
            return True
        return self.streaming

    @property
    def mode_name(self) -> str:
        return self.persona.modes.get(self.mode, f"mode {self.mode}")

    def _say_once(self, text: str) -> None:
        """A warning STATUSTEXT, at most once per :data:`CONTROL_WARN_S` for the same text."""
        last = self._text_warned.get(text)
        if last is not None and self.t_us - last < CONTROL_WARN_S * 1e6:
            return
        self._text_warned[text] = self.t_us
        self.statustext(mav.MAV_SEVERITY_WARNING, text)

    def _not_in_control(self, source: tuple[int, int]) -> None:
        self.counters["setpoints_not_in_control"] += 1
        last = self._control_warned.get(source)
        if last is not None and self.t_us - last < CONTROL_WARN_S * 1e6:
            return
        if len(self._control_warned) >= 256:  # a flood of made-up sources: bounded
            self._control_warned.clear()
        self._control_warned[source] = self.t_us
        assert self.controller is not None
        src = f"{source[0]}/{source[1]}"
        ctl = f"{self.controller[0]}/{self.controller[1]}"
        text = f"ignoring setpoints from {src}: {ctl} has control"
        if len(text) > 50:  # STATUSTEXT holds 50 characters
            text = f"ignoring setpoints from {src}: {ctl} controls"
        self.statustext(mav.MAV_SEVERITY_WARNING, text)

    def _release_control(self) -> None:
        if self.controller is not None:
            log.info("%s: %d/%d no longer has control", self.mode_name, *self.controller)
        self.controller = None
        self._control_warned.clear()

    # -- state changes ----------------------------------------------------------------------
    def set_mode(self, custom_mode: int) -> bool:
        modes = self.persona.modes
        if custom_mode not in modes:
            return False
        if custom_mode != self.mode:
            px4_offboard = self.persona.kind == "px4" and custom_mode == self.persona.guided_mode
            if px4_offboard and not self.streaming:
                self.statustext(
                    mav.MAV_SEVERITY_CRITICAL, "Switching to Offboard is currently not available"
                )
                return False
            self._release_control()
            self.mode = custom_mode
            self.statustext(mav.MAV_SEVERITY_INFO, f"Mode {modes[custom_mode]}")
            self._announce()
            self.target = Target(0.0)
            self.last_setpoint_us = None
            self.timed_out = False
        return True

    def set_interval(self, msg_id: int, interval_us: float) -> bool:
        name = self._name(msg_id)
        if name is None or (name == "OBSTACLE_DISTANCE" and self.cfg.proximity == "ardupilot"):
            if name is not None:  # ArduPilot has no stream for it
                self.statustext(mav.MAV_SEVERITY_INFO, f"No ap_message for mavlink id ({msg_id})")
            return False
        loop = self.cfg.loop_rate_hz
        if self.persona.kind == "ardupilot" and loop > 0 and 0 < interval_us * 0.8 < 1e6 / loop:
            self.statustext(
                mav.MAV_SEVERITY_INFO,
                f"Requested rate for message ID {msg_id} too fast. Increase SCHED_LOOP_RATE",
            )
            return False
        if interval_us < 0:
            self.interval_us[name] = -1
        elif interval_us == 0:
            self.interval_us[name] = self.default_interval_us[name]
            self.next_due[name] = self.t_us
            self._next_any = min(self._next_any, self.t_us)
        else:
            self._schedule(name, int(interval_us))
        return True

    def _schedule(self, name: str, interval_us: int) -> None:
        """Streams fall on a common grid (a multiple of their interval), as an autopilot's
        fixed-rate loop sends them: messages of one rate leave in one burst."""
        interval = max(interval_us, self.dt_us)
        self.interval_us[name] = interval
        self.next_due[name] = -(-self.t_us // interval) * interval
        self._next_any = min(self._next_any, self.next_due[name])

    def _name(self, msg_id: int) -> str | None:
        for name, i in ID.items():
            if i == msg_id:
                return name
        return None

    def _field(self, key: str) -> float:
        lim, lags, n = self.vehicle.limits, self.vehicle.lags, self.noise
        car = lim.steering == "ackermann"
        if key.startswith("servo"):  # Rover's output functions for the steering
            return SERVO_FUNCTIONS["car" if car else "skid"][key]
        if key == "avoid_enable":
            return self.avoid_enable
        if key == "prx_type":
            return 10.0 if self.cfg.proximity == "ardupilot" else 0.0
        if key == "steer_angle":
            return math.atan2(PX4_WHEEL_BASE_M, lim.turn_radius_min_m) if car else math.pi / 2
        return {
            "lateral_accel": lim.lateral_accel_max_m_s2,
            "turn_radius": lim.turn_radius_min_m if car else 0.0,
            "speed_max": lim.speed_max_m_s,
            "accel_max": lim.accel_max_m_s2,
            "yaw_rate_max": lim.yaw_rate_max_rad_s,
            "speed_tau": lags.speed_tau_s,
            "yaw_rate_tau": lags.yaw_rate_tau_s,
            "yaw_accel_max": self.vehicle.inner.yaw_accel_max_rad_s2,
            "guided_timeout": self.guided_timeout_s,
            "position_noise": n.position_noise_m,
            "velocity_noise": n.velocity_noise_m_s,
            "heading_noise": n.heading_noise_rad,
            "heading_bias": n.heading_bias_rad,
        }[key]

    def param(self, name: str) -> float:
        """A parameter in the personality's unit (infinite: no limit)."""
        spec = self.params[name]
        if spec.fixed is not None:
            return spec.fixed
        return self._field(spec.key) * spec.scale

    def set_param(self, name: str, value: float) -> None:
        spec = self.params[name]
        key, value = spec.key, value / spec.scale
        lim, lags, n = self.vehicle.limits, self.vehicle.lags, self.noise
        if key == "speed_max":
            lim = replace(lim, speed_max_m_s=value)
        elif key == "accel_max":
            lim = replace(lim, accel_max_m_s2=value if value > 0 else math.inf)
        elif key == "yaw_rate_max":
            lim = replace(lim, yaw_rate_max_rad_s=value if value > 0 else math.inf)
        elif key == "avoid_enable":
            self.avoid_enable = float(round(value))
        elif key == "lateral_accel":
            lim = replace(lim, lateral_accel_max_m_s2=value if value > 0 else math.inf)
        elif key == "speed_tau":
            lags = replace(lags, speed_tau_s=value)
        elif key == "yaw_rate_tau":
            lags = replace(lags, yaw_rate_tau_s=value)
        elif key == "yaw_accel_max":
            inner = replace(self.vehicle.inner, yaw_accel_max_rad_s2=value or math.inf)
            self.vehicle = replace(self.vehicle, inner=inner)
        elif key == "guided_timeout":
            self.guided_timeout_s = max(value, 0.1)
        elif key == "position_noise":
            n = replace(n, position_noise_m=value)
        elif key == "velocity_noise":
            n = replace(n, velocity_noise_m_s=value)
        elif key == "heading_noise":
            n = replace(n, heading_noise_rad=value)
        elif key == "heading_bias":
            n = replace(n, heading_bias_rad=value)
        self.vehicle = replace(self.vehicle, limits=lim, lags=lags)
        self.noise = n

    def _param_value(self, name: str, index: int) -> Any:
        value = self.param(name)
        wire = value if math.isfinite(value) else 0.0  # 0 = no limit on the wire
        return self.m.param_value_encode(name.encode(), wire, PARAM_REAL32, len(self.params), index)

    # -- time -------------------------------------------------------------------------------
    def step(self) -> None:
        """Advance one physics period, then queue the telemetry that is due."""
        self.move()
        self.settle()

    def move(self, n: int = 1, traced: bool = False) -> list[tuple[float, float]] | None:
        """Physics over ``n`` periods (more than one only as :meth:`mergeable_steps` allows),
        the clock and the world with it. With ``traced`` and ``n`` > 1, returns the position
        at the end of each period (a fleet's separation is taken at every period)."""
        speed, rate = self._command()
        before = self.state.speed_m_s
        dt_s = self.dt_us / 1e6
        track: list[tuple[float, float]] | None = [] if traced and n > 1 else None
        if n == 1:
            if self.hold_start and self.guided_active:
                self.hold_start = False
            if not self.hold_start:
                self.state = self.vehicle.step(self.state, speed, rate, dt_s)
        elif self.exact_model():  # one exact arc (the positions on the way along it)
            s0 = self.state
            self.state = s = self.vehicle.step(s0, speed, rate, n * dt_s)
            if track is not None:
                for k in range(1, n):
                    x, y, _ = arc(s0.x_m, s0.y_m, s0.heading_rad, s.speed_m_s,
                                  s.yaw_rate_rad_s, k * dt_s)  # fmt: skip
                    track.append((x, y))
                track.append((s.x_m, s.y_m))
        else:  # the periods' sub-steps in one call: the floats of n steps
            self.state = self.vehicle.step(self.state, speed, rate, dt_s, n, track)
        if self.noise.velocity_coupling_s > 0.0:
            self._lateral = lateral_error(
                self.noise, self._lateral, self.state.speed_m_s - before, n * self.dt_us / 1e6
            )
        self.t_us += n * self.dt_us
        if self._world_moves:
            self.world = self.cfg.world.at(self.t_us / 1e6)
        return track

    def settle(self, merged: bool = False) -> None:
        """After :meth:`move`: collisions and the mission store's time-outs (not after merged
        steps, which have no obstacle to collide with and no upload under way), then the
        telemetry that is due."""
        if not merged:
            self._check_collisions()
            self.missions.tick()
        self.emit_due(self.t_us)

    def mergeable_steps(self) -> int:
        """How many physics periods may be merged into one from now, with the same floats as
        stepping them one by one: up to the next moment anything is due, the guided timeout
        or the end of the run (:attr:`end_s`), with an ArduPilot-style yaw-rate target, no
        obstacle (standing or moving) to collide with on the way, no mission upload under
        way and an estimate whose velocity error does not follow the acceleration; a model
        exact over any step moves along one arc, one with inner loops is stepped period by
        period in one call. 1 otherwise."""
        merge = (
            self.guided_active
            and not self.hold_start
            and not self.world.obstacles
            and self.target.bearing_rad is None
            and self.noise.velocity_coupling_s <= 0.0  # its lateral error steps per period
            and self.missions.upload is None  # its retries and give-up tick every period
        )
        if not merge:
            return 1
        dt = self.dt_us
        n = max(1, -(-(self._next_any - self.t_us) // dt))
        if self.last_setpoint_us is not None:
            # the first period at which _command finds the setpoint too old ends the step
            limit = self.guided_timeout_s * 1e6
            age = self.t_us - self.last_setpoint_us
            if age <= limit:
                n = min(n, int((limit - age) // dt) + 1)
        if self.end_s is not None:  # no period inside the step at or past the end
            while n > 1 and (self.t_us + (n - 1) * dt) / 1e6 >= self.end_s:
                n -= 1
        return int(n)

    def exact_model(self) -> bool:
        """``vehicle.exact_over_any_step``, worked out again only when the vehicle changes."""
        if self._exact_for is not self.vehicle:
            self._exact_for = self.vehicle
            self._exact = self.vehicle.exact_over_any_step
        return self._exact

    def advance(self) -> None:
        """Physics up to the next moment anything is due: one step, or the steps
        :meth:`mergeable_steps` allows merged into one. Lockstep's fast path (the server
        takes it only over a link without faults, whose delayed frames are released step by
        step): the command is held until the next pose frame is answered anyway."""
        n = self.mergeable_steps()
        self.move(n)
        self.settle(merged=n > 1)

    def idle(self, clock_us: int) -> None:
        """Time stands still (lockstep before the loop closes): telemetry keeps coming on
        the ``clock_us`` schedule, stamped with the frozen simulated time."""
        self.emit_due(clock_us)

    def restart_schedule(self) -> None:
        """Lockstep's time starts: each stream next due one of its intervals from now. The
        frames at this instant would repeat the stamp of the frozen ones the companion has
        seen (a pose it takes as not fresh, and leaves unanswered); the first pose frame after
        them is fresh, and awaited like every other."""
        self.next_due = {
            name: self.t_us + max(interval, 0) for name, interval in self.interval_us.items()
        }
        due = [self.next_due[n] for n, i in self.interval_us.items() if i > 0]
        self._next_any = min(due) if due else self.t_us

    def emit_due(self, clock_us: int) -> None:
        if clock_us < self._next_any:  # most physics steps: nothing is due
            return
        next_any = None
        for name in ORDER:
            interval = self.interval_us[name]
            if interval <= 0:
                continue
            due = self.next_due[name]
            if clock_us >= due:
                due += interval
                if due <= clock_us:  # behind (rate raised): no burst, back on the grid
                    due = clock_us - clock_us % interval + interval
                self.next_due[name] = due
                for msg in self._telemetry(name):
                    self.send(msg)
            next_any = due if next_any is None else min(next_any, due)
        self._next_any = next_any if next_any is not None else clock_us + 1_000_000

    def _command(self) -> tuple[float, float]:
        if not self.guided_active:
            return 0.0, 0.0
        if self.last_setpoint_us is None:
            return 0.0, 0.0
        if self.t_us - self.last_setpoint_us > self.guided_timeout_s * 1e6:
            if self.persona.kind == "px4":  # offboard lost: PX4's failsafe takes over
                self.statustext(mav.MAV_SEVERITY_CRITICAL, "Failsafe: offboard lost, holding")
                self.set_mode(self.persona.hold_mode)
            elif not self.timed_out:
                self.timed_out = True
                self.statustext(
                    mav.MAV_SEVERITY_WARNING,
                    f"target not received last {self.guided_timeout_s:g}secs, stopping",
                )
            return 0.0, 0.0
        if self.target.bearing_rad is None:
            return self.target.speed_m_s, self.target.yaw_rate_rad_s
        rate_limit = self.param("RO_YAW_RATE_LIM") if "RO_YAW_RATE_LIM" in self.params else 0.0
        return self.persona.command(self.target, self.heading_estimate(), rate_limit)

    def _check_collisions(self) -> None:
        s = self.state
        for i, ob in enumerate(self.world.obstacles):
            inside = ob.distance(s.x_m, s.y_m) < 0.0
            if inside and not self.colliding[i]:
                self.collisions += 1
                self.statustext(
                    mav.MAV_SEVERITY_CRITICAL,
                    f"Collision with obstacle {i} at N{s.x_m:.1f} E{s.y_m:.1f}",
                )
            elif not inside and self.colliding[i]:
                self.statustext(mav.MAV_SEVERITY_NOTICE, f"Clear of obstacle {i}")
            self.colliding[i] = inside

    # -- telemetry --------------------------------------------------------------------------
    def _noisy(self) -> Measured:
        """The reported state: truth plus noise drawn from (seed, simulated time), so the same
        instant reads the same in every run, whatever came before."""
        n = self.noise
        last = self._measured
        if last is not None and last[0] == self.t_us and last[1] is self.state and last[2] is n:
            return last[3]  # ATTITUDE and LOCAL_POSITION_NED of one instant read the same
        if n.noisy and self._noise_at[0] != self.t_us:
            index, of = self.cfg.noise_stream
            self._noise_at = (self.t_us, noise_draws(self.cfg.seed, self.t_us, index, of))
        wander = NO_WANDER
        if n.wanders:
            if self._wander is None or self._wander[0] is not n:
                self._wander = (n, Wander(n, self.cfg.seed, self.cfg.noise_stream[0]))
            wander = self._wander[1].at(self.t_us * 1e-6)
        m = measure(self.state, n, self._noise_at[1] if n.noisy else (), wander, self._lateral)
        out: Measured = (m.x_m, m.y_m, m.vx_m_s, m.vy_m_s, m.heading_rad)
        self._measured = (self.t_us, self.state, n, out)
        return out

    def _origin(self) -> Any:
        h = self.cfg.home
        return self.m.gps_global_origin_encode(
            mc.deg_e7(h.lat_deg), mc.deg_e7(h.lon_deg), round(h.alt_m * 1000), self.t_us
        )

    def _home(self) -> Any:
        h = self.cfg.home
        return self.m.home_position_encode(
            mc.deg_e7(h.lat_deg),
            mc.deg_e7(h.lon_deg),
            round(h.alt_m * 1000),
            0.0,
            0.0,
            0.0,
            [1.0, 0.0, 0.0, 0.0],
            0.0,
            0.0,
            0.0,
            self.t_us,
        )

    def _telemetry(self, name: str) -> list[Any]:
        m, ms = self.m, self.time_boot_ms
        if name == "HEARTBEAT":
            base = mc.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | (
                mc.MAV_MODE_FLAG_SAFETY_ARMED if self.armed else 0
            )
            status = mav.MAV_STATE_ACTIVE if self.armed else mav.MAV_STATE_STANDBY
            return [
                m.heartbeat_encode(
                    mc.MAV_TYPE_GROUND_ROVER,
                    self.persona.autopilot,
                    base,
                    self.mode,
                    status,
                )
            ]
        if name == "SYS_STATUS":
            present = (
                mav.MAV_SYS_STATUS_SENSOR_GPS
                | mav.MAV_SYS_STATUS_SENSOR_3D_GYRO
                | mav.MAV_SYS_STATUS_GEOFENCE
            )  # no fence breached: healthy
            return [
                m.sys_status_encode(present, present, present, 100, 12600, -1, -1, 0, 0, 0, 0, 0, 0)
            ]
        if name == "HOME_POSITION":
            return [self._home()]
        if name == "GPS_GLOBAL_ORIGIN":
            return [self._origin()]
        if name == "DISTANCE_SENSOR":
            return self._distance_sensors()
        if name == "OBSTACLE_DISTANCE":
            return self._obstacle_distance()
        x, y, vx, vy, h = self._noisy()
        s = self.state
        if name == "ATTITUDE":
            return [m.attitude_encode(ms, 0.0, 0.0, h, 0.0, 0.0, s.yaw_rate_rad_s)]
        if name == "LOCAL_POSITION_NED":
            return [m.local_position_ned_encode(ms, x, y, 0.0, vx, vy, 0.0)]
        lat, lon = mc.local_to_global(self.cfg.home, x, y)
        alt_mm = round(self.cfg.home.alt_m * 1000)
        if name == "GLOBAL_POSITION_INT":
            return [
                m.global_position_int_encode(
                    ms,
                    lat,
                    lon,
                    alt_mm,
                    0,
                    round(vx * 100),
                    round(vy * 100),
                    0,
                    mc.wrap_2pi_cdeg(h),
                )
            ]
        if name == "GPS_RAW_INT":
            cog = mc.wrap_2pi_cdeg(math.atan2(vy, vx)) if math.hypot(vx, vy) > 0.2 else 65535
            return [
                m.gps_raw_int_encode(
                    self.t_us,
                    3,
                    lat,
                    lon,
                    alt_mm,
                    80,
                    120,
                    round(math.hypot(vx, vy) * 100),
                    cog,
                    12,
                )
            ]
        raise KeyError(name)

    def sensed_world(self, range_m: float) -> World:
        """What a sensor of this range sees: the world now, and the other bodies within
        range of the vehicle (only those: the world is built only when there are any)."""
        if self.bodies is None:
            return self.world
        near = self.bodies(self, range_m)
        if not near:
            return self.world
        return World(self.world.obstacles + near)

    def _proximity(self) -> list[Any]:
        """ArduPilot's proximity sectors (AP_Proximity, sent by GCS_MAVLINK as
        DISTANCE_SENSOR): ids 10-17 at orientations 0-7, each the sector's reading as
        :func:`sensors.proximity_sectors` makes it (AP_Proximity_SITL's fence search when the
        world has an inclusion fence), max_distance without a reading; id 19 upward, nothing
        above."""
        s, out = self.state, []
        top = mc.m_to_cm_u16(PROXIMITY_MAX_M)
        world = self.sensed_world(PROXIMITY_MAX_M)
        for i, r in enumerate(sensors.proximity_sectors(world, s.x_m, s.y_m, s.heading_rad)):
            out.append(
                self.m.distance_sensor_encode(
                    self.time_boot_ms,
                    0,
                    top,
                    sensors.proximity_cm(r),
                    mav.MAV_DISTANCE_SENSOR_UNKNOWN,
                    10 + i,
                    i,
                    255,
                )
            )
        up = mav.MAV_SENSOR_ROTATION_PITCH_90
        out.append(
            self.m.distance_sensor_encode(
                self.time_boot_ms, 0, top, top, mav.MAV_DISTANCE_SENSOR_UNKNOWN, 19, up, 255
            )
        )
        return out

    def _distance_sensors(self) -> list[Any]:
        if self.cfg.proximity == "ardupilot":
            return self._proximity()
        s, out = self.state, []
        for i, spec in enumerate(self.cfg.distance_sensors):
            world = self.sensed_world(spec.max_m)
            cm = sensors.distance_sensor_cm(spec, world, s.x_m, s.y_m, s.heading_rad)
            out.append(
                self.m.distance_sensor_encode(
                    self.time_boot_ms,
                    mc.m_to_cm_u16(spec.min_m),
                    mc.m_to_cm_u16(spec.max_m),
                    cm,
                    mav.MAV_DISTANCE_SENSOR_LASER,
                    i,
                    spec.orientation,
                    255,
                    spec.fov_rad,
                    spec.fov_rad,
                )
            )
        return out

    def _obstacle_distance(self) -> list[Any]:
        spec = self.cfg.scan
        if not spec.enabled:
            return []
        s = self.state
        world = self.sensed_world(spec.max_m)
        cells = sensors.obstacle_distance_cm(spec, world, s.x_m, s.y_m, s.heading_rad)
        return [
            self.m.obstacle_distance_encode(
                self.t_us,
                mav.MAV_DISTANCE_SENSOR_LASER,
                cells,
                round(spec.increment_deg),
                mc.m_to_cm_u16(spec.min_m),
                mc.m_to_cm_u16(spec.max_m),
                spec.increment_deg,
                spec.angle_offset_deg,
                mc.MAV_FRAME_BODY_FRD,
            )
        ]


def _param_name(raw: Any) -> str:
    if isinstance(raw, bytes):
        raw = raw.decode("ascii", "replace")
    return str(raw).rstrip("\x00").strip()


def _turned(o: Any, x0: float, y0: float, turn_rad: float) -> Any:
    """A mission's obstacle entry turned by ``turn_rad`` (clockwise, NED) about (x0, y0)."""
    c, s = math.cos(turn_rad), math.sin(turn_rad)

    def at(p: Sequence[float]) -> tuple[float, float]:
        dx, dy = p[0] - x0, p[1] - y0
        return (x0 + c * dx - s * dy, y0 + s * dx + c * dy)

    if o.circle is not None:
        vn, ve = o.circle.velocity_m_s
        moved = replace(
            o.circle,
            centre_m=at(o.circle.centre_m),
            velocity_m_s=(c * vn - s * ve, s * vn + c * ve),
        )
        return replace(o, circle=moved)
    if o.polygon is not None:
        return replace(
            o, polygon=replace(o.polygon, vertices_m=tuple(at(p) for p in o.polygon.vertices_m))
        )
    if o.inclusion is not None:
        return replace(
            o,
            inclusion=replace(o.inclusion, vertices_m=tuple(at(p) for p in o.inclusion.vertices_m)),
        )
    return o


def config_from(
    mission: Any,
    home: Home | None = None,
    yaw_deg: float | None = None,
    system_id: int = 1,
    autopilot: str = "ardupilot",
) -> VehicleConfig:
    """A :class:`VehicleConfig` from a mission (its vehicle, obstacles and ``sitl`` block)."""
    from vfmav.guidance import build_estimate, build_vehicle, mission_home

    v = mission.vehicle
    s = mission.sitl
    start = UnicycleState(
        v.start.x_m,
        v.start.y_m,
        math.radians(yaw_deg) if yaw_deg is not None else v.start.heading_rad,
        v.start.speed_m_s,
    )
    obstacles = mission.obstacles
    estimate = build_estimate(mission)
    if mission.service.anchor == "start":
        # the service puts the mission where the vehicle reports itself at the start, turned
        # by the heading it reports (the truth plus the estimate's bias): its obstacles are
        # there too, as `make real` uploads a real autopilot's fence from its estimate
        turn = start.heading_rad + estimate.heading_bias_rad - v.start.heading_rad
        obstacles = tuple(_turned(o, v.start.x_m, v.start.y_m, turn) for o in obstacles)
    return VehicleConfig(
        vehicle=build_vehicle(mission),
        start=start,
        world=World(obstacles_from(obstacles)),
        home=home or mission_home(mission),
        distance_sensors=s.distance_sensors,
        scan=s.obstacle_distance,
        estimate=estimate,
        guided_timeout_s=s.guided_timeout_s,
        physics_rate_hz=s.physics_rate_hz,
        seed=s.seed,
        system_id=system_id,
        autopilot=autopilot,
        loop_rate_hz=s.loop_rate_hz,
        proximity=s.proximity,
    )
