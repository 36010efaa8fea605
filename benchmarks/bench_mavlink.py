"""MAVLink figures for `make bench`: SITL lockstep throughput (a trivial controller in
this process, the SITL a child process or on the same event loop), the real service and the
SITL in lockstep (the demo's guided part), the demo end to end (start-up included), the
service's pose-to-setpoint latency and its CPU use at 50 Hz telemetry (`vfmav run` and a
real-time SITL, two processes over loopback TCP) beside a floor client's."""

from __future__ import annotations

import asyncio
import json
import os
import resource
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from vfmav.demo import InProcessSitl, sitl_command, start_sitl, stop_sitl  # noqa: E402
from vfmav.mavlink import codec as mc  # noqa: E402

MISSION = ROOT / "configs" / "paper_path_following.yaml"


async def trivial_lockstep(seconds: float = 90.0, rate_hz: float = 50.0) -> dict[str, float]:
    """A trivial controller (constant setpoint) answering each pose frame, lockstep."""
    proc, conn = await start_sitl(str(MISSION), [], True, 1.0)
    try:
        return await _trivial(conn, seconds, rate_hz)
    finally:
        await stop_sitl(proc)


async def trivial_lockstep_in_process(
    seconds: float = 90.0, rate_hz: float = 50.0
) -> dict[str, float]:
    """The same, the SITL on this process's event loop (as `vfmav demo --lockstep` runs it):
    no other process to wake per frame."""
    sitl, conn = await InProcessSitl.start(sitl_command(str(MISSION), [], True, 1.0, []))
    try:
        out = await _trivial(conn, seconds, rate_hz)
    finally:
        await sitl.stop()
    return {k.replace("sitl_lockstep", "sitl_in_process_lockstep"): v for k, v in out.items()}


async def _trivial(conn: str, seconds: float, rate_hz: float) -> dict[str, float]:
    host, port = conn.split(":")[1:]
    reader, writer = await asyncio.open_connection(host, int(port))
    codec = mc.Codec(255, 190)
    mav = mc.mav

    def send(msg: Any) -> None:
        writer.write(codec.encode(msg))

    send(
        codec.mav.command_long_encode(
            1,
            1,
            mav.MAV_CMD_SET_MESSAGE_INTERVAL,
            0,
            mav.MAVLINK_MSG_ID_LOCAL_POSITION_NED,
            1e6 / rate_hz,
            0,
            0,
            0,
            0,
            0,
        )
    )
    send(codec.mav.command_long_encode(1, 1, mav.MAV_CMD_DO_SET_MODE, 0, 1, 15, 0, 0, 0, 0, 0))
    send(
        codec.mav.command_long_encode(
            1, 1, mav.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0
        )
    )
    t_start = None
    frames = 0
    t_sim = 0.0
    while t_sim < seconds:
        data = await reader.read(65536)
        if not data:
            break
        for m in codec.feed(data):
            if m.get_type() != "LOCAL_POSITION_NED" or m.get_srcSystem() != 1:
                continue
            t_sim = m.time_boot_ms / 1000.0
            if t_sim > 0 and t_start is None:
                t_start = time.perf_counter()
            frames += 1
            send(mc.setpoint_body_velocity(codec, m.time_boot_ms, 1, 1, 5.0, 0.1))
    wall = time.perf_counter() - (t_start or time.perf_counter())
    writer.close()
    tag = f"sitl_lockstep_90s_{rate_hz:g}hz"
    return {
        f"{tag}_wall_s": wall,
        f"{tag}_speedup_x": seconds / wall,
        f"{tag}_frames": float(frames),
    }


