"""References: eq. 2 integration, path builders, and the closest-point query."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest

from vfmav.expr import parse
from vfmav.reference import Path, Pose2D, Segment, Trajectory, circle_path, waypoint_path


def test_trajectory_circle_matches_closed_form() -> None:
    # omega_r = -0.1 at 20 m/s from (0, 0) heading east: a left turn of radius 200
    traj = Trajectory(Pose2D(0.0, 0.0, math.pi / 2), [Segment(60.0, 20.0, parse("-0.1"))])
    for t in (0.0, 7.3, 31.4, 59.9):
        p = traj.sample(t)
        # centre at 200 m north; x = 200 (1 - cos(0.1 t)), y = 200 sin(0.1 t)
        assert p.x_m == pytest.approx(200.0 * (1 - math.cos(0.1 * t)), abs=1e-4)
        assert p.y_m == pytest.approx(200.0 * math.sin(0.1 * t), abs=1e-4)
        assert p.yaw_rate_rad_s == pytest.approx(-0.1)
    assert traj.sample(100.0).speed_m_s == 0.0  # at rest past its end


def test_trajectory_segments_join_continuously_with_a_rate_step() -> None:
    traj = Trajectory(
        Pose2D(0.0, 0.0, 0.0), [Segment(10.0, 5.0, parse("0")), Segment(10.0, 5.0, parse("0.2"))]
    )
    assert traj.sample(10.0 - 1e-9).yaw_rate_rad_s == pytest.approx(0.0, abs=1e-4)
    assert traj.sample(10.0).yaw_rate_rad_s == pytest.approx(0.2)
    assert traj.sample(10.0).x_m == pytest.approx(50.0)


def test_circle_path_geometry_and_sign() -> None:
    path = circle_path((0.0, 0.0), 50.0, 5.0, clockwise=True, spacing_m=0.5)
    assert path.length_m == pytest.approx(2 * math.pi * 50.0, rel=1e-3)
    assert np.allclose(path.curvature, 1 / 50.0)  # clockwise from above = right turn
    m = path.closest_brute(60.0, 0.0)  # 10 m outside, due north of the centre
    assert m.distance_m == pytest.approx(10.0, abs=1e-3)
    assert m.heading_rad == pytest.approx(math.pi / 2, abs=1e-2)  # heading east there
    assert m.cross_track_m < 0  # outside a right turn = to the left of the path


def test_waypoint_corners_are_arcs_of_the_given_radius() -> None:
    path = waypoint_path([(0, 0), (100, 0), (100, 100)], 20.0, 5.0, spacing_m=0.25)
    assert path.curvature.max() == pytest.approx(1 / 20.0)  # north then east: a right turn
    # the arc cuts the corner: the corner point is r (sqrt 2 - 1) from the path
    assert path.closest_brute(100.0, 0.0).distance_m == pytest.approx(
        20 * (math.sqrt(2) - 1), abs=0.02
    )
    assert path.length_m == pytest.approx(80 + 80 + math.pi / 2 * 20, abs=0.05)
    with pytest.raises(ValueError, match="does not fit"):
        waypoint_path([(0, 0), (10, 0), (10, 10)], 50.0, 5.0)
    with pytest.raises(ValueError, match="coincide"):
        waypoint_path([(0, 0), (0, 0), (10, 10)], 1.0, 5.0)


def figure_eight() -> Path:
    """A lemniscate: it crosses itself at the origin."""
    a = np.linspace(0, 2 * math.pi, 4001)
    x = 100 * np.sin(a)
    y = 100 * np.sin(a) * np.cos(a)
    h = np.arctan2(np.gradient(y), np.gradient(x))
    return Path(x, y, h, np.zeros_like(x), np.full_like(x, 5.0))


def test_windowed_query_agrees_with_brute_force_along_the_way() -> None:
    path = figure_eight()
    cursor = path.cursor()
    rng = np.random.default_rng(3)
    # walk along the path with small offsets (away from the crossing)
    for i in range(0, 4000, 7):
        if min(abs(i - 2000), i, 4000 - i) < 200:
            cursor.closest(float(path.x[i]), float(path.y[i]))
            continue
        px = float(path.x[i] + rng.normal(0, 1.0))
        py = float(path.y[i] + rng.normal(0, 1.0))
        w = cursor.closest(px, py)
        b = path.closest_brute(px, py)
        assert w.distance_m == pytest.approx(b.distance_m, abs=1e-9)


def test_windowed_query_never_jumps_to_the_far_branch_at_a_crossing() -> None:
    path = figure_eight()
    cursor = path.cursor()
    # travel the first lobe up to the crossing at the origin and past it
    indices = list(range(1500, 2600, 5))
    seen = []
    for i in indices:
        m = cursor.closest(float(path.x[i]), float(path.y[i]))
        seen.append(m.index)
    # the matched index moves steadily forward along the same branch
    assert all(b >= a for a, b in itertools.pairwise(seen))
    assert abs(seen[-1] - 2595) <= 2
    # at the crossing itself brute force may pick either branch; the cursor stays on its own
    cursor2 = path.cursor()
    cursor2.closest(float(path.x[1900]), float(path.y[1900]))
    at_cross = cursor2.closest(0.0, 0.0)
    assert abs(at_cross.index - 2000) <= 3


def test_cursor_follows_a_closed_path_across_its_seam() -> None:
    path = circle_path((0.0, 0.0), 50.0, 5.0)
    cursor = path.cursor()
    n = path.n_segments
    for k in range(0, 2 * n, 3):
        j = k % n
        m = cursor.closest(float(path.x[j]) * 1.02, float(path.y[j]) * 1.02)
        assert m.distance_m == pytest.approx(1.0, abs=0.01)
