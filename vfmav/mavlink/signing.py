"""MAVLink 2 signing: key files, passphrases, and the timestamp state file.

The cryptography is pymavlink's (its ``MAVLinkSigning`` state, ``sign_packet`` and
``decode``); :class:`vfmav.mavlink.codec.Signing` is the configuration. This module holds
the few things around it that touch files or the clock:

* a key file holds either exactly 32 raw bytes (the key itself), or a passphrase, hashed
  as MAVProxy's ``signing setup PASSPHRASE`` does: ``sha256(passphrase.encode("ascii"))``.
  A passphrase is one word of printable ASCII (MAVProxy's command line splits on spaces);
  surrounding whitespace and the final newline are not part of it. (A 32-byte file that
  is such a word and a newline is a passphrase too: ``echo`` adds the newline.)
* signing timestamps (10 us units since 2015-01-01 UTC) must never repeat or go back for a
  stream, even across restarts and on a computer without a real-time clock. The last
  timestamp is kept in ``KEYFILE.timestamp``: on start the timestamps begin at
  max(now, saved + 1); while running the file is kept :data:`RESERVE_UNITS` ahead of the
  timestamps in use (so a crash cannot lose the high-water mark), and the exact value is
  written at exit. All of it is best-effort: a file that cannot be written is one warning,
  never a crash.
"""

from __future__ import annotations

import atexit
import contextlib
import hashlib
import logging
import os
import string
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from pymavlink.dialects.v20 import ardupilotmega as mavlink2

log = logging.getLogger(__name__)

KEY_LEN = 32
EPOCH_2015 = 1420070400  # 2015-01-01T00:00:00Z, MAVLink signing's epoch
UNITS_PER_S = 100_000  # the timestamp counts 10 us
NEW_STREAM_WINDOW = 6000 * 1000  # a new stream may start up to one minute behind us
TIMESTAMP_SUFFIX = ".timestamp"
RESERVE_UNITS = 30 * UNITS_PER_S
"""The state file is kept this far ahead of the timestamps in use (about every 30 s)."""
CLOCK_EVERY_PACKETS = 32
"""Catch the timestamp up with the wall clock every this many signed packets (as MAVProxy's
idle task does every 10 s), so an idle link does not fall behind its receivers."""
RETRY_S = 10.0
_PRINTABLE = set(string.printable) - set(string.whitespace)


class KeyFileError(ValueError):
    """A key file that cannot be used; str() is one line."""


def passphrase_to_key(passphrase: str) -> bytes:
    """The 32-byte key MAVProxy's ``signing setup PASSPHRASE`` derives (sha256)."""
    return hashlib.sha256(passphrase.encode("ascii")).digest()


def _is_passphrase_line(raw: bytes) -> bool:
    """A 32-byte file that is a line of text (one printable-ASCII word, perhaps with spaces
    round it, and a newline) is a passphrase written by ``echo``, not a raw key: a random
    key looks like that with probability below 1e-12."""
    word = raw.strip()
    return raw.endswith(b"\n") and bool(word) and all(chr(b) in _PRINTABLE for b in word)


def read_key_file(path: str | os.PathLike[str]) -> tuple[bytes, str]:
    """(key, how it was read) from a key file; :class:`KeyFileError` if it is unusable."""
    name = os.fspath(path)
    try:
        raw = Path(name).read_bytes()
    except OSError as exc:
        raise KeyFileError(f"{name}: cannot read: {exc.strerror or exc}") from None
    if len(raw) == KEY_LEN and not _is_passphrase_line(raw):
        if raw == bytes(KEY_LEN):
            raise KeyFileError(f"{name}: an all-zero key means no signing in MAVLink")
        return raw, "32 raw bytes"
    if not raw.strip():
        raise KeyFileError(f"{name}: empty (32 raw bytes or a passphrase expected)")
    try:
        text = raw.decode("ascii").strip()
    except UnicodeDecodeError:
        raise KeyFileError(
            f"{name}: not 32 raw bytes ({len(raw)} bytes) and not an ASCII passphrase"
        ) from None
    if not all(c in _PRINTABLE for c in text):
        raise KeyFileError(
            f"{name}: a passphrase is one word of printable ASCII (MAVProxy's `signing setup` "
            "would use only its first word)"
        )
    return passphrase_to_key(text), "sha256 of the passphrase (as MAVProxy's signing setup)"


