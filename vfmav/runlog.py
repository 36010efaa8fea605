"""Per-step records of a run (offline or live) and the CSV they are written to."""

from __future__ import annotations

import collections
import math
from collections.abc import Iterator, Sequence
from pathlib import Path as FsPath
from typing import IO, Any, overload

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
    "traffic_north",
    "traffic_east",
)
_SIDES = {"none": 0, "left": -1, "right": 1}
_WIDTH = len(COLUMNS)
_CHUNK = 1024  # rows first allocated; the ring doubles from there (up to keep)
_FLUSH_S = 1.0  # the streamed CSV is flushed after this much row time...
_FLUSH_ROWS = 512  # ...or this many rows, whichever comes first
_HEADER = ",".join(COLUMNS) + "\r\n"
SENSED_PERIOD_S = 0.5
"""The points a step saw are kept once per this much run time (for the report's map)."""
SENSED_KEEP = 50_000
"""At most this many sensed points are kept (the newest)."""
_LINE = ",".join(["{:.6g}"] * _WIDTH) + "\r\n"

Array = np.ndarray[Any, np.dtype[np.float64]]


class RunLog:
    """Rows in :data:`COLUMNS` order; numbers only (obstacle_side: -1 left, 0, +1 right).

    The rows held are a float64 ring buffer grown in chunks: ``keep`` bounds it (the newest
    rows are kept; None = every row), so a run of hours keeps flat memory; ``stream_to``
    writes every row to a CSV file as it comes (flushed about every second of rows).
    """

    def __init__(self, keep: int | None = None, stream_to: FsPath | None = None) -> None:
        if keep is not None and keep < 1:
            raise ValueError(f"keep must be at least 1 row, not {keep}")
        self.keep = keep
        self._buf: Array = np.empty((_CHUNK if keep is None else min(_CHUNK, keep), _WIDTH))
        self._cap = len(self._buf)
        self._start = 0  # the oldest row held (not 0 only once the ring is full at keep)
        self._n = 0  # rows held
        self.total = 0
        self._t_first = math.nan
        self._rows = Rows(self)
        self._fh: IO[str] | None = None
        self._pending: list[str] = []
        self._flush_at = -math.inf
        self.sensed: collections.deque[tuple[float, float, float]] = collections.deque(
            maxlen=SENSED_KEEP
        )
        """(t, x, y) in the mission frame of points the steps saw, every SENSED_PERIOD_S."""
        self._sensed_t = -math.inf
        self.streamed_to = stream_to
        if stream_to is not None:
            self._fh = stream_to.open("w", newline="", encoding="utf-8")
            self._fh.write(_HEADER)

    @property
    def rows(self) -> Rows:
        """The rows held, oldest first (a read-only view)."""
        return self._rows

    @property
    def complete(self) -> bool:
        """Every row of the run is still in memory."""
        return self.total == self._n

    @property
    def nbytes(self) -> int:
        """Bytes allocated for the rows in memory."""
        return int(self._buf.nbytes)

    def kept_s(self) -> float:
        """Time span of the rows in memory (s); 0 with fewer than two rows."""
        if self._n < 2:
            return 0.0
        return float(self._buf[self._index(-1), 0] - self._buf[self._start, 0])

    def run_s(self) -> float:
        """Time span of every row of the run, held or not (s)."""
        if self._n < 2:
            return 0.0
        return float(self._buf[self._index(-1), 0] - self._t_first)

    def close(self) -> None:
        """End the stream (its pending rows written); the rows in memory stay."""
        if self._fh is not None:
            self._flush()
            self._fh.close()
            self._fh = None

    def append(self, t_s: float, state: VehicleState, step: Step, clearance_m: float) -> None:
        if step.obstacle_points and t_s - self._sensed_t >= SENSED_PERIOD_S:
            self._sensed_t = t_s
            x, y, psi = state.x_m, state.y_m, state.heading_rad
            for rng, bearing in step.obstacle_points:
                a = psi + bearing
                self.sensed.append((t_s, x + rng * math.cos(a), y + rng * math.sin(a)))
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
                step.traffic.north,
                step.traffic.east,
            )
        )

    def _add(self, row: tuple[float, ...]) -> None:
        n = self._n
        if n < self._cap:
            self._buf[n] = row
            self._n = n + 1
            if n == 0 and self.total == 0:
                self._t_first = row[0]
        elif self._cap == self.keep:
            self._buf[self._start] = row
            self._start = self._start + 1 if self._start + 1 < self._cap else 0
        else:
            self._grow()
            self._buf[n] = row
            self._n = n + 1
        self.total += 1
        if self._fh is not None:
            line = _LINE.format(*row)
            if "inf" in line:
                line = ",".join(_cells(row)) + "\r\n"
            self._pending.append(line)
            if row[0] >= self._flush_at or len(self._pending) >= _FLUSH_ROWS:
                self._flush()
                self._flush_at = row[0] + _FLUSH_S

    def _grow(self) -> None:
        cap = 2 * self._cap if self.keep is None else min(2 * self._cap, self.keep)
        buf: Array = np.empty((cap, _WIDTH))
        buf[: self._n] = self._buf[: self._n]  # not wrapped yet: the ring starts at 0
        self._buf, self._cap = buf, cap

    def _flush(self) -> None:
        assert self._fh is not None
        self._fh.write("".join(self._pending))
        self._fh.flush()
        self._pending.clear()

    def _index(self, i: int) -> int:
        """The buffer index of row ``i`` (oldest first; negative from the newest)."""
        n = self._n
        if not -n <= i < n:
            raise IndexError("run log row index out of range")
        return (self._start + (i % n)) % self._cap

    def _blocks(self) -> tuple[Array, ...]:
        """The rows held, oldest first, as at most two views of the buffer."""
        if self._start == 0:
            return (self._buf[: self._n],)
        return (self._buf[self._start :], self._buf[: self._start])

    def array(self) -> Array:
        """A copy of the rows held, oldest first (rows x columns)."""
        return np.concatenate(self._blocks())

    def column(self, name: str) -> Array:
        j = COLUMNS.index(name)
        return np.concatenate([b[:, j] for b in self._blocks()])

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
            avoiding=(col["obstacle_push_m"] > 0.0)
            | (col["traffic_north"] != 0.0)
            | (col["traffic_east"] != 0.0),
        )

    def write_csv(self, path: FsPath) -> None:
        """Write the rows held (a streamed log is only closed: its file is complete), and
        beside them ``STEM_sensed.csv``, the sensed points kept, when there are any."""
        if self.sensed:
            with sensed_path(path).open("w", newline="", encoding="utf-8") as fh:
                fh.write("t_s,x_m,y_m\r\n")
                for t, x, y in self.sensed:
                    fh.write(f"{t:.6g},{x:.6g},{y:.6g}\r\n")
        if self.streamed_to is not None and path.resolve() == self.streamed_to.resolve():
            self.close()
            return
        with path.open("w", newline="", encoding="utf-8") as fh:
            fh.write(_HEADER)
            for row in self._rows:
                fh.write(",".join(_cells(row)) + "\r\n")


