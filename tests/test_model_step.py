"""The vehicle model's step: its in-line sub-steps are the model's own functions, float for
float, and ``periods`` steps merged are that many steps taken one by one (what the SITL's
merged lockstep steps rely on)."""

from __future__ import annotations

import math
import random

import pytest

from vfmav.geometry import arc
from vfmav.mission import PRESETS
from vfmav.model import (
    IDEAL_LOOP,
    MAX_SUBSTEP_S,
    InnerLoop,
    Lags,
    LoopState,
    Unicycle,
    UnicycleState,
    speed_response,
    yaw_response,
)
from vfmav.types import Limits


def car_of(preset: str) -> Unicycle:
    p = PRESETS[preset]
    lim = dict(p["limits"])
    if "steering" in p:
        lim["steering"] = p["steering"]
    return Unicycle(Limits(**lim), Lags(**p["lags"]), InnerLoop(**p["inner_loop"]))


CARS = {
    "ardupilot-rover": car_of("ardupilot-rover"),
    "ardupilot-rover-skid": car_of("ardupilot-rover-skid"),
    "px4-rover-ackermann": car_of("px4-rover-ackermann"),
    "lags, ideal loop": Unicycle(Limits(speed_max_m_s=4.0, accel_max_m_s2=2.0), Lags(0.3, 0.1)),
}


def reference_step(car: Unicycle, s: UnicycleState, v_cmd: float, w_cmd: float, dt: float):
    """One step by the model's functions, one sub-step at a time (the definition)."""
    lim, ip = car.limits, car.inner
    v_target = min(max(v_cmd, lim.speed_min_m_s), lim.speed_max_m_s)
    w_target = max(-lim.yaw_rate_max_rad_s, min(lim.yaw_rate_max_rad_s, w_cmd))
    n = 1 if ip == IDEAL_LOOP else max(1, math.ceil(dt / MAX_SUBSTEP_S - 1e-9))
    h = dt / n
    for _ in range(n):
        lp = s.loop
        ramp = s.speed_m_s if lp.speed_ramp_m_s is None else lp.speed_ramp_m_s
        v, ramp, integral = speed_response(
            car, s.speed_m_s, ramp, lp.speed_integral_m_s, v_target, h
        )
        clock = lp.clock_s + h
        delayed, pending = lp.yaw_delayed_rad_s, lp.pending
        if ip.yaw_dead_time_s > 0.0:
            if not pending or pending[-1][1] != w_target:
                pending = (*pending, (clock + ip.yaw_dead_time_s - 1e-9, w_target))
            while pending and pending[0][0] <= clock:
                delayed, pending = pending[0][1], pending[1:]
        else:
            delayed = w_target
        slewed, lagged, catch_up, w = yaw_response(
            car, lp.yaw_slewed_rad_s, lp.yaw_lagged_rad_s, lp.yaw_catch_up_rad_s, delayed, h
        )
        if lim.speed_bound:
            bound = lim.yaw_rate_bound(v)
            w = max(-bound, min(bound, w))
        x, y, psi = arc(s.x_m, s.y_m, s.heading_rad, v, w, h)
        loop = LoopState(clock, ramp, integral, pending, delayed, slewed, lagged, catch_up)
        s = UnicycleState(x, y, psi, v, w, loop)
    return s


def commands(seed: int, n: int) -> list[tuple[float, float]]:
    """Held commands that change now and then: speed steps, turns, reversals."""
    rng = random.Random(seed)
    out, v, w = [], 0.0, 0.0
    for _ in range(n):
        if rng.random() < 0.08:
            v, w = rng.uniform(-1.0, 8.0), rng.uniform(-2.5, 2.5)
        out.append((v, w))
    return out


@pytest.mark.parametrize("name", sorted(CARS))
def test_the_in_line_sub_steps_are_the_model_functions_float_for_float(name: str) -> None:
    car = CARS[name]
    a = b = UnicycleState(3.0, -2.0, 0.4, 1.0)
    for dt in (0.005, 0.02, 0.0125):
        for v, w in commands(7, 300):
            a = car.step(a, v, w, dt)
            b = reference_step(car, b, v, w, dt)
            assert a == b


@pytest.mark.parametrize("name", sorted(CARS))
def test_periods_merged_are_the_periods_one_by_one(name: str) -> None:
    car = CARS[name]
    merged = single = UnicycleState(0.0, 0.0, -1.0, 2.0)
    rng = random.Random(3)
    for v, w in commands(11, 120):
        n = rng.randint(1, 12)
        merged = car.step(merged, v, w, 0.005, periods=n)
        for _ in range(n):
            single = car.step(single, v, w, 0.005)
        assert merged == single
    assert merged.loop.clock_s > 1.0  # it went somewhere


def test_a_lag_moves_the_state_so_the_comparison_could_fail() -> None:
    car = CARS["ardupilot-rover"]
    s = UnicycleState(0.0, 0.0, 0.0, 0.0)
    one = car.step(s, 5.0, 0.5, 0.005, periods=8)
    assert one != car.step(s, 5.0, 0.5, 0.005, periods=7)
    assert 0.0 < one.speed_m_s < 5.0  # ramped and lagged, not there at once
