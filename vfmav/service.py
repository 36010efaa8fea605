"""The guidance service: MAVLink in, virtual-force setpoints out.

One asyncio task group: the link (bytes -> codec -> telemetry), a 1 Hz heartbeat, a
watchdog for stale poses, a status line, and the mission's state machine. A guidance step
runs inline when a fresh pose arrives, so pose-in to setpoint-out is one pass through the
law; a setpoint is only ever sent in answer to a fresh pose (never resent when the loop has
stalled), except the stop setpoints sent when stopping.

Phases: connect (first autopilot heartbeat) -> configure (stream rates, home) -> wait for
GUIDED and armed (asking for them only with ``--set-mode`` / ``--arm``) -> guide -> end
(stop setpoint, then the failsafe mode). The pilot leaving GUIDED pauses guidance and the
mission clock; a stale pose stops the vehicle and asks for the failsafe mode.
"""

from __future__ import annotations

import asyncio
import collections
import contextlib
import logging
import math
import struct
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path as FsPath
from typing import IO, Any

from vfmav import metrics
from vfmav.guidance import Guidance, Scenario, build, reported_state
from vfmav.law import VehicleState
from vfmav.mavlink import codec as mc
from vfmav.mavlink.autopilot import (
    BEARING_MAX_OFFSET_RAD,
    BEARING_MIN_SPEED_M_S,
    PROFILES,
    AutopilotLimits,
    Profile,
    SetpointForm,
    for_heartbeat,
)
from vfmav.mavlink.link import Endpoint, Peer
from vfmav.mavlink.telemetry import Pose, Telemetry
from vfmav.monitor import Monitor
from vfmav.runlog import RunLog

log = logging.getLogger(__name__)
mav = mc.mav
HEARTBEAT_PERIOD_S = 1.0
COMMAND_TIMEOUT_S = 1.0
COMMAND_RETRIES = 10
COMMAND_TIMEOUT_MAX_S = 2.0
LINK_WINDOW_S = 5.0
LATENCY_SAMPLES = 20_000
TIMESYNC_PERIOD_S = 1.0
STOP_SETPOINTS = 3
LINK_LOST_S = 5.0
PARAM_TIMEOUT_S = 0.5
PARAM_TRIES = 3
STREAMED = (
    "LOCAL_POSITION_NED",
    "ATTITUDE",
    "GLOBAL_POSITION_INT",
    "DISTANCE_SENSOR",
    "OBSTACLE_DISTANCE",
)


class CommandError(Exception):
    """A COMMAND_LONG was refused or never answered."""


class ServiceError(Exception):
    """The service cannot go on (one line for the user)."""


@dataclass
class Options:
    autopilot: str = "auto"  # ardupilot | px4 | auto
    arm: bool = False
    set_mode: bool = False
    target_system: int | None = None
    stale_pose_s: float | None = None  # None: the mission's
    out: FsPath | None = None
    time_scale: float = 1.0  # simulated seconds per wall second (for wall-clock timeouts)
    disarm_at_end: bool = False
    signing: mc.Signing | None = None  # MAVLink 2 signing: sign all, accept only signed
    setpoint_form: SetpointForm | None = None  # None: the autopilot profile's


@dataclass
class Stats:
    latencies_us: collections.deque[float] = field(
        default_factory=lambda: collections.deque(maxlen=LATENCY_SAMPLES)
    )
    setpoints: int = 0
    steps: int = 0
    stale_stops: int = 0
    pauses: int = 0


def _leaves(group: BaseExceptionGroup[BaseException]) -> list[BaseException]:
    out: list[BaseException] = []
    for exc in group.exceptions:
        out.extend(_leaves(exc) if isinstance(exc, BaseExceptionGroup) else [exc])
    return out


class _Commands:
    """COMMAND_LONG transactions: a future per command id, retries with backoff."""

    def __init__(self, send: Callable[[Any], None], codec: mc.Codec) -> None:
        self.send = send
        self.codec = codec
        self.pending: dict[int, asyncio.Future[int]] = {}

    def on_ack(self, msg: Any) -> None:
        fut = self.pending.get(int(msg.command))
        if fut is not None and not fut.done():
            fut.set_result(int(msg.result))

    async def run(self, target: tuple[int, int], command: int, *params: float) -> int:
        p = [*params, *([0.0] * (7 - len(params)))]
        loop = asyncio.get_running_loop()
        delay = COMMAND_TIMEOUT_S
        try:
            for attempt in range(COMMAND_RETRIES):
                fut: asyncio.Future[int] = loop.create_future()
                self.pending[command] = fut
                self.send(
                    self.codec.mav.command_long_encode(target[0], target[1], command, attempt, *p)
                )
                try:
                    return await asyncio.wait_for(fut, delay)
                except TimeoutError:
                    delay = min(delay * 1.5, COMMAND_TIMEOUT_MAX_S)
            raise CommandError(f"command {command} not acknowledged after {COMMAND_RETRIES} tries")
        finally:
            self.pending.pop(command, None)


