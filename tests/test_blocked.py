"""No stalls: the brake beside the lateral repulsion, and BLOCKED with exit status 5 when the
way is blocked (a wall across the path, a U-shaped trap), offline and through the SITL."""

from __future__ import annotations

import json
import math
from pathlib import Path

import pytest
from sitl_harness import cli, layout

from vfmav import guidance, mission, sim
from vfmav.obstacle import in_the_way, picture, safe_speed
from vfmav.runlog import COLUMNS

WALL = [{"polygon": {"vertices_m": [[40, -30], [41, -30], [41, 30], [40, 30]]}}]
TRAP = [  # a U open toward the vehicle, 12 m wide and 13 m deep, the path through its bottom
    {"polygon": {"vertices_m": [[40, -6], [41, -6], [41, 6], [40, 6]]}},
    {"polygon": {"vertices_m": [[28, -7], [41, -7], [41, -6], [28, -6]]}},
    {"polygon": {"vertices_m": [[28, 6], [41, 6], [41, 7], [28, 7]]}},
]


# -- the brake's pieces ------------------------------------------------------------------------
def test_the_safe_speed_stops_the_vehicle_short_of_what_is_ahead() -> None:
    # GIVEN 1 m/s^2 of braking, a 0.65 s speed lag and a 1 m margin
    v = safe_speed(8.0, 1.0, 0.65, 1.0)
    # THEN from that speed, the lag then the braking end 1 m short of the 8 m
    assert 1.0 + v * 0.65 + v * v / 2.0 == pytest.approx(8.0)
    # AND nothing is left when the margin is used up; an unbounded brake needs only the lag
    assert safe_speed(0.9, 1.0, 0.65, 1.0) == 0.0
    assert safe_speed(3.0, math.inf, 0.5, 1.0) == pytest.approx(4.0)


def test_only_points_in_the_corridor_ahead_are_in_the_way() -> None:
    beside = (5.0, math.radians(30.0))  # 2.5 m to the right: outside a 1.5 m corridor
    ahead = (6.0, math.radians(5.0))  # 0.52 m to the right
    behind = (2.0, math.radians(170.0))
    assert in_the_way([beside, behind], 1.5, 20.0) is None
    assert in_the_way([beside, ahead, behind], 1.5, 20.0) == ahead
    assert in_the_way([ahead], 1.5, 5.0) is None  # beyond the distance asked about


def test_the_sensor_picture_names_the_nearest_range_of_each_sector() -> None:
    pts = [(4.0, math.radians(-44.0)), (3.0, math.radians(-50.0)), (7.5, 0.1), (2.0, -3.1)]
    assert picture(pts) == (
        "-135 deg -, -90 deg -, -45 deg 3.0 m, +0 deg 7.5 m, +45 deg -, +90 deg -, "
        "+135 deg -, +180 deg 2.0 m"
    )


# -- offline -----------------------------------------------------------------------------------
def fly(tmp: Path, obstacles: list[dict[str, object]], **avoidance: object) -> sim.SimResult:
    return sim.run(guidance.build(mission.load(layout(tmp, obstacles, **avoidance))))


def test_a_wall_across_the_path_blocks_the_car_before_it(tmp_path: Path) -> None:
    r = fly(tmp_path, WALL)
    # THEN the car is stopped short of the wall, never in it, and the run says BLOCKED
    assert r.blocked is not None
    assert r.metrics["collisions"] == 0 and r.metrics["min_obstacle_clearance_m"] > 1.0
    a = r.log.array()
    col = {n: a[:, i] for i, n in enumerate(COLUMNS)}
    assert abs(col["speed_m_s"][-1]) < 0.05  # at rest at the end
    # AND it was never left commanding a turn at zero speed
    still = abs(col["cmd_speed_m_s"]) < 1e-9
    assert not (still & (abs(col["cmd_yaw_rate_rad_s"]) > 1e-9)).any()


def test_without_the_repulsion_the_wall_is_driven_into(tmp_path: Path) -> None:
    # the same run with avoidance off: the brake is avoidance's, so nothing stops the car
    r = fly(tmp_path, WALL, enabled=False)
    assert r.blocked is None and r.metrics["collisions"] >= 1


def test_a_u_shaped_trap_is_not_entered_and_the_car_stops_blocked(tmp_path: Path) -> None:
    r = fly(tmp_path, TRAP)
    # THEN the car never drives into the U nor hits it, and is stopped BLOCKED, not left
    # creeping or stalled
    a = r.log.array()
    x, y = a[:, COLUMNS.index("x_m")], a[:, COLUMNS.index("y_m")]
    assert not ((x > 28.0) & (abs(y) < 6.0)).any()
    assert r.metrics["collisions"] == 0
    # (by the trap rules: a creep of CREEP_MAX_S with the U in view, or no progress along the
    # path in NO_PROGRESS_S, whichever comes first)
    assert r.blocked is not None
    assert "crept" in r.blocked.why or "no progress along the path" in r.blocked.why
    assert abs(a[-1, COLUMNS.index("speed_m_s")]) < 0.05


