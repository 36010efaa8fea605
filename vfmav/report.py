"""`vfmav report OUT_DIR`: one self-contained HTML page of the runs in a folder.

A run written with ``--out`` (``vfmav sim``, ``run`` or ``demo``) leaves ``STEM.csv`` (every
step), ``STEM_scene.json`` (what it was flown on: path, obstacles, mission; :func:`write_scene`),
``STEM.json`` (its metrics, when the command wrote them) and ``STEM_sensed.csv`` (the points
its sensors saw). The report draws, for each run, the map (reference, vehicle, obstacles,
sensed points), the errors over time, the forces (spring, drag, centripetal, obstacle), the
commanded against the achieved speed and yaw rate, and its metrics; for the paper's scenarios,
each figure sits beside the claim of the paper it reproduces and what this run measured of
it. The page embeds its figures; the PNGs are written beside it too. Needs matplotlib.
"""

from __future__ import annotations

import base64
import csv
import html
import io
import json
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from vfmav.guidance import Scenario
from vfmav.runlog import sensed_path
from vfmav.world import Circle, Inclusion, Obstacle, Polygon

SCENE_POINTS = 4000
"""The path is written with at most this many vertices."""


class ReportError(Exception):
    """Nothing to report, or a run's files cannot be read: one line for the user."""


