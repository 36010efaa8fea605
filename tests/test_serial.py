"""Serial links over a real pseudo-terminal: frames go whole or not at all, even when the far
side reads slowly and the port pushes back; and the link budget's arithmetic."""

from __future__ import annotations

import asyncio
import contextlib
import os
import select
import threading
import time
import tty
from collections.abc import Iterator
from typing import Any

import pytest

from vfmav.mavlink import budget
from vfmav.mavlink import codec as mc
from vfmav.mavlink.link import SerialEndpoint, parse

BAUDS = [57600, 921600]
DRAIN_GUARD_S = 30.0  # only stops a hung test; no timing is asserted


class FarSide(threading.Thread):
    """The autopilot's end of the pty: reads ``chunk`` bytes at a time, sleeping ``pause_s``
    between reads, and parses every byte with a fresh codec."""

    def __init__(self, fd: int, chunk: int, pause_s: float) -> None:
        super().__init__(daemon=True)
        self.fd, self.chunk, self.pause_s = fd, chunk, pause_s
        self.codec = mc.Codec(0, 0)
        self.messages: list[Any] = []
        self.done = threading.Event()

    def run(self) -> None:
        while True:
            ready, _, _ = select.select([self.fd], [], [], 0.05)
            if not ready:
                if self.done.is_set():
                    return
                continue
            self.messages.extend(self.codec.feed(os.read(self.fd, self.chunk)))
            if self.pause_s and not self.done.is_set():
                time.sleep(self.pause_s)

    def finish(self) -> None:
        """Read what is left at full speed, then stop."""
        self.done.set()
        self.join(DRAIN_GUARD_S)
        assert not self.is_alive()


@pytest.fixture
def pty() -> Iterator[tuple[int, str]]:
    master, slave = os.openpty()
    tty.setraw(master)
    try:
        yield master, os.ttyname(slave)
    finally:
        os.close(master)
        os.close(slave)


def frames(n: int) -> list[bytes]:
    """n distinct frames: SET_POSITION_TARGET_LOCAL_NED (65 B, time_boot_ms = index) with a
    HEARTBEAT (21 B, custom_mode = index) every tenth, sequence numbers increasing."""
    codec = mc.Codec(1, mc.MAV_COMP_ID_ONBOARD_COMPUTER)
    out = []
    for i in range(n):
        if i % 10 == 0:
            msg = codec.mav.heartbeat_encode(
                mc.MAV_TYPE_ONBOARD_CONTROLLER, mc.MAV_AUTOPILOT_INVALID, 0, i, 0
            )
        else:
            msg = mc.setpoint_body_velocity(codec, i, 1, 1, 0.001 * i, 0.1)
        out.append(codec.encode(msg))
    return out


async def _wait_drained(ep: SerialEndpoint) -> None:
    deadline = time.monotonic() + DRAIN_GUARD_S
    while ep.queued_bytes and time.monotonic() < deadline:
        await asyncio.sleep(0.005)
    assert ep.queued_bytes == 0


def check_far_side(sent: list[bytes], far: FarSide, ep: SerialEndpoint) -> list[int]:
    """What arrived is whole, in order, and exactly what the endpoint counted as sent."""
    assert far.codec.stats.bad_frames == 0, far.codec.stats.by_reason
    index = {frame: i for i, frame in enumerate(sent)}
    got = [index[bytes(m.get_msgbuf())] for m in far.messages]  # KeyError: never sent
    assert got == sorted(set(got))  # in order, none twice
    assert len(got) == ep.frames_sent
    assert ep.frames_sent + ep.frames_dropped == len(sent)
    assert ep.bytes_sent == sum(len(sent[i]) for i in got)
    return got


