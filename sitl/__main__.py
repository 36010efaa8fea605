"""``vfmav-sitl`` / ``python -m sitl``: the built-in MAVLink unicycle SITL.

Prints one JSON line on stdout when its endpoints are open
(``{"event": "listening", "endpoints": [...]}``, with the real ports when 0 was asked) and
logs to stderr. Bad input is one line on stderr and exit status 2. With ``--fleet
FLEET.yaml`` it runs a fleet (:mod:`sitl.fleet`); its line also lists the vehicles
(``"vehicles": [{"name", "sysid", "endpoint"}, ...]``).
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import json
import logging
import math
import signal
import sys
from collections.abc import Sequence

from sitl.autopilot import Autopilot, config_from
from sitl.faults import LinkFaults
from sitl.server import Pacing, SitlServer
from sitl.server import UserError as UserError  # bad input (also vfmav.demo's)
from sitl.worldfile import load_world
from vfmav.fleet import Fleet
from vfmav.geo import Home
from vfmav.mavlink import codec as mc
from vfmav.mavlink.link import Endpoint, LinkError, endpoint, parse
from vfmav.mavlink.signing import KeyFileError

log = logging.getLogger("sitl")
DEFAULT_ENDPOINTS = ("tcpin:127.0.0.1:5760", "udpout:127.0.0.1:14550")


def create_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="vfmav-sitl",
        description="MAVLink unicycle SITL (ArduPilot-Rover-like, or PX4-rover-like).",
    )
    src = p.add_mutually_exclusive_group()
    src.add_argument("--mission", help="mission YAML: vehicle start, obstacles, sitl block")
    src.add_argument("--world", help="world YAML (vehicle, obstacles, sitl; no reference)")
    src.add_argument(
        "--fleet", help="fleet YAML: several vehicles (and moving obstacles) in one SITL"
    )
    p.add_argument(
        "--set",
        dest="overrides",
        action="append",
        default=[],
        metavar="dotted.key=value",
        help="override a mission field (with --fleet: a fleet field, or one of every "
        "vehicle's missions)",
    )
    p.add_argument("--home", help="LAT,LON,ALT[,YAW_DEG]: geodetic origin (and heading)")
    p.add_argument(
        "--endpoint",
        action="append",
        default=[],
        help="tcpin:H:P, udpout:H:P, udpin:H:P (repeatable); default "
        + " and ".join(DEFAULT_ENDPOINTS),
    )
    p.add_argument("--speedup", type=float, default=1.0, help="faster than real time")
    p.add_argument(
        "--lockstep", action="store_true", help="in GUIDED, wait for the reply to each pose frame"
    )
    p.add_argument(
        "--lockstep-timeout",
        type=float,
        default=0.25,
        metavar="S",
        help="wall seconds to wait for a reply in lockstep",
    )
    p.add_argument(
        "--link-faults",
        metavar="SPEC",
        default="",
        help="loss=P,delay_ms=D,jitter_ms=J,duplicate=P,reorder=P,corrupt=P",
    )
    p.add_argument("--duration", type=float, metavar="S", help="stop after S simulated s")
    p.add_argument("--sysid", type=int, help="MAVLink system id (default 1)")
    p.add_argument(
        "--fleet-base-port",
        type=int,
        default=0,
        metavar="P",
        help="--fleet: TCP ports P, P+1, ... on 127.0.0.1 (endpoint each) or P (one); "
        "default 0: ephemeral ports",
    )
    p.add_argument(
        "--autopilot",
        choices=["ardupilot", "px4"],
        default="ardupilot",
        help="personality: ArduPilot Rover (GUIDED, yaw-rate setpoints) or a PX4 rover "
        "(OFFBOARD, steers to the velocity's bearing, ignores the yaw rate)",
    )
    p.add_argument("--seed", type=int, help="noise seed (default: the mission's)")
    p.add_argument(
        "--signing-key",
        metavar="FILE",
        help="MAVLink 2 signing: 32 raw bytes or a passphrase (hashed as MAVProxy does); "
        "sign everything, accept only correctly signed messages",
    )
    p.add_argument("-v", "--verbose", action="store_true")
    return p


def _home(text: str | None) -> tuple[Home | None, float | None]:
    if text is None:
        return None, None
    parts = text.split(",")
    try:
        values = [float(x) for x in parts]
    except ValueError:
        raise UserError(f"--home {text!r}: expected LAT,LON,ALT[,YAW_DEG] numbers") from None
    if not all(math.isfinite(v) for v in values):
        raise UserError(f"--home {text!r}: expected LAT,LON,ALT[,YAW_DEG] finite numbers")
    if len(values) not in (3, 4) or not (-90 <= values[0] <= 90 and -180 <= values[1] <= 180):
        raise UserError(f"--home {text!r}: expected LAT,LON,ALT[,YAW_DEG] in range")
    return Home(values[0], values[1], values[2]), values[3] if len(values) == 4 else None


def load(args: argparse.Namespace) -> Autopilot:
    from dataclasses import replace

    from sitl.fleet import check_pacing
    from vfmav import mission as mission_mod

    path = args.mission or args.world
    if args.overrides and not args.mission:
        why = "a --world file takes no overrides" if args.world else "there is no mission file"
        raise UserError(f"--set {args.overrides[0]}: --set needs --mission (or --fleet): {why}")
    try:
        if path is None:
            m = mission_mod.from_dict(
                {"reference": {"segments": [{"duration_s": 1}]}}, "<default world>"
            )  # at the origin, no obstacles
        elif args.world:
            m = load_world(path)
        else:
            m = mission_mod.load(path, args.overrides)
    except mission_mod.MissionError as exc:
        raise UserError(str(exc)) from None
    if args.fleet_base_port:
        raise UserError("--fleet-base-port is for --fleet")
    for conn in args.endpoint:  # a bad address is said before the autopilot starts (and logs)
        try:
            parse(conn)
        except LinkError as exc:
            raise UserError(f"--endpoint {exc}") from None
    sysid = 1 if args.sysid is None else args.sysid
    if not 1 <= sysid <= 255:
        raise UserError(f"--sysid {sysid}: must be 1..255")
    check_pacing(args)  # a fleet's too (sitl.fleet.load_fleet)
    if args.seed is not None and args.seed < 0:
        raise UserError(f"--seed {args.seed}: must be >= 0")
    home, yaw = _home(args.home)
    cfg = config_from(m, home, yaw, sysid, args.autopilot)
    if args.seed is not None:
        cfg = replace(cfg, seed=args.seed)
    signing = None
    if args.signing_key is not None:
        try:
            signing = mc.Signing.from_key_file(args.signing_key)
        except KeyFileError as exc:
            raise UserError(f"--signing-key {exc}") from None
    return Autopilot(cfg, mc.Codec(sysid, mc.MAV_COMP_ID_AUTOPILOT1, signing))


async def open_server(args: argparse.Namespace, ap: Autopilot) -> SitlServer:
    """The SITL's server on its endpoints, open (not yet running)."""
    conns = args.endpoint or list(DEFAULT_ENDPOINTS)
    endpoints: list[Endpoint] = []
    try:
        for conn in conns:
            endpoints.append(endpoint(conn))
    except LinkError as exc:
        raise UserError(f"--endpoint {exc}") from None
    try:
        faults = LinkFaults.parse(args.link_faults)
    except ValueError as exc:
        raise UserError(f"--link-faults {exc}") from None
    pacing = Pacing(args.speedup, args.lockstep, args.lockstep_timeout, args.duration)
    server = SitlServer(ap, endpoints, pacing, faults, ap.cfg.seed)
    if faults.any:
        log.info("link faults: %s (seed %d)", faults.describe(), ap.cfg.seed)
    for ep in endpoints:
        try:
            await ep.open(server.on_data)
        except OSError as exc:
            raise UserError(f"--endpoint {ep.description}: {exc.strerror or exc}") from None
        except LinkError as exc:  # a serial device that cannot be opened
            raise UserError(f"--endpoint {exc}") from None
    return server


