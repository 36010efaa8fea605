"""The built-in SITL with moving obstacles and a fleet (``vfmav-sitl --fleet``): the world
at an instant, sensors seeing a moving circle and the other vehicles, each vehicle's own
port and the positions routed between them (``each``), one shared port (``one``), lockstep
across the fleet, vehicle-vehicle collisions and separation, bad input. Real sockets on
127.0.0.1, pymavlink's codec (mavutil, or the project's codec over asyncio streams for the
in-process fleet); no mocks."""

from __future__ import annotations

import asyncio
import contextlib
import copy
import itertools
import json
import math
import socket
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import yaml
from sitl_harness import (
    GUIDED,
    ROOT,
    arm,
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

from sitl.__main__ import create_parser
from sitl.fleet import FleetServer, open_fleet_server, run_fleet_server
from vfmav import mission
from vfmav.mavlink import codec as mc
from vfmav.world import Circle, Polygon, World, obstacles_from

HOME = (-35.363261, 149.165230)


# -- moving obstacles ---------------------------------------------------------------------------
def test_a_moving_circle_is_where_its_velocity_takes_it() -> None:
    c = Circle(10.0, 0.0, 1.0, -2.0, 0.5)
    assert c.moving and c.velocity == (-2.0, 0.5)
    assert c.at(3.0) == Circle(4.0, 1.5, 1.0, -2.0, 0.5)  # velocity kept
    assert c.at(0.0) == c
    square = Polygon(((20, 20), (21, 20), (21, 21)))
    w = World((c, square))
    assert w.moving
    later = w.at(3.0)
    assert later.obstacles == (c.at(3.0), square)
    assert w.at(3.0) is later  # vehicles sharing a world move it once an instant
    # a world where nothing moves is itself at any time: the static path costs nothing
    still = World((Circle(5.0, 5.0, 1.0), square))
    assert not still.moving and still.at(12.5) is still
    # seen from the origin looking north, it comes nearer as time goes
    ranges = [float(w.at(t).ray_cast(0.0, 0.0, np.array([0.0]), 50.0)[0]) for t in (0, 1, 2)]
    assert ranges[0] > ranges[1] > ranges[2]


def test_a_mission_circle_velocity_reaches_the_world() -> None:
    m = mission.from_dict(
        {
            "reference": {"segments": [{"duration_s": 1}]},
            "obstacles": [
                {"circle": {"centre_m": [10, 0], "radius_m": 1, "velocity_m_s": [-2, 0.5]}},
                {"circle": {"centre_m": [-10, 0], "radius_m": 2}},
            ],
        }
    )
    assert obstacles_from(m.obstacles) == (
        Circle(10.0, 0.0, 1.0, -2.0, 0.5),
        Circle(-10.0, 0.0, 2.0),
    )


MOVING_CIRCLE = """
vehicle: {start: {x_m: 0, y_m: 0, heading_rad: 0}}
obstacles:
  - circle: {centre_m: [30, 0], radius_m: 1, velocity_m_s: [-3, 0]}
sitl:
  distance_sensors:
    - {orientation: 0, fov_rad: 0.1, min_m: 0.2, max_m: 40, rate_hz: 10}
"""


def test_a_distance_sensor_sees_a_moving_circle_come_and_it_collides(tmp_path: Path) -> None:
    # GIVEN a circle 30 m north coming south at 3 m/s toward a vehicle standing still
    world = world_file(tmp_path, MOVING_CIRCLE)
    with sitl("--world", str(world), "--speedup", "10") as s:
        m = connect(s.tcp())
        readings: list[tuple[float, float]] = []
        texts: list[tuple[float, str]] = []
        end = time.monotonic() + 30.0
        t = 0.0
        while t < 11.5 and time.monotonic() < end:
            msg = recv(m, ["DISTANCE_SENSOR", "STATUSTEXT", "LOCAL_POSITION_NED"], 5.0)
            assert msg is not None, "telemetry stopped"
            if msg.get_type() == "LOCAL_POSITION_NED":
                t = msg.time_boot_ms / 1000.0
            elif msg.get_type() == "DISTANCE_SENSOR":
                t = msg.time_boot_ms / 1000.0
                if msg.current_distance <= msg.max_distance:
                    readings.append((t, msg.current_distance / 100.0))
            else:
                texts.append((t, str(msg.text)))
        m.close()
    # THEN the forward sensor reads its near edge where the circle is at that instant
    seen = [(t, r) for t, r in readings if 1.0 <= t <= 9.0]
    assert len(seen) > 50
    for t, r in seen:
        assert r == pytest.approx(29.0 - 3.0 * t, abs=0.02), t
    assert all(b[1] < a[1] for a, b in itertools.pairwise(seen))
    # AND it runs over the vehicle: one collision when it arrives, clear when it has passed
    hits = [t for t, text in texts if text.startswith("Collision with obstacle 0")]
    clear = [t for t, text in texts if text.startswith("Clear of obstacle 0")]
    assert len(hits) == 1 and 9.0 <= hits[0] <= 10.5, texts
    assert len(clear) == 1 and clear[0] > hits[0]


def test_circles_cast_together_give_each_circle_s_own_ranges() -> None:
    # World.ray_cast casts its circles at once (densely, or for many ordered rays only
    # along those within each circle's extent): the numbers are each circle's own
    rng = np.random.default_rng(7)
    for _ in range(2000):
        circles = [
            Circle(*rng.uniform(-60, 60, 2), float(rng.uniform(0.3, 5)))
            for _ in range(int(rng.integers(2, 20)))
        ]
        span = float(rng.choice([0.1, 1.0, 3.1, 6.0, 2 * math.pi, 9.0]))
        angles = rng.uniform(-8, 8) + np.linspace(0.0, span, int(rng.integers(1, 250)))
        if rng.random() < 0.2:
            angles = angles[::-1].copy()
        ox, oy = rng.uniform(-30, 30, 2)
        reach = float(rng.uniform(5, 200))
        dx, dy = np.cos(angles), np.sin(angles)
        best = np.full(angles.shape, np.inf)
        for c in circles:
            best = np.minimum(best, c.ray_cast(ox, oy, dx, dy))
        want = np.where(best <= reach, best, np.inf)
        got = World(tuple(circles)).ray_cast(ox, oy, angles, reach)
        assert np.array_equal(got, want)


# -- fleets ----------------------------------------------------------------------------------------
TWO = {
    "name": "two",
    "endpoint": "each",
    "body_radius_m": 0.5,
    "duration_s": 60,
    "vehicles": [
        {
            "name": "north",
            "sysid": 1,
            "mission": {
                "reference": {"segments": [{"duration_s": 1}]},
                "vehicle": {"start": {"x_m": 0, "y_m": 0, "heading_rad": 0}},
            },
        },
        {
            "name": "south",
            "sysid": 7,
            "mission": {
                "reference": {"segments": [{"duration_s": 1}]},
                "vehicle": {"start": {"x_m": 120, "y_m": -40, "heading_rad": math.pi}},
            },
        },
    ],
}
STARTS = {1: (0.0, 0.0), 7: (120.0, -40.0)}


def fleet_file(tmp: Path, doc: dict[str, Any], name: str = "fleet.yaml") -> Path:
    p = tmp / name
    p.write_text(yaml.safe_dump(doc))
    return p


@contextlib.contextmanager
def fleet_sitl(*args: str) -> Iterator[tuple[subprocess.Popen[str], dict[str, Any]]]:
    """``python -m sitl ARGS`` with its listening line (endpoints and vehicles)."""
    proc = subprocess.Popen(
        [sys.executable, "-m", "sitl", *args],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        cwd=ROOT,
    )
    try:
        assert proc.stdout is not None
        line = proc.stdout.readline()
        if not line:
            raise RuntimeError(f"SITL did not start: {proc.stderr.read() if proc.stderr else ''}")
        yield proc, json.loads(line)
    finally:
        if proc.poll() is None:
            proc.terminate()
            try:
                proc.wait(20)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()


def tcp(endpoint: str) -> str:
    return "tcp:" + endpoint.split(":", 1)[1]


def check_position(msg: Any) -> None:
    """A GLOBAL_POSITION_INT from a vehicle standing at its start: lat/lon back to NED by
    great-circle distance within 0.1 m, still, at home's altitude."""
    n, e = haversine_ne(HOME[0], HOME[1], msg.lat / 1e7, msg.lon / 1e7)
    x, y = STARTS[msg.get_srcSystem()]
    assert math.hypot(n - x, e - y) < 0.1, (msg.get_srcSystem(), n, e)
    assert (msg.vx, msg.vy, msg.relative_alt) == (0, 0, 0)


def test_each_vehicle_has_its_port_and_hears_the_others_positions(tmp_path: Path) -> None:
    with fleet_sitl("--fleet", str(fleet_file(tmp_path, TWO))) as (_, info):
        vehicles = info["vehicles"]
        assert [(v["name"], v["sysid"]) for v in vehicles] == [("north", 1), ("south", 7)]
        assert sorted(info["endpoints"]) == sorted(v["endpoint"] for v in vehicles)
        assert len(set(info["endpoints"])) == 2
        links = {}
        for v in vehicles:
            m = connect(tcp(v["endpoint"]))
            assert m.target_system == v["sysid"]  # the port's first heartbeat is its vehicle's
            links[v["sysid"]] = m
        for me, other in ((1, 7), (7, 1)):
            m = links[me]
            heard: dict[int, set[str]] = {}
            end = time.monotonic() + 3.0  # several GLOBAL_POSITION_INT of each (5 Hz)
            while time.monotonic() < end:
                msg = m.recv_match(blocking=True, timeout=0.5)
                if msg is None or msg.get_type() == "BAD_DATA":
                    continue
                heard.setdefault(msg.get_srcSystem(), set()).add(msg.get_type())
                if msg.get_type() == "GLOBAL_POSITION_INT":
                    check_position(msg)
            # the other vehicle's position comes, unchanged, and nothing else of it
            assert heard[other] == {"GLOBAL_POSITION_INT"}, heard
            assert {"HEARTBEAT", "GLOBAL_POSITION_INT", "LOCAL_POSITION_NED"} <= heard[me]
        for m in links.values():
            m.close()


def _estimate_errors(links: list[Any], seconds: float) -> list[dict[int, tuple]]:
    """Each standing vehicle's LOCAL_POSITION_NED less its true position and velocity, by
    time, the links read in turn over the same ``seconds``."""
    out: list[dict[int, tuple]] = [{} for _ in links]
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        for link, errors in zip(links, out, strict=True):
            x0, y0 = STARTS[link.target_system]
            while (msg := link.recv_match(type="LOCAL_POSITION_NED", blocking=False)) is not None:
                if msg.get_srcSystem() == link.target_system:
                    errors[msg.time_boot_ms] = (msg.x - x0, msg.y - y0, msg.vx, msg.vy)
        time.sleep(0.01)
    return out


def test_the_vehicles_of_one_seed_read_estimate_errors_of_their_own(tmp_path: Path) -> None:
    # GIVEN two standing vehicles of one noise seed (the ardupilot-rover preset's GPS and
    # heading noise), and the first one's mission flown alone
    doc = copy.deepcopy(TWO)
    for v in doc["vehicles"]:
        v["mission"]["vehicle"]["preset"] = "ardupilot-rover"
    lone = dict(doc["vehicles"][0]["mission"], name="north", sim={"duration_s": 60})
    lone_file = tmp_path / "lone.yaml"
    lone_file.write_text(yaml.safe_dump(lone))
    with (
        fleet_sitl("--fleet", str(fleet_file(tmp_path, doc))) as (_, info),
        sitl("--mission", str(lone_file)) as alone,
    ):
        links = [connect(tcp(v["endpoint"])) for v in info["vehicles"]] + [connect(alone.tcp())]
        north, south, solo = _estimate_errors(links, 2.0)
    both = sorted(set(north) & set(south))
    assert len(both) >= 10
    # THEN at each instant the two read errors of their own (the same seed gave them the same
    # draws before), of the preset's size
    assert all(max(map(abs, np.subtract(north[t], south[t]))) > 1e-4 for t in both)
    assert 0.005 < float(np.std([north[t][0] for t in both])) < 0.06
    # AND the first one reads what it reads alone, to the last bit
    alone_too = sorted(set(north) & set(solo))
    assert len(alone_too) >= 10
    assert all(north[t] == solo[t] for t in alone_too)


def test_one_port_carries_every_vehicle_and_each_answers_only_its_own(tmp_path: Path) -> None:
    path = fleet_file(tmp_path, TWO)
    with fleet_sitl("--fleet", str(path), "--set", "endpoint=one") as (_, info):
        (ep,) = info["endpoints"]
        assert [v["endpoint"] for v in info["vehicles"]] == [ep, ep]
        m = connect(tcp(ep))
        seen: dict[int, Any] = {}
        end = time.monotonic() + 5.0
        while len(seen) < 2 and time.monotonic() < end:
            msg = recv(m, "GLOBAL_POSITION_INT", 1.0)
            if msg is not None:
                check_position(msg)
                seen[msg.get_srcSystem()] = msg
        assert set(seen) == {1, 7}
        # a command to vehicle 7 arms it alone (and only 7 answers it)
        m.mav.command_long_send(7, 1, mav.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0)
        ack = recv(m, "COMMAND_ACK", 5.0, command=mav.MAV_CMD_COMPONENT_ARM_DISARM)
        assert ack is not None and ack.get_srcSystem() == 7
        assert ack.result == mav.MAV_RESULT_ACCEPTED
        armed: dict[int, bool] = {}
        end = time.monotonic() + 5.0
        while len(armed) < 2 and time.monotonic() < end:
            hb = recv(m, "HEARTBEAT", 1.0)
            if hb is not None:
                armed[hb.get_srcSystem()] = bool(hb.base_mode & mav.MAV_MODE_FLAG_SAFETY_ARMED)
        assert armed == {1: False, 7: True}
        assert recv(m, "COMMAND_ACK", 0.5) is None  # vehicle 1 did not answer it
        m.close()


def answer(m: Any, speed: float) -> Any:
    """Wait for the next pose frame and answer it with a forward-speed setpoint."""
    p = recv(m, "LOCAL_POSITION_NED", 5.0)
    assert p is not None, "no pose frame"
    send_velocity(m, speed, 0.0)
    return p


def test_lockstep_holds_time_until_every_vehicle_is_armed_in_guided(tmp_path: Path) -> None:
    with fleet_sitl("--fleet", str(fleet_file(tmp_path, TWO)), "--lockstep") as (_, info):
        a, b = (connect(tcp(v["endpoint"])) for v in info["vehicles"])
        for m in (a, b):
            assert set_rate(m, mav.MAVLINK_MSG_ID_LOCAL_POSITION_NED, 20) == 0
        assert set_mode(a, GUIDED) == 0 and arm(a) == 0
        # one vehicle armed in GUIDED, the other not: time stands still for both
        end = time.monotonic() + 1.5
        frames = 0
        while time.monotonic() < end:
            for m, start in ((a, STARTS[1]), (b, STARTS[7])):
                p = answer(m, 2.0)  # the armed one's setpoints do not move it either
                assert p.time_boot_ms == 0 and (p.x, p.y) == start
                frames += 1
        assert frames > 20  # telemetry kept coming at wall-clock rates
        assert set_mode(b, GUIDED) == 0 and arm(b) == 0
        # both: time runs, one step per answered pose frame of both
        last = [0, 0]
        for _ in range(60):
            for i, m in enumerate((a, b)):
                p = answer(m, 2.0)
                assert p.time_boot_ms >= last[i]
                last[i] = p.time_boot_ms
        assert last[0] >= 2000 and last[1] >= 2000
        assert abs(last[0] - last[1]) <= 50  # one clock
        a.close()
        b.close()


# -- the head-on collision, in process ---------------------------------------------------------
HEAD_ON = {
    "name": "head_on",
    "endpoint": "each",
    "body_radius_m": 0.5,
    "duration_s": 30,
    "defaults": {
        "reference": {"segments": [{"duration_s": 1}]},
        "sitl": {
            "distance_sensors": [
                {"orientation": 0, "fov_rad": 0.1, "min_m": 0.2, "max_m": 40, "rate_hz": 10}
            ],
            "obstacle_distance": {"enabled": False},
        },
    },
    # shared by both: a circle crossing north's way eastward, over it at t = 2 s
    "obstacles": [{"circle": {"centre_m": [4, -10], "radius_m": 1, "velocity_m_s": [0, 5]}}],
    "vehicles": [
        {"name": "north", "sysid": 1, "mission": {"vehicle": {"start": {"heading_rad": 0}}}},
        {
            "name": "south",
            "sysid": 2,
            "mission": {"vehicle": {"start": {"x_m": 20, "heading_rad": math.pi}}},
        },
    ],
}


async def read(reader: asyncio.StreamReader) -> bytes:
    """The next bytes; none once the fleet has closed the port (a reset too: it may close
    with a setpoint unread)."""
    try:
        return await reader.read(65536)
    except ConnectionResetError:
        return b""


class Driver:
    """A companion on one vehicle's port: GUIDED, armed, a constant speed answering every
    pose frame until the fleet closes the port; it keeps what it hears."""

    def __init__(self, endpoint: str, sysid: int, speed: float) -> None:
        self.host, port = endpoint.split(":")[1:]
        self.port = int(port)
        self.sysid, self.speed = sysid, speed
        self.codec = mc.Codec(255, 190)
        self.sensor: list[tuple[float, float]] = []
        self.texts: list[str] = []
        self.others: set[int] = set()

    async def run(self) -> None:
        reader, writer = await asyncio.open_connection(self.host, self.port)
        m = self.codec.mav
        for command, p1, p2 in (
            (mav.MAV_CMD_SET_MESSAGE_INTERVAL, mav.MAVLINK_MSG_ID_LOCAL_POSITION_NED, 50_000),
            (mav.MAV_CMD_DO_SET_MODE, 1, GUIDED),
            (mav.MAV_CMD_COMPONENT_ARM_DISARM, 1, 0),
        ):
            msg = m.command_long_encode(self.sysid, 1, command, 0, p1, p2, 0, 0, 0, 0, 0)
            writer.write(self.codec.encode(msg))
        while data := await asyncio.wait_for(read(reader), 10.0):
            for msg in self.codec.feed(data):
                kind, src = msg.get_type(), msg.get_srcSystem()
                if src != self.sysid:
                    self.others.add(src)
                elif kind == "LOCAL_POSITION_NED":
                    sp = mc.setpoint_body_velocity(
                        self.codec, msg.time_boot_ms, self.sysid, 1, self.speed, 0.0
                    )
                    writer.write(self.codec.encode(sp))
                elif kind == "DISTANCE_SENSOR":
                    self.sensor.append((msg.time_boot_ms / 1000.0, msg.current_distance / 100.0))
                elif kind == "STATUSTEXT":
                    self.texts.append(str(msg.text))
        writer.close()


async def head_on(path: Path) -> tuple[FleetServer, list[Driver]]:
    """The fleet in this process, each vehicle driven by a :class:`Driver`, for 8 s."""
    args = create_parser().parse_args(["--fleet", str(path), "--lockstep", "--duration", "8"])
    server = await open_fleet_server(args)
    task = asyncio.create_task(run_fleet_server(server))
    drivers = [Driver(v.endpoint, v.sysid, 2.0) for v in server.vehicles]
    try:  # the fleet stops at 8 s and closes the ports: the drivers end
        await asyncio.wait_for(asyncio.gather(*(d.run() for d in drivers)), 60.0)
    finally:
        server.stopped.set()
        await asyncio.wait_for(task, 10.0)
    return server, drivers


@pytest.mark.parametrize("circle", [True, False], ids=["circle", "no_obstacle"])
def test_two_vehicles_driven_head_on_see_each_other_and_collide(
    tmp_path: Path, circle: bool
) -> None:
    # GIVEN two vehicles 20 m apart facing each other, each with a forward distance sensor,
    # driven at 2 m/s each by their own companion over their own port (lockstep), and (or
    # not) a moving circle that runs over the first one's way
    doc = HEAD_ON if circle else {k: v for k, v in HEAD_ON.items() if k != "obstacles"}
    server, drivers = asyncio.run(head_on(fleet_file(tmp_path, doc)))
    track = server.tracks()
    north, south = track["north"], track["south"]
    assert north[-1, 0] == 8.0 and server.t_s == 8.0 and np.array_equal(north[:, 0], south[:, 0])
    gap = dict(zip(north[:, 0].round(3), south[:, 1] - north[:, 1], strict=True))
    # THEN each one's forward sensor sees the other's near edge (centre distance - radius)
    for d in drivers:
        seen = [(t, r) for t, r in d.sensor if 0.5 <= t <= 4.5 and not (circle and 1.5 <= t <= 2.5)]
        assert len(seen) >= 25
        for t, r in seen:
            assert r == pytest.approx(gap[round(t, 3)] - 0.5, abs=0.011), (d.sysid, t)
        assert seen[0][1] > 17.0 and seen[-1][1] < 2.0
    # AND they collide once, head on near t = 4.75 s, each saying with whom; the circle
    # ran over the first (counted among the collisions too)
    assert server.vehicle_collisions == 1 and server.collisions == 1 + circle
    assert [m.ap.collisions for m in server.vehicles] == [int(circle), 0]
    if not circle:  # far apart, the physics steps were merged; near, every one was taken
        assert server.steps < 8 * 200 / 2
    (t_hit, a, b, dist) = server.contacts[0]
    assert (a, b) == ("north", "south") and 4.6 <= t_hit <= 4.9 and dist < 1.0
    assert server.min_separation_m < 2 * 0.5
    assert server.min_separation_pair == ("north", "south")
    assert server.pair_min_separation()[("north", "south")] == server.min_separation_m
    north_texts, south_texts = drivers[0].texts, drivers[1].texts
    assert sum(t.startswith("Collision with vehicle 2") for t in north_texts) == 1
    assert sum(t.startswith("Collision with vehicle 1") for t in south_texts) == 1
    assert any(t.startswith("Clear of vehicle 2") for t in north_texts)  # passed through
    assert sum(t.startswith("Collision with obstacle 0") for t in north_texts) == circle
    assert not any(t.startswith("Collision with obstacle") for t in south_texts)
    # AND each heard the other's position only
    assert drivers[0].others == {2} and drivers[1].others == {1}
    assert server.lockstep_misses == 0
    summary = server.summary()
    assert summary["collisions"] == 1 + circle and summary["vehicles"] == 2


# -- bad input -------------------------------------------------------------------------------------
def run_sitl(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "sitl", *args], capture_output=True, text=True, cwd=ROOT, timeout=60
    )


