"""Telemetry -> vehicle state, sans I/O.

:class:`Telemetry` locks onto one autopilot (its first heartbeat, or a given system id),
ignores every other system and component (and counts them, per source), rejects NaN and
out-of-order data, tracks mode and armed state, and turns LOCAL_POSITION_NED + ATTITUDE into
a :class:`Pose` (time from the autopilot's own ``time_boot_ms``). Distance-sensor messages
become the paper's point set (bearings clockwise, as MAVLink's) and expire when stale.
"""

from __future__ import annotations

import collections
import logging
import math
from dataclasses import dataclass, field
from typing import Any

from vfmav.geo import Home, to_ned
from vfmav.mavlink import codec as mc
from vfmav.sectors import Sector, sector_points
from vfmav.traffic import Track

log = logging.getLogger(__name__)
ATTITUDE_MAX_AGE_S = 0.25
"""A pose is built only with an ATTITUDE at most this much older than the position."""
RESTART_BACKSTEP_S = 5.0
"""time_boot_ms going back by more than this is an autopilot restart, not reordering."""
NON_AUTOPILOT_TYPES = {
    mc.mav.MAV_TYPE_GCS,
    mc.MAV_TYPE_ONBOARD_CONTROLLER,
    mc.mav.MAV_TYPE_GIMBAL,
    mc.mav.MAV_TYPE_ADSB,
    mc.mav.MAV_TYPE_CAMERA,
}


@dataclass(slots=True)
class Pose:
    """A fresh vehicle pose in local NED, SI units; ``t_s`` is autopilot time."""

    t_s: float
    x_m: float
    y_m: float
    heading_rad: float
    vx_m_s: float
    vy_m_s: float
    yaw_rate_rad_s: float = 0.0
    """ATTITUDE.yawspeed (rad/s, + = turning right) with the heading."""
    attitude_t_s: float | None = None
    """The autopilot time of the ATTITUDE the heading and yaw rate come from."""

    @property
    def speed_m_s(self) -> float:
        """Forward (signed) speed: the velocity along the heading."""
        return self.vx_m_s * math.cos(self.heading_rad) + self.vy_m_s * math.sin(self.heading_rad)


@dataclass
class TelemetryCounters:
    foreign: dict[str, int] = field(default_factory=dict)
    rejected_nan: int = 0
    out_of_order: int = 0
    duplicates: int = 0
    restarts: int = 0
    poses: int = 0
    traffic: int = 0
    """GLOBAL_POSITION_INT of other vehicles taken (:meth:`Telemetry.traffic`)."""
    scans_refused: int = 0
    """OBSTACLE_DISTANCE scans in a frame that is not body-relative (not read)."""


