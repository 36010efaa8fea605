"""`make real`: vfmav through real autopilots, side by side with NLGL and their own AUTO mode.

    ARDUPILOT_ROOT=~/sitl/ap/ardupilot PX4_ROOT=~/sitl/px4/px4 make real

Each root is a built tree (../shared/REAL-SITL.md; a root not given is skipped, one line).
For every vehicle (ArduPilot ``--model rover`` and ``--model rover-skid``, PX4's SIH Ackermann
rover) and every mission, the harness starts the real SITL itself in a scratch directory,
waits until it can arm (it arms and disarms once), and then either runs the ``vfmav run``
CLI exactly as a user would (``--set-mode --arm``, ``service.anchor=start``; the VF law and
NLGL on the same mission), or uploads the same path as waypoints every 5 m and every 20 m
over the mission protocol and flies the autopilot's own AUTO mode. Every run gets a fresh
SITL. It prints one table, and writes under ``--out`` (default out/real) each run's CSV,
plot and .tlog, the table (table.md, table.json) and a cross-track figure per vehicle and
mission. Every process it starts is stopped at the end, on an error and on Ctrl-C.

Cross-track is measured the same way for every method: the distance of each reported
position (the autopilot's own estimate, as the companion receives it) to the mission's path
polyline, in the mission frame anchored at the vehicle's pose at the start.
"""

from __future__ import annotations

import argparse
import contextlib
import csv
import json
import math
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import yaml

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
os.environ.setdefault("MAVLINK20", "1")
from pymavlink import mavutil  # noqa: E402

from vfmav import guidance, mission  # noqa: E402
from vfmav.geo import Home, from_ned  # noqa: E402
from vfmav.identify import vehicle_block  # noqa: E402

mav = mavutil.mavlink
HOME = "-35.363261,149.165230,584,0"
READY_TIMEOUT_S = 240.0
LOUD = (
    "NOT FOLLOWING",
    "AUTOPILOT LIMIT",
    "UNTRACKABLE",
    "TOO FAST",
    "LINK QUALITY",
    "POSE STALE",
    "LOOP DELAY",
    "AUTOPILOT RESTARTED",
)


@dataclass(frozen=True)
class Vehicle:
    key: str
    autopilot: str  # ardupilot | px4
    model: str
    label: str
    missions: tuple[str, ...]
    preset: str = "ideal"
    """The built-in model of this vehicle (what ``vfmav tune`` tunes on)."""
    identify_args: tuple[str, ...] = ()
    """vfmav identify's steps for this vehicle: the yaw-rate steps at the missions' speed
    where the autopilot allows it (a steering loop's shortfall depends on the speed)."""


VEHICLES = (
    Vehicle(
        "ap-rover",
        "ardupilot",
        "rover",
        "ArduPilot 4.7-dev, --model rover (car)",
        ("rover_path_following", "rover_curve"),
        "ardupilot-rover",
        ("--speed-low", "3", "--speed-high", "5"),
    ),
    Vehicle(
        "ap-rover-skid",
        "ardupilot",
        "rover-skid",
        "ArduPilot 4.7-dev, --model rover-skid",
        ("rover_path_following", "rover_curve"),
        "ardupilot-rover-skid",
    ),
    Vehicle(
        "px4-sih",
        "px4",
        "sihsim_rover_ackermann",
        "PX4 main, SIH Ackermann rover",
        ("rover_path_following_px4", "rover_path_following", "rover_curve"),
        "px4-rover-ackermann",
    ),
)


@dataclass
class Row:
    vehicle: str
    mission: str
    method: str
    peak_m: float | None = None
    rms_m: float | None = None
    peak_10_m: float | None = None
    rms_10_m: float | None = None
    final_m: float | None = None
    settling_s: float | None = None
    mean_speed_m_s: float | None = None
    saturated: float | None = None
    warnings: list[str] = field(default_factory=list)
    exit_status: str = "-"
    wall_s: float = 0.0
    note: str = ""


# -- processes ----------------------------------------------------------------------------
class Processes:
    """Everything started, each in its own process group, stopped on the way out."""

    def __init__(self) -> None:
        self.procs: list[subprocess.Popen[bytes]] = []

    def start(
        self, cmd: Sequence[str], cwd: Path, log: Path, env: dict[str, str] | None = None
    ) -> subprocess.Popen[bytes]:
        fh = log.open("wb")
        p = subprocess.Popen(
            list(cmd),
            cwd=cwd,
            stdout=fh,
            stderr=subprocess.STDOUT,
            stdin=subprocess.DEVNULL,
            env={**os.environ, **(env or {})},
            start_new_session=True,
        )
        fh.close()
        self.procs.append(p)
        return p

    def stop(self, p: subprocess.Popen[bytes]) -> None:
        if p.poll() is None:
            with contextlib.suppress(ProcessLookupError):
                os.killpg(p.pid, signal.SIGTERM)
            try:
                p.wait(10)
            except subprocess.TimeoutExpired:
                with contextlib.suppress(ProcessLookupError):
                    os.killpg(p.pid, signal.SIGKILL)
                p.wait()
        if p in self.procs:
            self.procs.remove(p)

    def stop_all(self) -> None:
        for p in list(self.procs):
            self.stop(p)