def demo_lockstep() -> dict[str, Any]:
    t0 = time.perf_counter()
    r = subprocess.run(
        [sys.executable, "-m", "vfmav.cli", "demo", str(MISSION), "--lockstep", "--json"],
        capture_output=True,
        text=True,
        timeout=600,
        cwd=ROOT,
    )
    wall = time.perf_counter() - t0
    m = json.loads(r.stdout)
    nlgl = subprocess.run(
        [
            sys.executable,
            "-m",
            "vfmav.cli",
            "demo",
            str(MISSION),
            "--lockstep",
            "--json",
            "--law",
            "nlgl",
        ],
        capture_output=True,
        text=True,
        timeout=600,
        cwd=ROOT,
    )
    n = json.loads(nlgl.stdout)
    speedup = {}
    if "guided_wall_s" in m:  # the real service and the SITL, in lockstep
        speedup = {"service_lockstep_90s_50hz_speedup_x": m["duration_s"] / m["guided_wall_s"]}
    return {
        **speedup,
        "demo_eq20_lockstep_total_wall_s": wall,
        "demo_eq20_vf_max_cross_track_m": m["max_cross_track_m"],
        "demo_eq20_nlgl_max_cross_track_m": n["max_cross_track_m"],
        "demo_eq20_nlgl_over_vf": n["max_cross_track_m"] / m["max_cross_track_m"],
        "latency_pose_to_setpoint_p50_us": m.get("latency_p50_us"),
        "latency_pose_to_setpoint_p99_us": m.get("latency_p99_us"),
    }


def _cpu_s(pid: int) -> float:
    with open(f"/proc/{pid}/stat") as fh:
        fields = fh.read().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


async def _cpu_percent(cmd: list[str], seconds: float) -> float:
    """A client's CPU share (user + system) over ``seconds`` of steady state."""
    run = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, cwd=ROOT)
    await asyncio.sleep(5.0)  # start-up (imports, handshake) is not the steady state
    c0, t0 = _cpu_s(run.pid), time.monotonic()
    await asyncio.sleep(seconds)
    c1, t1 = _cpu_s(run.pid), time.monotonic()
    run.terminate()
    run.wait(20)
    return 100.0 * (c1 - c0) / (t1 - t0)


async def service_cpu(seconds: float = 20.0) -> dict[str, float]:
    """`vfmav run` against a real-time SITL streaming 50 Hz: the service's CPU share; and,
    against the same SITL, the floor: a client that only reads the poses and answers them."""
    out = {}
    for key, client in (
        (
            "service_cpu_percent_of_one_core_at_50hz",
            [
                sys.executable,
                "-m",
                "vfmav.cli",
                "run",
                str(MISSION),
                "--connect",
                "CONN",
                "--arm",
                "--set-mode",
                "--set",
                "sim.duration_s=600",
            ],
        ),
        (
            "floor_client_cpu_percent_at_50hz",
            [sys.executable, str(ROOT / "benchmarks" / "floor_client.py"), "CONN"],
        ),
    ):
        proc, conn = await start_sitl(str(MISSION), ["sim.duration_s=600"], False, 1.0)
        try:
            if key.startswith("floor"):  # armed in GUIDED, as for the service
                await _arm_guided(conn)
            cmd = [conn if c == "CONN" else c for c in client]
            out[key] = await _cpu_percent(cmd, seconds)
        finally:
            await stop_sitl(proc)
    return out


async def _arm_guided(conn: str) -> None:
    host, port = conn.split(":")[1:]
    _, writer = await asyncio.open_connection(host, int(port))
    codec = mc.Codec(250, 190)
    mav = mc.mav
    for command, p1, p2 in (
        (mav.MAV_CMD_DO_SET_MODE, 1, 15),
        (mav.MAV_CMD_COMPONENT_ARM_DISARM, 1, 0),
    ):
        writer.write(
            codec.encode(codec.mav.command_long_encode(1, 1, command, 0, p1, p2, 0, 0, 0, 0, 0))
        )
    await writer.drain()
    await asyncio.sleep(0.5)
    writer.close()


def run() -> dict[str, Any]:
    out: dict[str, Any] = {}
    out.update(asyncio.run(trivial_lockstep(rate_hz=50.0)))
    out.update(asyncio.run(trivial_lockstep(rate_hz=10.0)))
    out.update(asyncio.run(trivial_lockstep_in_process(rate_hz=50.0)))
    out.update(demo_lockstep())
    out.update(asyncio.run(service_cpu()))
    out["bench_self_max_rss_mb"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    return out


if __name__ == "__main__":
    print(json.dumps(run(), indent=2))
