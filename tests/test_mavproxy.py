"""MAVProxy, the stock ArduPilot ground station, scripted against the built-in SITL: it sees
the mode and the position and changes the mode; a pymavlink client on the same TCP server
checks the vehicle's side of it independently."""

from __future__ import annotations

import contextlib
import os
import re
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from sitl_harness import GUIDED, HOLD, connect, mav, mavutil, recv, sitl

pytest.importorskip("MAVProxy")

pytestmark = pytest.mark.e2e
HOME = (-35.363261, 149.165230)


class MavProxy:
    """MAVProxy as a process: commands on its stdin (the interactive shell reads a pipe as
    well as a terminal), everything it prints collected from its stdout by a thread."""

    def __init__(self, proc: subprocess.Popen[bytes]) -> None:
        self.proc = proc
        self.out = ""
        self._cond = threading.Condition()
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()

    def _read(self) -> None:
        assert self.proc.stdout is not None
        fd = self.proc.stdout.fileno()
        while chunk := os.read(fd, 4096):  # partial lines too: the prompt has no newline
            with self._cond:
                self.out += chunk.decode(errors="replace")
                self._cond.notify_all()
        with self._cond:
            self._cond.notify_all()

    def send(self, line: str) -> None:
        assert self.proc.stdin is not None
        self.proc.stdin.write(line.encode() + b"\n")
        self.proc.stdin.flush()

    def close_stdin(self) -> None:
        assert self.proc.stdin is not None
        self.proc.stdin.close()

    def expect(self, pattern: str, start: int = 0, timeout_s: float = 10.0) -> re.Match[str]:
        """The first match of pattern (multiline) in the output from offset start."""
        rx = re.compile(pattern, re.MULTILINE)
        end = time.monotonic() + timeout_s
        with self._cond:
            while True:
                found = rx.search(self.out, start)
                if found:
                    return found
                left = end - time.monotonic()
                if left <= 0 or (self.proc.poll() is not None and not self._reader.is_alive()):
                    raise AssertionError(f"MAVProxy never printed {pattern!r}:\n{self.out}")
                self._cond.wait(min(left, 0.2))

    def mark(self) -> int:
        with self._cond:
            return len(self.out)


def vehicle_heartbeat(m: Any, **cond: Any) -> Any:
    """The vehicle's own: the SITL routes MAVProxy's GCS heartbeats to this client too."""
    end = time.monotonic() + 5.0
    while (left := end - time.monotonic()) > 0:
        hb = recv(m, "HEARTBEAT", left, **cond)
        if hb is None or hb.get_srcSystem() == 1:
            return hb
    return None


@contextlib.contextmanager
def mavproxy(master: str, tmp: Path) -> Iterator[MavProxy]:
    script = Path(sys.executable).with_name("mavproxy.py")
    entry = [str(script)] if script.is_file() else ["-m", "MAVProxy.mavproxy"]
    env = {k: v for k, v in os.environ.items() if k not in ("DISPLAY", "WAYLAND_DISPLAY")}
    # HOME: MAVProxy reads and writes ~/.mavproxy, the terrain module ~/.tilecache
    env.update(HOME=str(tmp), MPLBACKEND="Agg", PYTHONUNBUFFERED="1")
    cmd = [sys.executable, *entry, "--master", master, "--state-basedir", str(tmp / "state")]
    pipe = subprocess.PIPE
    proc = subprocess.Popen(
        cmd, stdin=pipe, stdout=pipe, stderr=subprocess.STDOUT, cwd=tmp, env=env
    )
    mp = MavProxy(proc)
    try:
        yield mp
    finally:
        # EOF first: a SIGTERM alone leaves the shell blocked reading stdin
        with contextlib.suppress(OSError):
            mp.close_stdin()
        for stop in (None, proc.terminate, proc.kill):
            if stop is not None and proc.poll() is None:
                stop()
            with contextlib.suppress(subprocess.TimeoutExpired):
                proc.wait(5)
        mp._reader.join(5)
        assert proc.stdout is not None
        proc.stdout.close()


def test_mavproxy_sees_mode_and_position_and_changes_mode(tmp_path: Path) -> None:
    t0 = time.monotonic()
    with sitl("--speedup", "1") as s:
        gcs = connect(s.tcp(), source_system=254)  # a second client of the same tcpin
        with mavproxy(s.tcp(), tmp_path) as mp:
            mp.expect(r"Detected vehicle 1:1 on link 0", timeout_s=20)
            mp.expect(r"^online system 1$")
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
