"""Missions from ground-station files (``reference.file``): QGroundControl ``.plan`` and QGC WPL
110 ``.waypoints``, read by :mod:`vfmav.planfile`, projected where the YAML's waypoints are."""

from __future__ import annotations

import csv
import itertools
import json
import logging
import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from conftest import CONFIGS, vfmav
from sitl_harness import cli, sitl

from vfmav import guidance, mission, planfile
from vfmav.geo import EARTH_RADIUS_M, Home, to_ned
from vfmav.world import Circle, Inclusion, Polygon

HOME = Home(-35.363261, 149.165230, 584.0)
DLAT = 0.0009  # about 100 m north
DLON = 0.0011  # about 100 m east at this latitude


def north_m(dlat_deg: float) -> float:
    """By hand: a meridian's arc on the sphere."""
    return EARTH_RADIUS_M * math.radians(dlat_deg)


def east_m(dlon_deg: float) -> float:
    """By hand: the parallel's arc at home's latitude (the projection's east axis, to mm at
    100 m)."""
    return EARTH_RADIUS_M * math.cos(math.radians(HOME.lat_deg)) * math.radians(dlon_deg)


# an L: 100 m north, then 100 m east, with items the service cannot fly among them
L_DEG = [
    (HOME.lat_deg, HOME.lon_deg),
    (HOME.lat_deg + DLAT, HOME.lon_deg),
    (HOME.lat_deg + DLAT, HOME.lon_deg + DLON),
]


def simple(command: int, params: list[float | None], frame: int = 3) -> dict[str, Any]:
    return {
        "type": "SimpleItem",
        "command": command,
        "frame": frame,
        "params": params,
        "autoContinue": True,
        "doJumpId": 1,
    }


def waypoint(lat: float, lon: float) -> dict[str, Any]:
    return simple(16, [0, 0, 0, None, lat, lon, 10])


def plan_doc(items: list[dict[str, Any]], **extra: Any) -> dict[str, Any]:
    return {
        "fileType": "Plan",
        "version": 1,
        "groundStation": "QGroundControl",
        "mission": {
            "version": 2,
            "firmwareType": 3,
            "vehicleType": 10,
            "cruiseSpeed": 15,
            "hoverSpeed": 5,
            "plannedHomePosition": [HOME.lat_deg, HOME.lon_deg, HOME.alt_m],
            "items": items,
        },
        "geoFence": extra.pop("geoFence", {"version": 2, "polygons": [], "circles": []}),
        "rallyPoints": extra.pop("rallyPoints", {"version": 2, "points": []}),
        **extra,
    }


L_ITEMS = [
    simple(22, [0, 0, 0, None, HOME.lat_deg, HOME.lon_deg, 10]),  # item 1: take-off
    simple(178, [1, 2.5, -1, 0, 0, 0, 0], frame=2),  # item 2: the speed
    waypoint(*L_DEG[0]),  # item 3
    simple(17, [0, 0, 0, None, L_DEG[1][0], L_DEG[1][1], 10]),  # item 4: a loiter
    waypoint(*L_DEG[1]),  # item 5
    {"type": "ComplexItem", "complexItemType": "survey", "version": 5},  # item 6
    waypoint(*L_DEG[2]),  # item 7
    simple(178, [1, 4, -1, 0, 0, 0, 0], frame=2),  # item 8: a later speed
    simple(20, [0, 0, 0, 0, 0, 0, 0], frame=2),  # item 9: RTL
]
FENCE = {
    "version": 2,
    "polygons": [
        {  # the inclusion fence: a 300 m square about home
            "inclusion": True,
            "version": 1,
            "polygon": [
                [HOME.lat_deg - 1.5 * DLAT, HOME.lon_deg - 1.5 * DLON],
                [HOME.lat_deg + 1.5 * DLAT, HOME.lon_deg - 1.5 * DLON],
                [HOME.lat_deg + 1.5 * DLAT, HOME.lon_deg + 1.5 * DLON],
                [HOME.lat_deg - 1.5 * DLAT, HOME.lon_deg + 1.5 * DLON],
            ],
        },
        {  # an exclusion triangle south-east of the path
            "inclusion": False,
            "version": 1,
            "polygon": [
                [HOME.lat_deg + 0.2 * DLAT, HOME.lon_deg + 0.5 * DLON],
                [HOME.lat_deg + 0.4 * DLAT, HOME.lon_deg + 0.5 * DLON],
                [HOME.lat_deg + 0.3 * DLAT, HOME.lon_deg + 0.7 * DLON],
            ],
        },
    ],
    "circles": [
        {
            "inclusion": False,
            "version": 1,
            "circle": {"center": [L_DEG[1][0] - DLAT / 2, HOME.lon_deg + DLON / 2], "radius": 8},
        },
        {
            "inclusion": True,
            "version": 1,
            "circle": {"center": [HOME.lat_deg, HOME.lon_deg], "radius": 400},
        },
    ],
}


