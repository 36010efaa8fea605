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

On ArduPilot ``--model rover`` it also flies obstacle layouts (configs/real_fence_*.yaml)
with the SITL's proximity sensor (PRX1_TYPE 10, AVOID_ENABLE 0 so that only vfmav avoids,
both in the defaults the SITL starts with): the harness uploads the mission's obstacles as
the fence (mission_type FENCE) placed as ``service.anchor=start`` places the mission, reads
the fence back, checks that the eight sectors report what the built-in SITL's model of that
sensor predicts from the start, and flies VF with avoidance on and off; ``model`` flies the
same mission in the built-in SITL, whose ``sitl.proximity: ardupilot`` searches the fence
the same way. Their rows add the least clearance to the exclusion zones and to the fence,
the entries into either, and the time from passing the zones until back within 0.5 m of
the path for good.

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
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import yaml

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
os.environ.setdefault("MAVLINK20", "1")
from pymavlink import mavutil  # noqa: E402

from sitl.sensors import fence_search  # noqa: E402
from vfmav import guidance, mission  # noqa: E402
from vfmav.geo import Home, from_ned, to_ned  # noqa: E402
from vfmav.identify import vehicle_block  # noqa: E402
from vfmav.plot import draw_obstacles  # noqa: E402
from vfmav.world import Circle, Inclusion, Obstacle, Polygon, World, obstacles_from  # noqa: E402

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
    "BLOCKED",
    "TWO AVOIDERS",
)
BACK_ON_PATH_M = 0.5
"""An obstacle run is back on its path once within this of it for the rest of the run."""
FENCE_PARAMS = {"PRX1_TYPE": 10.0, "AVOID_ENABLE": 0.0}
"""The obstacle runs' defaults: ArduPilot's SITL proximity sensor, and its own avoidance off."""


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
    obstacle_missions: tuple[str, ...] = ()
    """Layouts flown with the autopilot's proximity sensor and the obstacles as its fence."""