@pytest.mark.parametrize("baud", BAUDS)
def test_slow_reader_gets_only_whole_frames_and_the_rest_are_dropped_whole(
    pty: tuple[int, str], baud: int, caplog: pytest.LogCaptureFixture
) -> None:
    master, device = pty
    sent = frames(4000)

    async def main() -> SerialEndpoint:
        ep = SerialEndpoint(parse(f"{device},{baud}"))
        await ep.open(lambda _data, _peer: None)
        far = FarSide(master, chunk=97, pause_s=0.002)  # odd reads: frames split across reads
        far.start()
        i = 0
        while i < len(sent):  # one, two or three frames per send() call
            k = 1 + i % 3
            ep.send(b"".join(sent[i : i + k]))
            i += k
            if i % 60 < k:
                await asyncio.sleep(0.001)  # let the writer run now and then
        await _wait_drained(ep)
        far.finish()
        await ep.close()
        got = check_far_side(sent, far, ep)
        assert got[-1] == len(sent) - 1  # the newest frame (a last stop setpoint) got through
        return ep

    ep = asyncio.run(main())
    assert ep.frames_dropped > 0  # the port really pushed back
    assert ep.capacity_bytes_per_s == baud / 10.0
    warnings = [r for r in caplog.records if "dropped" in r.getMessage()]
    assert 1 <= len(warnings) < ep.frames_dropped  # warned, not once per frame
    assert f"{ep.description}: " in warnings[0].getMessage()


@pytest.mark.parametrize("baud", BAUDS)
def test_reader_keeping_up_loses_nothing(pty: tuple[int, str], baud: int) -> None:
    master, device = pty
    ep = SerialEndpoint(parse(f"{device},{baud}"))
    total_bytes = ep.capacity_bytes_per_s  # two seconds at half the link's capacity
    sent = []
    for frame in frames(4000):
        total_bytes -= len(frame)
        if total_bytes < 0:
            break
        sent.append(frame)

    async def main() -> None:
        await ep.open(lambda _data, _peer: None)
        far = FarSide(master, chunk=65536, pause_s=0.0)
        far.start()
        period_s = 0.02
        burst = ep.capacity_bytes_per_s * period_s / 2.0  # half the link's capacity
        i = 0
        while i < len(sent):
            n = 0
            while i < len(sent) and n + len(sent[i]) <= max(burst, len(sent[i])):
                ep.send(sent[i])
                n += len(sent[i])
                i += 1
            await asyncio.sleep(period_s)
        await _wait_drained(ep)
        far.finish()
        await ep.close()
        got = check_far_side(sent, far, ep)
        assert got == list(range(len(sent)))

    asyncio.run(main())
    assert ep.frames_dropped == 0


def test_close_removes_the_reader_and_writer_and_closes_the_port(pty: tuple[int, str]) -> None:
    master, device = pty

    async def main() -> None:
        ep = SerialEndpoint(parse(f"{device},57600"))
        received: list[bytes] = []
        await ep.open(lambda data, _peer: received.append(data))
        loop = asyncio.get_running_loop()
        fd = ep.port.fileno()
        for frame in frames(2000):  # nobody reads: the queue fills, the writer waits
            ep.send(frame)
        assert ep.queued_bytes > 0 and ep.frames_dropped > 0
        os.write(master, b"hello")
        await asyncio.sleep(0.05)
        assert b"".join(received) == b"hello"
        port = ep.port
        await ep.close()  # after a second of waiting for the queue to drain
        assert not port.is_open
        assert not loop.remove_reader(fd) and not loop.remove_writer(fd)
        assert ep.frames_sent + ep.frames_dropped == 2000
        ep.send(frames(1)[0])  # after close: ignored, not an error
        assert ep.frames_sent + ep.frames_dropped == 2000

    asyncio.run(main())


