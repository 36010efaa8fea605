"""The sans-I/O MAVLink codec, and every unit conversion between MAVLink and SI.

:class:`Codec` wraps pymavlink's generated ``MAVLink(file=None)`` (the ArduPilot dialect, a
superset of common) with robust parsing: ``feed(bytes) -> list of messages``,
``encode(msg) -> bytes``. It never touches a socket or a clock. Bytes that do not form a valid
frame (bad CRC, truncation, garbage) are counted in :attr:`Codec.stats`, never raised. The
parser's buffer is compacted after every ``feed``, so it holds at most one partial frame
(pymavlink's own keeps every byte until a feed happens to end on a frame boundary).

With a :class:`Signing` configuration (MAVLink 2 signing, pymavlink's implementation) every
message it encodes is signed, and every incoming message that is unsigned, wrongly signed or
replayed is rejected and counted (``stats.unsigned``, ``stats.bad_signature``,
``stats.replayed``). The one exception to "no I/O" is signing's timestamp: its state file,
and the wall clock it follows, are read and written by :mod:`vfmav.mavlink.signing`.

The functions below it are the only place where MAVLink's cm, mm, cdeg, deg, ms, us and
1e7-degree integers meet the project's SI units, and where MAVLink's clockwise sensor angles
meet the project's bearings (which are clockwise too: positive to the right).
"""

from __future__ import annotations

import collections
import hashlib
import hmac
import logging
import math
import operator
import struct
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from vfmav.geo import Home, from_ned, to_ned
from vfmav.mavlink import signing as signing_io
from vfmav.sectors import Sector, sector_points

log = logging.getLogger(__name__)

mav = mavlink2
Message = Any  # pymavlink messages are dynamically typed

# MAVLink constants used across the project (names as in the MAVLink spec)
MAV_TYPE_GROUND_ROVER = mavlink2.MAV_TYPE_GROUND_ROVER
MAV_TYPE_ONBOARD_CONTROLLER = mavlink2.MAV_TYPE_ONBOARD_CONTROLLER
MAV_AUTOPILOT_ARDUPILOTMEGA = mavlink2.MAV_AUTOPILOT_ARDUPILOTMEGA
MAV_AUTOPILOT_PX4 = mavlink2.MAV_AUTOPILOT_PX4
MAV_AUTOPILOT_INVALID = mavlink2.MAV_AUTOPILOT_INVALID
MAV_COMP_ID_AUTOPILOT1 = mavlink2.MAV_COMP_ID_AUTOPILOT1
MAV_COMP_ID_ONBOARD_COMPUTER = mavlink2.MAV_COMP_ID_ONBOARD_COMPUTER
MAV_FRAME_LOCAL_NED = mavlink2.MAV_FRAME_LOCAL_NED
MAV_FRAME_BODY_NED = mavlink2.MAV_FRAME_BODY_NED
MAV_FRAME_BODY_FRD = mavlink2.MAV_FRAME_BODY_FRD
MAV_MODE_FLAG_SAFETY_ARMED = mavlink2.MAV_MODE_FLAG_SAFETY_ARMED
MAV_MODE_FLAG_CUSTOM_MODE_ENABLED = mavlink2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED

TYPE_MASK_VELOCITY_YAW_RATE = 0x05C7
"""1479: use vx, vy, vz and yaw_rate; ignore position, acceleration and yaw."""
TYPE_MASK_POSITION_IGNORE = 0b111
TYPE_MASK_VELOCITY_IGNORE = 0b111000
TYPE_MASK_ACCEL_IGNORE = 0b111000000
TYPE_MASK_YAW_IGNORE = 1024
TYPE_MASK_YAW_RATE_IGNORE = 2048
UINT16_MAX = 65535
CRC_LEN = 2
MAX_FRAME_LEN = mavlink2.HEADER_LEN_V2 + 255 + CRC_LEN + mavlink2.MAVLINK_SIGNATURE_BLOCK_LEN
"""The longest MAVLink 2 frame (280 bytes)."""


