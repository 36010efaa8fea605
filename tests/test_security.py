"""MAVLink 2 signing and the SITL's one-controller rule, against real processes and
pymavlink's own client and signing code (no mocks)."""

from __future__ import annotations

import contextlib
import json
import logging
import math
import re
import select
import signal
import socket
import struct
import subprocess
import sys
import threading
import time
from collections import Counter
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from conftest import config
from pymavlink.dialects.v20 import ardupilotmega as mavlink2
from sitl_harness import (
    GUIDED,
    HOLD,
    ROOT,
    arm,
    circle_mission,
    cli,
    cli_process,
    command,
    connect,
    mav,
    mavutil,
    recv,
    send_velocity,
    set_mode,
    set_rate,
    sitl,
)

from sitl.__main__ import main as sitl_main
from vfmav import cli as vfmav_cli
from vfmav.mavlink import codec as mc
from vfmav.mavlink import signing as signing_io

pytestmark = pytest.mark.e2e
PASSPHRASE = "correct-horse-battery-staple"
FALSE_X, FALSE_Y = 5000.0, -5000.0


def key_file(tmp: Path, content: bytes = PASSPHRASE.encode() + b"\n") -> Path:
    p = tmp / "signing.key"
    p.write_bytes(content)
    return p


def key_of(path: Path) -> bytes:
    return mc.Signing.from_key_file(path).key


def signed(m: Any, key: bytes) -> Any:
    """A mavutil connection signing with ``key`` (and checking what it receives)."""
    m.setup_signing(key, sign_outgoing=True)
    return m


def heartbeat(m: Any) -> tuple[int, bool]:
    """The vehicle's (the SITL forwards the service's heartbeats, 1/191, too)."""
    hb = recv(m, "HEARTBEAT", 5.0)
    while hb is not None and hb.get_srcComponent() != 1:
        hb = recv(m, "HEARTBEAT", 5.0)
    assert hb is not None
    return int(hb.custom_mode), bool(hb.base_mode & mav.MAV_MODE_FLAG_SAFETY_ARMED)


def speed(p: Any) -> float:
    return math.hypot(p.vx, p.vy)


def frame_timestamp(frame: bytes) -> int:
    low, high = struct.unpack("<IH", frame[-12:-6])
    return int(low + (high << 32))


# -- (a) a signing SITL obeys only signed clients ------------------------------------------
def try_everything(m: Any, mode: int = GUIDED, armed: bool = True) -> list[Any]:
    """Every way to command the vehicle (a mode, arming state, setpoints, a stream rate);
    returns the COMMAND_ACKs that came back."""
    p = [0.0] * 5
    m.mav.command_long_send(1, 1, mav.MAV_CMD_DO_SET_MODE, 0, 1, mode, *p)
    m.mav.set_mode_send(1, mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, mode)
    m.mav.command_long_send(1, 1, mav.MAV_CMD_COMPONENT_ARM_DISARM, 0, float(armed), 0, *p)
    m.mav.command_long_send(
        1, 1, mav.MAV_CMD_SET_MESSAGE_INTERVAL, 0, mav.MAVLINK_MSG_ID_LOCAL_POSITION_NED, 0, *p
    )
    for _ in range(20):
        send_velocity(m, 4.0 if armed else 0.0, 0.5)
        time.sleep(0.02)
    acks = []
    while (ack := recv(m, "COMMAND_ACK", 1.0)) is not None:
        acks.append(ack)
    return acks


