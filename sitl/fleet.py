"""A fleet in one SITL (``vfmav-sitl --fleet FLEET.yaml``): several vehicles on one simulated
clock, each an :class:`~sitl.autopilot.Autopilot` with its own system id, mission and
endpoint, seeing the others with its sensors, colliding with them, and hearing their
positions as through a MAVLink router.

Endpoints (the fleet file's ``endpoint``): ``each``, one TCP port per vehicle (base port
``P``: ``P``, ``P+1``, ...; 0: ephemeral ports); ``one``, every vehicle on one TCP port, as
on a shared radio: every vehicle's messages go to every client there, and a vehicle acts
only on messages addressed to it or to all. With ``each``, every vehicle's
GLOBAL_POSITION_INT stream is also written, unchanged, to every other vehicle's port (a
router's forwarding, ahead of that vehicle's own burst of the same instant); nothing else
crosses between vehicles. Messages from a client are routed to the other clients of the
same port as the single SITL routes them.

Each vehicle's sensors see the world (standing and moving obstacles at the present time)
and every other vehicle within the sensor's range as a circle of ``body_radius_m`` (cast
only when a sensor reads, against only those in range). Every physics step the least
centre-to-centre distance between any two vehicles is computed; a pair closer than
``2 body_radius_m`` collides (counted once per contact, a STATUSTEXT from both). Lockstep:
time stands still until every vehicle is armed in GUIDED (PX4: as the single SITL), then each
pose frame instant waits (up to the lockstep time-out) until every vehicle armed in GUIDED has
answered its pose, and all vehicles move one step together. Each vehicle's true track is
kept at ``track_rate_hz`` (halved, and the samples thinned, past :data:`TRACK_MAX_SAMPLES`).

In-process use (as ``sitl.__main__``'s ``open_server`` / ``run_server``):
``server = await open_fleet_server(args)`` then ``await run_fleet_server(server)``; set
``server.stopped`` to end it.
"""

from __future__ import annotations

import argparse
import asyncio
import logging
import math
from array import array
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace
from typing import TYPE_CHECKING, Any

import numpy as np

from sitl.autopilot import Autopilot, config_from
from sitl.server import Pacer, Pacing, Reply, SitlServer, UserError, forward, parser_for
from vfmav.mavlink import codec as mc
from vfmav.mavlink.link import Endpoint, LinkError, Peer, endpoint
from vfmav.world import Circle, World

if TYPE_CHECKING:
    from vfmav.fleet import Fleet

log = logging.getLogger(__name__)
mav = mc.mav

HOST = "127.0.0.1"
RELAYED = frozenset({"GLOBAL_POSITION_INT"})
"""What a router passes between the vehicles' ports (``each``): their positions only."""
EXACT_WITHIN_M = 2.0
"""Merged physics steps (lockstep, no obstacles; see ``Autopilot.mergeable_steps``) are taken
only while every pair is sure to stay farther apart than two body radii plus this: nearer,
every physics step is computed, so a contact is never stepped over; the separations inside a
merged step are taken from each vehicle's positions at its periods, so the least is not
either (and a contact begun inside one all the same, the speed bound of a model with inner
loops being a bound in practice rather than a proof, is counted at its period)."""
WAIT_SAY_S = 10.0
"""Lockstep before time starts: which vehicles are not yet armed in guided, this often."""
TRACK_RATE_HZ = 10.0
TRACK_MAX_SAMPLES = 100_000
"""Per vehicle; past it, every other sample goes and the rate halves (memory is bounded)."""


@dataclass
class _Wire:
    """What goes out on one endpoint at this instant: relayed positions first, then the
    vehicles' own streams, then answers to single clients (one write each)."""

    endpoint: Endpoint
    relayed: list[bytes] = field(default_factory=list)
    everyone: list[bytes] = field(default_factory=list)
    direct: dict[Peer, list[bytes]] = field(default_factory=dict)

    def add(self, data: bytes, peer: Peer | None) -> None:
        if peer is None:
            self.everyone.append(data)
        else:
            self.direct.setdefault(peer, []).append(data)

    def drain(self) -> None:
        if self.relayed or self.everyone:
            self.endpoint.send(b"".join(self.relayed + self.everyone))
            self.relayed.clear()
            self.everyone.clear()
        if self.direct:
            for peer, chunks in self.direct.items():
                self.endpoint.send(b"".join(chunks), peer)
            self.direct.clear()


