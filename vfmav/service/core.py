"""The service's state machine, sans I/O: events in, actions out.

:class:`ServiceCore` holds the phases, the pause, the fail-safe latch, the autopilot restart
and the mission clock, and runs one guidance step per fresh pose. It never touches a socket,
a clock or a task: each event method (:meth:`pose`, :meth:`heartbeat`, :meth:`tick`,
:meth:`loop_delay`, :meth:`restart`, :meth:`failsafe_answered`) takes the wall time it
happened at and appends :data:`Action` objects to :attr:`ServiceCore.actions`, which the
asyncio shell (:mod:`vfmav.service.shell`) drains and carries out: a setpoint, a command to
run, a line to log, the end of the run. :meth:`deadline` says when :meth:`tick` is next due
(the stale-pose limit), so the shell arms one timer per event instead of polling.

Phases::

    CONNECT -> CONFIGURE -> PRESTREAM -> READY -> ACTIVE -> STOPPED
                                          ^________|  (autopilot restart: READY again)

READY waits for the guided mode and arming; ACTIVE guides. Leaving the guided mode (or
disarming) mid-mission *pauses*: no setpoints, the mission clock stands still. A stale pose
or a refused check *fails safe*: stop setpoints, the failsafe mode asked for, and the
*latch*: no setpoint until the vehicle has left the guided mode and come back.
"""

from __future__ import annotations

import collections
import enum
import logging
import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Literal

from vfmav.geo import Home, to_ned
from vfmav.guidance import AT_REST_M_S, Blocked, Guidance, Scenario, Step, reported_state
from vfmav.law import CREEP_MAX_S, VehicleState
from vfmav.mavlink.autopilot import AutopilotLimits, Profile
from vfmav.mavlink.telemetry import Pose, Telemetry
from vfmav.mission import ServiceSpec
from vfmav.monitor import Monitor
from vfmav.traffic import Track

LINK_WINDOW_S = 5.0
TIMESYNC_PERIOD_S = 1.0
STOP_SETPOINTS = 3
BRAKE_WAIT_S = 10.0
"""A blocked run ends this long after the brake even if the vehicle has not come to rest."""
RECOVER_HEALTHY_S = 1.0
"""After a fail-safe or a restart the pose must have been fresh for this long (autopilot
time) before the guided mode is asked for again."""
WARN_EVERY_S = 5.0
ORIGIN_MOVED_M = 0.01
"""A restarted autopilot's origin further than this from the old one moves the mission."""
TRAFFIC_QUIET_S = 2.0
"""A conflict with traffic is over (and said so) once its force has not pushed this long."""


class Phase(enum.Enum):
    CONNECT = "connect"
    CONFIGURE = "configure"
    PRESTREAM = "prestream"
    READY = "ready"
    ACTIVE = "active"
    STOPPED = "stopped"


class Latch(enum.Enum):
    """The fail-safe latch: after a fail-safe stop, guidance resumes only on a fresh entry
    into the guided mode (LATCHED -> the vehicle leaves it -> RELEASED -> back in it)."""

    OFF = "off"
    LATCHED = "latched"
    RELEASED = "released"


# -- actions --------------------------------------------------------------------------------
@dataclass(slots=True)
class Setpoint:
    """Send this speed and yaw rate (the shell writes it in the autopilot's form).
    ``step`` is the guidance step it came from (None for a stop or a held setpoint)."""

    speed_m_s: float
    yaw_rate_rad_s: float
    step: Step | None = None
    t_s: float = 0.0
    state: VehicleState | None = None


@dataclass(slots=True)
class Timesync:
    """Send a TIMESYNC request stamped with this autopilot time (ns)."""

    t_ns: int


@dataclass(slots=True)
class Command:
    """A transaction for the shell to run: ``failsafe`` (the failsafe mode; its answer comes
    back as :meth:`ServiceCore.failsafe_answered`), ``engage`` (the guided mode and arming
    again, after reconfiguring a restarted autopilot when ``reconfigure``), ``rates`` (ask
    for the stream rates again), ``cancel`` (drop the commands meant for an old autopilot),
    ``origin`` (ask a restarted autopilot for its new origin: :meth:`ServiceCore.origin_known`
    when it comes)."""

    kind: Literal["failsafe", "engage", "rates", "cancel", "origin"]
    reconfigure: bool = False


@dataclass(slots=True)
class Say:
    """A line for the log (``level``: logging's)."""

    level: int
    text: str