def sensed_path(run_csv: FsPath) -> FsPath:
    """Where the sensed points of the run written to ``run_csv`` go."""
    return run_csv.with_name(f"{run_csv.stem}_sensed.csv")


class Rows(Sequence[tuple[float, ...]]):
    """The rows a :class:`RunLog` holds, oldest first, each a tuple of floats."""

    __slots__ = ("_log",)

    def __init__(self, log: RunLog) -> None:
        self._log = log

    def __len__(self) -> int:
        return self._log._n

    @overload
    def __getitem__(self, i: int) -> tuple[float, ...]: ...
    @overload
    def __getitem__(self, i: slice) -> list[tuple[float, ...]]: ...
    def __getitem__(self, i: int | slice) -> tuple[float, ...] | list[tuple[float, ...]]:
        if isinstance(i, slice):
            return [self[k] for k in range(*i.indices(len(self)))]
        return tuple(self._log._buf[self._log._index(i)].tolist())

    def __iter__(self) -> Iterator[tuple[float, ...]]:
        for block in self._log._blocks():
            for k in range(0, len(block), _CHUNK):
                yield from map(tuple, block[k : k + _CHUNK].tolist())


def _cells(row: tuple[float, ...]) -> list[str]:
    return ["" if math.isinf(v) else f"{v:.6g}" for v in row]
