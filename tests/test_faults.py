"""Faulty links and an autopilot restart: the service keeps working or says so and fails safe.

The rows are those of the README's faults table (benchmarks/faults_table.py prints it)."""

from __future__ import annotations

import itertools
import math
import signal
import socket
import sys
import time
from pathlib import Path

import pytest
from sitl_harness import ROOT, circle_mission, cli, cli_process, connect, recv, sitl

sys.path.insert(0, str(ROOT / "benchmarks"))
import faults_table

pytestmark = pytest.mark.e2e


@pytest.mark.parametrize("faults", faults_table.FAULTS)
@pytest.mark.parametrize("mission", faults_table.MISSIONS)
def test_mission_under_link_faults(mission: str, faults: str) -> None:
    row = faults_table.fly(mission, faults)
    assert row.returncode == (3 if row.failsafe else 0)  # a fail-safe stop aborts the run
    m = row.metrics
    assert m["collisions"] == 0
    assert m["not_following"] == []  # faults on the link are not a vehicle disobeying
    if mission == "paper_path_following":
        # tracking holds under 3 m, or the service stopped the vehicle and said so
        assert m["max_cross_track_m"] < 3.0 or row.failsafe
    else:
        assert m["min_obstacle_clearance_m"] > 0.0
    if "loss=0.3" in faults or "delay_ms=200" in faults:
        # a fault past what the law absorbs is said out loud: a warning or a fail-safe stop
        assert row.link_warning or row.failsafe
    if "delay_ms=200" in faults:
        assert row.failsafe  # 0.4 s of loop age: the service stops rather than steer


def test_fault_spec_errors_are_one_line() -> None:
    r = cli("demo", str(ROOT / "configs" / "paper_line.yaml"), "--link-faults", "loss=2")
    assert r.returncode == 2
    assert r.stderr.strip().count("\n") == 0 and "probability" in r.stderr


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


HOME = (-35.363261, 149.165230)
MOVED_M = 30.0
"""The restarted autopilot's origin: this far north of the first (a vehicle's new origin is
where it is at its first fix after the restart)."""


@pytest.mark.parametrize("after", ["abort", "resume"])
def test_autopilot_restart_mid_mission(tmp_path: Path, after: str) -> None:
    port = free_port()
    mission = tmp_path / "m.yaml"
    mission.write_text(circle_mission("restart_circle", f"after_restart: {after}"))
    endpoint = (f"tcpin:127.0.0.1:{port}",)
    lat, lon = HOME
    moved = f"{lat + MOVED_M / 111_320.0:.9f},{lon},584"
    with sitl("--speedup", "4", f"--home={lat},{lon},584", endpoints=endpoint) as first:
        svc = cli_process(
            "run",
            str(mission),
            "--connect",
            first.tcp(),
            "--arm",
            "--set-mode",
            "--out",
            str(tmp_path),
        )
        try:
            gcs = connect(first.tcp(), source_system=250)
            end = time.monotonic() + 30
            while time.monotonic() < end:  # fly until the autopilot clock is past 20 s
                p = recv(gcs, "LOCAL_POSITION_NED")
                if p is not None and p.time_boot_ms > 20_000:
                    break
            gcs.close()
            first.proc.send_signal(signal.SIGKILL)
            first.proc.wait()
            with sitl("--speedup", "4", f"--home={moved}", endpoints=endpoint) as second:
                gcs = connect(second.tcp(), source_system=250)
                if after == "abort":
                    _, err = svc.communicate(timeout=60)
                    assert svc.returncode == 3, err[-2000:]
                    assert "AUTOPILOT RESTARTED" in err and "aborted" in err
                    # it stopped commanding: the new vehicle never moved
                    p = recv(gcs, "LOCAL_POSITION_NED")
                    assert p is not None and (p.vx, p.vy) == (0.0, 0.0)
                else:
                    end = time.monotonic() + 40
                    moving = False
                    while time.monotonic() < end and not moving:
                        p = recv(gcs, "LOCAL_POSITION_NED")
                        moving = p is not None and abs(p.vx) + abs(p.vy) > 2.0
                    assert moving, "guidance did not resume on the restarted autopilot"
                    svc.send_signal(signal.SIGTERM)
                    _, err = svc.communicate(timeout=30)
                    assert svc.returncode == 0
                    assert "AUTOPILOT RESTARTED" in err and "resumes" in err
                    assert "with its origin 30.0 m away (N 30.0 E 0.0)" in err
                    # where the restarted vehicle stood (its start, about the new origin) is
                    # 30 m north of the first one's start in the mission: the first step after
                    # the restart sees it there
                    rows = [
                        [float(v) for v in r.split(",")[1:3]]
                        for r in (tmp_path / "restart_circle_vf.csv").read_text().splitlines()[1:]
                    ]
                    jumps = [b for a, b in itertools.pairwise(rows) if math.dist(a, b) > 5.0]
                    assert len(jumps) == 1, jumps
                    assert jumps[0] == [
                        pytest.approx(MOVED_M, abs=0.5),
                        pytest.approx(0.0, abs=0.5),
                    ]
                gcs.close()
        finally:
            if svc.poll() is None:
                svc.kill()
                svc.wait()
