"""Thin asyncio transports for MAVLink connection strings (pymavlink's syntax).

``tcp:HOST:PORT`` (connect, reconnecting), ``tcpin:HOST:PORT`` (listen; every client is a
peer), ``udpin:HOST:PORT`` (bind; answer whoever sent), ``udpout:HOST:PORT`` (send to),
and a serial device ``/dev/ttyAMA0,921600`` (pyserial, read without blocking the loop).
An endpoint carries bytes only: framing and parsing are the codec's, per peer.
Port 0 binds an ephemeral port; :attr:`Endpoint.description` then names the real one.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import os
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

log = logging.getLogger(__name__)

Peer = tuple[str, Any]
"""(endpoint description, address or connection id): who sent, whom to answer."""
OnData = Callable[[bytes, Peer], None]
MAX_UDP_PEERS = 16
RECONNECT_MAX_S = 2.0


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


class SerialEndpoint(Endpoint):
    """A serial port through pyserial, read by the event loop's reader callback."""

    def __init__(self, addr: Address) -> None:
        self.addr = addr
        self.description = f"{addr.device},{addr.baud}"
        self.port: Any = None

    async def open(self, on_data: OnData) -> None:
        try:
            import serial
        except ImportError:
            raise LinkError("serial links need pyserial (pip install pyserial)") from None
        try:
            self.port = serial.Serial(self.addr.device, self.addr.baud, timeout=0, write_timeout=0)
        except (serial.SerialException, OSError) as exc:
            raise LinkError(f"{self.addr.device}: {exc}") from None
        fd = self.port.fileno()
        peer: Peer = (self.description, 0)

        def readable() -> None:
            try:
                data = os.read(fd, 4096)
            except BlockingIOError:
                return
            except OSError as exc:
                log.error("%s: %s", self.description, exc)
                return
            if data:
                on_data(data, peer)

        asyncio.get_running_loop().add_reader(fd, readable)

    def peers(self) -> list[Peer]:
        return [(self.description, 0)]

    def send(self, data: bytes, peer: Peer | None = None) -> None:
        if self.port is not None:
            try:
                self.port.write(data)
            except Exception as exc:  # pyserial raises its own types; a dropped frame is logged
                log.warning("%s: write failed: %s", self.description, exc)

    async def close(self) -> None:
        if self.port is not None:
            asyncio.get_running_loop().remove_reader(self.port.fileno())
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