def test_the_cli_says_blocked_with_the_picture_and_exits_5(tmp_path: Path) -> None:
    r = cli("sim", str(layout(tmp_path, WALL)), "--json")
    assert r.returncode == 5, r.stderr
    assert "BLOCKED at t = " in r.stderr and "sensors: -135 deg" in r.stderr
    assert json.loads(r.stdout)["blocked_at_s"] > 0.0


# -- through the SITL, sectors as ArduPilot's proximity sends them -----------------------------
@pytest.mark.e2e
def test_the_service_stops_before_a_wall_says_blocked_and_exits_5(tmp_path: Path) -> None:
    r = cli("demo", str(layout(tmp_path, WALL)), "--lockstep", "--json", "--out", str(tmp_path))
    assert r.returncode == 5, r.stderr[-3000:]
    out = json.loads(r.stdout)
    assert out["collisions"] == 0 and out["blocked_at_s"] is not None
    assert "BLOCKED at t = " in r.stderr and "sensors: " in r.stderr


def test_the_brake_caps_the_speed_before_an_obstacle_ahead_then_blocks(tmp_path: Path) -> None:
    sc = guidance.build(mission.load(layout(tmp_path, WALL)))
    lag, decel = sc.vehicle.lags.speed_tau_s, sc.vehicle.limits.accel_max_m_s2
    state = guidance.reported_state(10.0, 0.0, 0.0, 3.0, 0.0)
    # GIVEN a point 5 m straight ahead of a car doing 3 m/s
    g = guidance.Guidance(sc)
    cmd = g.step(5.0, state, [(5.0, 0.0)]).command
    # THEN it is sent no faster than it can stop from, 1 m short of the point
    assert cmd.speed_m_s == pytest.approx(safe_speed(5.0, decel, lag, 1.0))
    assert cmd.speed_m_s < 3.0 and g.blocked is None
    # AND a point 1.1 m ahead leaves no room: blocked, stopped at once, and it stays so
    cmd = g.step(5.04, state, [(1.1, 0.0)]).command
    assert g.blocked is not None and (cmd.speed_m_s, cmd.yaw_rate_rad_s) == (0.0, 0.0)
    later = g.step(5.08, state, []).command
    assert (later.speed_m_s, later.yaw_rate_rad_s) == (0.0, 0.0)
    # AND the same point beside the corridor does not brake
    free = guidance.Guidance(sc).step(5.0, state, [(5.0, math.radians(40.0))]).command
    assert "brake" not in free.extra


def test_a_car_circling_in_front_of_an_obstacle_is_stopped_for_no_progress(
    tmp_path: Path,
) -> None:
    # GIVEN a car driven round a 4 m circle at 2 m/s in front of the wall (no creep ever
    # lasts: it is moving), the wall's point 8 m off to the side in view all the while
    sc = guidance.build(mission.load(layout(tmp_path, WALL)))
    g = guidance.Guidance(sc)
    seen = [(8.0, math.radians(60.0))]
    t, dt = 0.0, 0.04
    while g.blocked is None and t < 40.0:
        a = t * 2.0 / 4.0  # the angle round the circle
        state = guidance.reported_state(
            20.0 + 4.0 * math.sin(a),
            4.0 - 4.0 * math.cos(a),
            a,
            2.0 * math.cos(a),
            2.0 * math.sin(a),
        )
        g.step(t, state, seen, dt)
        t += dt
    # THEN it is stopped BLOCKED once it has not got 2 m further along in 15 s
    assert g.blocked is not None and "no progress along the path" in g.blocked.why
    assert guidance.NO_PROGRESS_S < g.blocked.t_s < guidance.NO_PROGRESS_S + 5.0
    # AND a car that drives on along its path past the same point is never stopped by it
    go = guidance.Guidance(sc)
    for i in range(int(30.0 / dt)):
        go.step(i * dt, guidance.reported_state(i * dt * 0.5, 0.0, 0.0, 0.5, 0.0), seen, dt)
    assert go.blocked is None


def test_the_offline_sim_moves_a_mission_s_moving_obstacle(tmp_path: Path) -> None:
    # GIVEN a 2 m circle on the path 40 m ahead at t = 0, going east at 4 m/s: long gone
    # (and never within the 20 m scanner's reach) when the rover at 3 m/s gets there
    moving = [{"circle": {"centre_m": [40, 0], "radius_m": 2, "velocity_m_s": [0, 4]}}]
    r = sim.run(guidance.build(mission.load(layout(tmp_path, moving))))
    # THEN the rover sees nothing and keeps to its path, the clearance measured to where the
    # circle is at each instant (a standing circle there would have been swerved round)
    free = sim.run(guidance.build(mission.load(layout(tmp_path, []))))
    assert r.metrics["max_cross_track_m"] == pytest.approx(free.metrics["max_cross_track_m"])
    assert r.metrics["min_obstacle_clearance_m"] > 20.0
    still = [{"circle": {"centre_m": [40, 0], "radius_m": 2}}]
    s = sim.run(guidance.build(mission.load(layout(tmp_path, still))))
    assert s.metrics["max_cross_track_m"] > 2.0 and s.metrics["min_obstacle_clearance_m"] < 6.0
