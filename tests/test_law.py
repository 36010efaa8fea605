"""Unit tests of the law: each force, the frame and sign conventions, saturation."""

from __future__ import annotations

import math

import pytest
from conftest import run

from vfmav.law import (
    Limits,
    ReferencePoint,
    VehicleState,
    VFGains,
    centripetal_force,
    guide,
)
from vfmav.obstacle import AvoidanceParams, repulsion

NO_LIMITS = Limits(speed_min_m_s=-math.inf)
GAINS = VFGains(k=0.1, c=0.5, centripetal=True)


def test_spring_pulls_toward_reference_and_drag_opposes_relative_velocity() -> None:
    # GIVEN a vehicle at the origin heading north at 10 m/s, the reference 10 m east, still
    state = VehicleState(0.0, 0.0, 0.0, 10.0)
    ref = ReferencePoint(0.0, 10.0, 0.0, 0.0, 0.0)
    cmd = guide(state, ref, GAINS, 0.02, NO_LIMITS)
    assert cmd.spring == pytest.approx((0.0, 1.0))  # k (P - V)
    assert cmd.drag == pytest.approx((-5.0, 0.0))  # -c (vV - vP)
    assert cmd.centripetal == (0.0, 0.0)  # omega_r = 0: r infinite, no Fc
    assert cmd.force_forward == pytest.approx(-5.0)
    assert cmd.force_lateral == pytest.approx(1.0)
    # THEN v_cmd = v + dT Ff and omega = Fl / v; east is to the right: a positive yaw rate
    assert cmd.speed_m_s == pytest.approx(10.0 - 0.02 * 5.0)
    assert cmd.yaw_rate_rad_s == pytest.approx(0.1)


def test_reference_to_the_left_gives_a_left_turn() -> None:
    # heading east (pi/2), the reference to the north is on the vehicle's left
    state = VehicleState(0.0, 0.0, math.pi / 2, 5.0)
    ref = ReferencePoint(10.0, 0.0, math.pi / 2, 5.0, 0.0)
    cmd = guide(state, ref, GAINS, 0.02, NO_LIMITS)
    assert cmd.yaw_rate_rad_s < 0.0


def test_centripetal_force_on_the_reference_circle_is_v2_over_r_toward_centre() -> None:
    # GIVEN the vehicle on the reference: heading north at 20 m/s, omega_r = +0.1 (right turn)
    state = VehicleState(0.0, 0.0, 0.0, 20.0)
    ref = ReferencePoint(0.0, 0.0, 0.0, 20.0, 0.1)
    fx, fy = centripetal_force(state, ref, 20.0, 0.0, "paper")
    # THEN the centre is 200 m to the right (east) and |Fc| = v^2 / r = 2
    assert (fx, fy) == pytest.approx((0.0, 2.0))
    cmd = guide(state, ref, GAINS, 0.02, NO_LIMITS)
    assert cmd.yaw_rate_rad_s == pytest.approx(0.1)
    # the reference-acceleration form gives the same on the reference
    ra = centripetal_force(state, ref, 20.0, 0.0, "reference-acceleration")
    assert ra == pytest.approx((0.0, 2.0))


def test_centripetal_force_uses_normal_velocity_and_distance_to_centre() -> None:
    # vehicle 100 m from the centre O (which is 200 m east of P), moving north at 10 m/s
    state = VehicleState(0.0, 100.0, 0.0, 10.0)
    ref = ReferencePoint(0.0, 0.0, 0.0, 20.0, 0.1)
    fx, fy = centripetal_force(state, ref, 10.0, 0.0, "paper")
    assert (fx, fy) == pytest.approx((0.0, 10.0**2 / 100.0))
    # with velocity pointing at the centre there is no normal component and no force
    assert centripetal_force(state, ref, 0.0, 10.0, "paper") == pytest.approx((0.0, 0.0))


def test_reference_acceleration_includes_tangential_speed_change() -> None:
    state = VehicleState(0.0, 0.0, 0.0, 10.0)
    ref = ReferencePoint(0.0, 0.0, 0.0, 10.0, 0.0, accel_m_s2=0.5)
    assert centripetal_force(state, ref, 10.0, 0.0, "reference-acceleration") == pytest.approx(
        (0.5, 0.0)
    )


def test_centripetal_switch_turns_fc_off() -> None:
    state = VehicleState(0.0, 0.0, 0.0, 20.0)
    ref = ReferencePoint(0.0, 0.0, 0.0, 20.0, 0.1)
    cmd = guide(state, ref, VFGains(0.1, 0.5, centripetal=False), 0.02, NO_LIMITS)
    assert cmd.centripetal == (0.0, 0.0)
    assert cmd.yaw_rate_rad_s == pytest.approx(0.0)


