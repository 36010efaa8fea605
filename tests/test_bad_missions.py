"""Bad mission inputs, table-driven: each is one line on stderr naming the file and the dotted
field, exit status 2, no traceback, and nothing written (``--out`` is never created)."""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import NamedTuple

import pytest

from vfmav import mission


class Bad(NamedTuple):
    """One row: a mission text (plus CLI arguments), the field the error must name right after
    the file name ("" for none), and words the message must contain; ``files`` are written
    beside the mission (a ``reference.file``), and ``source`` is the file the error names."""

    id: str
    text: str
    field: str
    words: str
    args: tuple[str, ...] = ()
    files: tuple[tuple[str, str | bytes], ...] = ()
    source: str = "m.yaml"


SIM = "sim: {duration_s: 1, rate_hz: 10}\n"
BASE = "reference: {segments: [{duration_s: 1, speed_m_s: 5}]}\n" + SIM
"""A tiny good mission (1 s at 10 Hz); rows add one mistake to it."""
NO_FC = "guidance: {k: 0.2, c: 1, centripetal: false}\n"


def ref(body: str) -> str:
    """A mission whose ``reference`` is the flow mapping ``body``."""
    return "reference: " + body + "\n" + SIM


def segs(*segments: str) -> str:
    """A mission whose reference is a curve of the given flow-mapping segments."""
    return ref("{segments: [" + ", ".join(segments) + "]}")


def yaw(expression: str) -> str:
    """A one-segment curve whose yaw rate is ``expression`` (double-quoted in YAML)."""
    return segs('{duration_s: 1, speed_m_s: 5, yaw_rate_rad_s: "' + expression + '"}')


def waypoints(points: str, extra: str = "") -> str:
    return ref("{mode: path, shape: waypoints, speed_m_s: 2, waypoints_m: " + points + extra + "}")


TRIANGLE = "[[0, 0], [10, 0], [0, 10]]"
DEG = "[[-35.3632, 149.1652], [-35.3628, 149.1652]]"

# -- reference.file: a good .plan and .waypoints file, each row one mistake in them -----------
LAT, LON = -35.363261, 149.165230  # sitl.home
PLAN_YAML = "reference: {file: p.plan}\n" + SIM
WPL_YAML = "reference: {file: p.waypoints}\n" + SIM


def plan_item(command: int = 16, lat: object = LAT, lon: object = LON, **over: object) -> dict:
    """A SimpleItem: a NAV_WAYPOINT at (lat, lon) unless told otherwise."""
    item = {"type": "SimpleItem", "command": command, "frame": 3, "autoContinue": True}
    item["params"] = [0, 0, 0, None, lat, lon, 0]
    return {**item, **over}


SPEED = plan_item(178, 0, 0, frame=2, params=[1, 2, -1, 0, 0, 0, 0])
GOOD_ITEMS = [SPEED, plan_item(), plan_item(lat=LAT + 0.0002)]


def plan(items: list | None = None, fence: dict | None = None, **top: object) -> str:
    """A .plan's text: a DO_CHANGE_SPEED and a 22 m leg north from home, with replacements."""
    doc: dict = {
        "fileType": "Plan",
        "version": 1,
        "groundStation": "QGroundControl",
        "mission": {"cruiseSpeed": 3, "items": GOOD_ITEMS if items is None else items},
        "geoFence": {"version": 2, "polygons": [], "circles": []} if fence is None else fence,
        "rallyPoints": {"version": 2, "points": []},
    }
    doc.update(top)
    return json.dumps({k: v for k, v in doc.items() if v is not None})


def with_mission(**over: object) -> str:
    return plan(mission={"cruiseSpeed": 3, "items": GOOD_ITEMS, **over})


def fence(polygons: list | None = None, circles: list | None = None) -> dict:
    return {"version": 2, "polygons": polygons or [], "circles": circles or []}


def bad_plan(id: str, text: str, field: str, words: str, yaml: str = PLAN_YAML) -> Bad:
    """A row whose .plan is ``text``; the error names p.plan and ``field``."""
    return Bad(id, yaml, field, words, files=(("p.plan", text),), source="p.plan")


WPL_HOME = "0\t1\t0\t16\t0\t0\t0\t0\t-35.363261\t149.165230\t584\t1"
WPL_SPEED = "1\t0\t2\t178\t1\t2\t-1\t0\t0\t0\t0\t1"
WPL_WP1 = "2\t0\t3\t16\t0\t0\t0\t0\t-35.363261\t149.165230\t0\t1"
WPL_WP2 = "3\t0\t3\t16\t0\t0\t0\t0\t-35.363061\t149.165230\t0\t1"


def wpl(*rows: str, header: str = "QGC WPL 110") -> str:
    return "\n".join([header, *rows]) + "\n"


GOOD_WPL = (WPL_HOME, WPL_SPEED, WPL_WP1, WPL_WP2)


def bad_wpl(id: str, text: str, field: str, words: str, yaml: str = WPL_YAML) -> Bad:
    """A row whose .waypoints is ``text``; the error names p.waypoints and ``field``."""
    return Bad(id, yaml, field, words, files=(("p.waypoints", text),), source="p.waypoints")


