"""The SITL's I/O: endpoints, routing between them, pacing, lockstep.

Real time by default (``speedup`` scales it). With ``lockstep``, simulated time stands still
at 0 until the vehicle is first armed in GUIDED (telemetry keeps coming, on wall-clock
rates; the PX4 personality runs in real time until armed in OFFBOARD, whose setpoint-stream
rule is on simulated time); from then on, while it is armed in GUIDED, each pose frame
(LOCAL_POSITION_NED)
waits up to ``lockstep_timeout_s`` of wall time for a setpoint before physics goes on, so a
closed loop runs as fast as both sides compute and gives the same result every run.
Messages that arrive on one link and are not addressed to this vehicle alone are forwarded to
the other links, as an autopilot routes.
"""

from __future__ import annotations

import asyncio
import logging
from dataclasses import dataclass
from typing import Any

from sitl.autopilot import Autopilot
from sitl.faults import FaultyChannel, LinkFaults
from vfmav.mavlink import codec as mc
from vfmav.mavlink.link import Endpoint, Peer

log = logging.getLogger(__name__)
MAX_PARSERS = 64
CATCH_UP_YIELD_STEPS = 50


@dataclass
class Pacing:
    speedup: float = 1.0
    lockstep: bool = False
    lockstep_timeout_s: float = 0.25
    """Below the service's stale-pose limit: a lost pose frame costs the loop one frame."""
    duration_s: float | None = None


def _resolve(fut: asyncio.Future[None]) -> None:
    if not fut.done():
        fut.set_result(None)


