"""Other vehicles and moving obstacles: the velocity-aware repulsion, the tracker, fleet files
and the fleet offline (the SITL fleet and ``vfmav fleet-demo`` are in test_fleet_demo.py)."""

from __future__ import annotations

import logging
import math
from pathlib import Path

import pytest
from conftest import config, vfmav

from vfmav import fleet, fleetsim
from vfmav.geo import Home, from_ned
from vfmav.mavlink import codec as mc
from vfmav.mavlink.telemetry import Telemetry
from vfmav.mission import MissionError
from vfmav.tracker import ObstacleTracker
from vfmav.traffic import FLIP_HOLD_S, Track, TrafficParams, TrafficSides, repulsion
from vfmav.world import Circle, Polygon, Scanner, World

P = TrafficParams(k_o=6.0, d_saf_m=3.0, horizon_s=6.0, range_m=50.0)


def _lateral(f: object, heading: float) -> float:
    """The force's part to the right of ``heading``."""
    return -f.north * math.sin(heading) + f.east * math.cos(heading)  # type: ignore[attr-defined]


def test_head_on_both_keep_right() -> None:
    # A at the origin going north at 5 m/s, B 40 m ahead coming south at 5 m/s
    a = repulsion(0.0, 0.0, 0.0, 5.0, 0.0, 0.0, [Track("vehicle 2", 0.0, 40.0, 0.0, -5.0, 0.0)], P)
    b = repulsion(
        0.0, 40.0, 0.0, -5.0, 0.0, math.pi, [Track("vehicle 1", 0.0, 0.0, 0.0, 5.0, 0.0)], P
    )
    assert a.any and b.any
    assert _lateral(a, 0.0) > 0.0 and _lateral(b, math.pi) > 0.0  # each to its own right
    assert a.north == pytest.approx(0.0) and b.north == pytest.approx(0.0)  # a miss dead ahead
    assert a.closest_m == pytest.approx(0.0, abs=1e-9) and a.t_closest_s == pytest.approx(4.0)


def test_one_that_will_be_ahead_at_the_closest_slows_the_vehicle_and_passes_it_behind() -> None:
    # B crosses from the right to the left, 20 m ahead, and gets there 0.5 s before A would
    b = Track("vehicle 2", 0.0, 20.0, 17.5, 0.0, -5.0)
    f = repulsion(0.0, 0.0, 0.0, 5.0, 0.0, 0.0, [b], P)
    assert f.north < 0.0  # slowed
    assert _lateral(f, 0.0) > 0.0  # toward where B comes from: behind it


def test_a_conflict_far_ahead_in_time_pushes_less_than_one_about_to_happen() -> None:
    near = repulsion(0.0, 0.0, 0.0, 5.0, 0.0, 0.0, [Track("v", 0.0, 10.0, 0.0, -5.0, 0.0)], P)
    far = repulsion(0.0, 0.0, 0.0, 5.0, 0.0, 0.0, [Track("v", 0.0, 50.0, 0.0, -5.0, 0.0)], P)
    assert math.hypot(near.north, near.east) > 3.0 * math.hypot(far.north, far.east) > 0.0


def test_no_force_from_traffic_that_will_miss_or_moves_away() -> None:
    # parallel, 10 m to the side, same speed: never closer than 10 m > 2 d_saf
    beside = Track("v", 0.0, 0.0, 10.0, 5.0, 0.0)
    assert not repulsion(0.0, 0.0, 0.0, 5.0, 0.0, 0.0, [beside], P).any
    # behind and going away, 5 m off (> d_saf): nothing
    away = Track("v", 0.0, -5.0, 0.0, -5.0, 0.0)
    assert not repulsion(0.0, 0.0, 0.0, 5.0, 0.0, 0.0, [away], P).any
    # beyond range_m: ignored, not even the nearest
    far = repulsion(0.0, 0.0, 0.0, 5.0, 0.0, 0.0, [Track("v", 0.0, 80.0, 0.0, -5.0, 0.0)], P)
    assert not far.any and far.nearest_m == math.inf