def test_zero_speed_is_guarded_and_turns_toward_the_force() -> None:
    # a stopped vehicle heading north with its reference far to the east (its right)
    state = VehicleState(0.0, 0.0, 0.0, 0.0)
    ref = ReferencePoint(0.0, 100.0, 0.0, 0.0, 0.0)
    cmd = guide(state, ref, GAINS, 0.02, Limits())
    assert math.isfinite(cmd.yaw_rate_rad_s)
    assert cmd.yaw_rate_rad_s > 0.0
    # the divisor is |F| dT: the heading turns by at most about 1 rad in one period
    assert cmd.yaw_rate_rad_s * 0.02 <= 1.0 + 1e-9
    # no force at all: no turn, no NaN
    still = guide(state, ReferencePoint(0.0, 0.0, 0.0, 0.0, 0.0), GAINS, 0.02, Limits())
    assert still.yaw_rate_rad_s == 0.0 and still.speed_m_s == 0.0


def test_limits_are_applied_once_and_reported() -> None:
    limits = Limits(
        speed_min_m_s=0.0, speed_max_m_s=6.0, yaw_rate_max_rad_s=0.5, accel_max_m_s2=1.0
    )
    state = VehicleState(0.0, 0.0, 0.0, 5.0)
    ref = ReferencePoint(200.0, 200.0, 0.0, 30.0, 0.0)  # far ahead-right, fast
    cmd = guide(state, ref, VFGains(1.0, 2.0), 0.1, limits)
    assert cmd.raw_speed_m_s > 6.0 and cmd.raw_yaw_rate_rad_s > 0.5
    assert cmd.speed_m_s == pytest.approx(5.1)  # accel 1 m/s^2 over 0.1 s
    assert cmd.yaw_rate_rad_s == pytest.approx(0.5)
    assert cmd.saturated and cmd.saturation.accel and cmd.saturation.yaw_rate
    assert not cmd.saturation.speed_high
    # nothing binds: nothing reported
    calm = guide(state, ReferencePoint(0.0, 0.0, 0.0, 5.0, 0.0), VFGains(), 0.1, limits)
    assert not calm.saturated


def test_limits_report_speed_bounds() -> None:
    lim = Limits(speed_min_m_s=1.0, speed_max_m_s=6.0)
    assert lim.apply(9.0, 0.0, 5.0, 0.1)[2].speed_high
    v, _, sat = lim.apply(-3.0, 0.0, 5.0, 0.1)
    assert v == 1.0 and sat.speed_low


def test_obstacle_mostly_left_pushes_right_with_positive_yaw_rate() -> None:
    # points from 10 to 30 degrees LEFT (negative bearings), 50 m out
    pts = [(50.0, -math.radians(a)) for a in range(10, 31)]
    f = repulsion(pts, AvoidanceParams(k_o=10.0, d_saf_m=5.0, range_m=200.0))
    assert f.side == "right"
    # push = 2 d_saf - d_or theta_or, theta_or = +10 degrees (paper's counter-clockwise)
    assert f.push_m == pytest.approx(10.0 - 50.0 * math.radians(10))
    assert f.lateral_force == pytest.approx(10.0 * f.push_m) and f.lateral_force > 0
    state = VehicleState(0.0, 0.0, 0.0, 10.0)
    ref = ReferencePoint(0.0, 0.0, 0.0, 10.0, 0.0)
    cmd = guide(state, ref, GAINS, 0.02, NO_LIMITS, pts, AvoidanceParams())
    assert cmd.yaw_rate_rad_s > 0.0  # a right turn, away from the obstacle


def test_obstacle_straddling_mostly_right_pushes_left() -> None:
    # from 5 degrees left to 40 degrees right
    pts = [(40.0, math.radians(a)) for a in range(-5, 41)]
    f = repulsion(pts, AvoidanceParams(k_o=10.0, d_saf_m=5.0, range_m=200.0))
    assert f.side == "left"
    assert f.push_m == pytest.approx(10.0 + 40.0 * math.radians(5))
    assert f.lateral_force < 0.0


def test_obstacle_far_enough_aside_or_out_of_view_does_not_push() -> None:
    params = AvoidanceParams(k_o=10.0, d_saf_m=5.0, range_m=200.0)
    beside = [(50.0, -math.radians(a)) for a in range(30, 60)]  # lateral offset > 2 d_saf
    assert repulsion(beside, params).push_m == 0.0
    behind = [(50.0, math.radians(a)) for a in range(95, 150)]
    assert repulsion(behind, params).side == "none"
    beyond = [(250.0, 0.0)]
    assert repulsion(beyond, params).side == "none"


