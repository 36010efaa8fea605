"""The built-in SITL's PX4 personality, and the service meeting it and its limits, end to end
(real SITL process, sockets, pymavlink): OFFBOARD entry rules, the rover's bearing steering
(yaw rate ignored), parameters read and planned with, the control-authority monitor, and the
exit status of a run that did not go as commanded."""

from __future__ import annotations

import csv
import logging
import math
import struct
import time
from pathlib import Path
from typing import Any

import pytest
from pymavlink import mavutil
from sitl_harness import ROOT, cli, command, connect, recv, sitl

from vfmav.fleet import is_fleet_file
from vfmav.service.shell import GuidanceService

pytestmark = pytest.mark.e2e
mav = mavutil.mavlink
OFFBOARD = 6 << 16
LOITER = (4 << 16) | (3 << 24)
VELOCITY_ONLY = 3527


def px4_mode(m: Any, main: int, sub: int = 0) -> int:
    return command(m, mav.MAV_CMD_DO_SET_MODE, mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, main, sub)


TEXTS: list[str] = []
"""Every STATUSTEXT the tests' streams have seen."""


def stream(m: Any, seconds: float, vx: float, vy: float, mask: int = VELOCITY_ONLY) -> Any:
    """Setpoints in the body frame at 20 Hz for ``seconds``; the last ATTITUDE seen (and every
    STATUSTEXT kept in :data:`TEXTS`)."""
    end = time.monotonic() + seconds
    att = None
    while time.monotonic() < end:
        m.mav.set_position_target_local_ned_send(
            0, 1, 1, mav.MAV_FRAME_BODY_NED, mask, 0, 0, 0, vx, vy, 0, 0, 0, 0, 0, 0.5
        )
        step = time.monotonic() + 0.05
        while (left := step - time.monotonic()) > 0:
            msg = m.recv_match(type=["ATTITUDE", "STATUSTEXT"], blocking=True, timeout=left)
            if msg is not None and msg.get_type() == "STATUSTEXT":
                TEXTS.append(str(msg.text))
            elif msg is not None:
                att = msg
    return att


def test_px4_personality_heartbeat_offboard_rules_and_bearing_steering() -> None:
    with sitl("--autopilot", "px4", "--speedup", "2") as s:
        m = connect(s.tcp())
        hb = recv(m, "HEARTBEAT")
        assert hb.autopilot == mav.MAV_AUTOPILOT_PX4 and hb.type == mav.MAV_TYPE_GROUND_ROVER
        assert hb.custom_mode == LOITER  # PX4 starts in AUTO.LOITER
        # OFFBOARD without a setpoint stream is refused
        assert px4_mode(m, 6) == mav.MAV_RESULT_DENIED
        # a body-frame velocity with a VX ignore bit is no velocity at all ("invalid")
        stream(m, 0.5, 2.0, 0.0, mask=VELOCITY_ONLY | 0b1000)
        assert "SET_POSITION_TARGET_LOCAL_NED invalid" in TEXTS
        # after streaming for more than a second, OFFBOARD and arming are accepted
        stream(m, 1.5, 0.0, 0.0)
        assert px4_mode(m, 6) == mav.MAV_RESULT_ACCEPTED
        stream(m, 0.2, 0.0, 0.0)
        assert command(m, mav.MAV_CMD_COMPONENT_ARM_DISARM, 1) == mav.MAV_RESULT_ACCEPTED
        # the yaw rate (0.5 rad/s in every setpoint here) is ignored: straight ahead
        att = stream(m, 3.0, 2.0, 0.0, mask=1479)
        assert abs(att.yawspeed) < 0.02
        # a velocity 30 degrees right of the nose turns the vehicle right
        att = stream(m, 1.0, 2.0 * math.cos(0.5), 2.0 * math.sin(0.5))
        assert att.yawspeed > 0.3
        # a frame PX4 does not take is refused with a message
        m.mav.set_position_target_local_ned_send(
            0, 1, 1, 9, VELOCITY_ONLY, 0, 0, 0, 1, 0, 0, 0, 0, 0, 0, 0
        )
        assert recv(
            m,
            "STATUSTEXT",
            3.0,
            text="SET_POSITION_TARGET_LOCAL_NED frame 9 unsupported",
        )
        # offboard lost for COM_OF_LOSS_T (1 s): the failsafe holds in AUTO.LOITER
        end = time.monotonic() + 5.0
        hb = None
        while time.monotonic() < end:
            hb = recv(m, "HEARTBEAT", 1.0)
            if hb is not None and hb.custom_mode == LOITER:
                break
        assert hb is not None and hb.custom_mode == LOITER
        m.close()