def test_a_vehicle_standing_still_gets_the_static_form_and_is_passed_on_its_free_side() -> None:
    # parked 20 m ahead, 1 m to the right of the path: closest approach 1 m < 2 d_saf
    f = repulsion(0.0, 0.0, 0.0, 5.0, 0.0, 0.0, [Track("v", 0.0, 20.0, 1.0, 0.0, 0.0)], P)
    assert _lateral(f, 0.0) < 0.0  # pass it on the left, away from it


def test_the_side_of_a_track_is_kept_while_the_miss_leans_the_other_way() -> None:
    sides = TrafficSides()
    track = Track("v", 0.0, 30.0, 0.0, -5.0, 0.0)  # dead ahead: right
    first = repulsion(0.0, 0.0, 0.0, 5.0, 0.0, 0.0, [track], P, sides)
    assert _lateral(first, 0.0) > 0.0
    # a little later the miss leans slightly to the left of the vehicle (other to the right):
    # the paper-like rule alone would flip to the left; the kept side does not
    drifted = Track("v", 0.1, 29.0, 1.0, -5.0, 0.0)
    again = repulsion(0.1, 0.5, 0.0, 5.0, 0.0, 0.0, [drifted], P, sides)
    assert _lateral(again, 0.0) > 0.0
    fresh = repulsion(0.1, 0.5, 0.0, 5.0, 0.0, 0.0, [drifted], P, TrafficSides())
    assert _lateral(fresh, 0.0) < 0.0
    # once the other clearly goes to the kept side (2 m > d_saf / 2), the side gives way
    gone = Track("v", 0.2, 28.0, 2.5, -5.0, 0.0)
    flipped = repulsion(0.2, 1.0, 0.0, 5.0, 0.0, 0.0, [gone], P, sides)
    assert _lateral(flipped, 0.0) < 0.0


def test_a_sensed_obstacle_keeps_its_side_through_a_brief_lean_the_other_way() -> None:
    # a tracked obstacle's velocity (from scans) swings the predicted miss for a moment: the
    # side is given up only when the miss leans clearly the other way for FLIP_HOLD_S; a
    # vehicle heard by radio gives way at once (the test above)
    sides = TrafficSides()
    ahead = Track("obstacle 1", 0.0, 30.0, 0.0, -5.0, 0.0)
    assert _lateral(repulsion(0.0, 0.0, 0.0, 5.0, 0.0, 0.0, [ahead], P, sides), 0.0) > 0.0
    t = 0.1
    while t < FLIP_HOLD_S:  # clearly the other way, but not yet for long enough
        gone = Track("obstacle 1", t, 30.0 - 5.0 * t, 2.5, -5.0, 0.0)
        f = repulsion(t, 5.0 * t, 0.0, 5.0, 0.0, 0.0, [gone], P, sides)
        assert _lateral(f, 0.0) > 0.0, t
        t += 0.1
    t += 0.1
    gone = Track("obstacle 1", t, 30.0 - 5.0 * t, 2.5, -5.0, 0.0)
    assert _lateral(repulsion(t, 5.0 * t, 0.0, 5.0, 0.0, 0.0, [gone], P, sides), 0.0) < 0.0
    # a lean that breaks off starts the count again
    sides = TrafficSides()
    repulsion(0.0, 0.0, 0.0, 5.0, 0.0, 0.0, [ahead], P, sides)
    for n in range(1, 20):
        t = 0.1 * n
        lat = 2.5 if n % 4 else 0.0  # three steps the other way, then one dead ahead
        track = Track("obstacle 1", t, 30.0 - 5.0 * t, lat, -5.0, 0.0)
        assert _lateral(repulsion(t, 5.0 * t, 0.0, 5.0, 0.0, 0.0, [track], P, sides), 0.0) > 0


