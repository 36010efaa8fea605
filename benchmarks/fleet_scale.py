"""A fleet at scale: N rovers (10 head-on pairs for 20) in one SITL in lockstep, one real
guidance service per vehicle (as ``vfmav fleet-demo`` runs them), over loopback TCP.

The set-ups, each timed on the wall clock against the simulated time flown:

* ``one process``: the fleet SITL and the N services on one event loop (``vfmav fleet-demo``);
* ``SITL child``: the fleet SITL a child process (``python -m sitl --fleet ... --lockstep``),
  the N services here; this process's CPU time is then the services' alone, which gives each
  service's CPU per simulated second;
* ``real time`` (``--only real-time``): the same in real time, which gives each service's
  CPU as ``make bench`` measures the single vehicle's (``vfmav run`` at 50 Hz in real time,
  where every pose is a cold wake-up).

* ``workers`` (``--only workers [--workers 2]``): the SITL a child process and the services
  spread over that many more (in a fleet each service has a companion computer of its own).

Usage: fleet_scale.py [--vehicles 20] [--seconds 40] [--rate 50] [--only one|child|workers]
[--runs N]
Prints the figures and one JSON line; a run with a collision or a service error is said.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import resource
import statistics
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import yaml

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from vfmav import fleet as fleet_mod  # noqa: E402
from vfmav.fleetdemo import run_fleet_demo  # noqa: E402
from vfmav.guidance import build  # noqa: E402
from vfmav.mavlink.link import endpoint  # noqa: E402
from vfmav.service import GuidanceService, Options  # noqa: E402

LANE_M = 25.0
LENGTH_M = 150.0


def fleet_doc(n: int, seconds: float, rate_hz: float) -> dict[str, Any]:
    """N rovers in head-on pairs on parallel lanes LANE_M apart, each pair meeting mid-lane."""
    vehicles = []
    for i in range(n):
        lane, back = divmod(i, 2)
        y = LANE_M * lane
        a, b = (0.0, LENGTH_M) if not back else (LENGTH_M, 0.0)
        vehicles.append(
            {
                "name": f"r{i + 1}",
                "mission": {
                    "reference": {"waypoints_m": [[a, y], [b, y]]},
                    "vehicle": {
                        "start": {
                            "x_m": a,
                            "y_m": y,
                            "heading_rad": 0.0 if not back else 3.141592653589793,
                            "speed_m_s": 5,
                        }
                    },
                },
            }
        )
    return {
        "name": f"fleet_scale_{n}",
        "endpoint": "each",
        "body_radius_m": 0.5,
        "duration_s": seconds,
        "defaults": {
            "reference": {"mode": "path", "shape": "waypoints", "speed_m_s": 5},
            "vehicle": {"preset": "ardupilot-rover", "limits": {"speed_max_m_s": 7}},
            "guidance": {"k": 1.5, "c": "2*sqrt(1.5)", "feedforward": "reference-acceleration"},
            "avoidance": {"k_o": 6, "d_saf_m": 3},
            "sim": {"rate_hz": rate_hz},
            "service": {"telemetry_rate_hz": rate_hz, "gcs_rate_hz": 0},
        },
        "vehicles": vehicles,
    }


def _cpu_s() -> float:
    r = resource.getrusage(resource.RUSAGE_SELF)
    return r.ru_utime + r.ru_stime


def _guided_s(services: list[GuidanceService]) -> float:
    return float(max((s.log.column("t_s")[-1] for s in services if s.log.rows), default=0.0))


def _guided_wall_s(services: list[GuidanceService]) -> float:
    """Wall time from the first guidance step of any service to the last of any."""
    first = [s.stats.first_step_wall for s in services if s.stats.first_step_wall is not None]
    last = [s.stats.last_step_wall for s in services if s.stats.last_step_wall is not None]
    return max(last) - min(first) if first and last else float("nan")


async def one_process(fl: fleet_mod.Fleet) -> dict[str, Any]:
    wall0, cpu0 = time.perf_counter(), _cpu_s()
    r = await run_fleet_demo(fl, [], True, 1.0, None)
    wall, cpu = time.perf_counter() - wall0, _cpu_s() - cpu0
    flown = _guided_s(r.services)
    guided = _guided_wall_s(r.services)
    return {
        "set_up": "one process",
        "simulated_s": flown,
        "wall_s": wall,
        "x_real_time": flown / wall,
        "guided_wall_s": guided,
        "x_real_time_guided": flown / guided,
        "cpu_s": cpu,
        "collisions": r.server.collisions,
        "min_separation_m": r.server.min_separation_m,
        "errors": r.errors,
    }


async def sitl_child(fl: fleet_mod.Fleet, path: Path, lockstep: bool = True) -> dict[str, Any]:
    proc = await asyncio.create_subprocess_exec(
        sys.executable,
        "-m",
        "sitl",
        "--fleet",
        str(path),
        *(["--lockstep"] if lockstep else ["--speedup", "1"]),
        stdout=asyncio.subprocess.PIPE,
        stderr=asyncio.subprocess.DEVNULL,
        cwd=ROOT,
    )
    assert proc.stdout is not None
    info = json.loads(await proc.stdout.readline())
    ports = {v["name"]: v["endpoint"] for v in info["vehicles"]}
    services = _services(fl, ports, {v.name for v in fl.vehicles})
    wall0, cpu0 = time.perf_counter(), _cpu_s()
    results = await asyncio.gather(*(s.run() for s in services), return_exceptions=True)
    wall, cpu = time.perf_counter() - wall0, _cpu_s() - cpu0
    proc.terminate()
    await proc.wait()
    flown = _guided_s(services)
    guided = _guided_wall_s(services)
    poses = sum(s.core.counters.steps for s in services)
    errors = {
        v.name: str(x)
        for v, x in zip(fl.vehicles, results, strict=True)
        if isinstance(x, BaseException)
    }
    set_up = "SITL child" if lockstep else "real time"
    return _figures(set_up, flown, wall, guided, cpu, len(services), poses, errors)


def _figures(
    set_up: str,
    flown: float,
    wall: float,
    guided: float,
    cpu: float,
    services: int,
    poses: int,
    errors: dict[str, Any],
) -> dict[str, Any]:
    """One set-up's figures: x real time (with start-up and guided only), the services' CPU."""
    return {
        "set_up": set_up,
        "simulated_s": flown,
        "wall_s": wall,
        "x_real_time": flown / wall,
        "guided_wall_s": guided,
        "x_real_time_guided": flown / guided,
        "services_cpu_s": cpu,
        "service_cpu_pct_of_simulated_time": 100.0 * cpu / services / flown,
        "service_cpu_us_per_pose": 1e6 * cpu / poses if poses else None,
        "errors": errors,
    }


def _services(fl: fleet_mod.Fleet, ports: dict[str, str], names: set[str]) -> list[Any]:
    return [
        GuidanceService(
            build(v.mission),
            endpoint("tcp:" + ports[v.name].split(":", 1)[1]),
            Options(arm=True, set_mode=True, target_system=v.sysid, disarm_at_end=True),
        )
        for v in fl.vehicles
        if v.name in names
    ]


async def worker(path: Path, ports: dict[str, str], names: set[str]) -> None:
    """One of ``--workers`` processes: the services of ``names``; one JSON line of figures."""
    fl = fleet_mod.load(path)
    services = _services(fl, ports, names)
    cpu0 = _cpu_s()
    results = await asyncio.gather(*(s.run() for s in services), return_exceptions=True)
    first = [s.stats.first_step_wall for s in services if s.stats.first_step_wall is not None]
    last = [s.stats.last_step_wall for s in services if s.stats.last_step_wall is not None]
    print(
        json.dumps(
            {
                "cpu_s": _cpu_s() - cpu0,
                "poses": sum(s.core.counters.steps for s in services),
                "flown_s": _guided_s(services),
                "first_step": min(first, default=None),  # perf_counter: the system's monotonic
                "last_step": max(last, default=None),
                "errors": [str(x) for x in results if isinstance(x, BaseException)],
            }
        ),
        flush=True,
    )


async def sitl_and_workers(fl: fleet_mod.Fleet, path: Path, workers: int) -> dict[str, Any]:
    """The SITL a child process and the services spread over ``workers`` more (on a fleet's
    companions each service has a computer of its own)."""
    sitl_proc = await asyncio.create_subprocess_exec(
        sys.executable, "-m", "sitl", "--fleet", str(path), "--lockstep",
        stdout=asyncio.subprocess.PIPE, stderr=asyncio.subprocess.DEVNULL, cwd=ROOT,
    )  # fmt: skip
    assert sitl_proc.stdout is not None
    info = json.loads(await sitl_proc.stdout.readline())
    ports = {v["name"]: v["endpoint"] for v in info["vehicles"]}
    names = [v.name for v in fl.vehicles]
    wall0 = time.perf_counter()
    procs = []
    for k in range(workers):
        argv = ["--worker", str(path), "--ports", json.dumps(ports), "--names"]
        argv.append(",".join(names[k::workers]))
        procs.append(
            await asyncio.create_subprocess_exec(
                sys.executable, __file__, *argv, stdout=asyncio.subprocess.PIPE, cwd=ROOT
            )
        )
    outs = [json.loads((await w.communicate())[0].decode().strip().splitlines()[-1]) for w in procs]
    wall = time.perf_counter() - wall0
    sitl_proc.terminate()
    await sitl_proc.wait()
    flown = max(o["flown_s"] for o in outs)
    guided = max(o["last_step"] for o in outs) - min(o["first_step"] for o in outs)
    cpu, poses = sum(o["cpu_s"] for o in outs), sum(o["poses"] for o in outs)
    errors = {str(k): o["errors"] for k, o in enumerate(outs) if o["errors"]}
    return _figures(f"{workers} workers", flown, wall, guided, cpu, len(names), poses, errors)


def _args() -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--vehicles", type=int, default=20)
    p.add_argument("--seconds", type=float, default=40.0)
    p.add_argument("--rate", type=float, default=50.0)
    p.add_argument("--only", choices=["one", "child", "real-time", "workers"])
    p.add_argument("--workers", type=int, default=2, help="service processes for --only workers")
    p.add_argument("--runs", type=int, default=1, help="each set-up this many times, in turn")
    p.add_argument("--worker", type=Path, help=argparse.SUPPRESS)
    p.add_argument("--ports", help=argparse.SUPPRESS)
    p.add_argument("--names", help=argparse.SUPPRESS)
    return p.parse_args()


def set_ups(args: argparse.Namespace, fl: fleet_mod.Fleet, path: Path) -> list[dict[str, Any]]:
    """One run of each set-up asked for, its JSON line printed as it ends."""
    out = []
    if args.only in (None, "one"):
        print(f"{args.vehicles} vehicles, SITL and services on one event loop ...", flush=True)
        out.append(asyncio.run(one_process(fl)))
        print(json.dumps(out[-1]), flush=True)
    if args.only in (None, "child"):
        print(f"{args.vehicles} vehicles, the SITL a child process ...", flush=True)
        out.append(asyncio.run(sitl_child(fl, path)))
        print(json.dumps(out[-1]), flush=True)
    if args.only == "workers":
        print(
            f"{args.vehicles} vehicles, the SITL a child process, the services in "
            f"{args.workers} more ...",
            flush=True,
        )
        out.append(asyncio.run(sitl_and_workers(fl, path, args.workers)))
        print(json.dumps(out[-1]), flush=True)
    if args.only == "real-time":  # each service's CPU as the single-vehicle bench has it
        print(f"{args.vehicles} vehicles in real time, the SITL a child process ...", flush=True)
        out.append(asyncio.run(sitl_child(fl, path, lockstep=False)))
        print(json.dumps(out[-1]), flush=True)
    return out


def main() -> None:
    args = _args()
    if args.worker is not None:
        asyncio.run(worker(args.worker, json.loads(args.ports), set(args.names.split(","))))
        return
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "fleet_scale.yaml"
        path.write_text(yaml.safe_dump(fleet_doc(args.vehicles, args.seconds, args.rate)))
        fl = fleet_mod.load(path)
        out = [r for _ in range(max(1, args.runs)) for r in set_ups(args, fl, path)]
    for r in out:
        print(
            f"{r['set_up']:12s} {args.vehicles} vehicles at {args.rate:g} Hz: "
            f"{r['simulated_s']:.1f} s flown in {r['wall_s']:.2f} s = {r['x_real_time']:.1f}x "
            f"real time with start-up, {r['x_real_time_guided']:.1f}x guided (aim 10x)"
            + (
                f"; each service {r['service_cpu_pct_of_simulated_time']:.2f}% of a core per "
                f"simulated second, {r['service_cpu_us_per_pose']:.0f} us a pose"
                if "service_cpu_us_per_pose" in r
                else ""
            )
        )
        if r.get("errors") or r.get("collisions"):
            print(f"  NOT CLEAN: {r.get('errors')} collisions {r.get('collisions')}")
    if args.runs > 1:  # this VM's speed moves within minutes: the spread, not one figure
        for name in dict.fromkeys(r["set_up"] for r in out):
            xs = sorted(r["x_real_time_guided"] for r in out if r["set_up"] == name)
            print(
                f"{name:12s} guided over {len(xs)} runs: median {statistics.median(xs):.1f}x, "
                f"{xs[0]:.1f}-{xs[-1]:.1f}x (aim 10x)"
            )


if __name__ == "__main__":
    main()