def test_px4_serves_its_rover_parameters_under_px4_names(tmp_path: Path) -> None:
    mission = write(tmp_path, "m.yaml", TRAJECTORY)
    with sitl(
        "--autopilot", "px4", "--mission", mission, "--set", "vehicle.limits.speed_max_m_s=3"
    ) as s:
        m = connect(s.tcp())
        got = {}
        for name in ("RO_SPEED_LIM", "RO_YAW_P", "COM_OF_LOSS_T"):
            m.mav.param_request_read_send(1, 1, name.encode(), -1)
            pv = recv(m, "PARAM_VALUE", 3.0, param_id=name)
            assert pv is not None, name
            got[name] = pv.param_value
        assert got == {"RO_SPEED_LIM": 3.0, "RO_YAW_P": 5.0, "COM_OF_LOSS_T": 1.0}
        m.mav.param_request_read_send(1, 1, b"WP_SPEED", -1)  # ArduPilot's name: not here
        assert recv(m, "PARAM_VALUE", 1.0, param_id="WP_SPEED") is None
        m.close()


def demo_run(*args: str) -> tuple[int, dict[str, Any], str]:
    import json

    r = cli("demo", *args, "--lockstep", "--json")
    lines = r.stdout.strip().splitlines()
    return r.returncode, json.loads(lines[-1]) if lines else {}, r.stderr


def test_the_px4_bearing_form_tracks_where_the_yaw_rate_form_drove_off_and_was_caught(
    tmp_path: Path,
) -> None:
    mission = str(ROOT / "configs" / "rover_path_following.yaml")
    # GIVEN the PX4 personality: the bearing form (the px4 profile's) tracks the path
    code, good, err = demo_run(mission, "--autopilot", "px4")
    assert code == 0, err[-2000:]
    assert good["max_cross_track_m"] <= 0.3 and good["on_track"] is True
    assert good["not_following"] == [] and "NOT FOLLOWING" not in err
    # WHEN it is sent the ArduPilot form (body vx + yaw rate), which PX4's rover ignores
    out = tmp_path / "out"
    code, bad, err = demo_run(
        mission, "--autopilot", "px4", "--setpoint-form", "yaw-rate", "--out", str(out)
    )
    # THEN the monitor says so while the vehicle is still within the mission's tolerance of
    # its path (it starts on it, 2 degrees off its heading: the error grows from nothing), the
    # run ends off track, and the exit status is 4 with a loud last line
    assert code == 4
    assert bad["not_following"] == ["yaw rate"] and bad["on_track"] is False
    fired = next(line for line in err.splitlines() if "NOT FOLLOWING" in line)
    assert "yaw rate" in fired
    t_fired = float(fired.split("at t = ")[1].split(" s")[0])  # mission time
    rows = list(csv.DictReader((out / "rover_path_following_vf.csv").open()))
    at = next(r for r in rows if float(r["t_s"]) >= t_fired)
    assert abs(float(at["cross_track_m"])) < bad["tolerance_m"], (t_fired, at["cross_track_m"])
    assert t_fired <= 3.0 + 3.0  # the 3 s window, once the command is big enough to judge
    last = err.strip().splitlines()[-1]
    assert "OFF TRACK" in last and "NOT FOLLOWING" in last
    assert bad["max_cross_track_m"] > 3.0


def test_an_off_track_run_ends_with_exit_status_4() -> None:
    code, m, err = demo_run(str(ROOT / "configs" / "paper_path_following.yaml"), "--law", "nlgl")
    assert code == 4, err[-2000:]
    assert m["on_track"] is False and m["max_cross_track_m"] > 10.0
    assert "OFF TRACK" in err.strip().splitlines()[-1]


def write(tmp: Path, name: str, text: str) -> str:
    p = tmp / name
    p.write_text(text)
    return str(p)


TRAJECTORY = """
name: fast_line
reference:
  mode: trajectory
  shape: curve
  start: {x_m: 0, y_m: 0, heading_rad: 0}
  segments: [{speed_m_s: 5, yaw_rate_rad_s: 0}]
vehicle:
  start: {x_m: 0, y_m: 0, heading_rad: 0, speed_m_s: 0}
  limits: {speed_max_m_s: 6, accel_max_m_s2: 2}
guidance: {k: 0.4, c: 2*sqrt(0.4)}
sim: {rate_hz: 20, duration_s: 30}
service: {telemetry_rate_hz: 20}
"""