def frame_len(payload_len: int, signed: bool = False, version: int = 2) -> int:
    """The wire size of a frame around a payload of ``payload_len`` bytes."""
    if version == 1:
        return int(mavlink2.HEADER_LEN_V1) + payload_len + CRC_LEN
    sig = int(mavlink2.MAVLINK_SIGNATURE_BLOCK_LEN) if signed else 0
    return int(mavlink2.HEADER_LEN_V2) + payload_len + CRC_LEN + sig


def frame_len_at(data: bytes, i: int) -> int | None:
    """The size of the frame that starts at ``data[i]`` (from its header; nothing checked
    beyond it), or None when no frame header starts there."""
    if data[i] == mavlink2.PROTOCOL_MARKER_V2 and i + 3 <= len(data):
        return frame_len(data[i + 1], bool(data[i + 2] & mavlink2.MAVLINK_IFLAG_SIGNED))
    if data[i] == mavlink2.PROTOCOL_MARKER_V1 and i + 2 <= len(data):
        return frame_len(data[i + 1], version=1)
    return None


REJECTED = {
    "unsigned": "an unsigned",
    "bad_signature": "a wrongly signed",
    "replayed": "a replayed (or too old)",
}


@dataclass
class CodecStats:
    messages: int = 0
    bad_frames: int = 0
    """Every frame not delivered, the signing rejections below included."""
    bytes_in: int = 0
    bytes_out: int = 0
    by_reason: dict[str, int] = field(default_factory=dict)
    unsigned: int = 0
    """With signing on: frames without a signature (MAVLink 1 frames included)."""
    bad_signature: int = 0
    """With signing on: frames whose signature does not match the key."""
    replayed: int = 0
    """With signing on: correctly signed frames whose timestamp is not newer than the last
    one of their stream (link id, system, component), or a new stream over a minute old."""

    @property
    def rejected_signing(self) -> int:
        return self.unsigned + self.bad_signature + self.replayed


@dataclass(frozen=True, eq=False)
class Signing:
    """MAVLink 2 signing configuration: the 32-byte key, the link id put in outgoing
    signatures, and the file that keeps signing timestamps monotonic across restarts.

    Every :class:`Codec` built with the same ``Signing`` object (the encoder and each
    per-peer parser of one process) shares one signing state: the outgoing timestamp and
    the last timestamp of every incoming stream (so a frame captured on one link cannot be
    replayed on another). Build one with :meth:`from_key_file`.
    """

    key: bytes
    link_id: int = 0
    timestamp_file: Path | None = None
    _session: list[signing_io.Session] = field(
        default_factory=list, init=False, repr=False, compare=False
    )

    def __post_init__(self) -> None:
        if len(self.key) != signing_io.KEY_LEN:
            raise ValueError(f"a signing key is {signing_io.KEY_LEN} bytes, not {len(self.key)}")
        if not 0 <= self.link_id <= 255:
            raise ValueError(f"signing link id {self.link_id}: must be 0..255")

    @classmethod
    def from_key_file(cls, path: str | Path, link_id: int = 0) -> Signing:
        """The key from a key file (:func:`vfmav.mavlink.signing.read_key_file`), its
        timestamps kept in ``KEYFILE.timestamp``; :class:`~vfmav.mavlink.signing.KeyFileError`
        if the file cannot be used."""
        key, how = signing_io.read_key_file(path)
        log.info("MAVLink 2 signing on: key from %s (%s)", path, how)
        return cls(key, link_id, signing_io.timestamp_path(path))

    @property
    def session(self) -> signing_io.Session:
        """The shared signing state (made on first use: it reads the timestamp file)."""
        if not self._session:
            self._session.append(signing_io.Session(self.key, self.link_id, self.timestamp_file))
        return self._session[0]


