"""Inclusion fences in the world model, and the SITL's proximity sensor searching them as
ArduPilot's AP_Proximity_SITL does (values computed by hand)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from sitl import sensors
from sitl.autopilot import Autopilot, config_from
from vfmav import mission
from vfmav.mavlink import codec as mc
from vfmav.world import Circle, Inclusion, Polygon, Scanner, World, obstacles_from

BOX = ((-10.0, -10.0), (80.0, -10.0), (80.0, 10.0), (-10.0, 10.0))
"""An inclusion rectangle: north -10..80 m, east -10..10 m."""


def fence() -> Inclusion:
    return Inclusion(Polygon(BOX))


def cast(ob: Circle | Polygon | Inclusion, x: float, y: float, *deg: float) -> list[float]:
    a = np.radians(np.array(deg, float))
    return ob.ray_cast(x, y, np.cos(a), np.sin(a)).tolist()


def test_a_ray_from_inside_reaches_the_fence() -> None:
    # north: the far wall at 80 m; east and south: 10 m; 45 degrees: the east wall at
    # north 10, 10 * sqrt(2) away; west of south-west, from (70, 5): the east wall is 5 m
    # behind, the west wall 15 m away across
    north, east, south, diag = cast(fence(), 0.0, 0.0, 0.0, 90.0, 180.0, 45.0)
    assert north == pytest.approx(80.0)
    assert east == pytest.approx(10.0)
    assert south == pytest.approx(10.0)
    assert diag == pytest.approx(10.0 * math.sqrt(2.0))
    assert cast(fence(), 70.0, 5.0, 270.0) == pytest.approx([15.0])


def test_a_ray_from_outside_is_in_taken_space_already() -> None:
    assert cast(fence(), 85.0, 0.0, 0.0, 180.0, 90.0) == [0.0, 0.0, 0.0]


def test_signed_distance_is_positive_inside_negative_outside() -> None:
    f = fence()
    assert f.distance(0.0, 0.0) == pytest.approx(10.0)  # the side walls
    assert f.distance(75.0, 0.0) == pytest.approx(5.0)  # the far wall
    assert f.distance(80.0, 0.0) == pytest.approx(0.0)
    assert f.distance(85.0, 0.0) == pytest.approx(-5.0)
    assert f.distance(85.0, 15.0) == pytest.approx(-math.hypot(5.0, 5.0))  # off the corner
    # an exclusion polygon with the same vertices is the opposite
    assert Polygon(BOX).distance(0.0, 0.0) == pytest.approx(-10.0)


def test_world_clearance_and_ray_cast_with_a_fence_and_a_circle() -> None:
    w = World((fence(), Circle(70.0, 1.5, 5.0)))
    # beside the circle: 5.5 m from its centre, 0.5 m from its edge; the west wall 6 m off
    assert w.clearance(70.0, -4.0) == pytest.approx(0.5)
    assert w.clearance(40.0, 0.0) == pytest.approx(10.0)  # only the side walls near
    assert w.clearance(81.0, 0.0) == pytest.approx(-1.0)  # through the wall
    angles = np.radians([0.0, 90.0, -90.0])
    # north along y = 0 the circle comes first: 70 - sqrt(5^2 - 1.5^2)
    got = w.ray_cast(0.0, 0.0, angles, 200.0)
    assert got.tolist() == pytest.approx([70.0 - math.sqrt(25.0 - 2.25), 10.0, 10.0])
    # beyond the range: nothing
    assert w.ray_cast(0.0, 0.0, angles, 9.0).tolist() == [math.inf] * 3


def test_the_scanner_sees_the_fence() -> None:
    w = World((fence(),))
    pts = Scanner(fov_rad=math.pi, beams=3, range_m=20.0).points(w, 0.0, 0.0, 0.0)
    # left and right beams see the side walls at 10 m; the nose beam sees nothing in 20 m
    assert [(round(r, 6), round(b, 6)) for r, b in pts] == [
        (10.0, round(-math.pi / 2, 6)),
        (10.0, round(math.pi / 2, 6)),
    ]


def test_a_mission_names_its_fence(tmp_path: object) -> None:
    m = mission.from_dict(
        {
            "reference": {"segments": [{"duration_s": 1, "speed_m_s": 3}]},
            "obstacles": [
                {"inclusion": {"vertices_m": [list(v) for v in BOX]}},
                {"circle": {"centre_m": [70, 1.5], "radius_m": 5}},
                {"polygon": {"vertices_m": [[40, 5], [45, 5], [45, 8]]}},
            ],
        }
    )
    obs = obstacles_from(m.obstacles)
    assert obs[0] == fence()
    assert obs[1] == Circle(70.0, 1.5, 5.0)
    assert obs[2] == Polygon(((40.0, 5.0), (45.0, 5.0), (45.0, 8.0)))


# -- the SITL's proximity sensor: AP_Proximity_SITL's bisection ----------------------------
def open_field(wall_north_m: float) -> Inclusion:
    """An inclusion fence whose north wall is at ``wall_north_m``, the others 500 m away."""
    return Inclusion(
        Polygon(((-500.0, -500.0), (wall_north_m, -500.0), (wall_north_m, 500.0), (-500.0, 500.0)))
    )


def test_the_search_misses_a_circle_its_midpoints_straddle() -> None:
    # GIVEN a 5 m circle on the ray, 25-35 m ahead, and the fence 160 m ahead. The midpoints
    # by hand: 100 free, 150 free, 175 out, 162.5 out, 156.25 free, 159.375 free,
    # 160.9375 out, 160.15625 out, 159.765625 free, 159.9609375 free, 160.05859375 out;
    # the bracket is then 0.098 m wide: no midpoint ever fell in 25-35 m
    w = World((open_field(160.0), Circle(30.0, 0.0, 5.0)))
    assert sensors.fence_search(w, 0.0, 0.0, 0.0) == 159.9609375
    # (what a ray cast sees: the circle)
    assert w.ray_cast(0.0, 0.0, np.zeros(1), 200.0)[0] == pytest.approx(25.0)


def test_the_search_finds_a_circle_a_midpoint_falls_in() -> None:
    # GIVEN a 5 m circle 91-101 m ahead: the first midpoint (100 m) is in it, then 50 free,
    # 75 free, 87.5 free, 93.75 in, 90.625 free, 92.1875 in, 91.40625 in, 91.015625 in,
    # 90.8203125 free, 90.91796875 free: its near edge, 0.08 m short
    w = World((open_field(120.0), Circle(96.0, 0.0, 5.0)))
    assert sensors.fence_search(w, 0.0, 0.0, 0.0) == 90.91796875


def test_the_issue_layout_the_wall_hides_the_circle_then_shows_it() -> None:
    # GIVEN the measured layout: the circle 1.5 m right of the path at 70 m, the wall at 80 m
    w = World((fence(), Circle(70.0, 1.5, 5.0)))
    # AT the start: 100 out, 50 free (on the path at 50 m), 75 free (5.22 m from the
    # centre), 87.5 out, 81.25 out, 78.125 free, 79.6875 free, 80.46875 out, 80.078125 out,
    # 79.8828125 free, 79.98046875 free: the wall, the circle missed
    assert sensors.fence_search(w, 0.0, 0.0, 0.0) == 79.98046875
    # FROM 20 m up the path: 100 out, 50 in the circle, 25 free, 37.5 free, 43.75 free,
    # 46.875 in, 45.3125 in, 44.53125 free, 44.921875 free, 45.1171875 free,
    # 45.21484375 free (5.015 m from the centre): the circle's edge at 45.23 m
    assert sensors.fence_search(w, 20.0, 0.0, 0.0) == 45.21484375
    # beyond the wall, a ray pointing away reads 0 (every midpoint is out); one pointing
    # back (100 out, 50 in, 75 in, 87.5 in, ...) reads where the fence ends behind, not 0
    assert sensors.fence_search(w, 85.0, 0.0, 0.0) == 0.0
    assert sensors.fence_search(w, 85.0, 0.0, math.pi) == pytest.approx(95.0, abs=0.1)


def test_nothing_found_reads_199_9_m_and_the_sectors_follow_the_nose() -> None:
    w = World((open_field(300.0),))
    # nothing within 200 m: the bracket's near end, 200 - 200 / 2^11
    assert sensors.fence_search(w, 0.0, 0.0, 0.0) == 200.0 - 200.0 / 2**11
    # facing east (heading 90 degrees) 100 m from the north wall: sector 6 (left) looks north
    w = World((open_field(100.0),))
    got = sensors.proximity_sectors(w, 0.0, 0.0, math.pi / 2)
    assert got[6] == pytest.approx(100.0, abs=0.1)
    assert got[6] is not None and got[6] <= 100.0
    assert sensors.proximity_cm(got[6]) == int(got[6] * 100.0)
    assert sensors.proximity_cm(None) == 20000


def test_without_a_fence_the_sectors_keep_the_nearest_hit() -> None:
    # no inclusion fence (where the real SITL sensor has no data): the nearest hit in the
    # sector, as ArduPilot reports a 360-degree lidar
    w = World((Circle(30.0, 0.0, 5.0),))
    got = sensors.proximity_sectors(w, 0.0, 0.0, 0.0)
    assert got[0] == pytest.approx(25.0, abs=0.01)  # the cone's rays are 1 degree apart
    assert got[4] is None


def test_the_sitl_sends_the_fence_search_as_ardupilot_does() -> None:
    # GIVEN the measured layout in the built-in SITL with sitl.proximity: ardupilot
    m = mission.from_dict(
        {
            "reference": {"segments": [{"duration_s": 1, "speed_m_s": 3}]},
            "obstacles": [
                {"inclusion": {"vertices_m": [list(v) for v in BOX]}},
                {"circle": {"centre_m": [70, 1.5], "radius_m": 5}},
            ],
            "sitl": {"proximity": "ardupilot"},
        }
    )
    ap = Autopilot(config_from(m), mc.Codec(1, mc.MAV_COMP_ID_AUTOPILOT1))
    sent = ap._proximity()
    # THEN ids 10-17 at orientations 0-7, 0-200 m, then the upward one
    assert [(s.id, s.orientation) for s in sent[:8]] == [(10 + i, i) for i in range(8)]
    assert all((s.min_distance, s.max_distance) == (0, 20000) for s in sent)
    assert (sent[8].id, sent[8].orientation) == (19, 24)
    # AND the nose reads the wall, the circle missed (79.98 m truncated to cm), the right
    # (sector 2) and the left (6) the side walls 10 m off
    assert sent[0].current_distance == 7998
    assert abs(sent[2].current_distance - 1000) <= 10
    assert abs(sent[6].current_distance - 1000) <= 10
