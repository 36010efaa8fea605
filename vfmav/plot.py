"""Figures of a run: map (north up, east right) and error over time. Needs matplotlib
(the optional ``plot`` extra); :func:`available` says whether it is there."""

from __future__ import annotations

import importlib.util
import math
from collections.abc import Sequence
from pathlib import Path as FsPath
from typing import Any

import numpy as np

from vfmav.guidance import Scenario
from vfmav.runlog import RunLog
from vfmav.world import Circle, Inclusion, Obstacle


def available() -> bool:
    return importlib.util.find_spec("matplotlib") is not None


def write(scenario: Scenario, log: RunLog, law: str, out: FsPath) -> None:
    """Write the figure to ``out`` (PNG)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax_map, ax_err) = plt.subplots(
        1, 2, figsize=(13, 5.5), gridspec_kw={"width_ratios": [1.3, 1]}
    )
    path = scenario.path
    ax_map.plot(path.y, path.x, color="0.6", lw=1.5, label="reference")
    ax_map.plot(log.column("y_m"), log.column("x_m"), color="C0", lw=1.2, label=f"vehicle ({law})")
    ax_map.plot(log.column("y_m")[:1], log.column("x_m")[:1], "o", color="C0")
    draw_obstacles(ax_map, scenario.world.obstacles)
    ax_map.set_xlabel("east y (m)")
    ax_map.set_ylabel("north x (m)")
    ax_map.set_aspect("equal", adjustable="datalim")
    ax_map.set_title(f"{scenario.mission.name}: map, north up")
    ax_map.legend(loc="best")
    ax_map.grid(alpha=0.3)
    t = log.column("t_s")
    ax_err.plot(t, log.column("tracking_error_m"), label="tracking error |p - p_ref|")
    ax_err.plot(t, np.abs(log.column("cross_track_m")), label="|cross-track| (closest point)")
    ax_err.set_yscale("symlog", linthresh=0.1)
    ax_err.set_xlabel("t (s)")
    ax_err.set_ylabel("m")
    ax_err.set_title("errors")
    ax_err.legend(loc="best")
    ax_err.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(out, dpi=110)
    plt.close(fig)


def draw_obstacles(ax: Any, obs: Sequence[Obstacle]) -> None:
    """Exclusion zones filled, the inclusion fence as its outline (east right, north up)."""
    for o in obs:
        if isinstance(o, Circle):
            a = np.linspace(0.0, 2.0 * math.pi, 100)
            ax.fill(
                o.centre_y_m + o.radius_m * np.sin(a),
                o.centre_x_m + o.radius_m * np.cos(a),
                color="C3",
                alpha=0.35,
            )
        else:
            v = np.asarray([*o.vertices, o.vertices[0]])
            if isinstance(o, Inclusion):
                ax.plot(v[:, 1], v[:, 0], color="k", lw=1.5)
            else:
                ax.fill(v[:, 1], v[:, 0], color="C3", alpha=0.35)


def write_fleet(
    name: str,
    tracks: Sequence[tuple[str, Scenario, Any, Any]],
    obstacles: Sequence[Obstacle],
    out: FsPath,
    title: str = "",
) -> None:
    """A fleet's map: each vehicle's reference (thin) and track (``(name, scenario, north,
    east)`` arrays), the obstacles where they were at t = 0 (moving ones with an arrow
    along their path over the run)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(8, 7))
    for i, (vname, sc, north, east) in enumerate(tracks):
        colour = f"C{i % 10}"
        ax.plot(sc.path.y, sc.path.x, color=colour, lw=0.8, alpha=0.4)
        ax.plot(east, north, color=colour, lw=1.5, label=vname)
        ax.plot(east[:1], north[:1], "o", color=colour)
    draw_obstacles(ax, obstacles)
    for o in obstacles:
        if isinstance(o, Circle) and (o.velocity_n_m_s or o.velocity_e_m_s):
            ax.annotate(
                "",
                xy=(o.centre_y_m + 10 * o.velocity_e_m_s, o.centre_x_m + 10 * o.velocity_n_m_s),
                xytext=(o.centre_y_m, o.centre_x_m),
                arrowprops={"arrowstyle": "->", "color": "C3"},
            )
    ax.set_xlabel("east y (m)")
    ax.set_ylabel("north x (m)")
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_title(title or f"{name}: map, north up")
    ax.legend(loc="best")
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(out, dpi=110)
    plt.close(fig)