PROCS = Processes()


def say(text: str) -> None:
    print(text, flush=True)


# -- the real SITLs -----------------------------------------------------------------------
@dataclass
class Booted:
    proc: subprocess.Popen[bytes]
    vfmav_conn: str  # what `vfmav run --connect` uses
    harness_conn: str  # the harness's own link (readiness, AUTO missions)
    scratch: Path


def start_sitl(v: Vehicle, root: Path, scratch: Path, speedup: float) -> Booted:
    if v.autopilot == "ardupilot":
        (scratch / "extra.parm").write_text("LOG_DISARMED 1\n")  # see REAL-SITL.md
        parms = ["Tools/autotest/default_params/rover.parm"]
        if v.model == "rover-skid":
            parms.append("Tools/autotest/default_params/rover-skid.parm")
        defaults = ",".join([str(root / p) for p in parms] + [str(scratch / "extra.parm")])
        cmd = [
            str(root / "build/sitl/bin/ardurover"),
            "--model",
            v.model,
            "--speedup",
            f"{speedup:g}",
            "--defaults",
            defaults,
            "--home",
            HOME,
            "-I0",
            "-w",
        ]
        proc = PROCS.start(cmd, scratch, scratch / "sitl.log")
        return Booted(proc, "tcp:127.0.0.1:5760", "tcp:127.0.0.1:5760", scratch)
    build = root / "build/px4_sitl_default"
    env = {
        "PX4_SYS_AUTOSTART": "10045",
        "PX4_SIMULATOR": "sihsim",
        "PX4_SIM_MODEL": v.model,
        "PX4_SIM_SPEED_FACTOR": f"{speedup:g}",
    }
    cmd = [str(build / "bin/px4"), "-d", str(build / "etc"), "-w", str(scratch / "rootfs")]
    proc = PROCS.start(cmd, scratch, scratch / "sitl.log", env)
    return Booted(proc, "udpin:127.0.0.1:14540", "udpin:127.0.0.1:14550", scratch)


def link(conn: str, timeout_s: float = 60.0) -> Any:
    """A pymavlink link to the SITL (TCP retried until the SITL listens)."""
    end = time.monotonic() + timeout_s
    while True:
        try:
            m = mavutil.mavlink_connection(
                conn, source_system=250, source_component=190, autoreconnect=False
            )
            break
        except OSError:
            if time.monotonic() > end:
                raise
            time.sleep(0.5)
    m.mav.heartbeat_send(mav.MAV_TYPE_GCS, mav.MAV_AUTOPILOT_INVALID, 0, 0, 0)
    hb = m.wait_heartbeat(timeout=timeout_s)
    if hb is None:
        raise RuntimeError(f"no heartbeat on {conn}")
    return m


def command(m: Any, cmd: int, *params: float, timeout_s: float = 3.0) -> int | None:
    p = [*params, *([0.0] * (7 - len(params)))]
    m.mav.command_long_send(m.target_system, 1, cmd, 0, *p)
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        ack = m.recv_match(type="COMMAND_ACK", blocking=True, timeout=0.2)
        if ack is not None and ack.command == cmd:
            return int(ack.result)
    return None


EKF_READY = 0x01 | 0x02 | 0x10
"""EKF_STATUS_REPORT flags: attitude, horizontal velocity, absolute horizontal position."""


def wait_until_armable(m: Any, autopilot: str, started: float) -> None:
    """Wait for the estimator (ArduPilot: EKF_STATUS_REPORT and a 3D fix), then arm (and
    disarm at once) as soon as the autopilot allows it."""
    last_text = ""
    if autopilot == "ardupilot":
        for msg_id in (mav.MAVLINK_MSG_ID_EKF_STATUS_REPORT, mav.MAVLINK_MSG_ID_GPS_RAW_INT):
            command(m, mav.MAV_CMD_SET_MESSAGE_INTERVAL, msg_id, 500_000)
        ekf = fix = False
        while not (ekf and fix):
            if time.monotonic() - started > READY_TIMEOUT_S:
                raise RuntimeError(f"the EKF was not ready in {READY_TIMEOUT_S:.0f} s")
            msg = m.recv_match(type=["EKF_STATUS_REPORT", "GPS_RAW_INT"], blocking=True, timeout=1)
            if msg is None:
                continue
            if msg.get_type() == "EKF_STATUS_REPORT":
                ekf = msg.flags & EKF_READY == EKF_READY
            else:
                fix = msg.fix_type >= 3
    while time.monotonic() - started < READY_TIMEOUT_S:
        m.mav.heartbeat_send(mav.MAV_TYPE_GCS, mav.MAV_AUTOPILOT_INVALID, 0, 0, 0)
        if command(m, mav.MAV_CMD_COMPONENT_ARM_DISARM, 1.0) == mav.MAV_RESULT_ACCEPTED:
            command(m, mav.MAV_CMD_COMPONENT_ARM_DISARM, 0.0)
            return
        end = time.monotonic() + 2.0
        while time.monotonic() < end:
            msg = m.recv_match(type="STATUSTEXT", blocking=True, timeout=0.2)
            if msg is not None:
                last_text = str(msg.text)
    raise RuntimeError(f"the SITL could not arm in {READY_TIMEOUT_S:.0f} s ({last_text})")


