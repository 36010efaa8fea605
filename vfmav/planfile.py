"""Missions from ground-station files: QGroundControl ``.plan`` and QGC WPL 110 ``.waypoints``.

:func:`read` turns a file into a :class:`Plan`: the waypoint path in degrees (every
MAV_CMD_NAV_WAYPOINT in order), the speed the file sets (the first MAV_CMD_DO_CHANGE_SPEED;
a ``.plan``'s ``mission.cruiseSpeed`` beside it) and, from a ``.plan``, the geofence's
polygons and circles (:class:`Fence`, in degrees). Items the service cannot fly (loiters,
take-off, RTL, other DO_ commands, complex items, rally points, later speed changes) are
named in :attr:`Plan.notes` and skipped; they are never errors.

Items are numbered as the autopilot numbers them: 0 is home (a ``.plan``'s
``plannedHomePosition``, a ``.waypoints`` file's first row, ArduPilot's convention), the
first mission item 1 (in a ``.plan``, the first entry of ``mission.items``). Home is neither
a waypoint nor the origin of the local frame. Every error is one :class:`PlanError`, whose
text is one line: ``FILE: item N: field: what is wrong``.

:func:`fence_obstacles` projects the fence into the world's obstacles about an origin (the
same one as the waypoints): inclusion polygons are :class:`~vfmav.world.Inclusion`,
exclusion polygons :class:`~vfmav.world.Polygon`, exclusion circles
:class:`~vfmav.world.Circle`, and an inclusion circle the inclusion polygon of
:data:`INCLUSION_CIRCLE_SIDES` vertices on its circle (the free space a little smaller than
the circle's, never larger). Pure: reads the one file, no other I/O.
"""

from __future__ import annotations

import dataclasses
import json
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from vfmav.geo import Home, to_ned
from vfmav.world import Circle, Inclusion, Obstacle, Polygon

MAV_CMD_NAV_WAYPOINT = 16
MAV_CMD_DO_CHANGE_SPEED = 178
GLOBAL_FRAMES = (0, 3, 5, 6, 10, 11)
"""MAV_FRAME_GLOBAL, _GLOBAL_RELATIVE_ALT, their _INT forms and _GLOBAL_TERRAIN_ALT(_INT):
the frames whose x, y are latitude and longitude."""
SPEED_NO_CHANGE = (-1.0, -2.0)
"""DO_CHANGE_SPEED's param2 values that set no speed (-1 no change, -2 the default)."""
SPEED_MAX_M_S = 1000.0
INCLUSION_CIRCLE_SIDES = 64
"""An inclusion circle becomes this regular polygon inscribed in it: at most
1 - cos(pi / 64) = 0.12 % of the radius inside the circle."""
PLAN_SUFFIXES = (".plan",)
WPL_SUFFIXES = (".waypoints", ".txt")
WPL_HEADER = "QGC WPL 110"
WPL_COLUMNS = (
    "index",
    "current",
    "frame",
    "command",
    "param1",
    "param2",
    "param3",
    "param4",
    "latitude",
    "longitude",
    "altitude",
    "autocontinue",
)


class PlanError(ValueError):
    """A mission file is wrong; ``str()`` is one line naming the file, item and field."""

    def __init__(self, source: str, where: str, message: str) -> None:
        self.source, self.where, self.message = source, where, message
        super().__init__(f"{source}: {where}: {message}" if where else f"{source}: {message}")


@dataclass(frozen=True)
class Fence:
    """One geofence zone in degrees: a polygon (``vertices_deg``, (lat, lon) each) or a
    circle (``centre_deg``, ``radius_m``); ``inclusion``: its inside is the free space (else
    its inside is taken). ``where``: the file and entry it came from, for messages."""

    inclusion: bool
    vertices_deg: tuple[tuple[float, float], ...] = ()
    centre_deg: tuple[float, float] | None = None
    radius_m: float = 0.0
    where: str = ""


