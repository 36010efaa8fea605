"""``vfmav tune``: the vf law's gains for one mission, by batch simulation.

One mission on one vehicle model is flown for many gain sets at once: the closed loop of
``vfmav sim`` (:func:`vfmav.sim.run`: estimator, :class:`vfmav.guidance.Guidance`,
:func:`vfmav.law.guide`, :class:`vfmav.model.Unicycle`) written over numpy arrays of shape
``(N,)``, one Python loop over the time steps. It gives the same trajectories as ``vfmav sim``
on the same gains (to rounding: the tests hold it to 1 mm), so its figures are ``vfmav sim``'s.

What is searched: the spring ``k``, the drag ``c`` (as the damping ratio
``zeta = c / (2 sqrt k)``), ``guidance.speed_lead_s`` and ``guidance.yaw_lead_s`` (the leads only
in the autopilot form: the paper's form has none).

The figures of a run, with the definitions of :mod:`vfmav.metrics` (on the true positions):

* cross-track: the distance to the nearest point of the whole reference curve;
* peak and RMS: its largest and root-mean-square value over the *judged window*: the whole
  run when the vehicle starts within ``service.tolerance_m`` of its reference (these are then
  exactly ``vfmav sim``'s ``max_cross_track_m`` and ``rms_cross_track_m``), else from a settle
  time on (default a third of the run; ``--settle``), the same for every set, so that a set
  that takes long to reach its reference is judged on that too;
* acquired and on track: as :func:`vfmav.metrics.on_track` (the first step whose tracking
  error is within the tolerance; on track = acquired, final tracking error and the
  cross-track RMS from acquisition on within the tolerance).

The objective: the least peak; among the sets within :data:`PEAK_TIE_M` or
:data:`PEAK_TIE_SHARE` of it, the least RMS.

The stability margin: a set is admissible only when its run is on track and the same mission
flown with the vehicle's time constants scaled by ``margin`` (default 1.5: the speed and
yaw-rate lags and the yaw dead time; a vehicle with neither yaw lag nor dead time gets a
yaw-rate lag of ``margin - 1`` guidance periods, the scale of its own sampling delay) still
tracks: that run is on track too, its peak stays within ``service.tolerance_m``, and over
the last quarter of the run its peak is at most :data:`GROWTH` times the nominal run's there
plus :data:`GROWTH_SLACK_SHARE` of the tolerance (a growing oscillation fails this; the
nominal run is the yardstick because the reference's curvature, and so the error it causes,
changes along the run).

Every gain set is flown twice in one batch: on the vehicle and on the margin vehicle. The
batch mirrors the scalar code piece by piece (:class:`_Batch`; the path cursor's windowed
search with its slides and ties, :class:`_Cursor`); the cross-track is the metrics' exact
global distance, searched locally with a certificate (:class:`_CrossTrack`).

Not covered: obstacle avoidance (missions with ``avoidance.enabled`` are refused) and the
nlgl and pure-pursuit laws.
"""

from __future__ import annotations

import argparse
import collections
import dataclasses
import json
import math
import os
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path as FsPath
from typing import Any

import numpy as np
import numpy.typing as npt
import yaml

from vfmav import mission as mission_mod
from vfmav.guidance import Scenario, build
from vfmav.law import (
    BEHIND_RAD,
    CREEP_ANGLE_RAD,
    CREEP_MAX_S,
    CREEP_MIN_OFFSET_M,
    MIN_CENTRE_DISTANCE_M,
    MIN_REF_YAW_RATE_RAD_S,
)
from vfmav.model import MAX_SUBSTEP_S, Lags, Unicycle, Wander
from vfmav.reference import WINDOW_SEGMENTS, Path
from vfmav.types import PIVOT_SPEED_M_S, Limits

FloatArray = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.intp]
BoolArray = npt.NDArray[np.bool_]

TWO_PI = 2.0 * math.pi
PEAK_TIE_M = 0.005
"""Peaks within this of the least (m) count as equal; the RMS then decides."""
PEAK_TIE_SHARE = 0.05
"""...or within this share of the least peak, whichever is larger."""
MARGIN = 1.5
"""The default factor on the vehicle's lags and yaw dead time of the margin run."""
GROWTH = 2.0
"""The margin run's peak over the last quarter may be at most this times the nominal's..."""
GROWTH_SLACK_SHARE = 0.05
"""...plus this share of ``service.tolerance_m``."""
LATE_SHARE = 0.75
"""The last quarter of the run starts at this share of its duration."""
DEFAULT_K_FACTORS = tuple(10.0 ** (i * math.log10(4.0) / 4.0) for i in range(-7, 5))
"""The default k grid: the mission's k times these (log-spaced, k/11.3 to 4 k, 12 values)."""
DEFAULT_ZETAS = (0.5, 0.75, 1.0, 1.25, 1.5, 1.75, 2.0)
DEFAULT_SPEED_LEAD_FACTORS = (0.5, 1.0, 1.5)
DEFAULT_YAW_LEAD_FACTORS = (0.5, 1.0, 1.5, 2.0)
DEFAULT_SPEED_LEADS_S = (0.0, 0.3, 0.6)
"""The speed leads searched when the mission's is 0."""
DEFAULT_YAW_LEADS_S = (0.0, 0.1, 0.2, 0.3)
"""The yaw leads searched when the mission's is 0."""
TABLE_HALF_MAX = 24
"""Searches over windows up to this half-width use a packed table of every window."""
CHUNK_SEGMENTS = 32
"""Segments per chunk of the exact search over a whole path (:meth:`_Segments.nearest`)."""
TAYLOR_HALF_ANGLE_RAD = 0.01
"""Below this half turn per sub-step the chord factor sin(a)/a is its Taylor series to a^4
(the next term is below 2e-16)."""
PAPER_K_COUNT = 30
PAPER_ZETA_COUNT = 16
"""The paper's form has no leads: its default grid is denser in k and zeta instead."""


class TuneError(ValueError):
    """What the user asked for cannot be tuned; ``str()`` is one line naming file or field."""


# -- gain sets -----------------------------------------------------------------------------
@dataclass(frozen=True)
class GainSets:
    """N gain sets: the spring, the drag and the two leads, each an array of shape (N,)."""

    k: FloatArray
    c: FloatArray
    speed_lead_s: FloatArray
    yaw_lead_s: FloatArray

    def __post_init__(self) -> None:
        n = len(self.k)
        if n == 0 or any(len(a) != n for a in (self.c, self.speed_lead_s, self.yaw_lead_s)):
            raise ValueError("gain sets need equal, non-empty arrays")

    def __len__(self) -> int:
        return len(self.k)

    @property
    def zeta(self) -> FloatArray:
        """The damping ratio ``c / (2 sqrt k)``."""
        zeta: FloatArray = self.c / (2.0 * np.sqrt(self.k))
        return zeta

    @classmethod
    def of(cls, sets: Sequence[tuple[float, float, float, float]]) -> GainSets:
        """From (k, c, speed_lead_s, yaw_lead_s) tuples."""
        a = np.asarray(sets, dtype=float).reshape(-1, 4)
        return cls(a[:, 0].copy(), a[:, 1].copy(), a[:, 2].copy(), a[:, 3].copy())

    @classmethod
    def grid(
        cls,
        k: Sequence[float],
        zeta: Sequence[float],
        speed_lead_s: Sequence[float],
        yaw_lead_s: Sequence[float],
    ) -> GainSets:
        """Every combination; ``c = zeta * 2 sqrt(k)``. Ordered k, zeta, speed lead, yaw lead
        (the last fastest)."""
        kk, zz, ss, yy = np.meshgrid(k, zeta, speed_lead_s, yaw_lead_s, indexing="ij")
        kf = kk.ravel().astype(float)
        return cls(kf, zz.ravel() * 2.0 * np.sqrt(kf), ss.ravel() * 1.0, yy.ravel() * 1.0)

    def take(self, i: int) -> tuple[float, float, float, float]:
        return (
            float(self.k[i]),
            float(self.c[i]),
            float(self.speed_lead_s[i]),
            float(self.yaw_lead_s[i]),
        )

    def join(self, other: GainSets) -> GainSets:
        return GainSets(
            np.concatenate([self.k, other.k]),
            np.concatenate([self.c, other.c]),
            np.concatenate([self.speed_lead_s, other.speed_lead_s]),
            np.concatenate([self.yaw_lead_s, other.yaw_lead_s]),
        )


def mission_gains(scenario: Scenario) -> GainSets:
    """The mission's own gain set."""
    g = scenario.gains
    return GainSets.of([(g.k, g.c, g.speed_lead_s, scenario.params.yaw_lead_s)])


def with_gains(scenario: Scenario, gains: tuple[float, float, float, float]) -> Scenario:
    """The scenario with one gain set (what ``vfmav sim`` would fly on a mission with it)."""
    k, c, speed_lead, yaw_lead = gains
    return dataclasses.replace(
        scenario,
        gains=dataclasses.replace(scenario.gains, k=k, c=c, speed_lead_s=speed_lead),
        params=dataclasses.replace(scenario.params, yaw_lead_s=yaw_lead),
    )


@dataclass(frozen=True)
class Grid:
    """The values searched on each axis (the gain sets are every combination)."""

    k: tuple[float, ...]
    zeta: tuple[float, ...]
    speed_lead_s: tuple[float, ...]
    yaw_lead_s: tuple[float, ...]

    @property
    def size(self) -> int:
        return len(self.k) * len(self.zeta) * len(self.speed_lead_s) * len(self.yaw_lead_s)

    def sets(self) -> GainSets:
        return GainSets.grid(self.k, self.zeta, self.speed_lead_s, self.yaw_lead_s)


def default_grid(scenario: Scenario) -> Grid:
    """A grid around the mission's gains: k log-spaced from k/11.3 to 4 k, zeta 0.5 to 2, and
    (autopilot form) the leads at half to one and a half (speed) or twice (yaw) the
    mission's. The paper's form searches k and zeta only, more densely."""
    g = scenario.gains
    if g.form == "paper":
        ks = tuple(g.k * 10.0 ** np.linspace(-math.log10(11.3), math.log10(4.0), PAPER_K_COUNT))
        zs = tuple(float(z) for z in np.linspace(0.5, 2.0, PAPER_ZETA_COUNT))
        return Grid(
            tuple(float(k) for k in ks), zs, (g.speed_lead_s,), (scenario.params.yaw_lead_s,)
        )
    s0, y0 = g.speed_lead_s, scenario.params.yaw_lead_s
    speeds = tuple(s0 * f for f in DEFAULT_SPEED_LEAD_FACTORS) if s0 > 0 else DEFAULT_SPEED_LEADS_S
    yaws = tuple(y0 * f for f in DEFAULT_YAW_LEAD_FACTORS) if y0 > 0 else DEFAULT_YAW_LEADS_S
    return Grid(
        tuple(g.k * f for f in DEFAULT_K_FACTORS),
        DEFAULT_ZETAS,
        tuple(min(s, 10.0) for s in speeds),
        tuple(min(y, 5.0) for y in yaws),
    )


