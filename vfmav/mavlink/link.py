"""Thin asyncio transports for MAVLink connection strings (pymavlink's syntax).

``tcp:HOST:PORT`` (connect, reconnecting), ``tcpin:HOST:PORT`` (listen; every client is a
peer), ``udpin:HOST:PORT`` (bind; answer whoever sent), ``udpout:HOST:PORT`` (send to),
and a serial device ``/dev/ttyAMA0,921600`` (pyserial, read and written without blocking
the loop, whole frames or none). An endpoint carries bytes only: parsing is the codec's, per
peer (a serial endpoint finds frame boundaries, only so as to drop frames whole).
Port 0 binds an ephemeral port; :attr:`Endpoint.description` then names the real one.
"""

from __future__ import annotations

import asyncio
import collections
import contextlib
import logging
import math
import os
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from vfmav.mavlink import codec as mc

log = logging.getLogger(__name__)

Peer = tuple[str, Any]
"""(endpoint description, address or connection id): who sent, whom to answer."""
OnData = Callable[[bytes, Peer], None]
MAX_UDP_PEERS = 16
RECONNECT_MAX_S = 2.0
SERIAL_QUEUE_S = 0.25
"""A serial port queues at most this long of the link's capacity (see SERIAL_QUEUE_MIN_FRAMES)."""
SERIAL_QUEUE_MIN_FRAMES = 4
DROP_WARN_S = 5.0
CLOSE_DRAIN_S = 1.0


class LinkError(ValueError):
    """A connection string that cannot be used; str() is one line."""


@dataclass(frozen=True)
class Address:
    kind: str  # tcp | tcpin | udpin | udpout | serial
    host: str
    port: int
    device: str = ""
    baud: int = 0


def parse(conn: str) -> Address:
    """Parse a pymavlink-style connection string."""
    text = conn.strip()
    if text.startswith("/") or text.upper().startswith("COM"):
        device, _, baud = text.partition(",")
        try:
            rate = int(baud) if baud else 57600
        except ValueError:
            raise LinkError(f"{conn!r}: baud rate {baud!r} is not a number") from None
        if rate <= 0:
            raise LinkError(f"{conn!r}: baud rate {rate} must be a positive integer")
        return Address("serial", "", 0, device, rate)
    kind, sep, rest = text.partition(":")
    if not sep or kind not in ("tcp", "tcpin", "udpin", "udpout", "udp"):
        raise LinkError(f"{conn!r}: expected tcp:, tcpin:, udpin:, udpout: or a serial device")
    host, sep, port = rest.rpartition(":")
    if not sep or not host:
        raise LinkError(f"{conn!r}: expected {kind}:HOST:PORT")
    try:
        number = int(port)
    except ValueError:
        raise LinkError(f"{conn!r}: port {port!r} is not a number") from None
    if not 0 <= number <= 65535:
        raise LinkError(f"{conn!r}: port {number} is out of range")
    return Address("udpin" if kind == "udp" else kind, host, number)


class Endpoint:
    """Base: ``open(on_data)``, ``send(data, peer=None)`` (None = every peer), ``close()``."""

    description: str = ""
    capacity_bytes_per_s: float | None = None
    """What the link carries each way, in bytes/s; None: not a constrained link."""

    async def open(self, on_data: OnData) -> None:
        raise NotImplementedError

    def send(self, data: bytes, peer: Peer | None = None) -> None:
        raise NotImplementedError

    def peers(self) -> list[Peer]:
        return []

    async def close(self) -> None:
        raise NotImplementedError


class _Datagram(asyncio.DatagramProtocol):
    def __init__(self, owner: UdpEndpoint) -> None:
        self.owner = owner

    def datagram_received(self, data: bytes, addr: Any) -> None:
        self.owner.received(data, addr)

    def error_received(self, exc: Exception) -> None:  # e.g. ICMP port unreachable
        log.debug("%s: %s", self.owner.description, exc)