@dataclass(frozen=True)
class Plan:
    """What a file gives: the path; the first DO_CHANGE_SPEED's speed (None without one)
    and the item it is in; a ``.plan``'s ``mission.cruiseSpeed`` (None when absent); the
    fence; and what was skipped (one line each)."""

    source: str
    waypoints_deg: tuple[tuple[float, float], ...]
    speed_m_s: float | None
    speed_from: str
    cruise_speed_m_s: float | None
    fences: tuple[Fence, ...]
    notes: tuple[str, ...]


def command_name(command: int) -> str:
    """``MAV_CMD_NAV_LOITER_UNLIM (17)``, or ``MAV_CMD 12345`` for one MAVLink does not know."""
    try:
        from pymavlink.dialects.v20 import ardupilotmega as dialect

        return f"{dialect.enums['MAV_CMD'][command].name} ({command})"
    except (ImportError, KeyError):
        return f"MAV_CMD {command}"


def read(path: str | Path) -> Plan:
    """Read a ``.plan`` or a ``.waypoints`` (``.txt``) file. Raises OSError when it cannot be
    read, ValueError for a name of neither kind, :class:`PlanError` for what is in it."""
    p = Path(path)
    suffix = p.suffix.lower()
    if suffix not in PLAN_SUFFIXES + WPL_SUFFIXES:
        raise ValueError(
            "must end in .plan (QGroundControl) or .waypoints or .txt (QGC WPL 110), "
            f"got {p.name!r}"
        )
    raw = p.read_bytes()
    source = str(path)
    try:
        text = raw.decode("utf-8-sig")
    except UnicodeDecodeError as exc:
        raise PlanError(source, "", f"not UTF-8 text (byte {exc.start})") from None
    if suffix in PLAN_SUFFIXES:
        return _Reader(source).plan(text)
    return _Reader(source).waypoints(text)


ITEM_FIELDS = ("param1", "param2", "param3", "param4", "x", "y", "z")
FENCE_INCLUSION_VERTEX, FENCE_EXCLUSION_VERTEX = 5001, 5002
FENCE_INCLUSION_CIRCLE, FENCE_EXCLUSION_CIRCLE = 5003, 5004
FENCE_RETURN_POINT = 5000


def from_autopilot(
    source: str, mission: Sequence[Any], fence: Sequence[Any], home_first: bool
) -> Plan:
    """A :class:`Plan` from the autopilot's own lists (MISSION_ITEM_INT messages as the
    mission protocol downloads them): the mission, read as a file's items (``home_first``:
    item 0 is home, ArduPilot's convention), and the fence (polygon vertices 5001/5002 in
    runs of ``param1`` vertices, circles 5003/5004 of radius ``param1``)."""
    r = _Reader(source)
    items = []
    for msg in mission:
        n = int(msg.seq)
        if home_first and n == 0:
            continue
        frame = int(msg.frame)
        scale = 1e-7 if frame in GLOBAL_FRAMES else 1.0  # MISSION_ITEM_INT: degrees * 1e7
        params = (
            float(msg.param1), float(msg.param2), float(msg.param3), float(msg.param4),
            float(msg.x) * scale, float(msg.y) * scale, float(msg.z),
        )  # fmt: skip
        items.append(_Item(n, int(msg.command), frame, params, lambda j: ITEM_FIELDS[j]))
    fences: list[Fence] = []
    i = 0
    while i < len(fence):
        f = fence[i]
        cmd, where = int(f.command), f"{source}: fence item {int(f.seq)}"
        lat, lon = float(f.x) * 1e-7, float(f.y) * 1e-7
        if cmd in (FENCE_INCLUSION_VERTEX, FENCE_EXCLUSION_VERTEX):
            count = int(f.param1)
            run = fence[i : i + count]
            if count < 3 or len(run) < count or any(int(v.command) != cmd for v in run):
                raise r.fail(
                    f"fence item {int(f.seq)}: param1 (vertex count)",
                    f"a polygon needs {count} vertices of command {cmd} from here, "
                    f"and at least 3 (got {len(run)})",
                )
            vertices = tuple((float(v.x) * 1e-7, float(v.y) * 1e-7) for v in run)
            fences.append(Fence(cmd == FENCE_INCLUSION_VERTEX, vertices, None, 0.0, where))
            i += count
            continue
        if cmd in (FENCE_INCLUSION_CIRCLE, FENCE_EXCLUSION_CIRCLE):
            if not float(f.param1) > 0.0:
                raise r.fail(f"fence item {int(f.seq)}: param1 (radius)", "must be > 0 m")
            inc = cmd == FENCE_INCLUSION_CIRCLE
            fences.append(Fence(inc, (), (lat, lon), float(f.param1), where))
        elif cmd != FENCE_RETURN_POINT:
            r.note(f"fence item {int(f.seq)}", f"{command_name(cmd)} is not a fence: skipped")
        i += 1
    return r.result(items, "mission", None, fences)


