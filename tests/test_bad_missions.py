"""Bad mission inputs, table-driven: each is one line on stderr naming the file and the dotted
field, exit status 2, no traceback, and nothing written (``--out`` is never created)."""

from __future__ import annotations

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
    the file name ("" for none), and words the message must contain."""

    id: str
    text: str
    field: str
    words: str
    args: tuple[str, ...] = ()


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
]


def sim(tmp_path: Path, text: str, *args: str) -> subprocess.CompletedProcess[str]:
    """Write ``m.yaml`` into ``tmp_path`` and run ``vfmav sim m.yaml --out out`` there."""
    (tmp_path / "m.yaml").write_text(text, encoding="utf-8")
    return subprocess.run(
        [sys.executable, "-m", "vfmav.cli", "sim", "m.yaml", "--out", "out", *args],
        capture_output=True,
        text=True,
        cwd=tmp_path,
        timeout=60,
    )


def test_the_table_is_large_and_its_ids_are_unique() -> None:
    assert len(ROWS) >= 35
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
        done = pool.map(lambda row: sim(folders[row.id], row.text, *row.args), ROWS)
        return {row.id: (folders[row.id], r) for row, r in zip(ROWS, done, strict=True)}


@pytest.mark.parametrize("row", ROWS, ids=[row.id for row in ROWS])
def test_bad_mission_is_one_line_exit_2_and_nothing_written(runs: dict[str, Run], row: Bad) -> None:
    tmp_path, r = runs[row.id]
    assert "Traceback" not in r.stderr, r.stderr
    lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1, r.stderr
    line = lines[0]
    head = "vfmav: error: m.yaml: " + (f"{row.field}: " if row.field else "")
    assert line.startswith(head), line
    assert row.words in line, line
    assert r.returncode == 2, line
    assert r.stdout == ""
    assert sorted(p.name for p in tmp_path.iterdir()) == ["m.yaml"]  # no out/, nothing else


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
