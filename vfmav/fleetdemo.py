"""``vfmav fleet-demo FLEET.yaml``: the built-in SITL with every vehicle of a fleet file and one
guidance service per vehicle, all on this process's event loop, every byte through real
loopback TCP sockets and both codecs (as ``vfmav demo`` does for one vehicle in lockstep).
Each service locks onto its own vehicle's system id, arms it, asks for GUIDED, flies its
mission and hears the others' GLOBAL_POSITION_INT as the SITL routes them."""

from __future__ import annotations

import asyncio
import logging
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path as FsPath
from typing import Any

import numpy as np

from vfmav import fleetsim
from vfmav.fleet import Fleet
from vfmav.guidance import build
from vfmav.mavlink.link import endpoint
from vfmav.service import GuidanceService, Options

log = logging.getLogger(__name__)


@dataclass
class FleetDemoResult:
    fleet: Fleet
    services: list[GuidanceService]
    server: Any
    """The SITL's :class:`sitl.fleet.FleetServer` (separation, collisions, true tracks)."""
    metrics: dict[str, dict[str, Any]]
    """Each vehicle's metrics (its service's, and how it came back after a conflict)."""
    errors: dict[str, str]
    """Vehicles whose service failed: the one-line reason."""


def vehicle_metrics(svc: GuidanceService) -> dict[str, Any]:
    """A service's metrics, with when its last traffic conflict ended and how long it took to
    be back within ``service.tolerance_m`` of its reference."""
    m = dict(svc.metrics())
    m["not_following"] = list(svc.not_following)
    m["exit_reason"] = svc.exit_reason
    m["blocked_at_s"] = svc.blocked.t_s if svc.blocked is not None else None
    if svc.log.rows:
        t = svc.log.column("t_s")
        pushed = (svc.log.column("traffic_north") != 0.0) | (svc.log.column("traffic_east") != 0.0)
        error = svc.log.column("tracking_error_m")
        m.update(
            fleetsim.after_conflict(
                t, error, t[pushed].tolist(), svc.scenario.mission.service.tolerance_m
            )
        )
    return m


async def run_fleet_demo(
    fleet: Fleet,
    overrides: Sequence[str],
    lockstep: bool,
    speedup: float,
    out: FsPath | None,
    autopilot: str = "ardupilot",
) -> FleetDemoResult:
    """Fly ``fleet`` (loaded with ``overrides``, which the SITL is given too). Each service's
    log lines carry its vehicle's name once :class:`~vfmav.service.shell.LabelFilter` is on
    the log's handlers (the CLI puts it there)."""
    from sitl.__main__ import create_parser
    from sitl.fleet import open_fleet_server, run_fleet_server

    argv = ["--fleet", fleet.source, "--autopilot", autopilot]
    for item in overrides:
        argv += ["--set", item]
    argv += ["--lockstep"] if lockstep else ["--speedup", str(speedup)]
    server = await open_fleet_server(create_parser().parse_args(argv), fleet)
    task = asyncio.create_task(run_fleet_server(server))
    services = []
    for member, v in zip(server.vehicles, fleet.vehicles, strict=True):
        folder = None
        if out is not None:
            folder = out / v.name
            folder.mkdir(parents=True, exist_ok=True)
        services.append(
            GuidanceService(
                build(v.mission),
                endpoint("tcp:" + member.endpoint.split(":", 1)[1]),
                Options(
                    autopilot=autopilot,
                    arm=True,
                    set_mode=True,
                    target_system=v.sysid,
                    out=folder,
                    disarm_at_end=True,
                    time_scale=1.0 if lockstep else speedup,
                    label=v.name,
                ),
            )
        )
    errors: dict[str, str] = {}
    try:
        results = await asyncio.gather(*(s.run() for s in services), return_exceptions=True)
        for v, r in zip(fleet.vehicles, results, strict=True):
            if isinstance(r, BaseException):
                errors[v.name] = str(r) or type(r).__name__
    finally:
        server.stopped.set()
        try:
            await asyncio.wait_for(task, 10.0)
        except (TimeoutError, asyncio.CancelledError):
            log.warning("the fleet SITL did not stop within 10 s")
    metrics = {v.name: vehicle_metrics(s) for v, s in zip(fleet.vehicles, services, strict=True)}
    return FleetDemoResult(fleet, services, server, metrics, errors)


def pair_minima(server: Any) -> dict[str, float]:
    return {f"{a}-{b}": d for (a, b), d in server.pair_min_separation().items()}


def tracks(result: FleetDemoResult) -> list[tuple[str, Any, np.ndarray, np.ndarray]]:
    """(name, scenario, north, east) of every vehicle's true track, for the fleet's map."""
    true = result.server.tracks()
    return [
        (v.name, s.scenario, true[v.name][:, 1], true[v.name][:, 2])
        for v, s in zip(result.fleet.vehicles, result.services, strict=True)
    ]