@pytest.mark.parametrize(
    ("change", "extra", "says"),
    [
        ({"vehicles": []}, (), "vehicles"),
        ({"colour": "red"}, (), "colour"),
        ({"endpoint": "some"}, (), "endpoint"),
        ({}, ("--endpoint", "tcpin:127.0.0.1:0"), "--endpoint cannot be used with --fleet"),
        ({}, ("--sysid", "3"), "--sysid cannot be used with --fleet"),
        ({}, ("--fleet-base-port", "65535"), "--fleet-base-port 65535"),
        ({}, ("--set", "vehicles.0.mission.reference.speed_m_s=-1"), "speed_m_s"),
        ({}, ("--speedup", "0"), "--speedup"),
        ({}, ("--set", "vehicles.1.mission.sitl.physics_rate_hz=100"), "physics_rate_hz differ"),
    ],
)
def test_bad_fleet_input_is_one_line_and_exit_2(
    tmp_path: Path, change: dict[str, Any], extra: tuple[str, ...], says: str
) -> None:
    path = fleet_file(tmp_path, {**TWO, **change})
    r = run_sitl("--fleet", str(path), *extra)
    assert r.returncode == 2, r.stderr
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("vfmav-sitl: error: "), r.stderr
    assert says in lines[0]
    assert r.stdout == ""