FILE_ROWS = [
    # -- the file itself, named from the mission -------------------------------------------
    Bad(
        "file_missing",
        "reference: {file: nosuch.plan}\n" + SIM,
        "reference.file",
        "cannot read nosuch.plan: No such file or directory",
    ),
    Bad(
        "file_of_another_kind",
        "reference: {file: p.kml}\n" + SIM,
        "reference.file",
        "must end in .plan (QGroundControl) or .waypoints",
        files=(("p.kml", "<kml/>"),),
    ),
    bad_plan("plan_not_utf8", b'{"fileType": "Plan\xff"}', "", "not UTF-8 text"),
    # -- .plan: the document ---------------------------------------------------------------
    bad_plan("plan_bad_json", '{"fileType": "Plan",\n "mission": {', "line 2", "bad JSON"),
    bad_plan("plan_top_level_list", "[1, 2]", "", "expected a JSON object at the top level"),
    bad_plan("plan_wrong_file_type", plan(fileType="Mission"), "fileType", 'expected "Plan"'),
    bad_plan("plan_wrong_version", plan(version=2), "version", "only version 1 plans"),
    bad_plan("plan_no_mission", plan(mission=None), "mission", "expected an object, got null"),
    bad_plan("plan_no_items", plan([]), "mission.items", "no mission items"),
    bad_plan("plan_items_not_a_list", plan(items={}), "mission.items", "expected a list"),
    bad_plan(
        "plan_cruise_speed_negative",
        with_mission(cruiseSpeed=-3),
        "mission.cruiseSpeed",
        "must be > 0 and <= 1000 m/s (got -3)",
    ),
    # -- .plan: items ----------------------------------------------------------------------
    bad_plan(
        "plan_item_without_params",
        plan([SPEED, {k: v for k, v in plan_item().items() if k != "params"}, plan_item()]),
        "item 2: params",
        "missing (param1..param7)",
    ),
    bad_plan(
        "plan_item_five_params",
        plan([SPEED, plan_item(params=[0, 0, 0, 0, LAT]), plan_item()]),
        "item 2: params",
        "expected a list of 7 numbers, got 5 values",
    ),
    bad_plan(
        "plan_param_is_text",
        plan([SPEED, plan_item(lat="north"), plan_item()]),
        "item 2: params[4] (latitude)",
        "expected a number or null, got str",
    ),
    bad_plan(
        "plan_latitude_out_of_range",
        plan([SPEED, plan_item(), plan_item(lat=91)]),
        "item 3: params[4] (latitude)",
        "latitude must be within -90..90 (got 91)",
    ),
    bad_plan(
        "plan_longitude_out_of_range",
        plan([SPEED, plan_item(lon=-181), plan_item()]),
        "item 2: params[5] (longitude)",
        "longitude must be within -180..180 (got -181)",
    ),
    bad_plan(
        "plan_latitude_nan",
        plan([SPEED, plan_item(lat=math.nan), plan_item()]),
        "item 2: params[4] (latitude)",
        "must be a number, not NaN or null",
    ),
    bad_plan(
        "plan_longitude_null",
        plan([SPEED, plan_item(), plan_item(lon=None)]),
        "item 3: params[5] (longitude)",
        "must be a number, not NaN or null",
    ),
    bad_plan(
        "plan_one_waypoint",
        plan([SPEED, plan_item(), plan_item(22)]),
        "mission.items",
        "at least two MAV_CMD_NAV_WAYPOINT items (got 1)",
    ),
    bad_plan(
        "plan_speed_zero",
        plan([plan_item(178, 0, 0, frame=2, params=[1, 0, -1, 0, 0, 0, 0]), *GOOD_ITEMS[1:]]),
        "item 1: params[1] (speed)",
        "must be > 0 and <= 1000 m/s, or -1 for no change (got 0)",
    ),
    bad_plan(
        "plan_speed_too_high",
        plan([*GOOD_ITEMS, plan_item(178, 0, 0, frame=2, params=[1, 5000, -1, 0, 0, 0, 0])]),
        "item 4: params[1] (speed)",
        "(got 5000)",
    ),
    bad_plan(
        "plan_item_type_unknown",
        plan([SPEED, plan_item(type="FancyItem"), plan_item()]),
        "item 2: type",
        "expected SimpleItem or ComplexItem, got 'FancyItem'",
    ),
    bad_plan(
        "plan_command_is_text",
        plan([SPEED, plan_item(command="16"), plan_item()]),
        "item 2: command",
        "expected a whole number, got str",
    ),
    bad_plan(
        "plan_waypoint_in_a_local_frame",
        plan([SPEED, plan_item(frame=1), plan_item()]),
        "item 2: frame",
        "a waypoint must be in a global frame (0, 3, 5, 6, 10, 11), got 1",
    ),
    # -- .plan: the geofence -----------------------------------------------------------------
    bad_plan(
        "fence_polygon_two_vertices",
        plan(fence=fence([{"inclusion": False, "polygon": [[LAT, LON], [LAT + 1e-4, LON]]}])),
        "geoFence.polygons[0].polygon",
        "a polygon needs at least three vertices, got 2",
    ),
    bad_plan(
        "fence_polygon_in_a_line",
        plan(
            fence=fence(
                [
                    {
                        "inclusion": False,
                        "polygon": [[LAT, LON], [LAT + 1e-4, LON], [LAT + 2e-4, LON]],
                    }
                ]
            )
        ),
        "geoFence.polygons[0].polygon",
        "the vertices enclose no area",
    ),
    bad_plan(
        "fence_polygon_without_inclusion",
        plan(fence=fence([{"polygon": [[LAT, LON], [LAT + 1e-4, LON], [LAT, LON + 1e-4]]}])),
        "geoFence.polygons[0].inclusion",
        "expected true or false, got null",
    ),
    bad_plan(
        "fence_vertex_out_of_range",
        plan(fence=fence([{"inclusion": True, "polygon": [[LAT, LON], [LAT, 200], [95, LON]]}])),
        "geoFence.polygons[0].polygon[1][1] (longitude)",
        "longitude must be within -180..180 (got 200)",
    ),
    bad_plan(
        "fence_circle_radius_zero",
        plan(
            fence=fence(
                circles=[{"inclusion": False, "circle": {"center": [LAT, LON], "radius": 0}}]
            )
        ),
        "geoFence.circles[0].circle.radius",
        "must be > 0 m (got 0)",
    ),
    bad_plan(
        "fence_circle_radius_negative",
        plan(
            fence=fence(
                circles=[{"inclusion": True, "circle": {"center": [LAT, LON], "radius": -5}}]
            )
        ),
        "geoFence.circles[0].circle.radius",
        "must be > 0 m (got -5)",
    ),
    bad_plan(
        "fence_circle_without_centre",
        plan(fence=fence(circles=[{"inclusion": False, "circle": {"radius": 5}}])),
        "geoFence.circles[0].circle.center",
        "expected [latitude, longitude], got null",
    ),
    bad_plan(
        "fence_start_outside_inclusion",
        plan(
            fence=fence(
                circles=[
                    {"inclusion": True, "circle": {"center": [LAT + 0.001, LON], "radius": 50}}
                ]
            )
        ),
        "geoFence.circles[0]",
        "the vehicle starts outside this inclusion fence",
    ),
    # -- .waypoints ------------------------------------------------------------------------
    bad_wpl(
        "wpl_other_version",
        wpl(*GOOD_WPL, header="QGC WPL 120"),
        "line 1: header",
        "only version 110",
    ),
    bad_wpl(
        "wpl_no_header",
        wpl(*GOOD_WPL, header="waypoints"),
        "line 1: header",
        "expected 'QGC WPL 110'",
    ),
    bad_wpl("wpl_no_items", wpl(), "", "no mission items after the header"),
    bad_wpl(
        "wpl_a_waypoint_twice",  # the file's, not the mission's reference
        wpl(WPL_HOME, WPL_SPEED, WPL_WP1, WPL_WP1.replace("2\t0", "3\t0", 1), WPL_WP2),
        "",
        "waypoints 0 and 1 coincide",
    ),
    bad_wpl(
        "wpl_eleven_columns",
        wpl(WPL_HOME, WPL_SPEED, WPL_WP1.rsplit("\t", 1)[0], WPL_WP2),
        "item 2",
        "expected 12 tab-separated fields",
    ),
    bad_wpl(
        "wpl_latitude_is_text",
        wpl(WPL_HOME, WPL_SPEED, WPL_WP1.replace("-35.363261", "south"), WPL_WP2),
        "item 2: latitude",
        "expected a number, got 'south'",
    ),
    bad_wpl(
        "wpl_command_not_whole",
        wpl(WPL_HOME, WPL_SPEED, WPL_WP1, WPL_WP2.replace("\t16\t", "\t16.5\t")),
        "item 3: command",
        "expected a whole number, got '16.5'",
    ),
    bad_wpl(
        "wpl_longitude_nan",
        wpl(WPL_HOME, WPL_SPEED, WPL_WP1, WPL_WP2.replace("149.165230", "nan")),
        "item 3: longitude",
        "must be a number, not NaN or null",
    ),
    bad_wpl(
        "wpl_latitude_out_of_range",
        wpl(WPL_HOME, WPL_SPEED, WPL_WP1.replace("-35.363261", "-95"), WPL_WP2),
        "item 2: latitude",
        "latitude must be within -90..90 (got -95)",
    ),
    bad_wpl("wpl_one_waypoint", wpl(WPL_HOME, WPL_SPEED, WPL_WP1), "", "at least two"),
    bad_wpl(
        "wpl_speed_negative",
        wpl(WPL_HOME, WPL_SPEED.replace("\t2\t", "\t-5\t"), WPL_WP1, WPL_WP2),
        "item 1: param2 (speed)",
        "or -1 for no change (got -5)",
    ),
    Bad(
        "wpl_sets_no_speed",
        WPL_YAML,
        "reference.speed_m_s",
        "p.waypoints sets no speed (no MAV_CMD_DO_CHANGE_SPEED)",
        files=(("p.waypoints", wpl(WPL_HOME, WPL_WP1, WPL_WP2)),),
    ),
    # -- the mission around the file ---------------------------------------------------------
    Bad(
        "file_and_waypoints",
        "reference: {file: p.plan, waypoints_m: [[0, 0], [10, 0]]}\n" + SIM,
        "reference.waypoints_m",
        "give reference.file or the reference's own geometry, not both",
        files=(("p.plan", plan()),),
    ),
    Bad(
        "file_with_a_circle_shape",
        "reference: {file: p.plan, shape: circle}\n" + SIM,
        "reference.shape",
        "must be waypoints with reference.file (got circle)",
        files=(("p.plan", plan()),),
    ),
    Bad(
        "file_as_a_trajectory",
        "reference: {file: p.plan, mode: trajectory}\n" + SIM,
        "reference.mode",
        "must be path with reference.file",
        files=(("p.plan", plan()),),
    ),
    Bad(
        "file_anchored_at_the_start",
        PLAN_YAML + "service: {anchor: start}\n",
        "service.anchor",
        "must be origin with reference.file",
        files=(("p.plan", plan()),),
    ),
]
"""At least 20 rows of ``reference.file`` mistakes (issue 13)."""