def test_a_port_that_hangs_up_is_opened_again_and_read_on(
    tmp_path: Any, caplog: pytest.LogCaptureFixture
) -> None:
    """A USB autopilot rebooting: the port hangs up, and its device comes back (a
    /dev/serial/by-id name, here a symlink, to a new pseudo-terminal)."""
    first, first_slave = os.openpty()
    link = tmp_path / "autopilot"
    link.symlink_to(os.ttyname(first_slave))
    os.close(first_slave)  # the endpoint's open is the only one

    async def main() -> None:
        ep = SerialEndpoint(parse(f"{link},57600"))
        received: list[bytes] = []
        await ep.open(lambda data, _peer: received.append(data))
        os.write(first, b"before")
        await asyncio.sleep(0.05)
        loop, old_fd = asyncio.get_running_loop(), ep.port.fileno()
        # WHEN the far side hangs up, and for a while nothing is there to open
        os.close(first)
        link.unlink()
        await asyncio.sleep(0.5)
        # (a reader left on a hung-up port is called without end: it spins)
        reading_the_dead_port = loop.remove_reader(old_fd)
        before = ep.frames_dropped
        ep.send(frames(3)[1])  # while lost: not sent, counted
        assert ep.frames_dropped == before + 1
        second, second_slave = os.openpty()
        tty.setraw(second)
        link.symlink_to(os.ttyname(second_slave))
        try:
            deadline = time.monotonic() + 10.0
            while ep._fd < 0 and time.monotonic() < deadline:
                await asyncio.sleep(0.02)
            os.write(second, b"after")
            ep.send(frames(3)[2])
            await asyncio.sleep(0.1)
            ready, _, _ = select.select([second], [], [], 2.0)
            far = os.read(second, 4096) if ready else b""
        finally:
            await ep.close()
            os.close(second)
            os.close(second_slave)
        # THEN it waited without spinning, opened the port again, and reads and writes on it
        assert not reading_the_dead_port
        assert b"".join(received) == b"beforeafter"
        assert far == frames(3)[2]

    with caplog.at_level("INFO"):
        asyncio.run(main())
    text = caplog.text
    assert "the port is lost; opening it again" in text and "the port is open again" in text


# -- link budget ---------------------------------------------------------------------------
def _signing() -> mc.Signing:
    return mc.Signing(bytes(range(32)))


@pytest.mark.parametrize("signed", [False, True])
def test_frame_bytes_is_the_size_of_a_full_encoded_frame(signed: bool) -> None:
    codec = mc.Codec(1, 191, _signing() if signed else None)
    m = codec.mav
    last_nonzero = {  # the last field on the wire non-zero: MAVLink 2 truncates nothing
        "HEARTBEAT": m.heartbeat_encode(18, 8, 0, 0, 0, 3),
        "ATTITUDE": m.attitude_encode(1, 0.1, 0.2, 0.3, 0.4, 0.5, 0.6),
        "LOCAL_POSITION_NED": m.local_position_ned_encode(1, 1.0, 2.0, 3.0, 0.1, 0.2, 0.3),
        "SET_POSITION_TARGET_LOCAL_NED": mc.setpoint_body_velocity(codec, 1, 1, 1, 1.0, 0.1),
        "OBSTACLE_DISTANCE": m.obstacle_distance_encode(
            1, 0, [100] * 72, 5, 20, 1000, 5.0, -90.0, mc.MAV_FRAME_BODY_FRD
        ),
        "TIMESYNC": m.timesync_encode(1, 1 << 62),
    }
    for name, msg in last_nonzero.items():
        assert len(codec.encode(msg)) == budget.frame_bytes(name, signed), name
    zero = codec.encode(m.obstacle_distance_encode(0, 0, [0] * 72, 0, 0, 0))  # truncated
    assert len(zero) < budget.frame_bytes("OBSTACLE_DISTANCE", signed)
    with pytest.raises(KeyError):
        budget.frame_bytes("NO_SUCH_MESSAGE")


POSE = {"LOCAL_POSITION_NED": 50.0, "ATTITUDE": 50.0, "OBSTACLE_DISTANCE": 50.0}
DOWN = {**POSE, "HEARTBEAT": 1.0}
UP = {"SET_POSITION_TARGET_LOCAL_NED": 50.0, "HEARTBEAT": 1.0, "TIMESYNC": 1.0}


def _need(rates: dict[str, float]) -> float:
    return sum(budget.frame_bytes(n) * r for n, r in rates.items())