def wpl(rows: list[list[float]]) -> str:
    """A QGC WPL 110 file; row 0 is home."""
    home = [0, 1, 0, 16, 0, 0, 0, 0, HOME.lat_deg, HOME.lon_deg, HOME.alt_m, 1]
    lines = ["QGC WPL 110"] + [
        "\t".join(f"{v:.8f}" if isinstance(v, float) else str(v) for v in row)
        for row in [home, *rows]
    ]
    return "\r\n".join(lines) + "\r\n"


def wpl_row(n: int, command: int, params: list[float], frame: int = 3) -> list[float]:
    return [n, 0, frame, command, *[float(p) for p in params], 1]


L_WPL = wpl(
    [
        wpl_row(1, 22, [0, 0, 0, 0, HOME.lat_deg, HOME.lon_deg, 10]),
        wpl_row(2, 178, [1, 2.5, -1, 0, 0, 0, 0], frame=2),
        wpl_row(3, 16, [0, 0, 0, 0, *L_DEG[0], 10]),
        wpl_row(4, 17, [0, 0, 0, 0, *L_DEG[1], 10]),
        wpl_row(5, 16, [0, 0, 0, 0, *L_DEG[1], 10]),
        wpl_row(6, 183, [9, 1500, 0, 0, 0, 0, 0], frame=2),  # DO_SET_SERVO for the survey
        wpl_row(7, 16, [0, 0, 0, 0, *L_DEG[2], 10]),
        wpl_row(8, 178, [1, 4, -1, 0, 0, 0, 0], frame=2),
        wpl_row(9, 20, [0, 0, 0, 0, 0, 0, 0], frame=2),
    ]
)

YAML = """name: from_file
reference: {{file: {file}, corner_radius_m: {corner}{extra}}}
sim: {{rate_hz: 20, duration_s: {duration}}}
"""


def write_mission(
    tmp_path: Path,
    file: str,
    content: str,
    extra: str = "",
    corner: float = 0,
    duration: float = 100,
    body: str = "",
) -> Path:
    (tmp_path / file).parent.mkdir(parents=True, exist_ok=True)
    (tmp_path / file).write_text(content, encoding="utf-8")
    m = tmp_path / "m.yaml"
    m.write_text(
        YAML.format(file=file, corner=corner, extra=extra, duration=duration) + body,
        encoding="utf-8",
    )
    return m


# -- parsing ---------------------------------------------------------------------------------
def test_a_plan_gives_its_waypoints_speed_fence_and_names_what_it_skips(tmp_path: Path) -> None:
    doc = plan_doc(L_ITEMS, geoFence=FENCE, rallyPoints={"version": 2, "points": [[1, 2, 3]]})
    (tmp_path / "l.plan").write_text(json.dumps(doc), encoding="utf-8")
    p = planfile.read(tmp_path / "l.plan")
    assert p.waypoints_deg == tuple(L_DEG)
    assert p.speed_m_s == 2.5 and p.speed_from == "item 2" and p.cruise_speed_m_s == 15
    src = str(tmp_path / "l.plan")
    assert p.notes == (
        f"{src}: item 1: MAV_CMD_NAV_TAKEOFF (22) is not flown: skipped",
        f"{src}: item 4: MAV_CMD_NAV_LOITER_UNLIM (17) is not flown: skipped",
        f"{src}: item 6: a ComplexItem (survey) is not flown: skipped",
        f"{src}: item 8: a later DO_CHANGE_SPEED (4 m/s) is not flown: the path keeps 2.5 m/s "
        "from item 2",
        f"{src}: item 9: MAV_CMD_NAV_RETURN_TO_LAUNCH (20) is not flown: skipped",
        f"{src}: rallyPoints.points[0]: a rally point is not flown: skipped",
    )
    kinds = [(f.inclusion, f.centre_deg is None) for f in p.fences]
    assert kinds == [(True, True), (False, True), (False, False), (True, False)]
    assert p.fences[2].radius_m == 8 and p.fences[3].radius_m == 400


