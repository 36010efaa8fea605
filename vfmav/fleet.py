"""Fleet files: several vehicles, each with its own mission, sharing one field.

A fleet file is YAML::

    name: fleet_crossing
    description: three rovers whose paths cross
    endpoint: each          # each: one TCP port per vehicle (a router joins them); one: one port
    body_radius_m: 0.5      # each vehicle is a disc: two closer than twice this collide
    duration_s: 40          # every vehicle's mission length
    home: {lat_deg: .., lon_deg: .., alt_m: ..}   # the shared geodetic origin (optional)
    defaults: {...}         # a mission, laid under each vehicle's (blocks merged key by key)
    obstacles: [...]        # obstacles every vehicle's world holds (moving ones too)
    vehicles:
      - name: north
        sysid: 1            # default: its place in the list, from 1
        mission: {...}      # a mission (as a mission file holds), or a mission file's path

Every vehicle's mission is validated as a mission file is; the fleet's obstacles are added to
its own, its ``sitl.home`` is the fleet's (so the vehicles' local NED frames coincide) and its
``sim.duration_s`` the fleet's. ``--set`` overrides whose first key is a fleet key
(:data:`FLEET_KEYS`) change the fleet file; any other applies to every vehicle's mission
(``--set avoidance.vehicles.enabled=false``). Errors are :class:`~vfmav.mission.MissionError`,
one line naming the file and the field (``vehicles[1].mission.reference.speed_m_s``).
"""

from __future__ import annotations

import copy
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import yaml

from vfmav import expr
from vfmav import mission as mission_mod
from vfmav.mission import Mission, MissionError

FLEET_KEYS = (
    "name",
    "description",
    "endpoint",
    "body_radius_m",
    "duration_s",
    "home",
    "defaults",
    "obstacles",
    "vehicles",
)
VEHICLE_KEYS = ("name", "sysid", "mission")


@dataclass(frozen=True)
class FleetVehicle:
    name: str
    sysid: int
    mission: Mission


@dataclass(frozen=True)
class Fleet:
    name: str
    source: str
    vehicles: tuple[FleetVehicle, ...]
    endpoint: Literal["each", "one"]
    body_radius_m: float
    duration_s: float
    description: str = ""


HOME_RANGES = {"lat_deg": (-90.0, 90.0), "lon_deg": (-180.0, 180.0), "alt_m": (-1000.0, 10000.0)}
"""The fleet's ``home``: what each key may be (a mission's ``sitl.home`` takes the same)."""


def is_fleet_file(path: str | Path) -> bool:
    """Whether the YAML file is a fleet file (a top-level ``vehicles`` list), not a mission."""
    try:
        data = mission_mod.load_yaml(Path(path).read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, yaml.YAMLError):
        return False
    return isinstance(data, Mapping) and isinstance(data.get("vehicles"), list)


def _read(path: str | Path, source: str) -> Any:
    try:
        text = Path(path).read_text(encoding="utf-8")
    except OSError as exc:
        raise MissionError(source, "", f"cannot read: {exc.strerror or exc}") from None
    except UnicodeDecodeError as exc:
        raise MissionError(source, "", f"not UTF-8 text (byte {exc.start})") from None
    try:
        return mission_mod.load_yaml(text)
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        at = f"line {mark.line + 1}" if mark is not None else ""
        problem = getattr(exc, "problem", None) or "invalid YAML"
        raise MissionError(source, at, f"bad YAML: {problem}") from None


def _merge(base: Mapping[str, Any], top: Mapping[str, Any]) -> dict[str, Any]:
    """``top`` over ``base``, mappings merged key by key (lists and scalars replaced)."""
    out = copy.deepcopy(dict(base))
    for key, value in top.items():
        if isinstance(value, Mapping) and isinstance(out.get(key), Mapping):
            out[key] = _merge(out[key], value)
        else:
            out[key] = copy.deepcopy(value)
    return out


def _override(data: dict[str, Any], item: str, source: str) -> None:
    key, sep, raw = item.partition("=")
    if not sep or not key:
        raise MissionError(source, "--set", f"expected dotted.key=value, got {item!r}")
    try:
        mission_mod.set_dotted(data, key, raw)
    except (AttributeError, IndexError, ValueError, TypeError):
        raise MissionError(source, key, "cannot be set (no such place in the fleet)") from None