class _MAVLink(mavlink2.MAVLink):  # type: ignore[misc]  # pymavlink is untyped
    """pymavlink's MAVLink, with its ``check_signature`` reordered: the signature is
    verified *before* the stream's timestamp is recorded. pymavlink records first, so one
    forged frame (wrong signature, a far-future timestamp, the autopilot's ids) would make
    every genuine frame of that stream look replayed: a denial of service without the key.
    The outcome of each failed check is kept for :class:`Codec`'s counters."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self.signature_rejects: collections.deque[str] = collections.deque()

    def check_signature(self, msgbuf: bytearray, src_system: int, src_component: int) -> bool:
        st = self.signing
        digest = hashlib.sha256(st.secret_key + bytes(msgbuf[:-6])).digest()[:6]
        if not hmac.compare_digest(digest, bytes(msgbuf[-6:])):
            self.signature_rejects.append("bad_signature")
            return False
        link_id = msgbuf[-13]
        low, high = struct.unpack("<IH", msgbuf[-12:-6])
        timestamp = low + (high << 32)
        stream = (link_id, src_system, src_component)
        last = st.stream_timestamps.get(stream)
        if (last is not None and timestamp <= last) or (
            last is None and timestamp + signing_io.NEW_STREAM_WINDOW < st.timestamp
        ):
            self.signature_rejects.append("replayed")
            return False
        st.stream_timestamps[stream] = timestamp
        st.timestamp = max(st.timestamp, timestamp)
        return True


@dataclass(frozen=True, slots=True)
class _Plain:
    """A message of fixed-size scalar fields only (no array, no string): how it is laid out
    on the wire, from pymavlink's generated class."""

    cls: Any
    unpack: Any  # struct.Struct.unpack of the whole (zero-extended) payload
    pack: Any  # struct.Struct.pack
    size: int
    extra: bytes  # the CRC extra byte
    orders: tuple[int, ...] | None  # wire position of each constructor argument (None: same)
    values: Callable[[Any], tuple[Any, ...]]  # a message's field values in wire order


def _values_of(names: tuple[str, ...]) -> Callable[[Any], tuple[Any, ...]]:
    """A message's values of ``names``, as a tuple (one attrgetter call)."""
    get = operator.attrgetter(*names)
    if len(names) > 1:
        return get

    def one(msg: Any) -> tuple[Any, ...]:
        return (get(msg),)

    return one


def _plain_messages() -> dict[int, _Plain]:
    out = {}
    for msg_id, cls in mavlink2.mavlink_map.items():
        fmt = cls.unpacker.format
        if sum(cls.lengths) != len(cls.lengths) or "s" in fmt or "c" in fmt:
            continue
        orders = tuple(cls.orders)
        out[msg_id] = _Plain(
            cls,
            cls.unpacker.unpack,
            cls.unpacker.pack,
            cls.unpacker.size,
            bytes((cls.crc_extra,)),
            None if orders == tuple(range(len(orders))) else orders,
            _values_of(tuple(cls.ordered_fieldnames)),
        )
    return out


PLAIN = _plain_messages()
"""Every message of the dialect made of scalar fields only (HEARTBEAT, ATTITUDE,
LOCAL_POSITION_NED, GLOBAL_POSITION_INT, SET_POSITION_TARGET_LOCAL_NED, COMMAND_LONG, ...):
what :class:`Codec` reads and writes itself on an unsigned link (see :meth:`Codec.feed`)."""
_HEADER_V2 = struct.Struct("<BBBBBBBHB")


def x25_crc(data: bytes, crc: int | None = 0xFFFF) -> int:
    """MAVLink's X.25 CRC of ``data`` continued from ``crc``, by pymavlink's pure-Python
    class: what :data:`_crc16` is when fastcrc is not installed."""
    x = mavlink2.x25crc()
    x.crc = 0xFFFF if crc is None else crc
    x.accumulate(data)
    return int(x.crc)


try:  # pymavlink's own fast CRC (fastcrc is a dependency of pymavlink >= 2.4.41)
    from fastcrc.crc16 import mcrf4xx as _crc16