def timestamp_path(key_path: str | os.PathLike[str]) -> Path:
    return Path(os.fspath(key_path) + TIMESTAMP_SUFFIX)


def now_units(clock: Callable[[], float] = time.time) -> int:
    """Now in MAVLink signing units: 10 us since 2015-01-01 UTC (never negative)."""
    return int((max(clock(), EPOCH_2015) - EPOCH_2015) * UNITS_PER_S)


def read_timestamp(path: Path, quiet: bool = False) -> int | None:
    """The saved timestamp, or None (missing or unusable: a warning, not an error)."""
    try:
        text = path.read_text(encoding="ascii").strip()
        value = int(text)
    except FileNotFoundError:
        return None
    except (OSError, UnicodeDecodeError, ValueError) as exc:
        if not quiet:
            log.warning(
                "signing timestamp file %s unusable (%s): starting from the clock", path, exc
            )
        return None
    return value if 0 <= value < 1 << 48 else None


def write_timestamp(path: Path, value: int, replace_own: int | None = None) -> None:
    """Write ``value`` atomically, never lowering what is there (another process using the
    same key may have reserved more), unless the file still holds ``replace_own``: our
    own earlier reservation, which the exact value may replace. Raises OSError."""
    current = read_timestamp(path, quiet=True)
    if current is not None and current != replace_own:
        value = max(value, current)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        with open(tmp, "w", encoding="ascii") as f:
            f.write(f"{value}\n")
        os.replace(tmp, path)
    finally:
        with contextlib.suppress(OSError):
            tmp.unlink()


class Session:
    """The one pymavlink signing state shared by every codec built from one
    :class:`~vfmav.mavlink.codec.Signing`: the outgoing timestamp (which also follows the
    newest timestamp received, as pymavlink and ArduPilot do) and the per-stream timestamps
    that reject replays, shared between links as ArduPilot shares its signing streams."""

    def __init__(
        self,
        key: bytes,
        link_id: int,
        timestamp_file: Path | None,
        clock: Callable[[], float] = time.time,
    ) -> None:
        self.clock = clock
        self.file = timestamp_file
        st = mavlink2.MAVLinkSigning()
        st.secret_key = key
        st.link_id = link_id
        st.sign_outgoing = True
        st.allow_unsigned_callback = None  # unsigned messages are rejected, every id
        saved = read_timestamp(timestamp_file) if timestamp_file is not None else None
        st.timestamp = max(now_units(clock), saved + 1 if saved is not None else 0)
        self.state: Any = st
        self.reserved = -1  # timestamps below this are covered by the file
        self._written: int | None = None  # our last reservation in the file
        self._packets = 0
        self._failed_at = -float("inf")
        self._warned = False
        if timestamp_file is not None:
            atexit.register(self.save)

    def before_sign(self) -> None:
        """Called before each signed packet: keep up with the clock, and make sure the
        file covers the timestamp about to be used."""
        st = self.state
        self._packets += 1
        if self._packets % CLOCK_EVERY_PACKETS == 0:
            st.timestamp = max(st.timestamp, now_units(self.clock))
        if st.timestamp >= self.reserved:
            self._reserve(st.timestamp + RESERVE_UNITS)

    def _reserve(self, upto: int) -> None:
        if self.file is None:
            self.reserved = upto
            return
        if time.monotonic() - self._failed_at < RETRY_S:
            return
        try:
            write_timestamp(self.file, upto, self._written)
        except OSError as exc:
            self._failed_at = time.monotonic()
            if not self._warned:
                self._warned = True
                log.warning(
                    "cannot save the signing timestamp to %s (%s): after a restart, signed "
                    "timestamps stay monotonic only if the clock does",
                    self.file,
                    exc.strerror or exc,
                )
            return
        self._written = upto
        self.reserved = upto

    def save(self) -> None:
        """Write the exact next timestamp (at exit; best-effort)."""
        if self.file is None:
            return
        value = int(self.state.timestamp)
        try:
            write_timestamp(self.file, value, self._written)
        except OSError:
            return
        self._written = value
        self.reserved = min(self.reserved, value)  # what follows needs a new reservation