ROWS = [
    # -- wrong types ---------------------------------------------------------------------
    Bad("k_is_a_word", BASE + "guidance: {k: fast}\n", "guidance.k", "unknown name 'fast'"),
    Bad("k_has_units", BASE + "guidance: {k: 0.1 1/s2}\n", "guidance.k", "not a valid expr"),
    Bad("k_is_bool", BASE + "guidance: {k: true}\n", "guidance.k", "expected a number, got bool"),
    Bad("k_is_null", BASE + "guidance: {k: null}\n", "guidance.k", "expected a number, got null"),
    Bad(
        "duration_is_list",
        "reference: {segments: [{duration_s: 1}]}\nsim: {duration_s: [1]}\n",
        "sim.duration_s",
        "expected a number, got list",
    ),
    Bad(
        "guidance_is_list", BASE + "guidance: [1, 2]\n", "guidance", "expected a mapping, got list"
    ),
    Bad(
        "vehicle_start_is_list",
        BASE + "vehicle: {start: [0, 0, 0]}\n",
        "vehicle.start",
        "expected a mapping, got list",
    ),
    Bad(
        "centripetal_is_number",
        BASE + "guidance: {centripetal: 1}\n",
        "guidance.centripetal",
        "expected true or false, got int",
    ),
    Bad(
        "avoidance_enabled_is_text",
        BASE + "avoidance: {enabled: on please}\n",
        "avoidance.enabled",
        "expected true or false, got str",
    ),
    Bad(
        "obstacles_is_mapping",
        BASE + "obstacles: {circle: {radius_m: 1}}\n",
        "obstacles",
        "expected a list, got dict",
    ),
    Bad(
        "segments_is_mapping",
        ref("{segments: {duration_s: 1, speed_m_s: 5}}"),
        "reference.segments",
        "expected a list, got dict",
    ),
    Bad(
        "centre_is_mapping",
        BASE + "obstacles: [{circle: {centre_m: {x: 1, y: 2}, radius_m: 1}}]\n",
        "obstacles[0].circle.centre_m",
        "expected a list, got dict",
    ),
    Bad(
        "waypoint_with_three_values",
        waypoints("[[0, 0], [5, 0, 0]]"),
        "reference.waypoints_m[1]",
        "expected 2 values, got 3",
    ),
    Bad(
        "beams_is_a_fraction",
        BASE + "avoidance: {scanner: {beams: 90.5}}\n",
        "avoidance.scanner.beams",
        "expected a whole number, got float",
    ),
    Bad("name_is_a_number", BASE + "name: 5\n", "name", "expected text, got int"),
    # -- NaN and infinity ----------------------------------------------------------------
    Bad("c_is_nan", BASE + "guidance: {c: .nan}\n", "guidance.c", "not NaN"),
    Bad("k_is_inf", BASE + "guidance: {k: .inf}\n", "guidance.k", "must be finite"),
    Bad(
        "start_x_is_minus_inf",
        BASE + "vehicle: {start: {x_m: -.inf}}\n",
        "vehicle.start.x_m",
        "must be finite",
    ),
    Bad(
        "reference_heading_is_nan",
        ref("{start: {heading_rad: .nan}, segments: [{duration_s: 1, speed_m_s: 5}]}"),
        "reference.start.heading_rad",
        "not NaN",
    ),
    Bad(
        "speed_min_is_inf",
        BASE + "vehicle: {limits: {speed_min_m_s: .inf}}\n",
        "vehicle.limits.speed_min_m_s",
        "must be finite",
    ),
    Bad(
        "yaw_rate_is_inf",
        segs("{duration_s: 1, speed_m_s: 5, yaw_rate_rad_s: .inf}"),
        "reference.segments[0].yaw_rate_rad_s",
        "'inf'",
    ),
    Bad(
        "yaw_rate_overflows_to_inf",
        yaw("1e308*10"),
        "reference.segments[0].yaw_rate_rad_s",
        "not finite",
    ),
    # -- gains ---------------------------------------------------------------------------
    Bad("k_zero", BASE + "guidance: {k: 0}\n", "guidance.k", "must be > 0 (got 0)"),
    Bad("k_negative", BASE + "guidance: {k: -1}\n", "guidance.k", "must be > 0 (got -1)"),
    Bad("c_zero", BASE + "guidance: {c: 0}\n", "guidance.c", "must be > 0 (got 0)"),
    Bad("c_negative", BASE + "guidance: {c: -2*sqrt(0.1)}\n", "guidance.c", "must be > 0"),
    Bad("k_o_zero", BASE + "avoidance: {k_o: 0}\n", "avoidance.k_o", "must be > 0 (got 0)"),
    Bad("k_o_negative", BASE + "avoidance: {k_o: -10}\n", "avoidance.k_o", "must be > 0"),
    Bad(
        "detour_negative",
        BASE + "avoidance: {detour_max_m: -1}\n",
        "avoidance.detour_max_m",
        "must be >= 0 (got -1)",
    ),
    Bad(
        "detour_paper_form",
        BASE + "guidance: {form: paper}\navoidance: {detour_max_m: 10}\n",
        "avoidance.detour_max_m",
        "needs guidance.form: autopilot",
    ),
    # -- eq. 16: without Fc the circle's steady offset needs k > omega_r^2 ----------------
    Bad(
        "eq16_trajectory",
        segs("{duration_s: 1, speed_m_s: 5, yaw_rate_rad_s: 0.5}") + NO_FC,
        "guidance.k",
        "k must exceed omega_r^2 = 0.25 (eq. 16) when guidance.centripetal is false",
    ),
    Bad(
        "eq16_k_equal_to_omega_squared",
        segs("{duration_s: 1, speed_m_s: 5, yaw_rate_rad_s: -0.5}")
        + "guidance: {k: 0.25, centripetal: false}\n",
        "guidance.k",
        "k must exceed omega_r^2 = 0.25 (eq. 16)",
    ),
    Bad(
        "eq16_path_expression_peak_in_second_segment",
        ref(
            "{mode: path, segments: [{duration_s: 2, speed_m_s: 5},"
            " {duration_s: 4, speed_m_s: 5, yaw_rate_rad_s: 0.6*sin(pi*(t - 2)/4)}]}"
        )
        + "guidance: {k: 0.3, centripetal: false}\n",
        "guidance.k",
        "omega_r^2 = 0.36 (eq. 16)",
    ),
    Bad(
        "eq16_open_last_segment",
        segs("{duration_s: 0.5, speed_m_s: 5}", "{speed_m_s: 5, yaw_rate_rad_s: 0.5}") + NO_FC,
        "guidance.k",
        "reference.segments[1]",
    ),
    Bad(
        "eq16_circle_path",
        ref("{mode: path, shape: circle, speed_m_s: 5, circle: {radius_m: 10}}") + NO_FC,
        "guidance.k",
        "omega_r^2 = 0.25 (eq. 16)",
    ),
    Bad(
        "eq16_waypoint_corners",
        waypoints("[[0, 0], [20, 0], [20, 20]]", ", corner_radius_m: 2") + NO_FC,
        "guidance.k",
        "omega_r^2 = 1 (eq. 16)",
    ),
    Bad(
        "eq16_by_set",
        segs("{duration_s: 1, speed_m_s: 5, yaw_rate_rad_s: 0.5}") + "guidance: {k: 0.2}\n",
        "guidance.k",
        "when guidance.centripetal is false",
        ("--set", "guidance.centripetal=false"),
    ),
    # -- unknown keys, at several depths -------------------------------------------------
    Bad("unknown_top_key", BASE + "simulation: {rate_hz: 10}\n", "simulation", "unknown key"),
    Bad("unknown_guidance_key", BASE + "guidance: {kk: 1}\n", "guidance.kk", "unknown key"),
    Bad(
        "unknown_key_three_deep",
        BASE + "guidance: {nlgl: {l1: 10}}\n",
        "guidance.nlgl.l1",
        "unknown key (known: l1_m)",
    ),
    Bad(
        "unknown_key_in_a_segment",
        segs("{duration_s: 1, speed_m_s: 5, omega: 0.1}"),
        "reference.segments[0].omega",
        "unknown key",
    ),
    Bad(
        "unknown_key_in_an_obstacle",
        BASE + "obstacles: [{circle: {center_m: [0, 0], radius_m: 1}}]\n",
        "obstacles[0].circle.center_m",
        "unknown key",
    ),
    Bad(
        "unknown_key_in_a_sensor",
        BASE + "sitl: {distance_sensors: [{orientation: 0}, {orient: 1}]}\n",
        "sitl.distance_sensors[1].orient",
        "unknown key",
    ),
    # -- empty paths ---------------------------------------------------------------------
    Bad("empty_file", "", "reference.segments", "a curve needs at least one segment"),
    Bad("no_segments", ref("{segments: []}"), "reference.segments", "at least one segment"),
    Bad("one_waypoint", waypoints("[[0, 0]]"), "reference.waypoints_m", "at least two"),
    Bad("empty_waypoint_list", waypoints("[]"), "reference.waypoints_m", "at least two"),
    Bad(
        "one_waypoint_in_degrees",
        ref("{mode: path, shape: waypoints, speed_m_s: 2, waypoints_deg: [[-35.36, 149.16]]}"),
        "reference.waypoints_deg",
        "at least two",
    ),
    Bad(
        "empty_circle_path",
        ref("{mode: path, shape: circle, speed_m_s: 5}"),
        "reference.circle",
        "needs centre_m and radius_m",
    ),
    Bad(
        "circle_path_without_speed",
        ref("{mode: path, shape: circle, circle: {radius_m: 10}}"),
        "reference.speed_m_s",
        "must be > 0 for a circle path",
    ),
    Bad(
        "trajectory_on_waypoints",
        ref("{mode: trajectory, shape: waypoints, waypoints_m: " + TRIANGLE + "}"),
        "reference.shape",
        "a trajectory must be a curve",
    ),
    # -- segments and waypoint geometry --------------------------------------------------
    Bad(
        "zero_duration_segment",
        segs("{duration_s: 0, speed_m_s: 5}"),
        "reference.segments[0].duration_s",
        "must be > 0 (got 0)",
    ),
    Bad(
        "negative_duration_segment",
        segs("{duration_s: 1, speed_m_s: 5}", "{duration_s: -2, speed_m_s: 5}"),
        "reference.segments[1].duration_s",
        "must be > 0 (got -2)",
    ),
    Bad(
        "open_segment_not_last",
        segs("{speed_m_s: 5}", "{duration_s: 1, speed_m_s: 5}"),
        "reference.segments[0].duration_s",
        "only the last segment",
    ),
    Bad(
        "segments_already_fill_the_mission",
        segs("{duration_s: 5, speed_m_s: 5}", "{speed_m_s: 5}"),
        "reference.segments[1].duration_s",
        "already fill sim.duration_s",
    ),
    Bad(
        "zero_length_curve",
        segs("{duration_s: 1, speed_m_s: 0}"),
        "reference.segments",
        "the curve has no length",
    ),
    Bad(
        "coincident_waypoints",
        waypoints("[[0, 0], [0, 0], [5, 0]]"),
        "reference",
        "waypoints 0 and 1 coincide",
    ),
    Bad(
        "corner_radius_does_not_fit",
        waypoints("[[0, 0], [10, 0], [10, 10]]", ", corner_radius_m: 50"),
        "reference",
        "does not fit at waypoint 1",
    ),
    Bad(
        "waypoints_in_metres_and_degrees",
        waypoints(TRIANGLE, ", waypoints_deg: [[-35.36, 149.16], [-35.37, 149.16]]"),
        "reference.waypoints_deg",
        "not both",
    ),
    Bad(
        "waypoint_latitude_out_of_range",
        ref("{mode: path, shape: waypoints, speed_m_s: 2, waypoints_deg: [[0, 0], [91, 0]]}"),
        "reference.waypoints_deg[1]",
        "latitude must be within",
    ),
    # -- absurd rates ----------------------------------------------------------------------
    Bad(
        "sim_rate_zero", BASE + "", "sim.rate_hz", "must be > 0 (got 0)", ("--set", "sim.rate_hz=0")
    ),
    Bad(
        "sim_rate_negative",
        "reference: {segments: [{duration_s: 1}]}\nsim: {rate_hz: -50}\n",
        "sim.rate_hz",
        "must be > 0 (got -50)",
    ),
    Bad(
        "sim_rate_1e9",
        "reference: {segments: [{duration_s: 1}]}\nsim: {rate_hz: 1e9}\n",
        "sim.rate_hz",
        "must be <= 1000 (got 1e+09)",
    ),
    Bad(
        "too_many_steps",
        "reference: {segments: [{duration_s: 1}]}\nsim: {rate_hz: 1000, duration_s: 1e6}\n",
        "sim.duration_s",
        "too many steps",
    ),
    Bad(
        "physics_rate_too_low",
        BASE + "sitl: {physics_rate_hz: 1}\n",
        "sitl.physics_rate_hz",
        "must be >= 10 (got 1)",
    ),
    Bad(
        "physics_rate_too_high",
        BASE + "sitl: {physics_rate_hz: 1e6}\n",
        "sitl.physics_rate_hz",
        "must be <= 5000",
    ),
    # -- expressions that try to reach Python -----------------------------------------------
    Bad(
        "expr_import_os_system",
        yaw("__import__('os').system('x')"),
        "reference.segments[0].yaw_rate_rad_s",
        "only the functions sin cos tan exp sqrt abs may be called",
    ),
    Bad("expr_open_file", BASE + "guidance: {k: \"open('f')\"}\n", "guidance.k", "may be called"),
    Bad("expr_attribute", BASE + "guidance: {c: pi.real}\n", "guidance.c", "Attribute is not"),
    Bad(
        "expr_dunder_attribute",
        yaw("(1).__class__"),
        "reference.segments[0].yaw_rate_rad_s",
        "Attribute is not allowed",
    ),
    Bad(
        "expr_lambda",
        yaw("(lambda: t)()"),
        "reference.segments[0].yaw_rate_rad_s",
        "may be called",
    ),
    Bad(
        "expr_comprehension",
        yaw("[t for t in [1]]"),
        "reference.segments[0].yaw_rate_rad_s",
        "ListComp is not allowed",
    ),
    Bad(
        "expr_unknown_name",
        yaw("x*t"),
        "reference.segments[0].yaw_rate_rad_s",
        "unknown name 'x' (allowed: t, pi)",
    ),
    Bad("expr_t_in_a_constant", BASE + "guidance: {k: t}\n", "guidance.k", "(allowed: pi)"),
    Bad(
        "expr_text_constant",
        yaw("'a'"),
        "reference.segments[0].yaw_rate_rad_s",
        "only numbers are allowed",
    ),
    Bad(
        "expr_bitwise_operator",
        yaw("t ^ 2"),
        "reference.segments[0].yaw_rate_rad_s",
        "operator BitXor is not allowed",
    ),
    Bad(
        "expr_too_long",
        BASE + "guidance: {k: " + "+".join(["1"] * 300) + "}\n",
        "guidance.k",
        "longer than 500 characters",
    ),
    # -- expressions that cannot be evaluated ---------------------------------------------
    Bad(
        "expr_divide_by_zero",
        yaw("1/(t-t)"),
        "reference.segments[0].yaw_rate_rad_s",
        "cannot be evaluated",
    ),
    Bad("expr_sqrt_of_minus_one", BASE + "guidance: {c: sqrt(-1)}\n", "guidance.c", "cannot be"),
    Bad("expr_overflow", BASE + "guidance: {k: 9.0**9**9}\n", "guidance.k", "cannot be evaluated"),
    Bad(
        "expr_fails_late_in_second_segment",
        segs("{duration_s: 1}", "{duration_s: 2, yaw_rate_rad_s: sqrt(2.5 - t)}"),
        "reference.segments[1].yaw_rate_rad_s",
        "cannot be evaluated",
    ),
    # -- the file itself -------------------------------------------------------------------
    Bad("top_level_list", "- reference\n- sim\n", "", "expected a mapping at the top level"),
    Bad("top_level_text", "just some words\n", "", "expected a mapping at the top level"),
    Bad("yaml_unclosed_bracket", BASE + "guidance: {k: [1\n", "line 4", "bad YAML"),
    Bad("yaml_tab_indent", "sim:\n\trate_hz: 10\n", "line 2", "bad YAML"),
    Bad(
        "name_is_a_path",
        BASE + "name: ../escaped\n",
        "name",
        "must be usable as a file name",
    ),
    # -- obstacles and sensors ---------------------------------------------------------------
    Bad(
        "obstacle_circle_and_polygon",
        BASE + "obstacles: [{circle: {radius_m: 1}, polygon: {vertices_m: " + TRIANGLE + "}}]\n",
        "obstacles[0]",
        "exactly one of circle or polygon",
    ),
    Bad("obstacle_empty", BASE + "obstacles: [{}]\n", "obstacles[0]", "exactly one of"),
    Bad(
        "polygon_two_vertices",
        BASE + "obstacles: [{circle: {radius_m: 1}}, {polygon: {vertices_m: [[0, 0], [1, 1]]}}]\n",
        "obstacles[1].polygon.vertices_m",
        "at least three vertices",
    ),
    Bad(
        "inclusion_two_vertices",
        BASE + "obstacles: [{inclusion: {vertices_m: [[-5, -5], [5, 5]]}}]\n",
        "obstacles[0].inclusion.vertices_m",
        "at least three vertices",
    ),
    Bad(
        "inclusion_on_a_line",
        BASE + "obstacles: [{inclusion: {vertices_m: [[-5, -5], [0, 0], [5, 5]]}}]\n",
        "obstacles[0].inclusion.vertices_m",
        "enclose no area",
    ),
    Bad(
        "inclusion_and_circle",
        BASE + "obstacles: [{circle: {radius_m: 1}, inclusion: {vertices_m: " + TRIANGLE + "}}]\n",
        "obstacles[0]",
        "exactly one of circle or polygon (exclusion) or inclusion (got circle and inclusion)",
    ),
    Bad(
        "inclusion_start_outside",
        BASE + "obstacles: [{inclusion: {vertices_m: [[10, -5], [20, -5], [20, 5], [10, 5]]}}]\n",
        "obstacles[0].inclusion.vertices_m",
        "the vehicle starts outside this inclusion fence",
    ),
    Bad(
        "obstacle_radius_zero",
        BASE + "obstacles: [{circle: {radius_m: 0}}]\n",
        "obstacles[0].circle.radius_m",
        "must be > 0",
    ),
    Bad(
        "distance_sensor_orientation_9",
        BASE + "sitl: {distance_sensors: [{orientation: 9}]}\n",
        "sitl.distance_sensors[0].orientation",
        "must be 0..7",
    ),
    Bad(
        "distance_sensor_min_above_max",
        BASE + "sitl: {distance_sensors: [{min_m: 50, max_m: 10}]}\n",
        "sitl.distance_sensors[0].min_m",
        "must be below max_m",
    ),
    Bad(
        "obstacle_distance_bins_100",
        BASE + "sitl: {obstacle_distance: {bins: 100}}\n",
        "sitl.obstacle_distance.bins",
        "must be 1..72 (got 100)",
    ),
    Bad(
        "obstacle_distance_over_360",
        BASE + "sitl: {obstacle_distance: {bins: 72, increment_deg: 10}}\n",
        "sitl.obstacle_distance.increment_deg",
        "exceeds 360",
    ),
    # -- vehicle and choices -----------------------------------------------------------------
    Bad(
        "speed_min_above_speed_max",
        BASE + "vehicle: {limits: {speed_min_m_s: 5, speed_max_m_s: 2}}\n",
        "vehicle.limits.speed_min_m_s",
        "is above speed_max_m_s",
    ),
    Bad(
        "yaw_rate_max_zero",
        BASE + "vehicle: {limits: {yaw_rate_max_rad_s: 0}}\n",
        "vehicle.limits.yaw_rate_max_rad_s",
        "must be > 0",
    ),
    Bad(
        "ackermann_without_a_radius",
        BASE + "vehicle: {steering: ackermann}\n",
        "vehicle.limits.turn_radius_min_m",
        "must be > 0 for steering: ackermann",
    ),
    Bad(
        "unknown_steering",
        BASE + "vehicle: {steering: tank}\n",
        "vehicle.steering",
        "must be one of unicycle, skid, ackermann",
    ),
    Bad(
        "zero_lateral_limit",
        BASE + "vehicle: {limits: {lateral_accel_max_m_s2: 0}}\n",
        "vehicle.limits.lateral_accel_max_m_s2",
        "must be > 0",
    ),
    Bad(
        "negative_creep",
        BASE + "guidance: {creep_speed_m_s: -1}\n",
        "guidance.creep_speed_m_s",
        "must be >= 0",
    ),
    Bad(
        "negative_lag",
        BASE + "vehicle: {lags: {speed_tau_s: -1}}\n",
        "vehicle.lags.speed_tau_s",
        "must be >= 0",
    ),
    Bad(
        "unknown_preset",
        BASE + "vehicle: {preset: ardupilot-plane}\n",
        "vehicle.preset",
        "must be one of ideal, ardupilot-rover",
    ),
    Bad(
        "preset_not_text",
        BASE + "vehicle: {preset: [ardupilot-rover]}\n",
        "vehicle.preset",
        "must be one of",
    ),
    Bad(
        "preset_block_not_a_mapping",
        BASE + "vehicle: {preset: ardupilot-rover, inner_loop: 3}\n",
        "vehicle.inner_loop",
        "expected a mapping",
    ),
    Bad(
        "negative_dead_time_over_a_preset",
        BASE + "vehicle: {preset: ardupilot-rover, inner_loop: {yaw_dead_time_s: -0.1}}\n",
        "vehicle.inner_loop.yaw_dead_time_s",
        "must be >= 0",
    ),
    Bad(
        "zero_yaw_gain",
        BASE + "vehicle: {inner_loop: {yaw_gain: 0}}\n",
        "vehicle.inner_loop.yaw_gain",
        "must be > 0",
    ),
    Bad(
        "heading_bias_out_of_range",
        BASE + "vehicle: {estimate: {heading_bias_rad: 4}}\n",
        "vehicle.estimate.heading_bias_rad",
        "must be <= 3.14159",
    ),
    Bad(
        "old_sitl_noise_block",
        BASE + "sitl: {noise: {position_m: 0.1}}\n",
        "sitl.noise",
        "unknown key",
    ),
    Bad(
        "unknown_form",
        BASE + "guidance: {form: real}\n",
        "guidance.form",
        "must be one of autopilot, paper",
    ),
    Bad(
        "zero_speed_band",
        BASE + "guidance: {speed_band_m_s: 0}\n",
        "guidance.speed_band_m_s",
        "must be > 0",
    ),
    Bad(
        "unknown_law",
        BASE + "guidance: {law: pid}\n",
        "guidance.law",
        "must be one of vf, nlgl, pure-pursuit",
    ),
    # -- --set -------------------------------------------------------------------------------
    Bad("set_unknown_key", BASE, "guidance.nope", "unknown key", ("--set", "guidance.nope=1")),
    Bad("set_unknown_section", BASE, "nosuch", "unknown key", ("--set", "nosuch.k=1")),
    Bad(
        "set_below_a_number",
        BASE,
        "sim.rate_hz.x",
        "cannot be set",
        ("--set", "sim.rate_hz.x=1"),
    ),
    Bad(
        "set_missing_segment",
        BASE,
        "reference.segments.3.speed_m_s",
        "cannot be set",
        ("--set", "reference.segments.3.speed_m_s=1"),
    ),
    Bad("set_without_value", BASE, "--set", "expected dotted.key=value", ("--set", "guidance.k")),
    Bad("set_bad_value", BASE, "guidance.k", "must be > 0 (got -2)", ("--set", "guidance.k=-2")),
    # -- values that would let a vehicle do harm quietly, or could not be built ---------------
    Bad(
        "zero_safety_distance",  # the repulsion would be off, the run a success
        BASE + "avoidance: {enabled: true, d_saf_m: 0}\n",
        "avoidance.d_saf_m",
        "must be > 0",
    ),
    Bad(
        "scanner_shorter_than_the_safety_distance",
        BASE + "avoidance: {enabled: true, d_saf_m: 5, scanner: {range_m: 1}}\n",
        "avoidance.scanner.range_m",
        "must be above avoidance.d_saf_m",
    ),
    Bad(
        "degrees_anchored_at_the_start",  # the start's rotation would turn geographic points
        ref("{mode: path, shape: waypoints, speed_m_s: 2, waypoints_deg: " + DEG + "}")
        + "service: {anchor: start}\n",
        "service.anchor",
        "its positions are geographic",
    ),
    Bad(
        "complex_power",
        BASE,
        "guidance.c",
        "is not a real number",
        ("--set", "guidance.c=(-8)**(1/3)"),
    ),
    Bad(
        "complex_power_of_t",
        yaw("(-1)**t"),
        "reference.segments[0].yaw_rate_rad_s",
        "is not a real number",
    ),
    Bad(
        "path_of_a_billion_metres",  # a stray zero (or a latitude's sign)
        waypoints("[[0, 0], [1e9, 0]]"),
        "reference",
        "more than 1,000,000",
    ),
    Bad(
        "spacing_of_a_nanometre",
        waypoints(TRIANGLE, ", spacing_m: 1e-9"),
        "reference",
        "more than 1,000,000",
    ),
    Bad("negative_seed", BASE, "sim.seed", "must be >= 0", ("--set", "sim.seed=-1")),
    Bad("negative_sitl_seed", BASE, "sitl.seed", "must be >= 0", ("--set", "sitl.seed=-1")),
    Bad(
        "huge_integer",
        BASE,
        "guidance.k",
        "too large a number",
        ("--set", "guidance.k=" + "9" * 400),
    ),
    Bad(
        "not_one_step",
        BASE,
        "sim.rate_hz",
        "is not one step",
        ("--set", "sim.rate_hz=0.001"),
    ),
    Bad(
        "loop_warning_above_its_stop",
        BASE + "service: {loop_delay_warn_s: 0.5, loop_delay_max_s: 0.25}\n",
        "service.loop_delay_warn_s",
        "is above loop_delay_max_s",
    ),
    Bad(
        "zero_top_speed",
        BASE + "vehicle: {limits: {speed_max_m_s: 0}}\n",
        "vehicle.limits.speed_max_m_s",
        "must be > 0",
    ),
    Bad(
        "start_inside_a_circle_obstacle",
        BASE + "obstacles: [{circle: {centre_m: [1, 0], radius_m: 2}}]\n",
        "obstacles[0].circle",
        "the vehicle starts inside this obstacle",
    ),
    Bad(
        "start_inside_a_polygon_obstacle",
        BASE + "obstacles: [{polygon: {vertices_m: [[-1, -1], [1, -1], [1, 1], [-1, 1]]}}]\n",
        "obstacles[0].polygon.vertices_m",
        "the vehicle starts inside this obstacle",
    ),
    Bad("key_given_twice", BASE + "name: a\nname: b\n", "line 4", "key 'name' given twice"),
    Bad(
        "heading_in_degrees",
        BASE + "vehicle: {start: {heading_rad: 90}}\n",
        "vehicle.start.heading_rad",
        "more than a turn: degrees?",
    ),
    Bad(
        "set_a_negative_index",  # Python's last item: no place to name
        BASE + "obstacles: [{circle: {centre_m: [50, 0], radius_m: 2}}]\n",
        "obstacles.-1.circle.radius_m",
        "cannot be set",
        ("--set", "obstacles.-1.circle.radius_m=1"),
    ),
    Bad("name_too_long", BASE + "name: " + "a" * 101 + "\n", "name", "1-100 characters"),
    *FILE_ROWS,
]