@contextlib.contextmanager
def booted(v: Vehicle, root: Path, speedup: float) -> Iterator[tuple[Booted, Any]]:
    scratch = Path(tempfile.mkdtemp(prefix=f"vfmav-real-{v.key}-"))
    b = start_sitl(v, root, scratch, speedup)
    try:
        t0 = time.monotonic()
        m = link(b.harness_conn)
        wait_until_armable(m, v.autopilot, t0)
        yield b, m
    finally:
        with contextlib.suppress(Exception):
            m.close()
        PROCS.stop(b.proc)
        shutil.rmtree(scratch, ignore_errors=True)


# -- the runs -----------------------------------------------------------------------------
def scenario_of(name: str) -> Any:
    return guidance.build(mission.load(ROOT / "configs" / f"{name}.yaml"))


def cross_track_rows(
    name: str, t: np.ndarray[Any, Any], x: np.ndarray[Any, Any], y: np.ndarray[Any, Any]
) -> dict[str, float | None]:
    sc = scenario_of(name)
    xt = sc.path.distances(x, y)
    late = t >= 10.0
    return {
        "peak_m": float(xt.max()),
        "rms_m": float(np.sqrt(np.mean(xt**2))),
        "peak_10_m": float(xt[late].max()) if late.any() else None,
        "rms_10_m": float(np.sqrt(np.mean(xt[late] ** 2))) if late.any() else None,
    }


def tune_copy(v: Vehicle, name: str, out: Path) -> tuple[Path, str]:
    """``vfmav tune`` on the mission with the vehicle's preset (the built-in model of this
    autopilot), the speed lead held at the preset's speed lag (the tuning guide's rule: a
    lead beyond the lag the model knows asks the real speed loop for more than it gives):
    the tuned copy to fly, and the gains chosen with their prediction."""
    out.mkdir(parents=True, exist_ok=True)
    lag = mission.from_dict(
        {"reference": {"segments": [{"duration_s": 1}]}, "vehicle": {"preset": v.preset}}
    ).vehicle.lags.speed_tau_s
    vehicle = out / "vehicle.yaml"
    vehicle.write_text(yaml.safe_dump({"vehicle": {"preset": v.preset}}))
    tuned = out / f"{name}_tuned.yaml"
    cmd = [
        sys.executable, "-m", "vfmav.cli", "tune", str(ROOT / "configs" / f"{name}.yaml"),
        "--vehicle", str(vehicle), "--write", str(tuned), "--json",
        "--plot", str(out / f"{name}_tune.png"), "--speed-lead", f"{lag:g}",
    ]  # fmt: skip
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=900, cwd=ROOT)
    if r.returncode != 0:
        raise RuntimeError(f"tune: {(r.stderr.strip().splitlines() or ['failed'])[-1]}")
    (out / "tune.json").write_text(r.stdout)
    got = json.loads(r.stdout)["chosen"]
    return tuned, (
        f"tuned on {v.preset}: k {got['k']:.3g}, c {got['c']:.3g}, leads {got['speed_lead_s']:g}"
        f" / {got['yaw_lead_s']:g} s, predicted {got['peak_m']:.3f} / {got['rms_m']:.3f} m"
    )


def fly_vfmav(
    v: Vehicle,
    name: str,
    method: str,
    b: Booted,
    out: Path,
    speedup: float,
    mission_file: Path | None = None,
) -> Row:
    """``vfmav run`` as a user runs it; ``method``: vf, nlgl, vf-yaw-rate (VF sent in the
    yaw-rate form whatever the autopilot) or tuned (VF on ``mission_file``, tune's copy)."""
    law = "nlgl" if method == "nlgl" else "vf"
    extra = ["--setpoint-form", "yaw-rate"] if method == "vf-yaw-rate" else []
    sc = scenario_of(name)
    out.mkdir(parents=True, exist_ok=True)
    cmd = [
        sys.executable,
        "-m",
        "vfmav.cli",
        "run",
        str(mission_file or ROOT / "configs" / f"{name}.yaml"),
        "--connect",
        b.vfmav_conn,
        "--set-mode",
        "--arm",
        "--set",
        "service.anchor=start",
        "--law",
        law,
        "--out",
        str(out),
        "--json",
        *extra,
    ]
    t0 = time.monotonic()
    timeout = sc.duration_s / speedup * 3 + 120
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout, cwd=ROOT)
    (out / "vfmav.log").write_text(r.stderr)
    label = {
        "vf": "VF",
        "nlgl": "NLGL",
        "vf-yaw-rate": "VF, yaw-rate form",
        "tuned": "VF, tuned by vfmav tune",
    }[method]
    row = Row(v.key, name, label, exit_status=str(r.returncode))
    row.wall_s = time.monotonic() - t0
    row.warnings = sorted({w for w in LOUD if w in r.stderr})
    return filled(row, r, name, out / f"{name}_{law}.csv")


