"""A ground station sees what vfmav does: its lines as STATUSTEXT of the right severity and
its guidance values as NAMED_VALUE_FLOAT, routed by the autopilot to MAVProxy on another of
its links; MAVProxy's own log of the session graphs the cross-track."""

from __future__ import annotations

import logging
import os
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest
from sitl_harness import cli, mavproxy, mavutil, sitl

from vfmav.mavlink import codec as mc

pytest.importorskip("MAVProxy")

MISSION = """
name: gcs
reference:
  mode: path
  shape: waypoints
  waypoints_m: [[0, 0], [120, 0]]
  speed_m_s: 4
vehicle:
  start: {x_m: 0, y_m: 0, heading_rad: 0, speed_m_s: 0}
  limits: {speed_max_m_s: 6, yaw_rate_max_rad_s: 1.0, accel_max_m_s2: 2}
guidance: {k: 0.4, c: 2*sqrt(0.4)}
avoidance: {enabled: true, d_saf_m: 3, scanner: {range_m: 20}}
obstacles:
  - circle: {centre_m: [60, 4], radius_m: 2}
sitl: {proximity: ardupilot}
sim: {rate_hz: 20, duration_s: 24}
service: {telemetry_rate_hz: 20, gcs_rate_hz: 2}
"""


def test_long_lines_go_in_chunks_of_50_with_one_id() -> None:
    codec = mc.Codec(1, 191)
    text = "x" * 120
    msgs = mc.statustexts(codec, logging.WARNING, text, 7)
    assert [len(m.text) for m in msgs] == [50, 50, 20]
    assert {m.id for m in msgs} == {7} and [m.chunk_seq for m in msgs] == [0, 1, 2]
    assert all(m.severity == mavutil.mavlink.MAV_SEVERITY_WARNING for m in msgs)
    # a text that fills its chunks ends with an empty one; a short one is a single message
    assert [len(m.text) for m in mc.statustexts(codec, logging.ERROR, "y" * 100, 8)] == [50, 50, 0]
    (one,) = mc.statustexts(codec, logging.INFO, "short", 9)
    assert (one.id, one.severity) == (0, mavutil.mavlink.MAV_SEVERITY_INFO)


@pytest.mark.e2e
def test_mavproxy_on_the_autopilot_sees_vfmav_and_graphs_its_cross_track(tmp_path: Path) -> None:
    mission = tmp_path / "gcs.yaml"
    mission.write_text(MISSION)
    with sitl("--mission", str(mission), "--speedup", "4") as s, mavproxy(s.tcp(), tmp_path) as mp:
        mp.expect(r"online system 1", timeout_s=30)
        # MAVProxy shows and logs only its target component (the autopilot's, 1) unless told
        # to take them all: the companion's are component 191
        mp.send("set target_component 0")
        r = cli("run", str(mission), "--connect", s.tcp(), "--set-mode", "--arm")
        assert r.returncode == 0, r.stderr[-2000:]
        # THEN MAVProxy printed vfmav's lines, the long one reassembled from its chunks
        mp.expect(r"vfmav: phase ready", timeout_s=10)
        mp.expect(r"vfmav: mission gcs starts \(t0 = [\d.]+ s autopilot time, anchor origin\)")
        mp.expect(r"vfmav: TWO AVOIDERS")
        mp.expect(r"vfmav: mission complete: stopping the vehicle")
    # AND its own log of the session holds them with their severities, and the values
    texts: dict[str, int] = {}
    values: dict[str, list[float]] = {}
    log: Any = mavutil.mavlink_connection(str(tmp_path / "state" / "mav.tlog"))
    while (m := log.recv_match(type=["STATUSTEXT", "NAMED_VALUE_FLOAT"])) is not None:
        if m.get_srcComponent() != mc.MAV_COMP_ID_ONBOARD_COMPUTER:
            continue
        if m.get_type() == "STATUSTEXT":
            texts[m.text] = m.severity
        else:
            values.setdefault(m.name, []).append(m.value)
    log.close()
    sev = mavutil.mavlink
    assert texts["vfmav: phase ready"] == sev.MAV_SEVERITY_INFO
    assert any(t.startswith("vfmav: TWO AVOIDERS") and v == sev.MAV_SEVERITY_WARNING
               for t, v in texts.items())  # fmt: skip
    assert set(values) >= {"xtrack", "trk_err", "f_fwd", "f_lat", "f_obs", "obst_m"}
    assert 40 <= len(values["xtrack"]) <= 52  # 2 Hz over the 24 s mission
    assert max(abs(v) for v in values["xtrack"]) > 1.0  # the swerve round the circle
    assert min(values["obst_m"]) < 20.0
    # AND the session's log graphs the cross-track (pymavlink's mavgraph, as with any tlog)
    png = tmp_path / "xtrack.png"
    tool = Path(sys.executable).with_name("mavgraph.py")
    env = {**os.environ, "MPLBACKEND": "Agg"}
    graph = subprocess.run(
        [sys.executable, str(tool), "--condition", "NAMED_VALUE_FLOAT.name=='xtrack'",
         "--xaxis", "NAMED_VALUE_FLOAT.time_boot_ms*0.001", "--output", str(png),
         str(tmp_path / "state" / "mav.tlog"), "NAMED_VALUE_FLOAT.value"],
        capture_output=True, text=True, timeout=120, env=env,
    )  # fmt: skip
    assert graph.returncode == 0, graph.stderr[-2000:]
    assert png.stat().st_size > 10_000