def test_plan_at_57600_baud_lowers_the_pose_rate_until_the_streams_fit() -> None:
    cap = 57600 / 10.0
    p = budget.plan(DOWN, UP, cap, link="57600 baud")
    assert p.down_bytes_per_s == pytest.approx(_need(DOWN))
    assert p.up_bytes_per_s == pytest.approx(_need(UP))
    assert _need(DOWN) > 0.8 * cap  # the case is a real one
    assert p.lowered and p.fits
    rate = p.pose_rate_hz
    assert rate is not None and rate == int(rate) and 1 <= rate < 50
    assert p.down_rates == {**dict.fromkeys(POSE, rate), "HEARTBEAT": 1.0}
    assert p.up_rates == {**UP, "SET_POSITION_TARGET_LOCAL_NED": rate}
    assert _need(p.down_rates) <= 0.8 * cap and _need(p.up_rates) <= 0.8 * cap
    assert p.planned_down_bytes_per_s == pytest.approx(_need(p.down_rates))
    one_more = {**DOWN, **dict.fromkeys(POSE, rate + 1)}
    assert _need(one_more) > 0.8 * cap  # the highest integer rate that fits
    text = p.describe()
    assert "57600 baud carries 5760 B/s" in text and f"lowered to {rate:g} Hz" in text
    assert f"{_need(DOWN):.0f} B/s" in text and "OBSTACLE_DISTANCE 50 Hz" in text


def test_plan_at_921600_baud_changes_nothing() -> None:
    p = budget.plan(DOWN, UP, 921600 / 10.0)
    assert not p.lowered and p.fits
    assert p.down_rates == DOWN and p.up_rates == UP
    assert p.pose_rate_hz == 50.0
    assert "lowered" not in p.describe()


def test_plan_scales_uneven_rates_by_one_factor_and_setpoints_follow_the_pose() -> None:
    down = {"LOCAL_POSITION_NED": 40.0, "ATTITUDE": 40.0, "DISTANCE_SENSOR": 10.0}
    down["HEARTBEAT"] = 1.0
    at_half = {**down, "LOCAL_POSITION_NED": 20.0, "ATTITUDE": 20.0, "DISTANCE_SENSOR": 5.0}
    cap = (_need(at_half) + 0.5) / 0.8  # the streams fit at 20 Hz, not at 21
    p = budget.plan(down, {"SET_POSITION_TARGET_LOCAL_NED": 40.0, "HEARTBEAT": 1.0}, cap)
    assert p.lowered and p.fits
    assert p.down_rates == at_half
    assert p.up_rates == {"SET_POSITION_TARGET_LOCAL_NED": 20.0, "HEARTBEAT": 1.0}
    assert p.planned_up_bytes_per_s == pytest.approx(_need(p.up_rates))


def test_plan_that_cannot_fit_says_so() -> None:
    p = budget.plan(DOWN, UP, 300.0)
    assert not p.fits and p.pose_rate_hz == 1.0
    assert "does not fit" in p.describe()


# -- the service on a serial link -------------------------------------------------------------
async def _bridge(master: int, conn: str, stop: asyncio.Event) -> None:
    """Carry bytes between the pty's far end and the SITL's TCP port (the autopilot's UART)."""
    host, port = conn.split(":")[1:]
    reader, writer = await asyncio.open_connection(host, int(port))
    loop = asyncio.get_running_loop()
    os.set_blocking(master, False)

    def from_service() -> None:
        with contextlib.suppress(BlockingIOError):
            writer.write(os.read(master, 4096))

    loop.add_reader(master, from_service)

    async def to_service() -> None:
        while data := await reader.read(4096):
            while data:
                try:
                    data = data[os.write(master, data) :]
                except BlockingIOError:
                    await asyncio.sleep(0.001)

    task = asyncio.create_task(to_service())
    await stop.wait()
    loop.remove_reader(master)
    task.cancel()
    writer.close()


