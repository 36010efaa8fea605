"""The command line: ``vfmav sim | run | demo | identify | tune``. One parser, one error path:
a user's mistake is one line on stderr and exit status 2, never a traceback."""

from __future__ import annotations

import argparse
import json
import logging
import math
import sys
from collections.abc import Sequence
from pathlib import Path as FsPath
from typing import TYPE_CHECKING, Any

from vfmav import __version__

if TYPE_CHECKING:
    from vfmav.mavlink.codec import Signing

log = logging.getLogger("vfmav")
EXIT_USAGE = 2
EXIT_FAILURE = 1
EXIT_ABORTED = 3
"""A mission aborted for safety (an autopilot restart with after_restart: abort, ...)."""
EXIT_OFF_TRACK = 4
"""The mission ran to its end but not as commanded: it ended off track, or the vehicle did
not follow a setpoint channel."""
EXIT_BLOCKED = 5
"""The way was blocked (an obstacle in the corridor ahead, closer than the vehicle needs to
stop, or a trap it could not turn out of): the vehicle was stopped before it."""


class UserError(Exception):
    """A mistake in what the user asked for; printed as one line, exit 2."""


class Failure(Exception):
    """The run could not go on (the autopilot refused, no heartbeat); one line, exit 1."""


def create_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="vfmav", description="Virtual force guidance over MAVLink.")
    p.add_argument("--version", action="version", version=f"vfmav {__version__}")
    p.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    sub = p.add_subparsers(dest="command", required=True)

    s = sub.add_parser("sim", help="fly a mission offline (law + vehicle model)")
    _mission_args(s)
    s.add_argument("--law", choices=["vf", "nlgl", "pure-pursuit"], help="override guidance.law")

    r = sub.add_parser("run", help="guide a vehicle: MAVLink to an autopilot")
    _mission_args(r)
    r.add_argument(
        "--connect",
        required=True,
        metavar="CONN",
        help="tcp:HOST:PORT, udpin:HOST:PORT, udpout:HOST:PORT or /dev/ttyX,BAUD",
    )
    r.add_argument("--autopilot", choices=["ardupilot", "px4", "auto"], default="auto")
    r.add_argument("--arm", action="store_true", help="arm the vehicle (opt-in)")
    r.add_argument(
        "--set-mode",
        action="store_true",
        help="ask for the guided mode (opt-in; otherwise wait for the pilot)",
    )
    r.add_argument(
        "--target-system",
        type=_system_id,
        metavar="ID",
        help="the autopilot's system id (default: the first autopilot heard)",
    )
    r.add_argument("--law", choices=["vf", "nlgl", "pure-pursuit"], help="override guidance.law")
    _setpoint_form_arg(r)
    _signing_arg(r)

    d = sub.add_parser("demo", help="fly a mission against the built-in SITL on loopback")
    _mission_args(d)
    pace = d.add_mutually_exclusive_group()
    pace.add_argument("--speedup", type=float, default=None, help="SITL faster than real time")
    pace.add_argument("--lockstep", action="store_true", help="SITL waits for each reply")
    d.add_argument(
        "--sitl-process",
        action="store_true",
        help="run a lockstep SITL as a child process (by default it shares this process)",
    )
    d.add_argument("--law", choices=["vf", "nlgl", "pure-pursuit"], help="override guidance.law")
    d.add_argument(
        "--link-faults",
        metavar="SPEC",
        default="",
        help="faults on the SITL's link: loss=P,delay_ms=D,jitter_ms=J,duplicate=P,"
        "reorder=P,corrupt=P",
    )
    d.add_argument(
        "--autopilot",
        choices=["ardupilot", "px4"],
        default="ardupilot",
        help="the SITL's personality (and the service's profile)",
    )
    _setpoint_form_arg(d)
    _signing_arg(d, " (the SITL uses the same key)")

    fd = sub.add_parser(
        "fleet-demo",
        help="fly a fleet file: the built-in SITL with every vehicle, one service each",
    )
    fd.add_argument("fleet", help="fleet YAML file (configs/fleet_*.yaml)")
    fd.add_argument(
        "--set",
        dest="overrides",
        action="append",
        default=[],
        metavar="dotted.key=value",
        help="override a fleet field, or (any key that is not the fleet's) every vehicle's "
        "mission field",
    )
    fd.add_argument("--out", type=FsPath, help="write each vehicle's CSV and the fleet's map")
    fd.add_argument("--json", action="store_true", help="print one JSON object of metrics")
    fpace = fd.add_mutually_exclusive_group()
    fpace.add_argument("--speedup", type=float, default=None, help="SITL faster than real time")
    fpace.add_argument(
        "--real-time", action="store_true", help="pace the SITL in real time (default: lockstep)"
    )
    fd.add_argument("--autopilot", choices=["ardupilot", "px4"], default="ardupilot")

    i = sub.add_parser(
        "identify",
        help="measure the vehicle's inner loops (in GUIDED, which the pilot selects) and "
        "print the vehicle block for a mission",
    )
    i.add_argument("--connect", required=True, metavar="CONN", help="as for run")
    i.add_argument("--autopilot", choices=["ardupilot", "px4", "auto"], default="auto")
    i.add_argument("--target-system", type=_system_id, metavar="ID", help="as for run")
    i.add_argument("--speed-low", type=float, default=2.0, metavar="M_S", help="first speed step")
    i.add_argument("--speed-high", type=float, default=3.0, metavar="M_S", help="second step")
    i.add_argument(
        "--yaw-rate", type=float, default=0.2, metavar="RAD_S", help="yaw-rate step (+ and -)"
    )
    i.add_argument(
        "--turn-rate",
        type=float,
        default=2.5,
        metavar="RAD_S",
        help="the yaw rate asked in the tight and fast turns and at standstill (more than the "
        "vehicle can do: what comes back is its bound)",
    )
    i.add_argument(
        "--turn-speed", type=float, default=1.0, metavar="M_S", help="the tight turn's speed"
    )
    i.add_argument(
        "--speed-top",
        type=float,
        default=8.0,
        metavar="M_S",
        help="asked on the last straight: the speed the autopilot lets the vehicle reach",
    )
    i.add_argument(
        "--rate",
        type=float,
        default=50.0,
        metavar="HZ",
        help="telemetry rate asked (the highest the autopilot accepts below it is used)",
    )
    i.add_argument(
        "--wait",
        type=float,
        default=30.0,
        metavar="S",
        help="how long to wait for the pilot to arm and select the guided mode before refusing",
    )
    i.add_argument("--json", action="store_true", help="print the result as one JSON object")
    _signing_arg(i)

    rp = sub.add_parser(
        "report",
        help="one HTML page (and PNGs) of the runs a --out folder holds: map, errors, forces, "
        "commands, metrics and the paper's claims",
    )
    rp.add_argument("folder", help="a --out folder of vfmav sim, run or demo")

    t = sub.add_parser(
        "tune",
        help="search the vf law's gains (k, c, leads) for a mission by batch simulation",
    )
    t.add_argument("mission", help="mission YAML file")
    t.add_argument(
        "--vehicle", metavar="FILE", help="a YAML file whose vehicle: block replaces the mission's"
    )
    t.add_argument("--json", action="store_true", help="print one JSON object")
    t.add_argument("--write", metavar="OUT.yaml", help="write the mission with the chosen gains")
    for flag, what in (
        ("--k", "spring constants k"),
        ("--zeta", "damping ratios c / (2 sqrt k)"),
        ("--speed-lead", "speed leads (s)"),
        ("--yaw-lead", "yaw leads (s)"),
    ):
        t.add_argument(flag, metavar="LIST", help=f"comma-separated {what} (default: a grid)")
    t.add_argument(
        "--margin", type=float, default=1.5, metavar="F", help="factor on lags and dead time"
    )
    t.add_argument("--settle", type=float, metavar="S", help="judge the run from S s on")
    t.add_argument("--plot", metavar="FILE.png", help="the map (default out/NAME_tune.png)")
    t.add_argument("--no-plot", action="store_true", help="draw no map")
    return p