def filled(row: Row, r: subprocess.CompletedProcess[str], name: str, run_csv: Path) -> Row:
    """The row from a vfmav run's JSON line (or its last error line) and its CSV."""
    last = r.stdout.strip().splitlines()
    if not last:
        row.note = (r.stderr.strip().splitlines() or ["no output"])[-1][:120]
        return row
    m = json.loads(last[-1])
    row.final_m = m["final_tracking_error_m"]
    row.settling_s = m["settling_time_s"]
    row.mean_speed_m_s = m["mean_speed_m_s"]
    row.saturated = m["saturated_fraction"]
    with run_csv.open() as f:
        rows = list(csv.DictReader(f))
    t = np.array([float(q["t_s"]) for q in rows])
    x = np.array([float(q["x_m"]) for q in rows])
    y = np.array([float(q["y_m"]) for q in rows])
    for k, val in cross_track_rows(name, t, x, y).items():
        setattr(row, k, val)
    return row


def set_param(m: Any, name: str, value: float, timeout_s: float = 10.0) -> bool:
    """PARAM_SET until the autopilot reports the value."""
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        m.mav.param_set_send(m.target_system, 1, name.encode(), value, mav.MAV_PARAM_TYPE_REAL32)
        msg = m.recv_match(type="PARAM_VALUE", blocking=True, timeout=1.0)
        if (
            msg is not None
            and str(msg.param_id).rstrip("\x00") == name
            and abs(float(msg.param_value) - value) < 1e-3
        ):
            return True
    return False


def trajectory_cap(v: Vehicle, name: str) -> float | None:
    """A trajectory must be caught up with: on ArduPilot the harness sets WP_SPEED (its
    GUIDED speed cap) to the mission's speed limit (rover_curve: 7 m/s against the default
    5); None for paths, which keep the vehicle's own cap (the skid rover's 3 m/s is part of
    what is measured), and for PX4."""
    sc = scenario_of(name)
    cap = sc.vehicle.limits.speed_max_m_s
    if v.autopilot != "ardupilot" or sc.trajectory is None or not math.isfinite(cap):
        return None
    return float(cap)


def raise_speed_cap(v: Vehicle, name: str, m: Any) -> str:
    """Set :func:`trajectory_cap` on the autopilot; what was set, for the row's note."""
    cap = trajectory_cap(v, name)
    if cap is None:
        return ""
    if not set_param(m, "WP_SPEED", cap):
        raise RuntimeError(f"WP_SPEED {cap:g} was not accepted")
    return f"WP_SPEED {cap:g}"


PILOT_CONN = "tcp:127.0.0.1:5762"
"""ArduPilot's SERIAL1: the pilot's link while vfmav identify holds SERIAL0."""


def fly_identify(v: Vehicle, b: Booted, m: Any, out: Path, speedup: float) -> Row:
    """``vfmav identify --json`` as a user runs it: identify waits for the pilot, and the
    harness, as the pilot, selects the guided mode and arms (identify does neither)."""
    out.mkdir(parents=True, exist_ok=True)
    cmd = [
        sys.executable, "-m", "vfmav.cli", "identify", "--connect", b.vfmav_conn,
        "--autopilot", v.autopilot, "--wait", "120", "--json", *v.identify_args,
    ]  # fmt: skip
    t0 = time.monotonic()
    if v.autopilot == "ardupilot":
        m.close()  # SERIAL0 is identify's; the pilot takes SERIAL1
        pilot = link(PILOT_CONN)
        mode = (1.0, 15.0, 0.0)
    else:
        pilot, mode = m, (1.0, 6.0, 0.0)
    proc = subprocess.Popen(
        cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=ROOT
    )
    try:
        time.sleep(3.0)
        armed = in_mode = False
        said = ""
        while not (armed and in_mode) and proc.poll() is None and time.monotonic() - t0 < 120:
            pilot.mav.heartbeat_send(mav.MAV_TYPE_GCS, mav.MAV_AUTOPILOT_INVALID, 0, 0, 0)
            in_mode = in_mode or enter_mode(pilot, mode, 1, v.autopilot == "px4")
            if in_mode and not armed:
                result = command(pilot, mav.MAV_CMD_COMPONENT_ARM_DISARM, 1.0)
                armed = result == 0
                if not armed:
                    text = last_statustext(pilot)
                    if text != said:
                        say(f"    the pilot's arm: result {result} ({text})")
                        said = text
        stdout, stderr = proc.communicate(timeout=600 / speedup + 300)
    finally:
        if proc.poll() is None:
            proc.kill()
        if pilot is not m:
            pilot.close()
    (out / "identify.log").write_text(stderr)
    row = Row(v.key, "identify", "identify", exit_status=str(proc.returncode))
    row.wall_s = time.monotonic() - t0
    if proc.returncode == 0 and stdout.strip():
        (out / "identified.json").write_text(stdout)
        got = json.loads(stdout.strip().splitlines()[-1])
        row.note = ", ".join(
            f"{k} {got[k]:.3g}" if isinstance(got[k], float) else f"{k} {got[k]}"
            for k in ("steering", "speed_max_m_s", "turn_radius_min_m",
                      "lateral_accel_max_m_s2", "telemetry_rate_hz")
            if got.get(k) is not None
        )  # fmt: skip
    else:
        row.note = (stderr.strip().splitlines() or ["no output"])[-1][:120]
    return row