except ImportError:  # an older pymavlink: the same function in pure Python
    _crc16 = x25_crc  # type: ignore[assignment]  # the same function, typed apart


class Codec:
    """Bytes in, messages out; messages in, bytes out. One instance per local identity.

    On an unsigned link a whole MAVLink 2 frame of a :data:`PLAIN` message is framed, checked
    (CRC with its extra byte) and unpacked here, into the same pymavlink message object
    pymavlink's parser would give, and such messages are packed here too: the same bytes
    pymavlink writes, with a fraction of the work. Every other whole frame goes to pymavlink's
    parser, and so does every byte of a feed from the first unusual one (garbage, a MAVLink 1
    frame, a signed one, a bad CRC), which counts what it rejects as before; the start of a
    frame cut off at the end of a feed is kept for the next (tests/test_codec_fast.py holds
    both ways to pymavlink's)."""

    def __init__(self, system_id: int, component_id: int, signing: Signing | None = None) -> None:
        self.mav = _MAVLink(None, srcSystem=system_id, srcComponent=component_id)
        self.mav.robust_parsing = True
        self.stats = CodecStats()
        self.signing = signing
        self._session = signing.session if signing is not None else None
        if self._session is not None:
            self.mav.signing = self._session.state
        self._tail = b""
        """The start of a plain frame cut off at the end of the last bytes fed."""

    @property
    def system_id(self) -> int:
        return int(self.mav.srcSystem)

    @property
    def component_id(self) -> int:
        return int(self.mav.srcComponent)

    def feed(self, data: bytes) -> list[Message]:
        """Parse bytes; return complete valid messages (bad frames are counted, not raised)."""
        self.stats.bytes_in += len(data)
        mav = self.mav
        if self._session is not None or mav.buf_len():  # signing, or pymavlink holds a part
            return self._parse(data)
        if type(data) is not bytes:  # a bytearray or memoryview: the frames keep copies
            data = bytes(data)
        if self._tail:
            data, self._tail = self._tail + data, b""
        out: list[Message] = []
        i, n = 0, len(data)
        while i + 12 <= n and data[i] == 0xFD and not data[i + 2]:  # v2, unsigned
            end = i + 12 + data[i + 1]
            if end > n:
                break
            msg_id = data[i + 7] | data[i + 8] << 8 | data[i + 9] << 16
            plain = PLAIN.get(msg_id)
            if plain is None:  # a whole frame pymavlink reads (arrays, strings)
                out.extend(self._parse(data[i:end]))
                i = end
                continue
            frame = data[i:end]
            crc = _crc16(plain.extra, _crc16(frame[1:-2], 0xFFFF))
            if crc != frame[-2] | frame[-1] << 8:
                break  # pymavlink's parser counts it and finds the next frame
            payload = frame[10:-2]
            if len(payload) < plain.size:  # MAVLink 2 trims trailing zeros
                payload += bytes(plain.size - len(payload))
            t = plain.unpack(payload[: plain.size])
            m = plain.cls(*t) if plain.orders is None else plain.cls(*[t[k] for k in plain.orders])
            m._msgbuf = bytearray(frame)
            m._payload = frame[6:-2]  # as pymavlink's decode has it (from the component id)
            m._crc = crc
            m._header = mavlink2.MAVLink_header(
                msg_id, 0, frame[3], frame[1], frame[4], frame[5], frame[6]
            )
            out.append(m)
            self.stats.messages += 1
            i = end
        if i < n:
            rest = data[i:] if i else data
            unsigned_v2 = rest[0] == 0xFD and (len(rest) < 3 or not rest[2])
            if unsigned_v2 and len(rest) < (12 + rest[1] if len(rest) > 1 else 12):
                self._tail = bytes(rest)  # cut off: the rest of it comes with the next bytes
                return out
            out.extend(self._parse(rest))
        return out

    def _parse(self, data: bytes) -> list[Message]:
        """pymavlink's parser (robust: bad frames are counted and skipped)."""
        try:
            msgs = self.mav.parse_buffer(data) or []
        except (mavlink2.MAVError, ValueError, IndexError, TypeError, OverflowError) as exc:
            self._bad(type(exc).__name__)
            self.mav.buf = bytearray()
            self.mav.buf_index = 0
            self.mav.expected_length = mavlink2.HEADER_LEN_V1 + 2
            self.mav.signature_rejects.clear()
            return []
        mav = self.mav
        if mav.buf_index:  # keep only the partial frame, never what was consumed
            del mav.buf[: mav.buf_index]
            mav.buf_index = 0
        out = []
        for m in msgs:
            kind = m.get_type()
            if kind == "BAD_DATA":
                reason = _reason(str(getattr(m, "reason", "")))
                if reason == "signature":
                    reason = self._signature_reason(m)
                self._bad(reason)
                continue
            if kind.startswith("UNKNOWN"):  # an id this dialect does not know: unverifiable
                self._bad("unknown_id")
                continue
            out.append(m)
        mav.signature_rejects.clear()
        self.stats.messages += len(out)
        return out

    def _bad(self, reason: str) -> None:
        self.stats.bad_frames += 1
        self.stats.by_reason[reason] = self.stats.by_reason.get(reason, 0) + 1

    def _signature_reason(self, bad: Message) -> str:
        """unsigned | bad_signature | replayed, for a frame signing rejected."""
        data = bytes(bad.data)
        signed = (
            len(data) > 2
            and data[0] == mavlink2.PROTOCOL_MARKER_V2
            and data[2] & mavlink2.MAVLINK_IFLAG_SIGNED
        )
        if not signed:
            reason = "unsigned"
            self.stats.unsigned += 1
        else:
            rejects = self.mav.signature_rejects
            reason = rejects.popleft() if rejects else "bad_signature"
            if reason == "replayed":
                self.stats.replayed += 1
            else:
                self.stats.bad_signature += 1
        n = self.stats.rejected_signing
        if n in (1, 10, 100) or n % 1000 == 0:
            src, msg_id = _frame_source(data)
            log.warning(
                "rejected %s frame (message id %s from %s): signing is on; %d rejected so far",
                REJECTED[reason],
                msg_id,
                src,
                n,
            )
        return reason

    def encode(self, msg: Message) -> bytes:
        """Pack a message with this codec's identity and sequence number (signed, with
        :class:`Signing`)."""
        if self._session is not None:
            self._session.before_sign()
            buf: bytes = msg.pack(self.mav)
        else:
            plain = PLAIN.get(msg.get_msgId())
            buf = msg.pack(self.mav) if plain is None else self._pack(msg, plain)
        self.mav.seq = (self.mav.seq + 1) % 256
        self.mav.total_packets_sent += 1
        self.stats.bytes_out += len(buf)
        return buf

    def _pack(self, msg: Message, plain: _Plain) -> bytes:
        """As pymavlink's ``pack`` writes an unsigned MAVLink 2 frame (trailing zeros of the
        payload trimmed, one byte kept)."""
        mav = self.mav
        payload = plain.pack(*plain.values(msg))
        payload = payload.rstrip(b"\x00") or b"\x00"
        msg_id = msg.get_msgId()
        head = _HEADER_V2.pack(
            0xFD, len(payload), 0, 0, mav.seq, mav.srcSystem, mav.srcComponent,
            msg_id & 0xFFFF, msg_id >> 16,
        )  # fmt: skip
        body = head + payload
        crc = _crc16(plain.extra, _crc16(body[1:], 0xFFFF))
        buf = body + crc.to_bytes(2, "little")
        msg._header = mavlink2.MAVLink_header(
            msg_id, 0, 0, len(payload), mav.seq, mav.srcSystem, mav.srcComponent
        )
        msg._payload = payload
        msg._crc = crc
        msg._msgbuf = bytearray(buf)
        return buf