def test_a_fleet_and_a_mission_at_once_or_a_fleet_port_alone_are_refused(tmp_path: Path) -> None:
    path = str(fleet_file(tmp_path, TWO))
    r = run_sitl("--fleet", path, "--mission", path)  # argparse's: usage, then the error
    assert r.returncode == 2 and "not allowed with argument" in r.stderr.splitlines()[-1]
    r = run_sitl("--fleet-base-port", "5760")
    assert r.returncode == 2
    assert r.stderr.strip() == "vfmav-sitl: error: --fleet-base-port is for --fleet"


def test_a_fleet_file_that_is_missing_or_a_port_taken_is_exit_2(tmp_path: Path) -> None:
    r = run_sitl("--fleet", str(tmp_path / "missing.yaml"))
    assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = taken.getsockname()[1]
        r = run_sitl("--fleet", str(fleet_file(tmp_path, TWO)), "--fleet-base-port", str(port))
    assert r.returncode == 2
    assert r.stderr.strip().splitlines()[-1].startswith("vfmav-sitl: error: --fleet-base-port")


# -- merged physics steps ---------------------------------------------------------------------
PASSING = {
    "name": "passing",
    "endpoint": "each",
    "body_radius_m": 0.5,
    "duration_s": 60,
    "defaults": {"vehicle": {"preset": "ardupilot-rover"}},
    "vehicles": [
        {
            "name": "east",
            "mission": {
                "reference": {"segments": [{"duration_s": 1}]},
                "vehicle": {"start": {"x_m": 0, "y_m": 0, "heading_rad": 0}},
            },
        },
        {
            "name": "west",
            "mission": {
                "reference": {"segments": [{"duration_s": 1}]},
                "vehicle": {"start": {"x_m": 40, "y_m": 4.3, "heading_rad": math.pi}},
            },
        },
    ],
}


