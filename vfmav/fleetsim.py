"""A fleet offline: every vehicle's guidance and model in one closed loop, sharing one field.
Pure: no clock, no I/O.

Each vehicle flies its own mission with its own :class:`~vfmav.guidance.Guidance`. It hears
the others as the live service does (:class:`~vfmav.traffic.Track` s of their reported
position and velocity, as GLOBAL_POSITION_INT carries them, every
:data:`HEARD_PERIOD_S`), and its sensors see the world at that instant: the obstacles (moving
ones where they are then) and the other vehicles, each a disc of ``body_radius_m``.
Separation is centre to centre; two vehicles closer than twice the body radius collide.

After a conflict (the last step in which the traffic force pushed) a vehicle is back on its
reference when its tracking error stays within ``service.tolerance_m`` from then on;
``back_after_s`` is how long that took (None if it never was).
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from vfmav import metrics
from vfmav.fleet import Fleet
from vfmav.guidance import AT_REST_M_S, Guidance, Scenario, build, reported_state
from vfmav.law import VehicleState
from vfmav.model import NO_WANDER, Wander, lateral_error, measure
from vfmav.runlog import RunLog
from vfmav.traffic import Track
from vfmav.world import Circle, World

HEARD_PERIOD_S = 0.2
"""How often the others' positions are heard (GLOBAL_POSITION_INT's 5 Hz default)."""


@dataclass
class VehicleRun:
    name: str
    sysid: int
    scenario: Scenario
    log: RunLog = field(default_factory=RunLog)
    pushed_t: list[float] = field(default_factory=list)
    """Mission times at which the traffic force pushed."""
    metrics: dict[str, Any] = field(default_factory=dict)


@dataclass
class FleetResult:
    fleet: Fleet
    vehicles: list[VehicleRun]
    min_separation_m: float
    pair_min_m: dict[str, float]
    collisions: int
    """Vehicle-vehicle contacts (each pair once per contact) plus obstacle entries."""
    law: str


def after_conflict(
    t: np.ndarray, error: np.ndarray, pushed_t: list[float], tolerance_m: float
) -> dict[str, float | None]:
    """When the last conflict ended, and how long until the error stayed within tolerance."""
    if not pushed_t:
        return {"conflict_end_s": None, "back_after_s": None}
    end = pushed_t[-1]
    later = t > end
    outside = np.flatnonzero(later & (error > tolerance_m))
    if not later.any():
        return {"conflict_end_s": end, "back_after_s": None}
    if len(outside) == 0:
        return {"conflict_end_s": end, "back_after_s": 0.0}
    last_out = int(outside[-1])
    if last_out + 1 >= len(t):
        return {"conflict_end_s": end, "back_after_s": None}
    return {"conflict_end_s": end, "back_after_s": float(t[last_out + 1] - end)}


def run(fleet: Fleet, law_name: str | None = None) -> FleetResult:
    runs = [VehicleRun(v.name, v.sysid, build(v.mission)) for v in fleet.vehicles]
    rates = {r.scenario.dt_s for r in runs}
    if len(rates) > 1:
        raise ValueError("the vehicles' missions have different sim.rate_hz: give one")
    dt = runs[0].scenario.dt_s
    guidances = [Guidance(r.scenario, law_name) for r in runs]
    states = [r.scenario.start for r in runs]
    rngs = [
        np.random.default_rng(r.scenario.mission.sim.seed + i)
        if r.scenario.estimate.noisy
        else None
        for i, r in enumerate(runs)
    ]
    wanders = [
        Wander(r.scenario.estimate, r.scenario.mission.sim.seed + i)
        if r.scenario.estimate.wanders
        else None
        for i, r in enumerate(runs)
    ]
    lateral = [0.0] * len(runs)
    body = fleet.body_radius_m
    n_steps = round(fleet.duration_s / dt)
    heard: list[Track] = []
    heard_t = -math.inf
    pair_min = {f"{a.name}-{b.name}": math.inf for a, b in itertools.combinations(runs, 2)}
    touching = dict.fromkeys(pair_min, False)
    collisions = 0
    stopped = [False] * len(runs)
    for n in range(n_steps + 1):
        t = n * dt
        truth = [VehicleState(s.x_m, s.y_m, s.heading_rad, s.speed_m_s) for s in states]
        if t - heard_t >= HEARD_PERIOD_S - 1e-9:
            heard_t = t
            heard = [
                Track(
                    f"vehicle {r.sysid}",
                    t,
                    s.x_m,
                    s.y_m,
                    s.speed_m_s * math.cos(s.heading_rad),
                    s.speed_m_s * math.sin(s.heading_rad),
                )
                for r, s in zip(runs, states, strict=True)
            ]
        for (i, a), (j, b) in itertools.combinations(enumerate(truth), 2):
            key = f"{runs[i].name}-{runs[j].name}"
            sep = math.hypot(a.x_m - b.x_m, a.y_m - b.y_m)
            pair_min[key] = min(pair_min[key], sep)
            contact = sep < 2.0 * body
            if contact and not touching[key]:
                collisions += 1
            touching[key] = contact
        commands = []
        for i, (r, g, s) in enumerate(zip(runs, guidances, states, strict=True)):
            sc = r.scenario
            world = sc.world.at(t)
            others = [
                Circle(o.x_m, o.y_m, body)
                for j, o in enumerate(truth)
                if j != i and sc.avoidance is not None
            ]
            seen = World(world.obstacles + tuple(others)) if others else world
            vs = truth[i]
            rng = rngs[i]
            draws = tuple(rng.standard_normal(5).tolist()) if rng is not None else ()
            w = wanders[i]
            m = measure(s, sc.estimate, draws, w.at(t) if w is not None else NO_WANDER, lateral[i])
            sense = sc.avoidance is not None and bool(seen.obstacles)
            points = sc.scanner.points(seen, vs.x_m, vs.y_m, vs.heading_rad) if sense else ()
            tracks = [h.at(t) for k, h in enumerate(heard) if k != i]
            step = g.step(
                t,
                reported_state(m.x_m, m.y_m, m.heading_rad, m.vx_m_s, m.vy_m_s),
                points,
                tracks=tracks,
            )
            if step.traffic.any:
                r.pushed_t.append(t)
            clearance = world.clearance(vs.x_m, vs.y_m) if world.obstacles else math.inf
            if not stopped[i]:
                r.log.append(t, vs, step, clearance)
            if g.blocked is not None and abs(s.speed_m_s) < AT_REST_M_S:
                stopped[i] = True
            commands.append(step.command)
        if n < n_steps:
            before = states
            states = [
                s if stopped[i] else r.scenario.vehicle.step(s, c.speed_m_s, c.yaw_rate_rad_s, dt)
                for i, (r, s, c) in enumerate(zip(runs, states, commands, strict=True))
            ]
            lateral = [
                lateral_error(r.scenario.estimate, e, s.speed_m_s - b.speed_m_s, dt)
                for r, e, s, b in zip(runs, lateral, states, before, strict=True)
            ]
    for r, g in zip(runs, guidances, strict=True):
        sc = r.scenario
        series = r.log.series(bool(sc.world.obstacles))
        r.metrics = metrics.compute(series, sc.path, sc.mission.service.tolerance_m)
        error = np.hypot(series.x - series.ref_x, series.y - series.ref_y)
        r.metrics.update(
            after_conflict(series.t, error, r.pushed_t, sc.mission.service.tolerance_m)
        )
        r.metrics["blocked_at_s"] = g.blocked.t_s if g.blocked is not None else None
        collisions += int(r.metrics.get("collisions") or 0)
    return FleetResult(
        fleet,
        runs,
        min(pair_min.values(), default=math.inf),
        pair_min,
        collisions,
        guidances[0].law,
    )


VEHICLE_KEYS = (
    "on_track",
    "final_tracking_error_m",
    "max_cross_track_m",
    "rms_cross_track_m",
    "conflict_end_s",
    "back_after_s",
    "min_obstacle_clearance_m",
    "collisions",
    "blocked_at_s",
    "not_following",
)
BACK_WITHIN_S = 10.0
"""After a conflict a vehicle should be back on its reference within this long."""


def summary(
    fleet: Fleet,
    law: str,
    vehicles: dict[str, dict[str, Any]],
    min_separation_m: float,
    pair_min_m: dict[str, float],
    collisions: int,
) -> dict[str, Any]:
    """What a fleet run prints (``--json``): the fleet's figures, then each vehicle's."""
    return {
        "fleet": fleet.name,
        "law": law,
        "vehicles_n": len(fleet.vehicles),
        "min_separation_m": min_separation_m if math.isfinite(min_separation_m) else None,
        "collisions": collisions,
        "pair_min_separation_m": {k: v for k, v in pair_min_m.items() if math.isfinite(v)},
        "vehicles": {
            name: {k: m.get(k) for k in VEHICLE_KEYS if k in m} for name, m in vehicles.items()
        },
    }


def verdicts(fleet: Fleet, s: dict[str, Any]) -> list[str]:
    """Everything about a fleet run that is not as it should be, one line each (empty when
    all is well): a collision, vehicles closer than d_saf, a vehicle off its reference at the
    end, one not back on it within :data:`BACK_WITHIN_S` of a conflict, one blocked."""
    out = []
    if s["collisions"]:
        out.append(f"COLLISION: {s['collisions']} contact(s) in the fleet")
    d_saf = min(v.mission.avoidance.d_saf_m for v in fleet.vehicles)
    sep = s["min_separation_m"]
    if sep is not None and sep < d_saf:
        out.append(f"TOO CLOSE: least separation {sep:.2f} m, under d_saf {d_saf:g} m")
    for name, m in s["vehicles"].items():
        if m.get("blocked_at_s") is not None:
            out.append(f"{name}: BLOCKED at t = {m['blocked_at_s']:.1f} s")
        if not m.get("on_track", True):
            out.append(f"{name}: OFF TRACK at the end ({m.get('final_tracking_error_m', 0):.2f} m)")
        if m.get("not_following"):
            out.append(f"{name}: NOT FOLLOWING the {', '.join(m['not_following'])}")
        back = m.get("back_after_s")
        if m.get("conflict_end_s") is not None and (back is None or back > BACK_WITHIN_S):
            shown = "never" if back is None else f"after {back:.1f} s"
            out.append(f"{name}: not back on its reference within {BACK_WITHIN_S:g} s ({shown})")
    return out