def load(path: str | Path, overrides: Sequence[str] = ()) -> Fleet:
    """Read a fleet file, apply the overrides, validate every vehicle's mission."""
    source = str(path)
    data = _read(path, source)
    if not isinstance(data, dict):
        raise MissionError(source, "", "expected a mapping at the top level")
    mission_overrides = []
    for item in overrides:
        if item.split("=", 1)[0].split(".", 1)[0] in FLEET_KEYS:
            _override(data, item, source)
        else:
            mission_overrides.append(item)
    return from_dict(data, source, Path(path).parent, mission_overrides)


def _fail(source: str, where: str, message: str) -> MissionError:
    return MissionError(source, where, message)


def _number(
    source: str, data: Mapping[str, Any], key: str, default: float, hi: float = math.inf
) -> float:
    value = data.get(key, default)
    if isinstance(value, str):  # as in a mission: 1e9, 2*60
        try:
            value = expr.constant(value)
        except expr.ExpressionError as exc:
            raise _fail(source, key, str(exc)) from None
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise _fail(source, key, f"expected a number, got {type(value).__name__}")
    try:
        finite = math.isfinite(value)
    except OverflowError:  # an integer too large for a float
        finite = False
    if not (finite and value > 0.0):
        raise _fail(source, key, f"must be a finite number > 0 (got {str(value)[:20]})")
    if value > hi:
        raise _fail(source, key, f"must be <= {hi:g} (got {value:g})")
    return float(value)


def from_dict(
    data: Mapping[str, Any],
    source: str = "<fleet>",
    base_dir: Path | None = None,
    mission_overrides: Sequence[str] = (),
) -> Fleet:
    for key in data:
        if key not in FLEET_KEYS:
            raise _fail(source, str(key), f"unknown key (known: {', '.join(FLEET_KEYS)})")
    name = data.get("name", Path(source).stem)
    description = data.get("description", "")
    if not isinstance(name, str) or not isinstance(description, str):
        raise _fail(source, "name" if not isinstance(name, str) else "description", "expected text")
    mission_mod.check_file_name(name, "name", lambda where, msg: _fail(source, where, msg))
    endpoint = data.get("endpoint", "each")
    if endpoint not in ("each", "one"):
        raise _fail(source, "endpoint", f"must be one of each, one (got {endpoint!r})")
    body = _number(source, data, "body_radius_m", 0.5)
    duration = _number(source, data, "duration_s", 60.0, hi=1e6)  # a mission's sim.duration_s
    defaults = data.get("defaults") or {}
    if not isinstance(defaults, Mapping):
        raise _fail(source, "defaults", "expected a mapping (a mission)")
    obstacles = data.get("obstacles") or []
    if not isinstance(obstacles, list):
        raise _fail(source, "obstacles", "expected a list")
    home = data.get("home")
    if home is not None and not isinstance(home, Mapping):
        raise _fail(source, "home", "expected a mapping (lat_deg, lon_deg, alt_m)")
    for key, value in (home or {}).items():  # said here, not as the first vehicle's sitl.home
        lo, hi = HOME_RANGES.get(key, (None, None))
        if lo is None:
            raise _fail(source, f"home.{key}", f"unknown key (known: {', '.join(HOME_RANGES)})")
        ok = isinstance(value, int | float) and not isinstance(value, bool)
        if not (ok and math.isfinite(value) and lo <= value <= hi):
            raise _fail(source, f"home.{key}", f"must be a number within {lo:g}..{hi:g}")
    items = data.get("vehicles")
    if not isinstance(items, list) or not items:
        raise _fail(source, "vehicles", "expected a list of at least one vehicle")
    vehicles: list[FleetVehicle] = []
    names: set[str] = set()
    ids: set[int] = set()
    for i, item in enumerate(items):
        where = f"vehicles[{i}]"
        if not isinstance(item, Mapping):
            raise _fail(source, where, "expected a mapping (name, sysid, mission)")
        for key in item:
            if key not in VEHICLE_KEYS:
                raise _fail(
                    source, f"{where}.{key}", f"unknown key (known: {', '.join(VEHICLE_KEYS)})"
                )
        vname = item.get("name", f"vehicle{i + 1}")
        if not isinstance(vname, str) or not vname:
            raise _fail(source, f"{where}.name", "expected text")
        mission_mod.check_file_name(
            vname, f"{where}.name", lambda where, msg: _fail(source, where, msg)
        )
        if vname in names:
            raise _fail(source, f"{where}.name", f"{vname!r} is already a vehicle's name")
        sysid = item.get("sysid", i + 1)
        if isinstance(sysid, bool) or not isinstance(sysid, int) or not 1 <= sysid <= 255:
            raise _fail(source, f"{where}.sysid", f"must be a whole number 1..255 (got {sysid!r})")
        if sysid in ids:
            raise _fail(source, f"{where}.sysid", f"{sysid} is already a vehicle's system id")
        names.add(vname)
        ids.add(sysid)
        mission_data, mission_source = _mission_data(item.get("mission"), source, where, base_dir)
        merged = _merge(defaults, mission_data)
        merged["obstacles"] = [*(merged.get("obstacles") or []), *copy.deepcopy(obstacles)]
        sim = dict(merged.get("sim") or {})
        sim["duration_s"] = duration
        merged["sim"] = sim
        if home is not None:
            sitl = dict(merged.get("sitl") or {})
            given = sitl.get("home")
            if given is not None and dict(given) != dict(home):
                raise _fail(source, f"{where}.mission.sitl.home", "differs from the fleet's home")
            sitl["home"] = dict(home)
            merged["sitl"] = sitl
        merged.setdefault("name", vname)
        for item_set in mission_overrides:
            _override(merged, item_set, source)
        try:
            m = mission_mod.from_dict(merged, mission_source)
        except MissionError as exc:
            inner = _origin(
                exc.where, where, mission_data, defaults, len(merged["obstacles"]) - len(obstacles)
            )
            if exc.source != source:  # the vehicle's own mission file
                raise MissionError(
                    exc.source, exc.where, f"{exc.message} ({source}: {where})"
                ) from None
            raise MissionError(source, inner, exc.message) from None
        vehicles.append(FleetVehicle(vname, sysid, m))
    homes = {v.mission.sitl.home for v in vehicles}
    if len(homes) > 1:
        raise _fail(source, "home", "the vehicles' missions have different sitl.home: give one")
    return Fleet(name, source, tuple(vehicles), endpoint, body, duration, description)


