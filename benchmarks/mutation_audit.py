"""Does the suite catch a wrong sign, unit or frame? Each mutation below is a small wrong
change (a bearing read counter-clockwise, cm read as dm, a rule dropped); each is applied to a
copy of the tree and the tests are run on it with ``-x``. A mutation the tests pass is a gap.

Usage: mutation_audit.py [--e2e | --all] [NAME ...]
(default: the tests that start no SITL; ``--e2e`` the e2e tests; ``--all`` both). Prints one
line a mutation: the first failing test, SURVIVED, or NOT APPLIED (its text is no longer in
the code); exit status 1 when any survived or was not applied.
"""

from __future__ import annotations

import argparse
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent

MUTATIONS: list[tuple[str, str, str, str]] = [
    # name, file, what is there, what the mutation writes instead
    (
        "orientation-ccw",
        "vfmav/mavlink/codec.py",
        "a = math.radians(45.0 * orientation)",
        "a = -math.radians(45.0 * orientation)",
    ),
    (
        "scan-bins-ccw",
        "vfmav/mavlink/codec.py",
        "ang = math.radians(offset + i * inc)",
        "ang = -math.radians(offset + i * inc)",
    ),
    (
        "heading-decidegrees",
        "vfmav/mavlink/codec.py",
        "math.degrees(angle_rad) * 100.0) % 36000",
        "math.degrees(angle_rad) * 10.0) % 36000",
    ),
    (
        "type-mask-yaw-bits",
        "vfmav/mavlink/codec.py",
        "TYPE_MASK_VELOCITY_YAW_RATE = 0x05C7",
        "TYPE_MASK_VELOCITY_YAW_RATE = 0x09C7",
    ),
    (
        "setpoint-local-frame",
        "vfmav/mavlink/codec.py",
        "        MAV_FRAME_BODY_NED,\n        type_mask,",
        "        MAV_FRAME_LOCAL_NED,\n        type_mask,",
    ),
    (
        "bearing-form-sign",
        "vfmav/mavlink/codec.py",
        "        speed_m_s * math.sin(bearing_rad),",
        "        -speed_m_s * math.sin(bearing_rad),",
    ),
    (
        "yaw-rate-sign",
        "vfmav/mavlink/telemetry.py",
        "rate = float(msg.yawspeed)",
        "rate = -float(msg.yawspeed)",
    ),
    (
        "vx-vy-swapped",
        "vfmav/mavlink/telemetry.py",
        "            float(msg.vx),\n            float(msg.vy),",
        "            float(msg.vy),\n            float(msg.vx),",
    ),
    (
        "traffic-dm-s",
        "vfmav/mavlink/telemetry.py",
        "            msg.vx / 100.0,",
        "            msg.vx / 10.0,",
    ),
    (
        "sector-dm",
        "vfmav/mavlink/codec.py",
        "return Sector(bearing, half, d / 100.0, hi / 100.0)",
        "return Sector(bearing, half, d / 10.0, hi / 100.0)",
    ),
    (
        "nothing-seen-above-max",
        "vfmav/mavlink/codec.py",
        "if d >= hi - NOTHING_SEEN_MARGIN_CM:",
        "if d > hi:",
    ),
    (
        "east-without-cos-lat",
        "vfmav/geo.py",
        "east = k * math.cos(lat) * math.sin(lon - lon0)",
        "east = k * math.sin(lon - lon0)",
    ),
    ("degrees-1e6", "vfmav/mavlink/codec.py", "return value / 1e7", "return value / 1e6"),
    ("obstacle-angle-sign", "vfmav/obstacle.py", "theta = -bearing", "theta = bearing"),
    (
        "ms-as-1024",
        "vfmav/mavlink/codec.py",
        "return time_boot_ms / 1000.0",
        "return time_boot_ms / 1024.0",
    ),
    (
        "sitl-scan-mirrored",
        "sitl/sensors.py",
        "world.ray_cast(x, y, heading_rad + rays, spec.max_m)",
        "world.ray_cast(x, y, heading_rad - rays, spec.max_m)",
    ),
    (
        "sitl-yaw-rate-sign",
        "sitl/autopilot.py",
        "h, 0.0, 0.0, s.yaw_rate_rad_s)",
        "h, 0.0, 0.0, -s.yaw_rate_rad_s)",
    ),
    (
        "sitl-vx-vy-swapped",
        "sitl/autopilot.py",
        "local_position_ned_encode(ms, x, y, 0.0, vx, vy, 0.0)",
        "local_position_ned_encode(ms, x, y, 0.0, vy, vx, 0.0)",
    ),
    (
        "centripetal-sign",
        "vfmav/law.py",
        "        return a_t * c - a_n * s, a_t * s + a_n * c",
        "        return a_t * c + a_n * s, a_t * s - a_n * c",
    ),
    (
        "drag-sign",
        "vfmav/law.py",
        "fd = (-c * (vx - ref.speed_m_s * ref_c), -c * (vy - ref.speed_m_s * ref_s))",
        "fd = (c * (vx - ref.speed_m_s * ref_c), c * (vy - ref.speed_m_s * ref_s))",
    ),
    ("monitor-yaw-share", "vfmav/monitor.py", "YAW_MIN_SHARE = 0.4", "YAW_MIN_SHARE = -1.0"),
    (
        "monitor-speed-share",
        "vfmav/monitor.py",
        "SPEED_TOLERANCE_SHARE = 0.2",
        "SPEED_TOLERANCE_SHARE = 5.0",
    ),
    (
        "on-track-without-end",
        "vfmav/metrics.py",
        "ok = bool(err[-1] <= tolerance_m and rms <= tolerance_m)",
        "ok = bool(rms <= tolerance_m)",
    ),
    (
        "no-exit-4-not-following",
        "vfmav/cli.py",
        "    if svc.not_following:\n        problems.append(",
        "    if False:\n        problems.append(",
    ),
    (
        "stale-time-10x",
        "vfmav/service/core.py",
        "        self.wall_stale_s = stale_pose_s / time_scale",
        "        self.wall_stale_s = 10 * stale_pose_s / time_scale",
    ),
    (
        "no-brake",
        "vfmav/guidance.py",
        "            elif cmd.speed_m_s > cap:",
        "            elif False:",
    ),
    (
        "anchor-rotation-reversed",
        "vfmav/service/core.py",
        "        rot = sh - ph",
        "        rot = ph - sh",
    ),
    (
        "no-stop-setpoints",
        "vfmav/service/core.py",
        "        for _ in range(STOP_SETPOINTS):\n            self._setpoint(0.0, 0.0)",
        "        for _ in range(STOP_SETPOINTS):\n            pass",
    ),
    (
        "lead-backwards",
        "vfmav/guidance.py",
        "self._in_flight_yaw_rate(t_s, lead), lead)",
        "self._in_flight_yaw_rate(t_s, lead), -lead)",
    ),
    (
        "timesync-sign",
        "vfmav/mavlink/telemetry.py",
        "delay = (int(msg.tc1) - int(msg.ts1)) / 1e9",
        "delay = (int(msg.ts1) - int(msg.tc1)) / 1e9",
    ),
    (
        "fail-safe-without-stop",
        "vfmav/service/core.py",
        "        self.counters.stale_stops += 1\n",
        "        self.counters.stale_stops += 1\n        return\n",
    ),
    (
        "no-ackermann-bound",
        "vfmav/types.py",
        "            w = min(w, v / self.turn_radius_min_m)",
        "            w = w",
    ),
    (
        "no-lateral-accel-bound",
        "vfmav/types.py",
        "        if v > 0.0 and self.lateral_accel_max_m_s2 < w * v:",
        "        if False:",
    ),
    (
        "creep-speed-3x",
        "vfmav/law.py",
        "    v = min(gains.creep_speed_m_s, limits.speed_max_m_s)",
        "    v = min(3 * gains.creep_speed_m_s, limits.speed_max_m_s)",
    ),
    (
        "px4-no-prestream",
        "vfmav/mavlink/autopilot.py",
        "    prestream_s=1.2,",
        "    prestream_s=0.0,",
    ),
    (
        "commands-of-one-id-overlap",
        "vfmav/service/shell.py",
        "        async with lock:\n            return await self._run(target, command, params)",
        "        return await self._run(target, command, params)",
    ),
    (
        "serial-drops-the-frame-being-written",
        "vfmav/mavlink/link.py",
        "keep = 1 if self._head_done else 0",
        "keep = 0",
    ),
    (
        "detour-lateral-sign",
        "vfmav/guidance.py",
        "near = (py * ch - px * sh)[",
        "near = (px * sh - py * ch)[",
    ),
    (
        "detour-speed-cap-dropped",
        "vfmav/guidance.py",
        "if self.detour_m != 0.0 and cmd.speed_m_s > ref.speed_m_s:",
        "if False:",
    ),
    (
        "signing-accepts-unsigned",
        "vfmav/mavlink/signing.py",
        "st.allow_unsigned_callback = None",
        "st.allow_unsigned_callback = lambda *a: True",
    ),
]