# -- what can be tuned ---------------------------------------------------------------------
def check_supported(scenario: Scenario) -> None:
    """Raise :class:`TuneError` for a mission the batch cannot fly as ``vfmav sim`` does."""
    m = scenario.mission
    if m.reference.source == "autopilot":  # as vfmav sim says it (cli.needs_no_autopilot_mission)
        raise TuneError(
            f"{m.source}: reference.source: autopilot: vfmav tune has no autopilot mission to "
            "download (upload it to the autopilot, or to vfmav-sitl, and fly it with vfmav run)"
        )
    if scenario.params.law != "vf":
        raise TuneError(
            f"{m.source}: guidance.law: tune searches the vf law's gains (got {m.guidance.law})"
        )
    if scenario.avoidance is not None:
        raise TuneError(
            f"{m.source}: avoidance.enabled: tune leaves obstacle avoidance out "
            "(set it false to tune the tracking gains)"
        )


def margin_vehicle(vehicle: Unicycle, factor: float, dt_s: float) -> Unicycle:
    """The vehicle of the margin run: speed and yaw-rate lags and yaw dead time times
    ``factor``; one with neither yaw lag nor dead time gets a yaw-rate lag of
    ``factor - 1`` guidance periods (its sampling delay, scaled)."""
    lags, inner = vehicle.lags, vehicle.inner
    yaw_tau = lags.yaw_rate_tau_s * factor
    if lags.yaw_rate_tau_s <= 0.0 and inner.yaw_dead_time_s <= 0.0:
        yaw_tau = max(factor - 1.0, 0.0) * dt_s
    return dataclasses.replace(
        vehicle,
        lags=Lags(lags.speed_tau_s * factor, yaw_tau),
        inner=dataclasses.replace(inner, yaw_dead_time_s=inner.yaw_dead_time_s * factor),
    )


def describe_margin(vehicle: Unicycle, factor: float, dt_s: float) -> str:
    """One line: what the margin run changes."""
    mv = margin_vehicle(vehicle, factor, dt_s)
    lags, inner = vehicle.lags, vehicle.inner
    parts = [
        f"speed lag {lags.speed_tau_s:g} -> {mv.lags.speed_tau_s:g} s",
        f"yaw-rate lag {lags.yaw_rate_tau_s:g} -> {mv.lags.yaw_rate_tau_s:.4g} s",
        f"yaw dead time {inner.yaw_dead_time_s:g} -> {mv.inner.yaw_dead_time_s:g} s",
    ]
    return f"x{factor:g} ({', '.join(parts)})"


# -- vectorised helpers --------------------------------------------------------------------
def _wrap_pi(a: FloatArray) -> FloatArray:
    """:func:`vfmav.geometry.wrap_pi` of an array."""
    out: FloatArray = np.mod(a + math.pi, TWO_PI) - math.pi
    return out


def _remainder(a: FloatArray) -> FloatArray:
    """``math.remainder(a, 2 pi)`` of an array (round half to even, as IEEE remainder)."""
    out: FloatArray = a - TWO_PI * np.round(a / TWO_PI)
    return out