def _setpoint_form_arg(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--setpoint-form",
        choices=["yaw-rate", "bearing"],
        help="how speed and yaw rate are sent (default: the autopilot's: yaw-rate for "
        "ArduPilot, a velocity bearing for PX4's rovers, which ignore the yaw rate)",
    )


def _signing_arg(p: argparse.ArgumentParser, also: str = "") -> None:
    p.add_argument(
        "--signing-key",
        metavar="FILE",
        help="MAVLink 2 signing: FILE holds 32 raw bytes or a passphrase (hashed as MAVProxy's "
        "`signing setup` does); sign everything, accept only correctly signed messages" + also,
    )


def load_signing(path: str | None) -> Signing | None:
    """The signing configuration of ``--signing-key`` (None without it)."""
    if path is None:
        return None
    from vfmav.mavlink.codec import Signing
    from vfmav.mavlink.signing import KeyFileError

    try:
        return Signing.from_key_file(path)
    except KeyFileError as exc:
        raise UserError(f"--signing-key {exc}") from None


def _mission_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("mission", help="mission YAML file")
    p.add_argument(
        "--set",
        dest="overrides",
        action="append",
        default=[],
        metavar="dotted.key=value",
        help="override a mission field (a YAML scalar)",
    )
    p.add_argument("--out", type=FsPath, help="write CSV, plot (and more) into this folder")
    p.add_argument("--json", action="store_true", help="print one JSON object of metrics")