def sim(
    tmp_path: Path, text: str, *args: str, files: tuple[tuple[str, str | bytes], ...] = ()
) -> subprocess.CompletedProcess[str]:
    """Write ``m.yaml`` (and ``files``) into ``tmp_path`` and run ``vfmav sim m.yaml --out out``
    there."""
    (tmp_path / "m.yaml").write_text(text, encoding="utf-8")
    for name, content in files:
        if isinstance(content, bytes):
            (tmp_path / name).write_bytes(content)
        else:
            (tmp_path / name).write_text(content, encoding="utf-8")
    return subprocess.run(
        [sys.executable, "-m", "vfmav.cli", "sim", "m.yaml", "--out", "out", *args],
        capture_output=True,
        text=True,
        cwd=tmp_path,
        timeout=60,
    )


def test_the_table_is_large_and_its_ids_are_unique() -> None:
    assert len(ROWS) >= 35
    assert len(FILE_ROWS) >= 20
    assert len({row.id for row in ROWS}) == len(ROWS)


def test_the_base_mission_is_good(tmp_path: Path) -> None:
    # the control: every row is this mission plus one mistake
    r = sim(tmp_path, BASE)
    assert r.returncode == 0, r.stderr
    assert list((tmp_path / "out").glob("*.csv"))


Run = tuple[Path, subprocess.CompletedProcess[str]]