def _scan_track(
    world_at: object, steps: int, dt: float, beams: int = 181, every: int = 1
) -> list[Track]:
    """The observer drives north at 5 m/s; a scan of ``beams`` over the front half-plane
    every ``every`` steps (taken once: between scans the tracker predicts)."""
    tracker = ObstacleTracker()
    scanner = Scanner(math.pi, beams, 40.0)
    out: list[Track] = []
    for n in range(steps):
        t = n * dt
        world = world_at(t)  # type: ignore[operator]
        x = 5.0 * t
        if n % every:
            out = tracker.tracks(t)
            continue
        pts = scanner.points(world, x, 0.0, 0.0)
        out = tracker.update(t, x, 0.0, 0.0, pts)
    if tracker.blobs and every > 1:  # one sample a scan, none for the poses between
        blob = tracker.blobs[0]
        assert len(blob.seen) <= math.ceil(tracker.p.window_s / (every * dt)) + 1
    return out


# the built-in SITL's OBSTACLE_DISTANCE: 72 bins of 2.5 degrees, at 10 Hz against 40 Hz poses
SCANS = [(181, 1), (73, 1), (73, 4)]


@pytest.mark.parametrize(("beams", "every"), SCANS, ids=["fine", "coarse", "coarse_10hz"])
def test_the_tracker_finds_a_moving_body_its_velocity_and_size(beams: int, every: int) -> None:
    # a 2 m body 36 m away: a 2.5-degree scan puts its points 1.3-1.6 m apart (more than
    # TrackerParams.gap_m): still one body
    mover = Circle(30.0, 20.0, 2.0, 0.0, -2.0)
    tracks = _scan_track(lambda t: World((mover.at(t),)), 50, 0.04, beams, every)
    assert len(tracks) == 1
    tr = tracks[0]
    assert tr.vn_m_s == pytest.approx(0.0, abs=0.4) and tr.ve_m_s == pytest.approx(-2.0, abs=0.4)
    assert tr.radius_m == pytest.approx(2.0, abs=0.6)
    truth = mover.at(tr.t_s)
    assert math.hypot(tr.x_m - truth.centre_x_m, tr.y_m - truth.centre_y_m) < 0.8


@pytest.mark.parametrize(("beams", "every"), SCANS, ids=["fine", "coarse", "coarse_10hz"])
def test_the_tracker_reports_no_post_and_no_wall_as_moving(beams: int, every: int) -> None:
    post = World((Circle(30.0, 6.0, 1.0),))
    assert _scan_track(lambda t: post, 75, 0.04, beams, every) == []
    wall = World((Polygon(((40.0, -30.0), (41.0, -30.0), (41.0, 30.0), (40.0, 30.0))),))
    assert _scan_track(lambda t: wall, 75, 0.04, beams, every) == []
    side_wall = World((Polygon(((0.0, 8.0), (200.0, 8.0), (200.0, 9.0), (0.0, 9.0))),))
    assert _scan_track(lambda t: side_wall, 75, 0.04, beams, every) == []


def test_telemetry_turns_another_vehicles_global_position_int_into_a_track() -> None:
    home = Home(-35.363261, 149.165230, 584.0)
    ours = mc.Codec(1, 1)
    theirs = mc.Codec(2, 1)
    tel = Telemetry()
    feed = mc.Codec(0, 0)
    frames = [
        ours.encode(
            ours.mav.heartbeat_encode(
                mc.mav.MAV_TYPE_GROUND_ROVER, mc.mav.MAV_AUTOPILOT_ARDUPILOTMEGA, 0, 0, 0
            )
        ),
        ours.encode(
            ours.mav.gps_global_origin_encode(
                mc.deg_e7(home.lat_deg), mc.deg_e7(home.lon_deg), 584000, 0
            )
        ),
    ]
    lat, lon = from_ned(home, 30.0, -12.0)
    frames.append(
        theirs.encode(
            theirs.mav.global_position_int_encode(
                1000, mc.deg_e7(lat), mc.deg_e7(lon), 584000, 0, 250, -130, 0, 9000
            )
        )
    )
    for frame in frames:
        for msg in feed.feed(frame):
            tel.accept(msg)
    tracks = tel.traffic(0.0, 2.0)
    assert len(tracks) == 1 and tracks[0].key == "vehicle 2"
    assert tracks[0].x_m == pytest.approx(30.0, abs=0.05)
    assert tracks[0].y_m == pytest.approx(-12.0, abs=0.05)
    assert (tracks[0].vn_m_s, tracks[0].ve_m_s) == (2.5, -1.3)
    assert tel.counters.foreign == {}  # traffic, not a stranger's telemetry
    assert tel.traffic(5.0, 2.0) == []  # not heard for longer than the time-out