def fly_passing(
    path: Path, merge: bool, answer_until_s: float = math.inf, end_s: float = 12.0
) -> FleetServer:
    """Two ardupilot-rover vehicles armed in GUIDED, each holding 3 m/s and a slight turn,
    passing each other 4.3 m apart (never in contact), stepped sans I/O until ``end_s`` (the
    run's end, as the server's duration sets it); their companion answers each pose frame
    until ``answer_until_s``, then falls silent (the guided timeout stops them)."""
    from sitl.fleet import build
    from vfmav import fleet as fleet_mod

    server = build(fleet_mod.load(path))
    for k, m in enumerate(server.vehicles):
        ap = m.ap
        ap.armed, ap.mode, ap.end_s = True, ap.persona.guided_mode, end_s
        sp = mc.setpoint_body_velocity(ap.codec, 0, m.sysid, 1, 3.0, 0.01 * (1 - 2 * k))
        ap.target = ap.persona.setpoint(sp, ap.heading_estimate())
        ap.last_setpoint_us = 0
    while server.t_s < end_s:
        server.step(merge=merge)
        for m in server.vehicles:
            sent, m.ap.outbox = m.ap.outbox, []
            posed = any(msg.get_type() == "LOCAL_POSITION_NED" for msg, _ in sent)
            if posed and server.t_s < answer_until_s:
                m.ap.last_setpoint_us = m.ap.t_us  # the answer to the pose frame
    return server