def fence_obstacles(fences: Sequence[Fence], home: Home) -> tuple[Obstacle, ...]:
    """The world's obstacles of a file's fence, projected about ``home`` (local NED, m)."""
    out: list[Obstacle] = []
    for f in fences:
        if f.centre_deg is None:
            poly = Polygon(tuple(to_ned(home, lat, lon) for lat, lon in f.vertices_deg))
            out.append(Inclusion(poly) if f.inclusion else poly)
            continue
        cx, cy = to_ned(home, *f.centre_deg)
        if not f.inclusion:
            out.append(Circle(cx, cy, f.radius_m))
            continue
        n = INCLUSION_CIRCLE_SIDES
        ring = tuple(
            (
                cx + f.radius_m * math.cos(2 * math.pi * i / n),
                cy + f.radius_m * math.sin(2 * math.pi * i / n),
            )
            for i in range(n)
        )
        out.append(Inclusion(Polygon(ring)))
    return tuple(out)


# -- reading -------------------------------------------------------------------------------
def _type_name(value: object) -> str:
    return "null" if value is None else type(value).__name__


@dataclass(frozen=True)
class _Item:
    """One mission item in either format: ``params`` are param1..param7 (NaN for a null),
    ``field(i)`` the name of param i (0-based) in the file."""

    n: int
    command: int
    frame: int
    params: tuple[float, ...]
    field: Callable[[int], str]
    skip: str = ""
    """Set for an item skipped whatever its command (a complex item): the line naming it."""


