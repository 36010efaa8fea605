"""Start the real SITL as a process on 127.0.0.1 with ephemeral ports; talk to it with
pymavlink's own client (mavutil) and codec. No mocks of the protocol."""

from __future__ import annotations

import contextlib
import json
import math
import os
import re
import subprocess
import sys
import threading
import time
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any

os.environ.setdefault("MAVLINK20", "1")
import yaml
from pymavlink import mavutil

mav = mavutil.mavlink
ROOT = Path(__file__).resolve().parent.parent
GUIDED, HOLD, MANUAL = 15, 4, 0


class Sitl:
    def __init__(self, proc: subprocess.Popen[str], endpoints: list[str]) -> None:
        self.proc = proc
        self.endpoints = endpoints

    def endpoint(self, kind: str) -> str:
        for e in self.endpoints:
            if e.startswith(kind + ":"):
                return e
        raise KeyError(kind)

    def tcp(self) -> str:
        return "tcp:" + self.endpoint("tcpin").split(":", 1)[1]

    def udp(self) -> str:
        return "udpout:" + self.endpoint("udpin").split(":", 1)[1]


@contextlib.contextmanager
def sitl(
    *args: str, endpoints: Sequence[str] = ("tcpin:127.0.0.1:0",), timeout_s: float = 20.0
) -> Iterator[Sitl]:
    cmd = [sys.executable, "-m", "sitl", *args]
    for e in endpoints:
        cmd += ["--endpoint", e]
    proc = subprocess.Popen(
        cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=ROOT
    )
    try:
        assert proc.stdout is not None
        line = proc.stdout.readline()
        if not line:
            raise RuntimeError(f"SITL did not start: {proc.stderr.read() if proc.stderr else ''}")
        info = json.loads(line)
        yield Sitl(proc, info["endpoints"])
    finally:
        if proc.poll() is None:
            proc.terminate()
            try:
                proc.wait(timeout_s)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()


def connect(conn: str, source_system: int = 255) -> Any:
    m = mavutil.mavlink_connection(
        conn, source_system=source_system, source_component=190, autoreconnect=False
    )
    if conn.startswith("udpout"):
        m.mav.heartbeat_send(mav.MAV_TYPE_GCS, mav.MAV_AUTOPILOT_INVALID, 0, 0, 0)
    hb = m.wait_heartbeat(timeout=10)
    assert hb is not None, "no heartbeat from the SITL"
    return m


def recv(m: Any, kinds: str | list[str], timeout_s: float = 5.0, **cond: Any) -> Any:
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        msg = m.recv_match(type=kinds, blocking=True, timeout=max(0.0, end - time.monotonic()))
        if msg is None:
            break
        if all(getattr(msg, k) == v for k, v in cond.items()):
            return msg
    return None


def command(m: Any, cmd: int, *params: float, timeout_s: float = 5.0) -> int:
    p = list(params) + [0.0] * (7 - len(params))
    m.mav.command_long_send(m.target_system, 1, cmd, 0, *p)
    ack = recv(m, "COMMAND_ACK", timeout_s, command=cmd)
    assert ack is not None, f"no COMMAND_ACK for {cmd}"
    return int(ack.result)


def set_mode(m: Any, mode: int) -> int:
    return command(m, mav.MAV_CMD_DO_SET_MODE, mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, mode)


def arm(m: Any, on: bool = True) -> int:
    return command(m, mav.MAV_CMD_COMPONENT_ARM_DISARM, 1.0 if on else 0.0)


def set_rate(m: Any, msg_id: int, hz: float) -> int:
    return command(m, mav.MAV_CMD_SET_MESSAGE_INTERVAL, msg_id, 1e6 / hz)


def send_velocity(m: Any, speed: float, yaw_rate: float, frame: int = 8, mask: int = 1479) -> None:
    m.mav.set_position_target_local_ned_send(
        0, m.target_system, 1, frame, mask, 0, 0, 0, speed, 0, 0, 0, 0, 0, 0, yaw_rate
    )