def test_signing_sitl_ignores_unsigned_and_wrongly_signed_clients(tmp_path: Path) -> None:
    key = key_file(tmp_path)
    with sitl("--speedup", "5", "--signing-key", str(key)) as s:
        # the attacker even uses the ground station's own ids (255/190)
        attacker = connect(s.tcp())
        wrong_key = signed(connect(s.tcp(), source_system=77), bytes(range(1, 33)))
        gcs = signed(connect(s.tcp()), key_of(key))
        for m in (attacker, wrong_key):
            assert try_everything(m) == []  # not even acknowledged
            assert heartbeat(gcs) == (HOLD, False)
            p = recv(gcs, "LOCAL_POSITION_NED")
            assert (p.x, p.y, speed(p)) == (0.0, 0.0, 0.0)
        # the client signing with the same key can
        assert set_rate(gcs, mav.MAVLINK_MSG_ID_LOCAL_POSITION_NED, 20) == mav.MAV_RESULT_ACCEPTED
        assert set_mode(gcs, GUIDED) == mav.MAV_RESULT_ACCEPTED
        assert arm(gcs) == mav.MAV_RESULT_ACCEPTED
        assert heartbeat(gcs) == (GUIDED, True)
        p = None
        for _ in range(30):
            send_velocity(gcs, 3.0, 0.0)
            p = recv(gcs, "LOCAL_POSITION_NED")
        assert p is not None and speed(p) == pytest.approx(3.0, abs=0.01) and p.x > 1.0
        # ... and the attacker cannot stop it either
        assert try_everything(attacker, HOLD, armed=False) == []
        assert heartbeat(gcs) == (GUIDED, True)
        for m in (attacker, wrong_key, gcs):
            m.close()
        s.proc.send_signal(signal.SIGTERM)
        _, err = s.proc.communicate(timeout=20)
    assert "MAVLink 2 signing on" in err
    saved = int((tmp_path / "signing.key.timestamp").read_text())
    assert saved > signing_io.now_units() - 60 * signing_io.UNITS_PER_S


def test_signing_sitl_sends_its_frames_in_the_order_it_signed_them(tmp_path: Path) -> None:
    # GIVEN one write holding a TIMESYNC request, then a mode change (answered with a direct
    # TIMESYNC, a heartbeat to everyone and a direct COMMAND_ACK, all signed in that order)
    key = key_file(tmp_path)
    with sitl("--signing-key", str(key)) as s:
        gcs = signed(connect(s.tcp()), key_of(key))
        assert heartbeat(gcs) == (HOLD, False)
        for attempt in range(5):
            ts1 = 1000 + attempt
            both = gcs.mav.timesync_encode(0, ts1).pack(gcs.mav) + gcs.mav.command_long_encode(
                1, 1, mav.MAV_CMD_DO_SET_MODE, 0, 1, GUIDED if attempt % 2 else HOLD, 0, 0, 0, 0, 0
            ).pack(gcs.mav)
            gcs.write(both)
            # THEN the TIMESYNC answer is not sent after the heartbeat signed later (the
            # client would reject it as replayed, and never see it)
            answer = recv(gcs, "TIMESYNC", 3.0, ts1=ts1)
            assert answer is not None and answer.tc1 != 0, attempt
        gcs.close()


# -- (b) the service with a key: it flies, and forged poses do not reach it -----------------
def test_demo_with_a_signing_key_flies(tmp_path: Path) -> None:
    key = key_file(tmp_path, bytes(range(100, 132)))  # 32 raw bytes
    r = cli(
        "demo",
        str(config("paper_path_following")),
        "--lockstep",
        "--signing-key",
        str(key),
        "--set",
        "sim.duration_s=20",
        "--json",
        timeout_s=120.0,
    )
    assert r.returncode == 0, r.stderr[-3000:]
    m = json.loads(r.stdout)
    assert m["duration_s"] == pytest.approx(20.0, abs=0.1)
    assert m["max_cross_track_m"] < 0.5
    assert "(signing: 0 unsigned, 0 bad signature, 0 replayed)" in r.stderr
    sent = re.search(r"(\d+) setpoints, (\d+) ignored, 0 bad frames", r.stderr)
    assert sent, r.stderr[-2000:]
    # signing rejected no frame; Rover ignores a setpoint that arrives while it is not armed
    # in GUIDED, and on a loaded machine a lockstep time-out can let one stop setpoint land
    # there (1 ignored after 1 time-out, seen twice in many runs): never more than a few
    assert int(sent[2]) <= 2 < int(sent[1]), r.stderr[-2000:]
    assert (tmp_path / "signing.key.timestamp").exists()