class SitlServer:
    def __init__(
        self,
        autopilot: Autopilot,
        endpoints: list[Endpoint],
        pacing: Pacing,
        faults: LinkFaults | None = None,
        seed: int = 0,
    ) -> None:
        self.ap = autopilot
        self.endpoints = endpoints
        self.pacing = pacing
        self.parsers: dict[Peer, mc.Codec] = {}
        self._reply: asyncio.Future[None] | None = None
        self.awaiting_reply = False  # a pose frame went out in GUIDED: its answer is due
        self.ap.on_setpoint = self._replied
        self.ap.hold_start = pacing.lockstep and not self.ap.guided_active
        self.lockstep_misses = 0
        self.stopped = asyncio.Event()
        self.dropped = 0
        self.faults = faults if faults is not None and faults.any else None
        self.down = FaultyChannel(  # to the clients; a spoiled pose is no pose
            faults or LinkFaults(), seed * 2 + 1, lambda meta: (meta[0], None)
        )
        self._last_pose_us = -1  # the newest pose frame that asked for an answer
        self.link_offset_us = 0  # link clock = simulated time + the frozen time before it
        self.up = FaultyChannel(faults or LinkFaults(), seed * 2 + 2)  # from the clients
        self.framers: dict[Peer, mc.Codec] = {}

    # -- input ------------------------------------------------------------------------------
    def _parser(self, peer: Peer, table: dict[Peer, mc.Codec] | None = None) -> mc.Codec:
        table = self.parsers if table is None else table
        parser = table.get(peer)
        if parser is None:
            if len(table) >= MAX_PARSERS:
                table.pop(next(iter(table)))
            # parsers check signatures (sharing the autopilot's signing state); the framers
            # that only split the wire for the fault model leave that to the parsers
            signing = self.ap.codec.signing if table is self.parsers else None
            parser = mc.Codec(0, 0, signing)
            table[peer] = parser
        return parser

    def on_data(self, data: bytes, peer: Peer) -> None:
        if self.faults is None:
            self._receive(data, peer)
            return
        # split the wire into frames, then let the faulty channel decide each one's fate
        framer = self._parser(peer, self.framers)
        before = framer.stats.bad_frames
        for msg in framer.feed(data):
            if msg.get_type() == "SET_POSITION_TARGET_LOCAL_NED":
                self._replied()  # the companion answered; the wire may still lose it
            self.up.push(bytes(msg.get_msgbuf()), peer, self.link_us, msg.get_msgId())
        self.dropped += framer.stats.bad_frames - before
        self.up.release(self.link_us, self._receive_frame)
        self.flush()

    def _receive_frame(self, data: bytes, peer: Any) -> None:
        self._receive(data, peer, flush=False)

    def _receive(self, data: bytes, peer: Peer, flush: bool = True) -> None:
        parser = self._parser(peer)
        before = parser.stats.bad_frames
        for msg in parser.feed(data):
            try:
                self._route(msg, peer)
                self.ap.handle(msg, peer)
            except Exception:  # a message we cannot act on must never stop the vehicle sim
                log.exception("message %s from %s not handled", msg.get_type(), peer)
        self.dropped += parser.stats.bad_frames - before
        if flush:
            self.flush()

    def _route(self, msg: mc.Message, source: Peer) -> None:
        target = getattr(msg, "target_system", 0)
        if target == self.ap.cfg.system_id:
            return
        raw = bytes(msg.get_msgbuf())
        for ep in self.endpoints:
            for peer in ep.peers():
                if peer != source:
                    ep.send(raw, peer)

    def _send(self, data: bytes, peer: Peer | None) -> None:
        for ep in self.endpoints:
            if peer is None:
                ep.send(data)
            elif ep.description == peer[0]:
                ep.send(data, peer)

    def flush(self) -> None:
        """Encode what the autopilot queued and send it (through the faults, if any)."""
        out = self.ap.outbox
        self.ap.outbox = []
        if self.faults is not None:
            for msg, peer in out:
                pose_us = self.ap.t_us if msg.get_type() == "LOCAL_POSITION_NED" else None
                self.down.push(
                    self.ap.codec.encode(msg), (peer, pose_us), self.link_us, msg.get_msgId()
                )
            self.down.release(self.link_us, self._deliver)
            return
        if not out:
            return
        everyone: list[bytes] = []
        direct: dict[Peer, list[bytes]] = {}
        for msg, peer in out:
            data = self.ap.codec.encode(msg)
            if peer is None:
                everyone.append(data)
                if msg.get_type() == "LOCAL_POSITION_NED" and self.ap.guided_active:
                    self.awaiting_reply = True
            else:
                direct.setdefault(peer, []).append(data)
        if everyone:  # one write per destination: fewer syscalls
            self._send(b"".join(everyone), None)
        for peer, chunks in direct.items():
            self._send(b"".join(chunks), peer)

    def _deliver(self, data: bytes, meta: Any) -> None:
        peer, pose_us = meta
        self._send(data, peer)
        # a duplicated or late (reordered) pose is rightly ignored by the companion: only a
        # newer pose frame asks for an answer
        if pose_us is not None and pose_us > self._last_pose_us and self.ap.guided_active:
            self._last_pose_us = pose_us
            self.awaiting_reply = True

    # -- the loop ---------------------------------------------------------------------------
    @property
    def link_us(self) -> int:
        """The faulty link's clock: simulated time, which stands still at 0 before a lockstep
        loop closes; then wall time since boot counts instead."""
        return self.link_offset_us + self.ap.t_us

    def _replied(self) -> None:
        self.awaiting_reply = False
        if self._reply is not None and not self._reply.done():
            self._reply.set_result(None)

    async def _await_reply(self, loop: asyncio.AbstractEventLoop, timeout_s: float) -> None:
        """Wait for the setpoint answering the last pose frame (a bare future and a timer:
        this runs once per frame, so it is kept cheap)."""
        fut: asyncio.Future[None] = loop.create_future()
        self._reply = fut
        timer = loop.call_later(timeout_s, _resolve, fut)
        try:
            await fut
        finally:
            timer.cancel()
            self._reply = None
        if self.awaiting_reply:  # the timer fired
            self.lockstep_misses += 1
            self.awaiting_reply = False

    async def run(self) -> None:
        loop = asyncio.get_running_loop()
        p = self.pacing
        ap = self.ap
        boot_wall = wall0 = loop.time()
        t0 = ap.t_s
        lockstepping = False
        frozen = p.lockstep  # in lockstep, time starts when the loop first closes
        since_yield = 0
        self.flush()
        while not self.stopped.is_set():
            if p.duration_s is not None and ap.t_s >= p.duration_s:
                break
            if frozen:
                if not ap.loop_closed:
                    self.link_offset_us = int((loop.time() - boot_wall) * 1e6)
                    ap.idle(self.link_offset_us)
                    if self.faults is not None:
                        self.up.release(self.link_us, self._receive_frame)
                    self.flush()
                    await asyncio.sleep(ap.dt_us / 1e6)
                    continue
                frozen = False
                ap.restart_schedule()
                ap.emit_due(ap.t_us)  # the first pose frame, at t = 0: its reply starts time
                self.flush()
            now_lockstep = p.lockstep and ap.guided_active
            if now_lockstep != lockstepping:  # re-anchor real-time pacing
                lockstepping = now_lockstep
                wall0, t0 = loop.time(), ap.t_s
            if lockstepping and self.awaiting_reply:
                await self._await_reply(loop, p.lockstep_timeout_s)
                since_yield = 0
            if lockstepping and self.faults is None:  # a faulty link releases frames per step
                ap.advance()
            else:
                ap.step()
            if self.faults is not None:
                self.up.release(self.link_us, self._receive_frame)
            self.flush()
            if lockstepping:
                since_yield += 1
                if since_yield >= CATCH_UP_YIELD_STEPS:
                    since_yield = 0
                    await asyncio.sleep(0)
                continue
            ahead = (wall0 + (ap.t_s - t0) / p.speedup) - loop.time()
            if ahead > 0.001:
                await asyncio.sleep(ahead)
                since_yield = 0
            else:
                since_yield += 1
                if since_yield >= CATCH_UP_YIELD_STEPS:
                    since_yield = 0
                    await asyncio.sleep(0)
        self.stopped.set()
