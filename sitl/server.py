"""The SITL's I/O: endpoints, routing between them, pacing, lockstep.

Real time by default (``speedup`` scales it). With ``lockstep``, simulated time stands still
at 0 until the vehicle is first armed in GUIDED (telemetry keeps coming, on wall-clock
rates); from then on, while it is armed in GUIDED, each pose frame (LOCAL_POSITION_NED)
waits up to ``lockstep_timeout_s`` of wall time for a setpoint before physics goes on, so a
closed loop runs as fast as both sides compute and gives the same result every run.
Messages that arrive on one link and are not addressed to this vehicle alone are forwarded to
the other links, as an autopilot routes.
"""

from __future__ import annotations

import asyncio
import logging
from dataclasses import dataclass

from sitl.autopilot import Autopilot
from vfmav.mavlink import codec as mc
from vfmav.mavlink.link import Endpoint, Peer

log = logging.getLogger(__name__)
MAX_PARSERS = 64
CATCH_UP_YIELD_STEPS = 50


@dataclass
class Pacing:
    speedup: float = 1.0
    lockstep: bool = False
    lockstep_timeout_s: float = 1.0
    duration_s: float | None = None


def _resolve(fut: asyncio.Future[None]) -> None:
    if not fut.done():
        fut.set_result(None)


class SitlServer:
    def __init__(self, autopilot: Autopilot, endpoints: list[Endpoint], pacing: Pacing) -> None:
        self.ap = autopilot
        self.endpoints = endpoints
        self.pacing = pacing
        self.parsers: dict[Peer, mc.Codec] = {}
        self._reply: asyncio.Future[None] | None = None
        self.ap.on_setpoint = self._replied
        self.lockstep_misses = 0
        self.stopped = asyncio.Event()
        self.dropped = 0

    # -- input ------------------------------------------------------------------------------
    def _parser(self, peer: Peer) -> mc.Codec:
        parser = self.parsers.get(peer)
        if parser is None:
            if len(self.parsers) >= MAX_PARSERS:
                self.parsers.pop(next(iter(self.parsers)))
            parser = mc.Codec(0, 0)
            self.parsers[peer] = parser
        return parser

    def on_data(self, data: bytes, peer: Peer) -> None:
        parser = self._parser(peer)
        before = parser.stats.bad_frames
        for msg in parser.feed(data):
            try:
                self._route(msg, peer)
                self.ap.handle(msg, peer)
            except Exception:  # a message we cannot act on must never stop the vehicle sim
                log.exception("message %s from %s not handled", msg.get_type(), peer)
        self.dropped += parser.stats.bad_frames - before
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

    def flush(self) -> None:
        """Encode what the autopilot queued; one write per destination (fewer syscalls)."""
        out = self.ap.outbox
        if not out:
            return
        self.ap.outbox = []
        everyone: list[bytes] = []
        direct: dict[Peer, list[bytes]] = {}
        for msg, peer in out:
            data = self.ap.codec.encode(msg)
            if peer is None:
                everyone.append(data)
            else:
                direct.setdefault(peer, []).append(data)
        if everyone:
            blob = b"".join(everyone)
            for ep in self.endpoints:
                ep.send(blob)
        for peer, chunks in direct.items():
            for ep in self.endpoints:
                if ep.description == peer[0]:
                    ep.send(b"".join(chunks), peer)

    # -- the loop ---------------------------------------------------------------------------
    def _replied(self) -> None:
        if self._reply is not None and not self._reply.done():
            self._reply.set_result(None)

    async def _await_reply(self, loop: asyncio.AbstractEventLoop, timeout_s: float) -> None:
        """Wait for the setpoint answering the last pose frame (a bare future and a timer:
        this runs once per frame, so it is kept cheap)."""
        if not self.ap.awaiting_reply:
            return
        fut: asyncio.Future[None] = loop.create_future()
        self._reply = fut
        timer = loop.call_later(timeout_s, _resolve, fut)
        try:
            await fut
        finally:
            timer.cancel()
            self._reply = None
        if self.ap.awaiting_reply:  # the timer fired
            self.lockstep_misses += 1
            self.ap.awaiting_reply = False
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
                if not ap.guided_active:
                    ap.idle(int((loop.time() - boot_wall) * 1e6))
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
            if lockstepping and ap.awaiting_reply:
                await self._await_reply(loop, p.lockstep_timeout_s)
                since_yield = 0
            ap.step()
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