def load_mission(path: str, overrides: Sequence[str]) -> Any:
    from vfmav import guidance, mission

    try:
        m = mission.load(path, overrides)
        return guidance.build(m)
    except mission.MissionError as exc:
        raise UserError(str(exc)) from None
    except ValueError as exc:  # geometry that cannot be built (e.g. a corner radius too large)
        raise UserError(f"{path}: reference: {exc}") from None


def needs_no_autopilot_mission(scenario: Any, path: str, command: str, where: str = "") -> None:
    """``reference.source: autopilot`` is a mission only an autopilot holds."""
    if scenario.mission.reference.source == "autopilot":
        raise UserError(
            f"{path}: {where}reference.source: autopilot: vfmav {command} has no autopilot "
            "mission to download (upload it to the autopilot, or to vfmav-sitl, and fly it with "
            "vfmav run)"
        )


def _system_id(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a whole number 1..255, got {text!r}") from None
    if not 1 <= value <= 255:
        raise argparse.ArgumentTypeError(f"a MAVLink system id is 1..255, got {value}")
    return value


def prepare_out(out: FsPath | None) -> FsPath | None:
    if out is None:
        return None
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise UserError(f"--out {out}: cannot create folder: {exc.strerror}") from None
    return out


def report(metrics: dict[str, Any], as_json: bool) -> None:
    if as_json:
        print(json.dumps(metrics, sort_keys=False))
        return
    for key, value in metrics.items():
        shown = f"{value:.4g}" if isinstance(value, float) else value
        print(f"{key:26s} {shown}")


def load_fleet(path: str, overrides: Sequence[str]) -> Any:
    from vfmav import fleet, mission

    try:
        return fleet.load(path, overrides)
    except mission.MissionError as exc:
        raise UserError(str(exc)) from None


def fleet_outcome(fl: Any, summary: dict[str, Any], as_json: bool) -> int:
    """Print a fleet run's figures; the exit status, with a loud line for each problem."""
    from vfmav import fleetsim

    if as_json:
        print(json.dumps(summary))
    else:
        for key in ("fleet", "law", "vehicles_n", "min_separation_m", "collisions"):
            value = summary[key]
            print(f"{key:26s} {f'{value:.4g}' if isinstance(value, float) else value}")
        keys = fleetsim.VEHICLE_KEYS
        widths = [max(len(k), 6) for k in keys]  # whole names: a header is read once
        print("vehicle".ljust(14) + " ".join(k.rjust(w) for k, w in zip(keys, widths, strict=True)))
        for name, m in summary["vehicles"].items():
            cells = []
            for k, w in zip(keys, widths, strict=True):
                v = m.get(k)
                cells.append((f"{v:.3g}" if isinstance(v, float) else str(v)).rjust(w))
            print(name[:13].ljust(14) + " ".join(cells))
    problems = fleetsim.verdicts(fl, summary)
    for line in problems:
        print(f"vfmav: {line}", file=sys.stderr)
    if any(m.get("blocked_at_s") is not None for m in summary["vehicles"].values()):
        return EXIT_BLOCKED
    return EXIT_OFF_TRACK if problems else 0


def _sim_fleet(args: argparse.Namespace) -> int:
    from vfmav import fleetsim, plot

    fl = load_fleet(args.mission, args.overrides)
    for i, v in enumerate(fl.vehicles):
        needs_no_autopilot_mission(v, args.mission, "sim", f"vehicles[{i}].mission.")
    out = prepare_out(args.out)
    try:
        result = fleetsim.run(fl, args.law)
    except ValueError as exc:
        raise UserError(f"{args.mission}: {exc}") from None
    summary = fleetsim.summary(
        fl,
        result.law,
        {v.name: v.metrics for v in result.vehicles},
        result.min_separation_m,
        result.pair_min_m,
        result.collisions,
    )
    if out is not None:
        for v in result.vehicles:
            v.log.write_csv(out / f"{fl.name}_{v.name}_{result.law}.csv")
        (out / f"{fl.name}_{result.law}.json").write_text(json.dumps(summary, indent=2) + "\n")
        if plot.available():
            tracks = [
                (v.name, v.scenario, v.log.column("x_m"), v.log.column("y_m"))
                for v in result.vehicles
            ]
            plot.write_fleet(
                fl.name,
                tracks,
                result.vehicles[0].scenario.world.obstacles,
                out / f"{fl.name}_{result.law}.png",
            )
        log.info("wrote %s_*.csv, .json and .png in %s", fl.name, out)
    return fleet_outcome(fl, summary, args.json)


def cmd_sim(args: argparse.Namespace) -> int:
    from vfmav import plot, sim
    from vfmav.fleet import is_fleet_file
    from vfmav.report import write_scene

    if is_fleet_file(args.mission):
        return _sim_fleet(args)
    scenario = load_mission(args.mission, args.overrides)
    needs_no_autopilot_mission(scenario, args.mission, "sim")
    out = prepare_out(args.out)
    result = sim.run(scenario, args.law)
    metrics = {
        "mission": scenario.mission.name,
        "law": result.law,
        **result.metrics,
        "blocked_at_s": result.blocked.t_s if result.blocked else None,
    }
    if out is not None:
        stem = f"{scenario.mission.name}_{result.law}"
        result.log.write_csv(out / f"{stem}.csv")
        write_scene(scenario, result.law, out / f"{stem}.csv")
        log.info("wrote %s", out / f"{stem}.csv")
        if plot.available():
            plot.write(scenario, result.log, result.law, out / f"{stem}.png")
            log.info("wrote %s", out / f"{stem}.png")
        else:
            log.warning("matplotlib is not installed: no plot (pip install 'vfmav[plot]')")
        (out / f"{stem}.json").write_text(json.dumps(metrics, indent=2) + "\n", encoding="utf-8")
    report(metrics, args.json)
    if result.blocked is not None:
        print(f"vfmav: mission ended, {result.blocked.describe()}", file=sys.stderr)
        return EXIT_BLOCKED
    return 0


def _law_overrides(args: argparse.Namespace) -> list[str]:
    return [*args.overrides, *([f"guidance.law={args.law}"] if args.law else [])]


def _service_out(out: FsPath | None, svc: Any, law: str) -> None:
    from vfmav import plot
    from vfmav.report import write_scene

    if out is None or not svc.log.rows:
        return
    stem = f"{svc.scenario.mission.name}_{law}"
    svc.log.write_csv(out / f"{stem}.csv")
    write_scene(svc.scenario, law, out / f"{stem}.csv")
    if plot.available():
        plot.write(svc.scenario, svc.log, law, out / f"{stem}.png")
    log.info("wrote %s.csv, .png and %s.tlog in %s", stem, svc.scenario.mission.name, out)


def _run_async(coro: Any) -> Any:
    """Run a coroutine; SIGINT/SIGTERM cancel it (its finally blocks stop the vehicle)."""
    import asyncio
    import signal

    signals: list[str] = []

    async def main() -> Any:
        task = asyncio.current_task()
        assert task is not None
        loop = asyncio.get_running_loop()

        def on_signal(sig: signal.Signals) -> None:
            signals.append(sig.name)
            task.cancel()

        for sig in (signal.SIGINT, signal.SIGTERM):
            loop.add_signal_handler(sig, on_signal, sig)
        return await coro

    try:
        return asyncio.run(main())
    except asyncio.CancelledError:
        if not signals:
            raise
        log.info("stopped by %s: vehicle stopped, logs flushed", signals[0])
        return None


def _endpoint(conn: str) -> Any:
    """The link of ``--connect CONN``; a bad string is the user's mistake."""
    from vfmav.mavlink.link import LinkError, endpoint

    try:
        return endpoint(conn)
    except LinkError as exc:
        raise UserError(f"--connect {exc}") from None


def _serve(svc: Any, conn: str) -> None:
    """Run a service on ``--connect CONN`` to its end, its errors as one line each."""
    from vfmav.mavlink.link import LinkError
    from vfmav.service import ServiceError

    try:
        _run_async(svc.run())
    except LinkError as exc:
        raise UserError(str(exc)) from None
    except ServiceError as exc:
        raise Failure(str(exc)) from None
    except OSError as exc:
        raise UserError(f"--connect {conn}: {exc.strerror or exc}") from None


def cmd_run(args: argparse.Namespace) -> int:
    from vfmav.service import GuidanceService, Options

    scenario = load_mission(args.mission, _law_overrides(args))
    out = prepare_out(args.out)
    ep = _endpoint(args.connect)
    signing = load_signing(args.signing_key)
    svc = GuidanceService(
        scenario,
        ep,
        Options(
            autopilot=args.autopilot,
            arm=args.arm,
            set_mode=args.set_mode,
            target_system=args.target_system,
            out=out,
            signing=signing,
            setpoint_form=args.setpoint_form,
        ),
    )
    _serve(svc, args.connect)
    _service_out(out, svc, scenario.mission.guidance.law)
    m = svc.metrics()
    if m:
        m = {
            "mission": scenario.mission.name,
            "law": scenario.mission.guidance.law,
            **m,
            "not_following": svc.not_following,
            "blocked_at_s": svc.blocked.t_s if svc.blocked else None,
            **svc.latency_summary(),
        }
        if out is not None:
            stem = f"{scenario.mission.name}_{scenario.mission.guidance.law}"
            (out / f"{stem}.json").write_text(json.dumps(m, indent=2) + "\n", encoding="utf-8")
        report(m, args.json)
    return outcome(svc, m)


def outcome(svc: Any, metrics: dict[str, Any]) -> int:
    """The exit status of a guided run, with a loud last line when it is not 0."""
    if "aborted" in svc.exit_reason:
        print(f"vfmav: {svc.exit_reason}", file=sys.stderr)
        return EXIT_ABORTED
    if svc.blocked is not None:
        print(f"vfmav: mission ended, {svc.blocked.describe()}", file=sys.stderr)
        return EXIT_BLOCKED
    if svc.exit_reason != "mission complete" or not metrics:
        return 0  # stopped by a signal: the vehicle is stopped and nothing is claimed
    problems = []
    if not metrics["on_track"]:
        tol = metrics["tolerance_m"]
        rms = metrics["rms_cross_track_acquired_m"]
        problems.append(
            f"OFF TRACK: final tracking error {metrics['final_tracking_error_m']:.2f} m, "
            + (
                f"cross-track RMS {rms:.2f} m once on the reference"
                if rms is not None
                else "never within the tolerance of the reference"
            )
            + f" (service.tolerance_m {tol:g} m)"
        )
    if svc.not_following:
        problems.append(
            f"NOT FOLLOWING: the vehicle did not follow the {', '.join(svc.not_following)}"
        )
    if not problems:
        return 0
    print(f"vfmav: mission ended, not as commanded: {'; '.join(problems)}", file=sys.stderr)
    return EXIT_OFF_TRACK


def cmd_demo(args: argparse.Namespace) -> int:
    from vfmav.demo import run_demo
    from vfmav.service import ServiceError

    overrides = _law_overrides(args)
    scenario = load_mission(args.mission, overrides)
    needs_no_autopilot_mission(scenario, args.mission, "demo")
    speedup = args.speedup if args.speedup is not None else 1.0
    if not 0.0 < speedup < math.inf:
        raise UserError(f"--speedup {speedup}: must be a finite number > 0")
    from sitl.faults import LinkFaults

    try:
        faults = LinkFaults.parse(args.link_faults)
    except ValueError as exc:
        raise UserError(f"--link-faults {exc}") from None
    spec = faults.describe() if faults.any else ""
    signing = load_signing(args.signing_key)
    out = prepare_out(args.out)
    try:
        result = _run_async(
            run_demo(
                scenario,
                args.mission,
                overrides,
                args.lockstep,
                speedup,
                out,
                spec,
                (args.signing_key, signing) if signing is not None else None,
                args.autopilot,
                args.setpoint_form,
                args.sitl_process,
            )
        )
    except (ServiceError, RuntimeError) as exc:
        raise Failure(str(exc)) from None
    if result is None:
        return 0
    law = scenario.mission.guidance.law
    _service_out(out, result.service, law)
    if not result.metrics:
        raise UserError("the demo ended before guidance started")
    metrics = {
        "mission": scenario.mission.name,
        "law": law,
        **result.metrics,
        "not_following": result.service.not_following,
        "blocked_at_s": result.service.blocked.t_s if result.service.blocked else None,
        **result.service.latency_summary(),
    }
    if out is not None:
        (out / f"{scenario.mission.name}_{law}.json").write_text(
            json.dumps(metrics, indent=2) + "\n", encoding="utf-8"
        )
    report(metrics, args.json)
    return outcome(result.service, metrics)


def cmd_fleet_demo(args: argparse.Namespace) -> int:
    from vfmav import fleetdemo, fleetsim, plot
    from vfmav.service import ServiceError

    fl = load_fleet(args.fleet, args.overrides)
    speedup = args.speedup if args.speedup is not None else 1.0
    if not 0.0 < speedup < math.inf:
        raise UserError(f"--speedup {speedup}: must be a finite number > 0")
    out = prepare_out(args.out)
    lockstep = args.speedup is None and not args.real_time
    from sitl.server import UserError as SitlUserError
    from vfmav.service.shell import LabelFilter

    for handler in logging.getLogger().handlers:  # each service's lines name its vehicle
        handler.addFilter(LabelFilter())

    try:
        result = _run_async(
            fleetdemo.run_fleet_demo(fl, args.overrides, lockstep, speedup, out, args.autopilot)
        )
    except SitlUserError as exc:
        raise UserError(str(exc)) from None
    except (ServiceError, RuntimeError) as exc:
        raise Failure(str(exc)) from None
    if result is None:
        return 0
    law = fl.vehicles[0].mission.guidance.law
    summary = fleetsim.summary(
        fl,
        law,
        result.metrics,
        result.server.min_separation_m,
        fleetdemo.pair_minima(result.server),
        result.server.collisions,
    )
    for name, why in result.errors.items():
        print(f"vfmav: {name}: its service failed: {why}", file=sys.stderr)
    if out is not None:
        for v, svc in zip(fl.vehicles, result.services, strict=True):
            _service_out(out / v.name, svc, law)
        (out / f"{fl.name}_{law}.json").write_text(json.dumps(summary, indent=2) + "\n")
        if plot.available():
            plot.write_fleet(
                fl.name,
                fleetdemo.tracks(result),
                result.services[0].scenario.world.obstacles,
                out / f"{fl.name}_{law}.png",
                f"{fl.name}: through MAVLink and the SITL, north up",
            )
    code = fleet_outcome(fl, summary, args.json)
    return EXIT_FAILURE if result.errors else code


def cmd_identify(args: argparse.Namespace) -> int:
    from vfmav.identify import IdentifyService, Plan, fit
    from vfmav.service import Options

    for name, value, hi in (
        ("--speed-low", args.speed_low, 20.0),
        ("--speed-high", args.speed_high, 20.0),
        ("--yaw-rate", args.yaw_rate, 2.0),
        ("--turn-rate", args.turn_rate, 10.0),
        ("--turn-speed", args.turn_speed, 20.0),
        ("--speed-top", args.speed_top, 50.0),
        ("--rate", args.rate, 200.0),
    ):
        if not 0.0 < value <= hi:
            raise UserError(f"{name} {value:g}: must be > 0 and <= {hi:g}")
    if not 0.0 <= args.wait <= 3600.0:
        raise UserError(f"--wait {args.wait:g}: must be within 0..3600 s")
    if args.speed_high <= args.speed_low:
        raise UserError(f"--speed-high {args.speed_high:g}: must be above --speed-low")
    if args.rate < 10.0:
        raise UserError(f"--rate {args.rate:g}: at least 10 Hz is needed to see a dead time")
    ep = _endpoint(args.connect)
    plan = Plan(
        args.speed_low,
        args.speed_high,
        args.yaw_rate,
        args.turn_speed,
        args.turn_rate,
        args.speed_top,
    )
    svc = IdentifyService(
        plan,
        ep,
        Options(
            autopilot=args.autopilot,
            target_system=args.target_system,
            signing=load_signing(args.signing_key),
            take_engaged=True,  # run by hand for the vehicle the pilot put in GUIDED for it
        ),
        args.rate,
        args.wait,
    )
    log.info(
        "identify: %.0f s of steps (speed %g -> %g -> %g m/s, yaw rate +-%g rad/s, turns "
        "and a pivot asking %g rad/s) once the vehicle is armed in GUIDED; with the default "
        "steps it needs about 140 m of clear ground ahead and 40 m to the right",
        plan.duration_s,
        args.speed_low,
        args.speed_high,
        args.speed_top,
        args.yaw_rate,
        args.turn_rate,
    )
    _serve(svc, args.connect)
    if svc.exit_reason != "mission complete":
        print(f"vfmav: {svc.exit_reason or 'stopped'}: no result", file=sys.stderr)
        return EXIT_ABORTED
    try:
        result = fit(svc.record, plan, svc.pose_rate_hz)
    except ValueError as exc:
        raise Failure(f"identify: {exc}") from None
    if args.json:
        print(json.dumps(result.as_dict()))
    else:
        print(result.vehicle_yaml(), end="")
    return 0


def cmd_tune(args: argparse.Namespace) -> int:
    from vfmav import tune

    try:
        return tune.main(args)
    except tune.TuneError as exc:
        raise UserError(str(exc)) from None


def cmd_report(args: argparse.Namespace) -> int:
    from vfmav import plot
    from vfmav import report as page

    if not plot.available():
        raise UserError("vfmav report needs matplotlib: pip install 'vfmav[plot]'")
    try:
        out = page.write(FsPath(args.folder))
    except page.ReportError as exc:
        raise UserError(str(exc)) from None
    print(out)
    return 0


COMMANDS = {
    "sim": cmd_sim,
    "report": cmd_report,
    "run": cmd_run,
    "demo": cmd_demo,
    "fleet-demo": cmd_fleet_demo,
    "identify": cmd_identify,
    "tune": cmd_tune,
}


def main(argv: Sequence[str] | None = None) -> int:
    parser = create_parser()
    args = parser.parse_args(argv)
    logging.basicConfig(
        level=logging.DEBUG if args.verbose else logging.INFO,
        format="%(asctime)s %(levelname)s %(name)s: %(message)s",
        stream=sys.stderr,
    )
    try:
        return COMMANDS[args.command](args)
    except UserError as exc:
        print(f"vfmav: error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    except Failure as exc:
        print(f"vfmav: error: {exc}", file=sys.stderr)
        return EXIT_FAILURE
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    sys.exit(main())
