"""Property-based fuzzing (hypothesis) of the MAVLink codec and the telemetry path.

What pymavlink's robust parser guarantees, and so what is asserted here:

* it skips bytes until a start marker (0xFD for MAVLink 2, 0xFE for MAVLink 1), then takes
  the length byte on trust: a frame that fails (CRC, unknown id, truncation) is dropped
  whole, and a false start marker in garbage swallows at most one maximal frame (280 bytes:
  10 header + 255 payload + 2 CRC + 13 signature) of what follows;
* a CRC-16 catches every error burst of up to 16 bits inside the checksummed part, or
  inside the checksum itself; random garbage passes the CRC with probability 2^-16 per false
  start, so "never yields a message not sent" can only mean: every message yielded is
  byte-for-byte a contiguous piece of the input with a correct CRC (with signing on, also a
  correct signature, which garbage cannot forge);
* hence: frames after garbage without start markers are all recovered; after any garbage,
  every frame that starts 280 bytes or more after it is recovered, provided no frame
  carries a start-marker byte inside its body (otherwise a parser landing mid-frame may
  take that byte for a start, and the bound grows).

Examples are derandomized (the same every run): a property that holds only with probability
1 - 2^-16 per case must not make the suite flaky.
"""

from __future__ import annotations

import itertools
import math
import random
import struct
from typing import Any

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from vfmav.mavlink import codec as mc
from vfmav.mavlink.telemetry import Telemetry

MARKERS = (0xFD, 0xFE)
MAX_FRAME = 280
KEY = bytes(range(32))
SETTINGS = settings(
    max_examples=120,
    deadline=None,
    derandomize=True,
    database=None,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large],
)

# -- an independent CRC (X.25 / MCRF4XX, as the MAVLink spec defines it) --------------------


def x25(data: bytes) -> int:
    crc = 0xFFFF
    for b in data:
        tmp = b ^ (crc & 0xFF)
        tmp = (tmp ^ (tmp << 4)) & 0xFF
        crc = ((crc >> 8) ^ (tmp << 8) ^ (tmp << 3) ^ (tmp >> 4)) & 0xFFFF
    return crc


def crc_ok(frame: bytes) -> bool:
    """Is this a complete frame of a known id whose checksum is right?"""
    if frame[0] == 0xFD:
        header, msg_id = 10, frame[7] | frame[8] << 8 | frame[9] << 16
    else:
        header, msg_id = 6, frame[5]
    n = frame[1]
    cls = mavlink2.mavlink_map.get(msg_id)
    if cls is None or len(frame) < header + n + 2:
        return False
    body = frame[1 : header + n] + bytes([cls.crc_extra])
    return x25(body) == struct.unpack_from("<H", frame, header + n)[0]


# -- messages of every type in the dialect, with any field values --------------------------
RANGES = {
    "uint8_t": (0, 2**8 - 1),
    "int8_t": (-(2**7), 2**7 - 1),
    "uint16_t": (0, 2**16 - 1),
    "int16_t": (-(2**15), 2**15 - 1),
    "uint32_t": (0, 2**32 - 1),
    "int32_t": (-(2**31), 2**31 - 1),
    "uint64_t": (0, 2**64 - 1),
    "int64_t": (-(2**63), 2**63 - 1),
}


def _value(kind: str) -> st.SearchStrategy[Any]:
    if kind == "float":
        return st.floats(width=32)
    if kind == "double":
        return st.floats()
    lo, hi = RANGES[kind]
    return st.integers(lo, hi)


@st.composite
def any_message(draw: st.DrawFn) -> Any:
    msg_id = draw(st.sampled_from(sorted(mavlink2.mavlink_map)))
    cls = mavlink2.mavlink_map[msg_id]
    values: list[Any] = []
    for name, kind in zip(cls.fieldnames, cls.fieldtypes, strict=True):
        n = cls.array_lengths[cls.ordered_fieldnames.index(name)]
        if kind == "char":
            values.append(draw(st.binary(max_size=max(n, 1))))
        elif n:
            values.append(draw(st.lists(_value(kind), min_size=n, max_size=n)))
        else:
            values.append(draw(_value(kind)))
    return cls(*values)


