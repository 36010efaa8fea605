"""The paper's claims (Sec. 3.2 and 4), each checked on its own scenario."""

from __future__ import annotations

import math

import numpy as np
import pytest
from conftest import metrics, run

SQRT_K = math.sqrt(0.1)


def test_path_following_vf_stays_on_eq20_path_where_nlgl_does_not() -> None:
    # GIVEN the path of eq. 20 and a vehicle starting on it
    vf = metrics("paper_path_following")
    nlgl = metrics("paper_path_following", "guidance.nlgl.l1_m=120", law="nlgl")
    # THEN the virtual force law stays within 0.2 m while NLGL (L1 = 0.6 r) exceeds 12 m
    assert vf["max_cross_track_m"] < 0.2
    assert nlgl["max_cross_track_m"] > 12.0
    assert nlgl["max_cross_track_m"] > 50 * vf["max_cross_track_m"]


@pytest.mark.parametrize(
    ("factor", "overshoots"), [(1.0, True), (1.5, True), (2.0, False), (3.0, False)]
)
def test_line_overshoot_depends_on_damping(factor: float, overshoots: bool) -> None:
    m = metrics("paper_line", "guidance.k=0.1", f"guidance.c={factor * SQRT_K}")
    if overshoots:
        assert m["overshoot_m"] > 5.0
    else:
        assert m["overshoot_m"] < 0.5
    assert m["final_tracking_error_m"] < 0.01


def test_line_overdamped_settles_later_than_critically_damped() -> None:
    two = metrics("paper_line", f"guidance.c={2 * SQRT_K}")["settling_time_s"]
    three = metrics("paper_line", f"guidance.c={3 * SQRT_K}")["settling_time_s"]
    assert two is not None and three is not None
    assert three > two


@pytest.mark.parametrize("scenario", ["paper_line", "paper_circle", "paper_curve"])
def test_stiffer_spring_settles_sooner(scenario: str) -> None:
    times = []
    for k in (0.1, 0.2, 0.4):
        m = metrics(scenario, f"guidance.k={k}", f"guidance.c={2 * math.sqrt(k)}")
        assert m["settling_time_s"] is not None, f"k={k} never settled"
        assert m["final_tracking_error_m"] < 0.05
        times.append(m["settling_time_s"])
    assert times[0] > times[1] > times[2]


@pytest.mark.parametrize("k", [0.1, 0.2])
def test_circle_without_centripetal_force_keeps_eq15_offset(k: float) -> None:
    # GIVEN the circle (r = 200, omega_r = -0.1) with a small drag and no Fc, for long
    m = metrics(
        "paper_circle",
        f"guidance.k={k}",
        "guidance.c=0.1",
        "guidance.centripetal=false",
        "sim.duration_s=500",
    )
    omega = 0.1
    r_s = 200.0 * omega**2 / (k - omega**2)  # eq. 15
    # THEN the steady error is eq. 15's r_s within 5%
    assert m["final_tracking_error_m"] == pytest.approx(r_s, rel=0.05)


def test_circle_with_centripetal_force_has_no_steady_error() -> None:
    m = metrics("paper_circle", "guidance.c=0.1", "sim.duration_s=500")
    assert m["final_tracking_error_m"] < 0.05


def test_obstacle_is_avoided_on_the_smaller_angle_side_and_the_curve_regained() -> None:
    result = run("paper_obstacle")
    m = result.metrics
    assert m["collisions"] == 0
    assert m["min_obstacle_clearance_m"] >= 4.0
    assert m["final_tracking_error_m"] < 0.1
    log = result.log
    side = log.column("obstacle_side")
    push = log.column("obstacle_push_m")
    first = int(np.nonzero(push > 0)[0][0])
    # the side chosen when the obstacle first pushes is the one with the smaller angle of view
    scenario = result.scenario
    x, y, psi = (log.column(c)[first] for c in ("x_m", "y_m", "heading_rad"))
    pts = scenario.scanner.points(scenario.world, x, y, psi)
    bearings = [b for r, b in pts if abs(b) < math.pi / 2]
    # bearings are positive right: the right side's angle of view is max(bearing)
    right_view, left_view = max(bearings), -min(bearings)
    expected = 1.0 if abs(right_view) <= abs(left_view) else -1.0
    assert side[first] == expected
    # and the vehicle really went round that side: the obstacle centre stays on the other side
    ob = scenario.world.obstacles[0]
    cross = []
    for i in range(first, len(side)):
        if push[i] > 0:
            dx = ob.centre_x_m - log.column("x_m")[i]
            dy = ob.centre_y_m - log.column("y_m")[i]
            h = log.column("heading_rad")[i]
            cross.append(-dx * math.sin(h) + dy * math.cos(h))  # > 0: centre to the right
    cross_arr = np.asarray(cross)
    if expected > 0:  # passing on the right: the obstacle is on the left
        assert np.all(cross_arr < 0)
    else:
        assert np.all(cross_arr > 0)