class UdpEndpoint(Endpoint):
    """udpin (bind, reply to senders) or udpout (send to a fixed address, hear its replies)."""

    def __init__(self, addr: Address) -> None:
        self.addr = addr
        self.transport: asyncio.DatagramTransport | None = None
        self._peers: dict[Any, None] = {}
        self._on_data: OnData | None = None
        self.description = f"{addr.kind}:{addr.host}:{addr.port}"

    async def open(self, on_data: OnData) -> None:
        loop = asyncio.get_running_loop()
        self._on_data = on_data
        if self.addr.kind == "udpin":
            transport, _ = await loop.create_datagram_endpoint(
                lambda: _Datagram(self), local_addr=(self.addr.host, self.addr.port)
            )
            host, port = transport.get_extra_info("sockname")[:2]
            self.description = f"udpin:{host}:{port}"
        else:
            transport, _ = await loop.create_datagram_endpoint(
                lambda: _Datagram(self), remote_addr=(self.addr.host, self.addr.port)
            )
            self._peers[(self.addr.host, self.addr.port)] = None
        self.transport = transport

    def received(self, data: bytes, addr: Any) -> None:
        if self.addr.kind == "udpin" and addr not in self._peers:
            if len(self._peers) >= MAX_UDP_PEERS:  # bounded: forget the oldest
                self._peers.pop(next(iter(self._peers)))
            self._peers[addr] = None
        if self._on_data is not None:
            self._on_data(data, (self.description, addr))

    def peers(self) -> list[Peer]:
        return [(self.description, a) for a in self._peers]

    def send(self, data: bytes, peer: Peer | None = None) -> None:
        if self.transport is None or self.transport.is_closing():
            return
        if self.addr.kind == "udpout":
            self.transport.sendto(data)
            return
        targets = [peer[1]] if peer is not None else list(self._peers)
        for a in targets:
            self.transport.sendto(data, a)

    async def close(self) -> None:
        if self.transport is not None:
            self.transport.close()
            await asyncio.sleep(0)


class _Stream(asyncio.Protocol):
    """One TCP connection: bytes go straight from ``data_received`` to ``on_data``."""

    def __init__(
        self,
        peer_of: Callable[[_Stream], Peer],
        on_data: OnData,
        on_lost: Callable[[_Stream], None],
    ) -> None:
        self.peer_of, self.on_data, self.on_lost = peer_of, on_data, on_lost
        self.transport: asyncio.Transport | None = None
        self.peer: Peer = ("", 0)
        self.closed = asyncio.get_running_loop().create_future()

    def connection_made(self, transport: asyncio.BaseTransport) -> None:
        assert isinstance(transport, asyncio.Transport)
        self.transport = transport
        self.peer = self.peer_of(self)

    def data_received(self, data: bytes) -> None:
        self.on_data(data, self.peer)

    def connection_lost(self, exc: Exception | None) -> None:
        if exc is not None:
            log.debug("%s: %s", self.peer[0], exc)
        if not self.closed.done():
            self.closed.set_result(None)
        self.on_lost(self)

    def send(self, data: bytes) -> None:
        if self.transport is not None and not self.transport.is_closing():
            self.transport.write(data)

    def close(self) -> None:
        if self.transport is not None:
            self.transport.close()


class TcpServerEndpoint(Endpoint):
    def __init__(self, addr: Address) -> None:
        self.addr = addr
        self.server: asyncio.Server | None = None
        self.clients: dict[int, _Stream] = {}
        self._next = 0
        self.description = f"tcpin:{addr.host}:{addr.port}"

    async def open(self, on_data: OnData) -> None:
        def peer_of(stream: _Stream) -> Peer:
            self._next += 1
            self.clients[self._next] = stream
            assert stream.transport is not None
            log.info(
                "%s: client %s connected",
                self.description,
                stream.transport.get_extra_info("peername"),
            )
            return (self.description, self._next)

        def lost(stream: _Stream) -> None:
            self.clients.pop(stream.peer[1], None)
            log.info("%s: client %s left", self.description, stream.peer[1])

        loop = asyncio.get_running_loop()
        self.server = await loop.create_server(
            lambda: _Stream(peer_of, on_data, lost), self.addr.host, self.addr.port
        )
        host, port = self.server.sockets[0].getsockname()[:2]
        self.description = f"tcpin:{host}:{port}"

    def peers(self) -> list[Peer]:
        return [s.peer for s in self.clients.values()]

    def send(self, data: bytes, peer: Peer | None = None) -> None:
        if peer is not None:
            stream = self.clients.get(peer[1])
            if stream is not None:
                stream.send(data)
            return
        for stream in list(self.clients.values()):
            stream.send(data)

    async def close(self) -> None:
        if self.server is not None:
            self.server.close()
        for stream in list(self.clients.values()):
            stream.close()
        if self.server is not None:
            with contextlib.suppress(Exception):
                await asyncio.wait_for(self.server.wait_closed(), 1.0)