def _frame_source(data: bytes) -> tuple[str, str]:
    """("system/component", message id) from a raw frame's header, as far as it goes."""
    if len(data) >= 10 and data[0] == mavlink2.PROTOCOL_MARKER_V2:
        return f"{data[5]}/{data[6]}", str(data[7] | data[8] << 8 | data[9] << 16)
    if len(data) >= 6 and data[0] == mavlink2.PROTOCOL_MARKER_V1:
        return f"{data[3]}/{data[4]}", str(data[5])
    return "?", "?"


def _reason(text: str) -> str:
    low = text.lower()
    for key, name in (
        ("crc", "crc"),
        ("prefix", "prefix"),
        ("incompat", "flags"),
        ("sign", "signature"),
    ):
        if key in low:
            return name
    return "other"


# -- SI <-> wire ---------------------------------------------------------------------------
def ms_to_s(time_boot_ms: int) -> float:
    return time_boot_ms / 1000.0


def s_to_ms(t_s: float) -> int:
    return round(t_s * 1000.0) & 0xFFFFFFFF


def wrap_2pi_cdeg(angle_rad: float) -> int:
    """Heading in centidegrees 0..35999 (GLOBAL_POSITION_INT.hdg, GPS_RAW_INT.cog)."""
    return round(math.degrees(angle_rad) * 100.0) % 36000