def world_file(tmp: Path, text: str) -> Path:
    p = tmp / "world.yaml"
    p.write_text(text)
    return p


def haversine_ne(lat0: float, lon0: float, lat: float, lon: float) -> tuple[float, float]:
    """North/east of a point from home by great-circle distance and initial bearing (sphere
    of 6371 km): an independent check of the SITL's projection."""
    r = 6371000.0
    p0, p1 = math.radians(lat0), math.radians(lat)
    dl = math.radians(lon - lon0)
    a = math.sin((p1 - p0) / 2) ** 2 + math.cos(p0) * math.cos(p1) * math.sin(dl / 2) ** 2
    d = 2 * r * math.asin(math.sqrt(a))
    brg = math.atan2(
        math.sin(dl) * math.cos(p1),
        math.cos(p0) * math.sin(p1) - math.sin(p0) * math.cos(p1) * math.cos(dl),
    )
    return d * math.cos(brg), d * math.sin(brg)


def circle_mission(name: str, service: str = "") -> str:
    """A rover circling at 4 m/s for ten minutes: a mission for the live-service tests."""
    return f"""
name: {name}
reference:
  mode: path
  shape: circle
  circle: {{centre_m: [0, 40], radius_m: 40, clockwise: true, start_angle_rad: pi}}
  speed_m_s: 4
vehicle:
  start: {{x_m: 0, y_m: 0, heading_rad: 0}}
  limits: {{speed_max_m_s: 6, yaw_rate_max_rad_s: 1.0, accel_max_m_s2: 3}}
guidance: {{k: 0.4, c: 2*sqrt(0.4)}}
sim: {{rate_hz: 20, duration_s: 600}}
service: {{telemetry_rate_hz: 20, status_period_s: 1{", " + service if service else ""}}}
"""


CLI = (sys.executable, "-m", "vfmav.cli")
"""The ``vfmav`` command as the tests run it (this checkout's package)."""


def cli(*args: str, timeout_s: float = 300.0) -> subprocess.CompletedProcess[str]:
    """Run ``vfmav ARGS...`` to its end; its exit status, stdout and stderr."""
    return subprocess.run(
        [*CLI, *args], capture_output=True, text=True, timeout=timeout_s, cwd=ROOT
    )


def cli_process(*args: str) -> subprocess.Popen[str]:
    """Start ``vfmav ARGS...`` with stdout and stderr piped (the caller ends it)."""
    return subprocess.Popen(
        [*CLI, *args], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=ROOT
    )


def demo(name: str, *extra: str) -> dict[str, Any]:
    """``vfmav demo configs/NAME.yaml --lockstep --json EXTRA...``: its metrics. The exit
    status must say what the metrics say: 0 on track and followed, 4 otherwise."""
    r = cli("demo", str(ROOT / "configs" / f"{name}.yaml"), "--lockstep", "--json", *extra)
    assert r.returncode in (0, 4), r.stderr[-3000:]
    out: dict[str, Any] = json.loads(r.stdout)
    honest = out["on_track"] and not out["not_following"]
    assert r.returncode == (0 if honest else 4), r.stderr[-3000:]
    if "--link-faults" not in extra:  # every pose frame was answered: none waited in vain
        assert " 0 lockstep timeouts" in r.stderr, r.stderr[-3000:]
    return out


# A car (the ArduPilot rover preset: it cannot turn where it stands) on a straight path north
# at 3 m/s, seeing through a 20 m scanner; the obstacles are the test's.
LAYOUT = """
name: layout
reference:
  mode: path
  shape: waypoints
  waypoints_m: [[0, 0], [200, 0]]
  speed_m_s: 3
  spacing_m: 0.25
vehicle:
  preset: ardupilot-rover
  start: {x_m: 0, y_m: 0, heading_rad: 0, speed_m_s: 0}
guidance: {law: vf, k: 0.4, c: 2*sqrt(0.4)}
avoidance:
  enabled: true
  k_o: 10
  d_saf_m: 3
  scanner: {range_m: 20}
sitl: {proximity: ardupilot}
sim: {rate_hz: 25, duration_s: 75}
service: {telemetry_rate_hz: 25}
"""