class _Params:
    """PARAM_REQUEST_READ by name, all at once, each retried until its PARAM_VALUE comes.
    A parameter the autopilot does not have never answers: after the tries it is missing."""

    def __init__(self, send: Callable[[Any], None], codec: mc.Codec) -> None:
        self.send = send
        self.codec = codec
        self.values: dict[str, float] = {}
        self.bytewise = False
        self._wanted: set[str] = set()
        self._arrived = asyncio.Event()

    def on_value(self, msg: Any) -> None:
        name = mc.param_id(msg.param_id)
        if name in self._wanted:
            self.values[name] = mc.param_value(msg, self.bytewise)
            self._wanted.discard(name)
            if not self._wanted:
                self._arrived.set()

    async def read(
        self, target: tuple[int, int], names: Sequence[str], timeout_s: float
    ) -> dict[str, float]:
        self._wanted = {n for n in names if n not in self.values}
        for _ in range(PARAM_TRIES):
            if not self._wanted:
                break
            self._arrived.clear()
            for name in sorted(self._wanted):
                self.send(
                    self.codec.mav.param_request_read_encode(
                        target[0], target[1], name.encode(), -1
                    )
                )
            with contextlib.suppress(TimeoutError):
                await asyncio.wait_for(self._arrived.wait(), timeout_s)
        self._wanted = set()
        return {n: self.values[n] for n in names if n in self.values}


