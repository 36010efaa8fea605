"""From a mission to one guidance step: the piece ``vfmav sim`` and the service share.

:func:`build` turns a validated :class:`~vfmav.mission.Mission` into the core's objects;
:class:`Guidance` runs the chosen law (vf, nlgl, pure-pursuit) on a state at a mission time,
keeping the only state a step needs between calls (the path cursor). Pure: no clock, no I/O.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

from vfmav import law
from vfmav.baselines import NLGLParams, PurePursuitParams, nlgl, pure_pursuit
from vfmav.geo import Home, to_ned
from vfmav.mission import Mission
from vfmav.model import Lags, Unicycle, UnicycleState
from vfmav.obstacle import AvoidanceParams
from vfmav.reference import (
    ClosestPoint,
    Path,
    Pose2D,
    Segment,
    Trajectory,
    circle_path,
    waypoint_path,
)
from vfmav.world import Circle, Obstacle, Polygon, Scanner, World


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


def build_world(m: Mission) -> World:
    obs: list[Obstacle] = []
    for o in m.obstacles:
        if o.circle is not None:
            obs.append(Circle(o.circle.centre_m[0], o.circle.centre_m[1], o.circle.radius_m))
        elif o.polygon is not None:
            obs.append(Polygon(o.polygon.vertices_m))
    return World(tuple(obs))


def mission_home(m: Mission) -> Home:
    h = m.sitl.home
    return Home(h.lat_deg, h.lon_deg, h.alt_m)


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
    lim = m.vehicle.limits
    if r.mode == "path":  # brake to a stop at the end of an open path
        path = path.with_stop_at_end(lim.accel_max_m_s2)
    limits = law.Limits(
        lim.speed_min_m_s, lim.speed_max_m_s, lim.yaw_rate_max_rad_s, lim.accel_max_m_s2
    )
    lags = Lags(m.vehicle.lags.speed_tau_s, m.vehicle.lags.yaw_rate_tau_s)
    s = m.vehicle.start
    g = m.guidance
    a = m.avoidance
    sc = a.scanner
    return Scenario(
        mission=m,
        trajectory=trajectory,
        path=path,
        vehicle=Unicycle(limits, lags),
        start=UnicycleState(s.x_m, s.y_m, s.heading_rad, s.speed_m_s),
        world=build_world(m),
        scanner=Scanner(sc.fov_rad, sc.beams, sc.range_m),
        gains=law.VFGains(g.k, g.c, g.centripetal, g.feedforward, g.turn_speed_floor_m_s),
        avoidance=AvoidanceParams(a.k_o, a.d_saf_m, sc.range_m) if a.enabled else None,
        dt_s=1.0 / m.sim.rate_hz,
    )


@dataclass(frozen=True, slots=True)
class Step:
    """One guidance step: the command, the reference used, and the errors."""

    command: law.Command
    reference: law.ReferencePoint
    match: ClosestPoint
    tracking_error_m: float


class Guidance:
    """Runs the mission's law, one step per pose."""

    def __init__(self, scenario: Scenario, law_name: str | None = None) -> None:
        self.scenario = scenario
        self.law = law_name or scenario.mission.guidance.law
        self.cursor = scenario.path.cursor()
        g = scenario.mission.guidance
        self._nlgl = NLGLParams(g.nlgl.l1_m)
        self._pp = PurePursuitParams(g.pure_pursuit.lookahead_m)
        self.limits = scenario.vehicle.limits
        self.previous_speed_m_s: float | None = None  # for the acceleration limit

    def reset(self) -> None:
        """Forget the last command (after a pause, the limits start from the measured speed)."""
        self.previous_speed_m_s = None

    def step(
        self,
        t_s: float,
        state: law.VehicleState,
        obstacle_points: Sequence[tuple[float, float]] = (),
        dt_s: float | None = None,
    ) -> Step:
        sc = self.scenario
        dt = sc.dt_s if dt_s is None else dt_s
        match = self.cursor.closest(state.x_m, state.y_m)
        # trajectory: Sr(t); path: the closest point (paper Sec. 3.3)
        ref = sc.trajectory.sample(t_s) if sc.trajectory is not None else match.reference()
        prev = self.previous_speed_m_s
        if self.law == "vf":
            cmd = law.guide(
                state, ref, sc.gains, dt, self.limits, obstacle_points, sc.avoidance, prev
            )
        elif self.law == "nlgl":
            cmd = nlgl(state, sc.path, match, self._nlgl, dt, self.limits, prev)
        else:
            cmd = pure_pursuit(state, sc.path, match, self._pp, dt, self.limits, prev)
        self.previous_speed_m_s = cmd.speed_m_s
        err = math.hypot(ref.x_m - state.x_m, ref.y_m - state.y_m)
        return Step(cmd, ref, match, err)
