"""Vehicles that are not unicycles: the steering kinds in the model, the law's creep for a
vehicle that cannot pivot, and the path reference at the speed the vehicle can hold."""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path
from typing import Any

import pytest
from conftest import CONFIGS
from sitl_harness import cli, sitl, world_file

from vfmav import guidance, mission, sim
from vfmav.law import CREEP_MAX_S, Limits, ReferencePoint, VehicleState, VFGains, guide
from vfmav.model import Unicycle, UnicycleState

CAR = Limits(0.0, 5.0, 2.09, 1.0, "ackermann", 0.9, 5.5)
SKID = Limits(0.0, 3.0, 2.09, 1.0, "skid", 0.0, 4.6, 1.5)
AUTOPILOT = VFGains(k=0.4, c=2 * math.sqrt(0.4), form="autopilot", turn_time_s=0.6)


def turned(limits: Limits, speed: float, yaw_rate: float, seconds: float = 1.0) -> float:
    """Heading change (rad) of the ideal-loop model held at ``speed`` and ``yaw_rate``."""
    car = Unicycle(limits)
    s = UnicycleState(0.0, 0.0, 0.0, speed)
    for _ in range(round(seconds / 0.02)):
        s = car.step(s, speed, yaw_rate, 0.02)
    return s.heading_rad


# -- the model ---------------------------------------------------------------------------------
def test_a_car_does_not_turn_at_rest_and_a_skid_steer_pivots_at_its_own_rate() -> None:
    assert turned(CAR, 0.0, 1.2) == 0.0
    assert turned(SKID, 0.0, 1.2) == pytest.approx(1.2)
    assert turned(SKID, 0.0, 2.0) == pytest.approx(1.5)  # the pivot limit, below 2.09
    assert turned(Limits(), 0.0, 2.0) == pytest.approx(2.0)  # the unicycle: the paper's


def test_a_car_turns_within_its_least_radius_and_every_kind_within_its_lateral_limit() -> None:
    # at 1 m/s the radius binds: 1 / 0.9 rad/s
    assert turned(CAR, 1.0, 2.0) == pytest.approx(1.0 / 0.9)
    # at 4 m/s the lateral acceleration binds: 5.5 / 4 rad/s, for the car and the skid-steer
    assert turned(CAR, 4.0, 2.0) == pytest.approx(5.5 / 4.0)
    assert turned(SKID, 2.9, 2.0) == pytest.approx(4.6 / 2.9)
    assert CAR.yaw_rate_bound(1.5) == pytest.approx(1.5 / 0.9)
    assert CAR.yaw_rate_bound(2.3) == pytest.approx(2.09)  # the yaw-rate limit in between


# -- the law's creep ---------------------------------------------------------------------------
def test_a_car_facing_away_from_its_reference_creeps_at_full_lock_toward_it() -> None:
    # GIVEN a car at rest heading north, the reference 20 m behind it, moving south-east
    state = VehicleState(20.0, 0.0, 0.0, 0.0)
    ref = ReferencePoint(0.0, 2.0, math.pi / 2, 5.0, 0.0)
    cmd = guide(state, ref, AUTOPILOT, 0.04, CAR)
    # THEN it is sent the creep speed (the law alone asks for nothing forward) and the
    # car's whole turn toward the reference (east is right: +)
    unicycle = guide(state, ref, AUTOPILOT, 0.04, Limits(0.0, 5.0, 2.09, 1.0))
    assert unicycle.speed_m_s < 0.1  # the law alone: no forward speed
    assert cmd.raw_speed_m_s == pytest.approx(1.0)
    assert cmd.yaw_rate_rad_s == pytest.approx(CAR.yaw_rate_bound(cmd.speed_m_s))
    assert cmd.yaw_rate_rad_s > 0.0 and cmd.creep_side == 1.0
    # the acceleration limit still applies to the creep speed
    assert cmd.speed_m_s == pytest.approx(1.0 * 0.04)
    # the paper's form is the paper's: no creep
    paper = guide(state, ref, VFGains(k=0.4, c=2 * math.sqrt(0.4)), 0.04, CAR)
    assert paper.creep_side == 0.0 and paper.raw_speed_m_s < 0.1


def test_a_force_straight_behind_keeps_the_side_the_creep_turned_to() -> None:
    # GIVEN the reference straight behind, a hair to the right, then a hair to the left
    state = VehicleState(20.0, 0.0, 0.0, 0.5)
    right = ReferencePoint(0.0, 0.01, 0.0, 0.0, 0.0)
    left = ReferencePoint(0.0, -0.01, 0.0, 0.0, 0.0)
    first = guide(state, right, AUTOPILOT, 0.04, CAR)
    assert first.creep_side == 1.0
    # THEN the noise-sized change of side does not flip the turn
    second = guide(state, left, AUTOPILOT, 0.04, CAR, creep_side=first.creep_side)
    assert second.creep_side == 1.0 and second.yaw_rate_rad_s > 0.0
    # (without the memory, the left-hand hair would turn it left)
    fresh = guide(state, left, AUTOPILOT, 0.04, CAR)
    assert fresh.creep_side == -1.0 and fresh.yaw_rate_rad_s < 0.0


def test_a_car_stopped_a_few_centimetres_off_its_end_point_stays_stopped() -> None:
    state = VehicleState(0.0, 0.0, 0.0, 0.0)
    end = ReferencePoint(0.0, 0.05, 0.0, 0.0, 0.0)  # 5 cm to the side: a pure lateral force
    cmd = guide(state, end, AUTOPILOT, 0.04, CAR)
    assert cmd.creep_side == 0.0 and cmd.speed_m_s == 0.0