def encoder(signed: bool) -> mc.Codec:
    return mc.Codec(1, 1, mc.Signing(KEY) if signed else None)


def parser(signed: bool) -> mc.Codec:
    return mc.Codec(0, 0, mc.Signing(KEY) if signed else None)  # its own session


def marker_free_body(frame: bytes) -> bool:
    return not any(b in MARKERS for b in frame[1:])


def chunks(data: bytes, cuts: list[int]) -> list[bytes]:
    points = sorted({c % (len(data) + 1) for c in cuts} | {0, len(data)})
    return [data[a:b] for a, b in itertools.pairwise(points)]


def feed_all(codec: mc.Codec, data: bytes, cuts: list[int]) -> list[bytes]:
    out = []
    for piece in chunks(data, cuts):
        out += [bytes(m.get_msgbuf()) for m in codec.feed(piece)]
        assert len(codec.mav.buf) < MAX_FRAME  # at most one partial frame is kept
    return out


def assert_sound(got: list[bytes], data: bytes, sent: list[bytes], signed: bool) -> None:
    """Every message yielded was sent intact, or is a CRC-correct piece of the input (never
    with signing: garbage cannot carry a valid signature)."""
    for frame in got:
        assert frame in data
        if frame not in sent:
            assert not signed, "a forged signed frame was accepted"
            assert crc_ok(frame)


def build(msgs: list[Any], signed: bool, clean: bool) -> list[bytes]:
    enc = encoder(signed)
    frames = [enc.encode(m) for m in msgs]
    return [f for f in frames if marker_free_body(f)] if clean else frames


cuts_st = st.lists(st.integers(0, 10**6), max_size=12)


# -- the codec -----------------------------------------------------------------------------
@SETTINGS
@given(data=st.binary(max_size=3000), cuts=cuts_st, signed=st.booleans())
def test_random_bytes_never_raise_and_yield_only_crc_valid_pieces(
    data: bytes, cuts: list[int], signed: bool
) -> None:
    codec = parser(signed)
    got = feed_all(codec, data, cuts)
    assert_sound(got, data, [], signed)
    assert codec.stats.bytes_in == len(data)


@SETTINGS
@given(msgs=st.lists(any_message(), min_size=1, max_size=12), cuts=cuts_st, signed=st.booleans())
def test_every_message_type_round_trips_whatever_the_chunking(
    msgs: list[Any], cuts: list[int], signed: bool
) -> None:
    frames = build(msgs, signed, clean=False)
    data = b"".join(frames)
    codec = parser(signed)
    assert feed_all(codec, data, cuts) == frames
    assert codec.stats.bad_frames == 0


garbage_st = st.one_of(
    st.binary(min_size=1, max_size=400),
    # truncated and oversized frames: a start marker, a header claiming any length
    st.builds(
        lambda m, n, rest: bytes([m, n]) + rest,
        st.sampled_from(MARKERS),
        st.integers(0, 255),
        st.binary(max_size=300),
    ),
)


@SETTINGS
@given(
    parts=st.lists(st.tuples(any_message(), st.none() | garbage_st), min_size=1, max_size=15),
    cuts=cuts_st,
    signed=st.booleans(),
)
def test_frames_after_garbage_are_recovered(
    parts: list[tuple[Any, bytes | None]], cuts: list[int], signed: bool
) -> None:
    frames = build([m for m, _ in parts], signed, clean=True)
    stream = bytearray()
    expected = []  # the frames the robust parser must recover
    last_dirty_end: int | None = None
    for frame, (_, junk) in zip(frames, parts, strict=False):
        if junk is not None:
            stream += junk
            last_dirty_end = len(stream)
        start = len(stream)
        stream += frame
        if last_dirty_end is None or start >= last_dirty_end - 1 + MAX_FRAME:
            expected.append(frame)
    data = bytes(stream)
    got = feed_all(parser(signed), data, cuts)
    assert_sound(got, data, frames, signed)
    missing = [f for f in expected if f not in got]
    assert not missing, f"{len(missing)} frames lost more than {MAX_FRAME} bytes after garbage"
    # the same garbage stripped of start markers: then every frame is recovered
    clean = bytearray()
    for frame, (_, junk) in zip(frames, parts, strict=False):
        if junk is not None:
            clean += bytes(b for b in junk if b not in MARKERS)
        clean += frame
    assert feed_all(parser(signed), bytes(clean), cuts) == frames