class GuidanceService:
    def __init__(self, scenario: Scenario, endpoint: Endpoint, options: Options) -> None:
        self.scenario = scenario
        self.mission = scenario.mission
        self.endpoint = endpoint
        self.opt = options
        self.codec = mc.Codec(1, mc.MAV_COMP_ID_ONBOARD_COMPUTER, options.signing)
        self.parsers: dict[Peer, mc.Codec] = {}
        self.telemetry = Telemetry(options.target_system)
        self.commands = _Commands(self._send, self.codec)
        self.params = _Params(self._send, self.codec)
        self.autopilot_limits = AutopilotLimits()
        self.monitor: Monitor | None = None
        self.not_following: list[str] = []
        """Channels the vehicle stopped following at some time of the run (in order)."""
        self.bearing_horizon_s = 0.0
        self.setpoint_form: SetpointForm = "yaw-rate"
        self._disorder_seen = 0  # out-of-order and duplicated frames, as last seen
        self.profile: Profile | None = None
        self.guidance: Guidance | None = None
        self.log = RunLog()
        self.stats = Stats()
        self.tlog: IO[bytes] | None = None
        svc = self.mission.service
        self.stale_s = (
            options.stale_pose_s if options.stale_pose_s is not None else svc.stale_pose_s
        )
        self.phase = "connect"
        self.mission_t0: float | None = None  # autopilot time the mission clock started
        self.mission_t = 0.0
        self.paused_since: float | None = None
        self.last_pose_t: float | None = None
        self.last_pose_wall: float | None = None
        self.last_step_t: float | None = None
        self.frame: tuple[float, float, float, float, float, float] | None = None
        self.done = asyncio.Event()
        self.exit_reason = ""
        self.pose_loss = 0.0
        self.min_pose_interval = math.inf
        self.failsafe_latch: str | None = None  # "latched" -> "released" -> None
        self.failsafe_task: asyncio.Task[None] | None = None
        self.reconfigure = False
        self.need_engage = False
        self.resume_at: float | None = None
        self.pose_times: collections.deque[float] = collections.deque()
        self.link_warned_wall = -math.inf
        self.delay_warned_wall = -math.inf
        self.rates_task: asyncio.Task[None] | None = None
        self.last_timesync_t = -math.inf
        self.world = scenario.world
        self._wall_clock = time.monotonic

    # -- wire -------------------------------------------------------------------------------
    def _send(self, msg: Any) -> None:
        data = self.codec.encode(msg)
        self.endpoint.send(data)
        self._tlog(data)

    def _tlog(self, data: bytes) -> None:
        if self.tlog is not None:
            self.tlog.write(struct.pack(">Q", int(time.time() * 1e6)) + data)

    def on_data(self, data: bytes, peer: Peer) -> None:
        t_in = time.perf_counter()
        parser = self.parsers.get(peer)
        if parser is None:
            parser = self.parsers.setdefault(peer, mc.Codec(0, 0, self.opt.signing))
        for msg in parser.feed(data):
            self._tlog(bytes(msg.get_msgbuf()))
            try:
                self._on_message(msg, t_in)
            except Exception:  # one bad message must not take the service down
                log.exception("message %s not handled", msg.get_type())

    @property
    def target(self) -> tuple[int, int]:
        assert self.telemetry.system is not None and self.telemetry.component is not None
        return self.telemetry.system, self.telemetry.component

    def _on_message(self, msg: Any, t_in: float) -> None:
        tel = self.telemetry
        was_locked = tel.system is not None
        pose = tel.accept(msg)
        if tel.system is None:
            return
        if not was_locked:
            self.codec.mav.srcSystem = tel.system
            self.profile = (
                PROFILES[self.opt.autopilot]
                if self.opt.autopilot in PROFILES
                else for_heartbeat(tel.autopilot_type or 0)
            )
            self.params.bytewise = self.profile.name == "px4"
            self.setpoint_form = self.opt.setpoint_form or self.profile.setpoint_form
            log.info(
                "autopilot profile: %s (setpoints: %s form%s)",
                self.profile.name,
                self.setpoint_form,
                "" if self.opt.setpoint_form is None else ", as asked",
            )
        kind = msg.get_type()
        from_autopilot = msg.get_srcSystem() == tel.system
        if kind == "COMMAND_ACK" and from_autopilot:
            self.commands.on_ack(msg)
        elif kind == "PARAM_VALUE" and from_autopilot:
            self.params.on_value(msg)
        if kind == "TIMESYNC" and tel.loop_delay_s is not None:
            self._check_delay()
        if tel.restarted:
            tel.restarted = False
            self._on_restart()
        if pose is not None:
            self.last_pose_wall = self._wall_clock()
            self._link_quality(pose.t_s)
            self._timesync(pose)
            self._on_pose(pose, t_in)

    def _link_quality(self, t_s: float) -> None:
        """Share of pose frames missing over the last few seconds (autopilot time); a loud
        warning past ``service.link_warn_loss``."""
        times = self.pose_times
        if times and 0.0 < t_s - times[-1] < self.min_pose_interval:
            self.min_pose_interval = t_s - times[-1]  # the autopilot's real rate may be lower
        times.append(t_s)
        while times and times[0] < t_s - LINK_WINDOW_S:
            times.popleft()
        if len(times) < 10 or times[-1] - times[0] < 0.5 * LINK_WINDOW_S:
            return
        measured = self.min_pose_interval if math.isfinite(self.min_pose_interval) else 0.0
        interval = max(1.0 / self.mission.service.telemetry_rate_hz, measured)
        expected = (times[-1] - times[0]) / interval + 1.0
        self.pose_loss = max(0.0, 1.0 - len(times) / expected)
        now = self._wall_clock()
        if (
            self.pose_loss > self.mission.service.link_warn_loss
            and now - self.link_warned_wall > 5.0
        ):
            self.link_warned_wall = now
            log.warning(
                "LINK QUALITY: %.0f%% of pose frames missing over the last %.0f s; "
                "guidance goes on only while poses stay fresh (stale after %.2f s)",
                100 * self.pose_loss,
                LINK_WINDOW_S,
                self.stale_s,
            )
            # another client (a GCS) may have lowered the autopilot's stream rates: ask again
            if self.phase == "active" and (self.rates_task is None or self.rates_task.done()):
                self.rates_task = asyncio.create_task(self._ask_rates_again())

    async def _ask_rates_again(self) -> None:
        try:
            await self._configure(initial=False)
        except (CommandError, ServiceError) as exc:
            log.warning("asking for the stream rates again: %s", exc)

    # -- the loop ---------------------------------------------------------------------------
    @property
    def guided(self) -> bool:
        tel = self.telemetry
        return (
            self.profile is not None
            and tel.custom_mode is not None
            and self.profile.is_guided(tel.custom_mode)
        )

    def _on_pose(self, pose: Pose, t_in: float) -> None:
        if self.done.is_set():
            return
        if self.phase == "prestream":
            self._setpoint(0.0, 0.0)  # stream before the mode request (PX4 needs > 1 s)
            return
        if self.phase not in ("ready", "active"):
            return
        active = self.guided and self.telemetry.armed
        if self.failsafe_latch is not None:
            # after a stale-pose stop: only a fresh entry into the guided mode resumes
            if not active:
                self.failsafe_latch = "released"
            elif self.failsafe_latch == "released":
                self.failsafe_latch = None
                log.info(
                    "the vehicle is in %s again with a fresh pose: guidance resumes",
                    self._guided_name,
                )
            else:
                return
        if not active:
            if self.phase == "active" and self.paused_since is None:
                self.paused_since = pose.t_s
                self.stats.pauses += 1
                self._paused()
            assert self.profile is not None
            if self.mission_t0 is None or self.profile.name == "px4":
                # before the mission (and on PX4, whose OFFBOARD needs a live stream to be
                # re-entered) a stop setpoint answers each pose: the vehicle holds still if
                # the pilot switches over before guidance takes it
                self._setpoint(0.0, 0.0)
            return
        if self.mission_t0 is None:
            self._start_mission(pose)
        if self.paused_since is not None:
            assert self.mission_t0 is not None
            self.mission_t0 += pose.t_s - self.paused_since  # the clock stood still
            self.paused_since = None
            log.info("back in GUIDED: guidance resumes")
            if self.guidance is not None:
                self.guidance.reset()
            if self.monitor is not None:
                self.monitor.reset()
        self.phase = "active"
        assert self.mission_t0 is not None and self.guidance is not None
        t = pose.t_s - self.mission_t0
        dt = (pose.t_s - self.last_step_t) if self.last_step_t is not None else self.scenario.dt_s
        if not 0.0 < dt <= 1.0:
            dt = self.scenario.dt_s
        self.last_step_t = pose.t_s
        self._guide(pose, t, dt, t_in)

    def _paused(self) -> None:
        """The pilot took the vehicle out of GUIDED (or disarmed it) mid-mission."""
        log.warning("vehicle left GUIDED/armed: guidance paused (no setpoints)")

    def _guide(self, pose: Pose, t: float, dt: float, t_in: float) -> None:
        """One guidance step at mission time ``t``: the law's setpoint for ``pose``."""
        assert self.guidance is not None
        state = self._mission_frame(pose)
        points = self.telemetry.obstacle_points(pose.t_s, self.mission.service.obstacle_expiry_s)
        step = self.guidance.step(t, state, points if self.scenario.avoidance else (), dt)
        cmd = step.command
        self._setpoint(cmd.speed_m_s, cmd.yaw_rate_rad_s)
        self.stats.latencies_us.append((time.perf_counter() - t_in) * 1e6)
        if self.monitor is not None:
            self._watch_following(pose, t, state.speed_m_s, cmd.speed_m_s, cmd.yaw_rate_rad_s)
        self.stats.steps += 1
        self.mission_t = t
        clearance = self.world.clearance(state.x_m, state.y_m) if self.world.obstacles else math.inf
        self.log.append(t, state, step, clearance)
        self._nearest = cmd.obstacle.nearest_m if cmd.obstacle else math.inf
        if t >= self.scenario.duration_s or (
            step.match.at_end and state.speed_m_s < 0.05 and self.scenario.trajectory is None
        ):
            self.exit_reason = "mission complete"
            self.done.set()

    def _watch_following(
        self, pose: Pose, t: float, speed_m_s: float, speed_cmd: float, yaw_rate_cmd: float
    ) -> None:
        """Feed the control-authority monitor; say loudly when a channel stops (or starts
        again) following, and act as ``service.on_not_following`` says."""
        assert self.monitor is not None
        svc = self.mission.service
        c = self.telemetry.counters
        disorder = c.out_of_order + c.duplicates
        if self.pose_loss > svc.link_warn_loss or disorder != self._disorder_seen:
            # frames are being lost (LINK QUALITY says so) or come late: the vehicle answers
            # setpoints that never arrived, held ones or stale ones; the link, not the vehicle,
            # is to blame, and a whole clean window is needed before a verdict
            self._disorder_seen = disorder
            self.monitor.reset()
            return
        for v in self.monitor.update(
            pose.t_s, speed_cmd, yaw_rate_cmd, speed_m_s, pose.yaw_rate_rad_s
        ):
            if v.following:
                log.warning("the vehicle follows the %s again: %s", v.channel, v.describe())
                continue
            if v.channel not in self.not_following:
                self.not_following.append(v.channel)
            log.error(
                "NOT FOLLOWING at t = %.1f s: %s; not the autopilot's limits (%s)%s",
                t,
                v.describe(),
                self.autopilot_limits.describe(),
                ": stopping (on_not_following is failsafe)"
                if svc.on_not_following == "failsafe"
                else "",
            )
            if svc.on_not_following == "failsafe" and self.failsafe_latch is None:
                self._fail_safe(f"NOT FOLLOWING the {v.channel}")

    def _setpoint(self, speed: float, yaw_rate: float) -> None:
        if self.telemetry.system is None:
            return
        pose = self.telemetry.pose
        ms = mc.s_to_ms(pose.t_s) if pose is not None else 0
        if self.setpoint_form == "bearing":
            offset = max(
                -BEARING_MAX_OFFSET_RAD,
                min(BEARING_MAX_OFFSET_RAD, yaw_rate * self.bearing_horizon_s),
            )
            msg = mc.setpoint_body_bearing(
                self.codec, ms, *self.target, max(speed, BEARING_MIN_SPEED_M_S), offset
            )
        else:
            msg = mc.setpoint_body_velocity(self.codec, ms, *self.target, speed, yaw_rate)
        self._send(msg)
        self.stats.setpoints += 1

    def _start_mission(self, pose: Pose) -> None:
        if self.resume_at is not None:  # after an autopilot restart: the clock goes on
            self.mission_t0 = pose.t_s - self.resume_at
            self.resume_at = None
            log.info(
                "mission %s resumes at t = %.1f s", self.mission.name, pose.t_s - self.mission_t0
            )
            return
        self.mission_t0 = pose.t_s
        svc = self.mission.service
        if svc.anchor == "start":
            s = self.mission.vehicle.start
            # mission frame -> NED: rotate by (psi_actual - psi_start) about the start point
            self.frame = (pose.x_m, pose.y_m, pose.heading_rad, s.x_m, s.y_m, s.heading_rad)
        log.info(
            "mission %s starts (t0 = %.2f s autopilot time, anchor %s)",
            self.mission.name,
            pose.t_s,
            svc.anchor,
        )

    def _mission_frame(self, pose: Pose) -> VehicleState:
        x, y, h = pose.x_m, pose.y_m, pose.heading_rad
        vx, vy = pose.vx_m_s, pose.vy_m_s
        if self.frame is not None:
            px, py, ph, sx, sy, sh = self.frame
            rot = sh - ph
            c, s = math.cos(rot), math.sin(rot)
            dx, dy = x - px, y - py
            x, y = sx + c * dx - s * dy, sy + s * dx + c * dy
            vx, vy = c * vx - s * vy, s * vx + c * vy
            h = h + rot
        return reported_state(x, y, math.atan2(math.sin(h), math.cos(h)), vx, vy)

    def _on_restart(self) -> None:
        started = self.mission_t0 is not None
        if self.failsafe_task is not None:  # commands meant for the old autopilot
            self.failsafe_task.cancel()
            self.failsafe_task = None
        self.failsafe_latch = None
        self.reconfigure = True
        self.mission_t0 = None
        self.last_step_t = None
        self.paused_since = None
        self.pose_times.clear()
        if self.guidance is not None:
            self.guidance.reset()
        if self.monitor is not None:
            self.monitor.reset()
        if not started:
            return
        self.resume_at = self.mission_t
        if self.mission.service.after_restart == "abort":
            log.error(
                "AUTOPILOT RESTARTED mid-mission (its clock went back): guidance stops; "
                "after_restart is abort"
            )
            self.exit_reason = "autopilot restarted: mission aborted"
            self.phase = "ready"
            self.done.set()
            return
        log.error(
            "AUTOPILOT RESTARTED mid-mission: no setpoints until it is in %s and armed "
            "again; the mission resumes at t = %.1f s",
            self._guided_name,
            self.mission_t,
        )
        self.phase = "ready"
        self.need_engage = True

    # -- tasks ------------------------------------------------------------------------------
    def _timesync(self, pose: Pose) -> None:
        """Measure the age of the loop in the autopilot's clock: once a second of autopilot
        time, a TIMESYNC stamped with the autopilot time of the newest pose; its answer carries
        the autopilot's time on arrival. The verdict comes in :meth:`_check_delay`."""
        if pose.t_s - self.last_timesync_t < TIMESYNC_PERIOD_S and pose.t_s >= self.last_timesync_t:
            return
        self.last_timesync_t = pose.t_s
        self._send(self.codec.mav.timesync_encode(0, int(pose.t_s * 1e9)))

    def _check_delay(self) -> None:
        delay = self.telemetry.loop_delay_s
        if delay is None or self.phase != "active" or self.failsafe_latch is not None:
            return
        svc = self.mission.service
        now = self._wall_clock()
        if delay > svc.loop_delay_max_s:
            self._fail_safe(
                f"LOOP DELAY {1000 * delay:.0f} ms (limit "
                f"{1000 * svc.loop_delay_max_s:.0f} ms): the law would steer on "
                "stale data"
            )
        elif delay > svc.loop_delay_warn_s and now - self.delay_warned_wall > 5.0:
            self.delay_warned_wall = now
            log.warning(
                "LINK QUALITY: the loop is %.0f ms old when its setpoint arrives "
                "(autopilot clock); the law assumes none",
                1000 * delay,
            )

    async def _heartbeats(self) -> None:
        while True:
            self._send(
                self.codec.mav.heartbeat_encode(
                    mc.MAV_TYPE_ONBOARD_CONTROLLER,
                    mc.MAV_AUTOPILOT_INVALID,
                    0,
                    0,
                    mav.MAV_STATE_ACTIVE,
                )
            )
            await asyncio.sleep(HEARTBEAT_PERIOD_S)

    async def _watchdog(self) -> None:
        period = min(0.05, self.stale_s / 5.0)
        wall_stale = self.stale_s / self.opt.time_scale
        while True:
            await asyncio.sleep(period)
            if self.phase != "active" or self.paused_since is not None:
                continue
            if self.failsafe_latch is not None:
                continue
            if self.last_pose_wall is None:
                continue
            age = self._wall_clock() - self.last_pose_wall
            if age > wall_stale:
                self._fail_safe(
                    f"POSE STALE: no fresh pose for {age:.2f} s (limit {wall_stale:.2f} s)"
                )

    def _fail_safe(self, reason: str) -> None:
        """Stop now, then the failsafe mode; no setpoint until the vehicle has left the
        guided mode and come back (with failsafe NONE there is no mode change to wait for)."""
        none = self.mission.service.failsafe_mode == "NONE"
        self.failsafe_latch = "released" if none else "latched"
        self.paused_since = self.telemetry.pose.t_s if self.telemetry.pose else None
        self.stats.stale_stops += 1
        log.error(
            "%s: stop setpoint sent, asking for %s", reason, self.mission.service.failsafe_mode
        )
        self._stop_setpoints()
        self.failsafe_task = asyncio.create_task(self._stale_failsafe())

    async def _stale_failsafe(self) -> None:
        await self._failsafe()
        after = self.mission.service.after_failsafe
        if after == "abort":
            self.exit_reason = "fail-safe stop: mission aborted (after_failsafe is abort)"
            self.done.set()
        elif after == "resume":
            self.need_engage = True

    def _stop_setpoints(self) -> None:
        for _ in range(STOP_SETPOINTS):
            self._setpoint(0.0, 0.0)

    async def _failsafe(self) -> None:
        assert self.profile is not None
        mode = self.profile.failsafe_mode(self.mission.service.failsafe_mode)
        if mode is None:
            return
        try:
            result = await self.commands.run(
                self.target, mav.MAV_CMD_DO_SET_MODE, *self.profile.set_mode_params(mode)
            )
            if result != mav.MAV_RESULT_ACCEPTED:
                log.error(
                    "the autopilot refused %s (result %d)",
                    self.mission.service.failsafe_mode,
                    result,
                )
        except CommandError as exc:
            log.error("failsafe mode request: %s", exc)

    async def _status(self) -> None:
        period = self.mission.service.status_period_s
        while True:
            await asyncio.sleep(period)
            log.info("%s", self.status_line())

    def status_line(self) -> str:
        tel = self.telemetry
        mode = (
            self.profile.mode_name(tel.custom_mode)
            if self.profile and tel.custom_mode is not None
            else "?"
        )
        link = "no pose yet"
        if self.last_pose_wall is not None:
            age = self._wall_clock() - self.last_pose_wall
            link = f"pose age {age:.2f} s, {100 * self.pose_loss:.0f}% poses missing"
        rows = self.log.rows
        err = (
            f"tracking {rows[-1][-3]:.2f} m, cross-track {abs(rows[-1][-2]):.2f} m" if rows else "-"
        )
        near = getattr(self, "_nearest", math.inf)
        obs = f"nearest obstacle {near:.1f} m" if math.isfinite(near) else "no obstacle seen"
        unknown = sum(p.stats.by_reason.get("unknown_id", 0) for p in self.parsers.values())
        dropped = sum(p.stats.bad_frames for p in self.parsers.values()) - unknown
        foreign = sum(tel.counters.foreign.values())
        signing = ""
        if self.opt.signing is not None:
            unsigned = sum(p.stats.unsigned for p in self.parsers.values())
            bad_sig = sum(p.stats.bad_signature for p in self.parsers.values())
            replayed = sum(p.stats.replayed for p in self.parsers.values())
            signing = (
                f" (signing: {unsigned} unsigned, {bad_sig} bad signature, {replayed} replayed)"
            )
        return (
            f"[{self.phase}] {mode} {'armed' if tel.armed else 'disarmed'} | {link} | "
            f"t {self.mission_t:.1f}/{self.scenario.duration_s:.0f} s | {err} | {obs} | "
            f"dropped {dropped} frames{signing}, {unknown} of ids not in the dialect, "
            f"{foreign} foreign, "
            f"{tel.counters.out_of_order} out of order"
        )

    async def _configure(self, initial: bool = True) -> None:
        """Ask for the stream rates (and, the first time, the home for degree waypoints)."""
        rate = self.mission.service.telemetry_rate_hz
        interval_us = 1e6 / rate
        fallback = False
        for name in STREAMED:
            msg_id = getattr(mav, f"MAVLINK_MSG_ID_{name}")
            try:
                result = await self.commands.run(
                    self.target, mav.MAV_CMD_SET_MESSAGE_INTERVAL, msg_id, interval_us
                )
            except CommandError:
                result = -1
            if result != mav.MAV_RESULT_ACCEPTED:
                fallback = True
                log.warning("SET_MESSAGE_INTERVAL for %s refused (%d)", name, result)
        if fallback:
            log.warning("falling back to REQUEST_DATA_STREAM at %.0f Hz", rate)
            for stream in (
                mav.MAV_DATA_STREAM_POSITION,
                mav.MAV_DATA_STREAM_EXTRA1,
                mav.MAV_DATA_STREAM_EXTRA3,
            ):
                self._send(
                    self.codec.mav.request_data_stream_encode(
                        self.target[0], self.target[1], stream, round(rate), 1
                    )
                )
        if initial and self.mission.reference.waypoints_deg:
            await self._get_home()

    async def _read_limits(self) -> None:
        """Read what the autopilot allows; plan with it where the mission asks for more (one
        loud line each), and say so when the reference itself is faster than the vehicle
        may go."""
        assert self.profile is not None
        p = self.profile
        values = await self.params.read(
            self.target, p.params, PARAM_TIMEOUT_S / self.opt.time_scale
        )
        lim = p.limits(values)
        self.autopilot_limits = lim
        missing = [n for n in p.params if n not in values]
        log.info(
            "autopilot limits: %s%s",
            lim.describe(),
            f" (not read: {', '.join(missing)})" if missing else "",
        )
        if self.setpoint_form == "bearing":
            self.bearing_horizon_s = p.bearing_horizon_s(
                lim, 1.0 / self.mission.service.telemetry_rate_hz
            )
            log.info(
                "setpoints as a velocity bearing: the yaw rate times %.3f s from the nose "
                "(1 / RO_YAW_P + half a pose period)",
                self.bearing_horizon_s,
            )
        if lim.skid_steer is False and lim.turn_radius_min_m:
            log.info(
                "the vehicle steers like a car (least turn radius %.2f m): it cannot turn "
                "without speed",
                lim.turn_radius_min_m,
            )
        mine = self.scenario.vehicle.limits
        speed_max, accel_max, yaw_max = (
            self._plan_with(
                what,
                getattr(mine, key),
                getattr(lim, key),
                unit,
                f"vehicle.limits.{key}",
                lim.sources.get(key),
            )
            for what, key, unit in (
                ("speed", "speed_max_m_s", "m/s"),
                ("acceleration", "accel_max_m_s2", "m/s^2"),
                ("yaw rate", "yaw_rate_max_rad_s", "rad/s"),
            )
        )
        planned = replace(
            mine, speed_max_m_s=speed_max, accel_max_m_s2=accel_max, yaw_rate_max_rad_s=yaw_max
        )
        if planned != mine:
            vehicle = replace(self.scenario.vehicle, limits=planned)
            self.scenario = replace(self.scenario, vehicle=vehicle)
        ref_speed = float(self.scenario.path.speed.max()) if len(self.scenario.path.speed) else 0.0
        if lim.speed_max_m_s is not None and ref_speed > lim.speed_max_m_s:
            what = "trajectory" if self.scenario.trajectory is not None else "path"
            log.error(
                "%s: the %s runs at up to %.2f m/s but the autopilot caps the speed at "
                "%.2f m/s (%s)%s",
                "UNTRACKABLE" if what == "trajectory" else "TOO FAST",
                what,
                ref_speed,
                lim.speed_max_m_s,
                lim.sources.get("speed_max_m_s", "?"),
                ": the vehicle will fall behind it"
                if what == "trajectory"
                else ": the vehicle will follow it slower",
            )

    @staticmethod
    def _plan_with(
        what: str,
        mission: float,
        autopilot: float | None,
        unit: str,
        field_name: str,
        source: str | None,
    ) -> float:
        if autopilot is None or mission <= autopilot:
            return mission
        given = source or "?"
        plan = f"the autopilot allows {autopilot:g} {unit} ({given}): planning with {autopilot:g}"
        if math.isinf(mission):  # nothing asked beyond it: said, not an alarm
            log.warning(
                "AUTOPILOT LIMIT: the mission sets no %s limit (%s); %s %s",
                what,
                field_name,
                plan,
                unit,
            )
        else:
            log.error(
                "AUTOPILOT LIMIT: the mission allows a %s of %g %s (%s) but %s %s",
                what,
                mission,
                unit,
                field_name,
                plan,
                unit,
            )
        return autopilot

    async def _get_home(self) -> None:
        for _ in range(5):
            if self.telemetry.home is not None:
                break
            with contextlib.suppress(CommandError):
                await self.commands.run(
                    self.target, mav.MAV_CMD_REQUEST_MESSAGE, mav.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN
                )
            await asyncio.sleep(0.2)
        if self.telemetry.home is None:
            raise ServiceError(
                "the mission's waypoints are in degrees but the autopilot sent no GPS_GLOBAL_ORIGIN"
            )
        self.scenario = build(self.mission, self.telemetry.home)
        log.info("waypoints projected about the autopilot's origin %s", self.telemetry.home)

    async def _engage(self) -> None:
        assert self.profile is not None
        p = self.profile
        tel = self.telemetry
        if self.opt.set_mode and not self.guided:
            self.phase = "prestream"
            await asyncio.sleep(p.prestream_s / self.opt.time_scale)
            log.info("asking for %s", p.mode_name(p.guided_mode))
            result = await self.commands.run(
                self.target, mav.MAV_CMD_DO_SET_MODE, *p.set_mode_params(p.guided_mode)
            )
            if result != mav.MAV_RESULT_ACCEPTED:
                raise ServiceError(f"the autopilot refused the guided mode (result {result})")
        if self.opt.arm and not tel.armed:
            log.info("arming")
            result = await self.commands.run(self.target, mav.MAV_CMD_COMPONENT_ARM_DISARM, 1.0)
            if result != mav.MAV_RESULT_ACCEPTED:
                raise ServiceError(f"the autopilot refused to arm (result {result})")
        self.phase = "ready"
        said = self._wall_clock() - 3.0  # first word after 2 s: a heartbeat may be on its way
        while not (self.guided and tel.armed):
            now = self._wall_clock()
            if now - said > 5.0:
                said = now
                need = [
                    w
                    for w, ok in (
                        ("switch the vehicle to " + p.mode_name(p.guided_mode), self.guided),
                        ("arm it", tel.armed),
                    )
                    if not ok
                ]
                log.warning("waiting for the pilot to %s", " and ".join(need))
            await asyncio.sleep(0.05)

    @property
    def _guided_name(self) -> str:
        return self.profile.mode_name(self.profile.guided_mode) if self.profile else "GUIDED"

    async def _recover(self) -> None:
        """After a failsafe or a restart: once the pose has been fresh for a second, ask
        for the guided mode (and arming) again, if the user let us (``--set-mode``)."""
        while not self.done.is_set():
            await asyncio.sleep(0.1)
            if not self.need_engage or not (self.opt.set_mode or self.opt.arm):
                continue
            if self.failsafe_latch == "latched":  # the failsafe mode has not shown yet
                continue
            fresh = self.last_pose_wall is not None and (
                self._wall_clock() - self.last_pose_wall < 0.2 * self.stale_s / self.opt.time_scale
            )
            if len(self.pose_times) < 2 or not fresh:
                continue
            delay = self.telemetry.loop_delay_s
            if delay is not None and delay > self.mission.service.loop_delay_max_s:
                continue  # the loop is still too slow to steer with
            if self.pose_times[-1] - self.pose_times[0] < 1.0:
                continue
            self.need_engage = False
            log.warning("the pose is healthy again: asking for %s to resume", self._guided_name)
            try:
                if self.reconfigure:  # a restarted autopilot forgot the stream rates
                    self.reconfigure = False
                    await self._configure(initial=False)
                await self._engage()
            except (CommandError, ServiceError) as exc:
                log.error("could not resume: %s", exc)
                self.need_engage = True

    async def _main(self) -> None:
        t_wait = self._wall_clock()
        while self.telemetry.system is None:
            if self._wall_clock() - t_wait > 30.0:
                raise ServiceError(f"no autopilot heartbeat on {self.endpoint.description}")
            await asyncio.sleep(0.05)
        self.phase = "configure"
        await self._configure()
        await self._read_limits()
        self.guidance = Guidance(self.scenario)
        g = self.mission.guidance
        # a setpoint answering a pose shows in the next pose at the earliest; the yaw lead is
        # the autopilot form's estimate of the yaw loop's lag beyond that
        lead = g.yaw_lead_s if g.form == "autopilot" else 0.0
        self.monitor = Monitor(
            self.mission.service.not_following_s,
            self.autopilot_limits,
            lead + 1.0 / self.mission.service.telemetry_rate_hz,
        )
        self.world = self.scenario.world
        await self._engage()
        recover = asyncio.create_task(self._recover())
        try:
            await self.done.wait()
        finally:
            recover.cancel()
        log.info("%s: stopping the vehicle", self.exit_reason)

    async def run(self) -> str:
        """Run until the mission ends (or is cancelled); always leaves the vehicle stopped."""
        if self.opt.out is not None:
            self.tlog = (self.opt.out / f"{self.mission.name}.tlog").open("wb")
        await self.endpoint.open(self.on_data)
        try:
            async with asyncio.TaskGroup() as tg:
                tasks = [
                    tg.create_task(self._heartbeats()),
                    tg.create_task(self._watchdog()),
                    tg.create_task(self._status()),
                ]
                try:
                    await self._main()
                finally:
                    for t in tasks:
                        t.cancel()
        except BaseExceptionGroup as group:  # surface the one error a user can act on
            for exc in _leaves(group):
                if isinstance(exc, ServiceError | CommandError):
                    raise ServiceError(str(exc)) from None
            raise
        finally:
            await self._shutdown()
        return self.exit_reason

    async def _shutdown(self) -> None:
        controlling = self.phase in ("active", "ready") and self.telemetry.system is not None
        if controlling:
            self._stop_setpoints()
            with contextlib.suppress(Exception):  # the failsafe mode; NONE asks for nothing
                await asyncio.wait_for(self._failsafe(), 5.0)
            if self.opt.disarm_at_end:
                with contextlib.suppress(Exception):
                    await asyncio.wait_for(
                        self.commands.run(self.target, mav.MAV_CMD_COMPONENT_ARM_DISARM, 0.0), 3.0
                    )
        self.phase = "stopped"
        await self.endpoint.close()
        if self.tlog is not None:
            self.tlog.close()
            self.tlog = None
        log.info("%s", self.status_line())

    def metrics(self) -> dict[str, Any]:
        if not self.log.rows:
            return {}
        return metrics.compute(
            self.log.series(bool(self.world.obstacles)),
            self.scenario.path,
            self.mission.service.tolerance_m,
        )

    def latency_summary(self) -> dict[str, float]:
        lat = sorted(self.stats.latencies_us)
        if not lat:
            return {}
        return {"latency_p50_us": lat[len(lat) // 2], "latency_p99_us": lat[int(len(lat) * 0.99)]}
