"""The command line: ``vfmav sim | run | demo | identify``. One parser, one error path:
a user's mistake is one line on stderr and exit status 2, never a traceback."""

from __future__ import annotations

import argparse
import json
import logging
import sys
from collections.abc import Sequence
from pathlib import Path as FsPath
from typing import Any

from vfmav import __version__

log = logging.getLogger("vfmav")
EXIT_USAGE = 2


class UserError(Exception):
    """A mistake in what the user asked for; printed as one line, exit 2."""


def create_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="vfmav", description="Virtual force guidance over MAVLink.")
    p.add_argument("--version", action="version", version=f"vfmav {__version__}")
    p.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    sub = p.add_subparsers(dest="command", required=True)

    s = sub.add_parser("sim", help="fly a mission offline (law + vehicle model)")
    _mission_args(s)
    s.add_argument("--law", choices=["vf", "nlgl", "pure-pursuit"], help="override guidance.law")
    return p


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


def cmd_sim(args: argparse.Namespace) -> int:
    from vfmav import plot, sim

    scenario = load_mission(args.mission, args.overrides)
    out = prepare_out(args.out)
    result = sim.run(scenario, args.law)
    metrics = {"mission": scenario.mission.name, "law": result.law, **result.metrics}
    if out is not None:
        stem = f"{scenario.mission.name}_{result.law}"
        result.log.write_csv(out / f"{stem}.csv")
        log.info("wrote %s", out / f"{stem}.csv")
        if plot.available():
            plot.write(scenario, result.log, result.law, out / f"{stem}.png")
            log.info("wrote %s", out / f"{stem}.png")
        else:
            log.warning("matplotlib is not installed: no plot (pip install 'vfmav[plot]')")
        (out / f"{stem}.json").write_text(json.dumps(metrics, indent=2) + "\n", encoding="utf-8")
    report(metrics, args.json)
    return 0


COMMANDS = {"sim": cmd_sim}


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
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    sys.exit(main())