class Injector:
    """A man in the middle of the service's link (a compromised radio): forwards every
    frame both ways and, round each pose frame from the autopilot, puts forgeries on the
    wire: an unsigned ATTITUDE + LOCAL_POSITION_NED of a false position as system 1
    component 1, newer than the genuine one; a copy of the genuine frame with the false
    position, a far-future signing timestamp and the old signature, sent *before* the
    genuine one (one such frame would lock stock pymavlink out of the whole stream); and a
    replay of the previous genuine pose frame."""

    def __init__(self, upstream: tuple[str, int]) -> None:
        self.upstream = upstream
        self.server = socket.create_server(("127.0.0.1", 0))
        self.port = int(self.server.getsockname()[1])
        self.sent: Counter[str] = Counter()
        self.stop = threading.Event()
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    def _forgeries(self, msg: Any, raw: bytes, previous: bytes | None) -> tuple[bytes, bytes]:
        """(before the genuine frame, after it)."""
        forger = mavlink2.MAVLink(None, srcSystem=1, srcComponent=1)  # unsigned
        t = msg.time_boot_ms + 1
        after = forger.attitude_encode(t, 0, 0, 1.0, 0, 0, 0).pack(forger)
        after += forger.local_position_ned_encode(t, FALSE_X, FALSE_Y, 0, 0, 0, 0).pack(forger)
        self.sent["unsigned"] += 2
        if previous is not None:
            after += previous
            self.sent["replayed"] += 1
        payload = struct.pack(
            "<Iffffff", msg.time_boot_ms, FALSE_X, FALSE_Y, 0.0, msg.vx, msg.vy, 0.0
        )
        header = bytes([0xFD, len(payload), 1, 0, *raw[4:10]])
        crc = mavlink2.x25crc(header[1:] + payload)
        crc.accumulate(bytes([mavlink2.MAVLink_local_position_ned_message.crc_extra]))
        stamp = frame_timestamp(raw) + 10**9  # about three hours ahead
        sig = bytes([raw[-13]]) + struct.pack("<Q", stamp)[:6] + raw[-6:]
        self.sent["bad_signature"] += 1
        return header + payload + struct.pack("<H", crc.crc) + sig, after

    def _run(self) -> None:
        self.server.settimeout(0.2)
        while not self.stop.is_set():
            try:
                down, _ = self.server.accept()
                break
            except TimeoutError:
                continue
        else:
            return
        up = socket.create_connection(self.upstream)
        reader = mavlink2.MAVLink(None)
        reader.robust_parsing = True
        previous: bytes | None = None
        with down, up, contextlib.suppress(ConnectionError):  # a side hanging up ends it
            while not self.stop.is_set():
                ready, _, _ = select.select([down, up], [], [], 0.2)
                if down in ready:
                    data = down.recv(65536)
                    if not data:
                        return
                    up.sendall(data)
                if up in ready:
                    data = up.recv(65536)
                    if not data:
                        return
                    out = bytearray()
                    for msg in reader.parse_buffer(data) or []:
                        raw = bytes(msg.get_msgbuf())
                        if msg.get_type() == "LOCAL_POSITION_NED" and msg.get_srcSystem() == 1:
                            before, after = self._forgeries(msg, raw, previous)
                            out += before + raw + after
                            previous = raw
                        elif msg.get_type() != "BAD_DATA":
                            out += raw
                    down.sendall(out)

    def close(self) -> None:
        self.stop.set()
        self.thread.join(5)
        self.server.close()


@contextlib.contextmanager
def injector(upstream: tuple[str, int]) -> Iterator[Injector]:
    inj = Injector(upstream)
    try:
        yield inj
    finally:
        inj.close()


