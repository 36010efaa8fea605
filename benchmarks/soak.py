"""`make soak`: two simulated hours in lockstep with sensor noise and link faults.

The service runs in this process (so its memory and its loop latency are measured directly)
against the SITL as a child process. Printed as JSON: resident memory of both processes over
the run, the pose-to-setpoint latency per window, and the tracking error at the end.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import logging
import statistics
import sys
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from vfmav import mission as mission_mod  # noqa: E402
from vfmav.demo import start_sitl, stop_sitl  # noqa: E402
from vfmav.guidance import build  # noqa: E402
from vfmav.mavlink.link import endpoint  # noqa: E402
from vfmav.runlog import RunLog  # noqa: E402
from vfmav.service import GuidanceService, Options  # noqa: E402

MISSION = """
name: soak_circle
description: a 5 m/s rover circling for hours, noisy sensors, a faulty link
reference:
  mode: path
  shape: circle
  circle: {centre_m: [0, 50], radius_m: 50, clockwise: true, start_angle_rad: pi}
  speed_m_s: 5
vehicle:
  start: {x_m: 0, y_m: 0, heading_rad: 0}
  limits: {speed_max_m_s: 7, yaw_rate_max_rad_s: 1.0, accel_max_m_s2: 2}
  lags: {speed_tau_s: 0.1, yaw_rate_tau_s: 0.1}
  estimate: {position_noise_m: 0.05, velocity_noise_m_s: 0.02, heading_noise_rad: 0.005}
guidance: {k: 0.4, c: 2*sqrt(0.4)}
sitl:
  seed: 11
service: {telemetry_rate_hz: 20, status_period_s: 60}
sim: {rate_hz: 20, duration_s: DURATION}
"""
FAULTS = "loss=0.05,delay_ms=20,jitter_ms=10,duplicate=0.01,reorder=0.01,corrupt=0.01"
KEEP_ROWS = 20 * 600  # ten minutes of rows in memory; memory must not grow with the run


def rss_mb(pid: int | str = "self") -> float:
    with open(f"/proc/{pid}/status") as fh:
        for line in fh:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024.0
    return float("nan")


async def soak(duration_s: float, sample_s: float) -> dict[str, Any]:
    path = ROOT / "out" / "soak_circle.yaml"
    path.parent.mkdir(exist_ok=True)
    path.write_text(MISSION.replace("DURATION", str(duration_s)))
    scenario = build(mission_mod.load(path))
    proc, conn = await start_sitl(str(path), [], True, 1.0, ["--link-faults", FAULTS])
    svc = GuidanceService(
        scenario,
        endpoint(conn),
        Options(autopilot="ardupilot", arm=True, set_mode=True, disarm_at_end=True),
    )
    svc.log = RunLog(keep=KEEP_ROWS)
    samples: list[dict[str, float]] = []
    task = asyncio.create_task(svc.run())
    t_wall0 = time.monotonic()
    last_steps = 0
    while not task.done():
        await asyncio.sleep(sample_s)
        steps = svc.stats.steps
        recent = list(svc.stats.latencies_us)
        window = recent[-max(1, steps - last_steps) :] if steps > last_steps else []
        last_steps = steps
        rows = svc.log.rows
        samples.append(
            {
                "wall_s": time.monotonic() - t_wall0,
                "mission_t_s": svc.mission_t,
                "service_rss_mb": rss_mb(),
                "sitl_rss_mb": rss_mb(proc.pid) if proc.returncode is None else float("nan"),
                "latency_p50_us": statistics.median(window) if window else float("nan"),
                "latency_p99_us": sorted(window)[int(0.99 * (len(window) - 1))]
                if window
                else float("nan"),
                "cross_track_m": abs(rows[-1][-2]) if rows else float("nan"),
            }
        )
    await task
    await stop_sitl(proc)
    tail = [r for r in svc.log.rows if r[0] > duration_s - 600.0]
    # steady state: after the bounded run log has filled (KEEP_ROWS rows) and warm-up
    settle_s = min(KEEP_ROWS / 20.0 + 300.0, duration_s / 2)
    steady = [
        s
        for s in samples
        if s["mission_t_s"] > settle_s and s["latency_p99_us"] == s["latency_p99_us"]
    ]
    first, last = (steady[0], steady[-1]) if steady else (samples[0], samples[-1])
    return {
        "simulated_s": svc.mission_t,
        "wall_s": time.monotonic() - t_wall0,
        "steps": svc.stats.steps,
        "link_faults": FAULTS,
        "service_rss_mb_first_last_max": [
            first["service_rss_mb"],
            last["service_rss_mb"],
            max(s["service_rss_mb"] for s in samples),
        ],
        "sitl_rss_mb_first_last": [first["sitl_rss_mb"], last["sitl_rss_mb"]],
        "latency_p99_us_first_last_window": [first["latency_p99_us"], last["latency_p99_us"]],
        "latency_p50_us_first_last_window": [first["latency_p50_us"], last["latency_p50_us"]],
        "last_10_min_max_cross_track_m": max(abs(r[-2]) for r in tail) if tail else None,
        "last_10_min_rms_cross_track_m": (
            statistics.fmean(r[-2] ** 2 for r in tail) ** 0.5 if tail else None
        ),
        "stale_stops": svc.stats.stale_stops,
        "samples": samples,
    }


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("--duration", type=float, default=7200.0, help="simulated seconds")
    p.add_argument("--sample", type=float, default=5.0, help="wall seconds between samples")
    p.add_argument("--samples", action="store_true", help="print every sample too")
    args = p.parse_args()
    logging.basicConfig(level=logging.WARNING, stream=sys.stderr)
    result = asyncio.run(soak(args.duration, args.sample))
    if not args.samples:
        result.pop("samples")
    print(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
