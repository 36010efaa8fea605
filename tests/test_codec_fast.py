"""The codec reads and writes plain messages (scalar fields only) itself on an unsigned link;
here it is held to pymavlink's own parser and packer: the same messages from the same bytes,
the same bytes from the same messages, for every plain message of the dialect, and the same
result as pymavlink's parser alone on streams that mix plain frames with others, MAVLink 1,
garbage and broken checksums, cut anywhere."""

from __future__ import annotations

import math
import random
import struct
from typing import Any

import pytest
from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from vfmav.mavlink import codec as mc

RANGES = {
    "uint8_t": (0, 255),
    "int8_t": (-128, 127),
    "uint16_t": (0, 65535),
    "int16_t": (-32768, 32767),
    "uint32_t": (0, 2**32 - 1),
    "int32_t": (-(2**31), 2**31 - 1),
    "uint64_t": (0, 2**64 - 1),
    "int64_t": (-(2**63), 2**63 - 1),
}


def _value(rng: random.Random, kind: str, zero: bool) -> Any:
    if zero:
        return 0.0 if kind in ("float", "double") else 0
    if kind == "float":  # exactly representable: what comes back is what went in
        return struct.unpack("<f", struct.pack("<f", rng.uniform(-1e6, 1e6)))[0]
    if kind == "double":
        return rng.uniform(-1e12, 1e12)
    lo, hi = RANGES[kind]
    return rng.randint(lo, hi)