def fly_model(v: Vehicle, name: str, out_root: Path, out: Path) -> Row:
    """The vehicle block ``vfmav identify`` measured on this autopilot, flown on the same
    mission in the built-in SITL (lockstep demo): how well the identified model predicts
    the real run. The mission's own speed limit stays where it is lower (the service plans
    with the lower of the two, as it did live)."""
    found = out_root / v.key / "identify_identify" / "identified.json"
    row = Row(v.key, name, "built-in SITL, identified model")
    if not found.exists():
        row.note = "no identify result to fly"
        return row
    result = json.loads(found.read_text().strip().splitlines()[-1])
    data = yaml.safe_load((ROOT / "configs" / f"{name}.yaml").read_text())
    block = vehicle_block(result)
    given = data.get("vehicle", {})
    block["start"] = given.get("start", {})
    cap = given.get("limits", {}).get("speed_max_m_s")
    if cap is not None and trajectory_cap(v, name) is not None:
        block["limits"]["speed_max_m_s"] = float(cap)  # make real raised the autopilot's cap
    elif cap is not None:
        block["limits"]["speed_max_m_s"] = min(float(cap), block["limits"]["speed_max_m_s"])
    data["vehicle"] = block
    out.mkdir(parents=True, exist_ok=True)
    copy = out / f"{name}.yaml"
    copy.write_text(yaml.safe_dump(data, sort_keys=False))
    cmd = [
        sys.executable, "-m", "vfmav.cli", "demo", str(copy), "--lockstep",
        "--out", str(out), "--json",
    ]  # fmt: skip
    t0 = time.monotonic()
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=600, cwd=ROOT)
    row.wall_s = time.monotonic() - t0
    row.exit_status = str(r.returncode)
    (out / "vfmav.log").write_text(r.stderr)
    if not r.stdout.strip():
        return filled(row, r, name, out)
    return filled(row, r, name, next(out.glob(f"{name}_*.csv")))


def _mission_items(
    m: Any, autopilot: str, points: list[tuple[float, float]], speed: float
) -> list[Any]:
    items = []
    seq = 0

    def item(cmd: int, lat: float, lon: float, p1: float = 0, p2: float = 0) -> None:
        nonlocal seq
        items.append(
            m.mav.mission_item_int_encode(
                m.target_system,
                1,
                seq,
                mav.MAV_FRAME_MISSION  # a DO_ command has no position (PX4 insists)
                if cmd == mav.MAV_CMD_DO_CHANGE_SPEED
                else mav.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT,
                cmd,
                0,
                1,
                p1,
                p2,
                -1 if cmd == mav.MAV_CMD_DO_CHANGE_SPEED else 0,
                0,
                round(lat * 1e7),
                round(lon * 1e7),
                0,
                mav.MAV_MISSION_TYPE_MISSION,
            )
        )
        seq += 1

    if autopilot == "ardupilot":  # item 0 is ArduPilot's home
        item(mav.MAV_CMD_NAV_WAYPOINT, *points[0])
    item(mav.MAV_CMD_DO_CHANGE_SPEED, 0, 0, 1, speed)
    for lat, lon in points:
        item(mav.MAV_CMD_NAV_WAYPOINT, lat, lon)
    return items


def enter_mode(
    m: Any, params: tuple[float, float, float], tries: int = 10, px4: bool | None = None
) -> bool:
    """DO_SET_MODE until the heartbeat shows the mode (PX4 acknowledges AUTO.MISSION, then
    refuses it while it is still checking a mission just uploaded). PX4's custom_mode packs
    the main mode in bits 16-23 and the sub-mode in 24-31 (``px4`` None: PX4 when a sub-mode
    is given)."""
    if px4 is None:
        px4 = params[2] != 0.0
    want = (int(params[1]) << 16) | (int(params[2]) << 24) if px4 else int(params[1])
    for _ in range(tries):
        command(m, mav.MAV_CMD_DO_SET_MODE, *params)
        end = time.monotonic() + 2.0
        while time.monotonic() < end:
            hb = m.recv_match(type="HEARTBEAT", blocking=True, timeout=0.5)
            if hb is not None and hb.get_srcComponent() == 1 and hb.custom_mode == want:
                return True
    return False