@pytest.mark.parametrize(
    ("answer_until_s", "end_s"), [(math.inf, 12.0), (2.0, 7.0123)], ids=["answered", "silent"]
)
def test_merged_physics_steps_give_the_stepped_flight_and_its_least_separation(
    tmp_path: Path, answer_until_s: float, end_s: float
) -> None:
    # GIVEN two vehicles with inner loops (lags, dead time, integrator) that pass each other
    path = fleet_file(tmp_path, PASSING)
    # WHEN the fleet is stepped period by period, and again with its physics steps merged
    # (and, silent: the companion stops answering at 2 s and the run ends off the grid)
    stepped = fly_passing(path, False, answer_until_s, end_s)
    merged = fly_passing(path, True, answer_until_s, end_s)
    # THEN the merged run took far fewer steps (between telemetry instants, while apart)
    assert merged.steps < stepped.steps / 3
    # AND every vehicle ends when and where the stepped run put it, float for float (the
    # guided timeout, 3 s after the last answer, ends a merged step as it ends a period)
    for a, b in zip(stepped.vehicles, merged.vehicles, strict=True):
        assert a.ap.t_us == b.ap.t_us and a.ap.state == b.ap.state
        assert a.ap.timed_out == b.ap.timed_out == (answer_until_s < end_s - 3.0)
    assert stepped.t_s == pytest.approx(end_s, abs=0.005) and stepped.t_s >= end_s
    # AND the least separation, when and whose, each pair's, and the track samples are the
    # stepped run's, though the least fell inside a merged step
    if answer_until_s == math.inf:
        assert 4.0 < stepped.min_separation_m < 4.4 and stepped.vehicle_collisions == 0
    assert merged.min_separation_m == stepped.min_separation_m
    assert merged.min_separation_t_s == stepped.min_separation_t_s
    assert merged.min_separation_pair == stepped.min_separation_pair == ("east", "west")
    assert merged.pair_min_separation() == stepped.pair_min_separation()
    for name, track in stepped.tracks().items():
        assert np.array_equal(merged.tracks()[name], track)