@dataclass
class FleetMember:
    """One vehicle of the fleet: its autopilot, its I/O (a :class:`SitlServer` that never
    runs its own clock) and its endpoint (shared by all with ``one``)."""

    name: str
    sysid: int
    ap: Autopilot
    link: SitlServer
    wire: _Wire
    lockstep_misses: int = 0
    track_x: array[float] = field(default_factory=lambda: array("d"))
    track_y: array[float] = field(default_factory=lambda: array("d"))

    @property
    def endpoint(self) -> str:
        return self.wire.endpoint.description


class FleetServer:
    """The fleet's clock, router and referee (see the module text). Attributes for the caller:
    :attr:`vehicles`, :attr:`endpoints`, :attr:`stopped`, :attr:`min_separation_m` (and
    :attr:`min_separation_pair`, :attr:`min_separation_t_s`), :meth:`pair_min_separation`,
    :attr:`vehicle_collisions`, :attr:`collisions` (vehicle-vehicle plus every vehicle's
    obstacle collisions), :attr:`contacts` (each collision: t, name, name, distance),
    :meth:`tracks`, :meth:`summary`, :meth:`listening`."""

    def __init__(
        self,
        autopilots: Sequence[tuple[str, Autopilot]],
        mode: str,
        endpoints: Sequence[Endpoint],
        pacing: Pacing,
        body_radius_m: float,
        name: str = "fleet",
        track_rate_hz: float = TRACK_RATE_HZ,
    ) -> None:
        if mode not in ("each", "one"):
            raise ValueError(f"endpoint mode {mode!r}: each or one")
        if len(endpoints) != (len(autopilots) if mode == "each" else 1):
            raise ValueError("each: one endpoint per vehicle; one: one endpoint")
        if len({ap.dt_us for _, ap in autopilots}) > 1:
            raise ValueError("the vehicles' sitl.physics_rate_hz differ: one clock needs one")
        self.name = name
        self.mode = mode
        self.endpoints = list(endpoints)
        self.pacing = pacing
        self.body_radius_m = body_radius_m
        self.stopped = asyncio.Event()
        self.vehicles: list[FleetMember] = []
        wires = [_Wire(ep) for ep in self.endpoints]
        for i, (vname, ap) in enumerate(autopilots):
            wire = wires[i] if mode == "each" else wires[0]
            link = SitlServer(ap, [wire.endpoint], pacing)
            link.sink = wire.add
            member = FleetMember(vname, ap.cfg.system_id, ap, link, wire)
            if mode == "each":
                link.relay = self._relay_from(member)
                link.relay_types = RELAYED
            ap.on_setpoint = self._on_setpoint(member)
            ap.bodies = self._bodies
            self.vehicles.append(member)
        self._wires = wires
        self._by_sysid = {m.sysid: m for m in self.vehicles}
        self._parsers: dict[Peer, mc.Codec] = {}
        """``one``: the shared port's parsers (the vehicles' own servers parse ``each``)."""
        self.dropped = 0
        self._pending = 0
        self._reply = Reply()
        # separation: the pairs (i < j) as index vectors
        n = len(self.vehicles)
        self._pi, self._pj = (np.asarray(a, dtype=np.intp) for a in np.triu_indices(n, 1))
        self._pair_min = np.full(len(self._pi), math.inf)
        self._in_contact = np.zeros(len(self._pi), dtype=bool)
        self._near_m = math.inf  # the least pair distance at the last step
        self.min_separation_m = math.inf
        self.min_separation_pair: tuple[str, str] | None = None
        self.min_separation_t_s: float | None = None
        self.vehicle_collisions = 0
        self.steps = 0
        """Physics steps taken (merged ones count once)."""
        self.contacts: list[tuple[float, str, str, float]] = []
        self._body_cache: tuple[int, list[Circle]] = (-1, [])
        self._track_t: array[float] = array("d")
        self._track_period_us = max(1, round(1e6 / track_rate_hz))
        self._next_track_us = 0

    # -- what the caller reads ----------------------------------------------------------------
    @property
    def t_us(self) -> int:
        return self.vehicles[0].ap.t_us

    @property
    def t_s(self) -> float:
        return self.t_us / 1e6

    @property
    def collisions(self) -> int:
        """Vehicle-vehicle contacts plus every vehicle's obstacle collisions."""
        return self.vehicle_collisions + sum(m.ap.collisions for m in self.vehicles)

    @property
    def lockstep_misses(self) -> int:
        return sum(m.lockstep_misses for m in self.vehicles)

    def pair_min_separation(self) -> dict[tuple[str, str], float]:
        """The least centre-to-centre distance of every pair over the run (m)."""
        names = [m.name for m in self.vehicles]
        return {
            (names[i], names[j]): float(d)
            for i, j, d in zip(
                self._pi.tolist(), self._pj.tolist(), self._pair_min.tolist(), strict=True
            )
        }

    def tracks(self) -> dict[str, np.ndarray]:
        """Each vehicle's true track as an array of rows (t_s, x_m, y_m)."""
        t = np.array(self._track_t, dtype=float)  # copies: the arrays go on growing
        return {
            m.name: np.column_stack(
                [t, np.array(m.track_x, dtype=float), np.array(m.track_y, dtype=float)]
            )
            for m in self.vehicles
        }

    def listening(self) -> dict[str, Any]:
        """The JSON line printed when the endpoints are open."""
        return {
            "event": "listening",
            "endpoints": [e.description for e in self.endpoints],
            "vehicles": [
                {"name": m.name, "sysid": m.sysid, "endpoint": m.endpoint} for m in self.vehicles
            ],
        }

    def summary(self) -> dict[str, Any]:
        return {
            "t_s": self.t_s,
            "vehicles": len(self.vehicles),
            "collisions": self.collisions,
            "vehicle_collisions": self.vehicle_collisions,
            "obstacle_collisions": {m.name: m.ap.collisions for m in self.vehicles},
            "min_separation_m": (
                self.min_separation_m if math.isfinite(self.min_separation_m) else None
            ),
            "min_separation_pair": self.min_separation_pair,
            "setpoints": {m.name: m.ap.counters["setpoints"] for m in self.vehicles},
            "lockstep_misses": {m.name: m.lockstep_misses for m in self.vehicles},
        }

    # -- input --------------------------------------------------------------------------------
    def on_data_each(self, member: FleetMember) -> Callable[[bytes, Peer], None]:
        """A vehicle's own port: its server parses, routes and answers; what it answers goes
        out on its port alone (streams, and so relays, come only from the clock)."""

        def on_data(data: bytes, peer: Peer) -> None:
            member.link.on_data(data, peer)
            member.wire.drain()

        return on_data

    def on_data_one(self, data: bytes, peer: Peer) -> None:
        """The shared port: parsed once, routed once, each message to the vehicle it is
        addressed to (or to all)."""
        if peer not in self._parsers:
            for m in self.vehicles:  # every vehicle greets a new client, as a radio would
                m.ap.greet(peer)
        parser = parser_for(self._parsers, peer)
        before = parser.stats.bad_frames
        for msg in parser.feed(data):
            target = getattr(msg, "target_system", 0)
            if target not in self._by_sysid:  # as an autopilot routes: not ours alone
                forward(msg, peer, self.endpoints[:1])
            try:
                if target:
                    member = self._by_sysid.get(target)
                    if member is not None:
                        member.ap.handle(msg, peer)
                else:
                    for m in self.vehicles:
                        m.ap.handle(msg, peer)
            except Exception:  # never stop the fleet for one message
                log.exception("message %s from %s not handled", msg.get_type(), peer)
        self.dropped += parser.stats.bad_frames - before
        for m in self.vehicles:
            if m.ap.outbox:
                m.link.flush()
        self._wires[0].drain()

    def _relay_from(self, member: FleetMember) -> Callable[[bytes], None]:
        def relay(data: bytes) -> None:
            for other in self.vehicles:
                if other is not member:
                    other.wire.relayed.append(data)

        return relay

    def flush(self) -> None:
        """Encode every vehicle's queue, write each endpoint's bytes, count the pose frames
        that now await an answer."""
        for m in self.vehicles:
            if m.ap.outbox:
                m.link.flush()
        for w in self._wires:
            w.drain()
        self._pending = sum(1 for m in self.vehicles if m.link.awaiting_reply)

    # -- lockstep -----------------------------------------------------------------------------
    def _on_setpoint(self, member: FleetMember) -> Callable[[], None]:
        link = member.link

        def replied() -> None:
            if link.awaiting_reply:
                link.awaiting_reply = False
                self._pending -= 1
                if self._pending <= 0:
                    self._reply.arrived()

        return replied

    async def _await_replies(self, loop: asyncio.AbstractEventLoop, timeout_s: float) -> None:
        await self._reply.wait(loop, timeout_s)
        if self._pending > 0:  # the timer fired: who did not answer
            for m in self.vehicles:
                if m.link.awaiting_reply:
                    m.lockstep_misses += 1
                    m.link.awaiting_reply = False
            self._pending = 0

    # -- the world between the vehicles ---------------------------------------------------------
    def _bodies(self, ap: Autopilot, range_m: float) -> tuple[Circle, ...]:
        """The other vehicles within ``range_m`` (plus a body radius) of ``ap``, as circles at
        their present positions with their present velocities (built once an instant)."""
        if len(self.vehicles) < 2:
            return ()
        t, circles = self._body_cache
        if t != ap.t_us:
            r = self.body_radius_m
            circles = []
            for m in self.vehicles:
                s = m.ap.state
                vn, ve = s.velocity_ned
                circles.append(Circle(s.x_m, s.y_m, r, vn, ve))
            self._body_cache = (ap.t_us, circles)
        x, y = ap.state.x_m, ap.state.y_m
        reach = range_m + self.body_radius_m
        return tuple(
            c
            for c, m in zip(circles, self.vehicles, strict=True)
            if m.ap is not ap and math.hypot(c.centre_x_m - x, c.centre_y_m - y) <= reach
        )

    def _separation(self, at: tuple[int, Any] | None = None) -> None:
        """Every pair's distance now, or at ``at`` = (t_us, positions: one (x, y) row per
        vehicle) inside a merged step: the least of each pair and of all (when and whose),
        and the contacts begun and ended."""
        if len(self.vehicles) < 2:
            return
        if at is None:
            t_us = self.t_us
            xs = np.fromiter((m.ap.state.x_m for m in self.vehicles), float, len(self.vehicles))
            ys = np.fromiter((m.ap.state.y_m for m in self.vehicles), float, len(self.vehicles))
        else:
            t_us, xy = at
            xs, ys = xy[:, 0], xy[:, 1]
        d = np.hypot(xs[self._pi] - xs[self._pj], ys[self._pi] - ys[self._pj])
        np.minimum(self._pair_min, d, out=self._pair_min)
        k = int(d.argmin())
        near = float(d[k])
        self._near_m = near
        if near < self.min_separation_m:
            self.min_separation_m = near
            a, b = self.vehicles[self._pi[k]], self.vehicles[self._pj[k]]
            self.min_separation_pair = (a.name, b.name)
            self.min_separation_t_s = t_us / 1e6
        contact = d < 2.0 * self.body_radius_m
        changed = contact != self._in_contact
        if changed.any():
            for p in np.flatnonzero(changed).tolist():
                i, j = int(self._pi[p]), int(self._pj[p])
                a, b = self.vehicles[i], self.vehicles[j]
                if contact[p]:
                    where = ((float(xs[i]), float(ys[i])), (float(xs[j]), float(ys[j])))
                    self._collide(a, b, float(d[p]), t_us / 1e6, where)
                else:
                    for one, other in ((a, b), (b, a)):
                        one.ap.statustext(
                            mav.MAV_SEVERITY_NOTICE, f"Clear of vehicle {other.sysid}"
                        )
            self._in_contact = contact

    def _collide(
        self,
        a: FleetMember,
        b: FleetMember,
        d: float,
        t_s: float,
        where: tuple[tuple[float, float], tuple[float, float]],
    ) -> None:
        self.vehicle_collisions += 1
        self.contacts.append((t_s, a.name, b.name, d))
        log.warning("collision: %s and %s %.2f m apart at t=%.2f s", a.name, b.name, d, t_s)
        for (one, other), (x, y) in zip(((a, b), (b, a)), where, strict=True):
            one.ap.statustext(
                mav.MAV_SEVERITY_CRITICAL,
                f"Collision with vehicle {other.sysid} at N{x:.1f} E{y:.1f}",
            )

    def _passed(self, tracks: list[list[tuple[float, float]] | None], n: int) -> None:
        """The periods inside a merged step of ``n`` (its last is the step's own): the
        separation and the track sample of each, from every vehicle's position there, as
        stepping each period gives them."""
        xy = np.asarray(tracks)  # vehicle, period, (x, y)
        dt_us = self.vehicles[0].ap.dt_us
        t0 = self.t_us - n * dt_us
        for k in range(n - 1):
            at = (t0 + (k + 1) * dt_us, xy[:, k, :])
            self._separation(at)
            self._record(at)

    def _merge_limit(self) -> int:
        """The most physics periods the pairs allow merged (see :data:`EXACT_WITHIN_M`).
        Under a held command an exact model's speed is its target's (within its limits) or,
        when it has no fresh one, nothing more than now; a model with inner loops ramps and
        may overshoot on the way (its integrator), so its bound is twice the largest of
        those and its speed limit (when that is finite)."""
        if len(self.vehicles) < 2:
            return 1 << 30
        gap = self._near_m - 2.0 * self.body_radius_m - EXACT_WITHIN_M
        if gap <= 0.0:
            return 1
        fastest = 0.0
        for m in self.vehicles:
            ap = m.ap
            lim = ap.vehicle.limits
            v = min(max(ap.target.speed_m_s, lim.speed_min_m_s), lim.speed_max_m_s)
            bound = max(abs(v), abs(ap.state.speed_m_s))
            if not ap.exact_model():
                top = max(abs(lim.speed_min_m_s), abs(lim.speed_max_m_s))
                bound = 2.0 * max(bound, top if math.isfinite(top) else 0.0)
            fastest = max(fastest, bound)
        closing = 2.0 * fastest * self.vehicles[0].ap.dt_us / 1e6
        return max(1, int(gap / closing)) if closing > 0.0 else 1 << 30

    def _record(self, at: tuple[int, Any] | None = None) -> None:
        """A track sample (every vehicle's position) when one is due; ``at`` as for
        :meth:`_separation`."""
        t = self.t_us if at is None else at[0]
        if t < self._next_track_us:
            return
        self._next_track_us = t - t % self._track_period_us + self._track_period_us
        self._track_t.append(t / 1e6)
        for i, m in enumerate(self.vehicles):
            if at is None:
                m.track_x.append(m.ap.state.x_m)
                m.track_y.append(m.ap.state.y_m)
            else:
                m.track_x.append(float(at[1][i, 0]))
                m.track_y.append(float(at[1][i, 1]))
        if len(self._track_t) > TRACK_MAX_SAMPLES:
            self._track_t = self._track_t[::2]
            for m in self.vehicles:
                m.track_x, m.track_y = m.track_x[::2], m.track_y[::2]
            self._track_period_us *= 2

    def step(self, merge: bool = False) -> None:
        """Every vehicle one physics step (with ``merge``, as many as all of them and the
        pairs allow, merged), then the separation, then each vehicle's collisions and
        telemetry: every vehicle has moved before any senses."""
        n = 1
        if merge:
            n = min(m.ap.mergeable_steps() for m in self.vehicles)
            if n > 1:
                n = min(n, self._merge_limit())
        self.steps += 1
        tracks = [m.ap.move(n, traced=n > 1) for m in self.vehicles]
        if n > 1:
            self._passed(tracks, n)
        self._separation()
        for m in self.vehicles:
            m.ap.settle(merged=n > 1)
        self._record()

    # -- the loop -----------------------------------------------------------------------------
    async def run(self) -> None:
        loop = asyncio.get_running_loop()
        p = self.pacing
        aps = [m.ap for m in self.vehicles]
        for ap in aps:
            ap.hold_start = p.lockstep and not ap.guided_active
        dt_s = aps[0].dt_us / 1e6
        boot_wall = loop.time()
        pacer = Pacer(p.speedup)
        pacer.anchor(boot_wall, self.t_s)
        lockstepping = False
        frozen = p.lockstep  # in lockstep, time starts when every vehicle's loop is closed
        said = boot_wall
        self._separation()  # where they start (a pair may start in contact)
        self._record()
        self.flush()
        while not self.stopped.is_set():
            if p.duration_s is not None and self.t_s >= p.duration_s:
                break
            if frozen:
                if not all(ap.loop_closed for ap in aps):
                    if loop.time() - said > WAIT_SAY_S:
                        said = loop.time()
                        log.info(
                            "%s: time starts when every vehicle is armed in guided; waiting for %s",
                            self.name,
                            ", ".join(m.name for m in self.vehicles if not m.ap.loop_closed),
                        )
                    clock_us = int((loop.time() - boot_wall) * 1e6)
                    for ap in aps:
                        ap.idle(clock_us)
                    self.flush()
                    await asyncio.sleep(dt_s)
                    continue
                frozen = False
                log.info("%s: every vehicle is armed in guided: time starts", self.name)
                for ap in aps:
                    ap.restart_schedule()  # the first pose frames one interval on
                self.flush()
            now_lockstep = p.lockstep and any(ap.guided_active for ap in aps)
            if now_lockstep != lockstepping:  # re-anchor real-time pacing
                lockstepping = now_lockstep
                pacer.anchor(loop.time(), self.t_s)
            if lockstepping and self._pending > 0:
                await self._await_replies(loop, p.lockstep_timeout_s)
                pacer.waited()
            self.step(merge=lockstepping)
            self.flush()
            await pacer.after_step(loop, self.t_s, lockstepping)
        self.stopped.set()

    async def open(self) -> None:
        """Open the endpoints (raises OSError)."""
        if self.mode == "one":
            await self.endpoints[0].open(self.on_data_one)
            return
        for m in self.vehicles:
            await m.wire.endpoint.open(self.on_data_each(m))

    async def close(self) -> None:
        for ep in self.endpoints:
            await ep.close()