def test_a_waypoints_file_skips_home_and_what_cannot_be_flown(tmp_path: Path) -> None:
    (tmp_path / "l.waypoints").write_text(L_WPL, encoding="utf-8")
    p = planfile.read(tmp_path / "l.waypoints")
    assert np.allclose(p.waypoints_deg, L_DEG, rtol=0, atol=1e-8)
    assert p.speed_m_s == 2.5 and p.cruise_speed_m_s is None and p.fences == ()
    named = [n.split(": ", 1)[1] for n in p.notes]
    assert named == [
        "item 1: MAV_CMD_NAV_TAKEOFF (22) is not flown: skipped",
        "item 4: MAV_CMD_NAV_LOITER_UNLIM (17) is not flown: skipped",
        "item 6: MAV_CMD_DO_SET_SERVO (183) is not flown: skipped",
        "item 8: a later DO_CHANGE_SPEED (4 m/s) is not flown: the path keeps 2.5 m/s from item 2",
        "item 9: MAV_CMD_NAV_RETURN_TO_LAUNCH (20) is not flown: skipped",
    ]


def test_a_waypoints_file_may_be_separated_by_spaces(tmp_path: Path) -> None:
    (tmp_path / "l.txt").write_text(L_WPL.replace("\t", "  "), encoding="utf-8")
    assert np.allclose(planfile.read(tmp_path / "l.txt").waypoints_deg, L_DEG, rtol=0, atol=1e-8)


# -- the mission: projection, speed, fence ---------------------------------------------------
def test_the_path_is_the_waypoints_in_ned_metres_about_sitl_home(tmp_path: Path) -> None:
    doc = plan_doc(L_ITEMS)
    m = mission.load(write_mission(tmp_path, "l.plan", json.dumps(doc)))
    r = m.reference
    assert (r.mode, r.shape, r.waypoints_deg) == ("path", "waypoints", tuple(L_DEG))
    sc = guidance.build(m)
    path = sc.path
    corners = [(0.0, 0.0), (north_m(DLAT), 0.0), (north_m(DLAT), east_m(DLON))]
    assert (path.x[0], path.y[0]) == pytest.approx(corners[0], abs=1e-9)
    assert (path.x[-1], path.y[-1]) == pytest.approx(corners[2], abs=0.005)
    i = int(np.argmin(np.hypot(path.x - corners[1][0], path.y - corners[1][1])))
    assert (path.x[i], path.y[i]) == pytest.approx(corners[1], abs=0.005)
    assert north_m(DLAT) == pytest.approx(100.08, abs=0.01)  # the hand figures themselves
    assert east_m(DLON) == pytest.approx(99.75, abs=0.01)


def test_live_the_path_and_fence_are_projected_about_the_autopilots_origin(
    tmp_path: Path,
) -> None:
    m = mission.load(
        write_mission(tmp_path, "l.plan", json.dumps(plan_doc(L_ITEMS, geoFence=FENCE)))
    )
    origin = Home(HOME.lat_deg - DLAT, HOME.lon_deg, 600.0)  # 100 m south of sitl.home
    sc = guidance.build(m, origin)
    assert (sc.path.x[0], sc.path.y[0]) == pytest.approx((north_m(DLAT), 0.0), abs=0.005)
    circle = sc.world.obstacles[2]
    assert isinstance(circle, Circle)
    centre = to_ned(origin, L_DEG[1][0] - DLAT / 2, HOME.lon_deg + DLON / 2)
    assert (circle.centre_x_m, circle.centre_y_m) == pytest.approx(centre, abs=1e-9)


