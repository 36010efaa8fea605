"""From a mission to one guidance step: the piece ``vfmav sim`` and the service share.

:func:`build` turns a validated :class:`~vfmav.mission.Mission` into the core's objects;
:class:`Guidance` runs the chosen law (vf, nlgl, pure-pursuit) on a state at a mission time,
keeping the only state a step needs between calls (the path cursor). Pure: no clock, no I/O.
"""

from __future__ import annotations

import collections
import dataclasses
import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from vfmav import law, obstacle
from vfmav.baselines import NLGLParams, PurePursuitParams, nlgl, pure_pursuit
from vfmav.geo import Home, to_ned
from vfmav.mission import GuidanceSpec, Mission
from vfmav.model import Estimate, InnerLoop, Lags, Unicycle, UnicycleState
from vfmav.obstacle import AvoidanceParams, Side
from vfmav.planfile import fence_obstacles
from vfmav.reference import (
    ClosestPoint,
    Path,
    Pose2D,
    Segment,
    Trajectory,
    circle_path,
    waypoint_path,
)
from vfmav.sectors import Sector, SectorMap, sector_points
from vfmav.tracker import ObstacleTracker, apart_from
from vfmav.traffic import NO_TRAFFIC, Track, TrafficForce, TrafficParams, TrafficSides
from vfmav.traffic import repulsion as traffic_repulsion
from vfmav.types import ObstacleForce
from vfmav.world import Scanner, World, obstacles_from

STOP_DECEL_SHARE = 0.5
"""An open path's reference brakes to its end at this share of the vehicle's acceleration
limit: braking at the whole of it leaves a lagged speed loop no margin (rover_waypoints, speed
lag 0.4 s, 1 m/s^2: it stopped 2.0 m past the end; at half, 0.38 m, lockstep demo)."""

AT_REST_M_S = 0.05
"""Slower than this the vehicle is at rest (a blocked run ends once it is)."""
SIDE_MEMORY_S = 3.0
"""The side an obstacle was passed on is kept this long after it was last in view (a sensor
that loses it for a moment, as a sector's single ray does, does not make the vehicle choose
again)."""
DETOUR_RETURN_M_S = 1.0
"""The detour's line comes back toward the path at most this fast (m/s) once what closed it is
passed (it moves out at once)."""
CRAWL_M_S = 0.25
"""The brake's cap below this: the way ahead is blocked (:meth:`Guidance._brake`)."""
NO_PROGRESS_S = 15.0
PROGRESS_M = 2.0
"""A vehicle whose reference moves on, with obstacles in view, that has not got
:data:`PROGRESS_M` further along its path in :data:`NO_PROGRESS_S` is trapped (circling or
weaving in front of what it cannot get round, where no single creep lasts long enough to
tell): the way is blocked (:meth:`Guidance._brake`)."""


@dataclass(frozen=True, slots=True)
class GuidanceParams:
    """What a guidance step reads besides the law's gains (from the mission's ``guidance``
    block, typed once at build time: the step never reads the mission)."""

    law: str
    form: str
    course_min_speed_m_s: float
    course_filter_s: float
    yaw_lead_s: float
    speed_follow: bool
    speed_band_m_s: float
    nlgl: NLGLParams
    pure_pursuit: PurePursuitParams

    @classmethod
    def of(cls, g: GuidanceSpec) -> GuidanceParams:
        return cls(
            law=g.law,
            form=g.form,
            course_min_speed_m_s=g.course_min_speed_m_s,
            course_filter_s=g.course_filter_s,
            yaw_lead_s=g.yaw_lead_s,
            speed_follow=g.speed_follow and g.form == "autopilot",
            speed_band_m_s=g.speed_band_m_s,
            nlgl=NLGLParams(g.nlgl.l1_m),
            pure_pursuit=PurePursuitParams(g.pure_pursuit.lookahead_m),
        )


