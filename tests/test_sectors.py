"""Sector sensors as a user's vehicle has them (ArduPilot's proximity: eight 45-degree
sectors): the readings fused over time, the repulsion with more than one obstacle, and the
layouts a user will meet, through the built-in SITL reporting as ArduPilot does."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
from sitl_harness import ROOT, cli, layout

from sitl.sensors import fence_search
from vfmav import guidance, mission
from vfmav.obstacle import AvoidanceParams, repulsion
from vfmav.sectors import Sector, SectorMap

HALF = math.radians(22.5)


def sectors(front_m: float, left_m: float = math.inf, right_m: float = math.inf) -> list[Sector]:
    """The three front sectors of an ArduPilot proximity sensor (200 m of reach)."""
    return [
        Sector(0.0, HALF, front_m, 200.0),
        Sector(-math.radians(45.0), HALF, left_m, 200.0),
        Sector(math.radians(45.0), HALF, right_m, 200.0),
    ]


def world_bearings(m: SectorMap) -> list[float]:
    return [math.degrees(b) for _, b in m.points(0.0, 0.0, 0.0)]


# -- fusion ------------------------------------------------------------------------------------
def test_one_reading_is_its_whole_sector() -> None:
    m = SectorMap(3.0, 20.0)
    m.update(0.0, 0.0, 0.0, 0.0, sectors(17.0))
    b = world_bearings(m)
    assert min(b) == pytest.approx(-22.5, abs=2.0) and max(b) == pytest.approx(22.5, abs=2.0)
    assert all(r == pytest.approx(17.0, abs=0.4) for r, _ in m.points(0.0, 0.0, 0.0))


def test_a_turn_narrows_the_arc_to_where_the_sectors_agree() -> None:
    # GIVEN an obstacle 17 m north seen by the front sector; the sectors beside see nothing
    m = SectorMap(3.0, 20.0)
    m.update(0.0, 0.0, 0.0, 0.0, sectors(17.0))
    # WHEN the vehicle has turned 20 degrees right and the front sector still sees it at 17 m
    m.update(0.2, 0.0, 0.0, math.radians(20.0), sectors(17.0))
    b = world_bearings(m)
    # THEN what is left is where both readings put it: north-west of -2.5 degrees was seen
    # free by the left sector now, east of 22.5 by the right sector before
    assert min(b) > -4.0 and max(b) < 24.0
    # AND the obstacle's own bearing is kept
    assert min(abs(x) for x in b) < 2.0
    # (one reading of the front sector alone, spread, spans -2.5 to 42.5 degrees)


def test_a_single_beam_sensor_frees_only_the_centre_lines() -> None:
    # GIVEN the same two readings from a sensor with one beam per sector (free: ray)
    m = SectorMap(3.0, 20.0, free="ray")
    m.update(0.0, 0.0, 0.0, 0.0, sectors(17.0))
    m.update(0.2, 0.0, 0.0, math.radians(20.0), sectors(17.0))
    b = world_bearings(m)
    # THEN only the cells along the left sector's centre line (-25 degrees, outside the first
    # arc) could go: the first arc stays whole, and the second one is kept beyond it too
    assert min(b) == pytest.approx(-22.5, abs=2.0) and max(b) == pytest.approx(42.5, abs=2.0)
    # AND a reading beyond an arc cell on the same centre line does free it
    m.update(0.4, 0.0, 0.0, 0.0, [Sector(0.0, HALF, 30.0, 200.0)])
    after = world_bearings(m)
    assert after and not any(abs(x) < 1.0 for x in after)
    assert len(after) < len(b)


def test_the_sitl_proximity_search_reads_past_a_circle_its_ray_crosses() -> None:
    # GIVEN the real_fence_wall layout (a 5 m circle 1.5 m right of the path at 70 m, the
    # fence's wall at 80 m) and ArduPilot's SITL proximity search along the path
    world = guidance.build(mission.load(ROOT / "configs" / "real_fence_wall.yaml")).world

    def first_hit(x: float) -> float:
        return float(world.ray_cast(x, 0.0, np.array([0.0]), 200.0)[0])

    # WHEN it looks north from 50 m, where the ray's first hit is the circle 15.2 m ahead
    assert first_hit(50.0) == pytest.approx(15.2, abs=0.1)
    # THEN it reads the wall 30 m away: a reading frees nothing along its ray (free: none)
    assert fence_search(world, 50.0, 0.0, 0.0) == pytest.approx(30.0, abs=0.1)
    # AND from 60 m it finds the circle itself
    assert fence_search(world, 60.0, 0.0, 0.0) == pytest.approx(first_hit(60.0), abs=0.1)


def test_a_search_sensor_reading_is_never_freed_by_later_readings() -> None:
    # GIVEN a reading of 17 m straight ahead from a search along one ray (free: none)
    m = SectorMap(3.0, 20.0, free="none")
    m.update(0.0, 0.0, 0.0, 0.0, sectors(17.0))
    before = m.points(0.0, 0.0, 0.0)
    b = world_bearings(m)
    assert min(b) == pytest.approx(-22.5, abs=2.0) and max(b) == pytest.approx(22.5, abs=2.0)
    # WHEN the same ray then reads past it (30 m), the sectors beside see nothing, and the
    # vehicle has turned 20 degrees (under free: sector most of the arc would go, see above)
    m.update(0.4, 0.0, 0.0, 0.0, [Sector(0.0, HALF, 30.0, 200.0), *sectors(math.inf)[1:]])
    m.update(0.6, 0.0, 0.0, math.radians(20.0), sectors(17.0))
    # THEN the first arc is all still there (the search may have read past it)
    after = m.points(0.0, 0.0, 0.0)
    assert set(before) <= set(after)
    # AND it goes only with its age
    m.update(3.7, 0.0, 0.0, 0.0, [])
    assert m.points(0.0, 0.0, 0.0) == []


def test_the_obstacle_itself_is_never_freed_while_driving_past_it() -> None:
    # GIVEN a point obstacle at (30, 3) and sector readings of the nearest thing in each
    # sector (the MAVLink meaning), taken from a vehicle driving north past it
    ox, oy = 30.0, 3.0
    m = SectorMap(3.0, 20.0)
    for i in range(60):
        x = float(i)
        rng = math.hypot(ox - x, oy)
        bearing = math.atan2(oy, ox - x)
        reads = []
        for c in (-45.0, 0.0, 45.0, 90.0):
            inside = abs(math.degrees(bearing) - c) < 22.5
            reads.append(Sector(math.radians(c), HALF, rng if inside else math.inf, 200.0))
        m.update(i * 0.2, x, 0.0, 0.0, reads)
        if rng <= 20.0 and abs(bearing) < math.radians(112.5):
            # THEN a cell within a cell's size of the obstacle is always there
            pts = m.points(x, 0.0, 0.0)
            near = [math.hypot(x + r * math.cos(b) - ox, r * math.sin(b) - oy) for r, b in pts]
            assert near and min(near) < 0.75, i


def test_cells_are_forgotten_after_the_memory() -> None:
    m = SectorMap(1.0, 20.0)
    m.update(0.0, 0.0, 0.0, 0.0, sectors(10.0))
    m.update(0.5, 0.0, 0.0, 0.0, [])
    assert m.points(0.0, 0.0, 0.0)
    m.update(1.6, 0.0, 0.0, 0.0, [])
    assert m.points(0.0, 0.0, 0.0) == []


# -- more than one obstacle --------------------------------------------------------------------
PARAMS = AvoidanceParams(k_o=10.0, d_saf_m=3.0, range_m=20.0)


def arc(rng: float, lateral_from: float, lateral_to: float) -> list[tuple[float, float]]:
    """Points of an obstacle face ``rng`` ahead, from one lateral offset to another (m)."""
    n = 20
    return [
        (math.hypot(rng, y), math.atan2(y, rng))
        for y in (lateral_from + (lateral_to - lateral_from) * i / n for i in range(n + 1))
    ]


def test_the_nearer_of_two_staggered_obstacles_acts_first() -> None:
    near_left = arc(8.0, -4.0, -0.5)  # 8 m ahead, just left of the heading
    far_right = arc(20.0, 0.5, 4.0)  # 12 m beyond it, just right
    both = repulsion(near_left + far_right, PARAMS)
    alone = repulsion(near_left, PARAMS)
    # THEN the near one is passed on its right as if alone; the far one waits
    assert both.side == "right" and both.lateral_force == pytest.approx(alone.lateral_force)


def test_a_gap_between_two_obstacles_is_passed_in_its_middle() -> None:
    left, right = arc(10.0, -15.0, -5.0), arc(10.0, 5.0, 15.0)  # a 10 m gap ahead
    centred = repulsion(left + right, PARAMS)
    assert centred.lateral_force == pytest.approx(0.0, abs=1e-9)
    # a vehicle 1 m left of the middle is pushed right, toward it
    shifted = arc(10.0, -14.0, -4.0) + arc(10.0, 6.0, 16.0)
    assert repulsion(shifted, PARAMS).lateral_force > 0.0
    # AND a gap too narrow to pass (under 2 d_saf) is one obstacle: passed round, not through
    narrow = repulsion(arc(10.0, -15.0, -2.0) + arc(10.0, 2.0, 15.0), PARAMS)
    assert abs(narrow.lateral_force) > 10.0 * PARAMS.k_o


# -- the layouts a user will have, through the SITL's ArduPilot-style sectors ------------------
LAYOUTS = {
    "centred on the path": [{"circle": {"centre_m": [40, 0], "radius_m": 3}}],
    "two 12 m apart on alternate sides": [
        {"circle": {"centre_m": [40, -2.5], "radius_m": 2}},
        {"circle": {"centre_m": [52, 2.5], "radius_m": 2}},
    ],
    "a wall with a 16 m gap": [
        {"polygon": {"vertices_m": [[40, -30], [41, -30], [41, -8], [40, -8]]}},
        {"polygon": {"vertices_m": [[40, 8], [41, 8], [41, 30], [40, 30]]}},
    ],
}


@pytest.mark.e2e
@pytest.mark.parametrize("name", list(LAYOUTS))
def test_the_layouts_are_passed_without_collision_or_stall(name: str, tmp_path: Path) -> None:
    r = cli("demo", str(layout(tmp_path, LAYOUTS[name])), "--lockstep", "--json")
    # THEN no collision, never blocked or stopped creeping, and back on the path at the end
    assert r.returncode == 0, r.stderr[-3000:]
    out = json.loads(r.stdout)
    assert out["collisions"] == 0 and out["min_obstacle_clearance_m"] > 3.0
    assert out["blocked_at_s"] is None and "CREEP STOPPED" not in r.stderr
    assert out["on_track"] and out["final_tracking_error_m"] < 1.0