@SETTINGS
@given(
    msgs=st.lists(any_message(), min_size=2, max_size=10),
    which=st.integers(0, 10**6),
    where=st.integers(0, 10**6),
    burst=st.integers(1, 16),
    pattern=st.integers(1, 2**16 - 1),
    in_crc=st.booleans(),
    cuts=cuts_st,
)
def test_a_bit_error_burst_loses_that_frame_only(
    msgs: list[Any],
    which: int,
    where: int,
    burst: int,
    pattern: int,
    in_crc: bool,
    cuts: list[int],
) -> None:
    """Bits flipped in one frame's payload, or in its checksum (a burst of at most 16 bits,
    the length byte untouched so framing holds): that frame is dropped as a CRC error and
    every other frame comes through."""
    frames = build(msgs, False, clean=False)
    i = which % len(frames)
    frame = bytearray(frames[i])
    n = frame[1]
    lo, span = (10 + n, 16) if in_crc else (10, 8 * n)
    burst = min(burst, span)
    mask = (pattern & ((1 << burst) - 1)) | 1  # a burst: first bit always flipped
    shift = where % (span - burst + 1)
    region = int.from_bytes(frame[lo : lo + (span + 7) // 8], "little")
    region ^= mask << shift
    frame[lo : lo + (span + 7) // 8] = region.to_bytes((span + 7) // 8, "little")
    broken = [*frames[:i], bytes(frame), *frames[i + 1 :]]
    codec = parser(False)
    got = feed_all(codec, b"".join(broken), cuts)
    assert got == frames[:i] + frames[i + 1 :]
    assert codec.stats.by_reason == {"crc": 1}


@SETTINGS
@given(
    msgs=st.lists(any_message(), min_size=1, max_size=8),
    unknown=st.lists(
        st.tuples(st.integers(0, 2**24 - 1), st.binary(max_size=255)), min_size=1, max_size=5
    ),
    cuts=cuts_st,
)
def test_unknown_message_ids_are_counted_and_skip_cleanly(
    msgs: list[Any], unknown: list[tuple[int, bytes]], cuts: list[int]
) -> None:
    frames = build(msgs, False, clean=False)
    stream = bytearray()
    n_unknown = 0
    for j, frame in enumerate(frames):
        if j < len(unknown):
            msg_id, payload = unknown[j]
            if msg_id in mavlink2.mavlink_map:
                msg_id = 0x3039  # 12345: in no dialect
            header = bytes([0xFD, len(payload), 0, 0, 0, 9, 9])
            stream += header + msg_id.to_bytes(3, "little") + payload + b"\x00\x00"
            n_unknown += 1
        stream += frame
    codec = parser(False)
    assert feed_all(codec, bytes(stream), cuts) == frames
    assert codec.stats.by_reason == {"unknown_id": n_unknown}


def test_five_megabytes_of_hostile_garbage_leave_the_buffer_small() -> None:
    """pymavlink keeps every byte fed until a feed ends on a frame boundary; garbage that
    always ends in a false start (a marker and a length of 255) would grow it without end.
    The codec compacts it after each feed."""
    codec = parser(False)
    rng = random.Random(5)
    total = 0
    largest = 0
    while total < 5_000_000:
        chunk = rng.randbytes(4096) + b"\xfd\xff\x01"
        codec.feed(chunk)
        total += len(chunk)
        largest = max(largest, len(codec.mav.buf))
    assert largest <= MAX_FRAME
    # and the link still works afterwards (the last false frame is swallowed first)
    enc = encoder(False)
    hb = enc.encode(enc.mav.heartbeat_encode(1, 3, 0, 0, 0))
    got = codec.feed(b"\x00" * MAX_FRAME + hb)
    assert [bytes(m.get_msgbuf()) for m in got] == [hb]


# -- the telemetry path: valid frames, hostile contents -------------------------------------
WEIRD = [math.nan, math.inf, -math.inf, 0.0, -0.0, 3.4e38, -3.4e38, 1e-45, 1e30]
f32 = st.one_of(st.sampled_from(WEIRD), st.floats(-1e3, 1e3, width=32), st.floats(width=32))
time_ms = st.integers(0, 2**32 - 1)
src = st.sampled_from([(1, 1), (1, 1), (1, 1), (1, 2), (7, 1)])


@st.composite
def hostile(draw: st.DrawFn) -> tuple[tuple[int, int], list[Any]]:
    """Messages any autopilot (or impostor) could put on the wire, with any values."""
    m = mavlink2.MAVLink(None)
    kind = draw(st.integers(0, 9))
    if kind == 9:  # a pose frame: ATTITUDE and LOCAL_POSITION_NED of one instant
        t = draw(time_ms)
        return draw(src), [
            m.attitude_encode(t, *[draw(f32) for _ in range(6)]),
            m.local_position_ned_encode(t, *[draw(f32) for _ in range(6)]),
        ]
    if kind == 0:
        msg = m.heartbeat_encode(
            draw(st.integers(0, 255)),
            draw(st.integers(0, 255)),
            draw(st.integers(0, 255)),
            draw(st.integers(0, 2**32 - 1)),
            draw(st.integers(0, 255)),
        )
    elif kind == 1:
        msg = m.attitude_encode(draw(time_ms), *[draw(f32) for _ in range(6)])
    elif kind == 2:
        msg = m.local_position_ned_encode(draw(time_ms), *[draw(f32) for _ in range(6)])
    elif kind in (3, 4):
        ints = [draw(st.integers(-(2**31), 2**31 - 1)) for _ in range(3)]
        msg = (
            m.gps_global_origin_encode(*ints, draw(st.integers(0, 2**64 - 1)))
            if kind == 3
            else m.home_position_encode(*ints, 0.0, 0.0, 0.0, [draw(f32)] * 4, 0.0, 0.0, 0.0, 0)
        )
    elif kind == 5:
        u16 = st.integers(0, 2**16 - 1)
        msg = m.distance_sensor_encode(
            draw(time_ms),
            draw(u16),
            draw(u16),
            draw(u16),
            draw(st.integers(0, 255)),
            draw(st.integers(0, 255)),
            draw(st.integers(0, 255)),
            draw(st.integers(0, 255)),
            draw(f32),
            draw(f32),
        )
    elif kind == 6:
        msg = m.obstacle_distance_encode(
            draw(st.integers(0, 2**64 - 1)),
            draw(st.integers(0, 255)),
            draw(st.lists(st.integers(0, 2000) | st.just(2**16 - 1), min_size=72, max_size=72)),
            draw(st.integers(0, 255)),
            draw(st.integers(0, 100)),
            draw(st.integers(1000, 2**16 - 1)),
            draw(f32),
            draw(f32),
            draw(st.sampled_from([0, mc.MAV_FRAME_BODY_FRD, 12, 255])),
        )
    elif kind == 7:
        msg = m.statustext_encode(draw(st.integers(0, 255)), draw(st.binary(max_size=50)))
    else:
        msg = m.command_ack_encode(*[draw(st.integers(0, 255)) for _ in range(2)])
    return draw(src), [msg]


def finite(*values: float) -> bool:
    return all(math.isfinite(v) for v in values)


@settings(max_examples=200, deadline=None, derandomize=True, database=None)
@given(seq=st.lists(hostile(), max_size=40), gap=st.booleans())
def test_hostile_telemetry_never_raises_nor_makes_a_non_finite_pose(
    seq: list[tuple[tuple[int, int], list[Any]]], gap: bool
) -> None:
    """Through the real codec (so the values are what a wire can carry: float32, NaN,
    infinities, 3.4e38, a clock that jumps back or wraps): Telemetry.accept never raises, and
    neither a Pose nor an obstacle point is ever non-finite."""
    tel = Telemetry()
    rx = parser(False)
    senders: dict[tuple[int, int], mc.Codec] = {}
    first = mavlink2.MAVLink(None).heartbeat_encode(
        mc.MAV_TYPE_GROUND_ROVER, mc.MAV_AUTOPILOT_ARDUPILOTMEGA, 0, 0, 0
    )
    base = mavlink2.MAVLink(None)
    poses = 0
    for k, (source, msgs) in enumerate([((1, 1), [first]), *seq, ((1, 1), [])]):
        # a healthy pose frame from the autopilot before each hostile message
        t = 1000 + 100 * k
        sane = [
            base.attitude_encode(t, 0, 0, 0.5, 0, 0, 0),
            base.local_position_ned_encode(t, k, -k, 0, 1, 1, 0),
        ]
        autopilot = senders.setdefault((1, 1), mc.Codec(1, 1))
        sender = senders.setdefault(source, mc.Codec(*source))
        data = b"".join(autopilot.encode(msg) for msg in (sane if k else []))
        data += b"".join(sender.encode(msg) for msg in msgs)
        for wire in rx.feed(data):
            pose = tel.accept(wire)
            if pose is not None:
                poses += 1
                assert finite(pose.t_s, pose.x_m, pose.y_m, pose.heading_rad)
                assert finite(pose.vx_m_s, pose.vy_m_s, pose.speed_m_s)
        now = tel.pose.t_s if tel.pose is not None else 0.0
        for r, b in tel.obstacle_points(now + (100.0 if gap else 0.0), math.inf):
            assert finite(r, b)
    assert rx.stats.bad_frames == 0
    if not seq:
        assert poses == 1  # the baseline alone makes poses: the property is not vacuous


@pytest.mark.parametrize("value", [math.nan, math.inf, -math.inf])
def test_obstacle_distance_with_non_finite_angles_gives_no_points(value: float) -> None:
    m = mavlink2.MAVLink(None)
    ok = [500] * 72
    for inc_f, offset in ((value, 0.0), (5.0, value)):
        msg = m.obstacle_distance_encode(0, 0, ok, 5, 20, 1000, inc_f, offset, 12)
        assert mc.obstacle_distance_points(msg) == []


def test_obstacle_distance_with_a_negative_increment_steps_counter_clockwise() -> None:
    m = mavlink2.MAVLink(None)
    distances = [65535] * 72
    distances[2] = 700  # the third bin: 10 degrees from the offset
    for inc_f, bearing in ((5.0, 10.0), (-5.0, -10.0)):
        msg = m.obstacle_distance_encode(0, 0, distances, 5, 20, 1000, inc_f, 0.0, 12)
        ((r, b),) = mc.obstacle_distance_points(msg)
        assert (r, b) == (pytest.approx(7.0), pytest.approx(math.radians(bearing)))


def test_scans_in_a_frame_not_body_relative_are_said_once_then_counted(
    caplog: pytest.LogCaptureFixture,
) -> None:
    from vfmav.mavlink.telemetry import Telemetry

    autopilot, wire = mc.Codec(1, 1), mc.Codec(0, 0)
    tel = Telemetry()
    m = autopilot.mav
    (hb,) = wire.feed(autopilot.encode(m.heartbeat_encode(10, 3, 0, 0, 4)))
    tel.accept(hb)
    with caplog.at_level("WARNING"):
        for _ in range(50):  # a scan of MAV_FRAME_LOCAL_NED (1): north-aligned, not read
            msg = m.obstacle_distance_encode(0, 0, [500] * 72, 5, 20, 1000, 5.0, 0.0, 1)
            (scan,) = wire.feed(autopilot.encode(msg))
            tel.accept(scan)
    said = [r for r in caplog.records if "OBSTACLE_DISTANCE frame 1" in r.getMessage()]
    assert len(said) == 1 and tel.counters.scans_refused == 50