def test_the_fence_becomes_obstacles(tmp_path: Path) -> None:
    doc = plan_doc(L_ITEMS, geoFence=FENCE)
    yaml_obstacle = "obstacles:\n  - circle: {centre_m: [-50, -50], radius_m: 2}\n"
    m = mission.load(write_mission(tmp_path, "l.plan", json.dumps(doc), body=yaml_obstacle))
    obs = guidance.build(m).world.obstacles
    assert [type(o) for o in obs] == [Circle, Inclusion, Polygon, Circle, Inclusion]
    assert obs[0] == Circle(-50.0, -50.0, 2.0)  # the YAML's own come first
    fence = obs[1]
    assert isinstance(fence, Inclusion)
    assert fence.vertices[0] == pytest.approx((-1.5 * north_m(DLAT), -1.5 * east_m(DLON)), abs=0.02)
    assert fence.distance(0.0, 0.0) > 140.0  # free inside, 150 m to its walls
    tri = obs[2]
    assert isinstance(tri, Polygon) and tri.contains(0.3 * north_m(DLAT), 0.55 * east_m(DLON))
    c = obs[3]
    assert isinstance(c, Circle) and c.radius_m == 8
    assert (c.centre_x_m, c.centre_y_m) == pytest.approx(
        (north_m(DLAT / 2), east_m(DLON / 2)), abs=0.005
    )
    ring = obs[4]  # the inclusion circle: 64 vertices on it, free inside
    assert isinstance(ring, Inclusion) and len(ring.vertices) == planfile.INCLUSION_CIRCLE_SIDES
    assert np.hypot(*np.array(ring.vertices).T) == pytest.approx(400.0)
    assert ring.distance(0.0, 0.0) == pytest.approx(400.0 * math.cos(math.pi / 64))