@pytest.fixture(scope="module")
def runs(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Run]:
    """Every row run once, a few at a time (each run is mostly interpreter start-up)."""
    folders = {row.id: tmp_path_factory.mktemp(row.id) for row in ROWS}
    with ThreadPoolExecutor(max_workers=(os.cpu_count() or 1) + 2) as pool:
        done = pool.map(
            lambda row: sim(folders[row.id], row.text, *row.args, files=row.files), ROWS
        )
        return {row.id: (folders[row.id], r) for row, r in zip(ROWS, done, strict=True)}


@pytest.mark.parametrize("row", ROWS, ids=[row.id for row in ROWS])
def test_bad_mission_is_one_line_exit_2_and_nothing_written(runs: dict[str, Run], row: Bad) -> None:
    tmp_path, r = runs[row.id]
    assert "Traceback" not in r.stderr, r.stderr
    lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1, r.stderr
    line = lines[0]
    head = f"vfmav: error: {row.source}: " + (f"{row.field}: " if row.field else "")
    assert line.startswith(head), line
    assert row.words in line, line
    assert r.returncode == 2, line
    assert r.stdout == ""
    written = sorted(["m.yaml", *(name for name, _ in row.files)])
    assert sorted(p.name for p in tmp_path.iterdir()) == written  # no out/, nothing else