class _Reader:
    def __init__(self, source: str) -> None:
        self.source = source
        self.notes: list[str] = []

    def fail(self, where: str, message: str) -> PlanError:
        return PlanError(self.source, where, message)

    def note(self, where: str, message: str) -> None:
        self.notes.append(f"{self.source}: {where}: {message}")

    # -- .plan (JSON) ------------------------------------------------------------------
    def plan(self, text: str) -> Plan:
        try:
            doc = json.loads(text)
        except json.JSONDecodeError as exc:
            raise self.fail(f"line {exc.lineno}", f"bad JSON: {exc.msg}") from None
        if not isinstance(doc, dict):
            raise self.fail("", f"expected a JSON object at the top level, got {_type_name(doc)}")
        if doc.get("fileType") != "Plan":
            raise self.fail(
                "fileType", f'expected "Plan" (a QGroundControl plan), got {doc.get("fileType")!r}'
            )
        if "version" in doc and doc["version"] != 1:
            raise self.fail("version", f"only version 1 plans are read, got {doc['version']!r}")
        mission = doc.get("mission")
        if not isinstance(mission, dict):
            raise self.fail("mission", f"expected an object, got {_type_name(mission)}")
        items = mission.get("items")
        if not isinstance(items, list):
            raise self.fail("mission.items", f"expected a list, got {_type_name(items)}")
        if not items:
            raise self.fail("mission.items", "no mission items")
        cruise: float | None = None
        if mission.get("cruiseSpeed") is not None:
            cruise = self.speed("mission.cruiseSpeed", mission["cruiseSpeed"])
        parsed = [self.plan_item(i + 1, raw) for i, raw in enumerate(items)]
        fences = self.geofence(doc.get("geoFence"))
        plan = self.result(parsed, "mission.items", cruise, fences)
        rally = doc.get("rallyPoints")
        points = rally.get("points") if isinstance(rally, dict) else None
        for i, _ in enumerate(points if isinstance(points, list) else ()):
            self.note(f"rallyPoints.points[{i}]", "a rally point is not flown: skipped")
        return dataclasses.replace(plan, notes=tuple(self.notes))

    def plan_item(self, n: int, raw: object) -> _Item:
        where = f"item {n}"
        if not isinstance(raw, dict):
            raise self.fail(where, f"expected an object, got {_type_name(raw)}")
        kind = raw.get("type")
        if kind == "ComplexItem":
            what = raw.get("complexItemType", "unnamed")
            return _Item(n, -1, -1, (), str, f"a ComplexItem ({what}) is not flown: skipped")
        if kind != "SimpleItem":
            raise self.fail(f"{where}: type", f"expected SimpleItem or ComplexItem, got {kind!r}")
        command = self.whole(f"{where}: command", raw.get("command"))
        frame = self.whole(f"{where}: frame", raw.get("frame"))
        params = raw.get("params")
        if params is None:
            raise self.fail(f"{where}: params", "missing (param1..param7)")
        if not isinstance(params, list) or len(params) != 7:
            got = f"{len(params)} values" if isinstance(params, list) else _type_name(params)
            raise self.fail(f"{where}: params", f"expected a list of 7 numbers, got {got}")
        names = {4: " (latitude)", 5: " (longitude)", 6: " (altitude)"}

        def name(j: int) -> str:
            return f"params[{j}]{names.get(j, '')}"

        values = []
        for j, v in enumerate(params):
            if v is None:  # QGroundControl writes NaN (unset) as null
                values.append(math.nan)
            elif isinstance(v, bool) or not isinstance(v, int | float):
                raise self.fail(
                    f"{where}: {name(j)}", f"expected a number or null, got {_type_name(v)}"
                )
            else:
                values.append(float(v))
        return _Item(n, command, frame, tuple(values), name)

    def geofence(self, fence: object) -> list[Fence]:
        if fence is None:
            return []
        if not isinstance(fence, dict):
            raise self.fail("geoFence", f"expected an object, got {_type_name(fence)}")
        out: list[Fence] = []
        polygons = fence.get("polygons", [])
        if not isinstance(polygons, list):
            raise self.fail("geoFence.polygons", f"expected a list, got {_type_name(polygons)}")
        for i, raw in enumerate(polygons):
            where = f"geoFence.polygons[{i}]"
            if not isinstance(raw, dict):
                raise self.fail(where, f"expected an object, got {_type_name(raw)}")
            inclusion = self.flag(f"{where}.inclusion", raw.get("inclusion"))
            vertices = raw.get("polygon")
            if not isinstance(vertices, list):
                raise self.fail(f"{where}.polygon", f"expected a list, got {_type_name(vertices)}")
            if len(vertices) < 3:
                raise self.fail(
                    f"{where}.polygon",
                    f"a polygon needs at least three vertices, got {len(vertices)}",
                )
            pts = tuple(self.position(f"{where}.polygon[{j}]", v) for j, v in enumerate(vertices))
            if abs(_area_m2(pts)) < 1e-6:
                raise self.fail(f"{where}.polygon", "the vertices enclose no area")
            out.append(Fence(inclusion, pts, where=f"{self.source}: {where}"))
        circles = fence.get("circles", [])
        if not isinstance(circles, list):
            raise self.fail("geoFence.circles", f"expected a list, got {_type_name(circles)}")
        for i, raw in enumerate(circles):
            where = f"geoFence.circles[{i}]"
            if not isinstance(raw, dict):
                raise self.fail(where, f"expected an object, got {_type_name(raw)}")
            inclusion = self.flag(f"{where}.inclusion", raw.get("inclusion"))
            circle = raw.get("circle")
            if not isinstance(circle, dict):
                raise self.fail(f"{where}.circle", f"expected an object, got {_type_name(circle)}")
            centre = self.position(f"{where}.circle.center", circle.get("center"))
            radius = self.number(f"{where}.circle.radius", circle.get("radius"))
            if not 0.0 < radius <= 1e6:
                raise self.fail(f"{where}.circle.radius", f"must be > 0 m (got {radius:g})")
            out.append(Fence(inclusion, (), centre, radius, f"{self.source}: {where}"))
        return out

    # -- .waypoints (QGC WPL 110) ----------------------------------------------------------
    def waypoints(self, text: str) -> Plan:
        lines = text.splitlines()
        header = lines[0].strip() if lines else ""
        if header != WPL_HEADER:
            shown = header if len(header) <= 40 else header[:40] + "..."
            if header.startswith("QGC WPL"):
                raise self.fail("line 1: header", f"only version 110 is read, got {shown!r}")
            raise self.fail("line 1: header", f"expected {WPL_HEADER!r}, got {shown!r}")
        rows = [(k + 2, ln) for k, ln in enumerate(lines[1:]) if ln.strip()]
        if not rows:
            raise self.fail("", "no mission items after the header")
        parsed: list[_Item] = []
        for n, (_line, ln) in enumerate(rows):
            where = f"item {n}"
            cells = ln.split()  # tab-separated; spaces are read too
            if len(cells) != len(WPL_COLUMNS):
                raise self.fail(
                    where,
                    f"expected {len(WPL_COLUMNS)} tab-separated fields "
                    f"({' '.join(WPL_COLUMNS)}), got {len(cells)}",
                )
            whole = {
                c: self.whole(f"{where}: {c}", cells[k], text=True)
                for k, c in enumerate(WPL_COLUMNS)
                if k < 4 or k == 11
            }
            params = tuple(
                self.number(f"{where}: {WPL_COLUMNS[k]}", cells[k], text=True, nan=True)
                for k in range(4, 11)
            )
            if n == 0:
                continue  # home, in ArduPilot's convention: not a waypoint
            parsed.append(
                _Item(n, whole["command"], whole["frame"], params, lambda j: WPL_COLUMNS[4 + j])
            )
        return self.result(parsed, "", None, [])

    # -- both --------------------------------------------------------------------------
    def result(
        self, items: list[_Item], items_where: str, cruise: float | None, fences: list[Fence]
    ) -> Plan:
        path: list[tuple[float, float]] = []
        speed: float | None = None
        speed_from = ""
        for it in items:
            where = f"item {it.n}"
            if it.skip:
                self.note(where, it.skip)
            elif it.command == MAV_CMD_NAV_WAYPOINT:
                if it.frame not in GLOBAL_FRAMES:
                    raise self.fail(
                        f"{where}: frame",
                        f"a waypoint must be in a global frame "
                        f"({', '.join(map(str, GLOBAL_FRAMES))}), got {it.frame}",
                    )
                lat, lon = it.params[4], it.params[5]
                _check_position(
                    self, f"{where}: {it.field(4)}", f"{where}: {it.field(5)}", lat, lon
                )
                path.append((lat, lon))
            elif it.command == MAV_CMD_DO_CHANGE_SPEED:
                kind, value = it.params[0], it.params[1]
                if kind in (2.0, 3.0):
                    self.note(where, "DO_CHANGE_SPEED of a climb or descent speed: skipped")
                    continue
                if value in SPEED_NO_CHANGE:
                    self.note(where, f"DO_CHANGE_SPEED {value:g} (no speed set): skipped")
                    continue
                if math.isnan(value) or not 0.0 < value <= SPEED_MAX_M_S:
                    raise self.fail(
                        f"{where}: {it.field(1)} (speed)",
                        f"must be > 0 and <= {SPEED_MAX_M_S:g} m/s, or -1 for no change "
                        f"(got {value:g})",
                    )
                if speed is None:
                    speed, speed_from = value, where
                else:
                    self.note(
                        where,
                        f"a later DO_CHANGE_SPEED ({value:g} m/s) is not flown: the path keeps "
                        f"{speed:g} m/s from {speed_from}",
                    )
            else:
                self.note(where, f"{command_name(it.command)} is not flown: skipped")
        if len(path) < 2:
            raise self.fail(
                items_where,
                f"a waypoint path needs at least two MAV_CMD_NAV_WAYPOINT items (got {len(path)})",
            )
        return Plan(
            self.source, tuple(path), speed, speed_from, cruise, tuple(fences), tuple(self.notes)
        )

    # -- values ------------------------------------------------------------------------
    def whole(self, where: str, value: object, text: bool = False) -> int:
        if text and isinstance(value, str):
            try:
                return int(value)
            except ValueError:
                raise self.fail(where, f"expected a whole number, got {value!r}") from None
        if isinstance(value, bool) or not isinstance(value, int):
            raise self.fail(where, f"expected a whole number, got {_type_name(value)}")
        return value

    def number(self, where: str, value: object, text: bool = False, nan: bool = False) -> float:
        if text and isinstance(value, str):
            try:
                x = float(value)
            except ValueError:
                raise self.fail(where, f"expected a number, got {value!r}") from None
        elif isinstance(value, bool) or not isinstance(value, int | float):
            raise self.fail(where, f"expected a number, got {_type_name(value)}")
        else:
            x = float(value)
        if math.isnan(x) and not nan:
            raise self.fail(where, "must be a number, not NaN")
        if math.isinf(x):
            raise self.fail(where, "must be finite")
        return x

    def flag(self, where: str, value: object) -> bool:
        if not isinstance(value, bool):
            raise self.fail(where, f"expected true or false, got {_type_name(value)}")
        return value

    def speed(self, where: str, value: object) -> float:
        x = self.number(where, value)
        if not 0.0 < x <= SPEED_MAX_M_S:
            raise self.fail(where, f"must be > 0 and <= {SPEED_MAX_M_S:g} m/s (got {x:g})")
        return x

    def position(self, where: str, value: object) -> tuple[float, float]:
        if not isinstance(value, list) or len(value) != 2:
            got = f"{len(value)} values" if isinstance(value, list) else _type_name(value)
            raise self.fail(where, f"expected [latitude, longitude], got {got}")
        lat = self.number(f"{where}[0] (latitude)", value[0])
        lon = self.number(f"{where}[1] (longitude)", value[1])
        _check_position(self, f"{where}[0] (latitude)", f"{where}[1] (longitude)", lat, lon)
        return lat, lon


def _check_position(r: _Reader, lat_where: str, lon_where: str, lat: float, lon: float) -> None:
    if math.isnan(lat):
        raise r.fail(lat_where, "must be a number, not NaN or null")
    if math.isnan(lon):
        raise r.fail(lon_where, "must be a number, not NaN or null")
    if not -90.0 <= lat <= 90.0:
        raise r.fail(lat_where, f"latitude must be within -90..90 (got {lat:g})")
    if not -180.0 <= lon <= 180.0:
        raise r.fail(lon_where, f"longitude must be within -180..180 (got {lon:g})")


def _area_m2(pts: Sequence[tuple[float, float]]) -> float:
    """Signed area (m^2) of a polygon in degrees, projected about its first vertex."""
    home = Home(*pts[0])
    xy = [to_ned(home, lat, lon) for lat, lon in pts]
    return 0.5 * sum(
        xy[i][0] * xy[(i + 1) % len(xy)][1] - xy[(i + 1) % len(xy)][0] * xy[i][1]
        for i in range(len(xy))
    )