def cdeg_to_rad(cdeg: int) -> float:
    return math.radians(cdeg / 100.0)


def deg_e7(deg: float) -> int:
    return round(deg * 1e7)


def e7_to_deg(value: int) -> float:
    return value / 1e7


def m_to_cm_u16(distance_m: float) -> int:
    return max(0, min(UINT16_MAX - 1, round(distance_m * 100.0)))


def cm_to_m(cm: int) -> float:
    return cm / 100.0


def global_to_local(home: Home, lat_e7: int, lon_e7: int) -> tuple[float, float]:
    return to_ned(home, e7_to_deg(lat_e7), e7_to_deg(lon_e7))


def local_to_global(home: Home, north_m: float, east_m: float) -> tuple[int, int]:
    lat, lon = from_ned(home, north_m, east_m)
    return deg_e7(lat), deg_e7(lon)


def sensor_orientation_bearing_rad(orientation: int) -> float | None:
    """MAV_SENSOR_ORIENTATION 0-7 = yaw 0, 45, ... 315 deg clockwise from the nose; others
    (up, down, pitched) are not horizontal and give None."""
    if 0 <= orientation <= 7:
        a = math.radians(45.0 * orientation)
        return a - 2.0 * math.pi if a > math.pi else a
    return None


def obstacle_distance_points(msg: Message) -> list[tuple[float, float]]:
    """OBSTACLE_DISTANCE -> (range_m, bearing_rad) for every bin with a valid reading.

    Bin i is at ``angle_offset + i * increment`` degrees clockwise from the nose (body frame;
    ``increment_f`` wins when non-zero; a negative one steps counter-clockwise, as ArduPilot
    reads it). 0, readings outside [min, max] (max+1 = nothing
    seen) and UINT16_MAX (unknown) are not points; a non-finite increment or offset gives
    none. Only MAV_FRAME_BODY_FRD (and the legacy 0, which ArduPilot also reads as
    body-relative) are accepted; a north-aligned frame raises ValueError.
    """
    frame = int(msg.frame)
    if frame not in (MAV_FRAME_BODY_FRD, 0):
        raise ValueError(f"OBSTACLE_DISTANCE frame {frame} is not body-relative")
    inc = float(msg.increment_f) if msg.increment_f else float(msg.increment)
    offset = float(msg.angle_offset)
    if not (inc != 0.0 and math.isfinite(inc) and math.isfinite(offset)):
        return []  # no step, NaN or infinite angles: no bearing can be trusted
    lo, hi = int(msg.min_distance), int(msg.max_distance)
    out = []
    for i, d in enumerate(msg.distances):
        if d == UINT16_MAX or d == 0 or d < lo or d > hi:
            continue
        ang = math.radians(offset + i * inc)
        ang = (ang + math.pi) % (2.0 * math.pi) - math.pi
        out.append((d / 100.0, ang))
    return out