@dataclass(slots=True)
class GcsValues:
    """Guidance values for a ground station (name <= 10 characters, value), at
    ``service.gcs_rate_hz``, stamped with the autopilot time of the pose they answer."""

    t_boot_s: float
    values: tuple[tuple[str, float], ...]


@dataclass(slots=True)
class Finish:
    """The run ends: stop the vehicle and shut down."""

    reason: str


Action = Setpoint | Timesync | Command | Say | GcsValues | Finish

Controller = Callable[[Pose, VehicleState, float, float], Setpoint]
"""A guidance step in place of the law (``vfmav identify``'s plan): (pose, mission-frame
state, mission time, dt) -> the setpoint."""


@dataclass
class Counters:
    setpoints: int = 0
    steps: int = 0
    stale_stops: int = 0
    pauses: int = 0


class ServiceCore:
    """The service's decisions. ``telemetry`` is the (sans-I/O) telemetry the shell feeds;
    the core reads mode, arming and counters from it."""

    def __init__(
        self,
        scenario: Scenario,
        telemetry: Telemetry,
        stale_pose_s: float,
        time_scale: float = 1.0,
        pause_ends_run: bool = False,
    ) -> None:
        self.scenario = scenario
        self.svc: ServiceSpec = scenario.mission.service
        self.tel = telemetry
        self.pose_rate_hz = self.svc.telemetry_rate_hz
        """The pose rate asked for (lower than the mission's on a slow link)."""
        self.stale_s = stale_pose_s
        self.wall_stale_s = stale_pose_s / time_scale
        self.pause_ends_run = pause_ends_run
        self.actions: list[Action] = []
        self.phase = Phase.CONNECT
        self.latch = Latch.OFF
        self.profile: Profile | None = None
        self.limits = AutopilotLimits()
        self.guidance: Guidance | None = None
        self.controller: Controller | None = None
        self.monitor: Monitor | None = None
        self.not_following: list[str] = []
        """Channels the vehicle stopped following at some time of the run (in order)."""
        self.counters = Counters()
        self.done = False
        self.exit_reason = ""
        # the mission clock (autopilot time)
        self.mission_t0: float | None = None
        self.mission_t = 0.0
        self.paused_since: float | None = None
        self.resume_at: float | None = None
        self.last_step_t: float | None = None
        self.frame: tuple[float, float, float, float, float, float, float] | None = None
        """The autopilot's local NED to the mission frame: a point (``service.anchor: start``:
        the pose's position) and where it goes (the start's position), the rotation (rad) and
        its cosine and sine. None: the same frame (anchor origin, until a restart that moved
        the origin: :meth:`shift_origin`)."""
        # the link
        self.last_pose_wall: float | None = None
        self.pose_times: collections.deque[float] = collections.deque()
        self.min_pose_interval = math.inf
        self.pose_loss = 0.0
        self.link_warned_wall = -math.inf
        self.delay_warned_wall = -math.inf
        self.last_timesync_t = -math.inf
        self.disorder_seen = 0
        # recovery after a fail-safe or a restart
        self.need_engage = False
        self.engage_from: frozenset[int] | None = None
        """After a fail-safe, the modes the vehicle may be in for the service to ask for the
        guided mode again (the guided mode, the failsafe mode it asked for): any other is the
        pilot's choice, and the pilot's choice stands (None: no such check, after a restart)."""
        self.reconfigure = False
        self.may_engage = False
        """The user let the service ask for the mode or arming (``--set-mode`` / ``--arm``)."""
        self.takes_engaged = False
        """``--set-mode``: a vehicle already in the guided mode and armed when guidance is ready
        is the service's to guide. Without it, such a vehicle (a service restarted after a
        crash, the vehicle left in GUIDED) is not taken until the pilot switches it out of the
        guided mode and back: :attr:`hands_off` until then."""
        self.hands_off = False
        self.ready_seen = False
        self.failsafe_asked: int | None = None
        """The mode the last fail-safe asked for (None: none asked for)."""
        self.mission_origin: Home | None = None
        """The autopilot's origin the mission's frame is about (degree waypoints projected,
        the frame shifted after a restart that moved it); None: not known."""
        self.origin_pending = False
        """An autopilot restarted with a mission origin known: no guidance until its new
        origin is (the shell asks for it, then :meth:`origin_known`)."""
        self.nearest_m = math.inf
        self.gcs_t = -math.inf
        """Mission time of the last :class:`GcsValues`."""
        self.gcs_rate_hz = self.svc.gcs_rate_hz
        """Their rate (lower than the mission's on a slow link)."""
        self.blocked: Blocked | None = None
        """The guidance found the way blocked and the vehicle has stopped: the run ends."""
        self.traffic_heard: set[str] = set()
        """The other vehicles heard so far (each said once)."""
        self.avoiding: dict[str, float] = {}
        """The tracks the traffic force pushed against in this conflict, and when it last did."""
        self.min_traffic_m = math.inf
        """The least distance to another vehicle or moving obstacle over the run."""
        self.scans_taken = 0
        """The telemetry's scan count at the last step (a higher one now: a fresh scan)."""

    # -- set-up (the shell's procedures) ----------------------------------------------------
    def begin(self, scenario: Scenario, limits: AutopilotLimits, yaw_lag_s: float) -> None:
        """Configured: plan with ``scenario`` (the autopilot's limits applied), judge the
        vehicle's authority with ``limits`` and a yaw lag of ``yaw_lag_s``."""
        self.scenario = scenario
        self.limits = limits
        self.guidance = Guidance(scenario)
        self.creep_stopped = False
        self.monitor = Monitor(self.svc.not_following_s, limits, yaw_lag_s)

    def enter(self, phase: Phase) -> None:
        if phase is not self.phase:
            self._say(logging.INFO, f"phase {phase.value}")
        self.phase = phase
        if phase is Phase.READY and not self.ready_seen:
            self.ready_seen = True
            if self.engaged and not self.takes_engaged:
                self.hands_off = True
                self._say(
                    logging.WARNING,
                    f"the vehicle is in {self.guided_name} and armed already: the mission starts "
                    f"when the pilot switches it out of {self.guided_name} and back (a service "
                    "that starts does not take a vehicle on its own; --set-mode lets it)",
                )

    @property
    def guided(self) -> bool:
        mode = self.tel.custom_mode
        return self.profile is not None and mode is not None and self.profile.is_guided(mode)

    @property
    def engaged(self) -> bool:
        """In the guided mode and armed: the vehicle takes setpoints."""
        return self.guided and self.tel.armed

    @property
    def steering(self) -> bool:
        """Guidance answers each pose with its setpoint (not paused, not stopped)."""
        return (
            self.phase is Phase.ACTIVE
            and self.latch is Latch.OFF
            and self.paused_since is None
            and not self.done
        )

    @property
    def guided_name(self) -> str:
        return self.profile.mode_name(self.profile.guided_mode) if self.profile else "GUIDED"

    def _say(self, level: int, text: str) -> None:
        self.actions.append(Say(level, text))

    def _finish(self, reason: str) -> None:
        if not self.done:
            self.done = True
            self.exit_reason = reason
            self.actions.append(Finish(reason))

    # -- events -----------------------------------------------------------------------------
    def pose(self, pose: Pose, now: float, t_in: float = 0.0) -> None:
        """A fresh pose (``now``: wall time it arrived)."""
        self.last_pose_wall = now
        self._link_quality(pose.t_s, now)
        self._timesync(pose)
        if self.done:
            return
        if self.phase is Phase.PRESTREAM:
            self._setpoint(0.0, 0.0)  # stream before the mode request (PX4 needs > 1 s)
            return
        if self.phase not in (Phase.READY, Phase.ACTIVE):
            return
        self._maybe_recover()
        active = self.engaged
        if self.origin_pending:
            if self.tel.home is not None:  # the new origin came (on its own or asked for)
                self.origin_known(self.tel.home)
            else:
                active = False
        if self.hands_off:
            if active:
                active = False
            else:
                self.hands_off = False
                self._say(
                    logging.INFO,
                    f"the vehicle is out of {self.guided_name} or disarmed: the mission starts "
                    f"when it is in {self.guided_name} and armed again",
                )
        if self.latch is not Latch.OFF:
            if not active:
                self.latch = Latch.RELEASED
            elif self.latch is Latch.RELEASED:
                self.latch = Latch.OFF
                self._say(
                    logging.INFO,
                    f"the vehicle is in {self.guided_name} again with a fresh pose: "
                    "guidance resumes",
                )
            else:
                if self.profile is not None and self.profile.name == "px4":
                    self._setpoint(0.0, 0.0)  # still in OFFBOARD (NONE): a stream, stopped
                return
        if not active:
            if self.phase is Phase.ACTIVE and self.paused_since is None:
                self.paused_since = pose.t_s
                self.counters.pauses += 1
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
            self._say(logging.INFO, f"back in {self.guided_name}: guidance resumes")
            if self.guidance is not None:
                self.guidance.reset()
            if self.monitor is not None:
                self.monitor.reset()
        self.phase = Phase.ACTIVE
        assert self.mission_t0 is not None
        t = pose.t_s - self.mission_t0
        dt = (pose.t_s - self.last_step_t) if self.last_step_t is not None else self.scenario.dt_s
        if not 0.0 < dt <= 1.0:
            dt = self.scenario.dt_s
        self.last_step_t = pose.t_s
        self._guide(pose, t, dt)

    def tick(self, now: float) -> None:
        """The timer :meth:`deadline` asked for: a pose gone stale fails safe."""
        if self.phase is not Phase.ACTIVE or self.paused_since is not None or self.done:
            return
        if self.latch is not Latch.OFF or self.last_pose_wall is None:
            return
        age = now - self.last_pose_wall
        if age > self.wall_stale_s:
            self._fail_safe(
                f"POSE STALE: no fresh pose for {age:.2f} s (limit {self.wall_stale_s:.2f} s)"
            )

    def deadline(self) -> float | None:
        """The wall time :meth:`tick` is next due (None: no timer needed)."""
        if self.phase is not Phase.ACTIVE or self.paused_since is not None or self.done:
            return None
        if self.latch is not Latch.OFF or self.last_pose_wall is None:
            return None
        return self.last_pose_wall + self.wall_stale_s * 1.0001

    def loop_delay(self, delay_s: float, now: float) -> None:
        """A TIMESYNC answer: the loop is ``delay_s`` old on the autopilot's clock (while
        guidance steers: not while the pilot has the vehicle)."""
        if self.phase is not Phase.ACTIVE or self.latch is not Latch.OFF:
            return
        if self.paused_since is not None:
            return
        svc = self.svc
        if delay_s > svc.loop_delay_max_s:
            self._fail_safe(
                f"LOOP DELAY {1000 * delay_s:.0f} ms (limit "
                f"{1000 * svc.loop_delay_max_s:.0f} ms): the law would steer on stale data"
            )
        elif delay_s > svc.loop_delay_warn_s and now - self.delay_warned_wall > WARN_EVERY_S:
            self.delay_warned_wall = now
            self._say(
                logging.WARNING,
                f"LINK QUALITY: the loop is {1000 * delay_s:.0f} ms old when its setpoint "
                "arrives (autopilot clock); the law assumes none",
            )

    def restart(self) -> None:
        """The autopilot's clock went back: it restarted."""
        started = self.mission_t0 is not None
        self.actions.append(Command("cancel"))  # commands meant for the old autopilot
        self.latch = Latch.OFF
        self.reconfigure = True
        self.mission_t0 = None
        self.last_step_t = None
        self.paused_since = None
        self.engage_from = None
        self.pose_times.clear()
        if self.guidance is not None:
            self.guidance.reset()
        if self.monitor is not None:
            self.monitor.reset()
        if started and self.svc.after_restart == "abort":
            self.resume_at = self.mission_t
            self.phase = Phase.READY
            self._say(
                logging.ERROR,
                "AUTOPILOT RESTARTED mid-mission (its clock went back): guidance stops; "
                "after_restart is abort",
            )
            self._finish("autopilot restarted: mission aborted")
            return
        if self.mission_origin is not None:
            # a restarted autopilot sets its origin anew (where the vehicle is at its first
            # fix) and its local positions are about that one: none is guided until it is known
            self.tel.home = None
            self.origin_pending = True
            self.actions.append(Command("origin"))
        elif started:
            self._say(
                logging.WARNING,
                "AUTOPILOT RESTARTED: its origin is unknown (no GPS_GLOBAL_ORIGIN before the "
                "restart): the mission resumes in its new local frame, which may not be the old "
                "one",
            )
        if not started:
            return
        self.resume_at = self.mission_t
        self.phase = Phase.READY
        self._say(
            logging.ERROR,
            f"AUTOPILOT RESTARTED mid-mission: no setpoints until it is in {self.guided_name} "
            f"and armed again; the mission resumes at t = {self.mission_t:.1f} s",
        )
        self.need_engage = True

    def fault(self, reason: str) -> None:
        """The shell could not answer the poses (an error in the guidance, or sending) for
        longer than a pose may be stale: stop as for a stale pose, and end the run."""
        if self.done:
            return
        if self.phase in (Phase.READY, Phase.ACTIVE) and self.latch is Latch.OFF:
            self._fail_safe(f"GUIDANCE ERROR: {reason}")
        self._finish(f"guidance error ({reason}): mission aborted")

    def abort(self, reason: str) -> None:
        """The run cannot go on safely: said, and it ends (exit 3); the shell stops the vehicle."""
        self._say(logging.ERROR, f"{reason}: mission aborted")
        self._finish(f"{reason}: mission aborted")

    def origin_known(self, new: Home) -> None:
        """A restarted autopilot's origin: the mission's frame follows its move."""
        if not self.origin_pending:
            return
        self.origin_pending = False
        old = self.mission_origin
        assert old is not None
        north, east = to_ned(old, new.lat_deg, new.lon_deg)
        moved = math.hypot(north, east)
        if moved > ORIGIN_MOVED_M:
            self._say(
                logging.WARNING,
                f"AUTOPILOT RESTARTED with its origin {moved:.1f} m away (N {north:.1f} "
                f"E {east:.1f}): the mission's frame follows it",
            )
            self.shift_origin(north, east)
        self.mission_origin = new

    def pilot_took_over(self) -> bool:
        """After a fail-safe: the vehicle is in a mode of neither the service's choosing nor
        the fail-safe's (the pilot's): said once, and no mode is asked for."""
        mode = self.tel.custom_mode
        allowed = self.engage_from
        if allowed is None or mode is None or mode in allowed:
            return False
        assert self.profile is not None
        self.need_engage = False
        self.engage_from = None
        self._say(
            logging.WARNING,
            f"the vehicle was switched to {self.profile.mode_name(mode)} after the fail-safe: "
            f"the pilot has it, and the service asks for no mode; guidance resumes when it is "
            f"in {self.guided_name} again",
        )
        return True

    def shift_origin(self, north_m: float, east_m: float) -> None:
        """The autopilot restarted with its origin this far from the old one (NED about the
        old): its local positions, about the new origin, are shifted into the old frame before
        the anchor's rotation and shift (the mission's frame follows the origin)."""
        if self.frame is None:
            self.frame = (-north_m, -east_m, 0.0, 0.0, 0.0, 1.0, 0.0)
            return
        px, py, sx, sy, rot, c, s = self.frame
        self.frame = (px - north_m, py - east_m, sx, sy, rot, c, s)

    def failsafe_answered(self) -> None:
        """The failsafe mode request is over (answered or timed out)."""
        after = self.svc.after_failsafe
        if after == "abort":
            self._finish("fail-safe stop: mission aborted (after_failsafe is abort)")
        elif after == "resume":
            self.need_engage = True
            assert self.profile is not None
            asked = self.profile.failsafe_mode(self.svc.failsafe_mode)
            self.engage_from = frozenset(
                m for m in (self.profile.guided_mode, asked) if m is not None
            )

    def engage_failed(self) -> None:
        """An engage after a fail-safe or restart failed: try again when healthy."""
        self.need_engage = True

    # -- inside -----------------------------------------------------------------------------
    def _paused(self) -> None:
        if self.pause_ends_run:
            self._finish("the pilot left GUIDED or disarmed: identification aborted")
            return
        self._say(logging.WARNING, "vehicle left GUIDED/armed: guidance paused (no setpoints)")

    def _maybe_recover(self) -> None:
        """After a fail-safe or a restart, once the pose has been fresh for a second, ask for
        the guided mode (and arming) again, if the user let us."""
        if not self.need_engage or not self.may_engage or self.latch is Latch.LATCHED:
            return
        if self.engaged and not self.reconfigure:  # guided and armed already: nothing to ask
            self.need_engage = False
            return
        if self.pilot_took_over():
            return
        times = self.pose_times
        if len(times) < 2 or times[-1] - times[0] < RECOVER_HEALTHY_S:
            return
        delay = self.tel.loop_delay_s
        if delay is not None and delay > self.svc.loop_delay_max_s:
            return  # the loop is still too slow to steer with
        self.need_engage = False
        self._say(
            logging.WARNING, f"the pose is healthy again: asking for {self.guided_name} to resume"
        )
        self.actions.append(Command("engage", reconfigure=self.reconfigure))
        self.reconfigure = False

    def _guide(self, pose: Pose, t: float, dt: float) -> None:
        state = self._mission_frame(pose)
        if self.controller is not None:
            sp = self.controller(pose, state, t, dt)
            self.actions.append(sp)
            self.counters.setpoints += 1
            self.counters.steps += 1
            self.mission_t = t
            if t >= self.scenario.duration_s:
                self._finish("mission complete")
            return
        assert self.guidance is not None
        sc = self.scenario
        expiry = self.svc.obstacle_expiry_s
        avoid = sc.avoidance is not None
        points = self.tel.scan_points(pose.t_s, expiry) if avoid else ()
        sectors = self.tel.sectors(pose.t_s, expiry) if avoid else ()
        if avoid and sc.known.obstacles:  # the fence: scanned as if it were seen
            x, y, psi = state.x_m, state.y_m, state.heading_rad
            points = [*points, *sc.scanner.points(sc.known, x, y, psi)]
        tracks = self._traffic(pose, t) if sc.traffic is not None else ()
        fresh = self.tel.scans != self.scans_taken
        self.scans_taken = self.tel.scans
        step = self.guidance.step(t, state, points, dt, sectors, tracks, fresh)
        if sc.traffic is not None:
            self._say_traffic(t, step)
        cmd = step.command
        stopped = bool(cmd.extra.get("creep_stopped"))
        if stopped != self.creep_stopped:
            self.creep_stopped = stopped
            if stopped:
                self._say(
                    logging.ERROR,
                    f"CREEP STOPPED at t = {t:.1f} s: the vehicle cannot turn where it stands, "
                    f"crept {CREEP_MAX_S:g} s without turning toward its reference (does it "
                    "follow the yaw-rate channel? is the way blocked?): stopped until the "
                    "reference is ahead of it",
                )
            else:
                self._say(logging.WARNING, f"the reference is ahead again at t = {t:.1f} s")
        self.actions.append(Setpoint(cmd.speed_m_s, cmd.yaw_rate_rad_s, step, t, state))
        self.counters.setpoints += 1
        self._gcs_values(t, pose.t_s, step)
        blocked = self.guidance.blocked
        if blocked is not None:
            self.mission_t = t
            self.counters.steps += 1
            if self.blocked is None:
                self.blocked = blocked
                self._say(logging.ERROR, blocked.describe())
            if abs(state.speed_m_s) < AT_REST_M_S or t - blocked.t_s > BRAKE_WAIT_S:
                self._finish("blocked")
            return
        if self.monitor is not None:
            self._watch_following(pose, t, state.speed_m_s, cmd.speed_m_s, cmd.yaw_rate_rad_s)
        self.counters.steps += 1
        self.mission_t = t
        self.nearest_m = cmd.obstacle.nearest_m if cmd.obstacle else math.inf
        if t >= sc.duration_s or (
            step.match.at_end and state.speed_m_s < 0.05 and sc.trajectory is None
        ):
            self._finish("mission complete")

    def _gcs_values(self, t: float, t_boot_s: float, step: Step) -> None:
        """Every ``1 / service.gcs_rate_hz`` of mission time, the values a ground station
        graphs: cross-track and tracking error (m), the law's forward and lateral force and
        the obstacle's (m/s^2), and the nearest obstacle (m, when one is seen)."""
        rate = self.gcs_rate_hz
        if rate <= 0.0 or (t - self.gcs_t < 1.0 / rate and t >= self.gcs_t):
            return
        self.gcs_t = t
        cmd = step.command
        obs = cmd.obstacle
        values = [
            ("xtrack", step.match.cross_track_m),
            ("trk_err", step.tracking_error_m),
            ("f_fwd", cmd.force_forward),
            ("f_lat", cmd.force_lateral),
            ("f_obs", obs.lateral_force if obs is not None else 0.0),
        ]
        if obs is not None and math.isfinite(obs.nearest_m):
            values.append(("obst_m", obs.nearest_m))
        self.actions.append(GcsValues(t_boot_s, tuple(values)))

    def _watch_following(
        self, pose: Pose, t: float, speed_m_s: float, speed_cmd: float, yaw_rate_cmd: float
    ) -> None:
        """Feed the control-authority monitor; say loudly when a channel stops (or starts
        again) following, and act as ``service.on_not_following`` says."""
        assert self.monitor is not None
        svc = self.svc
        c = self.tel.counters
        disorder = c.out_of_order + c.duplicates
        if self.pose_loss > svc.link_warn_loss or disorder != self.disorder_seen:
            # frames are being lost (LINK QUALITY says so) or come late: the vehicle answers
            # setpoints that never arrived, held ones or stale ones; the link, not the vehicle,
            # is to blame, and a whole clean window is needed before a verdict
            self.disorder_seen = disorder
            self.monitor.reset()
            return
        for v in self.monitor.update(
            pose.t_s, speed_cmd, yaw_rate_cmd, speed_m_s, pose.yaw_rate_rad_s
        ):
            if v.following:
                self._say(
                    logging.WARNING, f"the vehicle follows the {v.channel} again: {v.describe()}"
                )
                continue
            if v.channel not in self.not_following:
                self.not_following.append(v.channel)
            failsafe = svc.on_not_following == "failsafe"
            self._say(
                logging.ERROR,
                f"NOT FOLLOWING at t = {t:.1f} s: {v.describe()}; not the autopilot's limits "
                f"({self.limits.describe()})"
                + (": stopping (on_not_following is failsafe)" if failsafe else ""),
            )
            if failsafe and self.latch is Latch.OFF:
                self._fail_safe(f"NOT FOLLOWING the {v.channel}")

    def _setpoint(self, speed: float, yaw_rate: float) -> None:
        self.actions.append(Setpoint(speed, yaw_rate))
        self.counters.setpoints += 1

    def stop(self) -> None:
        """Stop setpoints (a few, in case one is lost)."""
        for _ in range(STOP_SETPOINTS):
            self._setpoint(0.0, 0.0)

    def _fail_safe(self, reason: str) -> None:
        """Stop now, then the failsafe mode; no setpoint until the vehicle has left the
        guided mode and come back (with failsafe NONE and ``after_failsafe: resume`` there is
        no mode change to wait for: guidance resumes with the next fresh pose)."""
        svc = self.svc
        none_resume = svc.failsafe_mode == "NONE" and svc.after_failsafe == "resume"
        self.latch = Latch.RELEASED if none_resume else Latch.LATCHED
        if self.profile is not None:
            self.failsafe_asked = self.profile.failsafe_mode(svc.failsafe_mode)
        self.paused_since = self.tel.pose.t_s if self.tel.pose else None
        self.pose_times.clear()  # healthy again means a second of poses from now on
        self.counters.stale_stops += 1
        self._say(
            logging.ERROR, f"{reason}: stop setpoint sent, asking for {self.svc.failsafe_mode}"
        )
        self.stop()
        self.actions.append(Command("failsafe"))

    def _start_mission(self, pose: Pose) -> None:
        m = self.scenario.mission
        if self.resume_at is not None:  # after an autopilot restart: the clock goes on
            self.mission_t0 = pose.t_s - self.resume_at
            self.resume_at = None
            self._say(
                logging.INFO, f"mission {m.name} resumes at t = {pose.t_s - self.mission_t0:.1f} s"
            )
            return
        self.mission_t0 = pose.t_s
        if self.svc.anchor == "start":
            s = m.vehicle.start
            # mission frame -> NED: rotate by (psi_actual - psi_start) about the start point
            rot = s.heading_rad - pose.heading_rad
            self.frame = (pose.x_m, pose.y_m, s.x_m, s.y_m, rot, math.cos(rot), math.sin(rot))
        self._say(
            logging.INFO,
            f"mission {m.name} starts (t0 = {pose.t_s:.2f} s autopilot time, "
            f"anchor {self.svc.anchor})",
        )

    def _traffic(self, pose: Pose, t: float) -> list[Track]:
        """The other vehicles heard, brought to the pose's instant, in the mission frame and
        on the mission clock ``t``."""
        timeout = self.scenario.mission.avoidance.vehicles.timeout_s
        if self.tel.home is None and self.tel.counters.traffic and not self.traffic_heard:
            self.traffic_heard.add("")
            self._say(
                logging.ERROR,
                "TRAFFIC: other vehicles are heard but the autopilot sent no GPS_GLOBAL_ORIGIN "
                "to place them about: they are NOT avoided",
            )
        out = []
        reach = self.scenario.traffic.range_m if self.scenario.traffic is not None else 0.0
        heard_before, t_s, px, py = self.traffic_heard, pose.t_s, pose.x_m, pose.y_m
        for heard in self.tel.traffic(t_s, timeout):
            if heard.key not in heard_before:
                heard_before.add(heard.key)
                self._say(
                    logging.INFO,
                    f"TRAFFIC: {heard.key} heard (GLOBAL_POSITION_INT) at "
                    f"N{heard.x_m:.1f} E{heard.y_m:.1f}: it will be kept "
                    f"{self.scenario.mission.avoidance.d_saf_m:g} m (d_saf) away",
                )
            age = t_s - heard.t_s
            x = heard.x_m + heard.vn_m_s * age
            y = heard.y_m + heard.ve_m_s * age
            if abs(x - px) > reach or abs(y - py) > reach:
                continue  # out of range: the force would ignore it
            x, y, vn, ve, _ = self._to_mission(x, y, heard.vn_m_s, heard.ve_m_s)
            out.append(Track(heard.key, t, x, y, vn, ve, heard.radius_m))
        return out

    def _say_traffic(self, t: float, step: Step) -> None:
        """Say when the traffic force starts pushing against another vehicle or a moving
        obstacle (once per conflict with each), and when it has not pushed for
        :data:`TRAFFIC_QUIET_S`; keep the least distance to any."""
        tr = step.traffic
        self.min_traffic_m = min(self.min_traffic_m, tr.nearest_m)
        if tr.key:
            if tr.key not in self.avoiding:
                self._say(
                    logging.WARNING,
                    f"TRAFFIC: avoiding {tr.key} at t = {t:.1f} s: {tr.nearest_m:.1f} m away "
                    f"now, {tr.closest_m:.1f} m at the closest in {tr.t_closest_s:.1f} s on the "
                    "present courses",
                )
            self.avoiding[tr.key] = t
            return
        if self.avoiding and t - max(self.avoiding.values()) > TRAFFIC_QUIET_S:
            self._say(
                logging.INFO,
                f"TRAFFIC: clear of {', '.join(self.avoiding)} at t = {t:.1f} s (least distance "
                f"{self.min_traffic_m:.1f} m)",
            )
            self.avoiding.clear()

    def _to_mission(
        self, x: float, y: float, vx: float, vy: float
    ) -> tuple[float, float, float, float, float]:
        """A position and velocity in the autopilot's local NED, in the mission frame (the
        anchor's rotation and shift); last, the rotation (rad) a heading takes."""
        if self.frame is None:
            return x, y, vx, vy, 0.0
        px, py, sx, sy, rot, c, s = self.frame
        dx, dy = x - px, y - py
        return sx + c * dx - s * dy, sy + s * dx + c * dy, c * vx - s * vy, s * vx + c * vy, rot

    def _mission_frame(self, pose: Pose) -> VehicleState:
        x, y, vx, vy, rot = self._to_mission(pose.x_m, pose.y_m, pose.vx_m_s, pose.vy_m_s)
        h = pose.heading_rad + rot
        return reported_state(x, y, math.atan2(math.sin(h), math.cos(h)), vx, vy)

    def _timesync(self, pose: Pose) -> None:
        """Once a second of autopilot time, a TIMESYNC stamped with the newest pose's
        autopilot time; its answer (:meth:`loop_delay`) gives the age of the loop."""
        if pose.t_s - self.last_timesync_t < TIMESYNC_PERIOD_S and pose.t_s >= self.last_timesync_t:
            return
        self.last_timesync_t = pose.t_s
        self.actions.append(Timesync(int(pose.t_s * 1e9)))

    def _link_quality(self, t_s: float, now: float) -> None:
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
        interval = max(1.0 / self.pose_rate_hz, measured)
        expected = (times[-1] - times[0]) / interval + 1.0
        self.pose_loss = max(0.0, 1.0 - len(times) / expected)
        if self.pose_loss > self.svc.link_warn_loss and now - self.link_warned_wall > WARN_EVERY_S:
            self.link_warned_wall = now
            self._say(
                logging.WARNING,
                f"LINK QUALITY: {100 * self.pose_loss:.0f}% of pose frames missing over the "
                f"last {LINK_WINDOW_S:.0f} s; guidance goes on only while poses stay fresh "
                f"(stale after {self.stale_s:.2f} s)",
            )
            # another client (a GCS) may have lowered the autopilot's stream rates: ask again
            if self.phase is Phase.ACTIVE:
                self.actions.append(Command("rates"))