def test_the_first_do_change_speed_sets_the_speed_over_the_yamls(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    doc = plan_doc(L_ITEMS)
    with caplog.at_level(logging.WARNING, logger="vfmav.mission"):
        m = mission.load(write_mission(tmp_path, "l.plan", json.dumps(doc), ", speed_m_s: 3"))
    assert m.reference.speed_m_s == 2.5
    assert float(np.max(guidance.build(m).path.speed)) == 2.5
    said = [r.getMessage() for r in caplog.records]
    assert any("reference.speed_m_s: 3 m/s is not used" in s and "item 2" in s for s in said)
    assert sum("is not flown" in s for s in said) == 5  # one line each, once the mission is good


@pytest.mark.parametrize(
    ("extra", "cruise", "speed"),
    [(", speed_m_s: 3", 15, 3.0), ("", 15, 15.0), (", speed_m_s: 3", None, 3.0)],
    ids=["yaml_over_cruise", "cruise_alone", "yaml_alone"],
)
def test_without_do_change_speed_the_yaml_speed_then_cruise_speed(
    tmp_path: Path, extra: str, cruise: float | None, speed: float
) -> None:
    doc = plan_doc([waypoint(*p) for p in L_DEG])
    if cruise is None:
        del doc["mission"]["cruiseSpeed"]
    m = mission.load(write_mission(tmp_path, "l.plan", json.dumps(doc), extra))
    assert m.reference.speed_m_s == speed


def test_file_paths_are_relative_to_the_mission_file(tmp_path: Path) -> None:
    path = write_mission(tmp_path / "a", "plans/l.plan", json.dumps(plan_doc(L_ITEMS)))
    r = vfmav("sim", str(path.relative_to(tmp_path)), "--json", cwd=tmp_path)
    assert r.returncode == 0, r.stderr


# -- the same mission from both formats ------------------------------------------------------
def test_a_plan_and_its_waypoints_file_give_the_same_path(tmp_path: Path) -> None:
    a = guidance.build(
        mission.load(
            write_mission(tmp_path / "a", "l.plan", json.dumps(plan_doc(L_ITEMS)), corner=10)
        )
    )
    b = guidance.build(mission.load(write_mission(tmp_path / "b", "l.waypoints", L_WPL, corner=10)))
    assert np.allclose(a.path.x, b.path.x, atol=1e-6) and np.allclose(a.path.y, b.path.y, atol=1e-6)
    assert np.array_equal(a.path.speed, b.path.speed)


def test_the_shipped_plan_and_waypoints_are_the_same_mission() -> None:
    yaml = CONFIGS / "rover_plan.yaml"
    a = guidance.build(mission.load(yaml))
    b = guidance.build(mission.load(yaml, ["reference.file=plans/rover_square.waypoints"]))
    assert np.allclose(a.path.x, b.path.x, atol=1e-6) and np.allclose(a.path.y, b.path.y, atol=1e-6)
    assert a.mission.reference.speed_m_s == b.mission.reference.speed_m_s == 3.0
    (circle,) = a.world.obstacles  # the plan's exclusion circle; the .waypoints has no fence
    assert isinstance(circle, Circle) and circle.radius_m == 6
    assert (circle.centre_x_m, circle.centre_y_m) == pytest.approx((25.0, 25.0), abs=0.01)
    assert b.world.obstacles == ()


# -- the commands ----------------------------------------------------------------------------
def polyline_distance(x: float, y: float, pts: list[tuple[float, float]]) -> float:
    best = math.inf
    for (ax, ay), (bx, by) in itertools.pairwise(pts):
        ex, ey = bx - ax, by - ay
        u = min(1.0, max(0.0, ((x - ax) * ex + (y - ay) * ey) / (ex * ex + ey * ey)))
        best = min(best, math.hypot(ax + u * ex - x, ay + u * ey - y))
    return best


def test_vfmav_sim_flies_a_plan_on_its_waypoints(tmp_path: Path) -> None:
    doc = plan_doc(L_ITEMS)
    gains = "guidance: {k: 1, c: 2}\n"
    path = write_mission(tmp_path, "l.plan", json.dumps(doc), duration=100, body=gains)
    r = vfmav("sim", str(path), "--out", str(tmp_path / "out"), "--json")
    assert r.returncode == 0, r.stderr
    m = json.loads(r.stdout)
    assert m["on_track"] is True and m["max_cross_track_m"] < 1.0
    assert "item 4: MAV_CMD_NAV_LOITER_UNLIM (17) is not flown: skipped" in r.stderr
    corners = [to_ned(HOME, *p) for p in L_DEG]
    with (tmp_path / "out" / "from_file_vf.csv").open() as f:
        refs = [(float(row["ref_x_m"]), float(row["ref_y_m"])) for row in csv.DictReader(f)]
    # on the legs, to the CSV's six digits
    assert max(polyline_distance(x, y, corners) for x, y in refs) < 1e-3
    assert refs[-1] == pytest.approx(corners[-1], abs=0.5)  # and to the end


@pytest.mark.e2e
def test_vfmav_demo_flies_the_shipped_plan_on_track() -> None:
    r = vfmav("demo", str(CONFIGS / "rover_plan.yaml"), "--lockstep", "--json")
    assert r.returncode == 0, r.stderr[-2000:]
    m = json.loads(r.stdout)
    assert m["on_track"] is True and m["not_following"] == [] and m["collisions"] == 0
    # the fence is known where the service projected the path: the circle 19 m off it
    assert m["min_obstacle_clearance_m"] == pytest.approx(19.0, abs=0.5)
    assert "waypoints projected about the autopilot's origin" in r.stderr


@pytest.mark.e2e
def test_vfmav_run_takes_a_waypoints_file(tmp_path: Path) -> None:
    rows = [wpl_row(1, 16, [0, 0, 0, 0, *p, 0]) for p in L_DEG[:2]]
    path = write_mission(tmp_path, "l.waypoints", wpl(rows), ", speed_m_s: 10", duration=12)
    with sitl("--mission", str(path), "--speedup", "4") as s:
        r = cli("run", str(path), "--connect", s.tcp(), "--set-mode", "--arm")
    assert r.returncode == 0, r.stderr[-2000:]
    assert "waypoints projected about the autopilot's origin" in r.stderr
