"""The detour (``avoidance.detour_max_m``): where what is seen closes the path, the spring pulls
to the nearest line beside it that keeps 2 d_saf from every point, at most that far off, in
place of the paper's lateral push; the brake stops the vehicle before what that line meets."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
from sitl_harness import ROOT, cli, layout
from test_sectors import LAYOUTS

from vfmav import guidance, law, mission, sim
from vfmav.obstacle import detour
from vfmav.runlog import COLUMNS

WALL: list[dict[str, object]] = [
    {"polygon": {"vertices_m": [[40, -30], [41, -30], [41, 30], [40, 30]]}}
]
ON_PATH: list[dict[str, object]] = [{"circle": {"centre_m": [40, 0], "radius_m": 3}}]


# -- the line -----------------------------------------------------------------------------------
def test_an_open_path_needs_no_detour() -> None:
    # points 7 m either side, 6 m of clearance each: the path (offset 0) stays open
    assert detour([7.0, -7.0], 6.0, 20.0) == (0.0, "none")
    assert detour([], 6.0, 20.0) == (0.0, "none")


def test_a_closed_path_goes_to_the_nearer_open_line_and_keeps_its_side() -> None:
    # GIVEN a point 1.5 m right of the path: lines from -4.5 to 7.5 m are closed
    # THEN the nearer open line is 4.5 m to the left
    assert detour([1.5], 6.0, 20.0) == (pytest.approx(-4.5), "left")
    # AND a side kept from the steps before is kept, though its line is farther
    assert detour([1.5], 6.0, 20.0, side="right") == (pytest.approx(7.5), "right")
    # AND points whose bands overlap are passed as one: 1 m and 8 m right close -5 to 14 m
    assert detour([8.0, 1.0], 6.0, 20.0) == (pytest.approx(-5.0), "left")
    # AND a point 3.5 m left with one 9.5 m right leaves the gap between them closed too
    # (bands -9.5..2.5 and 3.5..15.5 do not meet: the path is closed by the first alone)
    assert detour([-3.5, 9.5], 6.0, 20.0) == (pytest.approx(2.5), "right")


def test_as_near_either_way_it_takes_the_side_away_from_the_points() -> None:
    # lines 8 m either side are as near: it goes away from the points' mean (on the path:
    # left; a little left of it: right)
    assert detour([-2.0, 2.0, -0.5], 6.0, 20.0) == (pytest.approx(8.0), "right")
    assert detour([2.0, -2.0], 6.0, 20.0) == (pytest.approx(-8.0), "left")
    # a wall across the path, wider than the detour may go: held at its bound
    wall = np.arange(-30.0, 31.0)
    assert detour(wall, 6.0, 20.0, side="left") == (-20.0, "left")
    assert detour(wall, 6.0, 20.0, side="right") == (20.0, "right")


def test_the_line_beside_the_reference_is_to_its_right_for_a_positive_offset() -> None:
    # NED: heading north (0), right is east (+y); heading east (pi/2), right is south (-x)
    north = law.ReferencePoint(10.0, 5.0, 0.0, 3.0, 0.0)
    east = law.ReferencePoint(10.0, 5.0, math.pi / 2.0, 3.0, 0.0)
    a = guidance.beside(north, 2.0)
    b = guidance.beside(east, 2.0)
    assert (a.x_m, a.y_m) == pytest.approx((10.0, 7.0))
    assert (b.x_m, b.y_m) == pytest.approx((8.0, 5.0))
    assert (a.heading_rad, a.speed_m_s) == (0.0, 3.0)


# -- offline ------------------------------------------------------------------------------------
def fly(tmp: Path, obstacles: list[dict[str, object]], **avoidance: object) -> sim.SimResult:
    return sim.run(guidance.build(mission.load(layout(tmp, obstacles, **avoidance))))


def columns(r: sim.SimResult) -> dict[str, np.ndarray]:
    a = r.log.array()
    return {n: a[:, i] for i, n in enumerate(COLUMNS)}


def test_a_car_goes_round_an_obstacle_on_its_path_and_comes_back(tmp_path: Path) -> None:
    # GIVEN a 3 m circle centred on the path at 40 m, a car at 3 m/s, d_saf 3 m
    r = fly(tmp_path, ON_PATH, detour_max_m=20)
    c = columns(r)
    # THEN it passes clear of it by d_saf, on the line 2 d_saf from what it saw
    assert r.metrics["collisions"] == 0 and r.metrics["min_obstacle_clearance_m"] >= 3.0
    assert r.blocked is None
    off = np.abs(c["y_m"])
    assert off.max() >= 3.0 + 3.0  # it did go round (radius and d_saf)
    # AND it is back on the path after it (within 0.5 m by 15 s after passing 43 m)
    passed = np.flatnonzero(c["x_m"] >= 43.0)[0]
    back = passed + np.flatnonzero(off[passed:] > 0.5)[-1] + 1
    assert c["t_s"][back] - c["t_s"][passed] <= 15.0
    assert r.metrics["on_track"] is True
    # AND the detour is what the log shows as the obstacle's push (how far off it goes)
    pushing = c["obstacle_push_m"] > 0.0
    assert pushing.any() and c["obstacle_push_m"].max() == pytest.approx(off.max(), abs=1.5)
    # AND going round it never went faster than the path's 3 m/s
    assert c["cmd_speed_m_s"][pushing].max() <= 3.0 + 1e-9


def test_an_obstacle_right_of_the_path_is_passed_on_its_left(tmp_path: Path) -> None:
    # GIVEN a 3 m circle 2 m right of the path at 40 m: the open line nearer the path is left
    r = fly(tmp_path, [{"circle": {"centre_m": [40, 2], "radius_m": 3}}], detour_max_m=20)
    c = columns(r)
    abeam = np.abs(c["x_m"] - 40.0) < 1.0
    # THEN abeam of it the car is left of the path (west: -y), clear of it by d_saf
    assert c["y_m"][abeam].max() < -1.0
    assert r.metrics["collisions"] == 0 and r.metrics["min_obstacle_clearance_m"] >= 3.0
    assert set(c["obstacle_side"][c["obstacle_push_m"] > 0.0]) == {-1.0}  # left, as logged


def test_a_wall_wider_than_the_detour_stops_the_car_on_its_line(tmp_path: Path) -> None:
    # GIVEN a wall across the path and a detour of at most 8 m
    r = fly(tmp_path, WALL, detour_max_m=8)
    c = columns(r)
    # THEN the car goes no farther off than that, and is stopped before the wall by the
    # brake: BLOCKED, at rest, never in it, never commanding a turn at zero speed
    assert np.abs(c["y_m"]).max() <= 8.0 + 0.5
    assert r.blocked is not None and "ahead" in r.blocked.why
    assert r.metrics["collisions"] == 0 and r.metrics["min_obstacle_clearance_m"] > 0.5
    assert abs(c["speed_m_s"][-1]) < 0.05
    still = np.abs(c["cmd_speed_m_s"]) < 1e-9
    assert not (still & (np.abs(c["cmd_yaw_rate_rad_s"]) > 1e-9)).any()


# -- through the SITL, sectors as ArduPilot's SITL proximity finds them --------------------------
def track(out: Path) -> tuple[np.ndarray, np.ndarray]:
    a = np.genfromtxt(next(out.glob("*_vf.csv")), delimiter=",", names=True)
    return a["x_m"], a["y_m"]


@pytest.mark.e2e
def test_the_car_passes_the_circle_then_stops_before_the_wall(tmp_path: Path) -> None:
    # GIVEN real_fence_wall: a 5 m circle 1.5 m right of the path at 70 m, seen one ray per
    # sector, each reading as its 45-degree arc, and the fence's wall across the path at 80 m
    name = str(ROOT / "configs" / "real_fence_wall.yaml")
    r = cli("demo", name, "--lockstep", "--json", "--out", str(tmp_path / "detour"))
    x, y = track(tmp_path / "detour")
    gap = np.hypot(x - 70.0, y - 1.5) - 5.0
    # THEN the car gets past the circle (70 m + its radius) at least d_saf from it
    assert x.max() >= 75.0 and gap.min() >= 3.0
    # AND then stops before the wall, BLOCKED by what is ahead, exit 5, in neither
    assert r.returncode == 5, r.stderr[-3000:]
    assert "BLOCKED at t = " in r.stderr and "ahead" in r.stderr
    assert x.max() < 80.0 and json.loads(r.stdout)["collisions"] == 0
    # WHEN the same run uses the paper's lateral push instead (no detour)
    p = cli(
        "demo", name, "--lockstep", "--json", "--out", str(tmp_path / "paper"),
        "--set", "avoidance.detour_max_m=0",
    )  # fmt: skip
    px, _ = track(tmp_path / "paper")
    # THEN it never gets past the circle: swung off and braked to a creep, it is stopped by
    # the trap rule in front of it
    assert p.returncode in (4, 5) and px.max() < 70.0


@pytest.mark.e2e
@pytest.mark.parametrize("name", list(LAYOUTS))
def test_the_layouts_a_user_will_have_are_passed_on_the_detour_too(
    name: str, tmp_path: Path
) -> None:
    # GIVEN the layouts of test_sectors through the built-in SITL's ArduPilot-style sectors,
    # each reading as its 45-degree arc, and the detour (at most 20 m off the path)
    path = layout(tmp_path, LAYOUTS[name], detour_max_m=20)
    r = cli("demo", str(path), "--lockstep", "--json")
    # THEN each is passed as the paper's push passes it: no collision, clear by d_saf, never
    # blocked or stopped creeping, and on track at the end
    assert r.returncode == 0, r.stderr[-3000:]
    out = json.loads(r.stdout)
    assert out["collisions"] == 0 and out["min_obstacle_clearance_m"] > 3.0
    assert out["blocked_at_s"] is None and "CREEP STOPPED" not in r.stderr
    assert out["on_track"] and out["final_tracking_error_m"] < 1.0


# -- the built-in SITL places an anchored mission's obstacles as make real places the fence -----
def test_an_anchored_missions_obstacles_turn_with_the_heading_the_vehicle_reports(
    tmp_path: Path,
) -> None:
    from sitl.autopilot import config_from
    from vfmav.world import Circle, Inclusion

    obstacles: list[dict[str, object]] = [
        {"circle": {"centre_m": [10, 0], "radius_m": 1, "velocity_m_s": [1, 0]}},
        {"inclusion": {"vertices_m": [[-5, -5], [20, -5], [20, 5], [-5, 5]]}},
    ]
    m = mission.load(layout(tmp_path, obstacles))  # the car preset: heading bias 1 degree
    bias = guidance.build_estimate(m).heading_bias_rad
    assert bias == pytest.approx(math.radians(1.0))
    # GIVEN the mission anchored at the start, the vehicle put down facing east (90 degrees)
    anchored = mission.load(layout(tmp_path, obstacles), ["service.anchor=start"])
    world = config_from(anchored, yaw_deg=90.0).world
    circle, fence = world.obstacles
    assert isinstance(circle, Circle) and isinstance(fence, Inclusion)
    # THEN its obstacles are where the service will put the mission: turned about the start
    # by the heading it reports there (90 degrees and the bias, clockwise in NED)
    turn = math.pi / 2.0 + bias
    assert (circle.centre_x_m, circle.centre_y_m) == pytest.approx(
        (10.0 * math.cos(turn), 10.0 * math.sin(turn))
    )
    assert (circle.velocity_n_m_s, circle.velocity_e_m_s) == pytest.approx(
        (math.cos(turn), math.sin(turn))
    )
    assert fence.polygon.contains(-1.0, 15.0) and not fence.polygon.contains(15.0, 1.0)
    # AND unanchored, the mission's coordinates are the SITL's own
    plain = config_from(m, yaw_deg=90.0).world.obstacles[0]
    assert isinstance(plain, Circle) and (plain.centre_x_m, plain.centre_y_m) == (10.0, 0.0)