class TcpClientEndpoint(Endpoint):
    """Connects, and reconnects with backoff if the connection drops."""

    def __init__(self, addr: Address) -> None:
        self.addr = addr
        self.description = f"tcp:{addr.host}:{addr.port}"
        self.stream: _Stream | None = None
        self.task: asyncio.Task[None] | None = None

    async def _connect(self, on_data: OnData) -> _Stream:
        loop = asyncio.get_running_loop()
        _, proto = await loop.create_connection(
            lambda: _Stream(lambda _s: (self.description, 0), on_data, lambda _s: None),
            self.addr.host,
            self.addr.port,
        )
        return proto

    async def open(self, on_data: OnData) -> None:
        self.stream = await self._connect(on_data)
        self.task = asyncio.create_task(self._run(on_data))

    async def _run(self, on_data: OnData) -> None:
        delay = 0.1
        while True:
            if self.stream is not None:
                await asyncio.shield(self.stream.closed)  # cancelling us must not cancel it
                self.stream = None
                log.warning("%s: connection lost; reconnecting", self.description)
            await asyncio.sleep(delay)
            try:
                self.stream = await self._connect(on_data)
            except OSError:
                delay = min(delay * 2.0, RECONNECT_MAX_S)
                continue
            delay = 0.1
            log.info("%s: reconnected", self.description)

    def peers(self) -> list[Peer]:
        return [(self.description, 0)] if self.stream is not None else []

    def send(self, data: bytes, peer: Peer | None = None) -> None:
        if self.stream is not None:
            self.stream.send(data)

    async def close(self) -> None:
        if self.task is not None:
            self.task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await self.task
        if self.stream is not None:
            self.stream.close()
            if not self.stream.closed.done():
                with contextlib.suppress(TimeoutError):
                    await asyncio.wait_for(asyncio.shield(self.stream.closed), 1.0)


def _frames(data: bytes) -> list[bytes]:
    """Split bytes into MAVLink frames (v2 or v1, signed or not). From the first byte that
    does not begin a complete frame, the rest is one unit."""
    out = []
    i, end = 0, len(data)
    while i < end:
        size = mc.frame_len_at(data, i)
        if size is None or i + size > end:
            break
        out.append(data[i : i + size])
        i += size
    if i < end:
        out.append(data[i:])
    return out