def _message(cls: Any, rng: random.Random, tail_zero: bool = False) -> Any:
    """A message of ``cls`` with random fields; ``tail_zero``: the last ones on the wire zero
    (MAVLink 2 trims them off the payload)."""
    wire_last = set(cls.ordered_fieldnames[len(cls.ordered_fieldnames) // 2 :])
    args = [
        _value(rng, kind, tail_zero and name in wire_last)
        for name, kind in zip(cls.fieldnames, cls.fieldtypes, strict=True)
    ]
    return cls(*args)


def _same(a: Any, b: Any) -> None:
    assert type(a) is type(b)
    assert a.to_dict() == b.to_dict()
    assert (a.get_srcSystem(), a.get_srcComponent(), a.get_seq()) == (
        b.get_srcSystem(),
        b.get_srcComponent(),
        b.get_seq(),
    )
    assert bytes(a.get_msgbuf()) == bytes(b.get_msgbuf()) and a.get_crc() == b.get_crc()
    assert bytes(a.get_payload()) == bytes(b.get_payload())


PLAIN = sorted(mc.PLAIN.items())


def test_the_plain_messages_are_those_of_scalar_fields_and_include_the_pose_streams() -> None:
    names = {p.cls.msgname for _, p in PLAIN}
    for name in ("HEARTBEAT", "ATTITUDE", "LOCAL_POSITION_NED", "GLOBAL_POSITION_INT"):
        assert name in names
    assert "SET_POSITION_TARGET_LOCAL_NED" in names and "COMMAND_LONG" in names
    for name in ("STATUSTEXT", "PARAM_VALUE", "OBSTACLE_DISTANCE", "DISTANCE_SENSOR"):
        assert name not in names  # strings or arrays: pymavlink's
    assert len(PLAIN) > 100


@pytest.mark.parametrize("tail_zero", [False, True], ids=["random", "trailing_zeros"])
def test_every_plain_message_reads_as_pymavlink_reads_it(tail_zero: bool) -> None:
    rng = random.Random(20261220)
    sender = mavlink2.MAVLink(None, srcSystem=7, srcComponent=42)
    for msg_id, plain in PLAIN:
        msg = _message(plain.cls, rng, tail_zero)
        wire = msg.pack(sender)
        sender.seq = (sender.seq + 1) % 256
        reference = mavlink2.MAVLink(None)
        reference.robust_parsing = True
        (expected,) = reference.parse_buffer(wire)
        codec = mc.Codec(1, 1)
        (got,) = codec.feed(wire)
        _same(got, expected)
        assert codec.stats.messages == 1 and codec.stats.bad_frames == 0, msg_id
        assert codec.mav.total_packets_received == 0  # read by the codec, not by pymavlink


@pytest.mark.parametrize("tail_zero", [False, True], ids=["random", "trailing_zeros"])
def test_every_plain_message_is_written_as_pymavlink_writes_it(tail_zero: bool) -> None:
    rng = random.Random(7)
    codec = mc.Codec(9, 191)
    reference = mavlink2.MAVLink(None, srcSystem=9, srcComponent=191)
    for _ in range(2):  # the sequence number wraps past 255
        for _, plain in PLAIN:
            msg = _message(plain.cls, rng, tail_zero)
            twin = plain.cls(*[getattr(msg, name) for name in plain.cls.fieldnames])
            reference.seq = codec.mav.seq
            expected = twin.pack(reference)
            assert codec.encode(msg) == expected, plain.cls.msgname
            assert bytes(msg.get_msgbuf()) == expected and msg.get_seq() == twin.get_seq()


def _stream(rng: random.Random, clean: bool = False) -> list[bytes]:
    """Pieces of a link: plain frames, frames pymavlink reads (strings, arrays), and unless
    ``clean`` MAVLink 1, garbage, a frame with a broken checksum, a signed frame (no key here:
    pymavlink takes it)."""
    sender = mavlink2.MAVLink(None, srcSystem=1, srcComponent=1)
    plain = [p.cls for _, p in PLAIN]
    v1 = [c for c in plain if c.id < 256]  # MAVLink 1 has one byte of message id
    pieces = []
    for _ in range(400):
        roll = rng.random() * (0.78 if clean else 1.0)
        if roll < 0.55:
            frame = _message(rng.choice(plain), rng).pack(sender)
        elif roll < 0.7:
            frame = sender.statustext_encode(6, b"vfmav: a line of text").pack(sender)
        elif roll < 0.78:
            dists = [rng.randint(0, 65535) for _ in range(72)]
            frame = sender.obstacle_distance_encode(1, 0, dists, 2, 20, 4000).pack(sender)
        elif roll < 0.84:
            frame = _message(rng.choice(v1), rng).pack(sender, force_mavlink1=True)
        elif roll < 0.9:
            frame = bytes(rng.randint(0, 255) for _ in range(rng.randint(1, 40)))
        elif roll < 0.96:
            good = bytearray(_message(rng.choice(plain), rng).pack(sender))
            good[-1] ^= 0x5A
            frame = bytes(good)
        else:
            sender.signing.secret_key = bytes(32)
            sender.signing.sign_outgoing = True
            frame = sender.attitude_encode(1, 0.1, 0.2, 0.3, 0.0, 0.0, 0.0).pack(sender)
            sender.signing.sign_outgoing = False
        sender.seq = (sender.seq + 1) % 256
        pieces.append(frame)
    return pieces


def _chunks(data: bytes, rng: random.Random, how: str) -> list[bytes]:
    if how == "whole":
        return [data]
    if how == "bytes":
        return [data[i : i + 1] for i in range(len(data))]
    out, i = [], 0
    while i < len(data):
        n = rng.randint(1, 300)
        out.append(data[i : i + n])
        i += n
    return out


@pytest.mark.parametrize("how", ["whole", "random", "bytes"])
@pytest.mark.parametrize("seed", [1, 2, 3, -1, -2])  # negative: a clean link
def test_mixed_streams_give_what_pymavlinks_parser_alone_gives(how: str, seed: int) -> None:
    rng = random.Random(seed)
    data = b"".join(_stream(rng, clean=seed < 0))
    chunks = _chunks(data, rng, how)
    fast, slow = mc.Codec(1, 1), mc.Codec(1, 1)
    got = [m for c in chunks for m in fast.feed(c)]
    expected = [m for c in chunks for m in slow._parse(c)]  # pymavlink's parser only
    assert len(got) == len(expected) > 200
    for a, b in zip(got, expected, strict=True):
        assert type(a) is type(b)
        if not any(isinstance(v, float) and math.isnan(v) for v in b.to_dict().values()):
            assert a.to_dict() == b.to_dict()
        assert bytes(a.get_msgbuf()) == bytes(b.get_msgbuf())
    assert fast.stats.bad_frames == slow.stats.bad_frames
    assert (fast.stats.bad_frames > 0) == (seed > 0)
    assert fast.stats.by_reason == slow.stats.by_reason
    assert fast.stats.messages == slow.stats.messages == len(got)
    assert len(fast.mav.buf) < mc.MAX_FRAME_LEN  # at most one partial frame held
    if seed < 0:  # on a clean link the plain frames, however cut, are the codec's own
        assert fast.mav.total_packets_received < 0.5 * slow.mav.total_packets_received


@pytest.mark.parametrize("kind", [bytes, bytearray, memoryview])
def test_any_bytes_like_input_reads_alike(kind: Any) -> None:
    sender = mavlink2.MAVLink(None, srcSystem=1, srcComponent=1)
    wire = sender.attitude_encode(1, 0.1, 0.2, 0.3, 0.0, 0.0, 0.0).pack(sender)  # zeros trimmed
    buf = bytearray(wire)
    (got,) = mc.Codec(1, 1).feed(kind(buf))
    buf[:] = bytes(len(buf))  # the caller reuses its buffer: the message keeps its own bytes
    assert got.yaw == pytest.approx(0.3) and bytes(got.get_msgbuf()) == wire


def test_a_signing_codec_leaves_every_frame_to_pymavlinks_signature_check() -> None:
    # with signing on, an unsigned plain frame must be rejected, not read by the fast path
    key = bytes(range(32))
    codec = mc.Codec(1, 1, mc.Signing(key))
    sender = mavlink2.MAVLink(None, srcSystem=1, srcComponent=1)
    wire = sender.attitude_encode(1, 0.1, 0.2, 0.3, 0.0, 0.0, 0.0).pack(sender)
    assert codec.feed(wire) == [] and codec.stats.unsigned == 1


def test_the_pure_python_crc_fallback_is_the_fast_crc() -> None:
    # the codec's CRC without fastcrc (an older pymavlink) is pymavlink's X.25, continued
    # from a given value as the codec uses it (frame, then the message's extra byte)
    fast = pytest.importorskip("fastcrc.crc16").mcrf4xx
    rng = random.Random(7)
    for _ in range(200):
        data = bytes(rng.randrange(256) for _ in range(rng.randrange(0, 60)))
        extra = bytes((rng.randrange(256),))
        assert mc.x25_crc(extra, mc.x25_crc(data, 0xFFFF)) == fast(extra, fast(data, 0xFFFF))
    assert mc.x25_crc(b"123456789") == 0x6F91  # the X.25 (MCRF4XX) check value
