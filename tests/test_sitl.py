"""The built-in SITL against pymavlink's real client over real sockets on 127.0.0.1."""

from __future__ import annotations

import math
import os
import re
import socket
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from sitl_harness import (
    GUIDED,
    HOLD,
    arm,
    command,
    connect,
    haversine_ne,
    mav,
    recv,
    send_velocity,
    set_mode,
    set_rate,
    sitl,
    world_file,
)

pytestmark = pytest.mark.e2e
HOME = (-35.363261, 149.165230)


def fit_circle(x: np.ndarray, y: np.ndarray) -> tuple[float, float, float]:
    a = np.column_stack([x, y, np.ones_like(x)])
    b = -(x * x + y * y)
    c = np.linalg.lstsq(a, b, rcond=None)[0]
    cx, cy = -c[0] / 2, -c[1] / 2
    return cx, cy, math.sqrt(cx * cx + cy * cy - c[2])


def drive_circle(m: Any, seconds: float) -> tuple[list[Any], list[Any]]:
    """GUIDED, armed, 5 m/s and 0.1 rad/s, one setpoint per pose frame."""
    assert set_rate(m, mav.MAVLINK_MSG_ID_LOCAL_POSITION_NED, 50) == mav.MAV_RESULT_ACCEPTED
    assert set_rate(m, mav.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, 50) == mav.MAV_RESULT_ACCEPTED
    assert set_mode(m, GUIDED) == mav.MAV_RESULT_ACCEPTED
    assert arm(m) == mav.MAV_RESULT_ACCEPTED
    local, glob = [], []
    t_end = None
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline:
        msg = m.recv_match(
            type=["LOCAL_POSITION_NED", "GLOBAL_POSITION_INT"], blocking=True, timeout=5
        )
        assert msg is not None, "telemetry stopped"
        if msg.get_type() == "GLOBAL_POSITION_INT":
            glob.append(msg)
            continue
        if t_end is None:
            t_end = msg.time_boot_ms + int(seconds * 1000)
        local.append(msg)
        send_velocity(m, 5.0, 0.1)
        if msg.time_boot_ms >= t_end:
            return local, glob
    raise AssertionError("did not finish in time")