def flown(name: str, *overrides: str) -> dict[str, Any]:
    return sim.run(guidance.build(mission.load(CONFIGS / f"{name}.yaml", overrides))).metrics


def test_rover_curve_on_the_car_settles_within_20_s_because_it_creeps() -> None:
    # GIVEN the car-like preset at rest, facing across its reference (rover_curve)
    m = mission.load(CONFIGS / "rover_curve.yaml")
    assert m.vehicle.steering == "ackermann" and m.vehicle.start.speed_m_s == 0.0
    # THEN it settles within 20 s; without the creep it sits still until the spring happens
    # to pull it forward, as the real car did
    with_creep = flown("rover_curve")
    without = flown("rover_curve", "guidance.creep_speed_m_s=0")
    assert with_creep["settling_time_s"] <= 20.0
    assert without["settling_time_s"] > with_creep["settling_time_s"] + 5.0
    assert with_creep["on_track"] and without["on_track"]


# -- the path at the speed the vehicle can hold ------------------------------------------------
def test_the_path_reference_follows_the_speed_cap_and_its_feed_forward_with_it() -> None:
    sc = guidance.build(mission.load(CONFIGS / "rover_path_following.yaml"))
    g = guidance.Guidance(sc)
    ref = ReferencePoint(0.0, 0.0, 0.0, 5.0, 0.1)  # 5 m/s on a 50 m radius
    capped = dataclasses.replace(g.limits, speed_max_m_s=3.0)
    g.limits = capped
    held = g.held(ref, VehicleState(0.0, 0.0, 0.0, 3.0))
    assert held.speed_m_s == pytest.approx(3.0)
    assert held.yaw_rate_rad_s == pytest.approx(3.0 * 0.1 / 5.0)  # the same curvature
    # a vehicle that has not reached its speed yet: the measured speed plus the band
    slow = g.held(ref, VehicleState(0.0, 0.0, 0.0, 1.0))
    assert slow.speed_m_s == pytest.approx(1.0 + sc.gains.speed_band_m_s)
    # within the cap and at speed, the path's own reference
    assert g.held(ReferencePoint(0.0, 0.0, 0.0, 2.0, 0.04), VehicleState(0, 0, 0, 2.0)) == (
        ReferencePoint(0.0, 0.0, 0.0, 2.0, 0.04)
    )


def test_a_capped_skid_steer_follows_the_path_closer_at_the_speed_it_can_hold() -> None:
    # GIVEN the eq. 20 path at 5 m/s on the skid-steered preset, capped at 3 m/s
    cap = ("vehicle.preset=ardupilot-rover-skid", "vehicle.limits.speed_max_m_s=3")
    held = flown("rover_path_following", *cap)
    unheld = flown("rover_path_following", *cap, "guidance.speed_follow=false")
    # THEN the feed-forward for the speed it has beats the one for the speed it has not
    assert held["max_cross_track_m"] < 0.6 * unheld["max_cross_track_m"]
    assert held["mean_speed_m_s"] == pytest.approx(3.0, abs=0.1)


# -- a mission that takes a car for a unicycle -------------------------------------------------
@pytest.mark.e2e
def test_the_service_plans_with_the_car_the_autopilot_says_it_flies(tmp_path: Path) -> None:
    # GIVEN a mission whose vehicle pivots (rover_curve as a unicycle: at rest, facing across
    # its reference) flown on the SITL's car-like ArduPilot rover (WP_SPEED raised to the
    # mission's 7 m/s, as make real raises it, to catch the reference up)
    mission_file = tmp_path / "unicycle.yaml"
    text = (CONFIGS / "rover_curve.yaml").read_text()
    mission_file.write_text(text.replace("preset: ardupilot-rover", "steering: unicycle"))
    world = world_file(tmp_path, "vehicle: {preset: ardupilot-rover, limits: {speed_max_m_s: 7}}\n")
    with sitl("--world", str(world), "--lockstep") as s:
        r = cli(
            "run", str(mission_file), "--connect", s.tcp(), "--arm", "--set-mode", "--json",
            "--set", "sim.duration_s=20",
        )  # fmt: skip
    # THEN it says so, and plans with the car's least radius
    assert "planning with steering ackermann, least turn radius 0.907 m" in r.stderr
    assert "TURN_RADIUS 0.907" in r.stderr


def test_a_creep_that_does_not_turn_the_vehicle_ends_in_a_stop() -> None:
    # GIVEN rover_curve's car at rest facing away from its reference, and a vehicle that
    # ignores the yaw rate (it creeps straight on: the state the law sees never turns)
    sc = guidance.build(mission.load(CONFIGS / "rover_curve.yaml"))
    g = guidance.Guidance(sc)
    dt = sc.dt_s
    x, speeds, stopped_at = sc.start.x_m, [], None
    for n in range(round(14.0 / dt)):
        state = VehicleState(x, 0.0, 0.0, speeds[-1] if speeds else 0.0)
        cmd = g.step(n * dt, state).command
        speeds.append(cmd.speed_m_s)
        x += cmd.speed_m_s * dt
        if stopped_at is None and cmd.extra.get("creep_stopped"):
            stopped_at = n * dt
    # THEN it creeps for CREEP_MAX_S, then is stopped (at the acceleration limit), and stays
    # stopped while the law would creep
    assert stopped_at is not None and stopped_at == pytest.approx(CREEP_MAX_S, abs=2 * dt)
    assert speeds[-1] == 0.0
    assert x - sc.start.x_m < 11.0  # bounded: about creep speed x CREEP_MAX_S