def last_statustext(m: Any) -> str:
    msg = m.recv_match(type="STATUSTEXT", blocking=True, timeout=1.0)
    return str(msg.text) if msg is not None else "(no message)"


def upload(m: Any, items: list[Any]) -> None:
    m.mav.mission_count_send(m.target_system, 1, len(items), mav.MAV_MISSION_TYPE_MISSION)
    end = time.monotonic() + 30.0
    while time.monotonic() < end:
        msg = m.recv_match(
            type=["MISSION_REQUEST_INT", "MISSION_REQUEST", "MISSION_ACK"], blocking=True, timeout=1
        )
        if msg is None:
            continue
        if msg.get_type() == "MISSION_ACK":
            if msg.type != mav.MAV_MISSION_ACCEPTED:
                raise RuntimeError(f"mission refused ({msg.type})")
            return
        m.mav.send(items[msg.seq])
    raise RuntimeError("mission upload timed out")


def fly_auto(v: Vehicle, name: str, spacing_m: float, m: Any, out: Path, speedup: float) -> Row:
    """The autopilot's own AUTO mode on the mission's path, waypoints every ``spacing_m``."""
    sc = scenario_of(name)
    out.mkdir(parents=True, exist_ok=True)
    m.setup_logfile(str(out / f"{name}_auto{spacing_m:g}.tlog"), mode="wb")
    t0 = time.monotonic()
    row = Row(v.key, name, f"AUTO, {spacing_m:g} m waypoints")
    for msg_id in (
        mav.MAVLINK_MSG_ID_LOCAL_POSITION_NED,
        mav.MAVLINK_MSG_ID_ATTITUDE,
        mav.MAVLINK_MSG_ID_GLOBAL_POSITION_INT,
    ):
        command(m, mav.MAV_CMD_SET_MESSAGE_INTERVAL, msg_id, 40_000)
    pos = m.recv_match(type="LOCAL_POSITION_NED", blocking=True, timeout=5)
    gpi = m.recv_match(type="GLOBAL_POSITION_INT", blocking=True, timeout=5)
    att = m.recv_match(type="ATTITUDE", blocking=True, timeout=5)
    if pos is None or gpi is None or att is None:
        row.note = "no pose"
        return row
    # the vehicle stands still: its global and local positions name the same point, so
    # local offsets from it project about it (no need for the EKF origin)
    here = Home(gpi.lat / 1e7, gpi.lon / 1e7, gpi.alt / 1e3)
    s0 = sc.mission.vehicle.start
    rot = att.yaw - s0.heading_rad  # mission frame -> NED, about the start point

    def to_ned(xm: float, ym: float) -> tuple[float, float]:
        dx, dy = xm - s0.x_m, ym - s0.y_m
        c, s = math.cos(rot), math.sin(rot)
        return pos.x + c * dx - s * dy, pos.y + s * dx + c * dy

    def to_mission(xn: float, yn: float) -> tuple[float, float]:
        dx, dy = xn - pos.x, yn - pos.y
        c, s = math.cos(-rot), math.sin(-rot)
        return s0.x_m + c * dx - s * dy, s0.y_m + s * dx + c * dy

    path = sc.path
    marks = [*np.arange(0.0, path.length_m, spacing_m), path.length_m]
    pts = []
    for s in marks:
        n, e = to_ned(float(np.interp(s, path.s, path.x)), float(np.interp(s, path.s, path.y)))
        pts.append(from_ned(here, n - pos.x, e - pos.y))
    speed = float(path.speed.max())
    items = _mission_items(m, v.autopilot, pts, speed)
    upload(m, items)
    auto = (1.0, 10.0, 0.0) if v.autopilot == "ardupilot" else (1.0, 4.0, 4.0)
    if command(m, mav.MAV_CMD_COMPONENT_ARM_DISARM, 1.0) != mav.MAV_RESULT_ACCEPTED:
        row.note = "arming refused: " + last_statustext(m)
        return row
    if not enter_mode(m, auto):
        row.note = "AUTO refused: " + last_statustext(m)
        return row
    last_seq = len(items) - 1
    track: list[tuple[float, float, float, float]] = []
    t_boot0: float | None = None
    limit_s = 3.0 * path.length_m / 1.0 + 60.0  # simulated seconds
    hb_wall = 0.0
    texts = (out / "autopilot.log").open("w")
    while True:
        msg = m.recv_match(
            type=["LOCAL_POSITION_NED", "MISSION_ITEM_REACHED", "STATUSTEXT"],
            blocking=True,
            timeout=1.0,
        )
        if time.monotonic() - hb_wall > 1.0:
            hb_wall = time.monotonic()
            m.mav.heartbeat_send(mav.MAV_TYPE_GCS, mav.MAV_AUTOPILOT_INVALID, 0, 0, 0)
        if msg is None:
            if time.monotonic() - t0 > limit_s / speedup + 60:
                row.note = "no telemetry"
                break
            continue
        if msg.get_type() == "STATUSTEXT":
            texts.write(f"{msg.text}\n")
            continue
        if msg.get_type() == "MISSION_ITEM_REACHED":
            if msg.seq >= last_seq:
                break
            continue
        t = msg.time_boot_ms / 1000.0
        t_boot0 = t if t_boot0 is None else t_boot0
        xm, ym = to_mission(msg.x, msg.y)
        track.append((t - t_boot0, xm, ym, math.hypot(msg.vx, msg.vy)))
        if t - t_boot0 > limit_s:
            row.note = f"did not finish in {limit_s:.0f} s"
            break
        if t - t_boot0 > 60.0 and math.hypot(xm - track[0][1], ym - track[0][2]) < 1.0:
            row.note = "did not move in 60 s"
            break
    texts.close()
    command(m, mav.MAV_CMD_COMPONENT_ARM_DISARM, 0.0)
    if m.logfile is not None:
        m.logfile.close()
        m.logfile = None
    row.wall_s = time.monotonic() - t0
    if len(track) < 10:
        row.note = row.note or "no track"
        return row
    a = np.array(track)
    with (out / f"{name}_auto{spacing_m:g}.csv").open("w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["t_s", "x_m", "y_m", "ground_speed_m_s"])
        w.writerows(a.round(4).tolist())
    for k, val in cross_track_rows(name, a[:, 0], a[:, 1], a[:, 2]).items():
        setattr(row, k, val)
    xt_end = float(sc.path.distances(a[-1:, 1], a[-1:, 2])[0])
    row.final_m = xt_end
    row.mean_speed_m_s = float(a[:, 3].mean())
    plot_track(sc, a[:, 1], a[:, 2], row.method, out / f"{name}_auto{spacing_m:g}.png")
    return row


def plot_track(sc: Any, x: Any, y: Any, label: str, png: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 6))
    ax.plot(sc.path.y, sc.path.x, color="0.6", lw=1.5, label="reference")
    ax.plot(y, x, lw=1.2, label=label)
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("east y (m)")
    ax.set_ylabel("north x (m)")
    ax.legend()
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(png, dpi=100)
    plt.close(fig)