# -- what the new checks must still let through (in-process: fast) --------------------------
def load(tmp_path: Path, text: str, *overrides: str) -> mission.Mission:
    p = tmp_path / "m.yaml"
    p.write_text(text, encoding="utf-8")
    return mission.load(p, overrides)


@pytest.mark.parametrize(
    "text",
    [
        # eq. 16 holds: k just above omega_r^2
        segs("{duration_s: 1, speed_m_s: 5, yaw_rate_rad_s: 0.5}")
        + "guidance: {k: 0.26, centripetal: false}\n",
        # Fc on: no condition on k
        segs("{duration_s: 1, speed_m_s: 5, yaw_rate_rad_s: 0.5}") + "guidance: {k: 0.01}\n",
        # a reference turning on the spot (speed 0) has no circle to hold
        segs("{duration_s: 1, speed_m_s: 0, yaw_rate_rad_s: 1}", "{duration_s: 1, speed_m_s: 5}")
        + NO_FC,
        # collinear waypoints with a corner radius: no arc, no omega_r
        waypoints("[[0, 0], [10, 0], [20, 0]]", ", corner_radius_m: 1") + NO_FC,
        # waypoints in degrees alone are a waypoint path
        ref("{mode: path, shape: waypoints, speed_m_s: 2, waypoints_deg: [[0, 0], [0.001, 0]]}"),
        BASE + "name: rover-7_test.v2\n",
    ],
    ids=["eq16_k_above", "fc_on", "turn_on_the_spot", "collinear_corners", "deg_only", "name"],
)
def test_good_missions_still_load(tmp_path: Path, text: str) -> None:
    load(tmp_path, text)


