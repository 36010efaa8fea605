"""The guidance service's asyncio shell: MAVLink in, virtual-force setpoints out.

The decisions are :class:`~vfmav.service.core.ServiceCore`'s (sans I/O); this shell feeds it
events and carries out its actions. One task group: the link (bytes -> codec -> telemetry ->
core), a 1 Hz heartbeat, a status line, and the set-up procedures (stream rates, the
autopilot's limits, the guided mode and arming), which are sequences of MAVLink command
transactions. A guidance step runs inline when a fresh pose arrives, so pose-in to
setpoint-out is one pass through the law; a setpoint is only ever sent in answer to a fresh
pose (never resent when the loop has stalled), except the stop setpoints sent when stopping.
The stale-pose check is one timer, re-armed from the poses: nothing polls.
"""

from __future__ import annotations

import asyncio
import collections
import contextlib
import contextvars
import logging
import math
import struct
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path as FsPath
from typing import IO, Any

from vfmav import metrics, planfile
from vfmav import mission as mission_mod
from vfmav.guidance import Blocked, Scenario, build
from vfmav.mavlink import budget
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
from vfmav.mavlink.missions import MissionClient, MissionError
from vfmav.mavlink.telemetry import Telemetry
from vfmav.runlog import COLUMNS, RunLog
from vfmav.service.core import (
    WARN_EVERY_S,
    Action,
    Command,
    Finish,
    GcsValues,
    Phase,
    Say,
    ServiceCore,
    Setpoint,
    Timesync,
)
from vfmav.types import Limits

log = logging.getLogger(__name__)
_TRACKING = COLUMNS.index("tracking_error_m")
_CROSS_TRACK = COLUMNS.index("cross_track_m")
"""Where the status line reads the last run-log row's errors."""
mav = mc.mav
HEARTBEAT_PERIOD_S = 1.0
COMMAND_TIMEOUT_S = 1.0
COMMAND_RETRIES = 10
COMMAND_TIMEOUT_MAX_S = 2.0
LATENCY_SAMPLES = 20_000
PARAM_TIMEOUT_S = 0.5
PARAM_TRIES = 3
ORIGIN_WAIT_S = 0.2
"""How long an asked-for GPS_GLOBAL_ORIGIN is waited for, each time it is asked (s)."""
GUIDED_SHOWS_S = 3.0
"""After the autopilot accepted the guided mode, how long its heartbeat may take to show it."""
ORIGIN_AFTER_RESTART_S = 30.0
"""How long a restarted autopilot's new origin is asked for before the run ends (s)."""
ORIGIN_RETRY_S = 1.0
KEEP_ROWS = 30_000
"""Run-log rows held in memory (10 minutes at 50 Hz): a run of hours keeps flat memory;
under ``--out`` every row streams to the CSV as it comes."""
POSE_STREAMS = ("LOCAL_POSITION_NED", "ATTITUDE")
SENSOR_STREAMS = ("DISTANCE_SENSOR", "OBSTACLE_DISTANCE")
STREAM_GROUP = {
    "LOCAL_POSITION_NED": mav.MAV_DATA_STREAM_POSITION,
    "ATTITUDE": mav.MAV_DATA_STREAM_EXTRA1,
    "DISTANCE_SENSOR": mav.MAV_DATA_STREAM_EXTRA3,
    "OBSTACLE_DISTANCE": mav.MAV_DATA_STREAM_EXTRA3,
}
"""The REQUEST_DATA_STREAM group each message asked for belongs to (as ArduPilot maps them)."""
RATE_STEPS_HZ = (100.0, 50.0, 40.0, 25.0, 20.0, 10.0, 5.0)
"""The telemetry rates tried, from the one asked down, when the autopilot denies a rate."""
UPLINK_HOUSEKEEPING_HZ = {"HEARTBEAT": 1.0, "TIMESYNC": 1.0}


MISSION_REPLIES = ("MISSION_COUNT", "MISSION_ITEM_INT", "MISSION_ACK")
GCS_VALUES = 6
"""NAMED_VALUE_FLOATs sent each 1 / service.gcs_rate_hz (at most; the link budget counts them)."""
GCS_FLAG = "vfmav_gcs"
"""A log record with this attribute set is a line for the ground station (the core's Say)."""


RUNNING: contextvars.ContextVar[GuidanceService | None] = contextvars.ContextVar(
    "vfmav_service", default=None
)
"""The service whose task (or socket callback) is running: several services in one process
(``vfmav fleet-demo``) each send only their own lines to their own vehicle, and log lines
carry the service's label."""


class LabelFilter(logging.Filter):
    """Puts the running service's label (``Options.label``) in front of each line it logs."""

    def filter(self, record: logging.LogRecord) -> bool:
        svc = RUNNING.get()
        label = svc.opt.label if svc is not None else ""
        if label and not getattr(record, "vfmav_labelled", False):
            record.msg = f"[{label}] {record.msg}"
            record.vfmav_labelled = True
        return True


