"""The fleet SITL's lockstep throughput: N vehicles in one SITL (``sitl.fleet``), each answered
by a trivial in-process controller (a constant setpoint per pose frame, parsed with the
project's pymavlink codec over its own loopback TCP connection), SITL and controllers on one
event loop, as ``benchmarks/bench_mavlink.py`` measures one vehicle. No services.

Usage: bench_fleet.py [--vehicles 20] [--seconds 30] [--rate 50] [--preset ideal]
[--endpoint each|one] [--profile]
Prints one JSON line: simulated seconds per wall second (x real time) and the frame counts.
"""

from __future__ import annotations

import argparse
import asyncio
import cProfile
import json
import math
import pstats
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import yaml

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from sitl.__main__ import create_parser  # noqa: E402
from sitl.fleet import FleetServer, open_fleet_server, run_fleet_server  # noqa: E402
from vfmav.mavlink import codec as mc  # noqa: E402

mav = mc.mav


def fleet_doc(n: int, preset: str, endpoint: str, seconds: float) -> dict[str, Any]:
    """N vehicles on a 20 m grid, each circling (5 m/s, 0.1 rad/s: 50 m radius), with the
    SITL's default sensors (OBSTACLE_DISTANCE at 10 Hz over 200 m: every other vehicle is in
    range)."""
    side = math.ceil(math.sqrt(n))
    vehicles = []
    for i in range(n):
        x, y = 20.0 * (i // side), 20.0 * (i % side)
        vehicles.append(
            {
                "name": f"v{i + 1}",
                "mission": {"vehicle": {"start": {"x_m": x, "y_m": y, "heading_rad": 0.3 * i}}},
            }
        )
    return {
        "name": f"bench_{n}",
        "endpoint": endpoint,
        "body_radius_m": 0.5,
        "duration_s": seconds,
        "defaults": {
            "reference": {"segments": [{"duration_s": 1}]},
            "vehicle": {"preset": preset},
        },
        "vehicles": vehicles,
    }


class Controller:
    """Answers every pose frame of its vehicle with a constant setpoint."""

    def __init__(self, sysid: int, endpoint: str, rate_hz: float) -> None:
        self.sysid = sysid
        self.host, port = endpoint.split(":")[1:]
        self.port = int(port)
        self.rate_hz = rate_hz
        self.codec = mc.Codec(255, 190)
        self.frames = 0
        self.messages = 0

    async def run(self) -> None:
        reader, writer = await asyncio.open_connection(self.host, self.port)
        m = self.codec.mav
        for command, p1, p2 in (
            (
                mav.MAV_CMD_SET_MESSAGE_INTERVAL,
                mav.MAVLINK_MSG_ID_LOCAL_POSITION_NED,
                1e6 / self.rate_hz,
            ),
            (mav.MAV_CMD_SET_MESSAGE_INTERVAL, mav.MAVLINK_MSG_ID_ATTITUDE, 1e6 / self.rate_hz),
            (mav.MAV_CMD_DO_SET_MODE, 1, 15),
            (mav.MAV_CMD_COMPONENT_ARM_DISARM, 1, 0),
        ):
            writer.write(
                self.codec.encode(
                    m.command_long_encode(self.sysid, 1, command, 0, p1, p2, 0, 0, 0, 0, 0)
                )
            )
        while data := await _read(reader):
            for msg in self.codec.feed(data):
                self.messages += 1
                if msg.get_type() == "LOCAL_POSITION_NED" and msg.get_srcSystem() == self.sysid:
                    self.frames += 1
                    sp = mc.setpoint_body_velocity(
                        self.codec, msg.time_boot_ms, self.sysid, 1, 5.0, 0.1
                    )
                    writer.write(self.codec.encode(sp))
        writer.close()


async def _read(reader: asyncio.StreamReader) -> bytes:
    """The next bytes; none when the fleet has closed the port (a reset too: it may close
    with a setpoint unread)."""
    try:
        return await reader.read(65536)
    except ConnectionResetError:
        return b""


async def measure(
    n: int, seconds: float, rate_hz: float, preset: str, endpoint: str
) -> dict[str, Any]:
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "fleet.yaml"
        path.write_text(yaml.safe_dump(fleet_doc(n, preset, endpoint, seconds)))
        args = create_parser().parse_args(
            ["--fleet", str(path), "--lockstep", "--duration", str(seconds)]
        )
        server: FleetServer = await open_fleet_server(args)
    controllers = [Controller(v.sysid, v.endpoint, rate_hz) for v in server.vehicles]
    task = asyncio.create_task(run_fleet_server(server))
    clients = [asyncio.create_task(c.run()) for c in controllers]
    while server.t_us == 0 and not task.done():  # time starts when every vehicle is armed
        await asyncio.sleep(0.001)
    wall0, cpu0 = time.perf_counter(), time.process_time()
    await task
    wall, cpu = time.perf_counter() - wall0, time.process_time() - cpu0
    await asyncio.gather(*clients)
    frames = sum(c.frames for c in controllers)
    return {
        "vehicles": n,
        "preset": preset,
        "endpoint": endpoint,
        "rate_hz": rate_hz,
        "sim_s": server.t_s,
        "wall_s": round(wall, 3),
        "speedup_x": round(server.t_s / wall, 2),
        "cpu_s": round(cpu, 3),
        "pose_frames": frames,
        "us_per_pose_frame": round(wall / max(frames, 1) * 1e6, 1),
        "messages_parsed": sum(c.messages for c in controllers),
        "lockstep_misses": server.lockstep_misses,
        "collisions": server.collisions,
    }


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--vehicles", type=int, default=20)
    p.add_argument("--seconds", type=float, default=30.0)
    p.add_argument("--rate", type=float, default=50.0)
    p.add_argument("--preset", default="ideal")
    p.add_argument("--endpoint", choices=["each", "one"], default="each")
    p.add_argument("--profile", action="store_true")
    a = p.parse_args()
    run = measure(a.vehicles, a.seconds, a.rate, a.preset, a.endpoint)
    if a.profile:
        prof = cProfile.Profile()
        out = prof.runcall(asyncio.run, run)
        pstats.Stats(prof, stream=sys.stderr).sort_stats("tottime").print_stats(30)
    else:
        out = asyncio.run(run)
    print(json.dumps(out))


if __name__ == "__main__":
    main()