FLEET = "configs/fleet_head_on.yaml"


@pytest.mark.parametrize(
    ("args", "head", "words"),
    [
        (("sim", "bin.yaml"), "bin.yaml: ", "not UTF-8 text"),
        (("fleet-demo", "bin.yaml"), "bin.yaml: ", "not UTF-8 text"),
        (("sim", FLEET, "--set", "name=../escaped"), f"{FLEET}: name: ", "file name"),
        (
            ("sim", FLEET, "--set", "vehicles.0.name=a/b"),
            f"{FLEET}: vehicles[0].name: ",
            "file name",
        ),
        (("sim", FLEET, "--set", "duration_s=1e9"), f"{FLEET}: duration_s: ", "must be <= 1e+06"),
        (("sim", FLEET, "--set", "home.lat_deg=95"), f"{FLEET}: home.lat_deg: ", "-90..90"),
        (
            ("sim", "auto.yaml"),
            "auto.yaml: vehicles[0].mission.reference.source: autopilot: ",
            "no autopilot mission",
        ),
        (("demo", "configs/paper_line.yaml", "--speedup", "nan"), "--speedup nan: ", "finite"),
        (("fleet-demo", FLEET, "--speedup", "inf"), "--speedup inf: ", "finite"),
    ],
    ids=[
        "mission_not_utf8",
        "fleet_not_utf8",
        "fleet_name_a_path",
        "vehicle_name_a_path",
        "fleet_duration",
        "fleet_home",
        "fleet_vehicle_autopilot_mission",
        "speedup_nan",
        "fleet_speedup_inf",
    ],
)
def test_bad_fleets_and_options_are_one_line_exit_2(
    tmp_path: Path, args: tuple[str, ...], head: str, words: str
) -> None:
    (tmp_path / "bin.yaml").write_bytes(b"\xff\xfe")
    (tmp_path / "auto.yaml").write_text(
        "vehicles:\n  - {name: a, mission: {name: a, reference: {source: autopilot}}}\n"
    )
    root = Path(__file__).resolve().parent.parent
    argv = [str(root / a) if a.startswith("configs/") else a for a in args]
    r = subprocess.run(
        [sys.executable, "-m", "vfmav.cli", *argv, "--out", "out"],
        capture_output=True,
        text=True,
        cwd=tmp_path,
        timeout=120,
    )
    lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and "Traceback" not in r.stderr, r.stderr[-2000:]
    line = lines[0].replace(str(root) + "/", "")
    assert line.startswith(f"vfmav: error: {head}"), line
    assert words in line and r.returncode == 2, line
    assert not (tmp_path / "out").exists()


def test_a_system_id_out_of_range_is_refused() -> None:
    r = subprocess.run(
        [
            sys.executable,
            "-m",
            "vfmav.cli",
            "run",
            "configs/paper_line.yaml",
            "--connect",
            "tcp:127.0.0.1:9",
            "--target-system",
            "300",
        ],
        capture_output=True,
        text=True,
        cwd=Path(__file__).resolve().parent.parent,
        timeout=60,
    )
    assert r.returncode == 2 and "Traceback" not in r.stderr
    assert "--target-system: a MAVLink system id is 1..255, got 300" in r.stderr