@dataclass(frozen=True)
class Scenario:
    """Everything a mission describes, built."""

    mission: Mission
    trajectory: Trajectory | None
    path: Path
    vehicle: Unicycle
    start: UnicycleState
    world: World
    scanner: Scanner
    gains: law.VFGains
    avoidance: AvoidanceParams | None
    dt_s: float
    estimate: Estimate = Estimate()
    params: GuidanceParams = field(default_factory=lambda: GuidanceParams.of(GuidanceSpec()))
    known: World = World()
    """Obstacles known without sensing them (the fence): the live service scans them with
    :attr:`scanner` from each pose and adds the points to what its sensors see (offline the
    scanner sees the whole :attr:`world`, the fence in it)."""
    traffic: TrafficParams | None = None
    """Other vehicles and moving obstacles (``avoidance.vehicles``): None = not avoided."""

    @property
    def duration_s(self) -> float:
        return self.mission.sim.duration_s


def _trajectory(m: Mission) -> Trajectory:
    r = m.reference
    segs: list[Segment] = []
    t0 = 0.0
    for s in r.segments:
        # a last segment without a duration lasts to the end of the mission
        duration = s.duration_s if s.duration_s is not None else m.sim.duration_s - t0
        segs.append(Segment(duration, s.speed_m_s, s.yaw_rate_rad_s))
        t0 += duration
    return Trajectory(Pose2D(r.start.x_m, r.start.y_m, r.start.heading_rad), segs)


def build_world(m: Mission, home: Home | None = None) -> World:
    """The mission's obstacles, and the fence (``reference.file``'s or the autopilot's)
    projected about ``home`` (``sitl.home`` when None), where its waypoints are."""
    return World(obstacles_from(m.obstacles) + build_known(m, home).obstacles)


def build_known(m: Mission, home: Home | None = None) -> World:
    """The obstacles known without sensing them: the fence, which is not a thing a sensor
    sees (the service scans it as if it were, :attr:`Scenario.known`)."""
    return World(fence_obstacles(m.reference.fence_deg, home or mission_home(m)))


def mission_home(m: Mission) -> Home:
    h = m.sitl.home
    return Home(h.lat_deg, h.lon_deg, h.alt_m)


def build_vehicle(m: Mission) -> Unicycle:
    """The mission's vehicle model: limits, lags and inner loops."""
    lim, il = m.vehicle.limits, m.vehicle.inner_loop
    return Unicycle(
        law.Limits(
            lim.speed_min_m_s,
            lim.speed_max_m_s,
            lim.yaw_rate_max_rad_s,
            lim.accel_max_m_s2,
            m.vehicle.steering,
            lim.turn_radius_min_m,
            lim.lateral_accel_max_m_s2,
            lim.pivot_yaw_rate_max_rad_s,
        ),
        Lags(m.vehicle.lags.speed_tau_s, m.vehicle.lags.yaw_rate_tau_s),
        InnerLoop(
            il.speed_integrator_s,
            il.yaw_dead_time_s,
            il.yaw_accel_max_rad_s2,
            il.yaw_gain,
            il.yaw_initial_gain,
            il.yaw_recover_s,
        ),
    )


def build_estimate(m: Mission) -> Estimate:
    return Estimate(**dataclasses.asdict(m.vehicle.estimate))  # the same fields, by name