# -- from a fleet file ------------------------------------------------------------------------
NOT_FOR_FLEET = (
    ("endpoint", "--endpoint", "the fleet's ports are its own: --fleet-base-port"),
    ("home", "--home", "the fleet's home is its file's: home"),
    ("sysid", "--sysid", "each vehicle's is its file's"),
    ("seed", "--seed", "each vehicle's is its mission's sitl.seed"),
    ("link_faults", "--link-faults", "a fleet's links are clean"),
    ("signing_key", "--signing-key", "a fleet does not sign"),
)


def build(
    fleet: Fleet,
    autopilot: str = "ardupilot",
    pacing: Pacing | None = None,
    base_port: int = 0,
    host: str = HOST,
    track_rate_hz: float = TRACK_RATE_HZ,
) -> FleetServer:
    """A :class:`FleetServer` (endpoints not yet open) from a :class:`vfmav.fleet.Fleet`.
    Vehicles with equal worlds share one (a moving world is then moved once an instant)."""
    worlds: dict[World, World] = {}
    aps: list[tuple[str, Autopilot]] = []
    seeds = [v.mission.sitl.seed for v in fleet.vehicles]
    for i, v in enumerate(fleet.vehicles):
        cfg = config_from(v.mission, None, None, v.sysid, autopilot)
        # each vehicle its own estimate errors, also where the missions share a seed
        stream = (seeds[:i].count(cfg.seed), seeds.count(cfg.seed))
        cfg = replace(cfg, world=worlds.setdefault(cfg.world, cfg.world), noise_stream=stream)
        aps.append((v.name, Autopilot(cfg, mc.Codec(v.sysid, mc.MAV_COMP_ID_AUTOPILOT1))))
    if fleet.endpoint == "one":
        conns = [f"tcpin:{host}:{base_port}"]
    else:
        conns = [f"tcpin:{host}:{base_port + i if base_port else 0}" for i in range(len(aps))]
    try:
        eps = [endpoint(c) for c in conns]
    except LinkError as exc:
        raise UserError(f"--fleet-base-port {exc}") from None
    try:
        return FleetServer(
            aps,
            fleet.endpoint,
            eps,
            pacing or Pacing(),
            fleet.body_radius_m,
            fleet.name,
            track_rate_hz,
        )
    except ValueError as exc:
        raise UserError(f"{fleet.source}: {exc}") from None