def spoof_directly(m: Any, stop: threading.Event) -> None:
    """An unsigned client of the SITL itself: false poses as 1/1 (which the SITL would
    forward to its other clients, were they accepted) and a disarm now and then."""
    forger = mavlink2.MAVLink(None, srcSystem=1, srcComponent=1)
    t = 0
    while not stop.wait(0.05):
        t += 1_000_000  # far ahead of the real clock: would be "fresh" forever
        for msg in (
            forger.attitude_encode(t, 0, 0, 1.0, 0, 0, 0),
            forger.local_position_ned_encode(t, FALSE_X, FALSE_Y, 0, 0, 0, 0),
        ):
            m.write(msg.pack(forger))
        if t % 20_000_000 == 0:
            m.mav.command_long_send(1, 1, mav.MAV_CMD_COMPONENT_ARM_DISARM, 0, 0, 0, 0, 0, 0, 0, 0)


def test_service_rejects_forged_poses_and_keeps_flying(tmp_path: Path) -> None:
    key = key_file(tmp_path)
    mission = tmp_path / "mission.yaml"
    mission.write_text(circle_mission("spoofed"))
    with sitl("--speedup", "2", "--signing-key", str(key)) as s:
        host, port = s.endpoint("tcpin").split(":")[1:]
        with injector((host, int(port))) as inj:
            svc = cli_process(
                "run",
                str(mission),
                "--connect",
                f"tcp:127.0.0.1:{inj.port}",
                "--arm",
                "--set-mode",
                "--signing-key",
                str(key),
                "--out",
                str(tmp_path),
            )
            attacker = connect(s.tcp(), source_system=1)
            gcs = signed(connect(s.tcp(), source_system=250), key_of(key))
            stop = threading.Event()
            spoofer = threading.Thread(target=spoof_directly, args=(attacker, stop), daemon=True)
            spoofer.start()
            try:
                end = time.monotonic() + 30
                moving = 0
                while moving < 100 and time.monotonic() < end:  # 100 poses on the move
                    p = recv(gcs, "LOCAL_POSITION_NED", 2.0)
                    if p is not None and speed(p) > 2.0:
                        moving += 1
                        assert math.hypot(p.x, p.y - 40.0) < 60.0  # on its circle
                assert moving == 100, "the vehicle did not fly"
                assert heartbeat(gcs) == (GUIDED, True)  # the spoofer's disarms did nothing
            finally:
                stop.set()
                spoofer.join(5)
                svc.send_signal(signal.SIGTERM)
                _, err = svc.communicate(timeout=30)
                attacker.close()
                gcs.close()
    assert svc.returncode == 0, err[-3000:]
    assert min(inj.sent.values()) > 20, inj.sent
    # the service saw the forgeries, and rejected every one of them
    counts = re.findall(r"signing: (\d+) unsigned, (\d+) bad signature, (\d+) replayed", err)
    unsigned, bad, replayed = map(int, counts[-1])
    assert unsigned >= inj.sent["unsigned"] - 2
    assert bad >= inj.sent["bad_signature"] - 1
    assert replayed >= inj.sent["replayed"] - 1
    assert re.search(r"rejected an unsigned frame \(message id 3[02] from 1/1\)", err)
    assert "POSE STALE" not in err  # the forged future timestamps did not lock it out
    rows = (tmp_path / "spoofed_vf.csv").read_text().splitlines()
    assert rows[0].startswith("t_s,x_m,y_m")
    xy = [tuple(map(float, r.split(",")[1:3])) for r in rows[1:]]
    assert len(xy) > 100
    assert all(math.hypot(x, y - 40.0) < 60.0 for x, y in xy), "a false position got in"