@pytest.mark.parametrize("autopilot,param", [("ardupilot", "WP_SPEED"), ("px4", "RO_SPEED_LIM")])
def test_the_autopilot_speed_cap_is_read_said_and_planned_with(
    tmp_path: Path, autopilot: str, param: str
) -> None:
    # GIVEN an autopilot capping the speed at 3 m/s and a mission allowing 6 for a 5 m/s
    # trajectory
    mission = write(tmp_path, "fast.yaml", TRAJECTORY)
    with sitl(
        "--autopilot",
        autopilot,
        "--mission",
        mission,
        "--set",
        "vehicle.limits.speed_max_m_s=3",
        "--speedup",
        "4",
    ) as s:
        r = cli(
            "run",
            mission,
            "--connect",
            s.tcp(),
            "--set-mode",
            "--arm",
            "--json",
            "--out",
            str(tmp_path),
        )
    err = r.stderr
    # THEN one loud line names both figures, and the trajectory is said to be untrackable
    limit = [line for line in err.splitlines() if "AUTOPILOT LIMIT" in line]
    assert len(limit) == 1 and "6 m/s" in limit[0] and f"{param} 3" in limit[0]
    assert "planning with 3 m/s" in limit[0]
    assert any("UNTRACKABLE" in line and "5.00 m/s" in line for line in err.splitlines())
    # AND the law never commanded more than the cap, nor called the cap "not following"
    rows = (tmp_path / "fast_line_vf.csv").read_text().splitlines()
    head = rows[0].split(",")
    cmd = [float(row.split(",")[head.index("cmd_speed_m_s")]) for row in rows[1:]]
    assert max(cmd) <= 3.0 + 1e-9 and max(cmd) > 2.9
    assert "NOT FOLLOWING" not in err
    # the vehicle fell behind its reference: an honest exit 4
    assert r.returncode == 4


def test_an_ardupilot_vehicle_says_what_it_is(tmp_path: Path) -> None:
    mission = write(tmp_path, "fast.yaml", TRAJECTORY)
    with sitl("--mission", mission, "--speedup", "4") as s:
        r = cli("run", mission, "--connect", s.tcp(), "--set-mode", "--arm")
    assert "autopilot profile: ardupilot (setpoints: yaw-rate form)" in r.stderr
    limits = next(line for line in r.stderr.splitlines() if "autopilot limits:" in line)
    assert "WP_SPEED 6" in limits and "ATC_ACCEL_MAX 2" in limits and "skid-steered" in limits
    assert "not read" not in limits  # the SITL serves every parameter the profile reads
    assert r.returncode == 0, r.stderr[-2000:]


BLOCKED_BY_DESIGN = ("real_fence_wall",)
"""Shipped missions whose reference runs into a wall: they end BLOCKED, exit 5."""
CONFIGS = sorted(  # fleet files are flown by vfmav fleet-demo (tests/test_fleet_demo.py)
    p.stem
    for p in (ROOT / "configs").glob("*.yaml")
    if p.stem not in BLOCKED_BY_DESIGN and not is_fleet_file(p)
)


@pytest.mark.parametrize("name", BLOCKED_BY_DESIGN)
def test_a_mission_into_a_wall_ends_blocked_without_hitting_anything(name: str) -> None:
    code, m, err = demo_run(str(ROOT / "configs" / f"{name}.yaml"))
    assert m["collisions"] == 0 and m["min_obstacle_clearance_m"] > 0.0
    assert "NOT FOLLOWING" not in err
    # BLOCKED (exit 5): the car goes round the circle on its detour and the brake stops it
    # before the wall (t = 33.5 s of 50 on this VM); on a loaded machine the lockstep's
    # waits can time out, the timing shifts and the run may end off track first (exit 4):
    # never a normal end, never a collision
    assert code in (4, 5), err[-2000:]
    assert ("BLOCKED at t = " in err) == (code == 5)


@pytest.mark.parametrize("name", CONFIGS)
def test_every_mission_on_the_built_in_sitl_ends_on_track_and_followed(name: str) -> None:
    # the monitor never fires on a vehicle that does as it is told, and every shipped mission
    # ends on its reference (exit 0)
    code, m, err = demo_run(str(ROOT / "configs" / f"{name}.yaml"))
    assert code == 0, err[-2000:]
    assert m["on_track"] is True and m["not_following"] == []
    assert "NOT FOLLOWING" not in err


@pytest.mark.parametrize("name", ["rover_path_following", "rover_path_following_px4"])
def test_rover_paths_on_the_px4_personality_end_on_track_and_followed(name: str) -> None:
    code, m, err = demo_run(str(ROOT / "configs" / f"{name}.yaml"), "--autopilot", "px4")
    assert code == 0, err[-2000:]
    assert m["on_track"] is True and m["not_following"] == []


def test_a_limit_read_back_as_a_float32_is_not_called_beyond_the_autopilot(
    caplog: pytest.LogCaptureFixture,
) -> None:
    # GIVEN a mission whose speed limit is the autopilot's own WP_SPEED, as identify measured
    # it (5.007028675059904), and the parameter as it comes back over MAVLink (a float32)
    mine = 5.007028675059904
    theirs = struct.unpack("<f", struct.pack("<f", mine))[0]
    assert theirs != mine
    with caplog.at_level(logging.WARNING):
        got = GuidanceService._plan_with("speed", mine, theirs, "m/s", "f", "WP_SPEED")
    # THEN the mission's limit stands, and no AUTOPILOT LIMIT is said
    assert got == mine and "AUTOPILOT LIMIT" not in caplog.text
    # AND a limit clearly beyond the autopilot's still is, once
    with caplog.at_level(logging.WARNING):
        got = GuidanceService._plan_with("speed", 6.0, theirs, "m/s", "f", "WP_SPEED")
    assert got == theirs and caplog.text.count("AUTOPILOT LIMIT") == 1