COPIED = ("vfmav", "sitl", "tests", "configs", "benchmarks", "pyproject.toml")


def run(name: str, path: str, old: str, new: str, marker: list[str], tmp: Path) -> bool:
    """True when the mutation applies and the tests catch it."""
    tree = tmp / "tree"
    shutil.rmtree(tree, ignore_errors=True)
    tree.mkdir()
    for part in COPIED:
        src = ROOT / part
        if src.is_dir():
            shutil.copytree(src, tree / part, ignore=shutil.ignore_patterns("__pycache__"))
        else:
            shutil.copy(src, tree / part)
    target = tree / path
    text = target.read_text()
    if text.count(old) != 1:
        # the code has moved on: the audit no longer tests this, which is a failure too
        print(f"{name:38s} NOT APPLIED: its text is found {text.count(old)} times in {path}")
        return False
    target.write_text(text.replace(old, new))
    t0 = time.monotonic()
    done = subprocess.run(
        [sys.executable, "-m", "pytest", "-q", "-x", "-p", "no:cacheprovider", *marker, "tests"],
        cwd=tree,
        env={**os.environ, "PYTHONPATH": str(tree), "PYTHONDONTWRITEBYTECODE": "1"},
        capture_output=True,
        text=True,
    )
    took = time.monotonic() - t0
    failed = [line for line in done.stdout.splitlines() if line.startswith("FAILED")]
    if done.returncode == 0:
        print(f"{name:38s} SURVIVED ({took:.0f} s)", flush=True)
        return False
    first = failed[0].split(" ")[1] if failed else f"pytest exit {done.returncode}"
    print(f"{name:38s} caught by {first} ({took:.0f} s)", flush=True)
    return True


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    which = ap.add_mutually_exclusive_group()
    which.add_argument("--e2e", action="store_true", help="the e2e tests only")
    which.add_argument("--all", action="store_true", help="every test")
    ap.add_argument("names", nargs="*", help="mutations to run (default: all)")
    args = ap.parse_args()
    known = {m[0] for m in MUTATIONS}
    unknown = [n for n in args.names if n not in known]
    if unknown:
        ap.error(f"unknown mutation(s): {', '.join(unknown)} (known: {', '.join(sorted(known))})")
    marker = [] if args.all else ["-m", "e2e"] if args.e2e else ["-m", "not e2e"]
    chosen = [m for m in MUTATIONS if not args.names or m[0] in args.names]
    with tempfile.TemporaryDirectory(prefix="vfmav-mutation-") as tmp:
        caught = [run(*m, marker, Path(tmp)) for m in chosen]
    print(f"{sum(caught)} of {len(chosen)} caught")
    return 0 if all(caught) else 1


if __name__ == "__main__":
    sys.exit(main())
