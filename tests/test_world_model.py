"""The vehicle model and the world/scanner model against closed-form geometry."""

from __future__ import annotations

import math

import numpy as np
import pytest

from vfmav.law import Limits
from vfmav.model import Lags, Unicycle, UnicycleState
from vfmav.world import Circle, Polygon, Scanner, World


def test_unicycle_drives_the_circle_its_commands_describe() -> None:
    car = Unicycle()
    s = UnicycleState(0.0, 0.0, 0.0, 5.0)
    n = 3000
    for _ in range(n):  # 60 s at 0.1 rad/s, 5 m/s: radius 50, centre 50 m east
        s = car.step(s, 5.0, 0.1, 0.02)
    a = 0.1 * 0.02 * n
    assert (s.x_m, s.y_m) == pytest.approx((50 * math.sin(a), 50 * (1 - math.cos(a))), abs=1e-9)
    # halfway round, a right turn from north puts the vehicle 2 r east
    s = UnicycleState(0.0, 0.0, 0.0, 5.0)
    for _ in range(int(math.pi / 0.1 / 0.02)):
        s = car.step(s, 5.0, 0.1, 0.02)
    assert s.y_m == pytest.approx(100.0, abs=0.05)


def test_limits_and_lags_shape_the_response() -> None:
    car = Unicycle(Limits(0.0, 4.0, 0.3, 1.0), Lags(speed_tau_s=0.0, yaw_rate_tau_s=0.5))
    s = UnicycleState(0.0, 0.0, 0.0, 0.0)
    s = car.step(s, 10.0, 2.0, 0.1)
    assert s.speed_m_s == pytest.approx(0.1)  # accel limit 1 m/s^2
    assert s.yaw_rate_rad_s == pytest.approx(0.3 * (1 - math.exp(-0.2)))  # lag on a capped rate
    for _ in range(200):
        s = car.step(s, 10.0, 2.0, 0.1)
    assert s.speed_m_s == pytest.approx(4.0) and s.yaw_rate_rad_s == pytest.approx(0.3, abs=1e-6)


def test_ray_cast_against_circle_and_polygon() -> None:
    w = World((Circle(30.0, 0.0, 10.0), Polygon(((0, 20), (10, 20), (10, 30), (0, 30)))))
    r = w.ray_cast(0.0, 0.0, np.array([0.0, math.pi / 2, math.pi]), 100.0)
    assert r[0] == pytest.approx(20.0)  # north to the circle's near edge
    assert r[1] == pytest.approx(20.0)  # east to the square's west face
    assert math.isinf(r[2])
    assert w.clearance(30.0, 0.0) == pytest.approx(-10.0)
    assert w.clearance(5.0, 19.0) == pytest.approx(1.0)


def test_scanner_bearings_are_positive_to_the_right() -> None:
    # heading north, an obstacle to the north-east must show at positive bearings
    w = World((Circle(50.0, 50.0, 10.0),))
    pts = Scanner(math.pi, 181, 200.0).points(w, 0.0, 0.0, 0.0)
    assert pts and all(b > 0 for _, b in pts)
    mid = np.mean([b for _, b in pts])
    assert mid == pytest.approx(math.pi / 4, abs=0.02)
    assert min(r for r, _ in pts) == pytest.approx(math.hypot(50, 50) - 10, abs=0.2)