# -- (c) one controller at a time -----------------------------------------------------------
def drive(reader: Any, controller: Any, speed_m_s: float, intruder: Any, n: int) -> Any:
    """``n`` pose frames, each answered by the controller's setpoint and, right after it
    (so it would win), the intruder's; returns (the last pose, the STATUSTEXTs seen)."""
    p, texts = None, []
    for _ in range(n):
        while True:
            msg = reader.recv_match(
                type=["LOCAL_POSITION_NED", "STATUSTEXT"], blocking=True, timeout=5
            )
            assert msg is not None, "telemetry stopped"
            if msg.get_type() == "STATUSTEXT":
                texts.append(msg.text)
                continue
            p = msg
            break
        send_velocity(controller, speed_m_s, 0.0)
        send_velocity(intruder, 0.5, 0.8)
    return p, [t for t in texts if t.startswith("ignoring setpoints")]


def test_second_controller_is_ignored_and_named() -> None:
    with sitl("--speedup", "5") as s:
        a = connect(s.tcp())  # 255/190
        b = mavutil.mavlink_connection(
            s.tcp(), source_system=42, source_component=1, autoreconnect=False
        )
        assert b.wait_heartbeat(timeout=10) is not None
        set_rate(a, mav.MAVLINK_MSG_ID_LOCAL_POSITION_NED, 20)
        assert set_mode(a, GUIDED) == mav.MAV_RESULT_ACCEPTED
        assert arm(a) == mav.MAV_RESULT_ACCEPTED
        p, warned = drive(a, a, 3.0, b, 60)  # 3 simulated seconds
        assert speed(p) == pytest.approx(3.0, abs=0.01)
        assert abs(p.y) < 1e-6  # no yaw from the intruder's 0.8 rad/s
        assert warned == ["ignoring setpoints from 42/1: 255/190 has control"]  # once per 5 s
        # leaving GUIDED releases the lock: now 42/1 takes control, and 255/190 is ignored
        assert set_mode(a, HOLD) == mav.MAV_RESULT_ACCEPTED
        assert command(b, mav.MAV_CMD_DO_SET_MODE, 1, GUIDED) == mav.MAV_RESULT_ACCEPTED
        p, warned = drive(a, b, 2.0, a, 20)
        assert speed(p) == pytest.approx(2.0, abs=0.01)
        assert warned == ["ignoring setpoints from 255/190: 42/1 has control"]
        # disarming releases it too
        assert arm(a, False) == mav.MAV_RESULT_ACCEPTED
        assert arm(a) == mav.MAV_RESULT_ACCEPTED
        p, warned = drive(a, a, 3.0, b, 30)
        assert speed(p) == pytest.approx(3.0, abs=0.01)
        assert warned == ["ignoring setpoints from 42/1: 255/190 has control"]
        a.close()
        b.close()


# -- (d) key files, timestamps, and the signature checks themselves ------------------------
def test_passphrase_is_hashed_as_mavproxy_does(tmp_path: Path) -> None:
    from MAVProxy.modules.mavproxy_signing import SigningModule

    expected = SigningModule.passphrase_to_key(None, PASSPHRASE)  # self is not used
    assert signing_io.passphrase_to_key(PASSPHRASE) == expected
    for content in (PASSPHRASE, PASSPHRASE + "\n", f"  {PASSPHRASE}\r\n"):
        assert key_of(key_file(tmp_path, content.encode())) == expected
    # a 31-character passphrase written by echo is 32 bytes, and still a passphrase
    word = "x" * 31
    assert key_of(key_file(tmp_path, word.encode() + b"\n")) == hashlib_sha256(word)


def hashlib_sha256(text: str) -> bytes:
    import hashlib

    return hashlib.sha256(text.encode("ascii")).digest()


