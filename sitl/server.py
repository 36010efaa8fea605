"""The SITL's I/O: endpoints, routing between them, pacing, lockstep.

Real time by default (``speedup`` scales it). With ``lockstep``, simulated time stands still
at 0 until the vehicle is first armed in GUIDED (telemetry keeps coming, on wall-clock
rates; the PX4 personality runs in real time until armed in OFFBOARD, whose setpoint-stream
rule is on simulated time); from then on, while it is armed in GUIDED, each pose frame
(LOCAL_POSITION_NED)
waits up to ``lockstep_timeout_s`` of wall time for a setpoint before physics goes on, so a
closed loop runs as fast as both sides compute and gives the same result every run.
Messages that arrive on one link and are not addressed to this vehicle alone are forwarded to
the other links, as an autopilot routes. A fleet (:mod:`sitl.fleet`) uses one server per
vehicle for its I/O (parsing, routing, encoding) with its own clock, and takes what
:meth:`SitlServer.flush` writes through :attr:`SitlServer.sink` and :attr:`SitlServer.relay`.
"""

from __future__ import annotations

import asyncio
import logging
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

from sitl.autopilot import Autopilot
from sitl.faults import FaultyChannel, LinkFaults
from vfmav.mavlink import codec as mc
from vfmav.mavlink.link import Endpoint, Peer

log = logging.getLogger(__name__)
MAX_PARSERS = 64
CATCH_UP_YIELD_STEPS = 50


class UserError(Exception):
    """Bad input (options, files): one line for the user, exit status 2."""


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


def parser_for(
    table: dict[Peer, mc.Codec], peer: Peer, signing: mc.Signing | None = None
) -> mc.Codec:
    """The parser of one client's bytes (a new one for a new client; at most
    :data:`MAX_PARSERS` kept, the oldest forgotten)."""
    parser = table.get(peer)
    if parser is None:
        if len(table) >= MAX_PARSERS:
            table.pop(next(iter(table)))
        parser = table[peer] = mc.Codec(0, 0, signing)
    return parser


def forward(msg: mc.Message, source: Peer, endpoints: Sequence[Endpoint]) -> None:
    """A message not addressed to this vehicle alone, passed on unchanged to every other
    client, as an autopilot routes."""
    raw = bytes(msg.get_msgbuf())
    for ep in endpoints:
        for peer in ep.peers():
            if peer != source:
                ep.send(raw, peer)


class Reply:
    """An answer awaited with a time-out, once per lockstep frame: a bare future and one lazy
    timer (kept cheap). ``arrived`` ends the wait; ``wait`` returns on it or on the time-out;
    ``again`` starts the time-out over for a frame answered and stepped without ending the
    wait (:meth:`SitlServer._step_on_reply`)."""

    def __init__(self) -> None:
        self._fut: asyncio.Future[None] | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._timeout_s = 0.0
        self._deadline = 0.0
        self._timer: asyncio.TimerHandle | None = None

    @property
    def waiting(self) -> bool:
        return self._fut is not None and not self._fut.done()

    def arrived(self) -> None:
        if self._fut is not None:
            _resolve(self._fut)

    def again(self) -> None:
        assert self._loop is not None
        self._deadline = self._loop.time() + self._timeout_s

    def _check(self, fut: asyncio.Future[None]) -> None:
        assert self._loop is not None
        if fut.done():
            return
        left = self._deadline - self._loop.time()
        if left > 0.0:  # answered and stepped since: this frame's time-out is later
            self._timer = self._loop.call_later(left, self._check, fut)
        else:
            fut.set_result(None)

    async def wait(self, loop: asyncio.AbstractEventLoop, timeout_s: float) -> None:
        fut: asyncio.Future[None] = loop.create_future()
        self._fut, self._loop, self._timeout_s = fut, loop, timeout_s
        self._deadline = loop.time() + timeout_s
        self._timer = loop.call_later(timeout_s, self._check, fut)
        try:
            await fut
        finally:
            self._timer.cancel()
            self._fut = None