class GcsText(logging.Handler):
    """The service's own lines for the ground station: every line the core says (phase
    changes, the mission's start and end, fail-safes, what the monitor sees) and every
    warning and error of the service, sent as STATUSTEXT so that a ground station on the
    autopilot's other links (it routes them) or on a router sees them."""

    def __init__(self, service: GuidanceService) -> None:
        super().__init__(logging.INFO)
        self.service = service
        self._busy = False

    def emit(self, record: logging.LogRecord) -> None:
        said = getattr(record, GCS_FLAG, False)
        if self._busy or not (said or record.levelno >= logging.WARNING):
            return
        running = RUNNING.get()
        if running is not None and running is not self.service:
            return  # another service's line, for another vehicle
        self._busy = True  # a line logged while sending is not sent again
        try:
            self.service.statustext(record.levelno, record.getMessage())
        except Exception:  # the ground station's text must never stop the guidance
            self.handleError(record)
        finally:
            self._busy = False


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
    keep_rows: int | None = KEEP_ROWS  # run-log rows held in memory (None: all)
    label: str = ""  # put in front of this service's log lines (several in one process)
    take_engaged: bool = False  # a vehicle already guided and armed is taken (as with set_mode)


@dataclass
class Stats:
    latencies_us: collections.deque[float] = field(
        default_factory=lambda: collections.deque(maxlen=LATENCY_SAMPLES)
    )
    first_step_wall: float | None = None
    last_step_wall: float | None = None
    """Wall times of the first and the last guidance step (a lockstep run's pace)."""


def _leaves(group: BaseExceptionGroup[BaseException]) -> list[BaseException]:
    out: list[BaseException] = []
    for exc in group.exceptions:
        out.extend(_leaves(exc) if isinstance(exc, BaseExceptionGroup) else [exc])
    return out