def check_pacing(args: argparse.Namespace) -> None:
    """``--speedup``, ``--lockstep-timeout`` and ``--duration`` (None: no end): each a finite
    number > 0; raises :class:`UserError`."""
    for flag, value in (
        ("--speedup", args.speedup),
        ("--lockstep-timeout", args.lockstep_timeout),
        ("--duration", args.duration),
    ):
        if value is not None and not (math.isfinite(value) and value > 0):
            raise UserError(f"{flag} {value:g}: must be a finite number > 0")


def load_fleet(args: argparse.Namespace) -> Fleet:
    """The fleet file of ``--fleet`` (with the ``--set`` overrides), checked against the other
    options; raises :class:`UserError`."""
    from vfmav import fleet as fleet_mod
    from vfmav.mission import MissionError

    for attr, flag, why in NOT_FOR_FLEET:
        if getattr(args, attr, None) not in (None, "", []):
            raise UserError(f"{flag} cannot be used with --fleet ({why})")
    check_pacing(args)
    base = args.fleet_base_port
    try:
        fleet = fleet_mod.load(args.fleet, args.overrides)
    except MissionError as exc:
        raise UserError(str(exc)) from None
    rates = {v.mission.sitl.physics_rate_hz for v in fleet.vehicles}
    if len(rates) > 1:
        raise UserError(
            f"{fleet.source}: the vehicles' sitl.physics_rate_hz differ "
            f"({', '.join(f'{r:g}' for r in sorted(rates))} Hz): one clock needs one"
        )
    n = 1 if fleet.endpoint == "one" else len(fleet.vehicles)
    if not (base == 0 or 1 <= base <= 65536 - n):
        raise UserError(f"--fleet-base-port {base}: must be 0 or a port with {n} free above it")
    return fleet


