"""Obstacles as ArduPilot's proximity library reports them: DISTANCE_SENSOR sectors, "nothing
seen" at max_distance, no OBSTACLE_DISTANCE stream, and the autopilot's own avoidance said."""

from __future__ import annotations

import csv
import math
from pathlib import Path
from typing import Any

import pytest
from sitl_harness import ROOT, cli

from vfmav.law import Limits, ReferencePoint, VehicleState, VFGains, guide
from vfmav.mavlink import codec as mc
from vfmav.mavlink.telemetry import Telemetry
from vfmav.obstacle import AvoidanceParams, repulsion
from vfmav.sectors import SECTOR_POINTS

AUTOPILOT = mc.Codec(1, 1)
COMPANION = mc.Codec(255, 190)


def sector(cm: int, orientation: int = 0, fov: float = 0.0, lo: int = 0, hi: int = 20000) -> Any:
    """A DISTANCE_SENSOR as the autopilot sends it, through pymavlink's codec both ways."""
    m = AUTOPILOT.mav.distance_sensor_encode(
        1000, lo, hi, cm, 0, 10 + orientation, orientation, 255, fov
    )
    (got,) = COMPANION.feed(m.pack(AUTOPILOT.mav))
    return got


# -- DISTANCE_SENSOR semantics -----------------------------------------------------------------
@pytest.mark.parametrize(
    ("cm", "why"),
    [
        (20000, "at max_distance: ArduPilot's sector without a reading"),
        (19990, "199.9 of 200 m: ArduPilot's search that found nothing"),
        (25000, "beyond max_distance"),
        (0, "no reading"),
    ],
)
def test_a_reading_at_max_distance_is_nothing_seen_not_a_point(cm: int, why: str) -> None:
    assert mc.distance_sensor_points(sector(cm)) == [], why


def test_a_reading_below_min_distance_is_nothing_seen() -> None:
    assert mc.distance_sensor_points(sector(30, lo=50)) == []


def test_a_sector_without_a_field_of_view_covers_its_45_degrees() -> None:
    # GIVEN a 5 m reading in the sector at orientation 2 (90 degrees: right), no fov given
    pts = mc.distance_sensor_points(sector(500, orientation=2))
    assert pts is not None and len(pts) == SECTOR_POINTS
    # THEN points at 5 m spread over 67.5..112.5 degrees
    assert all(r == pytest.approx(5.0) for r, _ in pts)
    bearings = [math.degrees(b) for _, b in pts]
    assert min(bearings) == pytest.approx(67.5) and max(bearings) == pytest.approx(112.5)
    # a sensor that gives its field of view keeps it
    narrow = mc.distance_sensor_points(sector(500, orientation=0, fov=0.2))
    assert narrow is not None
    assert max(b for _, b in narrow) == pytest.approx(0.1)


def test_an_upward_sensor_says_nothing_of_the_ground_plane() -> None:
    assert mc.distance_sensor_points(sector(300, orientation=24)) is None


def test_a_sector_that_sees_nothing_clears_what_it_saw() -> None:
    tel = Telemetry()
    tel.system, tel.component = 1, 1
    tel.accept(sector(800, orientation=1))
    assert len(tel.obstacle_points(1.0, 0.5)) == SECTOR_POINTS
    tel.accept(sector(20000, orientation=1))
    assert tel.obstacle_points(1.0, 0.5) == []


# -- through the built-in SITL reporting as ArduPilot's proximity does -------------------------
def demo_with_proximity(tmp_path: Path, *extra: str) -> tuple[str, list[dict[str, str]]]:
    r = cli(
        "demo", str(ROOT / "configs" / "rover_obstacle.yaml"), "--lockstep", "--out",
        str(tmp_path), "--set", "sitl.proximity=ardupilot", *extra,
    )  # fmt: skip
    assert r.returncode in (0, 4), r.stderr[-3000:]
    with (tmp_path / "rover_obstacle_vf.csv").open() as f:
        return r.stderr, list(csv.DictReader(f))


@pytest.mark.e2e
def test_an_empty_world_seen_by_sectors_makes_no_phantom_obstacle(tmp_path: Path) -> None:
    # GIVEN no obstacle, and the scanner's range (250 m) beyond the sectors' 200 m, where
    # ArduPilot's "nothing seen" readings lie
    stderr, rows = demo_with_proximity(
        tmp_path, "--set", "obstacles=[]", "--set", "avoidance.scanner.range_m=250"
    )
    # THEN no repulsion ever
    assert all(float(r["obstacle_lateral"]) == 0.0 for r in rows)
    # AND the streams: OBSTACLE_DISTANCE refused alone, DISTANCE_SENSOR kept at its rate
    assert "OBSTACLE_DISTANCE: not streamed by this autopilot" in stderr
    assert "falling back to REQUEST_DATA_STREAM" not in stderr
    # AND the autopilot's own avoidance is said, with what the user may set
    assert "TWO AVOIDERS" in stderr and "AVOID_ENABLE 3, PRX1_TYPE 10" in stderr


@pytest.mark.e2e
def test_the_obstacle_seen_by_sectors_is_avoided(tmp_path: Path) -> None:
    _, rows = demo_with_proximity(tmp_path)
    pushed = [r for r in rows if float(r["obstacle_lateral"]) != 0.0]
    assert pushed, "the sectors never saw the obstacle"
    clearance = min(float(r["clearance_m"]) for r in rows)
    assert clearance > 0.0  # never inside it


# -- a wall across the path: one side, chosen and kept -----------------------------------------
WALL = [(10.0, math.radians(b)) for b in range(-60, 61, 5)]  # straight ahead, symmetric
PARAMS = AvoidanceParams(k_o=10.0, d_saf_m=3.0, range_m=20.0)


def test_a_symmetric_wall_is_passed_on_the_side_preferred_then_kept() -> None:
    # GIVEN a wall seen as much left as right: neither side is the smaller
    assert repulsion(WALL, PARAMS, prefer="right").side == "right"
    assert repulsion(WALL, PARAMS, prefer="left").side == "left"
    # THEN once a side is taken it is kept while neither is smaller, whatever is preferred
    tilted = [(r, b + math.radians(2.0)) for r, b in WALL]  # a reading's noise: 2 degrees
    assert repulsion(tilted, PARAMS, previous="left", prefer="right").side == "left"
    assert repulsion(tilted, PARAMS, previous="right", prefer="left").side == "right"
    # AND an obstacle clearly more on one side is passed on the other, as the paper says
    right_heavy = [(10.0, math.radians(b)) for b in range(-10, 61, 5)]
    assert repulsion(right_heavy, PARAMS, previous="right").side == "left"


def test_the_law_passes_a_wall_ahead_on_the_side_of_its_reference() -> None:
    # GIVEN a vehicle heading north at 3 m/s, a wall ahead, the reference ahead and to the right
    state = VehicleState(0.0, 0.0, 0.0, 3.0)
    ref = ReferencePoint(20.0, 4.0, 0.0, 3.0, 0.0)
    gains = VFGains(k=0.4, c=2 * math.sqrt(0.4), form="autopilot", turn_time_s=0.6)
    cmd = guide(state, ref, gains, 0.04, Limits(), WALL, PARAMS)
    assert cmd.obstacle is not None and cmd.obstacle.side == "right"
    assert cmd.yaw_rate_rad_s > 0.0  # turning right
    left_ref = ReferencePoint(20.0, -4.0, 0.0, 3.0, 0.0)
    other = guide(state, left_ref, gains, 0.04, Limits(), WALL, PARAMS).obstacle
    assert other is not None and other.side == "left"