def test_a_32_byte_key_file_is_used_raw_and_interoperates_with_pymavlink(tmp_path: Path) -> None:
    raw = bytes(range(7, 39))
    sig = mc.Signing.from_key_file(key_file(tmp_path, raw))
    assert sig.key == raw
    ours = mc.Codec(1, 1, sig)
    theirs = mavutil.mavlink.MAVLink(None, srcSystem=2, srcComponent=1)
    theirs.signing.secret_key = raw
    theirs.signing.sign_outgoing = True
    theirs.signing.timestamp = signing_io.now_units()
    theirs.robust_parsing = True
    frame = ours.encode(ours.mav.heartbeat_encode(1, 3, 0, 0, 0))
    assert frame[2] & 1  # signed
    got = theirs.parse_buffer(frame)
    assert got is not None and got[0].get_type() == "HEARTBEAT" and got[0]._signed
    back = theirs.heartbeat_encode(6, 8, 0, 0, 4).pack(theirs)
    assert [m.get_type() for m in mc.Codec(0, 0, sig).feed(back)] == ["HEARTBEAT"]


def test_unsigned_forged_and_replayed_frames_are_rejected_and_counted() -> None:
    key = bytes(range(32))
    enc = mc.Codec(1, 1, mc.Signing(key))
    shared = mc.Signing(key)  # as the service's per-peer parsers share theirs
    link_a, link_b = mc.Codec(0, 0, shared), mc.Codec(0, 0, shared)
    genuine = enc.encode(enc.mav.heartbeat_encode(1, 3, 0, 0, 0))
    # a forged signature carrying a far-future timestamp, before the genuine frame: stock
    # pymavlink records that timestamp before checking the signature, and would then take
    # every genuine frame for a replay
    forged = genuine[:-12] + struct.pack("<Q", frame_timestamp(genuine) + 10**9)[:6] + genuine[-6:]
    assert link_a.feed(forged) == []
    assert [m.get_type() for m in link_a.feed(genuine)] == ["HEARTBEAT"]
    assert link_a.feed(genuine) == []  # replayed on the same link
    assert link_b.feed(genuine) == []  # and on another one
    plain = mavlink2.MAVLink(None, srcSystem=1, srcComponent=1)
    v2 = plain.heartbeat_encode(1, 3, 0, 0, 0).pack(plain)
    v1 = plain.heartbeat_encode(1, 3, 0, 0, 0).pack(plain, force_mavlink1=True)
    assert link_b.feed(v2 + v1) == []
    other = mc.Codec(1, 1, mc.Signing(bytes(range(1, 33))))
    assert link_b.feed(other.encode(other.mav.heartbeat_encode(1, 3, 0, 0, 0))) == []
    stats = [link_a.stats, link_b.stats]
    assert sum(st.unsigned for st in stats) == 2
    assert sum(st.bad_signature for st in stats) == 2
    assert sum(st.replayed for st in stats) == 2
    assert sum(st.bad_frames for st in stats) == 6
    later = enc.encode(enc.mav.heartbeat_encode(1, 3, 0, 0, 0))
    assert [m.get_type() for m in link_b.feed(later)] == ["HEARTBEAT"]  # the stream goes on


def test_timestamps_never_go_back_across_restarts(tmp_path: Path) -> None:
    key = key_file(tmp_path)
    ts_file = tmp_path / "signing.key.timestamp"
    now = signing_io.now_units()

    def first_stamps(n: int) -> tuple[mc.Codec, list[int]]:
        c = mc.Codec(1, 191, mc.Signing.from_key_file(key))
        return c, [
            frame_timestamp(c.encode(c.mav.heartbeat_encode(1, 3, 0, 0, 0))) for _ in range(n)
        ]

    # a saved timestamp ahead of the clock (a computer without a real-time clock): it wins
    ts_file.write_text(f"{now + 10**9}\n")
    _, stamps = first_stamps(3)
    assert stamps == [now + 10**9 + 1, now + 10**9 + 2, now + 10**9 + 3]
    # a saved timestamp behind the clock: the clock wins
    ts_file.write_text("5\n")
    _, stamps = first_stamps(1)
    assert now <= stamps[0] < signing_io.now_units() + 1000
    # killed without saving: the file already covered what was used
    _, stamps = first_stamps(200)
    saved = int(ts_file.read_text())
    assert saved >= stamps[-1]
    _, after = first_stamps(1)
    assert after[0] > stamps[-1]
    # saved at exit: the exact next timestamp
    c, stamps = first_stamps(10)
    assert c.signing is not None
    c.signing.session.save()
    assert int(ts_file.read_text()) == stamps[-1] + 1