def plot_compare(vehicle: str, name: str, out: Path, runs: list[tuple[str, Path]]) -> None:
    """Cross-track over time of every method on one vehicle and mission."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    sc = scenario_of(name)
    fig, (ax_map, ax) = plt.subplots(1, 2, figsize=(13, 5.5))
    ax_map.plot(sc.path.y, sc.path.x, color="0.6", lw=2, label="reference")
    for label, csv_path in runs:
        if not csv_path.exists():
            continue
        with csv_path.open() as f:
            rows = list(csv.DictReader(f))
        t = np.array([float(q["t_s"]) for q in rows])
        x = np.array([float(q["x_m"]) for q in rows])
        y = np.array([float(q["y_m"]) for q in rows])
        ax_map.plot(y, x, lw=1, label=label)
        ax.plot(t, sc.path.distances(x, y), lw=1, label=label)
    ax_map.set_aspect("equal", adjustable="datalim")
    ax_map.set_title(f"{vehicle}: {name}, map (north up)")
    ax_map.legend(fontsize=8)
    ax.set_yscale("symlog", linthresh=0.1)
    ax.set_xlabel("t (s)")
    ax.set_ylabel("cross-track (m)")
    ax.set_title("distance to the path")
    ax.legend(fontsize=8)
    for a in (ax_map, ax):
        a.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(out / f"{vehicle}_{name}.png", dpi=100)
    plt.close(fig)


# -- the table ----------------------------------------------------------------------------
def _noted(row: Row) -> str:
    return f" ({row.note})" if row.note else ""


def _f(v: float | None, digits: int = 3) -> str:
    return "-" if v is None else f"{v:.{digits}f}"


def table(rows: list[Row]) -> str:
    labels = {v.key: v.label for v in VEHICLES}
    head = (
        "| autopilot and model | mission | method | peak / RMS cross-track (m) | after 10 s (m) "
        "| final error (m) | settling (s) | mean speed (m/s) | saturated | warnings | exit |"
    )
    lines = [head, "|" + "---|" * 11]
    for r in rows:
        lines.append(
            f"| {labels[r.vehicle]} | {r.mission} | {r.method} | {_f(r.peak_m)} / {_f(r.rms_m)} "
            f"| {_f(r.peak_10_m)} / {_f(r.rms_10_m)} | {_f(r.final_m)} | {_f(r.settling_s, 1)} "
            f"| {_f(r.mean_speed_m_s, 2)} | "
            + ("-" if r.saturated is None else f"{100 * r.saturated:.0f}%")
            + f" | {', '.join(r.warnings) or '-'} | {r.exit_status}"
            + (f" ({r.note})" if r.note else "")
            + " |"
        )
    return "\n".join(lines)


def plan(v: Vehicle) -> list[tuple[str, str]]:
    """(mission, method) of one vehicle: VF and NLGL on each mission, AUTO on the paths;
    on PX4 also VF in ArduPilot's yaw-rate form, which PX4's rover ignores (the monitor's
    case)."""
    out = [("identify", "identify")]
    for name in v.missions:
        out += [(name, "vf"), (name, "nlgl"), (name, "model")]
        if scenario_of(name).trajectory is None:
            out.append((name, "tuned"))
        if scenario_of(name).trajectory is None:
            out += [(name, "auto5"), (name, "auto20")]
    if v.autopilot == "px4":
        out.append((v.missions[0], "vf-yaw-rate"))
    return out


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--out", type=Path, default=ROOT / "out" / "real")
    p.add_argument("--speedup", type=float, default=5.0, help="the SITLs' speed-up")
    p.add_argument("--only", action="append", default=[], help="vehicle keys to fly")
    p.add_argument("--missions", default="", help="comma-separated missions to fly (default: all)")
    p.add_argument(
        "--methods",
        default="identify,vf,nlgl,model,tuned,auto5,auto20,vf-yaw-rate",
        help="comma-separated",
    )
    args = p.parse_args(argv)
    roots = {"ardupilot": os.environ.get("ARDUPILOT_ROOT"), "px4": os.environ.get("PX4_ROOT")}
    for kind, var in (("ardupilot", "ARDUPILOT_ROOT"), ("px4", "PX4_ROOT")):
        if not roots[kind]:
            say(f"{var} not given: the {kind} runs are skipped")
    vehicles = [v for v in VEHICLES if roots[v.autopilot] and (not args.only or v.key in args.only)]
    methods = set(args.methods.split(","))
    missions = set(filter(None, args.missions.split(",")))
    jobs = [
        (v, name, meth)
        for v in vehicles
        for name, meth in plan(v)
        if meth in methods and (not missions or name in missions or meth == "identify")
    ]
    if not jobs:
        say("nothing to fly")
        return 0
    args.out.mkdir(parents=True, exist_ok=True)
    rows: list[Row] = []
    started = time.monotonic()

    def on_term(signum: int, frame: Any) -> None:
        raise KeyboardInterrupt

    signal.signal(signal.SIGTERM, on_term)
    try:
        for i, (v, name, meth) in enumerate(jobs, 1):
            root = Path(os.path.expanduser(roots[v.autopilot] or ""))
            run_dir = args.out / v.key / f"{name}_{meth}"
            what = (
                "the built-in SITL" if meth == "model" else f"booting the SITL (x{args.speedup:g})"
            )
            say(
                f"[{i}/{len(jobs)}] {v.key} {name} {meth}: {what} ... "
                f"({time.monotonic() - started:.0f} s so far)"
            )
            try:
                if meth == "model":
                    row = fly_model(v, name, args.out, run_dir)
                    rows.append(row)
                    say(f"    peak {_f(row.peak_m)} m, RMS {_f(row.rms_m)} m{_noted(row)}")
                    continue
                with booted(v, root, args.speedup) as (b, m):
                    if meth == "identify":
                        row = fly_identify(v, b, m, run_dir, args.speedup)
                    elif meth.startswith("auto"):
                        row = fly_auto(v, name, float(meth[4:]), m, run_dir, args.speedup)
                    else:
                        cap = raise_speed_cap(v, name, m)
                        m.close()  # the TCP port is the user's now
                        tuned, how = tune_copy(v, name, run_dir) if meth == "tuned" else (None, "")
                        row = fly_vfmav(v, name, meth, b, run_dir, args.speedup, tuned)
                        row.note = "; ".join(x for x in (cap, how, row.note) if x)
            except (RuntimeError, OSError, subprocess.TimeoutExpired) as exc:
                label = f"AUTO, {meth[4:]} m waypoints" if meth.startswith("auto") else meth.upper()
                row = Row(v.key, name, label, note=str(exc)[:120])
            rows.append(row)
            say(
                f"    peak {_f(row.peak_m)} m, RMS {_f(row.rms_m)} m, exit {row.exit_status}"
                f"{', ' + ', '.join(row.warnings) if row.warnings else ''}"
                f"{' (' + row.note + ')' if row.note else ''} in {row.wall_s:.0f} s"
            )
        for v in vehicles:
            for name in v.missions:
                runs = [
                    (meth, args.out / v.key / f"{name}_{meth}" / f"{name}_{meth}.csv")
                    for meth in ("vf", "nlgl")
                ] + [
                    (meth, args.out / v.key / f"{name}_{meth}" / f"{name}_{meth}.csv")
                    for meth in ("auto5", "auto20")
                ]
                plot_compare(v.key, name, args.out, runs)
    except KeyboardInterrupt:
        say("interrupted: stopping every process started")
        return 130
    finally:
        PROCS.stop_all()
    text = table(rows)
    took = time.monotonic() - started
    (args.out / "table.md").write_text(text + f"\n\n`make real` took {took:.0f} s.\n")
    (args.out / "table.json").write_text(json.dumps([r.__dict__ for r in rows], indent=1))
    print()
    print(text)
    print(f"\n`make real` took {took:.0f} s (speed-up {args.speedup:g}); results in {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
