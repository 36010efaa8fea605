"""Inclusion fences in the world model, and the SITL's proximity sensor searching them as
ArduPilot's AP_Proximity_SITL does (values computed by hand)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from vfmav import mission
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
