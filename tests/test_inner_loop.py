"""The inner-loop vehicle model and its ``ardupilot-rover`` preset, figure by figure against
what ArduPilot Rover was measured to do (REAL-AUTOPILOT.md in the project's brief; the README's
"the ardupilot-rover preset" table), and the law's answers to it: course over ground and the
speed channel's anti-windup."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import numpy.typing as npt
import pytest
from conftest import run

from vfmav import guidance, mission
from vfmav.model import Estimate, Unicycle, UnicycleState, Wander, lateral_error, measure

DT = 0.005
Trace = npt.NDArray[np.float64]


def preset(**vehicle: object) -> mission.Mission:
    return mission.from_dict(
        {
            "reference": {"segments": [{"duration_s": 1}]},
            "vehicle": {"preset": "ardupilot-rover", **vehicle},
        }
    )


ROVER = guidance.build_vehicle(preset())


def drive(
    car: Unicycle, s: UnicycleState, speed: float, yaw_rate: float, seconds: float
) -> tuple[UnicycleState, Trace, Trace, Trace]:
    """Hold one setpoint; return the end state and (t since the change, speed, yaw rate)."""
    t, v, w = [], [], []
    for i in range(round(seconds / DT)):
        s = car.step(s, speed, yaw_rate, DT)
        t.append((i + 1) * DT)
        v.append(s.speed_m_s)
        w.append(s.yaw_rate_rad_s)
    return s, np.array(t), np.array(v), np.array(w)


def first(t: Trace, cond: npt.NDArray[np.bool_]) -> float:
    assert cond.any()
    return float(t[np.argmax(cond)])


def cruising_turn() -> tuple[UnicycleState, float]:
    """At 3 m/s, in a long steady turn at +0.2 rad/s; returns the state and its yaw rate."""
    s = UnicycleState(0.0, 0.0, 0.0, 3.0)
    s, _, _, w = drive(ROVER, s, 3.0, 0.2, 40.0)
    return s, float(w[-1])


def test_yaw_rate_starts_to_move_100_to_120_ms_after_a_new_setpoint() -> None:
    s = UnicycleState(0.0, 0.0, 0.0, 3.0)
    _, t, _, w = drive(ROVER, s, 3.0, 0.2, 1.0)
    assert 0.100 <= first(t, np.abs(w) > 0.01 * 0.2) <= 0.120


def test_a_reversal_crosses_zero_near_200_ms_and_reaches_80_percent_near_280_ms() -> None:
    s, w0 = cruising_turn()
    _, t, _, w = drive(ROVER, s, 3.0, -0.2, 1.0)
    w_end = -0.2 * 0.975
    assert 0.18 <= first(t, w < 0.0) <= 0.23
    assert 0.25 <= first(t, w < w0 + 0.8 * (w_end - w0)) <= 0.31


def test_steady_turns_run_2_to_3_percent_short() -> None:
    _, w = cruising_turn()
    assert 0.02 <= 1.0 - w / 0.2 <= 0.03


def test_after_a_curvature_step_the_rate_runs_10_to_15_percent_short_for_seconds() -> None:
    s = UnicycleState(0.0, 0.0, 0.0, 3.0)
    _, t, _, w = drive(ROVER, s, 3.0, 0.2, 10.0)
    window = (t >= 0.5) & (t <= 3.0)
    shortfall = 1.0 - w[window] / 0.2
    assert shortfall.min() >= 0.10 and shortfall.max() <= 0.15
    assert 1.0 - w[-1] / 0.2 < 0.06  # and then the integrator catches up


def test_whole_chain_lag_in_tracking_is_120_to_240_ms() -> None:
    # a smooth yaw-rate wave sent at 25 Hz (as in the measurement): the lag that best lines
    # the response up with the wave
    s = UnicycleState(0.0, 0.0, 0.0, 3.0)
    cmd, out = [], []
    for i in range(round(40.0 / DT)):
        c = 0.1 * math.sin(2.0 * math.pi * i * DT / 5.0)
        sent = 0.1 * math.sin(2.0 * math.pi * (i // 8) * 8 * DT / 5.0)  # held for 40 ms
        s = ROVER.step(s, 3.0, sent, DT)
        cmd.append(c)
        out.append(s.yaw_rate_rad_s)
    c_arr, o_arr = np.array(cmd)[2000:], np.array(out)[2000:]
    lags = np.arange(0, 100)  # 0..0.5 s
    scores = [float(np.dot(c_arr[: len(c_arr) - k], o_arr[k:])) for k in lags]
    lag_s = float(lags[int(np.argmax(scores))] * DT)
    assert 0.12 <= lag_s <= 0.24


def test_speed_ramps_at_1_m_s2_overshoots_8_to_15_percent_and_settles_in_about_6_s() -> None:
    s = UnicycleState(0.0, 0.0, 0.0, 0.0)
    _, t, v, _ = drive(ROVER, s, 3.0, 0.0, 15.0)
    assert 2.7 <= first(t, v >= 2.9) <= 3.3  # 0 -> 3 m/s in about 3 s
    assert 1.08 <= v.max() / 3.0 <= 1.15  # 3 -> 3.44 m/s measured
    outside = np.nonzero(np.abs(v - 3.0) > 0.02 * 3.0)[0]
    assert 5.0 <= t[outside[-1]] <= 7.0
    _, _, v5, _ = drive(ROVER, UnicycleState(0.0, 0.0, 0.0, 0.0), 5.0, 0.0, 15.0)
    assert 5.3 <= v5.max() <= 5.5  # 5 -> 5.4 m/s measured


def test_guided_speed_is_capped_by_wp_speed() -> None:
    _, _, v, _ = drive(ROVER, UnicycleState(0.0, 0.0, 0.0, 0.0), 8.0, 0.0, 20.0)
    assert v[-1] == pytest.approx(5.0, abs=0.01)


def test_the_ideal_preset_obeys_at_once() -> None:
    car = guidance.build_vehicle(
        mission.from_dict({"reference": {"segments": [{"duration_s": 1}]}})
    )
    s = car.step(UnicycleState(0.0, 0.0, 0.0, 0.0), 3.0, 0.2, 0.04)
    assert (s.speed_m_s, s.yaw_rate_rad_s) == (3.0, 0.2)


def test_fields_given_override_the_preset() -> None:
    m = preset(inner_loop={"yaw_dead_time_s": 0.3}, limits={"speed_max_m_s": 7})
    assert m.vehicle.inner_loop.yaw_dead_time_s == 0.3
    assert m.vehicle.inner_loop.yaw_gain == 0.975  # the rest of the block stays the preset's
    assert m.vehicle.limits.speed_max_m_s == 7 and m.vehicle.limits.accel_max_m_s2 == 1.0


def test_heading_bias_shows_in_the_reported_heading_not_in_the_velocity() -> None:
    s = UnicycleState(0.0, 0.0, 0.3, 4.0)
    m = measure(s, Estimate(heading_bias_rad=math.radians(2.0)))
    assert m.heading_rad == pytest.approx(0.3 + math.radians(2.0))
    assert math.atan2(m.vy_m_s, m.vx_m_s) == pytest.approx(0.3)


def test_velocity_bias_turns_the_reported_velocity_not_the_track_or_the_heading() -> None:
    s = UnicycleState(0.0, 0.0, 0.3, 4.0)
    m = measure(s, Estimate(velocity_bias_rad=math.radians(0.3)))
    assert math.atan2(m.vy_m_s, m.vx_m_s) == pytest.approx(0.3 + math.radians(0.3))
    assert math.hypot(m.vx_m_s, m.vy_m_s) == pytest.approx(4.0)
    assert m.heading_rad == pytest.approx(0.3)
    moved = Unicycle().step(s, 4.0, 0.0, 1.0)  # and the positions keep the true track
    assert math.atan2(moved.y_m, moved.x_m) == pytest.approx(0.3)


WANDER = Estimate(
    heading_wander_rad=0.05,
    heading_wander_s=10.0,
    velocity_wander_rad=0.1,
    velocity_wander_s=3.0,
    velocity_wander_m_s=0.2,
)


def test_wander_has_its_standard_deviations_and_correlation_times() -> None:
    w = Wander(WANDER, seed=4)
    dt = 0.04
    xs = np.array([w.at(t) for t in np.arange(0.0, 20000.0, dt)])
    assert xs.std(axis=0) == pytest.approx([0.05, 0.1, 0.2, 0.2], rel=0.1)
    for col, tau in ((0, 10.0), (1, 3.0), (2, 3.0), (3, 3.0)):
        d, k = xs[:, col] - xs[:, col].mean(), round(tau / dt)
        assert np.mean(d[:-k] * d[k:]) / d.var() == pytest.approx(math.exp(-1.0), abs=0.07)


def test_wander_reads_the_same_instant_the_same_however_often_sampled() -> None:
    fast, slow = Wander(WANDER, seed=7), Wander(WANDER, seed=7)
    every_fast = {round(t, 6): fast.at(t) for t in np.arange(0.0, 60.0, 0.02)}
    for t in np.arange(0.0, 60.0, 0.1):
        assert slow.at(t) == pytest.approx(every_fast[round(t, 6)], abs=1e-12)
    assert Wander(WANDER, seed=8).at(30.0) != slow.at(59.9)
    with pytest.raises(ValueError, match="behind its grid"):
        slow.at(10.0)


def test_wander_turns_the_reported_heading_and_velocity_by_its_errors() -> None:
    s = UnicycleState(0.0, 0.0, 0.3, 4.0)
    m = measure(s, Estimate(velocity_bias_rad=0.01), (), (0.02, -0.05, 0.0, 0.0))
    assert m.heading_rad == pytest.approx(0.32)
    assert math.atan2(m.vy_m_s, m.vx_m_s) == pytest.approx(0.3 + 0.01 - 0.05)
    assert (m.x_m, m.y_m) == (0.0, 0.0)


def test_the_velocitys_additive_wander_is_m_s_at_any_speed_at_rest_too() -> None:
    # GIVEN a velocity error of 0.1 m/s north and -0.2 m/s east
    at_rest = measure(UnicycleState(0.0, 0.0, 0.3, 0.0), Estimate(), (), (0.0, 0.0, 0.1, -0.2))
    moving = measure(UnicycleState(0.0, 0.0, 0.0, 2.0), Estimate(), (), (0.0, 0.0, 0.1, -0.2))
    # THEN the reported velocity is the truth plus that, whatever the speed
    assert (at_rest.vx_m_s, at_rest.vy_m_s) == pytest.approx((0.1, -0.2))
    assert (moving.vx_m_s, moving.vy_m_s) == pytest.approx((2.1, -0.2))
    assert moving.heading_rad == 0.0  # the heading is not the velocity's


def test_adding_the_additive_wander_moves_none_of_the_other_draws() -> None:
    angles_only = dataclasses.replace(WANDER, velocity_wander_m_s=0.0)
    with_both, without = Wander(WANDER, seed=3), Wander(angles_only, seed=3)
    for t in np.arange(0.0, 30.0, 0.5):
        a, b = with_both.at(t), without.at(t)
        assert a[:2] == b[:2] and b[2:] == (0.0, 0.0) and a[2:] != (0.0, 0.0)


def test_acceleration_through_the_heading_bias_turns_the_velocity_and_fusion_takes_it_out() -> None:
    est = Estimate(heading_bias_rad=0.02, velocity_coupling_s=1.5)
    e, dt = 0.0, 0.01
    for _ in range(2000):  # 20 s at 1 m/s^2: settles at bias x acceleration x time constant
        e = lateral_error(est, e, 1.0 * dt, dt)
    assert e == pytest.approx(0.02 * 1.0 * 1.5, rel=1e-3)
    for _ in range(150):  # then 1.5 s at a steady speed: down to 1/e
        e = lateral_error(est, e, 0.0, dt)
    assert e == pytest.approx(0.03 * math.exp(-1.0), rel=1e-3)
    s = UnicycleState(0.0, 0.0, 0.0, 4.0)  # heading north: the error points east
    m = measure(s, est, (), (0.0, 0.0, 0.0, 0.0), 0.03)
    assert (m.vx_m_s, m.vy_m_s) == pytest.approx((4.0, 0.03))
    assert lateral_error(Estimate(heading_bias_rad=0.02), 0.5, 1.0, 1.0) == 0.0  # none


STRAIGHT = (
    "reference.segments=[{duration_s: 60, speed_m_s: 5, yaw_rate_rad_s: 0}]",
    "vehicle.start.speed_m_s=5",
    "vehicle.estimate.heading_bias_rad=1*pi/180",
    "sim.duration_s=50",  # the path is 300 m: it ends (and brakes) after that
)


@pytest.mark.parametrize("k", [0.1, 0.4])
def test_the_paper_form_turns_a_heading_bias_into_0_55_m_per_degree_at_k_0_1(k: float) -> None:
    # the drag sees the velocity rotated by the bias: c v beta = k e, e = 2 v beta / sqrt(k)
    over = (*STRAIGHT, f"guidance.k={k}", f"guidance.c=2*sqrt({k})", "guidance.form=paper")
    r = run("rover_path_following", *over, "vehicle.preset=ideal")
    offset = abs(float(r.log.column("cross_track_m")[-1]))
    assert offset == pytest.approx(0.55 * math.sqrt(0.1 / k), rel=0.05)


def test_course_over_ground_removes_the_heading_bias() -> None:
    over = (*STRAIGHT, "guidance.k=0.1", "guidance.c=2*sqrt(0.1)")
    r = run("rover_path_following", *over, "vehicle.preset=ideal")
    assert abs(float(r.log.column("cross_track_m")[-1])) < 0.01


def test_a_velocity_bias_holds_the_course_law_off_by_c_v_beta_over_k() -> None:
    # the course over ground is the biased velocity's direction: the drag sees the bias as the
    # paper form sees a heading bias, so the same 0.55 m a degree at k = 0.1 (issue 11's
    # steady offsets on real ArduPilot, 0.28-0.40 degrees by vfmav identify)
    over = (
        *STRAIGHT[:2],
        "vehicle.estimate.velocity_bias_rad=1*pi/180",
        *STRAIGHT[3:],
        "guidance.k=0.1",
        "guidance.c=2*sqrt(0.1)",
    )
    r = run("rover_path_following", *over, "vehicle.preset=ideal")
    assert abs(float(r.log.column("cross_track_m")[-1])) == pytest.approx(0.55, rel=0.05)


def test_below_the_course_speed_the_reported_heading_is_used() -> None:
    g = guidance.Guidance(guidance.build(mission.load(config_path("rover_path_following"))))
    slow = guidance.reported_state(0.0, 0.0, 0.5, 0.5 * math.cos(0.2), 0.5 * math.sin(0.2))
    fast = guidance.reported_state(0.0, 0.0, 0.5, 3.0 * math.cos(0.2), 3.0 * math.sin(0.2))
    assert g.over_ground(slow).heading_rad == pytest.approx(0.5)
    assert g.over_ground(fast).heading_rad == pytest.approx(0.2)
    assert g.over_ground(fast).speed_m_s == pytest.approx(3.0)


def config_path(name: str) -> str:
    from conftest import config

    return str(config(name))


def caught_up(band: float) -> dict[str, float]:
    """rover_curve (start at rest, 25 m off) with the law told the speed cap is 8 m/s while the
    vehicle holds 5.8 (a lower WP_SPEED than the mission knows): what the speed state does."""
    m = mission.load(
        config_path("rover_curve"),
        # the speed channel's case: a vehicle that turns where it stands (the car's creep
        # out of its start is tests/test_steering.py's)
        [
            "vehicle.limits.speed_max_m_s=8",
            f"guidance.speed_band_m_s={band}",
            "vehicle.steering=unicycle",
        ],
    )
    sc = guidance.build(m)
    g = guidance.Guidance(sc)
    car = dataclasses.replace(
        sc.vehicle, limits=dataclasses.replace(sc.vehicle.limits, speed_max_m_s=5.8)
    )
    rng = np.random.default_rng(3)
    s = sc.start
    state_over, err_late, state_max = 0.0, 0.0, 0.0
    for n in range(round(60.0 / sc.dt_s)):
        t = n * sc.dt_s
        me = measure(s, sc.estimate, tuple(rng.standard_normal(5).tolist()))
        seen = guidance.reported_state(me.x_m, me.y_m, me.heading_rad, me.vx_m_s, me.vy_m_s)
        step = g.step(t, seen)
        v_state = step.command.speed_state_m_s
        assert v_state is not None
        state_over = max(state_over, v_state - g.over_ground(seen).speed_m_s)
        state_max = max(state_max, v_state)
        if t > 25.0:
            err_late = max(err_late, step.tracking_error_m)
        s = car.step(s, step.command.speed_m_s, step.command.yaw_rate_rad_s, sc.dt_s)
    return {"over": state_over, "late_error": err_late, "state_max": state_max}


def test_the_speed_state_cannot_wind_up_against_a_cap_it_does_not_know() -> None:
    held = caught_up(0.5)
    free = caught_up(100.0)  # no anti-windup: v_c += dT Ff alone
    assert held["over"] <= 0.5 + 1e-9  # never more than the band above the measured speed
    assert free["state_max"] == pytest.approx(8.0)  # rode the cap it was told
    assert held["state_max"] < 7.0  # the vehicle's own speed (5.8 and its overshoot) + the band
    assert held["late_error"] < 0.2 < free["late_error"]  # and unwinding cost an overshoot


@pytest.mark.parametrize(("turn_time", "largest_jump"), [("0", 0.5), ("0.6", 0.3)])
def test_at_a_standstill_the_turn_time_keeps_the_yaw_command_from_slamming(
    turn_time: str, largest_jump: float
) -> None:
    # rover_curve starts at rest facing across the reference; with the paper's one-period
    # guard the command jumps toward its limits, with turn_time_s it turns smoothly
    r = run("rover_curve", f"guidance.turn_time_s={turn_time}")
    t = r.log.column("t_s")
    w = r.log.column("cmd_yaw_rate_rad_s")[t < 6.0]
    jump = float(np.max(np.abs(np.diff(w))))
    if turn_time == "0":
        assert jump > largest_jump
    else:
        assert jump < largest_jump


def test_course_filter_keeps_the_heading_smooth_and_takes_the_course_bias_out() -> None:
    # GIVEN a heading reported 0.1 rad off the true course (bias, slip) and a velocity whose
    # direction is right on average but scattered by 0.15 rad
    sc = guidance.build(
        mission.load(config_path("rover_path_following"), ["guidance.course_filter_s=20"])
    )
    g = guidance.Guidance(sc)
    rng = np.random.default_rng(5)
    course_true, heading = 0.3, 0.4
    used = []
    for _ in range(3000):  # 120 s at 25 Hz
        c = course_true + rng.normal(0.0, 0.15)
        s = guidance.reported_state(0.0, 0.0, heading, 3.0 * math.cos(c), 3.0 * math.sin(c))
        used.append(g.over_ground(s, 0.04).heading_rad)
    late = np.array(used[-1000:])
    # THEN the law's course is the true one on average, with a fraction of the scatter
    assert abs(late.mean() - course_true) < 0.01
    assert late.std() < 0.15 / 5
    # while the raw course (no filter) carries all of it
    raw = guidance.Guidance(guidance.build(mission.load(config_path("rover_path_following"))))
    s = guidance.reported_state(0.0, 0.0, heading, 3.0 * math.cos(0.5), 3.0 * math.sin(0.5))
    assert raw.over_ground(s, 0.04).heading_rad == pytest.approx(0.5)