def _arc(
    x: FloatArray, y: FloatArray, psi: FloatArray, v: FloatArray, w: FloatArray, dt: Any
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """:func:`vfmav.geometry.arc` of arrays, as the chord of the arc (the same point: the
    straight-line branch is its limit)."""
    half = 0.5 * w * dt
    mid = psi + half
    s = np.sin(half)
    sinc = np.divide(s, half, out=np.ones_like(half), where=half != 0.0)
    chord = v * dt * sinc
    return x + chord * np.cos(mid), y + chord * np.sin(mid), _wrap_pi(psi + 2.0 * half)


def yaw_rate_bound(limits: Limits, speed: FloatArray) -> FloatArray:
    """:meth:`vfmav.types.Limits.yaw_rate_bound` of an array of speeds (the lateral
    acceleration's ``lat / |v|`` is inf at rest, where it bounds nothing)."""
    a = np.abs(speed)
    w: FloatArray = np.full_like(a, limits.yaw_rate_max_rad_s)
    lat = limits.lateral_accel_max_m_s2
    if not math.isinf(lat):
        np.minimum(w, lat / a, out=w)
    if limits.steering == "ackermann" and limits.turn_radius_min_m > 0.0:
        np.minimum(w, a / limits.turn_radius_min_m, out=w)
    elif limits.steering == "skid":
        w = np.where(a < PIVOT_SPEED_M_S, np.minimum(w, limits.pivot_yaw_rate_max_rad_s), w)
    return w


def _clamp_yaw(limits: Limits, w: FloatArray, speed: FloatArray) -> FloatArray:
    """The yaw-rate clamp of :meth:`Limits.apply` (bounded at ``speed``)."""
    if limits.speed_bound:
        bound = yaw_rate_bound(limits, speed)
        return np.maximum(-bound, np.minimum(bound, w))
    wm = limits.yaw_rate_max_rad_s
    if math.isinf(wm):
        return w
    return np.maximum(-wm, np.minimum(wm, w))


@dataclass
class _Ref:
    """Reference points of many sets (arrays, or scalars broadcast)."""

    x: Any
    y: Any
    heading: Any
    speed: Any
    yaw_rate: Any

    def where(self, mask: BoolArray, other: _Ref) -> _Ref:
        return _Ref(
            np.where(mask, self.x, other.x),
            np.where(mask, self.y, other.y),
            np.where(mask, self.heading, other.heading),
            np.where(mask, self.speed, other.speed),
            np.where(mask, self.yaw_rate, other.yaw_rate),
        )


class _Segments:
    """A path's segments as arrays, for searches over many points."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self.n = path.n_segments
        self.closed = path.closed
        self.x0 = np.asarray(path.x[:-1], dtype=float)
        self.y0 = np.asarray(path.y[:-1], dtype=float)
        self.dx = np.diff(path.x)
        self.dy = np.diff(path.y)
        self.inv = np.asarray(path._inv, dtype=float)
        self.h = np.asarray(path.heading, dtype=float)
        self.k = np.asarray(path.curvature, dtype=float)
        self.v = np.asarray(path.speed, dtype=float)
        self._windows: dict[int, FloatArray] = {}
        self._bounds: tuple[FloatArray, FloatArray] | None = None

    def window_table(self, half: int) -> FloatArray:
        """The segments ``c - half .. c + half`` for every ``c`` of the path, packed as
        (n, 5, 2 half + 1): start x, start y, dx, dy, 1 / length^2. Beyond the ends of an open
        path, segments no point is near (at 1e150 m); a closed path wraps."""
        if half not in self._windows:
            tab = np.stack([self.x0, self.y0, self.dx, self.dy, self.inv])
            if self.closed:
                idx = np.mod(np.arange(-half, self.n + half), self.n)
                padded = tab[:, idx]
            else:
                far = np.array([[1e150], [1e150], [0.0], [0.0], [0.0]])
                pad = np.repeat(far, half, axis=1)
                padded = np.concatenate([pad, tab, pad], axis=1)
            view = np.lib.stride_tricks.sliding_window_view(padded, 2 * half + 1, axis=1)
            self._windows[half] = np.ascontiguousarray(view.transpose(1, 0, 2))
        return self._windows[half]

    def search(
        self, px: FloatArray, py: FloatArray, centre: IntArray, half: int
    ) -> tuple[IntArray, IntArray, FloatArray, FloatArray]:
        """The first nearest of the segments ``centre - half .. centre + half`` (``centre``
        within the path) to each point, computed as
        :meth:`vfmav.reference.PathCursor.closest` computes them: (offset from
        ``centre - half``, segment, fraction, squared distance)."""
        if half > TABLE_HALF_MAX:  # wide windows (rare) by gathering, not by table
            jj = centre + np.arange(-half, half + 1)[:, None]
            jm, uu, dd = self.distances2(px, py, jj)
            a = np.argmin(dd, axis=0)
            cols = np.arange(len(a))
            return a, jm[a, cols], uu[a, cols], dd[a, cols]
        t = np.take(self.window_table(half), centre, axis=0)
        dx, dy = t[:, 2], t[:, 3]
        ex = px[:, None] - t[:, 0]
        ey = py[:, None] - t[:, 1]
        u = ex * dx
        u += ey * dy
        u *= t[:, 4]
        np.maximum(u, 0.0, out=u)
        np.minimum(u, 1.0, out=u)
        ex -= u * dx
        ey -= u * dy
        ex *= ex
        ey *= ey
        ex += ey
        a = np.argmin(ex, axis=1)
        rows = np.arange(len(a))
        j = centre - half + a
        if self.closed:
            j = np.mod(j, self.n)
        return a, j, u[rows, a], ex[rows, a]

    def distances2(
        self, px: FloatArray, py: FloatArray, j: IntArray
    ) -> tuple[IntArray, FloatArray, FloatArray]:
        """For points (px, py) of shape (N,) and segment indices ``j`` of shape (W, N) (any
        integers: reduced modulo n on a closed path; outside it an open path's give inf):
        the segments, the projection fractions and the squared distances, computed as
        :meth:`vfmav.reference.PathCursor.closest` does."""
        if self.closed:
            jm = np.mod(j, self.n)
            valid = None
        else:
            valid = (j >= 0) & (j < self.n)
            jm = np.clip(j, 0, self.n - 1)
        dx, dy = self.dx[jm], self.dy[jm]
        ex = px - self.x0[jm]
        ey = py - self.y0[jm]
        u = (ex * dx + ey * dy) * self.inv[jm]
        np.clip(u, 0.0, 1.0, out=u)
        ex -= u * dx
        ey -= u * dy
        d = ex * ex + ey * ey
        if valid is not None:
            d[~valid] = np.inf
        return jm, u, d

    def _pairs(
        self, px: FloatArray, py: FloatArray, seg: IntArray
    ) -> tuple[FloatArray, FloatArray]:
        """Fractions and squared distances of points to segments (arrays of one shape),
        computed as :meth:`vfmav.reference.Path.closest_brute` computes them."""
        ax, ay, dx, dy = self.x0[seg], self.y0[seg], self.dx[seg], self.dy[seg]
        u = np.clip(((px - ax) * dx + (py - ay) * dy) * self.inv[seg], 0.0, 1.0)
        ex = ax + u * dx - px
        ey = ay + u * dy - py
        return u, ex * ex + ey * ey

    def brute(self, px: FloatArray, py: FloatArray) -> tuple[IntArray, FloatArray, FloatArray]:
        """The closest segment of the whole path to each point, as
        :meth:`vfmav.reference.Path.closest_brute` finds it: (segment, fraction, squared
        distance). Points all at one place (every run's first step) are searched once."""
        n = len(px)
        if n > 1 and np.all(px == px[0]) and np.all(py == py[0]):
            j1, u1, d1 = self.brute(px[:1], py[:1])
            return np.repeat(j1, n), np.repeat(u1, n), np.repeat(d1, n)
        j = np.empty(n, dtype=np.intp)
        u = np.empty(n)
        d = np.empty(n)
        block = max(1, 1_000_000 // max(self.n, 1))
        every = np.arange(self.n)[None, :]
        for a in range(0, n, block):
            uu, d2 = self._pairs(px[a : a + block, None], py[a : a + block, None], every)
            jj = np.argmin(d2, axis=1)
            rows = np.arange(len(jj))
            j[a : a + block] = jj
            u[a : a + block] = uu[rows, jj]
            d[a : a + block] = d2[rows, jj]
        return j, u, d

    def _chunks(self) -> tuple[FloatArray, FloatArray]:
        """Bounding circles (centres (2, K), radii (K,)) of the path's chunks of
        :data:`CHUNK_SEGMENTS` segments."""
        if self._bounds is None:
            starts = np.arange(0, self.n, CHUNK_SEGMENTS)
            xs, ys = self.path.x, self.path.y
            cx = np.array([xs[a : a + CHUNK_SEGMENTS + 1].mean() for a in starts])
            cy = np.array([ys[a : a + CHUNK_SEGMENTS + 1].mean() for a in starts])
            rad = np.array(
                [
                    np.hypot(
                        xs[a : a + CHUNK_SEGMENTS + 1] - x0, ys[a : a + CHUNK_SEGMENTS + 1] - y0
                    ).max()
                    for a, x0, y0 in zip(starts, cx, cy, strict=True)
                ]
            )
            self._bounds = (np.stack([cx, cy]), rad)
        return self._bounds

    def nearest(
        self, px: FloatArray, py: FloatArray, upper: FloatArray
    ) -> tuple[IntArray, FloatArray]:
        """The nearest segment of the whole path to each point and its squared distance,
        given an ``upper`` bound on each distance: only the chunks whose bounding circle
        comes within it are searched (exact: the others are further than the bound)."""
        centres, rad = self._chunks()
        lower = np.hypot(px[:, None] - centres[0], py[:, None] - centres[1]) - rad
        point, chunk = np.nonzero(lower <= (upper * (1.0 + 1e-9) + 1e-9)[:, None])
        seg = chunk[:, None] * CHUNK_SEGMENTS + np.arange(CHUNK_SEGMENTS)
        owner = np.broadcast_to(point[:, None], seg.shape)
        inside = seg < self.n
        seg, owner = seg[inside], owner[inside]
        _, d2 = self._pairs(px[owner], py[owner], seg)
        starts = np.searchsorted(owner, np.arange(len(px)))
        best = np.minimum.reduceat(d2, starts)
        first = np.nonzero(d2 == best[owner])[0]
        _, at = np.unique(owner[first], return_index=True)
        return seg[first[at]], best

    def reference(self, j: IntArray, u: FloatArray) -> _Ref:
        """:meth:`vfmav.reference.Path.match` then ``reference()`` for many matches."""
        b = 1.0 - u
        x = self.x0[j] + u * self.dx[j]
        y = self.y0[j] + u * self.dy[j]
        h = b * self.h[j] + u * self.h[j + 1]
        k = b * self.k[j] + u * self.k[j + 1]
        v = b * self.v[j] + u * self.v[j + 1]
        if not self.closed:
            at_end = (j == self.n - 1) & (u >= 1.0)
            if at_end.any():
                v = np.where(at_end, 0.0, v)
                k = np.where(at_end, 0.0, k)
        return _Ref(x, y, _wrap_pi(h), v, v * k)


class _Cursor:
    """:class:`vfmav.reference.PathCursor` for many points at once: the same window, the
    same slides, the same ties, so the same matches."""

    def __init__(self, segs: _Segments, size: int, window: int = WINDOW_SEGMENTS) -> None:
        self.s = segs
        self.w = window
        self.last = np.full(size, -1, dtype=np.intp)
        self.block = np.arange(window)[:, None]

    def closest(self, px: FloatArray, py: FloatArray) -> tuple[IntArray, FloatArray]:
        s, w, n = self.s, self.w, self.s.n
        fresh = self.last < 0
        if fresh.all():
            j, u, _ = s.brute(px, py)
            self.last = j
            return j, u
        if fresh.any():  # not in a run: every set makes its first query at the same step
            raise RuntimeError("a batch cursor's first queries must come together")
        centre = self.last
        a, best_j, best_u, best_d = s.search(px, py, centre, w)
        lo = centre - w
        hi = centre + w
        best_at = lo + a
        searched = 2 * w + 1
        if searched <= n:
            self._slide(px, py, lo, hi, best_j, best_u, best_d, best_at, searched)
        self.last = best_j
        return best_j, best_u

    def _slide(
        self,
        px: FloatArray,
        py: FloatArray,
        lo: IntArray,
        hi: IntArray,
        best_j: IntArray,
        best_u: FloatArray,
        best_d: FloatArray,
        best_at: IntArray,
        searched: int,
    ) -> None:
        """The cursor's slides while the best match sits on the window's edge (in place)."""
        s, w, n = self.s, self.w, self.s.n
        closed = s.closed
        fwd = (best_at == hi) & (closed | (hi < n - 1))
        bwd = ~fwd & (best_at == lo) & (closed | (lo > 0))
        idx = np.nonzero(fwd | bwd)[0]
        count = np.full(len(idx), searched)
        while len(idx):
            f = fwd[idx]
            lo_i = np.where(f, hi[idx] + 1, lo[idx] - w)
            hi_i = np.where(f, hi[idx] + w, lo[idx] - 1)
            lo[idx], hi[idx] = lo_i, hi_i
            j = lo_i + self.block
            jm, u, d = s.distances2(px[idx], py[idx], j)
            a = np.argmin(d, axis=0)
            cols = np.arange(len(idx))
            bd = d[a, cols]
            better = bd < best_d[idx]
            sel = idx[better]
            best_d[sel] = bd[better]
            best_u[sel] = u[a, cols][better]
            best_j[sel] = jm[a, cols][better]
            best_at[sel] = j[a, cols][better]
            count += w
            go = count <= n
            at = best_at[idx]
            f2 = go & (at == hi_i) & (closed | (hi_i < n - 1))
            b2 = go & ~f2 & (at == lo_i) & (closed | (lo_i > 0))
            fwd[idx] = f2
            keep = f2 | b2
            idx, count = idx[keep], count[keep]


class _CrossTrack:
    """The metrics' cross-track (distance to the nearest point of the whole path, as
    :meth:`vfmav.reference.Path.distances`) of many points, exactly and mostly locally.

    Each point is searched over a window of segments around its last nearest one; the
    answer is certified global when the window holds every segment within ``reach`` of the
    one found and that segment's gap (the least distance from it to any segment further along
    than ``reach``, precomputed) is at least twice the distance found: no far segment can
    then be nearer. Points not certified are searched with a wider window, then over the
    whole path (:meth:`_Segments.nearest`, bounded by the distance the window found)."""

    LEVELS = ((6, 4), (24, 20))  # (half window, reach certified)

    def __init__(self, segs: _Segments, size: int) -> None:
        self.s = segs
        self.hint = np.full(size, -1, dtype=np.intp)
        self.gaps = self._gaps()

    def _gaps(self) -> list[FloatArray]:
        s = self.s
        n = s.n
        mx = s.x0 + 0.5 * s.dx
        my = s.y0 + 0.5 * s.dy
        half = 0.5 * np.hypot(s.dx, s.dy)
        gaps = [np.full(n, np.inf) for _ in self.LEVELS]
        block = max(1, 1_000_000 // max(n, 1))
        i = np.arange(n)[None, :]
        for a in range(0, n, block):
            rows = np.arange(a, min(a + block, n))
            _, d2 = s._pairs(mx[rows, None], my[rows, None], i)
            dist = np.sqrt(d2)
            sep = np.abs(i - rows[:, None])
            if s.closed:
                sep = np.minimum(sep, n - sep)
            for g, (_, reach) in zip(gaps, self.LEVELS, strict=True):
                far = np.where(sep > reach, dist, np.inf)
                g[rows] = np.min(far, axis=1) - half[rows]
        return gaps

    def _sep(self, a: IntArray, b: IntArray) -> IntArray:
        sep: IntArray = np.abs(a - b)
        if self.s.closed:
            sep = np.minimum(sep, self.s.n - sep)
        return sep

    def distances(self, px: FloatArray, py: FloatArray, which: IntArray | None) -> FloatArray:
        """Cross-track of the points (px, py) of the sets ``which`` (None: every set)."""
        s = self.s
        hint = self.hint.copy() if which is None else self.hint[which]
        out = np.empty(len(px))
        new = hint < 0
        if new.any():
            j, _, d = s.brute(px[new], py[new])
            out[new] = np.sqrt(d)
            hint[new] = j
            todo = np.nonzero(~new)[0]
        else:
            todo = None  # every point
        for (half, reach), gap in zip(self.LEVELS, self.gaps, strict=True):
            if todo is not None and not len(todo):
                break
            centre = hint if todo is None else hint[todo]
            qx = px if todo is None else px[todo]
            qy = py if todo is None else py[todo]
            _, j, _, d2 = s.search(qx, qy, centre, half)
            dist = np.sqrt(d2)
            ok = (self._sep(j, centre) <= half - reach) & (2.0 * dist <= gap[j])
            if todo is None:
                out[:] = dist  # an upper bound where not certified
                hint = j
                todo = np.nonzero(~ok)[0]
            else:
                out[todo] = dist
                hint[todo] = j
                todo = todo[~ok]
        if todo is not None and len(todo):
            j, d = s.nearest(px[todo], py[todo], out[todo])
            out[todo] = np.sqrt(d)
            hint[todo] = j
        if which is None:
            self.hint = hint
        else:
            self.hint[which] = hint
        return out


# -- the batch simulation ------------------------------------------------------------------
@dataclass
class Prediction:
    """The figures of N runs (arrays of shape (N,)), with the definitions of the module text:
    ``peak_m`` and ``rms_m`` over the judged window (from ``settle_s`` on), ``late_peak_m``
    over the last quarter of the run, ``acquired_s`` (inf: never), ``acquired_rms_m`` (the
    cross-track RMS from acquisition on), ``final_error_m`` and ``on_track`` as
    :func:`vfmav.metrics.on_track` judges them.

    ``x``, ``y`` (true positions), ``cross_track`` (NaN where it was not needed: before the
    window and before acquisition) and ``tracking_error`` are (steps + 1, N) when kept."""

    peak_m: FloatArray
    rms_m: FloatArray
    late_peak_m: FloatArray
    acquired_s: FloatArray
    acquired_rms_m: FloatArray
    final_error_m: FloatArray
    on_track: BoolArray
    settle_s: float
    tolerance_m: float
    x: FloatArray | None = None
    y: FloatArray | None = None
    cross_track: FloatArray | None = None
    tracking_error: FloatArray | None = None

    @property
    def acquired(self) -> BoolArray:
        out: BoolArray = np.isfinite(self.acquired_s)
        return out


def _group_values(values: Sequence[float], n: int) -> Any:
    """One value per vehicle group as a scalar when they agree, else an array over sets."""
    if all(v == values[0] for v in values):
        return values[0]
    return np.repeat(np.asarray(values, dtype=float), n)


def _lag_coefficient(taus: Sequence[float], dt: float, n: int) -> Any:
    """``1 - exp(-dt / tau)`` per group (1 where tau <= 0); None when every tau <= 0."""
    if all(t <= 0.0 for t in taus):
        return None
    return _group_values([1.0 - math.exp(-dt / t) if t > 0.0 else 1.0 for t in taus], n)


def simulate(
    scenario: Scenario,
    gains: GainSets,
    vehicles: Sequence[Unicycle] | None = None,
    *,
    settle_s: float | None = None,
    keep: bool = False,
    progress: Callable[[float], None] | None = None,
) -> list[Prediction]:
    """Fly ``scenario`` with every gain set on every vehicle (default: the scenario's) at once,
    as :func:`vfmav.sim.run` flies it with one; one :class:`Prediction` per vehicle.

    The vehicles may differ only in their lags and yaw dead time (limits, the rest of the
    inner loop and its being ideal or not are the first one's). ``settle_s``: where the
    judged window starts (None: :func:`settle_time`). ``keep`` keeps the per-step positions
    and errors; ``progress`` is called with the share of steps done."""
    check_supported(scenario)
    cars = [scenario.vehicle] if vehicles is None else list(vehicles)
    base = cars[0]
    for car in cars[1:]:
        if (
            car.limits != base.limits
            or car.inner.ideal != base.inner.ideal
            or dataclasses.replace(car.inner, yaw_dead_time_s=0.0)
            != dataclasses.replace(base.inner, yaw_dead_time_s=0.0)
        ):
            raise ValueError("the vehicles of one batch may differ only in lags and dead time")
    with np.errstate(all="ignore"):
        return _Batch(scenario, gains, cars, settle_s, keep).run(progress)


def settle_time(scenario: Scenario, start_error_m: float) -> float:
    """Where the judged window starts by default: 0 for a run that starts within
    ``service.tolerance_m`` of its reference (``start_error_m``), else a third of the run."""
    if start_error_m <= scenario.mission.service.tolerance_m:
        return 0.0
    return scenario.duration_s / 3.0


@dataclass
class _State:
    """A state the law works on, for many sets: position, heading, speed."""

    x: FloatArray
    y: FloatArray
    heading: FloatArray
    speed: FloatArray


class _Batch:
    """The closed loop of :func:`vfmav.sim.run` over arrays of size ``groups * N`` (the N
    gain sets once per vehicle, vehicle by vehicle). Each method mirrors one piece of the
    scalar code and names it."""

    def __init__(
        self,
        scenario: Scenario,
        gains: GainSets,
        cars: list[Unicycle],
        settle_s: float | None,
        keep: bool,
    ) -> None:
        sc = self.sc = scenario
        self.p = sc.params
        law = self.law = sc.gains
        self.lim = cars[0].limits
        self.n_sets = n_sets = len(gains)
        self.size = n_sets * len(cars)
        self.dt = dt = sc.dt_s
        self.n_steps = round(sc.duration_s / dt)
        self.tol = sc.mission.service.tolerance_m
        self.paper = law.form == "paper"
        self.traj = sc.trajectory
        self.settle_s = settle_s
        self.slices = [slice(g * n_sets, (g + 1) * n_sets) for g in range(len(cars))]

        groups = len(cars)
        self.k = np.tile(gains.k, groups)
        self.c = np.tile(gains.c, groups)
        self.speed_lead = np.tile(gains.speed_lead_s, groups)
        self.yaw_lead = yaw_lead = np.tile(gains.yaw_lead_s, groups)
        self.leads = not self.paper and bool(np.any(yaw_lead > 0.0))
        self.led = yaw_lead > 0.0
        self.some_unled = bool(np.any(~self.led))

        self._init_vehicle(cars)
        self._init_guidance()
        self._init_figures(keep)

    # -- set-up ------------------------------------------------------------------------
    def _init_vehicle(self, cars: list[Unicycle]) -> None:
        ip = cars[0].inner
        lim = self.lim
        n = self.n_sets
        self.n_sub = 1 if ip.ideal else max(1, math.ceil(self.dt / MAX_SUBSTEP_S - 1e-9))
        h = self.h = self.dt / self.n_sub
        self.alpha_v = _lag_coefficient([car.lags.speed_tau_s for car in cars], h, n)
        self.alpha_w = _lag_coefficient([car.lags.yaw_rate_tau_s for car in cars], h, n)
        self.alpha_c = (1.0 - math.exp(-h / ip.yaw_recover_s)) if ip.yaw_recover_s > 0.0 else None
        self.dead = [car.inner.yaw_dead_time_s for car in cars]
        self.acc_h = lim.accel_max_m_s2 * h
        self.yacc_h = ip.yaw_accel_max_rad_s2 * h
        self.integ = ip.speed_integrator_s
        self.g_extra = ip.yaw_gain - ip.yaw_initial_gain
        self.g0 = ip.yaw_initial_gain
        # |w| <= (|g0| + |g - g0|) max|delayed| <= that times the yaw-rate limit
        w_most = (abs(self.g0) + abs(self.g_extra)) * lim.yaw_rate_max_rad_s
        self.taylor = w_most * 0.5 * h < TAYLOR_HALF_ANGLE_RAD

        est = self.est = self.sc.estimate
        self.draws = (
            np.random.default_rng(self.sc.mission.sim.seed).standard_normal((self.n_steps + 1, 5))
            if est.noisy
            else None
        )
        # the slow wander at each step (the same for every set), as vfmav sim draws it
        self.wander = np.zeros((self.n_steps + 1, 4))
        if est.wanders:
            w = Wander(est, self.sc.mission.sim.seed)
            self.wander[:] = [w.at(n * self.dt) for n in range(self.n_steps + 1)]
        st, size = self.sc.start, self.size
        self.x = np.full(size, st.x_m)
        self.y = np.full(size, st.y_m)
        self.psi = np.full(size, st.heading_rad)
        self.v = np.full(size, st.speed_m_s)
        self.lateral = np.zeros(size)  # the velocity's error from acceleration (m/s)
        self.ramp = self.v.copy()
        self.integral = np.zeros(size)
        self.delayed = np.zeros(size)
        self.slewed = np.zeros(size)
        self.lagged = np.zeros(size)
        self.catch_up = np.zeros(size)
        self.clock = 0.0
        self.pending: list[collections.deque[tuple[float, FloatArray]]] = [
            collections.deque() for _ in cars
        ]

    def _init_guidance(self) -> None:
        p, law, size, dt = self.p, self.law, self.size, self.dt
        segs = self.segs = _Segments(self.sc.path)
        path_mode = self.traj is None
        self.cursor = _Cursor(segs, size) if path_mode else None
        self.lead_cursor = _Cursor(segs, size) if path_mode and self.leads else None
        self.previous = np.zeros(size)
        self.speed_state = np.zeros(size)
        self.creep_side = np.zeros(size)
        self.creep_s = np.zeros(size)
        self.slip = np.zeros(size)
        self.has_slip = np.zeros(size, dtype=bool)
        self.creeps = not self.paper and not self.lim.can_pivot and law.creep_speed_m_s > 0.0
        self.follow = path_mode and p.speed_follow
        self.turn_time = dt if self.paper else max(dt, law.turn_time_s)
        self.a_slip = dt / (p.course_filter_s + dt) if p.course_filter_s > 0.0 else 0.0
        # the yaw lead: the commands sent over the last lead, each held to the next
        yaw_lead = self.yaw_lead
        self.hist_n = max(1, math.ceil(float(np.max(yaw_lead)) / dt) + 1) if self.leads else 1
        self.hist = np.zeros((self.hist_n, size))
        self.weights = np.zeros((self.hist_n, size))
        if self.leads:
            safe = np.where(self.led, yaw_lead, 1.0)
            for j in range(self.hist_n):  # the command of j + 1 steps ago: [t-(j+1)dt, t-j dt)
                overlap = np.clip(yaw_lead - j * dt, 0.0, dt)
                self.weights[j] = np.where(self.led, overlap / safe, 0.0)
        self.lead_values, self.lead_index = np.unique(yaw_lead, return_inverse=True)

    def _init_figures(self, keep: bool) -> None:
        size, n_steps = self.size, self.n_steps
        self.cross = _CrossTrack(self.segs, size)
        self.acquired_at = np.full(size, -1, dtype=np.intp)
        self.peak = np.zeros(size)
        self.sum_sq = np.zeros(size)
        self.late_peak = np.zeros(size)
        self.acq_sum_sq = np.zeros(size)
        self.acq_count = np.zeros(size)
        self.err = np.zeros(size)
        self.from_step = 0
        self.late_from = LATE_SHARE * n_steps * self.dt
        self.kept: dict[str, FloatArray] = {}
        if keep:
            for name in ("x", "y", "cross_track", "tracking_error"):
                self.kept[name] = np.full((n_steps + 1, size), np.nan)

    # -- the loop ------------------------------------------------------------------------
    def run(self, progress: Callable[[float], None] | None) -> list[Prediction]:
        every = max(1, (self.n_steps + 1) // 100)
        for n in range(self.n_steps + 1):
            t = n * self.dt
            state = self.over_ground(*self.measure(n))
            ref = self.reference(t, state)
            law_state, law_ref = self.lead(n, t, state, ref)
            cmd_v, cmd_w = self.guide(n, law_state, law_ref)
            self.figures(n, t, ref)
            if progress is not None and n % every == 0:
                progress(n / (self.n_steps + 1))
            if n < self.n_steps:
                self.vehicle_step(cmd_v, cmd_w)
        if progress is not None:
            progress(1.0)
        return self.predictions()

    def measure(self, n: int) -> tuple[FloatArray, ...]:
        """:func:`vfmav.model.measure` (one draw a step, the same for every set) and
        :func:`vfmav.guidance.reported_state`: (x, y, heading, forward speed, vx, vy)."""
        est, x, y, psi, v = self.est, self.x, self.y, self.psi, self.v
        turn = est.velocity_bias_rad + self.wander[n, 1]
        course = psi + turn if turn else psi
        vx = v * np.cos(course) + self.wander[n, 2]
        vy = v * np.sin(course) + self.wander[n, 3]
        if est.velocity_coupling_s > 0.0:
            vx = vx - self.lateral * np.sin(psi)
            vy = vy + self.lateral * np.cos(psi)
        hm = psi + est.heading_bias_rad + self.wander[n, 0]
        if self.draws is not None:
            e = self.draws[n]
            x = x + est.position_noise_m * e[0]
            y = y + est.position_noise_m * e[1]
            vx = vx + est.velocity_noise_m_s * e[2]
            vy = vy + est.velocity_noise_m_s * e[3]
            hm = hm + est.heading_noise_rad * e[4]
        hm = _wrap_pi(hm)
        return x, y, hm, vx * np.cos(hm) + vy * np.sin(hm), vx, vy

    def over_ground(
        self,
        x: FloatArray,
        y: FloatArray,
        hm: FloatArray,
        fwd: FloatArray,
        vx: FloatArray,
        vy: FloatArray,
    ) -> _State:
        """:meth:`vfmav.guidance.Guidance.over_ground`."""
        if self.paper:
            return _State(x, y, hm, fwd)
        ground = np.hypot(vx, vy)
        raw = (ground <= 0.0) | (ground < self.p.course_min_speed_m_s) | (fwd <= 0.0)
        course = np.arctan2(vy, vx)
        if self.p.course_filter_s <= 0.0:
            heading = np.where(raw, hm, course)
        else:
            diff = _remainder(course - hm)
            upd = ~raw
            first = upd & ~self.has_slip
            later = upd & self.has_slip
            slip = self.slip
            moved = slip + self.a_slip * _remainder(diff - slip)
            self.slip = np.where(first, diff, np.where(later, moved, slip))
            self.has_slip |= upd
            heading = np.where(raw, hm, hm + self.slip)
        return _State(x, y, heading, np.where(raw, fwd, ground))

    def reference(self, t: float, state: _State) -> _Ref:
        """:meth:`vfmav.guidance.Guidance.step`'s reference: ``Sr(t)``, or the path cursor's
        closest point (held at the speed the vehicle can hold with ``speed_follow``)."""
        if self.traj is not None:
            r = self.traj.sample(t)
            return _Ref(r.x_m, r.y_m, r.heading_rad, r.speed_m_s, r.yaw_rate_rad_s)
        assert self.cursor is not None
        ref = self.segs.reference(*self.cursor.closest(state.x, state.y))
        return _held(ref, state.speed, self.lim, self.law.speed_band_m_s) if self.follow else ref

    def lead(self, n: int, t: float, state: _State, ref: _Ref) -> tuple[_State, _Ref]:
        """The yaw lead of :meth:`vfmav.guidance.Guidance.step`: the state predicted on the arc
        of the yaw rates in flight (``_in_flight_yaw_rate``, :func:`vfmav.law.predict`) and
        the reference of then; the sets without a lead keep ``state`` and ``ref``."""
        if not self.leads or n == 0:
            return state, ref
        w_if = np.zeros(self.size)
        for j in range(self.hist_n):
            w_if += self.weights[j] * self.hist[(n - 1 - j) % self.hist_n]
        px, py, ppsi = _arc(state.x, state.y, state.heading, state.speed, w_if, self.yaw_lead)
        if self.traj is not None:
            samples = [self.traj.sample(t + float(lv)) for lv in self.lead_values]
            i = self.lead_index
            lref = _Ref(
                np.array([q.x_m for q in samples])[i],
                np.array([q.y_m for q in samples])[i],
                np.array([q.heading_rad for q in samples])[i],
                np.array([q.speed_m_s for q in samples])[i],
                np.array([q.yaw_rate_rad_s for q in samples])[i],
            )
        else:
            assert self.lead_cursor is not None
            lref = self.segs.reference(*self.lead_cursor.closest(px, py))
            if self.follow:
                lref = _held(lref, state.speed, self.lim, self.law.speed_band_m_s)
        if not self.some_unled:
            return _State(px, py, ppsi, state.speed), lref
        led = self.led
        predicted = _State(
            np.where(led, px, state.x),
            np.where(led, py, state.y),
            np.where(led, ppsi, state.heading),
            state.speed,
        )
        return predicted, lref.where(led, ref)

    def guide(self, n: int, s: _State, ref: _Ref) -> tuple[FloatArray, FloatArray]:
        """:func:`vfmav.law.guide` (no obstacle force) with :meth:`Limits.apply`; keeps the
        speed state, the last command and the yaw rates sent, as the guidance does."""
        law, lim, dt, k, c = self.law, self.lim, self.dt, self.k, self.c
        speed = s.speed
        fx, fy = np.cos(s.heading), np.sin(s.heading)
        vx = speed * fx
        vy = speed * fy
        rc, rs = np.cos(ref.heading), np.sin(ref.heading)
        tx = k * (ref.x - s.x) + -c * (vx - ref.speed * rc)
        ty = k * (ref.y - s.y) + -c * (vy - ref.speed * rs)
        if law.centripetal:
            fcx, fcy = _centripetal(s.x, s.y, ref, vx, vy, rc, rs, law.feedforward)
            tx = tx + fcx
            ty = ty + fcy
        f_fwd = tx * fx + ty * fy
        f_lat = -tx * fy + ty * fx + 0.0
        floor = law.turn_speed_floor_m_s
        divisor = np.maximum(np.maximum(np.abs(speed), np.hypot(tx, ty) * self.turn_time), floor)
        if self.paper:
            raw_v = speed + dt * f_fwd
        else:
            band = law.speed_band_m_s
            base = speed if n == 0 else self.speed_state
            v_state = np.minimum(np.maximum(base + dt * f_fwd, speed - band), speed + band)
            v_state = np.minimum(np.maximum(v_state, lim.speed_min_m_s), lim.speed_max_m_s)
            raw_v = v_state + self.speed_lead * f_fwd
            self.speed_state = v_state
        raw_w = np.where(speed < -floor, -1.0, 1.0) * f_lat / divisor
        if self.creeps:
            raw_v, raw_w, self.creep_side = _creep(
                raw_v, raw_w, f_fwd, f_lat, k, law, lim, self.creep_side
            )
            # Guidance.step: a creep that has lasted CREEP_MAX_S is a stop
            self.creep_s = np.where(self.creep_side != 0.0, self.creep_s + dt, 0.0)
            gave_up = self.creep_s > CREEP_MAX_S
            if gave_up.any():
                raw_v = np.where(gave_up, 0.0, raw_v)
                raw_w = np.where(gave_up, 0.0, raw_w)
        prev = speed if n == 0 else self.previous
        dv = lim.accel_max_m_s2 * dt
        cmd_v = np.minimum(np.maximum(raw_v, prev - dv), prev + dv) if math.isfinite(dv) else raw_v
        cmd_v = np.minimum(np.maximum(cmd_v, lim.speed_min_m_s), lim.speed_max_m_s)
        cmd_w = _clamp_yaw(lim, raw_w, cmd_v)
        self.previous = cmd_v
        if self.leads:
            self.hist[n % self.hist_n] = cmd_w
            if n == 0:  # before the first command the vehicle did the first one's rate
                self.hist[:] = cmd_w
        return cmd_v, cmd_w

    def figures(self, n: int, t: float, ref: _Ref) -> None:
        """The figures of :class:`Prediction` on the true position (as vfmav.metrics)."""
        x, y = self.x, self.y
        err = self.err = np.hypot(ref.x - x, ref.y - y)
        acq = self.acquired_at
        acq[(acq < 0) & (err <= self.tol)] = n
        if n == 0:
            settle = self.settle_s
            if settle is None:
                settle = settle_time(self.sc, float(np.max(err)))
            self.from_step = min(max(0, math.ceil(settle / self.dt - 1e-9)), self.n_steps)
        got = acq >= 0
        judged = n >= self.from_step
        if judged or np.all(got):
            xt = self.cross.distances(x, y, None)
            if judged:
                np.maximum(self.peak, xt, out=self.peak)
                self.sum_sq += xt * xt
                if t >= self.late_from:
                    np.maximum(self.late_peak, xt, out=self.late_peak)
            self.acq_sum_sq += np.where(got, xt * xt, 0.0)
            self.acq_count += got
            if self.kept:
                self.kept["cross_track"][n] = xt
        else:
            on = np.nonzero(got)[0]
            if len(on):
                xt = self.cross.distances(x[on], y[on], on)
                self.acq_sum_sq[on] += xt * xt
                self.acq_count[on] += 1.0
                if self.kept:
                    self.kept["cross_track"][n, on] = xt
        if self.kept:
            self.kept["x"][n] = x
            self.kept["y"][n] = y
            self.kept["tracking_error"][n] = err

    def vehicle_step(self, cmd_v: FloatArray, cmd_w: FloatArray) -> None:
        """:meth:`vfmav.model.Unicycle.step`: sub-steps of speed loop, yaw dead time (one
        pending queue per vehicle: every set's setpoints change at the same times), yaw-rate
        loop, steering bound and arc."""
        lim, h = self.lim, self.h
        v_target = np.minimum(np.maximum(cmd_v, lim.speed_min_m_s), lim.speed_max_m_s)
        wm = lim.yaw_rate_max_rad_s
        w_target = cmd_w if math.isinf(wm) else np.maximum(-wm, np.minimum(wm, cmd_w))
        x, y, psi, v, ramp, integral = self.x, self.y, self.psi, self.v, self.ramp, self.integral
        slewed, lagged, catch_up, delayed = self.slewed, self.lagged, self.catch_up, self.delayed
        alpha_v, alpha_w, alpha_c = self.alpha_v, self.alpha_w, self.alpha_c
        for _ in range(self.n_sub):
            # speed loop (vfmav.model.speed_response)
            if math.isfinite(self.acc_h):
                ramp = np.minimum(np.maximum(v_target, ramp - self.acc_h), ramp + self.acc_h)
            else:
                ramp = v_target
            v = ramp + integral if alpha_v is None else v + (ramp + integral - v) * alpha_v
            if self.integ > 0.0:
                integral = integral + (ramp - v) * h / self.integ
            # yaw dead time: Unicycle._substep's pending setpoints
            self.clock = clock = self.clock + h
            for g, sl in enumerate(self.slices):
                if self.dead[g] > 0.0:
                    queue = self.pending[g]
                    if not queue or queue[-1][1] is not w_target:
                        queue.append((clock + self.dead[g] - 1e-9, w_target))
                    while queue and queue[0][0] <= clock:
                        delayed[sl] = queue.popleft()[1][sl]
                else:
                    delayed[sl] = w_target[sl]
            # yaw-rate loop (vfmav.model.yaw_response)
            if math.isfinite(self.yacc_h):
                slewed = np.minimum(np.maximum(delayed, slewed - self.yacc_h), slewed + self.yacc_h)
            else:
                slewed = delayed.copy()
            lagged = slewed if alpha_w is None else lagged + (slewed - lagged) * alpha_w
            target = self.g_extra * lagged
            catch_up = target if alpha_c is None else catch_up + (target - catch_up) * alpha_c
            w = self.g0 * lagged + catch_up
            if lim.speed_bound:  # the steering's bound at the speed of the moment
                bound = yaw_rate_bound(lim, v)
                np.minimum(w, bound, out=w)
                np.maximum(w, -bound, out=w)
            # vfmav.geometry.arc as the chord of the arc; the heading is wrapped once a step
            half = w * (0.5 * h)
            if self.taylor or float(np.max(np.abs(half))) < TAYLOR_HALF_ANGLE_RAD:
                sq = half * half
                chord = sq * (1.0 / 120.0)
                chord -= 1.0 / 6.0
                chord *= sq
                chord += 1.0
            else:
                chord = np.divide(np.sin(half), half, out=np.ones_like(half), where=half != 0)
            chord *= v
            chord *= h
            mid = psi + half
            x = x + chord * np.cos(mid)
            y = y + chord * np.sin(mid)
            psi = mid + half
        tau = self.est.velocity_coupling_s
        if tau > 0.0:  # vfmav.model.lateral_error
            decay = math.exp(-self.dt / tau)
            gain = self.est.heading_bias_rad / self.dt * tau * (1.0 - decay)
            self.lateral = self.lateral * decay + gain * (v - self.v)
        self.x, self.y, self.psi, self.v = x, y, _wrap_pi(psi), v
        self.ramp, self.integral = ramp, integral
        self.slewed, self.lagged, self.catch_up = slewed, lagged, catch_up

    def predictions(self) -> list[Prediction]:
        tol, dt = self.tol, self.dt
        acq = self.acquired_at
        t_acq = np.where(acq >= 0, acq * dt, np.inf)
        rms = np.sqrt(self.sum_sq / (self.n_steps + 1 - self.from_step))
        finite = (
            np.isfinite(self.x)
            & np.isfinite(self.y)
            & np.isfinite(self.peak)
            & np.isfinite(self.sum_sq)
        )
        peak = np.where(finite, self.peak, np.inf)
        rms = np.where(finite, rms, np.inf)
        late_peak = np.where(finite, self.late_peak, np.inf)
        err = np.where(finite & np.isfinite(self.err), self.err, np.inf)
        acquired_rms = np.where(
            acq >= 0, np.sqrt(self.acq_sum_sq / np.maximum(self.acq_count, 1.0)), np.inf
        )
        on_track = finite & (acq >= 0) & (err <= tol) & (acquired_rms <= tol)
        return [
            Prediction(
                peak[sl].copy(),
                rms[sl].copy(),
                late_peak[sl].copy(),
                t_acq[sl].copy(),
                acquired_rms[sl].copy(),
                err[sl].copy(),
                on_track[sl].copy(),
                self.from_step * dt,
                tol,
                **{name: a[:, sl].copy() for name, a in self.kept.items()},
            )
            for sl in self.slices
        ]


def _held(ref: _Ref, speed: FloatArray, lim: Limits, band: float) -> _Ref:
    """:meth:`vfmav.guidance.Guidance.held` of many references."""
    cap = np.minimum(lim.speed_max_m_s, np.maximum(speed, 0.0) + band)
    over = ref.speed > cap
    if not np.any(over):
        return ref
    curvature = ref.yaw_rate / np.where(over, ref.speed, 1.0)
    return _Ref(
        ref.x,
        ref.y,
        ref.heading,
        np.where(over, cap, ref.speed),
        np.where(over, curvature * cap, ref.yaw_rate),
    )


def _centripetal(
    px: FloatArray,
    py: FloatArray,
    ref: _Ref,
    vx: FloatArray,
    vy: FloatArray,
    rc: FloatArray,
    rs: FloatArray,
    mode: str,
) -> tuple[FloatArray, FloatArray]:
    """:func:`vfmav.law.centripetal_force` of many states (the reference's speed rate is 0:
    neither reference kind gives one)."""
    w_r = ref.yaw_rate
    if mode == "reference-acceleration":
        a_n = ref.speed * w_r
        return 0.0 * rc - a_n * rs, 0.0 * rs + a_n * rc
    turning = np.abs(w_r) >= MIN_REF_YAW_RATE_RAD_S
    r = ref.speed / np.where(turning, np.abs(w_r), 1.0)
    side = ref.heading + np.copysign(math.pi / 2.0, w_r)
    ox = ref.x + r * np.cos(side)
    oy = ref.y + r * np.sin(side)
    dx, dy = ox - px, oy - py
    dist = np.hypot(dx, dy)
    on = turning & (dist >= MIN_CENTRE_DISTANCE_M)
    safe = np.where(on, dist, 1.0)
    ux, uy = dx / safe, dy / safe
    v_t = -vx * uy + vy * ux
    magnitude = np.where(on, v_t * v_t / safe, 0.0)
    return magnitude * ux, magnitude * uy


def _creep(
    raw_v: FloatArray,
    raw_w: FloatArray,
    f_fwd: FloatArray,
    f_lat: FloatArray,
    k: FloatArray,
    gains: Any,
    lim: Limits,
    side: FloatArray,
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """:func:`vfmav.law.creep` of many commands (for a vehicle that cannot pivot)."""
    off = np.arctan2(f_lat, f_fwd)
    total = np.hypot(f_fwd, f_lat)
    on = (
        (raw_v < gains.creep_speed_m_s)
        & (np.abs(off) >= CREEP_ANGLE_RAD)
        & (total >= k * CREEP_MIN_OFFSET_M)
    )
    v = np.full_like(raw_v, min(gains.creep_speed_m_s, lim.speed_max_m_s))
    turn = np.where(f_lat != 0.0, np.copysign(1.0, f_lat), np.where(side != 0.0, side, 1.0))
    turn = np.where((np.abs(off) >= BEHIND_RAD) & (side != 0.0), side, turn)
    w = np.where(np.abs(off) > math.pi / 2.0, turn * yaw_rate_bound(lim, v), raw_w)
    return np.where(on, v, raw_v), np.where(on, w, raw_w), np.where(on, turn, 0.0)


def run_figures(result: Any, settle_s: float) -> dict[str, Any]:
    """The figures of :class:`Prediction` for one :func:`vfmav.sim.run` result, from its log
    with :mod:`vfmav.metrics`' definitions (what the batch must reproduce)."""
    from vfmav import metrics

    sc = result.scenario
    series = result.log.series(False)
    xt = sc.path.distances(series.x, series.y)
    err = np.hypot(series.ref_x - series.x, series.ref_y - series.y)
    dt = sc.dt_s
    n = len(xt)
    from_step = min(max(0, math.ceil(settle_s / dt - 1e-9)), n - 1)
    window = xt[from_step:]
    late = xt[np.arange(n) * dt >= LATE_SHARE * (n - 1) * dt]
    judged = metrics.on_track(series.t, err, xt, sc.mission.service.tolerance_m)
    return {
        "peak_m": float(np.max(window)),
        "rms_m": float(np.sqrt(np.mean(window * window))),
        "late_peak_m": float(np.max(late)) if len(late) else 0.0,
        "acquired_s": judged["acquired_s"],
        "acquired_rms_m": judged["rms_cross_track_acquired_m"],
        "final_error_m": float(err[-1]),
        "on_track": judged["on_track"],
        "x": series.x,
        "y": series.y,
    }


# -- the search ----------------------------------------------------------------------------
def admissible(nominal: Prediction, margin: Prediction) -> BoolArray:
    """The sets that pass the stability margin of the module text."""
    tol = nominal.tolerance_m
    ok: BoolArray = (
        nominal.on_track
        & np.isfinite(nominal.peak_m)
        & margin.on_track
        & (margin.peak_m <= tol)
        & (margin.late_peak_m <= GROWTH * nominal.late_peak_m + GROWTH_SLACK_SHARE * tol)
    )
    return ok


def choose(nominal: Prediction, ok: BoolArray) -> int | None:
    """The best admissible set: the least peak; among those within :data:`PEAK_TIE_M` or
    :data:`PEAK_TIE_SHARE` of it, the least RMS (None when none is admissible)."""
    if not np.any(ok):
        return None
    least = float(np.min(nominal.peak_m[ok]))
    near = np.nonzero(ok & (nominal.peak_m <= least + max(PEAK_TIE_M, PEAK_TIE_SHARE * least)))
    idx = near[0]
    return int(idx[np.argmin(nominal.rms_m[idx])])


@dataclass
class TuneResult:
    """A search: set 0 is the mission's own, the rest the grid's (in :meth:`Grid.sets`
    order)."""

    scenario: Scenario
    grid: Grid
    sets: GainSets
    nominal: Prediction
    margin: Prediction
    admissible: BoolArray
    best: int | None
    margin_factor: float
    margin_car: Unicycle
    seconds: float

    @property
    def steps(self) -> int:
        return round(self.scenario.duration_s / self.scenario.dt_s)

    @property
    def rate(self) -> float:
        """Gain sets per second of wall time (each flown nominally and with the margin)."""
        return len(self.sets) / self.seconds if self.seconds > 0 else math.inf

    def figures(self, i: int) -> dict[str, Any]:
        """Gains and predictions of set ``i``."""
        k, c, speed_lead, yaw_lead = self.sets.take(i)
        nom, mar = self.nominal, self.margin
        return {
            "k": k,
            "c": c,
            "zeta": c / (2.0 * math.sqrt(k)),
            "speed_lead_s": speed_lead,
            "yaw_lead_s": yaw_lead,
            "peak_m": _num(nom.peak_m[i]),
            "rms_m": _num(nom.rms_m[i]),
            "acquired_s": _num(nom.acquired_s[i]),
            "on_track": bool(nom.on_track[i]),
            "late_peak_m": _num(nom.late_peak_m[i]),
            "margin_peak_m": _num(mar.peak_m[i]),
            "margin_late_peak_m": _num(mar.late_peak_m[i]),
            "margin_on_track": bool(mar.on_track[i]),
            "admissible": bool(self.admissible[i]),
        }


def _num(x: Any) -> float | None:
    """A float for JSON (None for inf or NaN)."""
    v = float(x)
    return v if math.isfinite(v) else None


def tune(
    scenario: Scenario,
    grid: Grid | None = None,
    margin: float = MARGIN,
    settle_s: float | None = None,
    progress: Callable[[float], None] | None = None,
) -> TuneResult:
    """Fly the mission's gains and every set of ``grid`` (default :func:`default_grid`), each
    on the vehicle and on the margin vehicle (:func:`margin_vehicle`), and choose."""
    check_supported(scenario)
    grid = grid or default_grid(scenario)
    sets = mission_gains(scenario).join(grid.sets())
    car = margin_vehicle(scenario.vehicle, margin, scenario.dt_s)
    t0 = time.perf_counter()
    nominal, marg = simulate(
        scenario, sets, [scenario.vehicle, car], settle_s=settle_s, progress=progress
    )
    seconds = time.perf_counter() - t0
    ok = admissible(nominal, marg)
    return TuneResult(
        scenario, grid, sets, nominal, marg, ok, choose(nominal, ok), margin, car, seconds
    )


def check_with_sim(result: TuneResult, i: int) -> dict[str, Any]:
    """Fly set ``i`` with :func:`vfmav.sim.run` and compare its figures with the batch's."""
    from vfmav import sim

    run = sim.run(with_gains(result.scenario, result.sets.take(i)))
    got = run_figures(run, result.nominal.settle_s)
    diff = max(
        abs(got["peak_m"] - float(result.nominal.peak_m[i])),
        abs(got["rms_m"] - float(result.nominal.rms_m[i])),
    )
    return {"peak_m": got["peak_m"], "rms_m": got["rms_m"], "difference_m": diff}


# -- files ---------------------------------------------------------------------------------
def _read_yaml(path: str) -> Any:
    try:
        text = FsPath(path).read_text(encoding="utf-8")
    except OSError as exc:
        raise TuneError(f"{path}: cannot read: {exc.strerror or exc}") from None
    except UnicodeDecodeError as exc:
        raise TuneError(f"{path}: not UTF-8 text (byte {exc.start})") from None
    try:
        return mission_mod.load_yaml(text)
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        at = f" line {mark.line + 1}:" if mark is not None else ""
        problem = getattr(exc, "problem", None) or "invalid YAML"
        raise TuneError(f"{path}:{at} bad YAML: {problem}") from None


def load(mission_path: str, vehicle_path: str | None = None) -> tuple[dict[str, Any], Scenario]:
    """The mission's YAML data (with ``vehicle_path``'s ``vehicle`` block in place of its
    own; the mission's ``vehicle.start`` is kept when the block has none) and its scenario."""
    try:
        mission_mod.load(mission_path)
    except mission_mod.MissionError as exc:
        raise TuneError(str(exc)) from None
    data = _read_yaml(mission_path)
    if vehicle_path is not None:
        given = _read_yaml(vehicle_path)
        block = given.get("vehicle") if isinstance(given, dict) else None
        if not isinstance(block, dict):
            raise TuneError(f"{vehicle_path}: vehicle: expected a `vehicle:` block (a mapping)")
        old = data.get("vehicle") if isinstance(data.get("vehicle"), dict) else {}
        block = dict(block)
        if "start" not in block and "start" in old:
            block["start"] = old["start"]
        data = {**data, "vehicle": block}
    try:
        m = mission_mod.from_dict(data, mission_path)
    except mission_mod.MissionError as exc:
        if vehicle_path is not None and exc.where.startswith("vehicle"):
            where = mission_mod.MissionError(vehicle_path, exc.where, exc.message)
            raise TuneError(str(where)) from None
        raise TuneError(str(exc)) from None
    try:
        scenario = build(m)
    except ValueError as exc:
        raise TuneError(f"{mission_path}: reference: {exc}") from None
    check_supported(scenario)
    return data, scenario


def tuned_yaml(data: dict[str, Any], gains: tuple[float, float, float, float], note: str) -> str:
    """The mission's YAML with ``guidance.k``, ``c``, ``speed_lead_s`` and ``yaw_lead_s``
    set to ``gains``, headed by the comment ``note``."""
    out = dict(data)
    g = dict(out.get("guidance") or {})
    g["k"], g["c"], g["speed_lead_s"], g["yaw_lead_s"] = (float(v) for v in gains)
    out["guidance"] = g
    body = yaml.safe_dump(out, sort_keys=False, default_flow_style=None, width=100)
    return f"# {note}\n{body}"


# -- the map -------------------------------------------------------------------------------
def _edges(values: Sequence[float], log: bool) -> FloatArray:
    v = np.log10(np.asarray(values, dtype=float)) if log else np.asarray(values, dtype=float)
    if len(v) == 1:
        pad = 0.05 if log else 0.1 * max(abs(float(v[0])), 1e-3)
        e = np.array([v[0] - pad, v[0] + pad])
    else:
        mids = 0.5 * (v[1:] + v[:-1])
        e = np.concatenate([[v[0] - (mids[0] - v[0])], mids, [v[-1] + (v[-1] - mids[-1])]])
    out: FloatArray = 10.0**e if log else e
    return out


def cell_best(result: TuneResult) -> tuple[FloatArray, list[list[int | None]]]:
    """For each (k, zeta) cell of the grid: the peak of its best admissible set over the
    leads (NaN: none admissible) and that set's index."""
    g = result.grid
    nk, nz = len(g.k), len(g.zeta)
    per_cell = len(g.speed_lead_s) * len(g.yaw_lead_s)
    peak = np.full((nz, nk), np.nan)
    which: list[list[int | None]] = [[None] * nk for _ in range(nz)]
    for a in range(nk):
        for b in range(nz):
            first = 1 + (a * nz + b) * per_cell
            ok = np.zeros(len(result.sets), dtype=bool)
            ok[first : first + per_cell] = result.admissible[first : first + per_cell]
            best = choose(result.nominal, ok)
            if best is not None:
                peak[b, a] = result.nominal.peak_m[best]
                which[b][a] = best
    return peak, which


def write_plot(result: TuneResult, out: FsPath) -> None:
    """The map of the search: the best admissible peak over (k, zeta), leads per cell."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.colors import LogNorm
    from matplotlib.ticker import FixedFormatter, FixedLocator, NullLocator

    g = result.grid
    peak, which = cell_best(result)
    fig, ax = plt.subplots(figsize=(9, 5.5))
    cmap = plt.get_cmap("viridis").copy()
    cmap.set_bad("0.85")
    finite = peak[np.isfinite(peak)]
    positive = finite[finite > 0.0]
    norm = None  # a log scale needs positive peaks (one that starts on its path may have 0)
    if len(positive):
        peak = np.maximum(peak, float(positive.min()))  # a 0 peak drawn as the least one
        norm = LogNorm(vmin=float(positive.min()), vmax=float(positive.max()))
    mesh = ax.pcolormesh(
        _edges(g.k, True), _edges(g.zeta, False), np.ma.masked_invalid(peak), cmap=cmap, norm=norm
    )
    fig.colorbar(mesh, ax=ax, label="peak cross-track (m), best leads of the cell")
    leads = len(g.speed_lead_s) * len(g.yaw_lead_s) > 1
    if leads and len(g.k) * len(g.zeta) <= 120:
        for b, row in enumerate(which):
            for a, i in enumerate(row):
                if i is not None:
                    _, _, sl, yl = result.sets.take(i)
                    ax.text(
                        g.k[a],
                        g.zeta[b],
                        f"{sl:.2g}/{yl:.2g}",
                        ha="center",
                        va="center",
                        fontsize=6,
                        color="w",
                    )
    m = result.figures(0)
    ax.plot(m["k"], m["zeta"], "P", color="C3", ms=10, mec="w", label="the mission's gains")
    if result.best is not None:
        best = result.figures(result.best)
        ax.plot(best["k"], best["zeta"], "*", color="C1", ms=16, mec="k", label="chosen")
    ax.set_xscale("log")
    ax.xaxis.set_major_locator(FixedLocator(list(g.k)))
    ax.xaxis.set_major_formatter(FixedFormatter([f"{k:.3g}" for k in g.k]))
    ax.xaxis.set_minor_locator(NullLocator())
    ax.set_xlabel("k (spring, 1/s²)")
    ax.set_ylabel("zeta = c / (2 sqrt k)")
    title = f"{result.scenario.mission.name}: peak cross-track (grey: nothing admissible)"
    if leads:
        title += "\ncell labels: speed lead / yaw lead (s)"
    ax.set_title(title, fontsize=10)
    ax.legend(loc="upper center", bbox_to_anchor=(0.5, -0.13), ncol=2, fontsize=8)
    fig.tight_layout()
    fig.savefig(out, dpi=110)
    plt.close(fig)


# -- the command line ----------------------------------------------------------------------
class _Bar:
    """A progress bar on stderr (a terminal only), redrawn every 2% of the steps."""

    def __init__(self, label: str) -> None:
        self.label = label
        self.shown = -1

    def __call__(self, share: float) -> None:
        pct = int(share * 50) * 2
        if pct == self.shown:
            return
        self.shown = pct
        bar = "#" * (pct // 4) + "." * (25 - pct // 4)
        end = "\n" if pct >= 100 else ""
        sys.stderr.write(f"\r{self.label} [{bar}] {pct:3d}%{end}")
        sys.stderr.flush()


def _values(text: str | None, name: str, lo: float, hi: float, lo_open: bool) -> tuple[float, ...]:
    """The comma-separated numbers of option ``name``, each within its range."""
    assert text is not None
    try:
        values = tuple(float(v) for v in text.split(",") if v.strip())
    except ValueError:
        raise TuneError(f"{name} {text!r}: expected comma-separated numbers") from None
    low = "> " if lo_open else ">= "
    for v in values:
        if not math.isfinite(v) or (v <= lo if lo_open else v < lo) or v > hi:
            raise TuneError(f"{name} {v:g}: each value must be {low}{lo:g} and <= {hi:g}")
    if not values:
        raise TuneError(f"{name}: no values given")
    return values


def grid_of(args: argparse.Namespace, scenario: Scenario) -> Grid:
    """The default grid with the axes the options give replaced."""
    g = default_grid(scenario)
    return Grid(
        _values(args.k, "--k", 0.0, 1e6, True) if args.k else g.k,
        _values(args.zeta, "--zeta", 0.0, 100.0, True) if args.zeta else g.zeta,
        _values(args.speed_lead, "--speed-lead", 0.0, 10.0, False)
        if args.speed_lead
        else g.speed_lead_s,
        _values(args.yaw_lead, "--yaw-lead", 0.0, 5.0, False) if args.yaw_lead else g.yaw_lead_s,
    )


def _rules(result: TuneResult) -> dict[str, str]:
    sc = result.scenario
    tol = sc.mission.service.tolerance_m
    settle = result.nominal.settle_s
    margin = describe_margin(sc.vehicle, result.margin_factor, sc.dt_s)
    window = (
        "over the whole run (the vehicle starts on its reference)"
        if settle <= 0.0
        else f"from {settle:g} s to the end (the vehicle starts off its reference)"
    )
    return {
        "judged": f"the cross-track (distance to the nearest point of the reference curve) "
        f"{window}",
        "objective": f"least peak; among the peaks within {PEAK_TIE_M * 1000:g} mm or "
        f"{PEAK_TIE_SHARE:.0%} of it, least RMS",
        "margin": f"lags and yaw dead time {margin}: the run is on track, its peak within "
        f"{tol:g} m (service.tolerance_m) and its "
        f"peak over the last quarter at most {GROWTH:g} x the nominal's + "
        f"{GROWTH_SLACK_SHARE * tol:g} m; and the nominal run is on track",
    }


def edges_reached(result: TuneResult) -> list[str]:
    """The grid axes whose first or last value the chosen set takes (a wider grid may do
    better there)."""
    if result.best is None:
        return []
    f = result.figures(result.best)
    g = result.grid
    notes = []
    for name, values, value in (
        ("k", g.k, f["k"]),
        ("zeta", g.zeta, f["zeta"]),
        ("speed lead", g.speed_lead_s, f["speed_lead_s"]),
        ("yaw lead", g.yaw_lead_s, f["yaw_lead_s"]),
    ):
        if len(values) > 1 and math.isclose(value, min(values), rel_tol=1e-9, abs_tol=1e-12):
            notes.append(f"{name} {value:.3g} is the grid's least")
        elif len(values) > 1 and math.isclose(value, max(values), rel_tol=1e-9):
            notes.append(f"{name} {value:.3g} is the grid's largest")
    return notes


def _row(name: str, f: dict[str, Any]) -> str:
    def m(v: float | None, fmt: str) -> str:
        return "-" if v is None else format(v, fmt)

    return (
        f"{name:9s} {f['k']:8.4g} {f['c']:8.4g} {f['zeta']:6.3g} {f['speed_lead_s']:10.3g} "
        f"{f['yaw_lead_s']:9.3g} {m(f['peak_m'], '9.4g')} {m(f['rms_m'], '9.4g')} "
        f"{m(f['acquired_s'], '10.4g')} {m(f['margin_peak_m'], '13.4g')} "
        f"{'yes' if f['admissible'] else 'no':>10s}"
    )


def _plot_file(args: argparse.Namespace, name: str) -> tuple[FsPath | None, str]:
    """The file the map is written to (None: none), and why none is; raises
    :class:`TuneError` for a ``--plot`` that names no image file."""
    if args.no_plot:
        return None, ""
    from vfmav import plot

    if not plot.available():
        return None, "matplotlib is not installed: no plot (pip install 'vfmav[plot]')"
    from matplotlib.backend_bases import FigureCanvasBase

    out = FsPath(args.plot) if args.plot else FsPath("out") / f"{name}_tune.png"
    if not out.name.rstrip(".") or out.is_dir() or (args.plot or "").endswith(("/", os.sep)):
        raise TuneError(f"--plot {args.plot}: a folder, not a file name (FILE.png)")
    if not out.suffix:  # matplotlib adds one: name the file it writes
        out = out.with_name(out.name.rstrip(".") + ".png")
    formats = FigureCanvasBase.get_supported_filetypes()
    if out.suffix[1:].lower() not in formats:
        raise TuneError(
            f"--plot {args.plot}: {out.suffix!r} is not an image format "
            f"(known: {', '.join(sorted(formats))})"
        )
    return out, ""


def main(args: argparse.Namespace) -> int:
    """``vfmav tune``: see the module text. Returns the exit status (1: nothing admissible);
    a user's mistake raises :class:`TuneError`."""
    data, sc = load(args.mission, args.vehicle)
    grid = grid_of(args, sc)
    if not 1.0 <= args.margin <= 10.0:
        raise TuneError(f"--margin {args.margin:g}: must be within 1..10")
    if args.settle is not None and not 0.0 <= args.settle < sc.duration_s:
        raise TuneError(f"--settle {args.settle:g}: must be within 0..{sc.duration_s:g} s")
    write_to = FsPath(args.write) if args.write else None
    if write_to is not None and not write_to.parent.is_dir():
        raise TuneError(f"--write {args.write}: no such folder {str(write_to.parent)!r}")
    name = sc.mission.name
    plot_to, plot_note = _plot_file(args, name)
    bar = _Bar(f"tune {name}: {grid.size + 1} sets") if sys.stderr.isatty() else None
    result = tune(sc, grid, args.margin, args.settle, bar)
    rules = _rules(result)
    best = result.best
    mine = result.figures(0)
    chosen = result.figures(best) if best is not None else None
    check = check_with_sim(result, best) if best is not None else None
    edges = edges_reached(result)
    improvement = None
    if chosen is not None and mine["peak_m"] and mine["rms_m"]:
        improvement = {
            "peak": chosen["peak_m"] / mine["peak_m"] - 1.0,
            "rms": chosen["rms_m"] / mine["rms_m"] - 1.0,
        }

    plot_path: str | None = None
    if plot_to is not None:
        try:
            plot_to.parent.mkdir(parents=True, exist_ok=True)
            write_plot(result, plot_to)
            plot_path = str(plot_to)
        except OSError as exc:
            raise TuneError(f"--plot {plot_to}: cannot write: {exc.strerror or exc}") from None

    written: str | None = None
    if write_to is not None and best is not None and chosen is not None:
        note = (
            f"{name} with the gains of vfmav tune: predicted peak {chosen['peak_m']:.4g} m, "
            f"RMS {chosen['rms_m']:.4g} m ({rules['judged']})"
        )
        try:
            write_to.write_text(tuned_yaml(data, result.sets.take(best), note), encoding="utf-8")
        except OSError as exc:
            raise TuneError(f"--write {write_to}: cannot write: {exc.strerror or exc}") from None
        written = str(write_to)

    if args.json:
        m = margin_vehicle(sc.vehicle, args.margin, sc.dt_s)
        print(
            json.dumps(
                {
                    "mission": name,
                    "source": args.mission,
                    "vehicle": args.vehicle,
                    "sets": len(result.sets),
                    "grid": dataclasses.asdict(grid),
                    "steps": result.steps,
                    "dt_s": sc.dt_s,
                    "seconds": result.seconds,
                    "rate_sets_per_s": result.rate,
                    "judged": rules["judged"],
                    "judged_from_s": result.nominal.settle_s,
                    "objective": rules["objective"],
                    "margin": {
                        "factor": args.margin,
                        "rule": rules["margin"],
                        "speed_tau_s": m.lags.speed_tau_s,
                        "yaw_rate_tau_s": m.lags.yaw_rate_tau_s,
                        "yaw_dead_time_s": m.inner.yaw_dead_time_s,
                        "peak_bound_m": sc.mission.service.tolerance_m,
                        "late_growth": GROWTH,
                        "late_slack_m": GROWTH_SLACK_SHARE * sc.mission.service.tolerance_m,
                    },
                    "admissible_sets": int(np.count_nonzero(result.admissible)),
                    "mission_gains": mine,
                    "chosen": chosen,
                    "improvement": improvement,
                    "at_grid_edge": edges,
                    "check": check,
                    "plot": plot_path,
                    "written": written,
                }
            )
        )
    else:
        g = grid
        print(
            f"tune {name}: {len(result.sets)} gain sets (the mission's, and k {len(g.k)} x "
            f"zeta {len(g.zeta)} x speed lead {len(g.speed_lead_s)} x yaw lead "
            f"{len(g.yaw_lead_s)}), {result.steps} steps of {sc.dt_s:g} s"
            + (" (the paper's form: the leads do nothing)" if sc.gains.form == "paper" else "")
        )
        print(
            f"simulated in {result.seconds:.2f} s, each set nominally and with the margin: "
            f"{result.rate:.0f} gain sets/s"
        )
        print(f"judged:     {rules['judged']}")
        print(f"objective:  {rules['objective']}")
        print(f"margin:     {rules['margin']}")
        print(f"admissible: {np.count_nonzero(result.admissible)} of {len(result.sets)} sets")
        print(
            f"{'':9s} {'k':>8s} {'c':>8s} {'zeta':>6s} {'speed_lead':>10s} {'yaw_lead':>9s} "
            f"{'peak_m':>9s} {'rms_m':>9s} {'acquired_s':>10s} {'margin_peak_m':>13s} "
            f"{'admissible':>10s}"
        )
        print(_row("mission", mine))
        if chosen is not None:
            print(_row("chosen", chosen))
        if improvement is not None:
            print(
                f"tuning:     peak {improvement['peak']:+.0%}, RMS {improvement['rms']:+.0%} "
                "against the mission's gains"
            )
        if check is not None:
            print(
                f"vfmav sim:  the chosen gains give peak {check['peak_m']:.4g} m, RMS "
                f"{check['rms_m']:.4g} m (the batch agrees to {check['difference_m']:.1g} m)"
            )
        if edges:
            print(f"edge:       {'; '.join(edges)} (a wider grid may do better)")
        if plot_path:
            print(f"plot:       {plot_path}")
        elif plot_note:
            print(f"plot:       {plot_note}")
        if written:
            print(f"wrote:      {written}")
    if best is None:
        print(
            f"vfmav: tune {name}: no gain set of the grid is admissible (see the margin rule); "
            "nothing chosen" + (", nothing written" if write_to is not None else ""),
            file=sys.stderr,
        )
        return 1
    return 0
