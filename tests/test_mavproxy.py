"""MAVProxy, the stock ArduPilot ground station, scripted against the built-in SITL: it sees
the mode and the position and changes the mode; a pymavlink client on the same TCP server
checks the vehicle's side of it independently."""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

import pytest
from sitl_harness import GUIDED, HOLD, connect, mav, mavproxy, mavutil, recv, sitl

pytest.importorskip("MAVProxy")

pytestmark = pytest.mark.e2e
HOME = (-35.363261, 149.165230)


def vehicle_heartbeat(m: Any, **cond: Any) -> Any:
    """The vehicle's own: the SITL routes MAVProxy's GCS heartbeats to this client too."""
    end = time.monotonic() + 5.0
    while (left := end - time.monotonic()) > 0:
        hb = recv(m, "HEARTBEAT", left, **cond)
        if hb is None or hb.get_srcSystem() == 1:
            return hb
    return None


def test_mavproxy_sees_mode_and_position_and_changes_mode(tmp_path: Path) -> None:
    t0 = time.monotonic()
    with sitl("--speedup", "1") as s:
        gcs = connect(s.tcp(), source_system=254)  # a second client of the same tcpin
        with mavproxy(s.tcp(), tmp_path) as mp:
            mp.expect(r"Detected vehicle 1:1 on link 0", timeout_s=20)
            mp.expect(r"^(?:\S+> )?online system 1$")  # after a prompt, at times
            mp.expect(r"HOLD> ")  # the prompt is the mode it decoded from the HEARTBEAT
            hb = vehicle_heartbeat(gcs)
            assert hb is not None and hb.custom_mode == HOLD

            at = mp.mark()
            mp.send("mode GUIDED")
            mp.expect(r"Got COMMAND_ACK: DO_SET_MODE: ACCEPTED", at)
            mp.expect(r"AP: Mode GUIDED$", at)  # the SITL's STATUSTEXT
            # MAVProxy's own announcement from the HEARTBEAT (at most one every 2 s)
            mp.expect(r"^(?:\S+> )?Mode GUIDED$", at)
            mp.expect(r"GUIDED> ", at)
            hb = vehicle_heartbeat(gcs, custom_mode=GUIDED)
            assert hb is not None, "the vehicle never reported GUIDED after MAVProxy's mode"
            assert hb.type == mav.MAV_TYPE_GROUND_ROVER

            at = mp.mark()
            mp.send("status GLOBAL_POSITION_INT")
            pos = mp.expect(r"GLOBAL_POSITION_INT \{[^}]*lat : (-?\d+), lon : (-?\d+)", at)
            lat, lon = int(pos[1]) * 1e-7, int(pos[2]) * 1e-7
            assert lat == pytest.approx(HOME[0], abs=1e-5)  # about 1 m
            assert lon == pytest.approx(HOME[1], abs=1e-5)
            ref = recv(gcs, "GLOBAL_POSITION_INT")
            assert ref is not None
            assert lat == pytest.approx(ref.lat * 1e-7, abs=1e-5)
            assert lon == pytest.approx(ref.lon * 1e-7, abs=1e-5)

            at = mp.mark()
            mp.send("mode HOLD")
            mp.expect(r"AP: Mode HOLD$", at)
            mp.expect(r"HOLD> ", at)
            assert vehicle_heartbeat(gcs, custom_mode=HOLD) is not None

            # End of the script: EOF on stdin (Ctrl-D) stops MAVProxy. Its "exit" is an
            # unknown command unless "set requireexit True", and even then the shell waits
            # for one more line before the shutdown goes on.
            at = mp.mark()
            mp.close_stdin()
            rc = mp.proc.wait(15)
            mp.expect(r"Unloading module link", at)  # its clean shutdown path ran
            # MAVProxy 1.8 ends main() with sys.exit(1) even after a clean shutdown
            assert rc in (0, 1), mp.out
        gcs.close()

    # its logs went under tmp_path (--state-basedir), and the tlog holds the mode change
    tlog = tmp_path / "state" / "mav.tlog"
    assert tlog.stat().st_size > 0
    log = mavutil.mavlink_connection(str(tlog))
    modes = set()
    while (msg := log.recv_match(type="HEARTBEAT")) is not None:
        if msg.get_srcSystem() == 1:
            modes.add(msg.custom_mode)
    log.close()
    assert {HOLD, GUIDED} <= modes
    assert time.monotonic() - t0 < 45
