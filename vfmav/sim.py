"""The offline closed loop: mission -> law -> vehicle model -> metrics. Pure but for nothing:
no clock, no I/O (writing results is the CLI's job)."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from vfmav import metrics
from vfmav.guidance import AT_REST_M_S, Blocked, Guidance, Scenario, reported_state
from vfmav.law import VehicleState
from vfmav.model import NO_WANDER, Wander, lateral_error, measure
from vfmav.runlog import RunLog


@dataclass
class SimResult:
    scenario: Scenario
    law: str
    log: RunLog
    metrics: dict[str, Any]
    blocked: Blocked | None = None


def run(scenario: Scenario, law_name: str | None = None) -> SimResult:
    guidance = Guidance(scenario, law_name)
    dt = scenario.dt_s
    n_steps = round(scenario.duration_s / dt)
    world, scanner = scenario.world, scenario.scanner
    sense = scenario.avoidance is not None and bool(world.obstacles)
    state = scenario.start
    log = RunLog()
    est = scenario.estimate
    rng = np.random.default_rng(scenario.mission.sim.seed) if est.noisy else None
    wander = Wander(est, scenario.mission.sim.seed) if est.wanders else None
    lateral = 0.0
    for n in range(n_steps + 1):
        t = n * dt
        # the log and the metrics hold the truth; the law sees what the estimator reports
        vs = VehicleState(state.x_m, state.y_m, state.heading_rad, state.speed_m_s)
        draws = tuple(rng.standard_normal(5).tolist()) if rng is not None else ()
        m = measure(state, est, draws, wander.at(t) if wander is not None else NO_WANDER, lateral)
        now = world.at(t)  # moving obstacles where they are at t (the world itself if none)
        points = scanner.points(now, vs.x_m, vs.y_m, vs.heading_rad) if sense else ()
        step = guidance.step(
            t, reported_state(m.x_m, m.y_m, m.heading_rad, m.vx_m_s, m.vy_m_s), points
        )
        clearance = now.clearance(vs.x_m, vs.y_m) if world.obstacles else math.inf
        log.append(t, vs, step, clearance)
        if guidance.blocked is not None and abs(state.speed_m_s) < AT_REST_M_S:
            break  # stopped before what blocks the way: the run ends, as the service's does
        if n < n_steps:
            before = state.speed_m_s
            state = scenario.vehicle.step(
                state, step.command.speed_m_s, step.command.yaw_rate_rad_s, dt
            )
            lateral = lateral_error(est, lateral, state.speed_m_s - before, dt)
    result = metrics.compute(
        log.series(bool(world.obstacles)), scenario.path, scenario.mission.service.tolerance_m
    )
    return SimResult(scenario, guidance.law, log, result, guidance.blocked)