def write_scene(scenario: Scenario, law: str, run_csv: Path) -> Path:
    """``STEM_scene.json`` beside ``run_csv``: the mission, the law, the path and the world."""
    path = scenario.path
    step = max(1, len(path.x) // SCENE_POINTS)
    obstacles: list[dict[str, Any]] = []
    for o in scenario.world.obstacles:
        if isinstance(o, Circle):
            obstacles.append(
                {"circle": {"centre_m": [o.centre_x_m, o.centre_y_m], "radius_m": o.radius_m}}
            )
        elif isinstance(o, Inclusion):
            obstacles.append({"inclusion": {"vertices_m": [list(v) for v in o.vertices]}})
        elif isinstance(o, Polygon):
            obstacles.append({"polygon": {"vertices_m": [list(v) for v in o.vertices]}})
    m = scenario.mission
    scene = {
        "mission": m.name,
        "description": m.description,
        "law": law,
        "path_m": [
            [float(x), float(y)] for x, y in zip(path.x[::step], path.y[::step], strict=True)
        ],
        "obstacles": obstacles,
        "d_saf_m": m.avoidance.d_saf_m if m.avoidance.enabled else None,
    }
    out = run_csv.with_name(f"{run_csv.stem}_scene.json")
    out.write_text(json.dumps(scene) + "\n", encoding="utf-8")
    return out


# -- the paper's claims ------------------------------------------------------------------------
@dataclass(frozen=True)
class Claim:
    """What the paper claims for a scenario, and how this run's metrics show it."""

    text: str
    measured: Callable[[dict[str, Any]], str]
    holds: Callable[[dict[str, Any]], bool]
    law: str = "vf"
    """The law of the runs the claim is about."""


def _m(key: str, unit: str = "m") -> Callable[[dict[str, Any]], str]:
    def show(m: dict[str, Any]) -> str:
        v = m.get(key)
        return "-" if v is None else f"{key} {v:.3g} {unit}".rstrip()

    return show


def _below(key: str, limit: float) -> Callable[[dict[str, Any]], bool]:
    return lambda m: m.get(key) is not None and float(m[key]) < limit


def _num(m: dict[str, Any], key: str) -> float:
    """A metric, NaN when it is missing or null."""
    v = m.get(key)
    return math.nan if v is None else float(v)


CLAIMS: dict[str, tuple[Claim, ...]] = {
    "paper_line": (
        Claim(
            "Sec. 3.2, Fig. 6: on a line the error obeys d'' = -k d - c d'; with c >= 2 sqrt(k) "
            "it does not overshoot and goes to 0.",
            _m("final_tracking_error_m"),
            _below("final_tracking_error_m", 0.01),
        ),
    ),
    "paper_circle": (
        Claim(
            "Sec. 3.2, eq. 15: with the centripetal force the error on a circle goes to 0 "
            "(without it a steady offset r omega^2 / (k - omega^2) stays).",
            _m("final_tracking_error_m"),
            _below("final_tracking_error_m", 0.05),
        ),
    ),
    "paper_curve": (
        Claim(
            "Sec. 4.2: on a curve of time-varying curvature Fc keeps the error near 0.",
            _m("final_tracking_error_m"),
            _below("final_tracking_error_m", 0.05),
        ),
    ),
    "paper_path_following": (
        Claim(
            "Sec. 4.4, eq. 20: following the path by its closest point, the virtual force law "
            "stays at about 0 cross-track error where NLGL (L1 = 0.6 r) is over 15 m off.",
            _m("max_cross_track_m"),
            _below("max_cross_track_m", 0.2),
        ),
        Claim(
            "Sec. 4.4, eq. 20: NLGL with L1 = 0.6 r (120 m) on the same path peaks over 15 m "
            "of cross-track error.",
            _m("max_cross_track_m"),
            lambda m: m.get("max_cross_track_m") is not None and m["max_cross_track_m"] > 15.0,
            "nlgl",
        ),
    ),
    "paper_obstacle": (
        Claim(
            "Sec. 4.3: the vehicle passes the obstacle on the side of the smaller angle of view, "
            "never inside it, and regains the curve.",
            lambda m: (
                f"least clearance {_num(m, 'min_obstacle_clearance_m'):.3g} m, "
                f"{m.get('collisions', '-')} collisions, final error "
                f"{_num(m, 'final_tracking_error_m'):.3g} m"
            ),
            lambda m: m.get("collisions") == 0 and _below("final_tracking_error_m", 1.0)(m),
        ),
    ),
}


# -- reading a run -----------------------------------------------------------------------------
@dataclass
class Run:
    stem: str
    cols: dict[str, np.ndarray[Any, Any]]
    scene: dict[str, Any]
    metrics: dict[str, Any]
    sensed: np.ndarray[Any, Any]  # (n, 3): t, x, y
    obstacles: list[Obstacle] = field(default_factory=list)


RUN_COLUMNS = (
    "t_s",
    "x_m",
    "y_m",
    "heading_rad",
    "speed_m_s",
    "spring_x",
    "spring_y",
    "drag_x",
    "drag_y",
    "centripetal_x",
    "centripetal_y",
    "obstacle_lateral",
    "cmd_speed_m_s",
    "cmd_yaw_rate_rad_s",
    "tracking_error_m",
    "cross_track_m",
)
"""The columns of a run's CSV the figures draw (and ``ref_x_m``, ``ref_y_m`` for a scene
without ``path_m``)."""
SENSED_COLUMNS = ("t_s", "x_m", "y_m")
NUMERIC_METRICS = (
    "final_tracking_error_m",
    "max_cross_track_m",
    "min_obstacle_clearance_m",
)
"""The metrics the paper's claims compare: numbers (or null) when present."""


def _read_text(path: Path) -> str:
    try:
        return path.read_text(encoding="utf-8")
    except UnicodeDecodeError as exc:
        raise ReportError(f"{path}: not UTF-8 text (byte {exc.start})") from None
    except OSError as exc:
        raise ReportError(f"{path}: cannot read: {exc.strerror or exc}") from None


def _read_csv(path: Path, columns: Sequence[str]) -> dict[str, np.ndarray[Any, Any]]:
    """The CSV's columns by name; ``columns`` must be among them."""
    text = _read_text(path)
    try:
        rows = list(csv.reader(io.StringIO(text, newline="")))
    except csv.Error as exc:
        raise ReportError(f"{path}: not a run's CSV ({exc})") from None
    if len(rows) < 2:
        raise ReportError(f"{path}: no rows")
    head = rows[0]
    missing = [name for name in columns if name not in head]
    if missing:
        raise ReportError(f"{path}: no column {', '.join(missing)} in its header")
    for i, r in enumerate(rows[1:], start=2):
        if len(r) != len(head):
            raise ReportError(f"{path}: line {i}: {len(r)} cells, its header has {len(head)}")
    try:
        # an empty cell is an infinite value (no obstacle: clearance)
        data = np.array([[float(v) if v else math.inf for v in r] for r in rows[1:]], dtype=float)
    except ValueError as exc:
        raise ReportError(f"{path}: not a run's CSV ({exc})") from None
    return {name: data[:, i] for i, name in enumerate(head)}


def _read_json(path: Path) -> dict[str, Any]:
    """A JSON object (a run's scene or metrics)."""
    text = _read_text(path)
    try:
        data = json.loads(text)
    except json.JSONDecodeError as exc:
        raise ReportError(f"{path}: not JSON ({exc.msg}, line {exc.lineno})") from None
    if not isinstance(data, dict):
        raise ReportError(f"{path}: expected a JSON object, got {type(data).__name__}")
    return data


def _check_scene(path: Path, scene: dict[str, Any]) -> list[Obstacle]:
    """Raise :class:`ReportError` for a scene the figures cannot draw; its obstacles."""
    for key in ("mission", "law", "description"):
        if scene.get(key) is not None and not isinstance(scene[key], str):
            raise ReportError(f"{path}: {key}: expected a string")
    points = scene.get("path_m")
    if points is not None and points != []:
        try:
            shape = np.asarray(points, dtype=float).shape
        except (TypeError, ValueError):
            shape = ()
        if not isinstance(points, list) or len(shape) != 2 or shape[1] != 2:
            raise ReportError(f"{path}: path_m: expected a list of [x, y] points")
    specs = scene.get("obstacles", [])
    if not isinstance(specs, list):
        raise ReportError(f"{path}: obstacles: expected a list")
    out: list[Obstacle] = []
    for i, spec in enumerate(specs):
        try:
            obstacle = _obstacle(spec)
        except (KeyError, TypeError, ValueError, IndexError):
            raise ReportError(
                f"{path}: obstacles.{i}: expected a circle (centre_m, radius_m), polygon or "
                "inclusion (vertices_m)"
            ) from None
        if obstacle is not None:
            out.append(obstacle)
    return out


def _check_metrics(path: Path, metrics: dict[str, Any]) -> None:
    for key in NUMERIC_METRICS:
        v = metrics.get(key)
        if v is not None and (isinstance(v, bool) or not isinstance(v, int | float)):
            raise ReportError(f"{path}: {key}: expected a number, got {v!r}")


def runs_in(folder: Path) -> list[Run]:
    """The runs written in ``folder`` (each ``STEM.csv`` with its ``STEM_scene.json``)."""
    if not folder.is_dir():
        raise ReportError(f"{folder}: not a folder")
    out = []
    for scene_file in sorted(folder.glob("*_scene.json")):
        stem = scene_file.name[: -len("_scene.json")]
        run_csv = folder / f"{stem}.csv"
        if not run_csv.is_file():
            raise ReportError(f"{scene_file}: its run {run_csv.name} is missing")
        scene = _read_json(scene_file)
        obstacles = _check_scene(scene_file, scene)
        metrics_file = folder / f"{stem}.json"
        metrics = _read_json(metrics_file) if metrics_file.is_file() else {}
        _check_metrics(metrics_file, metrics)
        sensed_file = sensed_path(run_csv)
        sensed = np.zeros((0, 3))
        if sensed_file.is_file():
            s = _read_csv(sensed_file, SENSED_COLUMNS)
            sensed = np.column_stack([s["t_s"], s["x_m"], s["y_m"]])
        columns = RUN_COLUMNS if scene.get("path_m") else (*RUN_COLUMNS, "ref_x_m", "ref_y_m")
        out.append(Run(stem, _read_csv(run_csv, columns), scene, metrics, sensed, obstacles))
    if not out:
        raise ReportError(
            f"{folder}: no run to report (a run's --out folder holds STEM.csv and STEM_scene.json)"
        )
    return out


# -- the figures -------------------------------------------------------------------------------
def _obstacle(o: dict[str, Any]) -> Obstacle | None:
    """One of a scene's obstacles, None for a kind the report does not draw (KeyError,
    TypeError, ValueError or IndexError: a damaged one)."""
    from vfmav.world import polygon_from

    if "circle" in o:
        c = o["circle"]
        return Circle(float(c["centre_m"][0]), float(c["centre_m"][1]), float(c["radius_m"]))
    if "inclusion" in o:
        return Inclusion(polygon_from(o["inclusion"]["vertices_m"]))
    if "polygon" in o:
        return polygon_from(o["polygon"]["vertices_m"])
    return None


def _yaw_rate(t: np.ndarray[Any, Any], heading: np.ndarray[Any, Any]) -> np.ndarray[Any, Any]:
    """The achieved yaw rate, from the heading the run logged."""
    if len(t) < 2:
        return np.zeros_like(t)
    rate: np.ndarray[Any, Any] = np.gradient(np.unwrap(heading), t)
    return rate


def figures(run: Run, folder: Path) -> list[tuple[str, Path]]:
    """The run's four PNGs (title, file) in ``folder``."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from vfmav.plot import draw_obstacles

    c = run.cols
    t = c["t_s"]
    out: list[tuple[str, Path]] = []

    def save(fig: Any, name: str, title: str) -> None:
        fig.tight_layout()
        png = folder / f"{run.stem}_report_{name}.png"
        fig.savefig(png, dpi=90)
        plt.close(fig)
        out.append((title, png))

    fig, ax = plt.subplots(figsize=(7.5, 6))
    path = np.asarray(run.scene.get("path_m") or np.column_stack([c["ref_x_m"], c["ref_y_m"]]))
    ax.plot(path[:, 1], path[:, 0], color="0.6", lw=1.5, label="reference")
    ax.plot(c["y_m"], c["x_m"], color="C0", lw=1.2, label=f"vehicle ({run.scene.get('law')})")
    ax.plot(c["y_m"][:1], c["x_m"][:1], "o", color="C0")
    draw_obstacles(ax, run.obstacles)
    if len(run.sensed):
        ax.scatter(run.sensed[:, 2], run.sensed[:, 1], s=2, color="C1", label="sensed points")
    ax.set_xlabel("east y (m)")
    ax.set_ylabel("north x (m)")
    ax.set_aspect("equal", adjustable="datalim")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    save(fig, "map", "Map, north up: reference, vehicle, obstacles and sensed points")

    fig, ax = plt.subplots(figsize=(7.5, 3.6))
    ax.plot(t, c["tracking_error_m"], color="C0", label="tracking error |P - V|")
    ax.plot(t, np.abs(c["cross_track_m"]), color="C1", label="|cross-track| (closest point)")
    ax.set_xlabel("t (s)")
    ax.set_ylabel("m")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    save(fig, "errors", "Errors over time")

    fig, ax = plt.subplots(figsize=(7.5, 3.6))
    ax.plot(t, np.hypot(c["spring_x"], c["spring_y"]), label="|spring|")
    ax.plot(t, np.hypot(c["drag_x"], c["drag_y"]), label="|drag|")
    ax.plot(t, np.hypot(c["centripetal_x"], c["centripetal_y"]), label="|centripetal|")
    ax.plot(t, c["obstacle_lateral"], label="obstacle (lateral, + right)")
    ax.set_xlabel("t (s)")
    ax.set_ylabel("m/s^2")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    save(fig, "forces", "Forces: spring, drag, centripetal and obstacle")

    fig, (a1, a2) = plt.subplots(2, 1, figsize=(7.5, 5.2), sharex=True)
    a1.plot(t, c["cmd_speed_m_s"], color="C3", lw=1.0, label="commanded")
    a1.plot(t, c["speed_m_s"], color="C0", lw=1.0, label="achieved")
    a1.set_ylabel("speed (m/s)")
    a1.legend(fontsize=8)
    a1.grid(alpha=0.3)
    a2.plot(t, c["cmd_yaw_rate_rad_s"], color="C3", lw=1.0, label="commanded")
    a2.plot(t, _yaw_rate(t, c["heading_rad"]), color="C0", lw=1.0, label="achieved")
    a2.set_ylabel("yaw rate (rad/s)")
    a2.set_xlabel("t (s)")
    a2.legend(fontsize=8)
    a2.grid(alpha=0.3)
    save(fig, "commands", "Commanded against achieved speed and yaw rate")
    return out


# -- the page ----------------------------------------------------------------------------------
def _fmt(v: Any) -> str:
    if isinstance(v, float):
        return "-" if math.isnan(v) else f"{v:.4g}"
    if v is None:
        return "-"
    if isinstance(v, list):
        return ", ".join(map(str, v)) or "-"
    return str(v)


def _section(run: Run, figs: Sequence[tuple[str, Path]]) -> str:
    mission = run.scene.get("mission", run.stem)
    law = str(run.scene.get("law"))
    parts = [
        f"<section><h2>{html.escape(mission)} &mdash; {html.escape(law)}</h2>",
        f"<p>{html.escape(run.scene.get('description') or '')}</p>",
    ]
    for claim in (c for c in CLAIMS.get(mission, ()) if c.law == law):
        holds = claim.holds(run.metrics)
        parts.append(
            '<div class="claim"><b>The paper:</b> '
            f"{html.escape(claim.text)}<br><b>This run:</b> "
            f"{html.escape(claim.measured(run.metrics))} &mdash; "
            f'<span class="{"ok" if holds else "no"}">{"reproduced" if holds else "not reproduced"}'
            "</span></div>"
        )
    for title, png in figs:
        data = base64.b64encode(png.read_bytes()).decode("ascii")
        parts.append(
            f'<figure><img alt="{html.escape(title)}" src="data:image/png;base64,{data}">'
            f"<figcaption>{html.escape(title)} ({html.escape(png.name)})</figcaption></figure>"
        )
    if run.metrics:
        rows = "".join(
            f"<tr><td>{html.escape(k)}</td><td>{html.escape(_fmt(v))}</td></tr>"
            for k, v in run.metrics.items()
        )
        parts.append(f"<table><tr><th>metric</th><th>value</th></tr>{rows}</table>")
    else:
        parts.append("<p>No metrics file beside this run.</p>")
    parts.append("</section>")
    return "\n".join(parts)


STYLE = """
body { font-family: sans-serif; margin: 2em; max-width: 1100px; color: #222; }
figure { display: inline-block; margin: 0.5em; vertical-align: top; }
figure img { max-width: 520px; border: 1px solid #ccc; }
figcaption { font-size: 0.85em; color: #555; }
.claim { background: #f4f4f8; border-left: 4px solid #668; padding: 0.5em 1em; margin: 0.5em 0; }
.ok { color: #070; font-weight: bold; } .no { color: #a00; font-weight: bold; }
table { border-collapse: collapse; margin: 0.5em 0; font-size: 0.9em; }
td, th { border: 1px solid #ccc; padding: 2px 8px; text-align: left; }
"""


def write(folder: Path) -> Path:
    """``folder/report.html`` (and the PNGs beside it) for every run in ``folder``."""
    runs = runs_in(folder)
    try:
        sections = [_section(r, figures(r, folder)) for r in runs]
    except OSError as exc:
        raise ReportError(
            f"{exc.filename or folder}: cannot write: {exc.strerror or exc}"
        ) from None
    page = (
        '<!DOCTYPE html><html><head><meta charset="utf-8"><title>vfmav report</title>'
        f"<style>{STYLE}</style></head><body><h1>vfmav report: {html.escape(folder.name)}</h1>"
        + "\n".join(sections)
        + "</body></html>\n"
    )
    out = folder / "report.html"
    try:
        out.write_text(page, encoding="utf-8")
    except OSError as exc:
        raise ReportError(f"{out}: cannot write: {exc.strerror or exc}") from None
    return out