class SerialEndpoint(Endpoint):
    """A serial port through pyserial, read and written by the event loop without blocking.

    A frame is sent whole or not at all. ``send()`` data is split at MAVLink frame boundaries
    (bytes that are not frames go as one unit); each frame is queued and written as fast as
    the port takes it, a frame begun finished before the next. When a new frame would take
    the queue past :attr:`queue_limit_bytes` (about 0.25 s of the link, at least a few
    frames), the oldest frames still waiting are dropped whole to make room (the newest
    setpoint, a stop among them, is the one that matters), and counted in
    :attr:`frames_dropped`. :meth:`close` waits up to 1 s
    for the queue to drain; what is still queued then counts as dropped.

    A port that hangs up (end of file, an I/O error: a USB autopilot rebooting or unplugged)
    is closed and opened again with backoff, as a TCP client reconnects; until then what is
    sent counts as dropped.
    """

    def __init__(self, addr: Address) -> None:
        self.addr = addr
        self.description = f"{addr.device},{addr.baud}"
        self.port: Any = None
        self.frames_sent = 0
        """Frames written whole."""
        self.frames_dropped = 0
        """Frames not sent: the queue was full, the port failed, or it closed first."""
        self.bytes_sent = 0
        self.queue_limit_bytes = max(
            int(self.capacity_bytes_per_s * SERIAL_QUEUE_S),
            SERIAL_QUEUE_MIN_FRAMES * mc.MAX_FRAME_LEN,
        )
        self._queue: collections.deque[bytes] = collections.deque()
        self._queued = 0  # bytes queued and not yet written
        self._head_done = 0  # bytes of the queue's first frame already written
        self._fd = -1
        self._loop: asyncio.AbstractEventLoop | None = None
        self._writing = False  # a writer callback waits for the port
        self._warned_at = -math.inf
        self._dropped_warned = 0
        self._on_data: OnData | None = None
        self._reopen: asyncio.Task[None] | None = None
        self._closed = False

    @property
    def capacity_bytes_per_s(self) -> float:  # type: ignore[override]  # read-only: the baud
        """What the port carries each way: 8N1 puts ten bits on the wire per byte."""
        return self.addr.baud / 10.0

    @property
    def queued_bytes(self) -> int:
        """Bytes waiting for the port (the unwritten end of a frame begun included)."""
        return self._queued

    def _open_port(self) -> None:
        try:
            import serial
        except ImportError:
            raise LinkError("serial links need pyserial (pip install pyserial)") from None
        try:
            self.port = serial.Serial(self.addr.device, self.addr.baud, timeout=0, write_timeout=0)
            fd = self.port.fileno()
            os.set_blocking(fd, False)
        except (serial.SerialException, OSError) as exc:
            raise LinkError(f"{self.addr.device}: {exc}") from None
        self._fd = fd

    async def open(self, on_data: OnData) -> None:
        self._open_port()
        self._on_data = on_data
        self._loop = asyncio.get_running_loop()
        self._loop.add_reader(self._fd, self._readable)

    def _readable(self) -> None:
        try:
            data = os.read(self._fd, 4096)
        except BlockingIOError:
            return
        except OSError as exc:  # the device is gone (unplugged, rebooting)
            self._lost(str(exc))
            return
        if not data:  # end of file: the line hung up
            self._lost("hung up")
            return
        assert self._on_data is not None
        self._on_data(data, (self.description, 0))

    def _lost(self, why: str) -> None:
        """The port failed: close it, and open it again with backoff until it comes back."""
        if self._fd < 0 or self._closed:
            return
        log.error("%s: %s: the port is lost; opening it again", self.description, why)
        self._detach()
        with contextlib.suppress(Exception):
            self.port.close()
        assert self._loop is not None
        self._reopen = self._loop.create_task(self._reopen_port())

    async def _reopen_port(self) -> None:
        delay = 0.1
        while not self._closed:
            await asyncio.sleep(delay)
            try:
                self._open_port()
            except LinkError:
                delay = min(delay * 2.0, RECONNECT_MAX_S)
                continue
            assert self._loop is not None
            self._loop.add_reader(self._fd, self._readable)
            log.info("%s: the port is open again", self.description)
            return

    def _detach(self) -> None:
        """Stop reading and writing the port; what is queued counts as dropped."""
        if self._loop is not None and self._fd >= 0:
            self._loop.remove_reader(self._fd)
            self._wait_writable(False)
        lost = len(self._queue)
        self._queue.clear()
        self._queued = self._head_done = 0
        self._fd = -1
        if lost:
            self._dropped(lost, "the port failed")

    def peers(self) -> list[Peer]:
        return [(self.description, 0)]

    def send(self, data: bytes, peer: Peer | None = None) -> None:
        if self._fd < 0:
            if not self._closed and self.port is not None:  # lost: until it is open again
                self._dropped(len(_frames(bytes(data))), "the port is lost")
            return
        queue = self._queue
        for frame in _frames(bytes(data)):
            # full: the oldest waiting frames go first (a setpoint is worth less the older it
            # is, and a stop must not be the one lost); a frame being written stays
            keep = 1 if self._head_done else 0
            lost = 0
            while self._queued + len(frame) > self.queue_limit_bytes and len(queue) > keep:
                old = queue[keep]
                del queue[keep]
                self._queued -= len(old)
                lost += 1
            if lost:
                self._dropped(lost, "queue full: the oldest")
            if self._queued + len(frame) > self.queue_limit_bytes:
                self._dropped(1, "queue full")
                continue
            queue.append(frame)
            self._queued += len(frame)
            if not self._writing:
                self._write()

    def _write(self) -> None:
        """Write queued frames until the port pushes back; then wait until it is writable."""
        queue = self._queue
        while queue:
            head = queue[0]
            try:
                n = os.write(self._fd, memoryview(head)[self._head_done :])
            except BlockingIOError:
                n = 0
            except OSError as exc:
                self._lost(f"write failed: {exc}")
                return
            self.bytes_sent += n
            self._queued -= n
            self._head_done += n
            if self._head_done < len(head):
                self._wait_writable(True)
                return
            queue.popleft()
            self._head_done = 0
            self.frames_sent += 1
        self._wait_writable(False)

    def _wait_writable(self, on: bool) -> None:
        if on == self._writing or self._loop is None:
            return
        if on:
            self._loop.add_writer(self._fd, self._write)
        else:
            self._loop.remove_writer(self._fd)
        self._writing = on

    def _dropped(self, count: int, why: str) -> None:
        self.frames_dropped += count
        now = time.monotonic()
        if now - self._warned_at >= DROP_WARN_S:
            log.warning(
                "%s: %d whole frame(s) dropped (%s; the port carries %.0f B/s); %d in all",
                self.description,
                self.frames_dropped - self._dropped_warned,
                why,
                self.capacity_bytes_per_s,
                self.frames_dropped,
            )
            self._warned_at = now
            self._dropped_warned = self.frames_dropped

    async def close(self) -> None:
        if self.port is None or self._closed:
            return
        self._closed = True
        if self._reopen is not None:
            self._reopen.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await self._reopen
        deadline = time.monotonic() + CLOSE_DRAIN_S
        while self._writing and time.monotonic() < deadline:
            await asyncio.sleep(0.01)
        if self._queue:
            self.frames_dropped += len(self._queue)
            log.warning("%s: closed with %d frame(s) unsent", self.description, len(self._queue))
            self._queue.clear()
        self._detach()
        self.port.close()


def endpoint(conn: str) -> Endpoint:
    addr = parse(conn)
    if addr.kind in ("udpin", "udpout"):
        return UdpEndpoint(addr)
    if addr.kind == "tcpin":
        return TcpServerEndpoint(addr)
    if addr.kind == "tcp":
        return TcpClientEndpoint(addr)
    return SerialEndpoint(addr)