def test_two_processes_sharing_a_key_file_never_lower_it(tmp_path: Path) -> None:
    ts_file = tmp_path / "ts"
    a = mc.Codec(1, 1, mc.Signing(bytes(range(32)), 0, ts_file))
    a.encode(a.mav.heartbeat_encode(1, 3, 0, 0, 0))
    reserved_a = int(ts_file.read_text())
    b = mc.Codec(1, 191, mc.Signing(bytes(range(32)), 0, ts_file))
    b.encode(b.mav.heartbeat_encode(1, 3, 0, 0, 0))
    reserved_b = int(ts_file.read_text())
    assert reserved_b > reserved_a
    assert a.signing is not None
    a.signing.session.save()  # a's exact timestamp is lower than b's reservation
    assert int(ts_file.read_text()) == reserved_b


def test_an_unwritable_timestamp_file_is_one_warning_not_a_crash(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    blocked = tmp_path / "ts"
    blocked.mkdir()  # a directory where the file should be (root can write anywhere else)
    c = mc.Codec(1, 1, mc.Signing(bytes(range(32)), 0, blocked))
    with caplog.at_level(logging.WARNING):
        frames = [c.encode(c.mav.heartbeat_encode(1, 3, 0, 0, 0)) for _ in range(100)]
        assert c.signing is not None
        c.signing.session.save()
    stamps = [frame_timestamp(f) for f in frames]
    assert stamps == sorted(set(stamps))
    assert len([r for r in caplog.records if "cannot save" in r.message]) == 1


BAD_KEYS = {
    "missing": None,
    "empty": b"",
    "blank": b"  \n\n",
    "all-zero": bytes(32),
    "not ASCII": "pässwörd\n".encode(),
    "two words": b"my pass phrase\n",
    "binary, not 32 bytes": bytes(range(200, 216)),
}


def bad_key(tmp_path: Path, kind: str) -> Path:
    content = BAD_KEYS[kind]
    path = tmp_path / "bad.key"
    if content is not None:
        path.write_bytes(content)
    return path


@pytest.mark.parametrize("kind", sorted(BAD_KEYS))
def test_bad_key_files_are_one_line_and_exit_2(
    tmp_path: Path, kind: str, capsys: pytest.CaptureFixture[str]
) -> None:
    key = str(bad_key(tmp_path, kind))
    mission = str(config("paper_line"))
    calls = [
        (vfmav_cli.main, ["run", mission, "--connect", "tcp:127.0.0.1:9", "--signing-key", key]),
        (vfmav_cli.main, ["demo", mission, "--lockstep", "--signing-key", key]),
        (sitl_main, ["--signing-key", key, "--endpoint", "tcpin:127.0.0.1:0"]),
    ]
    for main, argv in calls:
        assert main(argv) == 2
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and f"--signing-key {key}: " in err, err


@pytest.mark.parametrize(
    "argv",
    [
        ["-m", "vfmav.cli", "run", "M", "--connect", "tcp:127.0.0.1:9", "--signing-key", "K"],
        ["-m", "vfmav.cli", "demo", "M", "--signing-key", "K"],
        ["-m", "sitl", "--signing-key", "K"],
    ],
)
def test_bad_key_file_in_a_real_process(tmp_path: Path, argv: list[str]) -> None:
    argv = [str(config("paper_line")) if a == "M" else a for a in argv]
    argv = [str(tmp_path / "nothing-here") if a == "K" else a for a in argv]
    r = subprocess.run(
        [sys.executable, *argv], capture_output=True, text=True, timeout=60, cwd=ROOT
    )
    assert r.returncode == 2
    assert r.stderr.count("\n") == 1, r.stderr
    assert "--signing-key" in r.stderr and "cannot read" in r.stderr