def check_circle(local: list[Any]) -> None:
    x = np.array([p.x for p in local])
    y = np.array([p.y for p in local])
    keep = slice(len(x) // 10, None)  # after the first few setpoints
    cx, cy, r = fit_circle(x[keep], y[keep])
    assert r == pytest.approx(50.0, rel=0.02)
    d = np.hypot(x[keep] - cx, y[keep] - cy)
    assert np.all(np.abs(d - 50.0) < 1.0)
    # a positive yaw rate turns right: heading north, the centre is to the east
    assert cy > 0


def test_tcp_circle_and_global_agrees_with_local_1km_out(tmp_path: Path) -> None:
    world = world_file(tmp_path, "vehicle: {start: {x_m: 1000, y_m: 0, heading_rad: 0}}\n")
    with sitl("--world", str(world), "--lockstep") as s:
        m = connect(s.tcp())
        local, glob = drive_circle(m, 60.0)
        check_circle(local)
        by_time = {p.time_boot_ms: p for p in local}
        pairs = [(by_time[g.time_boot_ms], g) for g in glob if g.time_boot_ms in by_time]
        assert len(pairs) > 1000
        worst = 0.0
        for p, g in pairs:
            n, e = haversine_ne(HOME[0], HOME[1], g.lat / 1e7, g.lon / 1e7)
            worst = max(worst, math.hypot(n - p.x, e - p.y))
            assert math.hypot(p.x, p.y) > 900  # really about 1 km from home
        assert worst < 0.1
        m.close()


def test_udp_circle_at_speedup() -> None:
    with sitl("--speedup", "10", endpoints=("udpin:127.0.0.1:0",)) as s:
        m = connect(s.udp())
        local, _ = drive_circle(m, 60.0)
        check_circle(local)
        m.close()


def speed_of(p: Any) -> float:
    return math.hypot(p.vx, p.vy)


@pytest.mark.parametrize(("heading_deg", "cdeg"), [(90.0, 9000), (-90.0, 27000), (-135.0, 22500)])
def test_a_ground_station_sees_the_heading_and_course_in_centidegrees_clockwise_from_north(
    tmp_path: Path, heading_deg: float, cdeg: int
) -> None:
    # GIVEN a rover facing east, west or south-west, driven straight ahead at 3 m/s
    start = f"{{x_m: 0, y_m: 0, heading_rad: {math.radians(heading_deg)!r}}}"
    world = world_file(tmp_path, f"vehicle: {{start: {start}}}\n")
    with sitl("--world", str(world), "--speedup", "5") as s:
        m = connect(s.tcp())
        for msg_id in (
            mav.MAVLINK_MSG_ID_LOCAL_POSITION_NED,
            mav.MAVLINK_MSG_ID_GLOBAL_POSITION_INT,
            mav.MAVLINK_MSG_ID_GPS_RAW_INT,
        ):
            assert set_rate(m, msg_id, 20) == mav.MAV_RESULT_ACCEPTED
        assert set_mode(m, GUIDED) == mav.MAV_RESULT_ACCEPTED
        assert arm(m) == mav.MAV_RESULT_ACCEPTED
        for _ in range(40):  # 2 simulated s, one setpoint per pose
            assert recv(m, "LOCAL_POSITION_NED") is not None
            send_velocity(m, 3.0, 0.0)
        g = recv(m, "GLOBAL_POSITION_INT")
        gps = recv(m, "GPS_RAW_INT")
        m.close()
    # THEN GLOBAL_POSITION_INT says the heading (0..35999 cdeg, clockwise from north) and the
    # velocity in cm/s north and east, and GPS_RAW_INT the course over the ground and speed,
    # as the autopilots send them (a ground station draws the vehicle from these)
    assert g is not None and gps is not None
    assert abs(g.hdg - cdeg) <= 1
    h = math.radians(heading_deg)
    assert (g.vx, g.vy) == (
        pytest.approx(300 * math.cos(h), abs=2),
        pytest.approx(300 * math.sin(h), abs=2),
    )
    assert abs(gps.cog - cdeg) <= 1 and gps.vel == pytest.approx(300, abs=2)


def test_stops_after_guided_timeout_and_says_so() -> None:
    with sitl("--speedup", "5") as s:
        m = connect(s.tcp())
        set_rate(m, mav.MAVLINK_MSG_ID_LOCAL_POSITION_NED, 20)
        assert set_mode(m, GUIDED) == mav.MAV_RESULT_ACCEPTED
        assert arm(m) == mav.MAV_RESULT_ACCEPTED
        last = None
        for _ in range(40):  # 2 simulated s of setpoints at 20 Hz
            last = recv(m, "LOCAL_POSITION_NED")
            send_velocity(m, 3.0, 0.0)
        assert last is not None
        moving = recv(m, "LOCAL_POSITION_NED")
        assert speed_of(moving) == pytest.approx(3.0, abs=0.01)
        t_last = last.time_boot_ms
        text = recv(m, "STATUSTEXT", 10.0)
        while text is not None and "stopping" not in text.text:
            text = recv(m, "STATUSTEXT", 10.0)
        assert text is not None, "no STATUSTEXT about the timeout"
        p = recv(m, "LOCAL_POSITION_NED")
        assert speed_of(p) == 0.0
        assert p.time_boot_ms - t_last <= 3000 + 200  # stopped within the guided timeout
        m.close()


def test_setpoints_ignored_unless_armed_and_guided() -> None:
    with sitl("--speedup", "5") as s:
        m = connect(s.tcp())
        set_rate(m, mav.MAVLINK_MSG_ID_LOCAL_POSITION_NED, 20)

        def drive_for(n: int) -> Any:
            p = None
            for _ in range(n):
                send_velocity(m, 4.0, 0.2)
                p = recv(m, "LOCAL_POSITION_NED")
            return p

        set_mode(m, GUIDED)  # guided but disarmed
        p = drive_for(20)
        assert (p.x, p.y, speed_of(p)) == (0.0, 0.0, 0.0)
        arm(m)
        set_mode(m, HOLD)  # armed but holding
        p = drive_for(20)
        assert (p.x, p.y, speed_of(p)) == (0.0, 0.0, 0.0)
        set_mode(m, GUIDED)  # both: it moves
        p = drive_for(20)
        assert speed_of(p) == pytest.approx(4.0, abs=0.01)
        set_mode(m, HOLD)  # and HOLD stops it
        p = drive_for(5)
        assert speed_of(p) == 0.0
        m.close()


def test_every_command_is_acknowledged() -> None:
    with sitl("--speedup", "5") as s:
        m = connect(s.tcp())
        ok, denied, unsupported = (
            mav.MAV_RESULT_ACCEPTED,
            mav.MAV_RESULT_DENIED,
            mav.MAV_RESULT_UNSUPPORTED,
        )
        assert arm(m) == ok
        assert arm(m, False) == ok
        assert set_mode(m, GUIDED) == ok
        assert set_mode(m, 99) == denied
        assert command(m, mav.MAV_CMD_NAV_TAKEOFF) == unsupported
        assert command(m, mav.MAV_CMD_DO_REPOSITION) == unsupported
        assert set_rate(m, mav.MAVLINK_MSG_ID_ATTITUDE, 25) == ok
        assert set_rate(m, 9999, 25) == denied
        assert command(m, mav.MAV_CMD_REQUEST_MESSAGE, mav.MAVLINK_MSG_ID_HOME_POSITION) == ok
        home = recv(m, "HOME_POSITION")
        assert home is not None and home.latitude == round(HOME[0] * 1e7)
        # SET_MODE (the message) and the heartbeat reporting it
        m.mav.set_mode_send(m.target_system, mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, HOLD)
        hb = recv(m, "HEARTBEAT", 5.0, custom_mode=HOLD)
        assert hb is not None and hb.type == mav.MAV_TYPE_GROUND_ROVER
        assert hb.autopilot == mav.MAV_AUTOPILOT_ARDUPILOTMEGA
        # parameters: list, read, set
        m.mav.param_request_read_send(m.target_system, 1, b"GUID_TIMEOUT", -1)
        pv = recv(m, "PARAM_VALUE", 5.0, param_id="GUID_TIMEOUT")
        assert pv is not None and pv.param_value == pytest.approx(3.0)
        m.mav.param_set_send(m.target_system, 1, b"WP_SPEED", 2.0, 9)
        pv = recv(m, "PARAM_VALUE", 5.0, param_id="WP_SPEED")
        assert pv is not None and pv.param_value == pytest.approx(2.0)
        m.close()


WALL = """
vehicle: {start: {x_m: 0, y_m: 0, heading_rad: 0}}
obstacles:
  - polygon: {vertices_m: [[20, -50], [25, -50], [25, 50], [20, 50]]}
sitl:
  distance_sensors:
    - {orientation: 0, fov_rad: 0.1, min_m: 0.2, max_m: 40, rate_hz: 10}
    - {orientation: 4, fov_rad: 0.1, min_m: 0.2, max_m: 40, rate_hz: 10}
"""

RIGHT_CIRCLE = """
vehicle: {start: {x_m: 0, y_m: 0, heading_rad: 0}}
obstacles:
  - circle: {centre_m: [5, 30], radius_m: 8}
sitl:
  obstacle_distance: {bins: 72, increment_deg: 2.5, angle_offset_deg: -88.75, max_m: 100}
"""


def test_wall_ahead_reads_2000_cm_on_the_forward_sensor(tmp_path: Path) -> None:
    with sitl("--world", str(world_file(tmp_path, WALL)), "--speedup", "5") as s:
        m = connect(s.tcp())
        seen = {}
        end = time.monotonic() + 5
        while len(seen) < 2 and time.monotonic() < end:
            d = recv(m, "DISTANCE_SENSOR")
            seen[d.orientation] = d
        assert seen[0].current_distance == 2000
        assert seen[4].current_distance == seen[4].max_distance + 1  # nothing behind
        m.close()


def test_circle_to_the_right_shows_in_the_right_bins_only(tmp_path: Path) -> None:
    with sitl("--world", str(world_file(tmp_path, RIGHT_CIRCLE)), "--speedup", "5") as s:
        m = connect(s.tcp())
        # as no autopilot streams it unasked: nothing until a client asks for it (5 s simulated)
        assert recv(m, "OBSTACLE_DISTANCE", 1.0) is None
        assert set_rate(m, mav.MAVLINK_MSG_ID_OBSTACLE_DISTANCE, 10) == 0
        od = recv(m, "OBSTACLE_DISTANCE")
        assert od.frame == mav.MAV_FRAME_BODY_FRD
        hit = [i for i, d in enumerate(od.distances) if d <= od.max_distance]
        assert hit
        for i in hit:  # clockwise from the nose: right is positive
            assert od.angle_offset + i * od.increment_f > 0
        # the nearest reading is toward the centre (bearing atan2(30, 5) = 80.5 degrees)
        nearest = min(hit, key=lambda i: od.distances[i])
        assert od.angle_offset + nearest * od.increment_f == pytest.approx(80.5, abs=3)
        assert od.distances[nearest] == pytest.approx((math.hypot(5, 30) - 8) * 100, abs=30)
        m.close()


def lockstep_run(tmp_path: Path) -> list[tuple[Any, ...]]:
    world = world_file(
        tmp_path,
        "vehicle: {estimate: {position_noise_m: 0.3, heading_noise_rad: 0.01}}\nsitl: {seed: 7}\n",
    )
    with sitl("--world", str(world), "--lockstep") as s:
        m = connect(s.tcp())
        local, _ = drive_circle(m, 10.0)
        m.close()
    return [(p.time_boot_ms, p.x, p.y, p.vx, p.vy) for p in local]


def test_two_lockstep_runs_give_identical_telemetry(tmp_path: Path) -> None:
    a = lockstep_run(tmp_path)
    b = lockstep_run(tmp_path)
    assert len(a) > 400
    assert a == b


def test_garbage_unknown_ids_and_other_systems_do_not_crash_it() -> None:
    with sitl("--speedup", "5") as s:
        m = connect(s.tcp())
        host, port = s.endpoint("tcpin").split(":")[1:]
        raw = socket.create_connection((host, int(port)))
        rng = np.random.default_rng(1)
        raw.sendall(rng.integers(0, 256, 20000, dtype=np.uint8).tobytes())  # noise
        raw.sendall(b"\xfd\x09\x00\x00\x00\xff\xbe")  # a truncated MAVLink 2 header
        raw.sendall(b"\xfd\xff" + os.urandom(300))  # an oversized, corrupt frame
        # a well-formed frame with an id no dialect knows
        raw.sendall(bytes([0xFD, 4, 0, 0, 0, 255, 190, 0x39, 0x30, 0x00, 1, 2, 3, 4, 0, 0]))
        raw.close()
        # a command for another system id must not arm this one
        m.mav.command_long_send(42, 1, mav.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0)
        time.sleep(0.3)
        hb = recv(m, "HEARTBEAT", 5.0)
        assert hb is not None and not hb.base_mode & mav.MAV_MODE_FLAG_SAFETY_ARMED
        assert arm(m) == mav.MAV_RESULT_ACCEPTED  # still answering
        assert s.proc.poll() is None
        m.close()


def test_lockstep_steps_on_each_answer_and_goes_on_after_a_time_out() -> None:
    """In lockstep each answered pose frame brings the next one, a frame period later in
    simulated time and no sooner; an unanswered one is given up after --lockstep-timeout
    (counted in the stop line), and time goes on one frame per time-out."""
    with sitl("--lockstep", "--lockstep-timeout", "0.2", "--duration", "60") as s:
        m = connect(s.tcp())
        assert set_rate(m, mav.MAVLINK_MSG_ID_LOCAL_POSITION_NED, 50) == mav.MAV_RESULT_ACCEPTED
        assert set_mode(m, GUIDED) == mav.MAV_RESULT_ACCEPTED
        assert arm(m) == mav.MAV_RESULT_ACCEPTED

        def answered(n: int) -> list[int]:
            stamps = []
            for _ in range(n):
                stamps.append(recv(m, "LOCAL_POSITION_NED").time_boot_ms)
                time.sleep(0.002)  # a companion's work: the answers span several time-outs
                send_velocity(m, 2.0, 0.0)
            return stamps

        first = answered(300)
        assert set(np.diff(first[10:]).tolist()) == {20}  # one frame per answer, 20 ms on
        t0 = time.monotonic()
        unanswered = []
        while time.monotonic() - t0 < 2.0:
            unanswered.append(recv(m, "LOCAL_POSITION_NED", 2.0).time_boot_ms)
        assert 3 <= len(unanswered) <= 15  # about one a time-out (0.2 s), not a free run
        assert unanswered[-1] > first[-1]
        again = answered(300)  # answering again: stepped per answer, no time-out between
        assert set(np.diff(again[10:]).tolist()) == {20}
        m.close()
        s.proc.terminate()
        _, err = s.proc.communicate(timeout=20)
    timeouts = int(re.search(r"(\d+) lockstep timeouts", err).group(1))  # type: ignore[union-attr]
    assert abs(timeouts - len(unanswered)) <= 1  # each unanswered frame once, no other