def build(m: Mission, home: Home | None = None) -> Scenario:
    """Build a scenario; geometry that cannot be built raises ValueError.

    ``home`` is the geodetic origin for waypoints given in degrees (the autopilot's, live;
    ``sitl.home`` offline)."""
    r = m.reference
    trajectory: Trajectory | None = None
    if r.shape == "curve":
        trajectory = _trajectory(m)
        path = trajectory.to_path(r.spacing_m)
        if r.mode == "path":
            trajectory = None
    elif r.shape == "waypoints":
        points = r.waypoints_m or tuple(
            to_ned(home or mission_home(m), lat, lon) for lat, lon in r.waypoints_deg
        )
        path = waypoint_path(points, r.corner_radius_m, r.speed_m_s, r.spacing_m)
    else:
        assert r.circle is not None
        c = r.circle
        path = circle_path(
            c.centre_m, c.radius_m, r.speed_m_s, c.clockwise, c.start_angle_rad, r.spacing_m
        )
    vehicle = build_vehicle(m)
    if r.mode == "path":  # brake to a stop at the end of an open path
        path = path.with_stop_at_end(STOP_DECEL_SHARE * vehicle.limits.accel_max_m_s2)
    s = m.vehicle.start
    g = m.guidance
    a = m.avoidance
    sc = a.scanner
    return Scenario(
        mission=m,
        trajectory=trajectory,
        path=path,
        vehicle=vehicle,
        start=UnicycleState(s.x_m, s.y_m, s.heading_rad, s.speed_m_s),
        world=build_world(m, home),
        known=build_known(m, home),
        scanner=Scanner(sc.fov_rad, sc.beams, sc.range_m),
        gains=law.VFGains(
            k=g.k,
            c=g.c,
            centripetal=g.centripetal,
            feedforward=g.feedforward,
            turn_speed_floor_m_s=g.turn_speed_floor_m_s,
            form=g.form,
            speed_lead_s=g.speed_lead_s,
            speed_band_m_s=g.speed_band_m_s,
            turn_time_s=g.turn_time_s,
            creep_speed_m_s=g.creep_speed_m_s,
        ),
        avoidance=(
            AvoidanceParams(
                a.k_o, a.d_saf_m, sc.range_m, a.width_m, a.stop_margin_m, a.detour_max_m
            )
            if a.enabled
            else None
        ),
        dt_s=1.0 / m.sim.rate_hz,
        estimate=build_estimate(m),
        params=GuidanceParams.of(g),
        traffic=(
            TrafficParams(a.k_o, a.d_saf_m, a.vehicles.horizon_s, a.vehicles.range_m)
            if a.vehicles.enabled
            else None
        ),
    )


def reported_state(
    x_m: float, y_m: float, heading_rad: float, vx_m_s: float, vy_m_s: float
) -> law.VehicleState:
    """The law's input from a reported pose: forward speed along the heading, and the
    velocity's course and size."""
    speed = vx_m_s * math.cos(heading_rad) + vy_m_s * math.sin(heading_rad)
    ground = math.hypot(vx_m_s, vy_m_s)
    course = math.atan2(vy_m_s, vx_m_s) if ground > 0.0 else None
    return law.VehicleState(x_m, y_m, heading_rad, speed, course, ground)


@dataclass(slots=True)
class Step:
    """One guidance step: the command, and the reference and errors of the measured position
    (the yaw lead steers from a predicted one; see :meth:`Guidance.step`)."""

    command: law.Command
    reference: law.ReferencePoint
    match: ClosestPoint
    tracking_error_m: float
    obstacle_points: tuple[tuple[float, float], ...] = ()
    """The points (range, bearing from the nose) the step saw: scanned, and sector readings
    as fused (the report draws them)."""
    traffic: TrafficForce = NO_TRAFFIC
    """The velocity-aware force of other vehicles and moving obstacles (:mod:`vfmav.traffic`)."""


@dataclass(frozen=True, slots=True)
class Blocked:
    """The way was found blocked at mission time ``t_s``: why, and what the sensors saw
    (:func:`vfmav.obstacle.picture`)."""

    t_s: float
    why: str
    picture: str

    def describe(self) -> str:
        return f"BLOCKED at t = {self.t_s:.1f} s: {self.why}; sensors: {self.picture}"