SECTOR_FOV_RAD = math.radians(45.0)
"""The field of view of a sensor that gives none (horizontal_fov 0): its orientation's
45-degree sector, as ArduPilot's proximity sectors are."""
NOTHING_SEEN_MARGIN_CM = 10
"""A reading within this of max_distance is "nothing seen": ArduPilot sends a sector
without a reading at max_distance (20000 cm) and 19990 cm when its search finds nothing."""


def distance_sensor_sector(msg: Message) -> Sector | None:
    """DISTANCE_SENSOR -> the sector it reads (:class:`vfmav.sectors.Sector`): its orientation's
    bearing and half its field of view (45 degrees when none is given), the range, and how far
    it is known free. A reading at or within 10 cm of max_distance is "nothing seen" (free to
    max_distance); one below min_distance, or 0, says nothing (range inf, free 0). None when the
    sensor is not horizontal (it says nothing about the ground plane)."""
    bearing = sensor_orientation_bearing_rad(int(msg.orientation))
    if bearing is None:
        return None
    d, lo, hi = int(msg.current_distance), int(msg.min_distance), int(msg.max_distance)
    fov = float(getattr(msg, "horizontal_fov", 0.0) or 0.0)
    if not (math.isfinite(fov) and fov > 0.0):
        fov = SECTOR_FOV_RAD
    half = min(fov, math.pi) / 2.0
    if d == 0 or d < lo:
        return Sector(bearing, half, math.inf, 0.0)
    if d >= hi - NOTHING_SEEN_MARGIN_CM:
        return Sector(bearing, half, math.inf, hi / 100.0)
    return Sector(bearing, half, d / 100.0, hi / 100.0)


def distance_sensor_points(msg: Message) -> list[tuple[float, float]] | None:
    """DISTANCE_SENSOR -> points (range_m, bearing_rad) across its field of view; [] when the
    sensor sees nothing in its sector (:func:`distance_sensor_sector`: it clears what that
    sector saw before), None when the sensor is not horizontal."""
    s = distance_sensor_sector(msg)
    return None if s is None else sector_points(s)


STATUSTEXT_CHARS = 50
"""What one STATUSTEXT carries; a longer text goes in chunks (MAVLink 2: ``id`` and
``chunk_seq``; the last chunk shorter than this, an empty one if the text fills them all)."""
SEVERITY_OF_LEVEL = ((logging.CRITICAL, 2), (logging.ERROR, 3), (logging.WARNING, 4))
"""logging level -> MAV_SEVERITY (CRITICAL, ERROR, WARNING); below WARNING it is INFO (6)."""


def severity(level: int) -> int:
    """The MAV_SEVERITY of a logging level."""
    return next((sev for lvl, sev in SEVERITY_OF_LEVEL if level >= lvl), 6)


def statustexts(codec: Codec, level: int, text: str, text_id: int) -> list[Message]:
    """``text`` as STATUSTEXT messages of the severity of ``level``: one if it fits, else
    chunks with ``text_id`` (1-65535) and their sequence numbers."""
    raw = text.encode("utf-8", errors="replace")
    sev = severity(level)
    if len(raw) <= STATUSTEXT_CHARS:
        return [codec.mav.statustext_encode(sev, raw, 0, 0)]
    chunks = [raw[i : i + STATUSTEXT_CHARS] for i in range(0, len(raw), STATUSTEXT_CHARS)]
    if len(chunks[-1]) == STATUSTEXT_CHARS:
        chunks.append(b"")
    return [codec.mav.statustext_encode(sev, c, text_id, n) for n, c in enumerate(chunks[:256])]