class Telemetry:
    def __init__(self, target_system: int | None = None) -> None:
        self.target_system = target_system
        self.system: int | None = None
        self.component: int | None = None
        self.autopilot_type: int | None = None
        self.custom_mode: int | None = None
        self.armed = False
        self.heartbeats = 0
        self.home: Home | None = None
        """The autopilot's origin (GPS_GLOBAL_ORIGIN): where its local NED's zero is. Not
        HOME_POSITION, which is where it armed (metres away from the origin, often)."""
        self.pose: Pose | None = None
        self._attitude: tuple[float, float, float] | None = None  # (t_s, yaw, yaw rate)
        self._last_pos_t: float | None = None
        self._points: dict[tuple[str, int], tuple[float, list[tuple[float, float]]]] = {}
        self._sectors: dict[int, tuple[float, Sector]] = {}
        self._traffic: dict[int, Track | tuple[float, float, float, float, float]] = {}
        """Other vehicles by system id: placed (a :class:`Track`), or while the origin is
        unknown (our autopilot time when heard, lat, lon (deg), vn, ve (m/s))."""
        self.counters = TelemetryCounters()
        self._vehicles: set[int] = set()
        """Other systems whose autopilot heartbeat was heard (a shared link's vehicles)."""
        self.scans = 0
        """OBSTACLE_DISTANCE scans taken (a new one since the last step is a fresh scan)."""
        self.restarted = False
        self.statustexts: list[str] = []
        self.loop_delay_s: float | None = None
        self._timesyncs: collections.deque[int] = collections.deque(maxlen=16)
        """The ``ts1`` of our recent TIMESYNC requests (one a second: longer than the longest
        ``loop_delay_max_s``): only their answers are ours."""
        self.delay_fresh = False
        """:attr:`loop_delay_s` was just measured (by an answer to our own request)."""

    # -- identity ---------------------------------------------------------------------------
    def _from_autopilot(self, msg: Any) -> bool:
        src, comp = msg.get_srcSystem(), msg.get_srcComponent()
        if self.system is None:
            if msg.get_type() != "HEARTBEAT":
                return False
            if self.target_system is not None and src != self.target_system:
                return self._foreign(msg)
            if msg.autopilot == mc.MAV_AUTOPILOT_INVALID or msg.type in NON_AUTOPILOT_TYPES:
                return False
            self.system, self.component = src, comp
            self.autopilot_type = int(msg.autopilot)
            log.info("locked onto autopilot system %d component %d", src, comp)
            return True
        if src == self.system and comp == self.component:
            return True
        if src != self.system and msg.get_type() == "GLOBAL_POSITION_INT":
            self._other_vehicle(msg)
            return False
        return self._foreign(msg)

    def _other_vehicle(self, msg: Any) -> None:
        """Another vehicle's position, heard through a router (traffic, not telemetry): kept
        as heard, stamped with our autopilot time of then, and placed in this autopilot's local
        NED about its origin when :meth:`traffic` first reads it."""
        if msg.lat == 0 and msg.lon == 0:  # no fix (the fields are integers: always finite)
            return
        t = self.pose.t_s if self.pose is not None else 0.0
        sysid = int(msg.get_srcSystem())
        # placed when next read (several may come between two poses: only the newest is)
        self._traffic[sysid] = (
            t,
            mc.e7_to_deg(msg.lat),
            mc.e7_to_deg(msg.lon),
            msg.vx / 100.0,
            msg.vy / 100.0,
        )
        self.counters.traffic += 1

    def _placed(self, sysid: int, raw: tuple[float, float, float, float, float]) -> Track:
        assert self.home is not None
        t, lat, lon, vn, ve = raw
        north, east = to_ned(self.home, lat, lon)
        return Track(f"vehicle {sysid}", t, north, east, vn, ve)

    def traffic(self, now_s: float, max_age_s: float) -> list[Track]:
        """The other vehicles heard within ``max_age_s`` of autopilot time, in this
        autopilot's local NED (none while its origin is unknown), each stamped with our
        autopilot time when it was heard."""
        if self.home is None or not self._traffic:
            return []
        out = []
        for sysid, heard in list(self._traffic.items()):
            if not isinstance(heard, Track):
                heard = self._traffic[sysid] = self._placed(sysid, heard)
            if now_s - heard.t_s > max_age_s or heard.t_s > now_s + RESTART_BACKSTEP_S:
                del self._traffic[sysid]
                continue
            out.append(heard)
        return out

    def _foreign(self, msg: Any) -> bool:
        kind = msg.get_type()
        src = msg.get_srcSystem()
        if kind == "HEARTBEAT" and (
            msg.autopilot != mc.MAV_AUTOPILOT_INVALID and msg.type not in NON_AUTOPILOT_TYPES
        ):
            self._vehicles.add(src)  # another vehicle's autopilot
        if kind in ("HEARTBEAT", "COMMAND_ACK", "STATUSTEXT"):
            return False  # a GCS or peer being itself: not telemetry, not a threat
        key = f"{src}/{msg.get_srcComponent()}"
        n = self.counters.foreign.get(key, 0)
        if src in self._traffic or src in self._vehicles:  # another vehicle: a fleet's link
            other = f"system {src}"
            if other not in self.counters.foreign:
                self.counters.foreign[other] = 0
                log.info(
                    "%s, another vehicle, is on this link too (a shared link): only its "
                    "GLOBAL_POSITION_INT is read",
                    other,
                )
            self.counters.foreign[key] = n + 1
            return False
        if n == 0 or n in (10, 1000):
            log.warning(
                "ignoring %s from system %s (not the autopilot %s/%s)",
                msg.get_type(),
                key,
                self.system,
                self.component,
            )
        self.counters.foreign[key] = n + 1
        return False

    def timesync_sent(self, ts1: int) -> None:
        """Our TIMESYNC request with this ``ts1`` went out: its answer will be read."""
        self._timesyncs.append(ts1)

    # -- input ------------------------------------------------------------------------------
    def accept(self, msg: Any) -> Pose | None:
        """Take one message; return a Pose when it makes a fresh one."""
        if not self._from_autopilot(msg):
            return None
        kind = msg.get_type()
        if kind == "HEARTBEAT":
            self.heartbeats += 1
            self.custom_mode = int(msg.custom_mode)
            self.armed = bool(msg.base_mode & mc.MAV_MODE_FLAG_SAFETY_ARMED)
        elif kind == "ATTITUDE":
            yaw = float(msg.yaw)
            if not math.isfinite(yaw):
                self.counters.rejected_nan += 1
                return None
            rate = float(msg.yawspeed)
            t_att = mc.ms_to_s(msg.time_boot_ms)
            if self._attitude is not None and 0.0 < self._attitude[0] - t_att < RESTART_BACKSTEP_S:
                self.counters.out_of_order += 1  # a late frame: the newer attitude stands
                return None
            self._attitude = (
                t_att,
                yaw,
                rate if math.isfinite(rate) else 0.0,
            )
        elif kind == "LOCAL_POSITION_NED":
            return self._position(msg)
        elif kind == "GPS_GLOBAL_ORIGIN":
            lat = msg.latitude
            lon = msg.longitude
            self.home = Home(mc.e7_to_deg(lat), mc.e7_to_deg(lon), msg.altitude / 1000.0)
        elif kind == "DISTANCE_SENSOR":
            sector = mc.distance_sensor_sector(msg)
            if sector is not None:  # a sector that sees nothing clears what it saw
                key = int(msg.id) * 64 + int(msg.orientation)
                self._sectors[key] = (mc.ms_to_s(msg.time_boot_ms), sector)
        elif kind == "OBSTACLE_DISTANCE":
            try:
                pts = mc.obstacle_distance_points(msg)
            except ValueError as exc:  # a frame it cannot read: said the first time, counted
                self.counters.scans_refused += 1
                n = self.counters.scans_refused
                if n == 1 or n % 500 == 0:
                    log.warning("%s (%d such scans so far)", exc, n)
                return None
            t = self.pose.t_s if self.pose is not None else 0.0  # time_usec may be any clock
            self._points[("od", 0)] = (t, pts)
            self.scans += 1
        elif kind == "TIMESYNC" and msg.tc1 != 0 and int(msg.ts1) in self._timesyncs:
            # our request carried the autopilot time of our newest pose (ns); the answer its
            # clock when it arrived: the age of the loop, in the autopilot's own time (an
            # answer to another client's request, on a shared link, is not ours to read)
            ts1 = int(msg.ts1)
            self._timesyncs.remove(ts1)
            delay = (int(msg.tc1) - ts1) / 1e9
            if 0.0 <= delay < 60.0:
                self.loop_delay_s = delay
                self.delay_fresh = True
        elif kind == "STATUSTEXT":
            text = str(msg.text)
            self.statustexts.append(text)
            del self.statustexts[:-20]
            log.info("autopilot says: %s", text)
        return None

    def _position(self, msg: Any) -> Pose | None:
        t = mc.ms_to_s(msg.time_boot_ms)
        values = (msg.x, msg.y, msg.vx, msg.vy)
        if not all(math.isfinite(v) for v in values):
            self.counters.rejected_nan += 1
            return None
        if self._last_pos_t is not None and t <= self._last_pos_t:
            if self._last_pos_t - t > RESTART_BACKSTEP_S:
                self.counters.restarts += 1
                self.restarted = True
                log.warning(
                    "autopilot time went back from %.1f to %.1f s: it restarted",
                    self._last_pos_t,
                    t,
                )
                self._attitude = None
                self._points.clear()
                self._sectors.clear()
                self.custom_mode = None  # unknown until its next heartbeat
                self.armed = False
            elif t == self._last_pos_t:
                self.counters.duplicates += 1  # the same instant again: not fresh
                return None
            else:
                self.counters.out_of_order += 1
                return None
        self._last_pos_t = t
        if self._attitude is None or abs(t - self._attitude[0]) > ATTITUDE_MAX_AGE_S:
            return None
        self.pose = Pose(
            t,
            float(msg.x),
            float(msg.y),
            self._attitude[1],
            float(msg.vx),
            float(msg.vy),
            self._attitude[2],
            self._attitude[0],
        )
        self.counters.poses += 1
        return self.pose

    def scan_points(self, now_s: float, max_age_s: float) -> list[tuple[float, float]]:
        """The OBSTACLE_DISTANCE points not older than ``max_age_s`` (range_m, bearing_rad
        clockwise)."""
        out: list[tuple[float, float]] = []
        for t, pts in self._points.values():
            if now_s - t <= max_age_s:
                out.extend(pts)
        return out

    def sectors(self, now_s: float, max_age_s: float) -> list[Sector]:
        """The latest DISTANCE_SENSOR reading of each sensor, not older than ``max_age_s``."""
        return [s for t, s in self._sectors.values() if now_s - t <= max_age_s]

    def obstacle_points(self, now_s: float, max_age_s: float) -> list[tuple[float, float]]:
        """Every point not older than ``max_age_s``: the scan's, and each sector reading spread
        over its field of view (:func:`vfmav.sectors.sector_points`)."""
        out = self.scan_points(now_s, max_age_s)
        for s in self.sectors(now_s, max_age_s):
            out.extend(sector_points(s))
        return out