def layout(tmp: Path, obstacles: list[dict[str, object]], **avoidance: object) -> Path:
    """:data:`LAYOUT` with these obstacles (and avoidance settings), as a mission file."""
    doc = yaml.safe_load(LAYOUT)
    doc["obstacles"] = obstacles
    doc["avoidance"].update(avoidance)
    path = tmp / "layout.yaml"
    path.write_text(yaml.safe_dump(doc))
    return path


# -- MAVProxy, the stock ArduPilot ground station, as a process ----------------------------
class MavProxy:
    """MAVProxy as a process: commands on its stdin (the interactive shell reads a pipe as
    well as a terminal), everything it prints collected from its stdout by a thread."""

    def __init__(self, proc: subprocess.Popen[bytes]) -> None:
        self.proc = proc
        self.out = ""
        self._cond = threading.Condition()
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()

    def _read(self) -> None:
        assert self.proc.stdout is not None
        fd = self.proc.stdout.fileno()
        while chunk := os.read(fd, 4096):  # partial lines too: the prompt has no newline
            with self._cond:
                self.out += chunk.decode(errors="replace")
                self._cond.notify_all()
        with self._cond:
            self._cond.notify_all()

    def send(self, line: str) -> None:
        assert self.proc.stdin is not None
        self.proc.stdin.write(line.encode() + b"\n")
        self.proc.stdin.flush()

    def close_stdin(self) -> None:
        assert self.proc.stdin is not None
        self.proc.stdin.close()

    def expect(self, pattern: str, start: int = 0, timeout_s: float = 10.0) -> re.Match[str]:
        """The first match of pattern (multiline) in the output from offset start."""
        rx = re.compile(pattern, re.MULTILINE)
        end = time.monotonic() + timeout_s
        with self._cond:
            while True:
                found = rx.search(self.out, start)
                if found:
                    return found
                left = end - time.monotonic()
                if left <= 0 or (self.proc.poll() is not None and not self._reader.is_alive()):
                    raise AssertionError(f"MAVProxy never printed {pattern!r}:\n{self.out}")
                self._cond.wait(min(left, 0.2))

    def mark(self) -> int:
        with self._cond:
            return len(self.out)


@contextlib.contextmanager
def mavproxy(master: str, tmp: Path) -> Iterator[MavProxy]:
    script = Path(sys.executable).with_name("mavproxy.py")
    entry = [str(script)] if script.is_file() else ["-m", "MAVProxy.mavproxy"]
    env = {k: v for k, v in os.environ.items() if k not in ("DISPLAY", "WAYLAND_DISPLAY")}
    # HOME: MAVProxy reads and writes ~/.mavproxy, the terrain module ~/.tilecache
    env.update(HOME=str(tmp), MPLBACKEND="Agg", PYTHONUNBUFFERED="1")
    cmd = [sys.executable, *entry, "--master", master, "--state-basedir", str(tmp / "state")]
    pipe = subprocess.PIPE
    proc = subprocess.Popen(
        cmd, stdin=pipe, stdout=pipe, stderr=subprocess.STDOUT, cwd=tmp, env=env
    )
    mp = MavProxy(proc)
    try:
        yield mp
    finally:
        # EOF first: a SIGTERM alone leaves the shell blocked reading stdin
        with contextlib.suppress(OSError):
            mp.close_stdin()
        for stop in (None, proc.terminate, proc.kill):
            if stop is not None and proc.poll() is None:
                stop()
            with contextlib.suppress(subprocess.TimeoutExpired):
                proc.wait(5)
        mp._reader.join(5)
        assert proc.stdout is not None
        proc.stdout.close()
