"""Per-step records of a run (offline or live) and the CSV they are written to."""

from __future__ import annotations

import csv
import math
from collections import deque
from pathlib import Path as FsPath
from typing import IO, Any

import numpy as np

from vfmav.guidance import Step
from vfmav.law import VehicleState
from vfmav.metrics import Series

COLUMNS = (
    "t_s",
    "x_m",
    "y_m",
    "heading_rad",
    "speed_m_s",
    "ref_x_m",
    "ref_y_m",
    "ref_heading_rad",
    "ref_speed_m_s",
    "ref_yaw_rate_rad_s",
    "spring_x",
    "spring_y",
    "drag_x",
    "drag_y",
    "centripetal_x",
    "centripetal_y",
    "force_forward",
    "force_lateral",
    "obstacle_lateral",
    "obstacle_push_m",
    "obstacle_side",
    "cmd_speed_m_s",
    "cmd_yaw_rate_rad_s",
    "raw_speed_m_s",
    "raw_yaw_rate_rad_s",
    "saturated",
    "tracking_error_m",
    "cross_track_m",
    "clearance_m",
)
_SIDES = {"none": 0, "left": -1, "right": 1}


class RunLog:
    """Rows in :data:`COLUMNS` order; numbers only (obstacle_side: -1 left, 0, +1 right).

    ``keep`` bounds the rows held in memory (the newest are kept; None = all), so a run of
    hours keeps flat memory; ``stream_to`` writes every row to a CSV file as it comes.
    """

    def __init__(self, keep: int | None = None, stream_to: FsPath | None = None) -> None:
        self.rows: deque[tuple[float, ...]] = deque(maxlen=keep)
        self.total = 0
        self._csv: Any = None
        self._fh: IO[str] | None = None
        self.streamed_to = stream_to
        if stream_to is not None:
            self._fh = stream_to.open("w", newline="", encoding="utf-8")
            self._csv = csv.writer(self._fh)
            self._csv.writerow(COLUMNS)

    @property
    def complete(self) -> bool:
        """Every row of the run is still in memory."""
        return self.total == len(self.rows)

    def close(self) -> None:
        if self._fh is not None:
            self._fh.close()
            self._fh = None

    def append(self, t_s: float, state: VehicleState, step: Step, clearance_m: float) -> None:
        c, r = step.command, step.reference
        ob = c.obstacle
        self._add(
            (
                t_s,
                state.x_m,
                state.y_m,
                state.heading_rad,
                state.speed_m_s,
                r.x_m,
                r.y_m,
                r.heading_rad,
                r.speed_m_s,
                r.yaw_rate_rad_s,
                *c.spring,
                *c.drag,
                *c.centripetal,
                c.force_forward,
                c.force_lateral,
                ob.lateral_force if ob else 0.0,
                ob.push_m if ob else 0.0,
                float(_SIDES[ob.side]) if ob else 0.0,
                c.speed_m_s,
                c.yaw_rate_rad_s,
                c.raw_speed_m_s,
                c.raw_yaw_rate_rad_s,
                float(c.saturated),
                step.tracking_error_m,
                step.match.cross_track_m,
                clearance_m,
            )
        )

    def _add(self, row: tuple[float, ...]) -> None:
        self.rows.append(row)
        self.total += 1
        if self._csv is not None:
            self._csv.writerow(_cells(row))

    def array(self) -> np.ndarray[Any, np.dtype[np.float64]]:
        return np.array(self.rows, dtype=float).reshape(-1, len(COLUMNS))

    def column(self, name: str) -> np.ndarray[Any, np.dtype[np.float64]]:
        return self.array()[:, COLUMNS.index(name)]

    def series(self, with_obstacles: bool) -> Series:
        a = self.array()
        col = {n: a[:, i] for i, n in enumerate(COLUMNS)}
        return Series(
            t=col["t_s"],
            x=col["x_m"],
            y=col["y_m"],
            ref_x=col["ref_x_m"],
            ref_y=col["ref_y_m"],
            ref_heading=col["ref_heading_rad"],
            clearance=col["clearance_m"] if with_obstacles else None,
            saturated=col["saturated"] > 0.5,
            speed=col["speed_m_s"],
            avoiding=col["obstacle_push_m"] > 0.0,
        )

    def write_csv(self, path: FsPath) -> None:
        """Write the rows held (a streamed log is only closed: its file is complete)."""
        if self.streamed_to is not None and path == self.streamed_to:
            self.close()
            return
        with path.open("w", newline="", encoding="utf-8") as fh:
            w = csv.writer(fh)
            w.writerow(COLUMNS)
            for row in self.rows:
                w.writerow(_cells(row))


def _cells(row: tuple[float, ...]) -> list[str]:
    return ["" if math.isinf(v) else f"{v:.6g}" for v in row]