def _setpoint_body(
    codec: Codec,
    time_boot_ms: int,
    target: tuple[int, int],
    type_mask: int,
    vx_m_s: float,
    vy_m_s: float,
    yaw_rate_rad_s: float,
) -> Message:
    """SET_POSITION_TARGET_LOCAL_NED in MAV_FRAME_BODY_NED: a body velocity (vz = 0) and a
    yaw rate; position, acceleration and yaw zero (the mask says what is read)."""
    zero = 0.0
    return codec.mav.set_position_target_local_ned_encode(
        time_boot_ms,
        *target,
        MAV_FRAME_BODY_NED,
        type_mask,
        *(zero, zero, zero),
        vx_m_s,
        vy_m_s,
        zero,
        *(zero, zero, zero),
        zero,
        yaw_rate_rad_s,
    )


def setpoint_body_velocity(
    codec: Codec,
    time_boot_ms: int,
    target_system: int,
    target_component: int,
    speed_m_s: float,
    yaw_rate_rad_s: float,
) -> Message:
    """SET_POSITION_TARGET_LOCAL_NED in MAV_FRAME_BODY_NED, type_mask 1479: vx = forward
    speed, vy = vz = 0, yaw_rate (rad/s, positive = right)."""
    return _setpoint_body(
        codec,
        time_boot_ms,
        (target_system, target_component),
        TYPE_MASK_VELOCITY_YAW_RATE,
        speed_m_s,
        0.0,
        yaw_rate_rad_s,
    )


TYPE_MASK_VELOCITY_ONLY = (
    TYPE_MASK_POSITION_IGNORE | TYPE_MASK_ACCEL_IGNORE | TYPE_MASK_YAW_IGNORE
) | TYPE_MASK_YAW_RATE_IGNORE
"""3527: use vx, vy, vz only (PX4 drops the whole velocity if any of its ignore bits is set)."""


def setpoint_body_bearing(
    codec: Codec,
    time_boot_ms: int,
    target_system: int,
    target_component: int,
    speed_m_s: float,
    bearing_rad: float,
) -> Message:
    """SET_POSITION_TARGET_LOCAL_NED in MAV_FRAME_BODY_NED, type_mask 3527: a velocity of
    ``speed_m_s`` pointing ``bearing_rad`` from the nose (positive = right), vz = 0, yaw and
    yaw rate ignored (the bearing form of :mod:`vfmav.mavlink.autopilot`)."""
    return _setpoint_body(
        codec,
        time_boot_ms,
        (target_system, target_component),
        TYPE_MASK_VELOCITY_ONLY,
        speed_m_s * math.cos(bearing_rad),
        speed_m_s * math.sin(bearing_rad),
        0.0,
    )


def param_id(raw: Any) -> str:
    """A PARAM_* message's param_id as text (NUL padding stripped)."""
    if isinstance(raw, bytes | bytearray):
        raw = bytes(raw).decode("ascii", "replace")
    return str(raw).split("\x00", 1)[0].strip()


_INT_PARAM_TYPES = {
    mavlink2.MAV_PARAM_TYPE_UINT8: "B",
    mavlink2.MAV_PARAM_TYPE_INT8: "b",
    mavlink2.MAV_PARAM_TYPE_UINT16: "H",
    mavlink2.MAV_PARAM_TYPE_INT16: "h",
    mavlink2.MAV_PARAM_TYPE_UINT32: "I",
    mavlink2.MAV_PARAM_TYPE_INT32: "i",
}


def param_value(msg: Message, bytewise: bool) -> float:
    """PARAM_VALUE -> the parameter's value. ArduPilot sends integers cast to float; PX4
    sends them byte-wise (the integer's bytes in the float's place), as its
    MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE says."""
    value = float(msg.param_value)
    fmt = _INT_PARAM_TYPES.get(int(msg.param_type))
    if not bytewise or fmt is None:
        return value
    raw = struct.pack("<f", value)
    size = struct.calcsize(fmt)
    return float(struct.unpack("<" + fmt, raw[:size])[0])