def test_feedforward_forms_on_the_curve_scenario() -> None:
    # GIVEN the curve of Sec. 4.1, vehicle starting 100 m off
    paper = run("paper_curve", "guidance.feedforward=paper")
    accel = run("paper_curve", "guidance.feedforward=reference-acceleration")
    none = run("paper_curve", "guidance.centripetal=false")
    # THEN both forms converge onto the curve; without Fc a ~10 m offset remains
    for r in (paper, accel):
        assert r.metrics["final_tracking_error_m"] < 0.05
    assert none.metrics["final_tracking_error_m"] > 5.0
    # the paper's Fc acts on the vehicle's own velocity while far off and overshoots by
    # ~0.6 m; the reference's acceleration keeps the error dynamics linear (no overshoot)
    assert paper.metrics["overshoot_m"] > 0.3
    assert accel.metrics["overshoot_m"] < 0.1


# -- the autopilot form --------------------------------------------------------------------
AUTOPILOT = VFGains(k=0.4, c=2 * math.sqrt(0.4), form="autopilot", speed_lead_s=0.5)


def test_autopilot_speed_channel_leads_by_tau_ff_and_holds_its_state_in_the_band() -> None:
    # the reference 30 m ahead: a large forward force
    state = VehicleState(0.0, 0.0, 0.0, 3.0)
    ref = ReferencePoint(30.0, 0.0, 0.0, 3.0, 0.0)
    cmd = guide(state, ref, AUTOPILOT, 0.04, NO_LIMITS, speed_state_m_s=3.2)
    ff = cmd.force_forward
    assert ff == pytest.approx(0.4 * 30.0)
    assert cmd.speed_state_m_s == pytest.approx(3.0 + 0.5)  # 3.2 + 0.04 Ff, held to v + band
    assert cmd.raw_speed_m_s == pytest.approx(3.5 + 0.5 * ff)
    paper = guide(state, ref, VFGains(k=0.4, c=2 * math.sqrt(0.4)), 0.04, NO_LIMITS)
    assert paper.raw_speed_m_s == pytest.approx(3.0 + 0.04 * ff) and paper.speed_state_m_s is None


def test_autopilot_speed_state_stays_inside_the_speed_limits() -> None:
    state = VehicleState(0.0, 0.0, 0.0, 4.9)
    ref = ReferencePoint(30.0, 0.0, 0.0, 5.0, 0.0)
    cmd = guide(state, ref, AUTOPILOT, 0.04, Limits(0.0, 5.0), speed_state_m_s=5.0)
    assert cmd.speed_state_m_s == pytest.approx(5.0)


def test_the_paper_form_ignores_the_course_and_the_autopilot_form_uses_it() -> None:
    # heading north, but moving north-east: the drag sees the velocity's direction
    state = VehicleState(0.0, 0.0, 0.0, 10.0, course_rad=math.pi / 4, ground_speed_m_s=10.0)
    ref = ReferencePoint(0.0, 0.0, 0.0, 10.0, 0.0)
    paper = guide(state, ref, VFGains(k=0.1, c=1.0), 0.02, NO_LIMITS)
    auto = guide(state, ref, VFGains(k=0.1, c=1.0, form="autopilot"), 0.02, NO_LIMITS)
    assert paper.drag == pytest.approx((0.0, 0.0))
    assert auto.drag[1] == pytest.approx(-10.0 * math.sin(math.pi / 4))


def test_predict_follows_the_arc() -> None:
    from vfmav.law import predict

    straight = predict(VehicleState(0.0, 0.0, math.pi / 2, 4.0), 0.0, 0.5)
    assert (straight.x_m, straight.y_m) == pytest.approx((0.0, 2.0))
    # half a right turn of radius 5 from north: 2 r east, heading south
    half = predict(VehicleState(0.0, 0.0, 0.0, 5.0), 1.0, math.pi)
    assert (half.x_m, half.y_m) == pytest.approx((0.0, 10.0), abs=1e-9)
    assert abs(half.heading_rad) == pytest.approx(math.pi)


def test_the_yaw_lead_uses_the_mean_of_the_commands_still_in_flight() -> None:
    from vfmav import guidance, mission

    g = guidance.Guidance(
        guidance.build(
            mission.from_dict(
                {
                    "reference": {"segments": [{"duration_s": 10, "speed_m_s": 5}]},
                    "guidance": {"yaw_lead_s": 0.2},
                }
            )
        )
    )
    g.sent.extend([(0.0, 1.0), (0.9, 0.0), (1.0, 0.3)])
    # over (0.9, 1.1]: 0.0 for 0.1 s, 0.3 for 0.1 s
    assert g._in_flight_yaw_rate(1.1, 0.2) == pytest.approx(0.15)