async def open_fleet_server(args: argparse.Namespace, fleet: Fleet | None = None) -> FleetServer:
    """The fleet's server on its endpoints, open (not yet running), from the parsed
    ``vfmav-sitl`` arguments (``--fleet``, ``--set``, ``--fleet-base-port``, ``--autopilot``,
    ``--lockstep``, ``--lockstep-timeout``, ``--speedup``, ``--duration``); ``fleet``: an
    already loaded :class:`vfmav.fleet.Fleet` instead of ``args.fleet``. Raises
    :class:`UserError`."""
    if fleet is None:
        fleet = load_fleet(args)
    pacing = Pacing(args.speedup, args.lockstep, args.lockstep_timeout, args.duration)
    server = build(fleet, args.autopilot, pacing, args.fleet_base_port)
    try:
        await server.open()
    except OSError as exc:
        await server.close()
        raise UserError(f"--fleet-base-port: {exc.strerror or exc}") from None
    log.info(
        "fleet %s: %d vehicles (%s), endpoint %s, body radius %g m",
        fleet.name,
        len(server.vehicles),
        ", ".join(f"{m.name} {m.sysid}" for m in server.vehicles),
        fleet.endpoint,
        fleet.body_radius_m,
    )
    return server


async def run_fleet_server(server: FleetServer) -> None:
    """Run until stopped (or the duration is over); close the endpoints; say how it went."""
    try:
        await server.run()
    finally:
        await server.close()
        pair = server.min_separation_pair
        log.info(
            "stopped at t=%.2f s: %d vehicles, %d setpoints, %d ignored, %d bad frames, "
            "%d collisions (%d vehicle-vehicle), min separation %.2f m%s, %d lockstep timeouts",
            server.t_s,
            len(server.vehicles),
            sum(m.ap.counters["setpoints"] for m in server.vehicles),
            sum(m.ap.counters["setpoints_ignored"] for m in server.vehicles),
            server.dropped + sum(m.link.dropped for m in server.vehicles),
            server.collisions,
            server.vehicle_collisions,
            server.min_separation_m,
            f" ({pair[0]}-{pair[1]})" if pair else "",
            server.lockstep_misses,
        )