@pytest.mark.parametrize(("baud", "lowered"), [(57600, True), (921600, False)])
def test_a_link_too_slow_for_the_streams_is_said_at_start_and_the_rates_fit_it(
    pty: tuple[int, str], baud: int, lowered: bool, caplog: pytest.LogCaptureFixture
) -> None:
    """rover_obstacle asks for its poses and OBSTACLE_DISTANCE at 25 Hz: more than 57600
    baud carries; the service says so (needed against available) and asks for less."""
    from vfmav.demo import InProcessSitl, sitl_command
    from vfmav.guidance import build
    from vfmav.mission import load
    from vfmav.service import GuidanceService, Options

    mission = "configs/rover_obstacle.yaml"
    overrides = ["sim.duration_s=1.5"]
    master, device = pty

    async def run() -> tuple[dict[str, int], GuidanceService]:
        sitl, conn = await InProcessSitl.start(sitl_command(mission, overrides, False, 1.0, []))
        stop = asyncio.Event()
        bridge = asyncio.create_task(_bridge(master, conn, stop))
        svc = GuidanceService(
            build(load(mission, overrides)),
            SerialEndpoint(parse(f"{device},{baud}")),
            Options(autopilot="ardupilot", arm=True, set_mode=True, disarm_at_end=True),
        )
        try:
            await svc.run()
            return dict(sitl.server.ap.interval_us), svc
        finally:
            stop.set()
            await bridge
            await sitl.stop()

    with caplog.at_level("INFO"):
        intervals, svc = asyncio.run(run())
    lines = [r.getMessage() for r in caplog.records if "link budget" in r.getMessage().lower()]
    assert len(lines) == 1, lines
    capacity = baud / 10.0
    assert f"{capacity:.0f} B/s" in lines[0]
    rate = svc.mission.service.telemetry_rate_hz
    need = budget.bytes_per_s(dict.fromkeys(svc.streams, rate))
    if lowered:
        assert lines[0].startswith("LINK BUDGET"), lines[0]
        assert need > 0.8 * capacity  # the mission's own streams do not fit
        assert svc.pose_rate_hz < rate
        asked = dict.fromkeys(svc.streams, svc.pose_rate_hz)
        assert budget.bytes_per_s(asked) <= 0.8 * capacity
    else:
        assert svc.pose_rate_hz == rate
    for name in svc.streams:  # what the autopilot was asked for
        assert abs(intervals[name] - 1e6 / svc.pose_rate_hz) <= 1.0
    assert svc.core.counters.steps > 0  # and it flew on it


def test_a_link_too_slow_for_any_pose_rate_the_vehicle_needs_is_refused(
    pty: tuple[int, str],
) -> None:
    """At 9600 baud rover_obstacle's streams fit only at 2 Hz, below what ArduPilot wants
    (5 Hz) and at its stale-pose limit: the service refuses to guide, in one line, before it
    asks for anything."""
    from vfmav.demo import InProcessSitl, sitl_command
    from vfmav.guidance import build
    from vfmav.mission import load
    from vfmav.service import GuidanceService, Options, ServiceError

    mission = "configs/rover_obstacle.yaml"
    master, device = pty

    async def run() -> tuple[str, dict[str, int], int]:
        sitl, conn = await InProcessSitl.start(sitl_command(mission, [], False, 1.0, []))
        before = dict(sitl.server.ap.interval_us)
        stop = asyncio.Event()
        bridge = asyncio.create_task(_bridge(master, conn, stop))
        svc = GuidanceService(
            build(load(mission)),
            SerialEndpoint(parse(f"{device},9600")),
            Options(autopilot="ardupilot", arm=True, set_mode=True),
        )
        try:
            with pytest.raises(ServiceError) as info:
                await svc.run()
            changed = {k: v for k, v in sitl.server.ap.interval_us.items() if before.get(k) != v}
            return str(info.value), changed, sitl.server.ap.counters["commands"]
        finally:
            stop.set()
            await bridge
            await sitl.stop()

    text, changed, commands = asyncio.run(run())
    assert text.startswith("LINK BUDGET: ") and "\n" not in text
    assert "960 B/s" in text and "cannot be guided below 5 Hz" in text
    assert changed == {} and commands == 0  # nothing asked of the autopilot
