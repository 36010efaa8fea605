"""`reference.source: autopilot`: the service flies the mission the autopilot holds. MAVProxy
uploads a mission (with an item the service cannot fly) and a fence to the built-in SITL;
`vfmav run` downloads them, names what it skips, and flies the path clear of the fence."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from sitl_harness import cli, mavproxy, sitl

pytest.importorskip("MAVProxy")

# home -35.363261, 149.165230; a path 60 m north then 60 m east at 3 m/s (DO_CHANGE_SPEED),
# a DO_SET_SERVO between (not flown), and an exclusion circle of 4 m centred 3 m east of the
# first leg (it covers the path)
WAYPOINTS = """QGC WPL 110
0\t1\t0\t16\t0\t0\t0\t0\t-35.363261\t149.165230\t584\t1
1\t0\t3\t178\t0\t3\t-1\t0\t0\t0\t0\t1
2\t0\t3\t16\t0\t0\t0\t0\t-35.363261\t149.165230\t0\t1
3\t0\t3\t16\t0\t0\t0\t0\t-35.362722\t149.165230\t0\t1
4\t0\t3\t183\t9\t1500\t0\t0\t0\t0\t0\t1
5\t0\t3\t16\t0\t0\t0\t0\t-35.362722\t149.165890\t0\t1
"""
FENCE = """QGC WPL 110
0\t0\t0\t5004\t4\t0\t0\t0\t-35.362992\t149.165263\t0\t1
"""
MISSION = """
name: from_autopilot
reference: {source: autopilot, corner_radius_m: 8}
vehicle:
  start: {x_m: 0, y_m: 0, heading_rad: 0, speed_m_s: 0}
  limits: {speed_max_m_s: 5, yaw_rate_max_rad_s: 1.0, accel_max_m_s2: 2}
guidance: {k: 0.4, c: 2*sqrt(0.4)}
avoidance: {enabled: true, d_saf_m: 3, scanner: {range_m: 15}}
sim: {rate_hz: 20, duration_s: 60}
service: {telemetry_rate_hz: 20}
"""


@pytest.mark.e2e
def test_the_service_flies_the_mission_and_fence_the_autopilot_holds(tmp_path: Path) -> None:
    (tmp_path / "wp.txt").write_text(WAYPOINTS)
    (tmp_path / "fence.txt").write_text(FENCE)
    mission = tmp_path / "m.yaml"
    mission.write_text(MISSION)
    out = tmp_path / "out"
    with sitl("--speedup", "5") as s:
        with mavproxy(s.tcp(), tmp_path) as mp:
            mp.expect(r"online system 1", timeout_s=30)
            at = mp.mark()
            mp.send(f"wp load {tmp_path / 'wp.txt'}")
            mp.expect(r"Sent all 6 waypoints", at, timeout_s=15)
            at = mp.mark()
            mp.send(f"fence load {tmp_path / 'fence.txt'}")
            mp.expect(r"Sent all 1 fence items", at, timeout_s=15)
        r = cli("run", str(mission), "--connect", s.tcp(), "--set-mode", "--arm", "--json",
                "--out", str(out))  # fmt: skip
    # THEN the mission came down, its speed from DO_CHANGE_SPEED, the servo item named
    assert "the autopilot's mission: 6 items, 3 waypoints at 3 m/s; fence: 1 items, 1 zones" in (
        r.stderr
    ), r.stderr[-3000:]
    assert "item 4: MAV_CMD_DO_SET_SERVO (183) is not flown: skipped" in r.stderr
    m = json.loads(r.stdout.strip().splitlines()[-1])
    # AND the vehicle flew the path round its corner, swerving round the fence's circle (it
    # covers the path: known, not sensed) by at least d_saf
    assert m["collisions"] == 0 and m["min_obstacle_clearance_m"] >= 3.0
    assert m["max_cross_track_m"] > 2.0 and m["on_track"]
    assert m["mean_speed_m_s"] > 2.0
    rows = (out / "from_autopilot_vf.csv").read_text().splitlines()
    head = rows[0].split(",")
    east = max(float(x.split(",")[head.index("y_m")]) for x in rows[1:])
    assert east > 30.0  # it turned the corner and went east along the second leg


def test_sim_and_demo_refuse_a_mission_only_an_autopilot_holds(tmp_path: Path) -> None:
    mission = tmp_path / "m.yaml"
    mission.write_text(MISSION)
    for command in ("sim", "demo"):
        r = cli(command, str(mission))
        assert r.returncode == 2
        assert (
            r.stderr.strip()
            .splitlines()[-1]
            .startswith(
                f"vfmav: error: {mission}: reference.source: autopilot: vfmav {command} has no"
            )
        )