def test_on_a_shared_link_another_vehicles_telemetry_is_said_once_not_warned_about(
    caplog: pytest.LogCaptureFixture,
) -> None:
    # one radio for the fleet: vehicle 2's heartbeat, then its ATTITUDE and its companion's
    # TIMESYNC, before any of its positions was heard; and a stranger that is no vehicle
    ours, theirs, companion = mc.Codec(1, 1), mc.Codec(2, 1), mc.Codec(2, 191)
    stranger = mc.Codec(7, 1)
    rover = (mc.mav.MAV_TYPE_GROUND_ROVER, mc.mav.MAV_AUTOPILOT_ARDUPILOTMEGA, 0, 0, 0)
    frames = [
        ours.encode(ours.mav.heartbeat_encode(*rover)),
        theirs.encode(theirs.mav.heartbeat_encode(*rover)),
        *[theirs.encode(theirs.mav.attitude_encode(n, 0, 0, 0.3, 0, 0, 0)) for n in range(12)],
        companion.encode(companion.mav.timesync_encode(0, 5)),
        stranger.encode(stranger.mav.attitude_encode(1, 0, 0, 0.3, 0, 0, 0)),
    ]
    tel, feed = Telemetry(target_system=1), mc.Codec(0, 0)
    with caplog.at_level(logging.INFO, logger="vfmav.mavlink.telemetry"):
        for frame in frames:
            for msg in feed.feed(frame):
                tel.accept(msg)
    lines = [(r.levelno, r.getMessage()) for r in caplog.records]
    said = [text for level, text in lines if "another vehicle" in text]
    assert said == [
        "system 2, another vehicle, is on this link too (a shared link): only its "
        "GLOBAL_POSITION_INT is read"
    ]
    warned = [text for level, text in lines if level >= logging.WARNING]
    assert warned == ["ignoring ATTITUDE from system 7/1 (not the autopilot 1/1)"]
    assert tel.counters.foreign["2/1"] == 12 and tel.counters.foreign["2/191"] == 1


@pytest.mark.parametrize("name", ["fleet_crossing", "fleet_head_on", "fleet_obstacle"])
def test_the_fleet_offline_keeps_d_saf_and_gets_back_to_its_references(name: str) -> None:
    f = fleet.load(config(name))
    r = fleetsim.run(f)
    d_saf = f.vehicles[0].mission.avoidance.d_saf_m
    assert r.collisions == 0
    for v in r.vehicles:
        m = v.metrics
        assert m["conflict_end_s"] is not None  # there was a conflict, and it was resolved
        assert m["back_after_s"] is not None and m["back_after_s"] <= 10.0
        assert m["on_track"] and m["blocked_at_s"] is None
        if m["min_obstacle_clearance_m"] is not None:
            assert m["min_obstacle_clearance_m"] >= d_saf
    if len(r.vehicles) > 1:
        assert r.min_separation_m >= d_saf


@pytest.mark.parametrize("name", ["fleet_crossing", "fleet_head_on", "fleet_obstacle"])
def test_without_the_force_the_fleet_collides(name: str) -> None:
    r = fleetsim.run(fleet.load(config(name), ["avoidance.vehicles.enabled=false"]))
    assert r.collisions >= 1