def _origin(
    field: str,
    where: str,
    own: Mapping[str, Any],
    defaults: Mapping[str, Any],
    own_obstacles: int,
) -> str:
    """Where in the fleet file the merged mission's bad ``field`` was written: the fleet's
    shared ``obstacles`` (after the vehicle's own ``own_obstacles`` in the merged list), its
    ``defaults`` when the vehicle's mission does not give that key, else the vehicle's
    mission (``where``)."""
    if not field:
        return f"{where}.mission"
    head, _, rest = field.partition(".")
    if head.startswith("obstacles[") and head.endswith("]"):
        k = head[len("obstacles[") : -1]
        if k.isdigit() and int(k) >= own_obstacles:
            return f"obstacles[{int(k) - own_obstacles}]" + (f".{rest}" if rest else "")
    elif not _gives(own, field) and _gives(defaults, field):
        return f"defaults.{field}"
    return f"{where}.mission.{field}"


def _gives(data: Mapping[str, Any], field: str) -> bool:
    """Whether ``data`` holds the key path ``field`` (``a.b[2].c``: as far as mappings go)."""
    node: Any = data
    for part in field.split("."):
        key = part.split("[", 1)[0]
        if not isinstance(node, Mapping) or key not in node:
            return False
        node = node[key]
    return True


def _mission_data(
    given: object, source: str, where: str, base_dir: Path | None
) -> tuple[Mapping[str, Any], str]:
    """A vehicle's mission: inline (its errors name the fleet file) or a file's."""
    if isinstance(given, Mapping):
        return given, source
    if isinstance(given, str):
        path = (base_dir or Path(".")) / given
        data = _read(path, str(path))
        if not isinstance(data, Mapping):
            raise MissionError(str(path), "", "expected a mapping at the top level")
        return data, str(path)
    raise _fail(source, f"{where}.mission", "expected a mission (a mapping) or a file's path")