VEHICLES = (
    Vehicle(
        "ap-rover",
        "ardupilot",
        "rover",
        "ArduPilot 4.7-dev, --model rover (car)",
        ("rover_path_following", "rover_curve"),
        "ardupilot-rover",
        ("--speed-low", "3", "--speed-high", "5"),
        ("real_fence_wall", "real_fence_pass"),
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
    zone_clearance_m: float | None = None
    """Least clearance to the exclusion zones (obstacle runs)."""
    fence_clearance_m: float | None = None
    """Least clearance to the inclusion fence (obstacle runs)."""
    entries: int | None = None
    """Times the vehicle entered taken space (a zone, or beyond the fence)."""
    back_on_path_s: float | None = None
    """From passing the last zone to back within BACK_ON_PATH_M of the path for good."""
    stall_s: float | None = None
    """Time commanded (near) zero speed with a yaw rate of 0.5 rad/s or more."""
    yaw_flips: int | None = None
    """Sign changes of a commanded yaw rate of 0.5 rad/s or more (a turn that flips)."""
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


def start_sitl(
    v: Vehicle,
    root: Path,
    scratch: Path,
    speedup: float,
    proximity: bool = False,
    px4_seed: int | None = None,
) -> Booted:
    if v.autopilot == "ardupilot":
        extra = {"LOG_DISARMED": 1.0, **(FENCE_PARAMS if proximity else {})}  # see REAL-SITL.md
        (scratch / "extra.parm").write_text("".join(f"{k} {x:g}\n" for k, x in extra.items()))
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
        **({PX4_SEED_VAR: str(px4_seed)} if px4_seed is not None else {}),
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


def wait_until_armable(
    m: Any, autopilot: str, started: float, prepare: Callable[[Any], None] | None = None
) -> None:
    """Wait for the estimator (ArduPilot: EKF_STATUS_REPORT and a 3D fix), call ``prepare``
    (the fence must be there before ArduPilot's proximity pre-arm check passes), then arm
    (and disarm at once) as soon as the autopilot allows it."""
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
    if prepare is not None:
        prepare(m)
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
def booted(
    v: Vehicle,
    root: Path,
    speedup: float,
    prepare: Callable[[Any], None] | None = None,
    px4_seed: int | None = None,
) -> Iterator[tuple[Booted, Any]]:
    """A fresh SITL, ready to arm; with ``prepare`` (the obstacle runs), with the proximity
    sensor and ``prepare`` called once the estimator is ready, before arming; with
    ``px4_seed``, PX4's SIH noise drawn from that seed (see :data:`PX4_SEED_VAR`)."""
    scratch = Path(tempfile.mkdtemp(prefix=f"vfmav-real-{v.key}-"))
    b = start_sitl(v, root, scratch, speedup, prepare is not None, px4_seed)
    try:
        t0 = time.monotonic()
        m = link(b.harness_conn)
        wait_until_armable(m, v.autopilot, t0, prepare)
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
    if method == "vf-noavoid":
        extra = ["--set", "avoidance.enabled=false"]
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
        "vf-noavoid": "VF, avoidance off",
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
    if scenario_of(name).mission.obstacles:
        speed = np.array([float(q["cmd_speed_m_s"]) for q in rows])
        yaw_rate = np.array([float(q["cmd_yaw_rate_rad_s"]) for q in rows])
        obstacle_rows(row, name, t, x, y, speed, yaw_rate)
    return row


def world_of(name: str) -> tuple[Obstacle, ...]:
    """The mission's obstacles in the mission frame, the inclusion fence among them."""
    return obstacles_from(scenario_of(name).mission.obstacles)


def obstacle_rows(
    row: Row,
    name: str,
    t: np.ndarray[Any, Any],
    x: np.ndarray[Any, Any],
    y: np.ndarray[Any, Any],
    cmd_speed: np.ndarray[Any, Any],
    cmd_yaw_rate: np.ndarray[Any, Any],
) -> None:
    """Clearances, entries into taken space, the way back to the path and stalls, from the
    track in the mission frame (the run's own clearance is its world's, which may leave the
    fence out)."""
    obs = world_of(name)
    zones = [o for o in obs if not isinstance(o, Inclusion)]
    fences = [o for o in obs if isinstance(o, Inclusion)]

    def least(group: Sequence[Obstacle]) -> np.ndarray[Any, Any]:
        return np.array([min(o.distance(a, b) for o in group) for a, b in zip(x, y, strict=True)])

    taken = np.zeros(len(t), bool)
    if zones:
        dz = least(zones)
        row.zone_clearance_m = float(dz.min())
        taken |= dz < 0.0
    if fences:
        df = least(fences)
        row.fence_clearance_m = float(df.min())
        taken |= df < 0.0
    row.entries = int(np.count_nonzero(taken[1:] & ~taken[:-1]) + taken[0])
    stalled = (np.abs(cmd_speed) < 0.05) & (np.abs(cmd_yaw_rate) >= 0.5)
    row.stall_s = float(np.sum(np.diff(t)[stalled[1:]])) if len(t) > 1 else 0.0
    hard = np.sign(cmd_yaw_rate[np.abs(cmd_yaw_rate) >= 0.5])
    row.yaw_flips = int(np.count_nonzero(hard[1:] != hard[:-1]))
    path = scenario_of(name).path
    pass_s = -math.inf
    for o in zones:
        if isinstance(o, Circle):
            c = path.closest_brute(o.centre_x_m, o.centre_y_m)
            pass_s = max(pass_s, c.s_m + o.radius_m)
        elif isinstance(o, Polygon):
            pass_s = max(pass_s, *(path.closest_brute(px, py).s_m for px, py in o.vertices))
    if not math.isfinite(pass_s):
        return
    along = np.array([path.closest_brute(a, b).s_m for a, b in zip(x, y, strict=True)])
    passed = np.nonzero(along >= pass_s)[0]
    if not len(passed):
        row.note = "; ".join(filter(None, (row.note, "never passed the zones")))
        return
    off = path.distances(x, y) > BACK_ON_PATH_M
    later = np.nonzero(off[passed[0] :])[0]
    back = passed[0] if not len(later) else passed[0] + later[-1] + 1
    if back < len(t):
        row.back_on_path_s = float(t[back] - t[passed[0]])
    else:
        row.note = "; ".join(filter(None, (row.note, "not back on the path by the end")))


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


def step_csv(folder: Path, name: str) -> Path | None:
    """The per-step CSV of the run of mission ``name`` in ``folder`` (not the sensed points'
    CSV beside it), or None."""
    got = sorted(p for p in folder.glob(f"{name}_*.csv") if not p.stem.endswith("_sensed"))
    return got[0] if got else None


def fly_model_obstacles(v: Vehicle, name: str, method: str, out: Path) -> Row:
    """An obstacle layout in the built-in SITL (lockstep demo) as the mission gives it: its
    preset vehicle, its ``sitl.proximity: ardupilot`` searching the fence as ArduPilot's SITL
    sensor does; ``model-noavoid`` with avoidance off."""
    off = method == "model-noavoid"
    row = Row(v.key, name, "built-in SITL" + (", avoidance off" if off else ""))
    out.mkdir(parents=True, exist_ok=True)
    cmd = [
        sys.executable, "-m", "vfmav.cli", "demo", str(ROOT / "configs" / f"{name}.yaml"),
        "--lockstep", "--out", str(out), "--json",
        *(["--set", "avoidance.enabled=false"] if off else []),
    ]  # fmt: skip
    t0 = time.monotonic()
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=600, cwd=ROOT)
    row.wall_s = time.monotonic() - t0
    row.exit_status = str(r.returncode)
    row.warnings = sorted({w for w in LOUD if w in r.stderr and w != "TWO AVOIDERS"})
    (out / "vfmav.log").write_text(r.stderr)
    if not r.stdout.strip():
        return filled(row, r, name, out)
    csv_path = step_csv(out, name)
    if csv_path is None:
        row.note = f"no per-step CSV in {out}"
        return row
    return filled(row, r, name, csv_path)


MODEL_SEEDS = tuple(range(1, 9))
"""The seeds of the built-in SITL's noise and wander the identified model is flown at: one
draw of a wander of degrees (PX4's) moves the peak by tens of percent, so the model's row is
each figure's median over these runs, and its note their range."""


def fly_model(v: Vehicle, name: str, out_root: Path, out: Path) -> Row:
    """The vehicle block ``vfmav identify`` measured on this autopilot, flown on the same
    mission in the built-in SITL (lockstep demo) at each of :data:`MODEL_SEEDS`: how well the
    identified model predicts the real run. The mission's own speed limit stays where it is
    lower (the service plans with the lower of the two, as it did live)."""
    found = out_root / v.key / "identify_identify" / "identified.json"
    row = Row(v.key, name, f"built-in SITL, identified model (median of {len(MODEL_SEEDS)} seeds)")
    if not found.exists():
        row.note = "no identify result to fly"
        return row
    result = json.loads(found.read_text().strip().splitlines()[-1])
    data = yaml.safe_load((ROOT / "configs" / f"{name}.yaml").read_text())
    block = vehicle_block(result)
    given = data.get("vehicle", {})
    # the real SITL starts every run at rest, whatever speed the mission starts offline at
    block["start"] = {**given.get("start", {}), "speed_m_s": 0.0}
    cap = given.get("limits", {}).get("speed_max_m_s")
    if cap is not None and trajectory_cap(v, name) is not None:
        block["limits"]["speed_max_m_s"] = float(cap)  # make real raised the autopilot's cap
    elif cap is not None:
        block["limits"]["speed_max_m_s"] = min(float(cap), block["limits"]["speed_max_m_s"])
    data["vehicle"] = block
    out.mkdir(parents=True, exist_ok=True)
    copy = out / f"{name}.yaml"
    copy.write_text(yaml.safe_dump(data, sort_keys=False))
    t0 = time.monotonic()
    seeds: list[Row] = []
    for seed in MODEL_SEEDS:
        here = out / f"seed_{seed}"
        cmd = [
            sys.executable, "-m", "vfmav.cli", "demo", str(copy), "--lockstep",
            "--out", str(here), "--json", "--set", f"sitl.seed={seed}",
        ]  # fmt: skip
        r = subprocess.run(cmd, capture_output=True, text=True, timeout=600, cwd=ROOT)
        here.mkdir(parents=True, exist_ok=True)
        (here / "vfmav.log").write_text(r.stderr)
        row.exit_status = str(r.returncode)
        row.wall_s = time.monotonic() - t0
        if not r.stdout.strip():
            row = filled(row, r, name, here)  # its last error line is the note
            row.note = f"seed {seed}: {row.note}"
            return row
        csv_path = step_csv(here, name)
        if csv_path is None:
            row.note = f"seed {seed}: no per-step CSV in {here}"
            return row
        seeds.append(
            filled(Row(v.key, name, row.method, exit_status=row.exit_status), r, name, csv_path)
        )
    row.wall_s = time.monotonic() - t0
    return seed_median(row, seeds)


def seed_median(row: Row, seeds: Sequence[Row], numbers: Sequence[int] = MODEL_SEEDS) -> Row:
    """``row`` with each figure the median of the seeds' runs (a settling time only if every
    seed settled: a median of those that did would flatter the model), their exit statuses
    (one, when they agree; else each with its count, in the note too), and the range of peak
    and RMS in its note."""
    for name in (
        "peak_m", "rms_m", "peak_10_m", "rms_10_m", "final_m", "settling_s", "mean_speed_m_s",
        "saturated",
    ):  # fmt: skip
        got = [getattr(s, name) for s in seeds if getattr(s, name) is not None]
        whole = len(got) == len(seeds) or name != "settling_s"
        setattr(row, name, float(np.median(got)) if got and whole else None)
    statuses = sorted({s.exit_status for s in seeds})
    row.exit_status = "/".join(statuses)
    notes = []
    if len(statuses) > 1:
        counts = ", ".join(
            f"exit {x} in {sum(s.exit_status == x for s in seeds)}" for x in statuses
        )
        notes.append(counts)
    unsettled = sum(s.settling_s is None for s in seeds)
    if 0 < unsettled < len(seeds):
        notes.append(f"{unsettled} of {len(seeds)} never settled")
    peaks = [s.peak_m for s in seeds if s.peak_m is not None]
    rmss = [s.rms_m for s in seeds if s.rms_m is not None]
    if peaks and rmss:
        notes.append(
            f"seeds {seed_list(numbers)}: peak {min(peaks):.3f}-{max(peaks):.3f}, "
            f"RMS {min(rmss):.3f}-{max(rmss):.3f} m"
        )
    row.note = "; ".join(notes)
    return row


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


def upload(m: Any, items: list[Any], mission_type: int = mav.MAV_MISSION_TYPE_MISSION) -> None:
    m.mav.mission_count_send(m.target_system, 1, len(items), mission_type)
    end = time.monotonic() + 30.0
    while time.monotonic() < end:
        msg = m.recv_match(
            type=["MISSION_REQUEST_INT", "MISSION_REQUEST", "MISSION_ACK"], blocking=True, timeout=1
        )
        if msg is None:
            continue
        if getattr(msg, "mission_type", mission_type) != mission_type:
            continue
        if msg.get_type() == "MISSION_ACK":
            if msg.type != mav.MAV_MISSION_ACCEPTED:
                raise RuntimeError(f"mission refused ({msg.type})")
            return
        m.mav.send(items[msg.seq])
    raise RuntimeError("mission upload timed out")


@dataclass(frozen=True)
class Anchor:
    """The mission frame placed as ``service.anchor=start`` places it: at the vehicle's pose
    (LOCAL_POSITION_NED, ATTITUDE yaw) while it stands at the start. Its global and local
    positions then name the same point, so local offsets project about it (no need for the
    EKF origin)."""

    here: Home
    north_m: float
    east_m: float
    rot_rad: float  # mission frame -> NED, about the start point
    start_x_m: float
    start_y_m: float

    def to_ned(self, xm: float, ym: float) -> tuple[float, float]:
        dx, dy = xm - self.start_x_m, ym - self.start_y_m
        c, s = math.cos(self.rot_rad), math.sin(self.rot_rad)
        return self.north_m + c * dx - s * dy, self.east_m + s * dx + c * dy

    def to_mission(self, xn: float, yn: float) -> tuple[float, float]:
        dx, dy = xn - self.north_m, yn - self.east_m
        c, s = math.cos(-self.rot_rad), math.sin(-self.rot_rad)
        return self.start_x_m + c * dx - s * dy, self.start_y_m + s * dx + c * dy

    def to_lat_lon(self, xm: float, ym: float) -> tuple[float, float]:
        n, e = self.to_ned(xm, ym)
        return from_ned(self.here, n - self.north_m, e - self.east_m)


def anchor_at_start(m: Any, ms: Any) -> Anchor | None:
    """:class:`Anchor` from the vehicle's pose now (None without one)."""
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
        return None
    s0 = ms.vehicle.start
    return Anchor(
        Home(gpi.lat / 1e7, gpi.lon / 1e7, gpi.alt / 1e3),
        float(pos.x),
        float(pos.y),
        float(att.yaw) - s0.heading_rad,
        s0.x_m,
        s0.y_m,
    )


def fence_items(m: Any, anchor: Anchor, obs: Sequence[Obstacle]) -> list[Any]:
    """The obstacles as ArduPilot's fence items (mission_type FENCE, frame GLOBAL): an
    inclusion polygon's vertices (5001, param1 = their count), an exclusion polygon's
    (5002), an exclusion circle (5004, param1 = radius)."""
    items: list[Any] = []

    def item(cmd: int, p1: float, lat: float, lon: float) -> None:
        items.append(
            m.mav.mission_item_int_encode(
                m.target_system, 1, len(items), mav.MAV_FRAME_GLOBAL, cmd, 0, 1,
                p1, 0, 0, 0, round(lat * 1e7), round(lon * 1e7), 0, mav.MAV_MISSION_TYPE_FENCE,
            )
        )  # fmt: skip

    for o in obs:
        if isinstance(o, Circle):
            item(
                mav.MAV_CMD_NAV_FENCE_CIRCLE_EXCLUSION,
                o.radius_m,
                *anchor.to_lat_lon(o.centre_x_m, o.centre_y_m),
            )
            continue
        cmd = (
            mav.MAV_CMD_NAV_FENCE_POLYGON_VERTEX_INCLUSION
            if isinstance(o, Inclusion)
            else mav.MAV_CMD_NAV_FENCE_POLYGON_VERTEX_EXCLUSION
        )
        for vx, vy in o.vertices:
            item(cmd, len(o.vertices), *anchor.to_lat_lon(vx, vy))
    return items


def fence_count(m: Any) -> int | None:
    """How many fence items the autopilot holds (MISSION_REQUEST_LIST, mission_type FENCE)."""
    m.mav.mission_request_list_send(m.target_system, 1, mav.MAV_MISSION_TYPE_FENCE)
    end = time.monotonic() + 5.0
    while time.monotonic() < end:
        msg = m.recv_match(type="MISSION_COUNT", blocking=True, timeout=1.0)
        if msg is not None and msg.mission_type == mav.MAV_MISSION_TYPE_FENCE:
            # end the transaction (we do not read the items themselves)
            m.mav.mission_ack_send(
                m.target_system, 1, mav.MAV_MISSION_ACCEPTED, mav.MAV_MISSION_TYPE_FENCE
            )
            return int(msg.count)
    return None


def read_param(m: Any, name: str, timeout_s: float = 5.0) -> float | None:
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        m.mav.param_request_read_send(m.target_system, 1, name.encode(), -1)
        msg = m.recv_match(type="PARAM_VALUE", blocking=True, timeout=1.0)
        if msg is not None and str(msg.param_id).rstrip("\x00") == name:
            return float(msg.param_value)
    return None


SECTOR_TOLERANCE_M = 0.5
"""How far a real sector reading at the start may be from the model's prediction."""


def prepare_fence(name: str, notes: list[str]) -> Callable[[Any], None]:
    """What an obstacle run does once the estimator is ready: checks the proximity defaults,
    uploads the mission's obstacles as the fence, reads it back, and checks that DISTANCE_SENSOR
    ids 10-17 arrive with what the built-in model of the sensor predicts from the start."""
    sc = scenario_of(name)
    obs = world_of(name)

    def prepare(m: Any) -> None:
        for p, value in FENCE_PARAMS.items():
            held_value = read_param(m, p)
            if held_value is None or abs(held_value - value) > 1e-3:
                raise RuntimeError(f"{p} is {held_value}, not {value:g}")
        anchor = anchor_at_start(m, sc.mission)
        if anchor is None:
            raise RuntimeError("no pose to place the fence")
        items = fence_items(m, anchor, obs)
        upload(m, items, mav.MAV_MISSION_TYPE_FENCE)
        held = fence_count(m)
        if held != len(items):
            raise RuntimeError(f"the fence reads back {held} items, {len(items)} were sent")
        command(m, mav.MAV_CMD_SET_MESSAGE_INTERVAL, mav.MAVLINK_MSG_ID_DISTANCE_SENSOR, 100_000)
        got: dict[int, float] = {}
        end = time.monotonic() + 20.0
        while time.monotonic() < end and len(got) < 8:
            msg = m.recv_match(type="DISTANCE_SENSOR", blocking=True, timeout=1.0)
            if msg is not None and 10 <= msg.id <= 17 and msg.orientation == msg.id - 10:
                got[msg.id - 10] = msg.current_distance / 100.0
        if len(got) < 8:
            raise RuntimeError(f"the proximity sectors sent {sorted(got)} of 0-7")
        # the model's prediction from the start pose, in the mission frame: the true pose
        # (SIMSTATE), which the sensor uses, may be off the estimate the frame is placed on
        s0 = sc.mission.vehicle.start
        x0, y0, h0 = s0.x_m, s0.y_m, s0.heading_rad
        command(m, mav.MAV_CMD_SET_MESSAGE_INTERVAL, mav.MAVLINK_MSG_ID_SIMSTATE, 100_000)
        att = m.recv_match(type="ATTITUDE", blocking=True, timeout=3)
        sim = m.recv_match(type="SIMSTATE", blocking=True, timeout=3)
        if sim is not None and att is not None:
            n, e = to_ned(anchor.here, sim.lat / 1e7, sim.lng / 1e7)
            x0, y0 = anchor.to_mission(anchor.north_m + n, anchor.east_m + e)
            h0 += math.remainder(float(sim.yaw) - float(att.yaw), 2.0 * math.pi)
            notes.append(
                f"estimate off the truth at the start by {math.hypot(x0 - s0.x_m, y0 - s0.y_m):.2f}"
                f" m, {math.degrees(h0 - s0.heading_rad):+.1f} deg"
            )
        world = World(obs)
        want = [fence_search(world, x0, y0, h0 + i * math.pi / 4) for i in range(8)]
        worst = max(abs(got[i] - want[i]) for i in range(8))
        seen = "/".join(f"{got[i]:.1f}" for i in range(8))
        notes.append(
            f"fence {len(items)} items; sectors at the start {seen} m (model within {worst:.2f} m)"
        )
        if worst > SECTOR_TOLERANCE_M:
            raise RuntimeError(
                f"the sectors read {[round(got[i], 2) for i in range(8)]} m at the start, the "
                f"model says {[round(w, 2) for w in want]}"
            )

    return prepare


def fly_auto(v: Vehicle, name: str, spacing_m: float, m: Any, out: Path, speedup: float) -> Row:
    """The autopilot's own AUTO mode on the mission's path, waypoints every ``spacing_m``."""
    sc = scenario_of(name)
    out.mkdir(parents=True, exist_ok=True)
    m.setup_logfile(str(out / f"{name}_auto{spacing_m:g}.tlog"), mode="wb")
    t0 = time.monotonic()
    row = Row(v.key, name, f"AUTO, {spacing_m:g} m waypoints")
    anchor = anchor_at_start(m, sc.mission)
    if anchor is None:
        row.note = "no pose"
        return row
    to_mission = anchor.to_mission

    path = sc.path
    marks = [*np.arange(0.0, path.length_m, spacing_m), path.length_m]
    pts = []
    for s in marks:
        pts.append(
            anchor.to_lat_lon(
                float(np.interp(s, path.s, path.x)), float(np.interp(s, path.s, path.y))
            )
        )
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
    draw_obstacles(ax_map, world_of(name))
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
    ax.set_yscale("symlog", linthresh=0.1)
    ax.set_xlabel("t (s)")
    ax.set_ylabel("cross-track (m)")
    ax.set_title("distance to the path")
    for a in (ax_map, ax):
        if a.get_legend_handles_labels()[0]:  # a run that left no CSV draws nothing
            a.legend(fontsize=8)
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
    if any(r.zone_clearance_m is not None or r.fence_clearance_m is not None for r in rows):
        return obstacle_table(rows)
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


def obstacle_table(rows: list[Row]) -> str:
    """The table with the obstacle runs' columns: least clearance to the zones and the fence,
    entries into either, the time back on the path after the zones, stalls."""
    labels = {v.key: v.label for v in VEHICLES}
    lines = [
        "| autopilot and model | mission | method | clearance zones / fence (m) | entries "
        "| back on path (s) | stalled (s) / yaw flips | peak / RMS cross-track (m) "
        "| final error (m) | warnings | exit |",
        "|" + "---|" * 11,
    ]
    for r in rows:
        lines.append(
            f"| {labels[r.vehicle]} | {r.mission} | {r.method} "
            f"| {_f(r.zone_clearance_m, 2)} / {_f(r.fence_clearance_m, 2)} "
            f"| {'-' if r.entries is None else r.entries} | {_f(r.back_on_path_s, 1)} "
            f"| {_f(r.stall_s, 1)} / {'-' if r.yaw_flips is None else r.yaw_flips} "
            f"| {_f(r.peak_m)} / {_f(r.rms_m)} | {_f(r.final_m)} "
            f"| {', '.join(r.warnings) or '-'} | {r.exit_status}"
            + (f" ({r.note})" if r.note else "")
            + " |"
        )
    return "\n".join(lines)


def summary(row: Row, fenced: bool) -> str:
    """One line of a run for the progress output."""
    seen = (
        f", clearance zones {_f(row.zone_clearance_m, 2)} / fence "
        f"{_f(row.fence_clearance_m, 2)} m, {row.entries} entries, back on the path "
        f"{_f(row.back_on_path_s, 1)} s, stalled {_f(row.stall_s, 1)} s, {row.yaw_flips} yaw flips"
        if fenced
        else ""
    )
    return (
        f"peak {_f(row.peak_m)} m, RMS {_f(row.rms_m)} m, exit {row.exit_status}{seen}"
        f"{', ' + ', '.join(row.warnings) if row.warnings else ''}"
        f"{' (' + row.note + ')' if row.note else ''} in {row.wall_s:.0f} s"
    )


PX4_SEED_VAR = "PX4_SIH_SEED"
"""The environment variable a PX4 tree patched with benchmarks/px4_sih_seed.patch seeds its
SIH noise from (stock PX4 seeds it with the constant 1234, so every boot draws from one
sequence and its runs are a few draws, each repeated)."""


def fly_vf_seeds(
    v: Vehicle, name: str, root: Path, out: Path, speedup: float, seeds: Sequence[int]
) -> Row:
    """VF on PX4 once per SIH noise seed, each its own boot: the row is each figure's median
    (as the model's over its seeds), the range and any failed seed in its note."""
    row = Row(v.key, name, f"VF, median of {len(seeds)} PX4 noise seeds")
    flown: list[tuple[int, Row]] = []
    notes: list[str] = []
    t0 = time.monotonic()
    for seed in seeds:
        try:
            with booted(v, root, speedup, px4_seed=seed) as (b, m):
                cap = raise_speed_cap(v, name, m)
                m.close()  # the port is the service's now
                one = fly_vfmav(v, name, "vf", b, out / f"seed_{seed}", speedup)
        except (RuntimeError, OSError, subprocess.TimeoutExpired) as exc:
            notes.append(f"seed {seed}: {str(exc)[:60]}")
            say(f"    {notes[-1]}")
            continue
        say(f"    seed {seed}: {summary(one, False)}")
        if one.peak_m is None:
            notes.append(f"seed {seed}: {one.note or 'no figures'}"[:80])
            continue
        if cap and cap not in notes:
            notes.insert(0, cap)
        row.warnings = sorted({*row.warnings, *one.warnings})
        flown.append((seed, one))
    row.wall_s = time.monotonic() - t0
    if flown:
        row.method = f"VF, median of {len(flown)} PX4 noise seeds"  # of those that flew
        row = seed_median(row, [r for _, r in flown], [n for n, _ in flown])
    row.note = "; ".join(x for x in (row.note, *notes) if x)
    return row


def seed_list(numbers: Sequence[int]) -> str:
    """The seeds as runs: ``13-18, 21, 23-28``."""
    runs: list[list[int]] = []
    for n in numbers:
        if runs and n == runs[-1][-1] + 1:
            runs[-1].append(n)
        else:
            runs.append([n])
    return ", ".join(f"{r[0]}-{r[-1]}" if len(r) > 1 else str(r[0]) for r in runs)


def parse_seeds(text: str) -> tuple[int, ...]:
    """``13-18,21`` -> (13, ..., 18, 21); ValueError naming the bad part."""
    out: list[int] = []
    for part in filter(None, (x.strip() for x in text.split(","))):
        lo, sep, hi = part.partition("-")
        try:
            first, last = int(lo), int(hi if sep else lo)
        except ValueError:
            raise ValueError(f"--px4-seeds: {part!r} is not a seed or a range N-M") from None
        if first < 0 or last < first:
            raise ValueError(f"--px4-seeds: {part!r} is not a range of seeds from low to high")
        out += range(first, last + 1)
    if not out:
        raise ValueError("--px4-seeds: no seed given")
    return tuple(dict.fromkeys(out))


def px4_reads_seed(root: Path) -> bool:
    """Whether the PX4 build under ``root`` was patched to read :data:`PX4_SEED_VAR`."""
    binary = root / "build/px4_sitl_default/bin/px4"
    try:
        return PX4_SEED_VAR.encode() in binary.read_bytes()
    except OSError:
        return False


def against_real(model: Row, rows: Sequence[Row]) -> str:
    """The model row's peak and RMS against the VF row of the same vehicle and mission."""
    for real in rows:
        if (real.vehicle, real.mission) != (model.vehicle, model.mission):
            continue
        if real.method != "VF" and not real.method.startswith("VF, median of"):
            continue  # the plain VF run (or its seeds' median), not NLGL, tuned, yaw-rate form
        if real.peak_m and real.rms_m and model.peak_m is not None and model.rms_m is not None:
            return (
                f"against the real {real.method}: {model.peak_m / real.peak_m - 1:+.0%} / "
                f"{model.rms_m / real.rms_m - 1:+.0%}"
            )
    return ""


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
    for name in v.obstacle_missions:
        out += [(name, m) for m in ("vf", "vf-noavoid", "model", "model-noavoid")]
    return out


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--out", type=Path, default=ROOT / "out" / "real")
    p.add_argument("--speedup", type=float, default=5.0, help="the SITLs' speed-up")
    p.add_argument("--only", action="append", default=[], help="vehicle keys to fly")
    p.add_argument("--missions", default="", help="comma-separated missions to fly (default: all)")
    p.add_argument(
        "--methods",
        default="identify,vf,nlgl,model,tuned,auto5,auto20,vf-yaw-rate,vf-noavoid,model-noavoid",
        help="comma-separated",
    )
    p.add_argument(
        "--px4-seeds",
        default="",
        help="fly PX4's VF runs once per SIH noise seed (e.g. 13-18,21-28), the row their\n"
        "median; needs a PX4 tree patched with benchmarks/px4_sih_seed.patch",
    )
    args = p.parse_args(argv)
    try:
        px4_seeds = parse_seeds(args.px4_seeds) if args.px4_seeds else ()
    except ValueError as exc:
        say(f"error: {exc}")
        return 2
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
    px4_root = Path(os.path.expanduser(roots["px4"] or ""))
    if px4_seeds and any(v.autopilot == "px4" for v, _, _ in jobs) and not px4_reads_seed(px4_root):
        say(
            f"error: --px4-seeds: the PX4 build in {px4_root} does not read {PX4_SEED_VAR}: "
            "apply benchmarks/px4_sih_seed.patch to it (git apply) and rebuild"
        )
        return 2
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
                "the built-in SITL"
                if meth.startswith("model")
                else f"booting the SITL (x{args.speedup:g})"
            )
            say(
                f"[{i}/{len(jobs)}] {v.key} {name} {meth}: {what} ... "
                f"({time.monotonic() - started:.0f} s so far)"
            )
            fenced = name in v.obstacle_missions
            try:
                if meth == "model" and not fenced:
                    row = fly_model(v, name, args.out, run_dir)
                    row.note = "; ".join(x for x in (row.note, against_real(row, rows)) if x)
                    rows.append(row)
                    say(f"    peak {_f(row.peak_m)} m, RMS {_f(row.rms_m)} m{_noted(row)}")
                    continue
                if meth.startswith("model"):
                    row = fly_model_obstacles(v, name, meth, run_dir)
                    rows.append(row)
                    say(f"    {summary(row, fenced)}")
                    continue
                if meth == "vf" and v.autopilot == "px4" and px4_seeds and not fenced:
                    row = fly_vf_seeds(v, name, root, run_dir, args.speedup, px4_seeds)
                    rows.append(row)
                    say(f"    {summary(row, fenced)}")
                    continue
                notes: list[str] = []
                prepare = prepare_fence(name, notes) if fenced else None
                with booted(v, root, args.speedup, prepare) as (b, m):
                    if meth == "identify":
                        row = fly_identify(v, b, m, run_dir, args.speedup)
                    elif meth.startswith("auto"):
                        row = fly_auto(v, name, float(meth[4:]), m, run_dir, args.speedup)
                    else:
                        cap = raise_speed_cap(v, name, m)
                        m.close()  # the TCP port is the user's now
                        tuned, how = tune_copy(v, name, run_dir) if meth == "tuned" else (None, "")
                        row = fly_vfmav(v, name, meth, b, run_dir, args.speedup, tuned)
                        row.note = "; ".join(x for x in (cap, how, *notes, row.note) if x)
            except (RuntimeError, OSError, subprocess.TimeoutExpired) as exc:
                label = f"AUTO, {meth[4:]} m waypoints" if meth.startswith("auto") else meth.upper()
                row = Row(v.key, name, label, note=str(exc)[:120])
            rows.append(row)
            say(f"    {summary(row, fenced)}")
        for v in vehicles:
            for name in v.obstacle_missions:
                found: list[tuple[str, Path]] = []
                for meth in ("vf", "vf-noavoid", "model", "model-noavoid"):
                    got = step_csv(args.out / v.key / f"{name}_{meth}", name)
                    found += [(meth, got)] if got is not None else []
                if found:
                    plot_compare(v.key, name, args.out, found)
            for name in v.missions:
                runs = [
                    (meth, args.out / v.key / f"{name}_{meth}" / f"{name}_{meth}.csv")
                    for meth in ("vf", "nlgl", "auto5", "auto20")
                ]
                seeded = args.out / v.key / f"{name}_vf"  # --px4-seeds: one CSV per seed
                runs += [
                    (f"vf, {d.name.replace('_', ' ')}", d / f"{name}_vf.csv")
                    for d in sorted(seeded.glob("seed_*"), key=lambda d: int(d.name[5:]))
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