class Pacer:
    """Simulated time against the wall clock: in real time (``speedup`` x), sleeps until the
    next step is due; in lockstep, or when behind, lets the event loop run every
    :data:`CATCH_UP_YIELD_STEPS` steps. ``anchor`` re-bases it (pacing changes), ``waited``
    counts a wait for a reply as a yield."""

    def __init__(self, speedup: float) -> None:
        self.speedup = speedup
        self.wall0 = 0.0
        self.t0 = 0.0
        self.since_yield = 0

    def anchor(self, wall_s: float, t_s: float) -> None:
        self.wall0, self.t0 = wall_s, t_s

    def waited(self) -> None:
        self.since_yield = 0

    async def after_step(self, loop: asyncio.AbstractEventLoop, t_s: float, lockstep: bool) -> None:
        if not lockstep:
            ahead = (self.wall0 + (t_s - self.t0) / self.speedup) - loop.time()
            if ahead > 0.001:
                await asyncio.sleep(ahead)
                self.since_yield = 0
                return
        self.since_yield += 1
        if self.since_yield >= CATCH_UP_YIELD_STEPS:
            self.since_yield = 0
            await asyncio.sleep(0)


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
        self._reply = Reply()
        self.awaiting_reply = False  # a pose frame went out in GUIDED: its answer is due
        self.ap.on_setpoint = self._replied
        self.ap.hold_start = pacing.lockstep and not self.ap.guided_active
        self.ap.end_s = pacing.duration_s
        self.lockstep_misses = 0
        self._on_reply = False
        """The loop waits for a reply in lockstep without faults: it is stepped on it."""
        self.stopped = asyncio.Event()
        self.dropped = 0
        self.faults = faults if faults is not None and faults.any else None
        self.down = FaultyChannel(  # to the clients; a spoiled pose is no pose
            faults or LinkFaults(), seed * 2 + 1, lambda meta: (meta[0], None)
        )
        self._last_pose_us = -1  # the newest pose frame sent (simulated time, us)
        self.link_offset_us = 0  # link clock = simulated time + the frozen time before it
        self.up = FaultyChannel(faults or LinkFaults(), seed * 2 + 2)  # from the clients
        self.framers: dict[Peer, mc.Codec] = {}
        self.sink: Callable[[bytes, Peer | None], None] = self._send
        """Where encoded bytes go (None: to every client): the endpoints, or a fleet's
        collector."""
        self.relay: Callable[[bytes], None] | None = None
        """Also given the vehicle's streamed (to everyone) messages of :attr:`relay_types`,
        encoded: a fleet's router passes them to the other vehicles' endpoints."""
        self.relay_types: frozenset[str] = frozenset()

    # -- input ------------------------------------------------------------------------------
    def _parser(self, peer: Peer, table: dict[Peer, mc.Codec] | None = None) -> mc.Codec:
        table = self.parsers if table is None else table
        # parsers check signatures (sharing the autopilot's signing state); the framers that
        # only split the wire for the fault model leave that to the parsers
        return parser_for(table, peer, self.ap.codec.signing if table is self.parsers else None)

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
            if self._on_reply and not self.awaiting_reply and self._reply.waiting:
                self._step_on_reply()

    def _step_on_reply(self) -> None:
        """Lockstep over a link without faults, the loop waiting for this answer: the next
        physics step and its pose frame now, in this callback, instead of a turn of the event
        loop later in :meth:`run` (the wait goes on, its time-out started over). Anything
        else (the mode left, the duration reached, a step that sends no pose frame) ends
        the wait, and :meth:`run` carries on as before."""
        ap, p = self.ap, self.pacing
        done = p.duration_s is not None and ap.t_s >= p.duration_s
        if done or not ap.guided_active or self.stopped.is_set():
            self._reply.arrived()
            return
        ap.advance()
        self.flush()
        if self.awaiting_reply:
            self._reply.again()
        else:
            self._reply.arrived()

    def _route(self, msg: mc.Message, source: Peer) -> None:
        if getattr(msg, "target_system", 0) != self.ap.cfg.system_id:
            forward(msg, source, self.endpoints)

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
        # in the order encoded, one write per run of frames to one destination (fewer
        # syscalls): a signed frame sent after one with a later timestamp, on the same
        # stream, is rejected as replayed (a TIMESYNC answer queued before a pose was)
        runs: list[tuple[Peer | None, list[bytes]]] = []
        relayed: list[bytes] = []
        for msg, peer in out:
            data = self.ap.codec.encode(msg)
            if peer is None:
                kind = msg.get_type()
                if kind == "LOCAL_POSITION_NED":
                    self._pose_sent(self.ap.t_us)
                elif kind in self.relay_types:
                    relayed.append(data)
            if runs and runs[-1][0] == peer:
                runs[-1][1].append(data)
            else:
                runs.append((peer, [data]))
        for peer, chunks in runs:
            self.sink(b"".join(chunks), peer)
        if relayed and self.relay is not None:
            self.relay(b"".join(relayed))

    def _deliver(self, data: bytes, meta: Any) -> None:
        peer, pose_us = meta
        self.sink(data, peer)
        if pose_us is not None:
            self._pose_sent(pose_us)

    def _pose_sent(self, pose_us: int) -> None:
        """A pose frame went out: in GUIDED it asks for an answer, but only when it is newer
        than every one before (a duplicated or late one, or the first frame of a lockstep run
        after the frozen ones stamped with the same instant, is rightly ignored by the
        companion as not fresh: waiting for its answer would only time out)."""
        if pose_us > self._last_pose_us:
            self._last_pose_us = pose_us
            if self.ap.guided_active:
                self.awaiting_reply = True

    # -- the loop ---------------------------------------------------------------------------
    @property
    def link_us(self) -> int:
        """The faulty link's clock: simulated time, which stands still at 0 before a lockstep
        loop closes; then wall time since boot counts instead."""
        return self.link_offset_us + self.ap.t_us

    def _replied(self) -> None:
        self.awaiting_reply = False
        if not self._on_reply:  # else :meth:`_receive` steps on it once it has read it all
            self._reply.arrived()

    async def _await_reply(self, loop: asyncio.AbstractEventLoop, timeout_s: float) -> None:
        """Wait for the setpoint answering the last pose frame."""
        await self._reply.wait(loop, timeout_s)
        if self.awaiting_reply:  # the timer fired
            self.lockstep_misses += 1
            self.awaiting_reply = False

    async def run(self) -> None:
        loop = asyncio.get_running_loop()
        p = self.pacing
        ap = self.ap
        boot_wall = loop.time()
        pacer = Pacer(p.speedup)
        pacer.anchor(boot_wall, ap.t_s)
        lockstepping = False
        frozen = p.lockstep  # in lockstep, time starts when the loop first closes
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
                # the first pose frame one interval on, its reply awaited like every other
                # (a frame at t = 0 would repeat the frozen ones' stamp: whether the
                # companion's one fresh pose at t = 0 came before the arming or after it
                # moved its mission's start by a frame from run to run)
                ap.restart_schedule()
            now_lockstep = p.lockstep and ap.guided_active
            if now_lockstep != lockstepping:  # re-anchor real-time pacing
                lockstepping = now_lockstep
                pacer.anchor(loop.time(), ap.t_s)
            if lockstepping and self.awaiting_reply:
                self._on_reply = self.faults is None
                try:
                    await self._await_reply(loop, p.lockstep_timeout_s)
                finally:
                    self._on_reply = False
                pacer.waited()
                if self.stopped.is_set():
                    break
            if lockstepping and self.faults is None:  # a faulty link releases frames per step
                ap.advance()
            else:
                ap.step()
            if self.faults is not None:
                self.up.release(self.link_us, self._receive_frame)
            self.flush()
            await pacer.after_step(loop, ap.t_s, lockstepping)
        self.stopped.set()