class _Commands:
    """COMMAND_LONG transactions with retries and backoff. COMMAND_ACK names only the
    command id, so two commands of one id in flight could not tell their answers apart:
    those of one id run one after the other (each gets its own answer or its own time-out);
    commands of different ids overlap freely."""

    def __init__(
        self,
        send: Callable[[Any], None],
        codec: mc.Codec,
        timeout_s: float = COMMAND_TIMEOUT_S,
        retries: int = COMMAND_RETRIES,
    ) -> None:
        self.send = send
        self.codec = codec
        self.timeout_s = timeout_s
        self.retries = retries
        self.pending: dict[int, asyncio.Future[int]] = {}
        self._locks: dict[int, asyncio.Lock] = {}

    def on_ack(self, msg: Any) -> None:
        # an autopilot names whom it answers (MAVLink 2): another client's answer for a
        # command of the same id (a GCS's mode change) is not ours; 0/0 is an older one's
        mav_ = self.codec.mav
        if msg.target_system not in (0, mav_.srcSystem) or msg.target_component not in (
            0,
            mav_.srcComponent,
        ):
            return
        fut = self.pending.get(int(msg.command))
        if fut is not None and not fut.done():
            fut.set_result(int(msg.result))

    async def run(self, target: tuple[int, int], command: int, *params: float) -> int:
        lock = self._locks.setdefault(command, asyncio.Lock())
        async with lock:
            return await self._run(target, command, params)

    async def _run(self, target: tuple[int, int], command: int, params: Sequence[float]) -> int:
        p = [*params, *([0.0] * (7 - len(params)))]
        loop = asyncio.get_running_loop()
        delay = self.timeout_s
        try:
            for attempt in range(self.retries):
                fut: asyncio.Future[int] = loop.create_future()
                self.pending[command] = fut
                self.send(
                    self.codec.mav.command_long_encode(target[0], target[1], command, attempt, *p)
                )
                try:
                    return await asyncio.wait_for(fut, delay)
                except TimeoutError:
                    delay = min(delay * 1.5, max(COMMAND_TIMEOUT_MAX_S, self.timeout_s))
            raise CommandError(f"command {command} not acknowledged after {self.retries} tries")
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
        self.mission = scenario.mission
        self.endpoint = endpoint
        self.opt = options
        self.codec = mc.Codec(1, mc.MAV_COMP_ID_ONBOARD_COMPUTER, options.signing)
        self.parsers: dict[Peer, mc.Codec] = {}
        self._text_id = 0  # STATUSTEXT chunk ids
        self.telemetry = Telemetry(options.target_system)
        self.commands = _Commands(self._send, self.codec)
        self.params = _Params(self._send, self.codec)
        self.missions = MissionClient(self._send, self.codec)
        svc = self.mission.service
        stale_s = options.stale_pose_s if options.stale_pose_s is not None else svc.stale_pose_s
        self.core = ServiceCore(scenario, self.telemetry, stale_s, options.time_scale)
        self.core.may_engage = options.set_mode or options.arm
        self.core.takes_engaged = options.set_mode or options.take_engaged
        self.bearing_horizon_s = 0.0
        self.setpoint_form: SetpointForm = "yaw-rate"
        self.pose_rate_hz = svc.telemetry_rate_hz
        """The pose (and setpoint) rate asked for: the mission's, or lower on a slow link."""
        csv = None
        if options.out is not None:
            csv = options.out / f"{self.mission.name}_{self.mission.guidance.law}.csv"
        self.log = RunLog(keep=options.keep_rows, stream_to=csv)
        self.stats = Stats()
        self.tlog: IO[bytes] | None = None
        self.done = asyncio.Event()
        self.world = scenario.world
        self._wall_clock = time.monotonic
        self._heard = asyncio.Event()
        """Set on each autopilot heartbeat (the procedures wait on it, not on a timer)."""
        self._origin = asyncio.Event()
        """Set when the autopilot's origin (GPS_GLOBAL_ORIGIN) is known."""
        self._failing_since: float | None = None
        """Wall time of the first of the errors since the last setpoint sent (None: none)."""
        self._errors = 0
        self._error_said = -math.inf
        self._last_error_wall = -math.inf
        self._timer: asyncio.TimerHandle | None = None
        self._timer_at = math.inf
        self._failsafe_task: asyncio.Task[None] | None = None
        self._rates_task: asyncio.Task[None] | None = None
        self._recover_task: asyncio.Task[None] | None = None
        self._origin_task: asyncio.Task[None] | None = None
        self._guided_asked_wall = -math.inf
        """When the autopilot accepted the guided mode from the service (its heartbeat shows
        it up to a second later)."""

    # -- what the core knows, for callers ----------------------------------------------------
    @property
    def scenario(self) -> Scenario:
        return self.core.scenario

    @property
    def profile(self) -> Profile | None:
        return self.core.profile

    @property
    def phase(self) -> str:
        return self.core.phase.value

    @property
    def exit_reason(self) -> str:
        return self.core.exit_reason

    @property
    def not_following(self) -> list[str]:
        return self.core.not_following

    @property
    def blocked(self) -> Blocked | None:
        return self.core.blocked

    @property
    def autopilot_limits(self) -> AutopilotLimits:
        return self.core.limits

    @property
    def mission_t(self) -> float:
        return self.core.mission_t

    @property
    def guided(self) -> bool:
        return self.core.guided

    @property
    def _guided_name(self) -> str:
        return self.core.guided_name

    # -- wire -------------------------------------------------------------------------------
    def _send(self, msg: Any) -> None:
        data = self.codec.encode(msg)
        self.endpoint.send(data)
        if self.tlog is not None:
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
            if self.tlog is not None:
                self._tlog(bytes(msg.get_msgbuf()))
            try:
                self._on_message(msg, t_in)
            except Exception as exc:  # one bad message must not take the service down
                self._failed(f"message {msg.get_type()} not handled", exc)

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
        if pose is None and msg.get_srcSystem() != tel.system:
            return  # another system's (a fleet's traffic): the telemetry's alone
        if not was_locked:
            self._locked()
        kind = msg.get_type()
        from_autopilot = msg.get_srcSystem() == tel.system
        core = self.core
        if tel.home is not None and not self._origin.is_set():
            self._origin.set()
        if kind == "HEARTBEAT" and from_autopilot:
            self._heard.set()
            if core.guided:  # the guided mode asked for shows: no longer only asked for
                self._guided_asked_wall = -math.inf
        elif kind == "COMMAND_ACK" and from_autopilot:
            self.commands.on_ack(msg)
        elif kind == "PARAM_VALUE" and from_autopilot:
            self.params.on_value(msg)
        elif kind in MISSION_REPLIES and from_autopilot:
            self.missions.on_message(msg)
        elif kind == "TIMESYNC" and tel.delay_fresh:  # an answer to our own request
            tel.delay_fresh = False
            assert tel.loop_delay_s is not None
            core.loop_delay(tel.loop_delay_s, self._wall_clock())
        if tel.restarted:
            tel.restarted = False
            core.restart()
        if pose is not None:
            core.pose(pose, self._wall_clock())
        if core.actions:
            self._carry_out(t_in)
        if pose is not None:
            self._arm_timer()

    def _locked(self) -> None:
        tel = self.telemetry
        assert tel.system is not None
        self.codec.mav.srcSystem = tel.system
        profile = (
            PROFILES[self.opt.autopilot]
            if self.opt.autopilot in PROFILES
            else for_heartbeat(tel.autopilot_type or 0)
        )
        self.core.profile = profile
        self.params.bytewise = profile.name == "px4"
        self.setpoint_form = self.opt.setpoint_form or profile.setpoint_form
        log.info(
            "autopilot profile: %s (setpoints: %s form%s)",
            profile.name,
            self.setpoint_form,
            "" if self.opt.setpoint_form is None else ", as asked",
        )

    # -- the core's actions -----------------------------------------------------------------
    def _carry_out(self, t_in: float | None = None) -> None:
        actions, self.core.actions = self.core.actions, []
        for a in actions:
            try:
                self._carry_out_one(a, t_in)
            except Exception as exc:  # a full disk must not swallow the fail-safe request after
                self._failed(f"carrying out {type(a).__name__} failed", exc)

    def _failed(self, what: str, exc: Exception) -> None:
        """An error handling a message or carrying out an action: said with its traceback the
        first time, then counted (once every few seconds). Errors with no setpoint sent between
        them for longer than a pose may be stale leave the poses unanswered: a fail-safe stop,
        and the run ends (the same error would come back with each pose)."""
        now = self._wall_clock()
        self._errors += 1
        if self._errors == 1:
            self._error_said = now
            log.error("%s", what, exc_info=exc)  # its traceback, once
        elif now - self._error_said > WARN_EVERY_S:
            self._error_said = now
            log.error("%s: %s: %s (%d errors so far)", what, type(exc).__name__, exc, self._errors)
        core = self.core
        last, self._last_error_wall = self._last_error_wall, now
        if not core.steering:
            self._failing_since = None  # no setpoint is due: nothing is left unanswered
            return
        if self._failing_since is None or now - last > core.wall_stale_s:
            self._failing_since = now  # a new run of errors (not one of an old one)
        if now - self._failing_since > core.wall_stale_s and not core.done:
            core.fault(f"{what}: {type(exc).__name__}: {exc}")
            self._carry_out()

    def _carry_out_one(self, a: Action, t_in: float | None) -> None:
        if isinstance(a, Setpoint):
            self._setpoint(a.speed_m_s, a.yaw_rate_rad_s)
            self._failing_since = None
            if a.step is not None and a.state is not None:
                now = time.perf_counter()
                if t_in is not None:
                    self.stats.latencies_us.append((now - t_in) * 1e6)
                if self.stats.first_step_wall is None:
                    self.stats.first_step_wall = now
                self.stats.last_step_wall = now
                st = a.state
                world = self.world.at(a.t_s)
                clearance = world.clearance(st.x_m, st.y_m) if world.obstacles else math.inf
                self.log.append(a.t_s, st, a.step, clearance)
        elif isinstance(a, Timesync):
            self.telemetry.timesync_sent(a.t_ns)
            self._send(self.codec.mav.timesync_encode(0, a.t_ns))
        elif isinstance(a, Say):
            log.log(a.level, "%s", a.text, extra={GCS_FLAG: True})
        elif isinstance(a, GcsValues):
            boot_ms = int(a.t_boot_s * 1000.0) & 0xFFFFFFFF
            for name, value in a.values:
                self._send(self.codec.mav.named_value_float_encode(boot_ms, name.encode(), value))
        elif isinstance(a, Command):
            self._command(a)
        elif isinstance(a, Finish):
            self.done.set()

    def _command(self, a: Command) -> None:
        if a.kind == "cancel":
            if self._failsafe_task is not None:
                self._failsafe_task.cancel()
                self._failsafe_task = None
        elif a.kind == "failsafe":
            self._cancel_resume()  # the fail-safe's mode request must not wait behind it
            self._failsafe_task = asyncio.create_task(self._failsafe_then())
        elif a.kind == "rates":
            if self._rates_task is None or self._rates_task.done():
                self._rates_task = asyncio.create_task(self._ask_rates_again())
        elif a.kind == "engage":
            self._cancel_resume()  # one resume at a time
            self._recover_task = asyncio.create_task(self._resume(a.reconfigure))
        elif a.kind == "origin":
            if self._origin_task is not None:
                self._origin_task.cancel()
            self._origin_task = asyncio.create_task(self._follow_origin())

    def _cancel_resume(self) -> None:
        if self._recover_task is not None and not self._recover_task.done():
            self._recover_task.cancel()
        self._recover_task = None

    def _arm_timer(self) -> None:
        """One timer for the core's deadline: re-armed only when the deadline comes earlier
        than the one pending; a timer that fires early re-arms for the new deadline."""
        at = self.core.deadline()
        if at is None or at >= self._timer_at:
            return
        if self._timer is not None:
            self._timer.cancel()
        self._timer_at = at
        delay = max(0.0, at - self._wall_clock())
        self._timer = asyncio.get_running_loop().call_later(delay, self._on_timer)

    def _on_timer(self) -> None:
        self._timer, self._timer_at = None, math.inf
        self.core.tick(self._wall_clock())
        if self.core.actions:
            self._carry_out()
        self._arm_timer()

    async def _failsafe_then(self) -> None:
        await self._failsafe()
        self.core.failsafe_answered()
        self._carry_out()

    async def _ask_rates_again(self) -> None:
        try:
            await self._configure(initial=False)
        except (CommandError, ServiceError) as exc:
            log.warning("asking for the stream rates again: %s", exc)

    async def _resume(self, reconfigure: bool) -> None:
        """After a fail-safe or a restart, the pose healthy again: reconfigure (a restarted
        autopilot forgot the stream rates) and ask for the guided mode and arming again."""
        try:
            if reconfigure:
                await self._configure(initial=False)
            await self._engage()
        except (CommandError, ServiceError) as exc:
            log.error("could not resume: %s", exc)
            self.core.engage_failed()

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

    def _enter(self, phase: Phase) -> None:
        """A phase of the shell's procedures, said when it begins (not with the next message)."""
        self.core.enter(phase)
        self._carry_out()

    def _stop_setpoints(self) -> None:
        self.core.stop()
        self._carry_out()

    # -- tasks ------------------------------------------------------------------------------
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
        core = self.core
        mode = (
            self.profile.mode_name(tel.custom_mode)
            if self.profile and tel.custom_mode is not None
            else "?"
        )
        link = "no pose yet"
        if core.last_pose_wall is not None:
            age = self._wall_clock() - core.last_pose_wall
            link = f"pose age {age:.2f} s, {100 * core.pose_loss:.0f}% poses missing"
        rows = self.log.rows
        err = "-"
        if rows:
            last = rows[-1]
            err = f"tracking {last[_TRACKING]:.2f} m, cross-track {abs(last[_CROSS_TRACK]):.2f} m"
        near = core.nearest_m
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
        sent = ""
        frames_dropped = getattr(self.endpoint, "frames_dropped", 0)
        if frames_dropped:
            sent = f", {frames_dropped} of ours dropped whole (link full)"
        return (
            f"[{self.phase}] {mode} {'armed' if tel.armed else 'disarmed'} | {link} | "
            f"t {core.mission_t:.1f}/{self.scenario.duration_s:.0f} s | {err} | {obs} | "
            f"dropped {dropped} frames{signing}, {unknown} of ids not in the dialect, "
            f"{foreign} foreign, "
            f"{tel.counters.out_of_order} out of order{sent}"
        )

    @property
    def streams(self) -> tuple[str, ...]:
        """The messages asked for: what the service reads (sensors only when it avoids)."""
        return POSE_STREAMS + (SENSOR_STREAMS if self.scenario.avoidance else ())

    def _fit_link(self) -> None:
        """On a link of known capacity (a serial port), check that the streams asked for and
        the setpoints answering them fit; if not, lower the pose rate to what fits, loudly."""
        capacity = self.endpoint.capacity_bytes_per_s
        if capacity is None:
            return
        rate = self.mission.service.telemetry_rate_hz
        signed = self.opt.signing is not None
        down = dict.fromkeys(self.streams, rate)
        up = {"SET_POSITION_TARGET_LOCAL_NED": rate, **UPLINK_HOUSEKEEPING_HZ}
        gcs = self.mission.service.gcs_rate_hz
        if gcs > 0.0:
            up["NAMED_VALUE_FLOAT"] = GCS_VALUES * gcs
        plan = budget.plan(down, up, capacity, signed=signed, link=self.endpoint.description)
        assert self.profile is not None
        least = max(self.profile.min_rate_hz, 2.0 / self.core.stale_s)
        if not plan.fits or (plan.pose_rate_hz or 0.0) < least:
            raise ServiceError(
                f"LINK BUDGET: {plan.describe()}; this vehicle cannot be guided below "
                f"{least:g} Hz (the autopilot wants setpoints at {self.profile.min_rate_hz:g} "
                f"Hz, a pose is stale after {self.core.stale_s:g} s): use a faster link, or "
                "ask for fewer streams (no avoidance)"
            )
        if plan.lowered:
            self.pose_rate_hz = plan.pose_rate_hz or rate
            self.core.pose_rate_hz = self.pose_rate_hz
            if gcs > 0.0:
                self.core.gcs_rate_hz = plan.up_rates["NAMED_VALUE_FLOAT"] / GCS_VALUES
            log.error("LINK BUDGET: %s", plan.describe())
        else:
            log.info("link budget: %s", plan.describe())

    async def _interval(self, name: str, rate_hz: float) -> int:
        """Ask for ``name`` at ``rate_hz``; the result (-1: no answer)."""
        msg_id = getattr(mav, f"MAVLINK_MSG_ID_{name}")
        try:
            return await self.commands.run(
                self.target, mav.MAV_CMD_SET_MESSAGE_INTERVAL, msg_id, 1e6 / rate_hz
            )
        except CommandError:
            return -1

    async def _pose_rate(self, rate: float) -> float:
        """The highest rate, from ``rate`` down the steps of :data:`RATE_STEPS_HZ`, that the
        autopilot accepts for every pose stream (ArduPilot denies a rate its scheduler loop
        cannot keep: 50 Hz at SCHED_LOOP_RATE 50); said when it is below the one asked."""
        for r in (rate, *(s for s in RATE_STEPS_HZ if s < rate)):
            results = [await self._interval(name, r) for name in POSE_STREAMS]
            if all(x == mav.MAV_RESULT_ACCEPTED for x in results):
                if r < rate:
                    log.warning(
                        "TELEMETRY RATE: the autopilot refused %g Hz for the pose; it accepts "
                        "%g Hz, which the service uses",
                        rate,
                        r,
                    )
                    self.pose_rate_hz = r
                    self.core.pose_rate_hz = r
                return r
            if not any(x == mav.MAV_RESULT_DENIED for x in results):
                break  # not a rate it cannot keep: unsupported, or no answer
            if r <= max(self.profile.min_rate_hz if self.profile else 0.0, 2.0 / self.core.stale_s):
                break
        return 0.0

    async def _configure(self, initial: bool = True) -> None:
        """Ask for the stream rates (and, the first time, the home for degree waypoints).

        A message the autopilot refuses falls back to REQUEST_DATA_STREAM for its group
        alone, and only when no message of that group was accepted (the group request would
        override the accepted rates); otherwise it is said to be missing."""
        rate = self.pose_rate_hz
        accepted: set[str] = set()
        refused: list[str] = []
        if await self._pose_rate(rate):
            rate = self.pose_rate_hz
            accepted.update(POSE_STREAMS)
        else:
            refused.extend(POSE_STREAMS)
            log.warning("SET_MESSAGE_INTERVAL for the pose streams refused at every rate")
        for name in self.streams:
            if name in POSE_STREAMS:
                continue
            result = await self._interval(name, rate)
            if result == mav.MAV_RESULT_ACCEPTED:
                accepted.add(name)
            else:
                refused.append(name)
                log.warning("SET_MESSAGE_INTERVAL for %s refused (%d)", name, result)
        groups: dict[int, list[str]] = {}
        for name in refused:
            group = STREAM_GROUP[name]
            shared = [m for m, g in STREAM_GROUP.items() if g == group and m in accepted]
            if shared:
                log.warning(
                    "%s: not streamed by this autopilot (its group also holds %s, kept at the "
                    "rate accepted)",
                    name,
                    ", ".join(shared),
                )
            else:
                groups.setdefault(group, []).append(name)
        for group, names in groups.items():
            log.warning(
                "falling back to REQUEST_DATA_STREAM at %.0f Hz for %s", rate, ", ".join(names)
            )
            self._send(
                self.codec.mav.request_data_stream_encode(
                    self.target[0], self.target[1], group, round(rate), 1
                )
            )
        if initial and self.mission.reference.source == "autopilot":
            await self._download_mission()
        if initial and self.mission.reference.waypoints_deg:
            await self._get_home()
        elif initial and (
            self.core.scenario.traffic is not None or self.mission.service.after_restart == "resume"
        ):
            await self._origin_if_any()

    async def _download_mission(self) -> None:
        """``reference.source: autopilot``: the autopilot's mission and fence, downloaded over
        the mission protocol, become the path and obstacles; what cannot be flown is named."""
        assert self.profile is not None
        try:
            items = await self.missions.download(self.target, mav.MAV_MISSION_TYPE_MISSION)
            fence = await self.missions.download(self.target, mav.MAV_MISSION_TYPE_FENCE)
            rally = await self.missions.download(self.target, mav.MAV_MISSION_TYPE_RALLY)
        except MissionError as exc:
            raise ServiceError(str(exc)) from None
        if rally:
            log.warning("the autopilot's rally points (%d): not flown: skipped", len(rally))
        where = "the autopilot's mission"
        try:
            plan = planfile.from_autopilot(
                where, items, fence, home_first=self.profile.name == "ardupilot"
            )
        except planfile.PlanError as exc:
            raise ServiceError(str(exc)) from None
        cruise = None
        if plan.speed_m_s is None and not self.mission.reference.speed_given:
            timeout = PARAM_TIMEOUT_S / self.opt.time_scale
            values = await self.params.read(self.target, ["WP_SPEED"], timeout)
            cruise = values.get("WP_SPEED")
        try:
            self.mission = mission_mod.with_plan(self.mission, plan, cruise)
        except mission_mod.MissionError as exc:
            raise ServiceError(str(exc)) from None
        log.info(
            "%s: %d items, %d waypoints at %g m/s; fence: %d items, %d zones",
            where,
            len(items),
            len(plan.waypoints_deg),
            self.mission.reference.speed_m_s,
            len(fence),
            len(plan.fences),
        )
        for note in plan.notes:
            log.warning("%s", note)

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
        self.core.limits = lim
        missing = [n for n in p.params if n not in values]
        log.info(
            "autopilot limits: %s%s",
            lim.describe(),
            f" (not read: {', '.join(missing)})" if missing else "",
        )
        if self.setpoint_form == "bearing":
            self.bearing_horizon_s = p.bearing_horizon_s(lim, 1.0 / self.pose_rate_hz)
            log.info(
                "setpoints as a velocity bearing: the yaw rate times %.3f s from the nose "
                "(1 / RO_YAW_P + half a pose period)",
                self.bearing_horizon_s,
            )
        if lim.own_avoidance and self.scenario.avoidance is not None:
            log.warning(
                "TWO AVOIDERS: the autopilot runs its own obstacle avoidance in %s (%s) and so "
                "does vfmav (avoidance.enabled): both act on the vehicle. Set AVOID_ENABLE 0 "
                "to leave avoidance to vfmav, or avoidance.enabled: false to leave it to the "
                "autopilot; vfmav changes no parameter itself",
                self._guided_name,
                lim.own_avoidance,
            )
        elif lim.own_avoidance:
            log.info(
                "the autopilot's own obstacle avoidance is on (%s): it may slow or steer the "
                "vehicle near fences and obstacles it senses",
                lim.own_avoidance,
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
        planned = self._steering_from(
            lim,
            replace(
                mine,
                speed_max_m_s=speed_max,
                accel_max_m_s2=accel_max,
                yaw_rate_max_rad_s=yaw_max,
            ),
        )
        if planned != mine:
            vehicle = replace(self.scenario.vehicle, limits=planned)
            self.core.scenario = replace(self.scenario, vehicle=vehicle)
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
    def _steering_from(lim: AutopilotLimits, mine: Limits) -> Limits:
        """A mission that takes the vehicle for one that pivots, on an autopilot that says it
        steers like a car: plan with the car (its least radius, and its lateral limit where
        the mission has none), loudly, so that the law creeps instead of asking for a turn
        at rest."""
        radius = lim.turn_radius_min_m
        if lim.skid_steer is not False or not radius or mine.steering == "ackermann":
            return mine
        lateral = mine.lateral_accel_max_m_s2
        if math.isinf(lateral) and lim.lateral_accel_max_m_s2 is not None:
            lateral = lim.lateral_accel_max_m_s2
        log.error(
            "AUTOPILOT LIMIT: the mission's vehicle turns where it stands (vehicle.steering: "
            "%s) but the autopilot steers like a car (%s): planning with steering ackermann, "
            "least turn radius %.3g m",
            mine.steering,
            lim.sources.get("turn_radius_min_m", "?"),
            radius,
        )
        return replace(
            mine, steering="ackermann", turn_radius_min_m=radius, lateral_accel_max_m_s2=lateral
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
        # a parameter comes as a float32: the mission's own value read back is not beyond it
        if (
            autopilot is None
            or mission <= autopilot
            or math.isclose(mission, autopilot, rel_tol=1e-6)
        ):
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
                "AUTOPILOT LIMIT: the mission allows %s %s of %g %s (%s) but %s %s",
                "an" if what[0] in "aeiou" else "a",
                what,
                mission,
                unit,
                field_name,
                plan,
                unit,
            )
        return autopilot

    async def _request_origin(self, attempts: int) -> None:
        for _ in range(attempts):
            if self.telemetry.home is not None:
                break
            self._origin.clear()
            with contextlib.suppress(CommandError):
                await self.commands.run(
                    self.target, mav.MAV_CMD_REQUEST_MESSAGE, mav.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN
                )
            with contextlib.suppress(TimeoutError):  # the origin follows the command's answer
                await asyncio.wait_for(self._origin.wait(), ORIGIN_WAIT_S)

    async def _origin_if_any(self) -> None:
        """Other vehicles' GLOBAL_POSITION_INT are placed about the autopilot's origin, and
        after a restart the mission's frame follows the origin's move: ask for it (a run goes
        on without; traffic heard is then not avoided, and the core says so)."""
        await self._request_origin(2)
        self.core.mission_origin = self.telemetry.home
        if self.telemetry.home is None:
            log.info(
                "the autopilot sent no GPS_GLOBAL_ORIGIN: other vehicles cannot be placed, "
                "nor a restart's new origin"
            )

    async def _follow_origin(self) -> None:
        """A restarted autopilot's new origin, asked for until it comes (the core waits for it
        before guiding again); none within :data:`ORIGIN_AFTER_RESTART_S` ends the run."""
        tel, core = self.telemetry, self.core
        deadline = self._wall_clock() + ORIGIN_AFTER_RESTART_S
        while core.origin_pending:
            if tel.home is not None:
                core.origin_known(tel.home)
            elif self._wall_clock() > deadline:
                core.abort(
                    "AUTOPILOT RESTARTED and sent no GPS_GLOBAL_ORIGIN within "
                    f"{ORIGIN_AFTER_RESTART_S:g} s: the mission cannot be placed in its new "
                    "local frame"
                )
            else:
                await self._request_origin(1)
                if tel.home is None:
                    await asyncio.sleep(ORIGIN_RETRY_S)
                continue
            self._carry_out()

    async def _get_home(self) -> None:
        await self._request_origin(5)
        if self.telemetry.home is None:
            raise ServiceError(
                "the mission's waypoints are in degrees but the autopilot sent no GPS_GLOBAL_ORIGIN"
            )
        self.core.scenario = build(self.mission, self.telemetry.home)
        self.core.mission_origin = self.telemetry.home
        log.info("waypoints projected about the autopilot's origin %s", self.telemetry.home)

    async def _engage(self) -> None:
        assert self.profile is not None
        p = self.profile
        tel = self.telemetry
        if self.opt.set_mode and not self.guided and p.prestream_s > 0.0:
            self._enter(Phase.PRESTREAM)
            await asyncio.sleep(p.prestream_s / self.opt.time_scale)
        # from here each pose is answered (a stop setpoint until the vehicle is engaged): a
        # lockstep SITL's first pose after arming needs its reply
        self._enter(Phase.READY)
        if self.opt.set_mode and not self.guided:
            if self.core.pilot_took_over():  # during the prestream: the pilot's choice stands
                self._carry_out()
                return
            log.info("asking for %s", p.mode_name(p.guided_mode))
            result = await self.commands.run(
                self.target, mav.MAV_CMD_DO_SET_MODE, *p.set_mode_params(p.guided_mode)
            )
            if result != mav.MAV_RESULT_ACCEPTED:
                raise ServiceError(f"the autopilot refused the guided mode (result {result})")
            self._guided_asked_wall = self._wall_clock()
        if self.opt.arm and not tel.armed:
            log.info("arming")
            result = await self.commands.run(self.target, mav.MAV_CMD_COMPONENT_ARM_DISARM, 1.0)
            if result != mav.MAV_RESULT_ACCEPTED:
                raise ServiceError(f"the autopilot refused to arm (result {result})")
        said = self._wall_clock() - 3.0  # first word after 2 s: a heartbeat may be on its way
        while not self.core.engaged:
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
            self._heard.clear()  # each heartbeat may bring the mode and arming
            with contextlib.suppress(TimeoutError):
                await asyncio.wait_for(self._heard.wait(), max(0.01, said + 5.0 - now))

    async def _main(self) -> None:
        try:
            await asyncio.wait_for(self._heard.wait(), 30.0)
        except TimeoutError:
            raise ServiceError(f"no autopilot heartbeat on {self.endpoint.description}") from None
        self._enter(Phase.CONFIGURE)
        self._fit_link()
        await self._configure()
        await self._read_limits()
        g = self.mission.guidance
        # a setpoint answering a pose shows in the next pose at the earliest; the yaw lead is
        # the autopilot form's estimate of the yaw loop's lag beyond that
        lead = g.yaw_lead_s if g.form == "autopilot" else 0.0
        self.core.begin(self.scenario, self.autopilot_limits, lead + 1.0 / self.pose_rate_hz)
        self.world = self.scenario.world
        await self._engage()
        await self.done.wait()
        log.info("%s: stopping the vehicle", self.exit_reason, extra={GCS_FLAG: True})

    async def run(self) -> str:
        """Run until the mission ends (or is cancelled); always leaves the vehicle stopped."""
        RUNNING.set(self)  # this task's context, and the socket callbacks opened from it
        if self.opt.out is not None:
            self.tlog = (self.opt.out / f"{self.mission.name}.tlog").open("wb")
        await self.endpoint.open(self.on_data)
        gcs = GcsText(self) if self.mission.service.gcs_text else None
        if gcs is not None:
            logging.getLogger("vfmav").addHandler(gcs)
        try:
            async with asyncio.TaskGroup() as tg:
                tasks = [
                    tg.create_task(self._heartbeats()),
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
            if gcs is not None:
                logging.getLogger("vfmav").removeHandler(gcs)
        return self.exit_reason

    def statustext(self, level: int, text: str) -> None:
        """``text`` to the ground station (STATUSTEXT, chunked when long), as ``vfmav: ...``."""
        self._text_id = self._text_id % 65535 + 1
        for msg in mc.statustexts(self.codec, level, f"vfmav: {text}", self._text_id):
            self._send(msg)

    async def _shutdown(self) -> None:
        for task in (self._failsafe_task, self._rates_task, self._recover_task, self._origin_task):
            if task is not None and not task.done():
                task.cancel()
        if self._timer is not None:
            self._timer.cancel()
            self._timer, self._timer_at = None, math.inf
        core = self.core
        controlling = (
            core.phase in (Phase.ACTIVE, Phase.READY) and self.telemetry.system is not None
        )
        mode = self.telemetry.custom_mode
        ours = (
            core.guided
            or mav.MAV_CMD_DO_SET_MODE in self.commands.pending
            or self._wall_clock() - self._guided_asked_wall < GUIDED_SHOWS_S
            or (mode is not None and mode == core.failsafe_asked)  # the fail-safe's
        )
        if controlling and core.hands_off:
            log.info("the vehicle was never taken: left as it is")
            controlling = False
        elif controlling and not ours:
            # the pilot has the vehicle (a mode of their choice): no stop, no mode asked for
            log.info(
                "the vehicle is in %s, not %s: left as the pilot has it",
                "an unknown mode"
                if self.profile is None or mode is None
                else self.profile.mode_name(mode),
                core.guided_name,
            )
            controlling = False
        if controlling:
            self._stop_setpoints()
            with contextlib.suppress(Exception):  # the failsafe mode; NONE asks for nothing
                await asyncio.wait_for(self._failsafe(), 5.0)
            if self.opt.disarm_at_end:
                with contextlib.suppress(Exception):
                    await asyncio.wait_for(
                        self.commands.run(self.target, mav.MAV_CMD_COMPONENT_ARM_DISARM, 0.0), 3.0
                    )
        self._enter(Phase.STOPPED)
        await self.endpoint.close()
        if self.tlog is not None:
            self.tlog.close()
            self.tlog = None
        self.log.close()
        log.info("%s", self.status_line())

    def metrics(self) -> dict[str, Any]:
        """The run's metrics: over every step, or (a run longer than the rows held in memory)
        over the newest ones, said once."""
        if not self.log.rows:
            return {}
        if not self.log.complete:
            log.warning(
                "metrics over the last %.0f s of the run (%d of %d steps held in memory%s)",
                self.log.kept_s(),
                len(self.log.rows),
                self.log.total,
                f"; every step is in {self.log.streamed_to}" if self.log.streamed_to else "",
            )
        return metrics.compute(
            self.log.series(bool(self.world.obstacles)),
            self.scenario.path,
            self.mission.service.tolerance_m,
        )

    def latency_summary(self) -> dict[str, float]:
        """Pose-in to setpoint-out latency, and the wall time the guided part took."""
        lat = sorted(self.stats.latencies_us)
        if not lat:
            return {}
        st = self.stats
        guided = {}
        if st.first_step_wall is not None and st.last_step_wall is not None:
            guided = {"guided_wall_s": st.last_step_wall - st.first_step_wall}
        return {
            "latency_p50_us": lat[len(lat) // 2],
            "latency_p99_us": lat[int(len(lat) * 0.99)],
            **guided,
        }