def beside(ref: law.ReferencePoint, offset_m: float) -> law.ReferencePoint:
    """The reference moved ``offset_m`` to its right (left when negative), across its heading."""
    if offset_m == 0.0:
        return ref
    h = ref.heading_rad
    return dataclasses.replace(
        ref, x_m=ref.x_m - offset_m * math.sin(h), y_m=ref.y_m + offset_m * math.cos(h)
    )


def v_prev(previous_speed_m_s: float | None, state: law.VehicleState) -> float:
    """The speed the acceleration limit starts from: the last command, or the measured."""
    return state.speed_m_s if previous_speed_m_s is None else previous_speed_m_s


class Guidance:
    """Runs the mission's law, one step per pose."""

    def __init__(self, scenario: Scenario, law_name: str | None = None) -> None:
        self.scenario = scenario
        self.p = scenario.params
        self.law = law_name or self.p.law
        self.cursor = scenario.path.cursor()
        self.lead_cursor = scenario.path.cursor()  # for the yaw lead's predicted position
        self._nlgl = self.p.nlgl
        self._pp = self.p.pure_pursuit
        self.limits = scenario.vehicle.limits
        self.previous_speed_m_s: float | None = None  # for the acceleration limit
        self.speed_state_m_s: float | None = None  # the autopilot form's speed state
        self.creep_side = 0.0  # the side the last creep turned to (law.creep)
        self.creep_s = 0.0  # how long the vehicle has been creeping (law.CREEP_MAX_S)
        self.obstacle_side: Side = "none"  # the side the last step passed an obstacle on
        self.obstacle_seen_t = -math.inf  # when an obstacle was last in view
        self.detour_m = 0.0  # the detour's offset from the path (m, positive right)
        self.detour_side: Side = "none"  # the side the detour passes on
        self.detour_seen_t = -math.inf  # when the path was last closed
        av = scenario.mission.avoidance
        self.sector_map = SectorMap(av.sector_memory_s, scenario.scanner.range_m, av.sector_free)
        """The sector readings fused over time (:mod:`vfmav.sectors`)."""
        self.traffic_sides = TrafficSides()
        """The side each other vehicle or moving obstacle is being passed on."""
        self.tracker = (
            ObstacleTracker()
            if scenario.traffic is not None
            and scenario.avoidance is not None
            and av.vehicles.track_obstacles
            else None
        )
        """Moving obstacles from the scan (:mod:`vfmav.tracker`)."""
        self.creep_seen = False  # obstacles were in view during this creep
        self._no_creep = dataclasses.replace(scenario.gains, creep_speed_m_s=0.0)
        self.creep_from_m = 0.0  # the path position where this creep began
        self.progress_from_m = -math.inf  # the path position the progress window began at
        self.progress_t = 0.0  # when it began
        self.progress_seen = False  # obstacles were in view during the window
        self.blocked: Blocked | None = None
        """Set once the way is found blocked (:meth:`_blocked`): from then on every step is a
        stop, until the run ends."""
        self.sent: collections.deque[tuple[float, float]] = collections.deque()
        """(mission time, yaw rate) of the commands sent within the yaw lead: in flight."""
        self.slip_rad: float | None = None
        """``course_filter_s``: the slow mean of course minus heading (estimator bias, slip)."""

    def reset(self) -> None:
        """Forget the last command (after a pause, the limits start from the measured speed)."""
        self.previous_speed_m_s = None
        self.speed_state_m_s = None
        self.creep_side = 0.0
        self.creep_s = 0.0
        self.creep_seen = False
        self.progress_from_m = -math.inf
        self.progress_seen = False
        self.obstacle_side = "none"
        self.detour_m = 0.0
        self.detour_side = "none"
        self.sector_map.reset()
        self.traffic_sides.reset()
        if self.tracker is not None:
            self.tracker.reset()
        self.sent.clear()

    def _in_flight_yaw_rate(self, t_s: float, lead_s: float) -> float:
        """The mean of the yaw rates sent over the last ``lead_s`` (each held until the next):
        what a loop ``lead_s`` late will turn by before the next command acts (a Smith
        predictor's view of the dead time)."""
        start = t_s - lead_s
        total = 0.0
        sent = iter(self.sent)
        first = t_i, w_i = next(sent)
        for t_next, w_next in sent:  # each held until the next
            total += w_i * max(0.0, t_next - max(t_i, start))
            t_i, w_i = t_next, w_next
        total += w_i * max(0.0, t_s - max(t_i, start))
        covered = t_s - max(start, first[0])
        # before the first command the vehicle was doing the first one's rate, near enough
        return (total + first[1] * (lead_s - covered)) / lead_s

    def over_ground(self, state: law.VehicleState, dt_s: float = 0.0) -> law.VehicleState:
        """The state the law works on: in the autopilot form, the velocity's direction and size
        (course over ground) stand for heading and speed while the vehicle moves forward at
        ``guidance.course_min_speed_m_s`` or more; below it (or in the paper's form) the
        reported heading and forward speed.

        With ``guidance.course_filter_s`` > 0 the course is the reported heading plus the
        slow mean (first order over that time, updated with each ``dt_s``) of course minus
        heading: an estimator whose heading is smooth but biased (ArduPilot's EKF yaw, 1-2
        degrees off the ground track) and whose velocity direction is unbiased but noisy
        (PX4's SIH rover: 0.1-0.16 rad of scatter at 2 m/s) gives the law the best of each."""
        g = self.p
        gs = state.ground_speed_m_s
        if (
            g.form == "paper"
            or state.course_rad is None
            or gs is None
            or gs < g.course_min_speed_m_s
            or state.speed_m_s <= 0.0
        ):
            return law.VehicleState(state.x_m, state.y_m, state.heading_rad, state.speed_m_s)
        if g.course_filter_s <= 0.0:
            return law.VehicleState(state.x_m, state.y_m, state.course_rad, gs)
        diff = math.remainder(state.course_rad - state.heading_rad, 2.0 * math.pi)
        if self.slip_rad is None:
            self.slip_rad = diff
        else:
            a = dt_s / (g.course_filter_s + dt_s)
            self.slip_rad += a * math.remainder(diff - self.slip_rad, 2.0 * math.pi)
        return law.VehicleState(state.x_m, state.y_m, state.heading_rad + self.slip_rad, gs)

    def held(self, ref: law.ReferencePoint, state: law.VehicleState) -> law.ReferencePoint:
        """``guidance.speed_follow``: the path's reference at the speed the vehicle can hold,
        at most its speed limit and the measured speed plus the speed band, with the
        curvature feed-forward (yaw rate) for that speed and no speed change while held."""
        cap = min(self.limits.speed_max_m_s, max(state.speed_m_s, 0.0) + self.p.speed_band_m_s)
        if ref.speed_m_s <= cap:
            return ref
        curvature = ref.yaw_rate_rad_s / ref.speed_m_s
        return law.ReferencePoint(ref.x_m, ref.y_m, ref.heading_rad, cap, curvature * cap, 0.0)

    def _detour(
        self,
        t_s: float,
        dt_s: float,
        state: law.VehicleState,
        ref: law.ReferencePoint,
        points: Sequence[tuple[float, float]],
        av: AvoidanceParams,
    ) -> tuple[float, float]:
        """``avoidance.detour_max_m``: the offset from the path (m, positive right) of the line
        the law follows this step (:func:`vfmav.obstacle.detour`), and the nearest point in
        range (m), from the points seen from ``state`` (its reported heading: the points'
        bearings are from the nose). Every point in range, ahead of the reference or within
        the clearance behind it, is to stay ``2 d_saf`` from that line (where the paper's push
        ends); the side is kept while the path stays closed and :data:`SIDE_MEMORY_S` after.
        The line moves out at once and back at :data:`DETOUR_RETURN_M_S`."""
        clearance = 2.0 * av.d_saf_m
        if points:
            p = np.asarray(points, float)
            p = p[p[:, 0] <= av.range_m]
            a = state.heading_rad + p[:, 1]
            px = state.x_m - ref.x_m + p[:, 0] * np.cos(a)
            py = state.y_m - ref.y_m + p[:, 0] * np.sin(a)
            ch, sh = math.cos(ref.heading_rad), math.sin(ref.heading_rad)
            near = (py * ch - px * sh)[px * ch + py * sh >= -clearance]
            nearest = float(p[:, 0].min()) if len(p) else math.inf
        else:  # nothing seen
            near, nearest = np.empty(0), math.inf
        target, side = obstacle.detour(near, clearance, av.detour_max_m, self.detour_side)
        if side != "none":
            self.detour_side, self.detour_seen_t = side, t_s
        elif t_s - self.detour_seen_t > SIDE_MEMORY_S:
            self.detour_side = "none"
        cur = self.detour_m
        if abs(target) >= abs(cur) and target * cur >= 0.0:
            cur = target
        else:
            step = DETOUR_RETURN_M_S * dt_s
            cur += min(max(target - cur, -step), step)
        self.detour_m = cur
        return cur, nearest

    def _brake(
        self,
        t_s: float,
        cmd: law.Command,
        points: Sequence[tuple[float, float]],
        av: AvoidanceParams,
        s_m: float,
        moving_on: bool,
    ) -> law.Command:
        """The brake the lateral repulsion lacks. The nearest point in the corridor ahead
        (``avoidance.width_m`` wide) caps the speed at the one from which the vehicle still
        stops ``avoidance.stop_margin_m`` short of it (its speed lag, then braking at its
        acceleration limit: :func:`vfmav.obstacle.safe_speed`). When the cap falls below
        :data:`CRAWL_M_S`, or a vehicle that cannot pivot has crept
        :data:`vfmav.law.CREEP_MAX_S` with obstacles in view during the creep (a trap, or a
        way round it cannot find), the way is blocked: :attr:`blocked` is set and the
        vehicle stopped. So it is when the reference is ``moving_on`` and the vehicle, with
        obstacles in view, makes no progress along the path (:data:`NO_PROGRESS_S`)."""
        seen = [p for p in points if p[0] <= av.range_m]
        self.creep_seen = bool(self.creep_s and (self.creep_seen or seen))
        if not moving_on or s_m >= self.progress_from_m + PROGRESS_M:
            self.progress_from_m, self.progress_t, self.progress_seen = s_m, t_s, False
        self.progress_seen = self.progress_seen or bool(seen)
        hit = obstacle.in_the_way(seen, av.width_m, av.range_m) if seen else None
        why = ""
        if hit is not None:
            ahead = hit[0] * math.cos(hit[1])
            lag = self.scenario.vehicle.lags.speed_tau_s
            cap = obstacle.safe_speed(ahead, self.limits.accel_max_m_s2, lag, av.stop_margin_m)
            if cap < CRAWL_M_S:
                why = (
                    f"an obstacle {hit[0]:.1f} m ahead at {math.degrees(hit[1]):+.0f} deg, in "
                    f"the {av.width_m:g} m corridor and within {av.stop_margin_m:g} m and what "
                    "it takes to stop: stopped before it"
                )
            elif cmd.speed_m_s > cap:
                cmd = dataclasses.replace(cmd, speed_m_s=cap, extra={**cmd.extra, "brake": cap})
        if not why and self.creep_s > law.CREEP_MAX_S and self.creep_seen:
            why = (
                f"crept {law.CREEP_MAX_S:g} s with obstacles in view without turning toward "
                f"its reference ({s_m - self.creep_from_m:.1f} m on along the path): stopped"
            )
        if not why and self.progress_seen and t_s - self.progress_t > NO_PROGRESS_S:
            why = (
                f"no progress along the path in {NO_PROGRESS_S:g} s with obstacles in view "
                f"(less than {PROGRESS_M:g} m on from {self.progress_from_m:.1f} m): stopped"
            )
        if not why:
            return cmd
        self.blocked = Blocked(t_s, why, obstacle.picture(seen))
        return law.brake(cmd)

    def step(
        self,
        t_s: float,
        state: law.VehicleState,
        obstacle_points: Sequence[tuple[float, float]] = (),
        dt_s: float | None = None,
        sectors: Sequence[Sector] = (),
        tracks: Sequence[Track] = (),
        scan_fresh: bool = True,
    ) -> Step:
        """One step at mission time ``t_s`` from the reported ``state``: ``obstacle_points``
        (range, bearing from the nose) from a scan, ``sectors`` the sector readings of now
        (fused over ``avoidance.sector_memory_s`` into more points; spread over their sectors
        when it is 0), ``tracks`` the other vehicles and moving obstacles (in the frame and on
        the clock of ``state`` and ``t_s``); ``scan_fresh`` False when ``obstacle_points`` is
        the scan of an earlier step again (the tracker takes each scan once)."""
        sc = self.scenario
        g = self.p
        dt = sc.dt_s if dt_s is None else dt_s
        if self.tracker is not None and obstacle_points:  # a scan's points, not sectors'
            if scan_fresh:
                moving = self.tracker.update(
                    t_s,
                    state.x_m,
                    state.y_m,
                    state.heading_rad,
                    obstacle_points,
                    tracks,
                    sc.scanner.fov_rad,
                )
            else:
                moving = self.tracker.tracks(t_s)
            if moving:  # what moves is the velocity-aware term's, not the static one's
                tracks = [*tracks, *moving]
                obstacle_points = apart_from(
                    state.x_m, state.y_m, state.heading_rad, obstacle_points, moving, 1.0
                )
        if sectors and sc.avoidance is not None:
            if self.sector_map.memory_s > 0.0:
                x, y, psi = state.x_m, state.y_m, state.heading_rad
                self.sector_map.update(t_s, x, y, psi, sectors)
                fused = self.sector_map.points(x, y, psi)
            else:
                fused = [p for s in sectors for p in sector_points(s)]
            obstacle_points = [*obstacle_points, *fused]
        traffic = self._traffic(t_s, state, tracks) if tracks else NO_TRAFFIC
        nose = state  # the points' bearings are from its heading
        state = self.over_ground(state, dt)
        # trajectory: Sr(t); path: the closest point (paper Sec. 3.3)
        traj = sc.trajectory
        match = self.cursor.closest(state.x_m, state.y_m)
        ref = traj.sample(t_s) if traj is not None else match.reference()
        follow = traj is None and g.speed_follow
        if follow:
            ref = self.held(ref, state)
        law_state, law_ref = state, ref
        if self.law == "vf" and g.form == "autopilot" and self.sent and g.yaw_lead_s > 0.0:
            # the yaw-rate loop acts a dead time and a lag late: steer the vehicle from where
            # it will be by then, on the arc of the yaw rates still in flight, toward the reference
            # of then
            lead = g.yaw_lead_s
            law_state = law.predict(state, self._in_flight_yaw_rate(t_s, lead), lead)
            if traj is not None:
                law_ref = traj.sample(t_s + lead)
            else:
                law_ref = self.lead_cursor.closest(law_state.x_m, law_state.y_m).reference()
                if follow:
                    law_ref = self.held(law_ref, state)
        prev = self.previous_speed_m_s
        av = sc.avoidance
        detouring = (
            self.law == "vf" and g.form == "autopilot" and av is not None and av.detour_max_m > 0
        )
        nearest = math.inf
        if detouring:
            # the detour: the spring pulls to a line beside the path, clear of what is seen,
            # in place of the paper's lateral push
            assert av is not None
            offset, nearest = self._detour(t_s, dt, nose, ref, obstacle_points, av)
            law_ref = beside(law_ref, offset)
        if self.law == "vf":
            # past the end of an open path a car that cannot pivot does not creep round to
            # come back to it (a loop of some metres for an overshoot of tens of cm): it stops
            gains = self._no_creep if traj is None and match.at_end else sc.gains
            cmd = law.guide(
                law_state,
                law_ref,
                gains,
                dt,
                self.limits,
                () if detouring else obstacle_points,
                sc.avoidance,
                prev,
                self.speed_state_m_s,
                self.creep_side,
                self.obstacle_side,
                (traffic.north, traffic.east),
            )
            if detouring and self.detour_side != "none":
                # the detour's account of its push: how far off the path it goes, and where
                cmd = dataclasses.replace(
                    cmd,
                    obstacle=ObstacleForce(
                        self.detour_side, abs(self.detour_m), 0.0, nearest, 0.0, 0.0
                    ),
                )
            if cmd.obstacle is not None and cmd.obstacle.side != "none":
                self.obstacle_side = cmd.obstacle.side
                self.obstacle_seen_t = t_s
            elif t_s - self.obstacle_seen_t > SIDE_MEMORY_S:
                self.obstacle_side = "none"
            self.speed_state_m_s = cmd.speed_state_m_s
            self.creep_side = cmd.creep_side
            if not self.creep_s:
                self.creep_from_m = match.s_m  # where on the path a creep starts
            self.creep_s = self.creep_s + dt if cmd.creep_side else 0.0
            if self.detour_m != 0.0 and cmd.speed_m_s > ref.speed_m_s:
                # no faster than the path's speed while off it round an obstacle
                cmd = dataclasses.replace(cmd, speed_m_s=max(ref.speed_m_s, 0.0))
            if self.blocked is not None:
                cmd = law.brake(cmd)
            elif sc.avoidance is not None and g.form == "autopilot":
                moving_on = ref.speed_m_s > 0.0 and not match.at_end
                cmd = self._brake(t_s, cmd, obstacle_points, sc.avoidance, match.s_m, moving_on)
            if self.blocked is None and self.creep_s > law.CREEP_MAX_S:
                # crept and did not turn, nothing in view: stop instead
                cmd = law.stop(cmd, self.limits, v_prev(prev, state), dt)
        elif self.law == "nlgl":
            cmd = nlgl(state, sc.path, match, self._nlgl, dt, self.limits, prev)
        else:
            cmd = pure_pursuit(state, sc.path, match, self._pp, dt, self.limits, prev)
        self.previous_speed_m_s = cmd.speed_m_s
        if g.yaw_lead_s > 0.0:
            self.sent.append((t_s, cmd.yaw_rate_rad_s))
            while len(self.sent) > 1 and self.sent[1][0] <= t_s - g.yaw_lead_s:
                self.sent.popleft()
        err = math.hypot(ref.x_m - state.x_m, ref.y_m - state.y_m)
        return Step(cmd, ref, match, err, tuple(obstacle_points), traffic)

    def _traffic(
        self, t_s: float, state: law.VehicleState, tracks: Sequence[Track]
    ) -> TrafficForce:
        """The velocity-aware force of ``tracks`` on the vehicle (its velocity over the ground
        when reported, else its speed along the heading)."""
        params = self.scenario.traffic
        if params is None or self.law != "vf":
            return NO_TRAFFIC
        if state.course_rad is not None and state.ground_speed_m_s is not None:
            vn = state.ground_speed_m_s * math.cos(state.course_rad)
            ve = state.ground_speed_m_s * math.sin(state.course_rad)
        else:
            vn = state.speed_m_s * math.cos(state.heading_rad)
            ve = state.speed_m_s * math.sin(state.heading_rad)
        return traffic_repulsion(
            t_s, state.x_m, state.y_m, vn, ve, state.heading_rad, tracks, params, self.traffic_sides
        )