async def run_server(server: SitlServer) -> None:
    """Run until stopped (or the duration is over); close the endpoints; say how it went."""
    ap = server.ap
    try:
        await server.run()
    finally:
        for ep in server.endpoints:
            await ep.close()
        log.info(
            "stopped at t=%.2f s: %d setpoints, %d ignored, %d bad frames, %d collisions, "
            "%d lockstep timeouts",
            ap.t_s,
            ap.counters["setpoints"],
            ap.counters["setpoints_ignored"],
            server.dropped,
            ap.collisions,
            server.lockstep_misses,
        )
        if server.faults is not None:
            log.info(
                "faults to the clients: %s; from them: %s", server.down.counters, server.up.counters
            )


async def serve(args: argparse.Namespace, ap: Autopilot) -> int:
    server = await open_server(args, ap)
    print(
        json.dumps({"event": "listening", "endpoints": [e.description for e in server.endpoints]}),
        flush=True,
    )
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGINT, signal.SIGTERM):
        with contextlib.suppress(NotImplementedError):
            loop.add_signal_handler(sig, server.stopped.set)
    await run_server(server)
    return 0


async def serve_fleet(args: argparse.Namespace, fleet: Fleet) -> int:
    from sitl.fleet import open_fleet_server, run_fleet_server

    server = await open_fleet_server(args, fleet)
    print(json.dumps(server.listening()), flush=True)
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGINT, signal.SIGTERM):
        with contextlib.suppress(NotImplementedError):
            loop.add_signal_handler(sig, server.stopped.set)
    await run_fleet_server(server)
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    args = create_parser().parse_args(argv)
    logging.basicConfig(
        level=logging.DEBUG if args.verbose else logging.INFO,
        stream=sys.stderr,
        format="%(asctime)s %(levelname)s %(name)s: %(message)s",
    )
    try:
        if args.fleet:
            from sitl.fleet import load_fleet

            fleet = load_fleet(args)  # bad input is said before anything opens
            return asyncio.run(serve_fleet(args, fleet))
        ap = load(args)
        return asyncio.run(serve(args, ap))
    except UserError as exc:
        print(f"vfmav-sitl: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 0


if __name__ == "__main__":
    sys.exit(main())