def test_vfmav_sim_takes_a_fleet_file_and_says_a_collision_in_its_exit_status(
    tmp_path: Path,
) -> None:
    ok = vfmav("sim", str(config("fleet_head_on")), "--json", "--out", str(tmp_path))
    assert ok.returncode == 0, ok.stderr
    assert (tmp_path / "fleet_head_on_northbound_vf.csv").exists()
    bad = vfmav(
        "sim", str(config("fleet_head_on")), "--set", "avoidance.vehicles.enabled=false", "--json"
    )
    assert bad.returncode == 4
    assert "COLLISION" in bad.stderr and "Traceback" not in bad.stderr


FLEET_OK = """
vehicles:
  - name: a
    mission:
      reference: {mode: path, shape: waypoints, speed_m_s: 5, waypoints_m: [[0, 0], [50, 0]]}
  - name: b
    mission:
      reference: {mode: path, shape: waypoints, speed_m_s: 5, waypoints_m: [[50, 0], [0, 0]]}
"""


@pytest.mark.parametrize(
    ("text", "where", "what"),
    [
        ("colour: red\n" + FLEET_OK, "colour", "unknown key"),
        ("endpoint: many\n" + FLEET_OK, "endpoint", "must be one of each, one"),
        ("body_radius_m: -1\n" + FLEET_OK, "body_radius_m", "> 0"),
        ("vehicles: []\n", "vehicles", "at least one vehicle"),
        (FLEET_OK.replace("name: b", "name: a"), "vehicles[1].name", "already a vehicle's name"),
        (FLEET_OK.replace("name: b", "name: b\n    sysid: 1"), "vehicles[1].sysid", "already"),
        (FLEET_OK.replace("name: b", "name: b\n    sysid: 300"), "vehicles[1].sysid", "1..255"),
        (
            FLEET_OK.replace("speed_m_s: 5, waypoints_m: [[50", "speed_m_s: -5, waypoints_m: [[50"),
            "vehicles[1].mission.reference.speed_m_s",
            ">= 0",
        ),
        (
            FLEET_OK.replace("name: b", "name: b\n    wheels: 4"),
            "vehicles[1].wheels",
            "unknown key",
        ),
        ("vehicles:\n  - {name: a, mission: nowhere.yaml}\n", "", "nowhere.yaml: cannot read"),
    ],
)
def test_bad_fleet_files_are_one_line_naming_the_field(
    tmp_path: Path, text: str, where: str, what: str
) -> None:
    path = tmp_path / "f.yaml"
    path.write_text(text)
    with pytest.raises(MissionError) as info:
        fleet.load(path)
    assert info.value.where.startswith(where) or where in str(info.value)
    assert what in str(info.value) and "\n" not in str(info.value)
    r = vfmav("sim", str(path))
    assert r.returncode == 2 and r.stderr.count("\n") == 1 and "Traceback" not in r.stderr


def test_a_mission_file_of_a_vehicle_is_read_relative_to_the_fleet_file(tmp_path: Path) -> None:
    (tmp_path / "a.yaml").write_text(
        "reference: {mode: path, shape: waypoints, speed_m_s: 3, waypoints_m: [[0, 0], [9, 0]]}\n"
    )
    (tmp_path / "f.yaml").write_text("vehicles:\n  - {name: a, mission: a.yaml}\n")
    f = fleet.load(tmp_path / "f.yaml", ["avoidance.d_saf_m=4", "duration_s=12"])
    assert f.vehicles[0].mission.reference.speed_m_s == 3
    assert f.vehicles[0].mission.avoidance.d_saf_m == 4  # a mission key: every vehicle's
    assert f.duration_s == 12 and f.vehicles[0].mission.sim.duration_s == 12  # the fleet's
    (tmp_path / "a.yaml").write_text("reference: {speed_m_s: fast}\n")
    with pytest.raises(MissionError, match=r"a.yaml: reference.speed_m_s: .*f.yaml: vehicles\[0\]"):
        fleet.load(tmp_path / "f.yaml")
