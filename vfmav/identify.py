"""``vfmav identify``: measure a vehicle's inner loops and print the ``vehicle`` block for them.

In GUIDED (which only the pilot selects: identify never changes the mode or arms), the
vehicle is given a fixed plan of small steps, one setpoint per pose as the service sends them:

* at rest, then speed 0 -> ``speed_low`` -> ``speed_high`` (straight): the speed loop;
* at ``speed_high``, yaw rate 0 -> +``yaw_rate`` -> -``yaw_rate`` -> 0: the yaw-rate loop;
* ``speed_top`` (more than most autopilots allow): the top speed the autopilot lets it reach;
* ``turn_speed``, then a turn asking ``turn_rate`` at that speed and at ``speed_high``: the
  least turn radius of a car and the lateral-acceleration bound;
* a stop, and ``turn_rate`` asked at standstill: the steering kind (a vehicle that turns
  where it stands is skid-steered, one that does not has steered wheels);
* last, from rest, four laps of a gentle circle at ``speed_low`` (``circle_rate``): the one
  long steady leg, for the estimate's slow wander.

With the default steps it drives about 135 m ahead and 36 m to the right of where it starts
(measured on the built-in model of ArduPilot's car-like rover): give it 140 m by 40 m of
clear ground. The telemetry is asked at ``--rate`` and, where the autopilot denies that, at
the highest rate below it that it accepts (said, and written in the result).
From the telemetry (LOCAL_POSITION_NED and ATTITUDE, autopilot time) it fits, by least
squares on the model of :mod:`vfmav.model` driven by the setpoints actually sent:

* speed loop: ramp rate (``limits.accel_max_m_s2``), lag (``lags.speed_tau_s``), integrator
  (``inner_loop.speed_integrator_s``), against the forward speed;
* yaw-rate loop: dead time, slew, lag, steady gain, initial gain and its recovery time,
  against ATTITUDE.yawspeed;
* steering and speed bounds: see :func:`fit_turning`;
* estimate: velocity bias = on each straight run, the mean direction of the reported velocity
  less the direction of the chord the reported positions draw (weighted by the run's length);
  heading bias = mean of (heading - course over ground) while driving straight, plus the
  velocity bias (so that both are against the track, as the model takes them); noise
  from each sample of heading, position and velocity on the straight legs less the line
  through its neighbours on their own times (the streams come at uneven intervals); the slow
  wander of the heading (an angle) and of the velocity (m/s across the track, an additive
  error: ``estimate.velocity_wander_m_s``) against each sample's local track, on every
  steady leg, the circle above all: see :func:`wander`.

A dead time includes everything between the setpoint leaving and the vehicle answering (link,
autopilot loop, actuator), which is what guidance has to lead. Anything that goes wrong (the
pilot leaves GUIDED, the pose goes stale, the autopilot restarts) stops the vehicle and ends
the run without a result.
"""

from __future__ import annotations

import asyncio
import contextlib
import dataclasses
import logging
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import numpy.typing as npt

from vfmav import mission as mission_mod
from vfmav.guidance import build
from vfmav.law import Limits, VehicleState
from vfmav.mavlink.link import Endpoint
from vfmav.mavlink.telemetry import Pose
from vfmav.model import Estimate, InnerLoop, Lags, Unicycle, speed_response, yaw_response
from vfmav.service import GuidanceService, Options, ServiceError
from vfmav.service.core import Phase, Setpoint

log = logging.getLogger(__name__)
FloatArray = npt.NDArray[np.float64]
GRID_S = 0.005
"""Time step of the fitting simulation (the model's own sub-step)."""
SETTLE_S = 2.0
"""Straight-line samples this soon after a setpoint change are left out of the estimate's
statistics."""


@dataclass(frozen=True)
class Plan:
    """The step sequence: named legs of (duration s, speed m/s, yaw rate rad/s)."""

    speed_low_m_s: float = 2.0
    speed_high_m_s: float = 3.0
    yaw_rate_rad_s: float = 0.2
    turn_speed_m_s: float = 1.0
    """The tight turn's speed: slow enough that a car's least radius bounds its yaw rate."""
    turn_rate_rad_s: float = 2.5
    """Asked in the tight and fast turns and at standstill: more than most rovers can do, so
    that what comes back is the bound (turn radius, lateral acceleration, pivot rate)."""
    speed_top_m_s: float = 8.0
    """Asked on the last straight: the speed the autopilot lets the vehicle reach."""
    circle_rate_rad_s: float = 0.2
    """The circle's yaw rate, at ``speed_low``: a gentle turn (10 m radius at 2 m/s)."""
    circle_laps: int = 4
    """Laps asked, at ``circle_rate``, last in the plan: the one long steady leg, on which the
    estimate's slow wander is measured (straights long enough for correlation times of many
    seconds would need hundreds of metres)."""

    @property
    def named_legs(self) -> tuple[tuple[str, float, float, float], ...]:
        v1, v2, w = self.speed_low_m_s, self.speed_high_m_s, self.yaw_rate_rad_s
        big = self.turn_rate_rad_s
        return (
            ("rest", 2.0, 0.0, 0.0),
            ("speed-low", 8.0, v1, 0.0),
            ("speed-high", 7.0, v2, 0.0),
            ("yaw-right", 6.0, v2, w),
            ("yaw-left", 6.0, v2, -w),
            ("straight", 4.0, v2, 0.0),
            ("top-speed", 8.0, self.speed_top_m_s, 0.0),
            ("slow", 5.0, self.turn_speed_m_s, 0.0),
            ("tight-turn", 4.0, self.turn_speed_m_s, big),
            ("fast-turn", 4.0, v2, big),
            ("stop", 5.0, 0.0, 0.0),
            ("pivot", 4.0, 0.0, big),
            # last, so that every leg before it meets the vehicle as it did without it; from
            # rest, turning (a straight speed-up would add its acceleration's velocity error
            # to the velocity bias's runs)
            (
                "circle",
                self.circle_laps * 2.0 * math.pi / self.circle_rate_rad_s,
                v1,
                self.circle_rate_rad_s,
            ),
            ("end", 4.0, 0.0, 0.0),
        )

    @property
    def legs(self) -> tuple[tuple[float, float, float], ...]:
        return tuple((d, v, w) for _, d, v, w in self.named_legs)

    @property
    def duration_s(self) -> float:
        return sum(d for d, _, _ in self.legs)

    def leg_window(self, name: str) -> tuple[float, float]:
        """When the leg ``name`` starts and ends."""
        t0 = 0.0
        for n, d, _, _ in self.named_legs:
            if n == name:
                return t0, t0 + d
            t0 += d
        raise KeyError(name)

    @property
    def speed_window_s(self) -> tuple[float, float]:
        """The speed steps, at rest to the first turn."""
        return 0.0, self.leg_window("yaw-right")[0]

    @property
    def yaw_window_s(self) -> tuple[float, float]:
        """The yaw-rate steps, from just before the first to the end of the straight."""
        return self.leg_window("yaw-right")[0] - 0.5, self.leg_window("straight")[1]

    def at(self, t_s: float) -> tuple[float, float]:
        t0 = 0.0
        for d, v, w in self.legs:
            if t_s < t0 + d:
                return v, w
            t0 += d
        return 0.0, 0.0


@dataclass
class Record:
    """Telemetry and the setpoints sent, on the plan's clock (autopilot time since it began)."""

    t: list[float] = field(default_factory=list)
    x: list[float] = field(default_factory=list)
    y: list[float] = field(default_factory=list)
    vx: list[float] = field(default_factory=list)
    vy: list[float] = field(default_factory=list)
    heading: list[float] = field(default_factory=list)
    yaw_rate: list[float] = field(default_factory=list)
    t_attitude: list[float] = field(default_factory=list)
    cmd_speed: list[float] = field(default_factory=list)
    cmd_yaw_rate: list[float] = field(default_factory=list)

    def add(self, pose: Pose, t: float, v_cmd: float, w_cmd: float) -> None:
        self.t.append(t)
        self.x.append(pose.x_m)
        self.y.append(pose.y_m)
        self.vx.append(pose.vx_m_s)
        self.vy.append(pose.vy_m_s)
        self.heading.append(pose.heading_rad)
        self.yaw_rate.append(pose.yaw_rate_rad_s)
        att = pose.attitude_t_s if pose.attitude_t_s is not None else pose.t_s
        self.t_attitude.append(t + att - pose.t_s)
        self.cmd_speed.append(v_cmd)
        self.cmd_yaw_rate.append(w_cmd)

    def arrays(self) -> dict[str, FloatArray]:
        return {k: np.asarray(v, dtype=float) for k, v in self.__dict__.items()}


@dataclass(frozen=True)
class Identified:
    """What was fitted, in the mission's units, and how well (RMS residuals)."""

    accel_max_m_s2: float
    speed_tau_s: float
    speed_integrator_s: float
    yaw_dead_time_s: float
    yaw_accel_max_rad_s2: float
    yaw_rate_tau_s: float
    yaw_gain: float
    yaw_initial_gain: float
    yaw_recover_s: float
    heading_bias_rad: float
    heading_noise_rad: float
    position_noise_m: float
    velocity_noise_m_s: float
    velocity_bias_rad: float
    heading_wander_rad: float
    heading_wander_s: float
    velocity_wander_rad: float
    velocity_wander_s: float
    velocity_wander_m_s: float
    velocity_coupling_s: float
    speed_rms_m_s: float
    yaw_rate_rms_rad_s: float
    steering: str = "unicycle"
    turn_radius_min_m: float = 0.0
    lateral_accel_max_m_s2: float = math.inf
    yaw_rate_max_rad_s: float = math.inf
    pivot_yaw_rate_max_rad_s: float = math.inf
    speed_max_m_s: float = math.inf
    telemetry_rate_hz: float = 0.0

    def _limit(self, value: float) -> str:
        return ".inf" if math.isinf(value) else f"{value:.3g}"

    def _estimate_line(self, name: str) -> str:
        """One ``estimate`` field, an angle's bias or wander also in degrees."""
        value = getattr(self, name)
        degrees = name.endswith(("_bias_rad", "_wander_rad"))
        return f"    {name}: {value:.3g}" + (
            f"  # {math.degrees(value):.2f} deg" if degrees else ""
        )

    def vehicle_yaml(self) -> str:
        """The ``vehicle`` block to paste into a mission (and the leads it suggests)."""
        lead = self.yaw_dead_time_s + self.yaw_rate_tau_s
        return "\n".join(
            [
                "# identified by vfmav identify "
                f"(fit RMS: speed {self.speed_rms_m_s:.3f} m/s, "
                f"yaw rate {self.yaw_rate_rms_rad_s:.4f} rad/s)",
                f"# telemetry at {self.telemetry_rate_hz:g} Hz",
                "vehicle:",
                f"  steering: {self.steering}",
                "  limits:",
                f"    accel_max_m_s2: {self.accel_max_m_s2:.3g}",
                f"    speed_max_m_s: {self._limit(self.speed_max_m_s)}",
                f"    yaw_rate_max_rad_s: {self._limit(self.yaw_rate_max_rad_s)}",
                f"    lateral_accel_max_m_s2: {self._limit(self.lateral_accel_max_m_s2)}",
                *(
                    [f"    turn_radius_min_m: {self.turn_radius_min_m:.3g}"]
                    if self.steering == "ackermann"
                    else []
                ),
                *(
                    [f"    pivot_yaw_rate_max_rad_s: {self._limit(self.pivot_yaw_rate_max_rad_s)}"]
                    if self.steering == "skid"
                    else []
                ),
                f"  lags: {{speed_tau_s: {self.speed_tau_s:.3g}, "
                f"yaw_rate_tau_s: {self.yaw_rate_tau_s:.3g}}}",
                "  inner_loop:",
                f"    speed_integrator_s: {self.speed_integrator_s:.3g}",
                f"    yaw_dead_time_s: {self.yaw_dead_time_s:.3g}",
                f"    yaw_accel_max_rad_s2: {self.yaw_accel_max_rad_s2:.3g}",
                f"    yaw_gain: {self.yaw_gain:.3g}",
                f"    yaw_initial_gain: {self.yaw_initial_gain:.3g}",
                f"    yaw_recover_s: {self.yaw_recover_s:.3g}",
                "  estimate:",
                *(self._estimate_line(name) for name in VEHICLE_BLOCKS["estimate"]),
                "# the leads these suggest (README: tuning):",
                f"# guidance: {{speed_lead_s: {self.speed_tau_s:.3g}, yaw_lead_s: {lead:.3g}}}",
                "",
            ]
        )

    def as_dict(self) -> dict[str, float | str | None]:
        """JSON-ready: an infinite limit (none seen) is None."""
        return {
            k: None if isinstance(v, float) and math.isinf(v) else v
            for k, v in self.__dict__.items()
        }


VEHICLE_BLOCKS = {
    "limits": (
        "accel_max_m_s2",
        "speed_max_m_s",
        "yaw_rate_max_rad_s",
        "lateral_accel_max_m_s2",
        "turn_radius_min_m",
        "pivot_yaw_rate_max_rad_s",
    ),
    "lags": ("speed_tau_s", "yaw_rate_tau_s"),
    "inner_loop": (
        "speed_integrator_s",
        "yaw_dead_time_s",
        "yaw_accel_max_rad_s2",
        "yaw_gain",
        "yaw_initial_gain",
        "yaw_recover_s",
    ),
    "estimate": tuple(f.name for f in dataclasses.fields(Estimate)),
}
"""Where each identified figure goes in a mission's ``vehicle`` block."""


def vehicle_block(result: dict[str, Any]) -> dict[str, Any]:
    """A mission's ``vehicle`` block (as data) from an identify result (:meth:`Identified.
    as_dict`, or its ``--json`` output): None (no bound seen) is no limit."""
    block: dict[str, Any] = {"preset": "ideal", "steering": result.get("steering", "unicycle")}
    for name, keys in VEHICLE_BLOCKS.items():
        block[name] = {
            k: math.inf if result.get(k) is None else float(result[k]) for k in keys if k in result
        }
    if block["steering"] != "ackermann":
        block["limits"].pop("turn_radius_min_m", None)
    return block


# -- fitting ---------------------------------------------------------------------------------
def nelder_mead(
    f: Callable[[FloatArray], float], x0: FloatArray, step: FloatArray, iters: int = 600
) -> FloatArray:
    """Minimise ``f`` from ``x0`` (standard Nelder-Mead; ``step`` sizes the first simplex)."""
    n = len(x0)
    pts = [x0.astype(float)] + [x0 + np.eye(n)[i] * step[i] for i in range(n)]
    vals = [f(p) for p in pts]
    for _ in range(iters):
        order = np.argsort(vals)
        pts = [pts[i] for i in order]
        vals = [vals[i] for i in order]
        spread = max(float(np.max(np.abs(p - pts[0]))) for p in pts[1:])
        if spread < 1e-4 and vals[-1] - vals[0] <= 1e-8 * abs(vals[0]) + 1e-15:
            break
        centre = np.mean(pts[:-1], axis=0)
        worst = pts[-1]
        xr = centre + (centre - worst)
        fr = f(xr)
        if fr < vals[0]:
            xe = centre + 2.0 * (centre - worst)
            fe = f(xe)
            pts[-1], vals[-1] = (xe, fe) if fe < fr else (xr, fr)
        elif fr < vals[-2]:
            pts[-1], vals[-1] = xr, fr
        else:
            xc = centre + 0.5 * (worst - centre) if fr >= vals[-1] else centre + 0.5 * (xr - centre)
            fc = f(xc)
            if fc < min(fr, vals[-1]):
                pts[-1], vals[-1] = xc, fc
            else:  # shrink toward the best
                pts = [pts[0]] + [pts[0] + 0.5 * (p - pts[0]) for p in pts[1:]]
                vals = [vals[0]] + [f(p) for p in pts[1:]]
    return np.asarray(pts[int(np.argmin(vals))], dtype=float)


def _held(t_cmd: FloatArray, value: FloatArray, grid: FloatArray, delay: float) -> FloatArray:
    """The setpoint (held from each send until the next) averaged over each grid step
    ``(g - GRID_S, g]`` shifted by ``delay``: a dead time that is not a multiple of the step
    still moves the result smoothly."""
    seg = np.diff(np.append(t_cmd, t_cmd[-1] + 1e6))
    cum = np.concatenate(([0.0], np.cumsum(value * seg)))
    knots = np.append(t_cmd, t_cmd[-1] + 1e6)

    def integral(t: FloatArray) -> FloatArray:
        tt = np.clip(t, knots[0], knots[-1])
        i = np.clip(np.searchsorted(knots, tt, side="right") - 1, 0, len(value) - 1)
        return np.asarray(cum[i] + value[i] * (tt - knots[i]), dtype=float)

    hi = grid - delay
    lo = hi - GRID_S
    out = (integral(hi) - integral(lo)) / GRID_S
    before = hi <= knots[0]
    out[before] = 0.0
    return out


def simulate_speed(
    params: Sequence[float], t_cmd: FloatArray, v_cmd: FloatArray, t_s: FloatArray, v0: float
) -> FloatArray:
    """The model's speed at ``t_s`` for the setpoints (accel, tau, integrator)."""
    accel, tau, integrator = params
    car = Unicycle(Limits(accel_max_m_s2=accel), Lags(speed_tau_s=tau), InnerLoop(integrator))
    grid = np.arange(t_s[0], t_s[-1] + GRID_S, GRID_S)
    target = _held(t_cmd, v_cmd, grid, 0.0)
    v, ramp, integral = v0, v0, 0.0
    out = np.empty(len(grid))
    for i, vt in enumerate(target):
        v, ramp, integral = speed_response(car, v, ramp, integral, float(vt), GRID_S)
        out[i] = v
    return np.interp(t_s, grid, out)


def simulate_yaw(
    params: Sequence[float], t_cmd: FloatArray, w_cmd: FloatArray, t_s: FloatArray
) -> FloatArray:
    """The model's yaw rate at ``t_s`` for the setpoints (dead time, slew, lag, gain,
    initial gain, recovery time)."""
    dead, slew, tau, gain, g0, recover = params
    car = Unicycle(
        Limits(), Lags(yaw_rate_tau_s=tau), InnerLoop(0.0, dead, slew, gain, g0, recover)
    )
    start = min(float(t_cmd[0]), float(t_s[0]))
    grid = np.arange(start, t_s[-1] + GRID_S, GRID_S)
    delayed = _held(t_cmd, w_cmd, grid, dead)
    slewed = lagged = catch_up = 0.0
    out = np.empty(len(grid))
    for i, wd in enumerate(delayed):
        slewed, lagged, catch_up, out[i] = yaw_response(
            car, slewed, lagged, catch_up, float(wd), GRID_S
        )
    return np.interp(t_s, grid, out)


def _window(a: dict[str, FloatArray], lo: float, hi: float) -> npt.NDArray[np.bool_]:
    return np.asarray((a["t"] >= lo) & (a["t"] <= hi))


def _first_change(t: FloatArray, cmd: FloatArray, after: float) -> float:
    i = np.nonzero((t >= after) & (np.abs(np.diff(cmd, prepend=cmd[0])) > 1e-9))[0]
    return float(t[i[0]]) if len(i) else after


def fit_speed(a: dict[str, FloatArray], plan: Plan) -> tuple[tuple[float, float, float], float]:
    sel = _window(a, *plan.speed_window_s)
    t, cmd = a["t"][sel], a["cmd_speed"][sel]
    speed = (a["vx"] * np.cos(a["heading"]) + a["vy"] * np.sin(a["heading"]))[sel]
    # first guesses: the ramp's slope between 20% and 80% of the first step, a short lag
    v1 = plan.speed_low_m_s
    i20 = np.nonzero(speed > 0.2 * v1)[0]
    i80 = np.nonzero(speed > 0.8 * v1)[0]
    accel0 = 0.6 * v1 / max(t[i80[0]] - t[i20[0]], 0.05) if len(i20) and len(i80) else 1.0
    x0 = np.log([accel0, 0.3, 1.0])

    def cost(x: FloatArray) -> float:
        accel, tau, integ = np.exp(x)
        if not (0.05 < accel < 50 and tau < 10 and integ < 100):
            return 1e9
        model = simulate_speed((accel, tau, integ), t, cmd, t, float(speed[0]))
        return float(np.mean((model - speed) ** 2))

    best = nelder_mead(cost, x0, np.array([0.3, 0.7, 0.7]))
    best = nelder_mead(cost, best, np.array([0.1, 0.3, 0.3]))
    accel, tau, integ = (float(v) for v in np.exp(best))
    return (accel, tau, integ), math.sqrt(cost(best))


def fit_yaw(
    a: dict[str, FloatArray], plan: Plan
) -> tuple[tuple[float, float, float, float, float, float], float]:
    sel = _window(a, *plan.yaw_window_s)
    t, cmd, rate = a["t"][sel], a["cmd_yaw_rate"][sel], a["yaw_rate"][sel]
    t_rate = a["t_attitude"][sel]  # the yaw rate's own time (ATTITUDE), not the position's
    w = plan.yaw_rate_rad_s
    t_step = _first_change(t, cmd, t[0])
    after = t > t_step
    moved = np.nonzero(after & (np.abs(rate) > 0.05 * w))[0]
    dead0 = max(float(t[moved[0]] - t_step) - 0.01, 0.0) if len(moved) else 0.05
    hold = (t > t_step + 4.0) & (t < t_step + 6.0)
    gain0 = float(np.mean(rate[hold]) / w) if hold.any() else 1.0
    early = (t > t_step + dead0 + 0.4) & (t < t_step + dead0 + 0.8)
    g00 = float(np.mean(rate[early]) / w) if early.any() else gain0
    slope = np.diff(rate) / np.maximum(np.diff(t), 1e-6)
    slew0 = float(np.max(np.abs(slope))) if len(slope) else 2.0
    x0 = np.array(
        [math.log(dead0 + 0.01), math.log(slew0), math.log(0.05), gain0, g00, math.log(1.0)]
    )

    def params(x: FloatArray) -> tuple[float, float, float, float, float, float]:
        return (
            max(math.exp(x[0]) - 0.01, 0.0),
            math.exp(x[1]),
            math.exp(x[2]),
            float(x[3]),
            float(x[4]),
            math.exp(x[5]),
        )

    def cost(x: FloatArray) -> float:
        p = params(x)
        if not (
            p[0] < 2.0
            and 0.01 < p[1] < 1e3
            and p[2] < 5
            and 0 < p[3] < 3
            and 0 < p[4] < 3
            and p[5] < 100
        ):
            return 1e9
        return float(np.mean((simulate_yaw(p, t, cmd, t_rate) - rate) ** 2))

    best = nelder_mead(cost, x0, np.array([0.5, 0.3, 0.7, 0.05, 0.05, 0.7]))
    best = nelder_mead(cost, best, np.array([0.2, 0.1, 0.3, 0.02, 0.02, 0.3]))
    return params(best), math.sqrt(cost(best))


def _line_residuals(t: FloatArray, x: FloatArray) -> FloatArray:
    """Each inner sample less the line through its two neighbours, on their own times, scaled
    to the white noise's standard deviation (a sample's residual holds its noise and its
    neighbours' in the weights of the line). Autopilots stream at uneven intervals (ArduPilot
    at 40 Hz from a 50 Hz loop: 20, 20, 20, 40 ms; PX4 at 50 Hz: 16, 24 ms), so differences
    taken by index would read the motion's speed times the jitter as noise."""
    span = t[2:] - t[:-2]
    w_before = (t[2:] - t[1:-1]) / span
    w_after = 1.0 - w_before
    line = w_before * x[:-2] + w_after * x[2:]
    return np.asarray((x[1:-1] - line) / np.sqrt(1.0 + w_before**2 + w_after**2), dtype=float)


def _white_noise_std(residuals: FloatArray) -> float:
    """The standard deviation of white noise on a smooth signal, from its line residuals
    (:func:`_line_residuals`), robustly (median absolute deviation)."""
    if len(residuals) < 5:
        return 0.0
    mad = float(np.median(np.abs(residuals - np.median(residuals))))
    return 1.4826 * mad


def sample_interval_s(t: FloatArray) -> float:
    """The telemetry's mean interval (s), gaps of three intervals and more left out: a stream at
    40 Hz from a 50 Hz loop comes at 20 and 40 ms, whose median (20 ms) is not its rate."""
    d = np.diff(t)
    if len(d) == 0:
        return 0.0
    kept = d[d < 3.0 * float(np.median(d))]
    return float(np.mean(kept)) if len(kept) else float(np.median(d))


def _since_change(a: dict[str, FloatArray], *keys: str) -> FloatArray:
    """Each sample's time (s) since any of the setpoints ``keys`` last changed."""
    changed = np.zeros(len(a["t"]), dtype=bool)
    for key in keys:
        changed |= np.abs(np.diff(a[key], prepend=a[key][0])) > 1e-9
    change_t = np.concatenate(([-1e9], a["t"][changed]))
    return np.asarray(a["t"] - change_t[np.searchsorted(change_t, a["t"], side="right") - 1])


def _runs(mask: npt.NDArray[np.bool_], min_len: int = 10) -> list[npt.NDArray[np.intp]]:
    """The index runs where ``mask`` holds, at least ``min_len`` samples long."""
    idx = np.nonzero(mask)[0]
    return [r for r in np.split(idx, np.nonzero(np.diff(idx) > 1)[0] + 1) if len(r) >= min_len]


def estimate_errors(a: dict[str, FloatArray], min_speed_m_s: float = 1.0) -> Estimate:
    """Biases and white noise of the estimate from the straight legs, and its slow wander from
    every steady leg (the circle's above all), each away from setpoint changes."""
    since = _since_change(a, "cmd_speed", "cmd_yaw_rate")
    ground = np.hypot(a["vx"], a["vy"])
    straight = (np.abs(a["cmd_yaw_rate"]) < 1e-9) & (ground >= min_speed_m_s) & (since >= SETTLE_S)
    if straight.sum() < 20:
        raise ValueError("too few straight samples at speed to estimate the heading")
    course = np.arctan2(a["vy"], a["vx"])
    bias = float(np.mean(np.angle(np.exp(1j * (a["heading"] - course)))[straight]))
    runs = _runs(straight)

    def noise(key: str) -> float:
        parts = [
            _line_residuals(a["t"][r], np.unwrap(a[key][r]) if key == "heading" else a[key][r])
            for r in runs
        ]
        return _white_noise_std(np.concatenate(parts))

    vel_bias = velocity_bias(a, runs)
    hdg_bias = bias + vel_bias  # against the track, as the model's heading bias is
    hdg_noise, pos_noise = noise("heading"), 0.5 * (noise("x") + noise("y"))
    vel_noise = 0.5 * (noise("vx") + noise("vy"))
    steady = (
        (np.abs(a["cmd_yaw_rate"]) <= STEADY_YAW_RATE_RAD_S)
        & (ground >= min_speed_m_s)
        & (since >= SETTLE_S)
    )
    steady_runs = _runs(steady)
    track, _ = _local_track(a, steady_runs)
    still = Estimate()
    h_wander, h_time = wander(
        a["t"],
        steady_runs,
        np.angle(np.exp(1j * (a["heading"] - track))),
        still.heading_wander_s,
    )
    # the velocity's wander in m/s across the track: an additive error, of one size at every
    # speed (PX4's, at rest too), not an angle
    v_wander, v_time = wander(
        a["t"],
        steady_runs,
        ground * np.angle(np.exp(1j * (np.arctan2(a["vy"], a["vx"]) - track))),
        still.velocity_wander_s,
        track,
    )
    return Estimate(
        heading_bias_rad=hdg_bias,
        heading_noise_rad=hdg_noise,
        position_noise_m=pos_noise,
        velocity_noise_m_s=vel_noise,
        velocity_bias_rad=vel_bias,
        heading_wander_rad=h_wander,
        heading_wander_s=h_time,
        velocity_wander_s=v_time,
        velocity_wander_m_s=v_wander,
        velocity_coupling_s=velocity_coupling(a, hdg_bias, vel_bias, vel_noise, pos_noise),
    )


COUPLING_MIN_SPEED_M_S = 1.5
"""Straight samples below this speed are left out of the coupling's fit (a slow vehicle's
track direction is the least certain)."""
COUPLING_TIMES_S = tuple(float(x) for x in np.geomspace(0.2, 20.0, 40))
"""The time constants the coupling's fit tries."""
COUPLING_GAIN = 0.8
"""The coupling is taken when it leaves at most this share of the lateral error's variance
beyond what the white noise explains."""


def velocity_coupling(
    a: dict[str, FloatArray],
    heading_bias: float,
    vel_bias: float,
    vel_noise: float,
    pos_noise: float,
) -> float:
    """The time constant (s) of the velocity's lateral error from acceleration through the
    heading bias (:func:`vfmav.model.lateral_error`), fitted on every straight sample at speed,
    speed steps included: the lateral velocity against the local track, less the velocity
    bias, against the model's response to the measured acceleration, over a grid of times.
    0 (none, said in the log) when the best leaves more than :data:`COUPLING_GAIN` of the
    error's variance beyond the white noise's (the velocity's, and the position's on the
    track's chord), or there is no heading bias to couple through."""
    t = a["t"]
    ground = np.hypot(a["vx"], a["vy"])
    straight = (
        (np.abs(a["cmd_yaw_rate"]) < 1e-9)
        & (ground >= COUPLING_MIN_SPEED_M_S)
        # the speed steps are the fit's; a turn's wake is not
        & (_since_change(a, "cmd_yaw_rate") >= SETTLE_S)
    )
    runs = _runs(straight)
    track, chord = _local_track(a, runs)
    seen = np.isfinite(track)
    if seen.sum() < 20 or heading_bias == 0.0:
        return 0.0
    vel_dir = np.arctan2(a["vy"], a["vx"])
    lateral = ground * np.angle(np.exp(1j * (vel_dir - track - vel_bias)))
    accel = np.gradient(ground, t)
    dt = np.diff(t, prepend=t[0])
    white = float(np.mean(vel_noise**2 + ground[seen] ** 2 * 2.0 * pos_noise**2 / chord[seen] ** 2))
    base = float(np.mean(lateral[seen] ** 2)) - white
    best_tau, best = 0.0, base
    for tau in COUPLING_TIMES_S:
        decay = np.exp(-dt / tau)
        drive = heading_bias * tau * (1.0 - decay) * np.concatenate(([0.0], accel[:-1]))
        e = np.zeros(len(t))
        for i in range(1, len(t)):
            e[i] = e[i - 1] * decay[i] + drive[i]
        left = float(np.mean((lateral[seen] - e[seen]) ** 2)) - white
        if left < best:
            best_tau, best = tau, left
    if base <= 0.0 or best > COUPLING_GAIN * base:
        log.info(
            "the velocity's lateral error from acceleration: none found (%.4f m/s RMS beyond "
            "the noise, %.4f with the best time constant): velocity_coupling_s 0",
            math.sqrt(max(base, 0.0)),
            math.sqrt(max(best, 0.0)),
        )
        return 0.0
    return best_tau


TRACK_HALF_S = 0.5
"""The local track's direction at a sample: the chord between the positions this long before
and after it (within its steady run)."""
STEADY_YAW_RATE_RAD_S = 0.5
"""Runs asking at most this yaw rate (the straights, the yaw steps, the circle) are steady
enough for the wander: in the tight turns a car meets its bounds."""
WANDER_LAGS_S = (0.2, 0.4, 0.6, 1.5, 2.0, 3.0, 4.0, 6.0, 8.0, 12.0, 16.0, 24.0)
"""The lags at which the wanders' autocovariance is fitted. None at 0 (the white noise's) or at
the chord's length, 2 :data:`TRACK_HALF_S` (where two chords share an end point and its
noise)."""
WANDER_TIMES_S = tuple(float(x) for x in np.geomspace(0.2, 200.0, 61))
"""The correlation times the wanders' fit tries (up to the longest run's length)."""


def _local_track(
    a: dict[str, FloatArray], runs: Sequence[npt.NDArray[np.intp]]
) -> tuple[FloatArray, FloatArray]:
    """Each run sample's track direction and chord length (NaN outside the runs, and where the
    chord would leave its run)."""
    t = a["t"]
    n = max(1, round(TRACK_HALF_S / sample_interval_s(t))) if len(t) > 1 else 1
    track = np.full(len(t), np.nan)
    chord = np.full(len(t), np.nan)
    for r in runs:
        if len(r) <= 2 * n:
            continue
        lo, hi = r[: -2 * n], r[2 * n :]
        dx, dy = a["x"][hi] - a["x"][lo], a["y"][hi] - a["y"][lo]
        track[r[n:-n]] = np.arctan2(dy, dx)
        chord[r[n:-n]] = np.hypot(dx, dy)
    return track, chord


def mean_removed_covariance(n: int, k: int, a: complex) -> float:
    """The expected autocovariance at a lag of ``k`` samples of a unit first-order
    Gauss-Markov process (one-step correlation ``a``) seen for ``n`` samples, once the mean of
    those ``n`` is taken out (which takes away the part slower than the window).

    A complex ``a = |a| e^(i w dt)`` is such a process in two axes (north and east, each of
    unit variance) seen across a track that turns at ``w``: its correlation at ``k`` samples
    is ``Re(a^k) = |a|^k cos(w k dt)``, and every sum below is the real part of the same sum
    of powers of ``a``."""
    i = np.arange(n)
    # each sample's covariance with the window's mean
    g = ((1.0 - a ** (i + 1)) + (a - a ** (n - i))) / (1.0 - a) / n
    return float(np.real(a**k - g[: n - k].mean() - g[k:].mean() + g.mean()))


def wander(
    t: FloatArray,
    runs: Sequence[npt.NDArray[np.intp]],
    error: FloatArray,
    default_s: float,
    track: FloatArray | None = None,
) -> tuple[float, float]:
    """(standard deviation, correlation time s) of a slow error against the track, from the
    steady runs: each run's error less its own mean (which holds the bias, and a turn's
    sideslip), its autocovariance at :data:`WANDER_LAGS_S` within the run, and the first-order
    Gauss-Markov process whose expected autocovariance, after the same mean is taken out,
    fits those best (weighted by the pairs at each lag; the times tried go up to the longest
    run). Given the ``track`` direction, the error is the cross-track part of one fixed in
    the north-east frame (the velocity's additive error): a run whose track turns sees it
    turn away, and its expected autocovariance is the turning one (see
    :func:`mean_removed_covariance`). The white noise and the chords' position noise add
    next to nothing at those lags (white noise of variance s^2 adds -s^2 / n once a run's
    mean of n is taken out). Nothing beyond the noise: (0, ``default_s``)."""
    dt = sample_interval_s(t)
    # (samples, lag, autocovariance, pairs, track's turn in one sample interval)
    rows: list[tuple[int, int, float, float, float]] = []
    for r in runs:
        seen = np.isfinite(error[r])
        seg = error[r][seen]
        seg = seg - seg.mean() if len(seg) else seg
        turn = 0.0
        if track is not None and len(seg) > 1:
            course = np.unwrap(track[r][seen])
            turn = float(course[-1] - course[0]) / (len(seg) - 1)
        for lag_s in WANDER_LAGS_S:
            k = round(lag_s / dt)
            if k < 1 or 2 * k > len(seg):
                continue
            c = float(np.mean(seg[:-k] * seg[k:]))
            rows.append((len(seg), k, c, float(len(seg) - k), turn))
    if len(rows) < 3:
        return 0.0, default_s
    cov = np.array([c for _, _, c, _, _ in rows])
    pairs = np.array([p for _, _, _, p, _ in rows])
    longest = max(n for n, _, _, _, _ in rows) * dt
    best = (math.inf, 0.0, default_s)
    for tau in WANDER_TIMES_S:
        if tau > longest:
            break
        a = math.exp(-dt / tau)
        expected: dict[tuple[int, int, float], float] = {}  # runs alike share their figures
        for n, k, _, _, w in rows:
            if (n, k, w) not in expected:
                expected[n, k, w] = mean_removed_covariance(n, k, a * np.exp(1j * w))
        f = np.array([expected[n, k, w] for n, k, _, _, w in rows])
        den = float(np.sum(pairs * f * f))
        if den <= 0.0:
            continue
        var = float(np.sum(pairs * f * cov)) / den
        cost = float(np.sum(pairs * (cov - var * f) ** 2))
        if cost < best[0]:
            best = (cost, var, tau)
    _, var, time_s = best
    if var <= 0.0:
        return 0.0, default_s
    return math.sqrt(var), time_s


def velocity_bias(a: dict[str, FloatArray], runs: Sequence[npt.NDArray[np.intp]]) -> float:
    """The reported velocity's direction less the track's (rad, + = clockwise): on each
    straight run, the mean direction of the velocity against the chord from the run's first
    position to its last, weighted by the chord's length (a long chord's direction is the
    least disturbed by position noise). A mean within :data:`BIAS_SIGNIFICANCE` standard
    errors of zero (the runs disagree: PX4's velocity direction wanders by degrees) is no
    bias, and 0 is returned, said in the log."""
    values: list[float] = []
    weights: list[float] = []
    for r in runs:
        dx, dy = a["x"][r[-1]] - a["x"][r[0]], a["y"][r[-1]] - a["y"][r[0]]
        chord = math.hypot(dx, dy)
        if chord <= 0.0:
            continue
        mean_v = complex(np.mean(np.exp(1j * np.arctan2(a["vy"][r], a["vx"][r]))))
        values.append(math.remainder(np.angle(mean_v) - math.atan2(dy, dx), 2.0 * math.pi))
        weights.append(chord)
    if not weights:
        return 0.0
    x, w = np.asarray(values), np.asarray(weights)
    den = float(np.sum(w))
    mean = float(np.sum(w * x)) / den
    spread = math.sqrt(float(np.sum(w * (x - mean) ** 2)) / den)
    n_eff = den**2 / float(np.sum(w * w))
    if abs(mean) < BIAS_SIGNIFICANCE * spread / math.sqrt(n_eff):
        log.info(
            "the velocity's direction against the track: %.2f +- %.2f deg over %d straight runs "
            "(a wander, not a bias): velocity_bias_rad 0",
            math.degrees(mean),
            math.degrees(spread),
            len(values),
        )
        return 0.0
    return mean


BIAS_SIGNIFICANCE = 2.0
"""A velocity bias is taken when its mean over the straight runs is this many standard errors
(of the runs' spread) from zero."""

BOUND_SHARE = 0.9
"""A turn that comes back below this share of the yaw rate asked met a bound."""
LATERAL_SHARE = 0.95
"""A skid-steer's fast turn below this share of its tight turn's yaw rate met the lateral
bound (not the yaw-rate limit both would share)."""
PIVOT_SHARE = 0.2
"""A vehicle that turns where it stands at more than this share of the rate asked pivots."""


@dataclass(frozen=True)
class Turning:
    """What the turn legs, the top-speed leg and the pivot say about the vehicle."""

    steering: str
    turn_radius_min_m: float
    lateral_accel_max_m_s2: float
    yaw_rate_max_rad_s: float
    pivot_yaw_rate_max_rad_s: float
    speed_max_m_s: float


def _leg_tail(
    a: dict[str, FloatArray], plan: Plan, name: str, tail_s: float
) -> npt.NDArray[np.bool_]:
    lo, hi = plan.leg_window(name)
    return _window(a, max(lo, hi - tail_s), hi)


def fit_turning(a: dict[str, FloatArray], plan: Plan) -> Turning:
    """Steering kind, least turn radius, lateral-acceleration and yaw-rate bounds, pivot
    rate and top speed, from the medians over the settled end of each leg:

    * pivot (speed 0, the big yaw rate): a vehicle that turns pivots (``skid``), one that
      does not has steered wheels (``ackermann``);
    * tight turn (slow, the big yaw rate): for a car, radius = speed / yaw rate;
    * fast turn (the high speed, the big yaw rate): a yaw rate held below the one asked is
      the lateral-acceleration bound, yaw rate x speed;
    * top speed (more than most autopilots allow): the speed reached, when below the ask."""
    speed = a["vx"] * np.cos(a["heading"]) + a["vy"] * np.sin(a["heading"])
    rate = np.abs(a["yaw_rate"])
    big = plan.turn_rate_rad_s

    def median(x: FloatArray, sel: npt.NDArray[np.bool_]) -> float:
        return float(np.median(x[sel])) if sel.any() else 0.0

    pivot = median(rate, _leg_tail(a, plan, "pivot", 2.0))
    skid = pivot > PIVOT_SHARE * big
    tight = _leg_tail(a, plan, "tight-turn", 2.0)
    w_tight, v_tight = median(rate, tight), abs(median(speed, tight))
    fast = _leg_tail(a, plan, "fast-turn", 1.5)
    w_fast, v_fast = median(rate, fast), abs(median(speed, fast))
    radius = 0.0
    if not skid:
        if w_tight <= 1e-3:
            raise ValueError("the vehicle did not turn in the tight turn: nothing to fit")
        radius = v_tight / w_tight
    # the fast turn's yaw rate, held below the ask and below the tight turn's (at a third of
    # its speed), is the lateral bound; what no other bound explains is the yaw-rate limit
    lateral = math.inf
    if w_fast < BOUND_SHARE * big and (not skid or w_fast < LATERAL_SHARE * w_tight):
        lateral = w_fast * v_fast
    unexplained = [
        w
        for w, explained in zip((w_tight, w_fast), (not skid, lateral < math.inf), strict=True)
        if not explained
    ]
    seen = max(unexplained, default=math.inf)
    yaw_max = seen if seen < BOUND_SHARE * big else math.inf
    top = float(np.percentile(speed[_leg_tail(a, plan, "top-speed", 4.0)], 90))
    return Turning(
        "skid" if skid else "ackermann",
        radius,
        lateral,
        yaw_max,
        pivot if skid and pivot < BOUND_SHARE * big else math.inf,
        top if top < BOUND_SHARE * plan.speed_top_m_s else math.inf,
    )


def _output_gain(yaw: Sequence[float], plan: Plan, leg: str) -> float:
    """The fitted yaw loop's gain (initial gain recovering to the steady one) over the
    settled end of ``leg``: a yaw-rate limit met before the loop's gain shows after it."""
    _, _, _, gain, g0, recover = yaw
    d = plan.leg_window(leg)[1] - plan.leg_window(leg)[0]
    t = d - 1.0
    share = 1.0 - math.exp(-t / recover) if recover > 0.0 else 1.0
    return g0 + (gain - g0) * share


def fit(record: Record, plan: Plan, telemetry_rate_hz: float = 0.0) -> Identified:
    """Fit every parameter from one run's record."""
    a = record.arrays()
    if len(a["t"]) < 100 or a["t"][-1] - a["t"][0] < plan.leg_window("pivot")[1] - 0.5:
        raise ValueError("the run ended before the plan did: nothing to fit")
    (accel, tau_v, integ), rms_v = fit_speed(a, plan)
    (dead, slew, tau_w, gain, g0, recover), rms_w = fit_yaw(a, plan)
    est = estimate_errors(a)
    turning = fit_turning(a, plan)
    # the model limits the yaw rate asked, before the loop's gain: the bound seen, over it
    yaw_max = turning.yaw_rate_max_rad_s / _output_gain(
        (dead, slew, tau_w, gain, g0, recover), plan, "tight-turn"
    )
    return Identified(
        accel,
        tau_v,
        integ,
        dead,
        slew,
        tau_w,
        gain,
        g0,
        recover,
        **dataclasses.asdict(est),
        speed_rms_m_s=rms_v,
        yaw_rate_rms_rad_s=rms_w,
        steering=turning.steering,
        turn_radius_min_m=turning.turn_radius_min_m,
        lateral_accel_max_m_s2=turning.lateral_accel_max_m_s2,
        yaw_rate_max_rad_s=yaw_max,
        pivot_yaw_rate_max_rad_s=turning.pivot_yaw_rate_max_rad_s,
        speed_max_m_s=turning.speed_max_m_s,
        telemetry_rate_hz=telemetry_rate_hz,
    )


# -- the run ---------------------------------------------------------------------------------
def identify_mission(plan: Plan, telemetry_rate_hz: float) -> mission_mod.Mission:
    """The service's mission for an identification run: the plan's length, fail-safes that
    end the run (no resuming half-way)."""
    return mission_mod.from_dict(
        {
            "name": "identify",
            "reference": {"segments": [{"duration_s": plan.duration_s, "speed_m_s": 1.0}]},
            "sim": {"duration_s": plan.duration_s, "rate_hz": telemetry_rate_hz},
            "service": {
                "telemetry_rate_hz": telemetry_rate_hz,
                "after_failsafe": "abort",
                "after_restart": "abort",
            },
        },
        "<identify>",
    )


class IdentifyService(GuidanceService):
    """The service, with the plan in place of the law, and no tolerance for interruptions."""

    def __init__(
        self,
        plan: Plan,
        endpoint: Endpoint,
        options: Options,
        rate_hz: float,
        wait_s: float = 0.0,
    ) -> None:
        super().__init__(build(identify_mission(plan, rate_hz)), endpoint, options)
        self.plan = plan
        self.wait_s = wait_s
        self.record = Record()
        self.core.controller = self._plan_step
        self.core.pause_ends_run = True

    async def _engage(self) -> None:
        """Wait up to ``wait_s`` for the pilot to arm the vehicle and select the guided mode
        (answering each pose with a stop setpoint meanwhile, which PX4 needs before it enters
        OFFBOARD), then refuse to move if they have not."""
        assert self.profile is not None
        tel = self.telemetry
        self.core.enter(Phase.READY)
        start = self._wall_clock()
        said = False
        while not (self.guided and tel.armed):
            left = max(self.wait_s, 3.0 if tel.custom_mode is None else 0.0) - (
                self._wall_clock() - start
            )
            if left <= 0.0:
                break
            if not said and tel.custom_mode is not None:
                said = True
                log.warning(
                    "waiting up to %.0f s for the pilot to arm the vehicle and select %s",
                    self.wait_s,
                    self._guided_name,
                )
            self._heard.clear()
            with contextlib.suppress(TimeoutError):
                await asyncio.wait_for(self._heard.wait(), min(left, 1.0))
        if not (self.guided and tel.armed):
            mode = self.profile.mode_name(tel.custom_mode) if tel.custom_mode is not None else "?"
            raise ServiceError(
                f"refusing to move: the vehicle is in {mode}"
                f"{'' if tel.armed else ', disarmed'}; identify drives only a vehicle the pilot "
                f"has armed and put in {self._guided_name} (it never does either itself)"
            )

    def _plan_step(self, pose: Pose, state: VehicleState, t: float, dt: float) -> Setpoint:
        v, w = self.plan.at(t)
        self.record.add(pose, t, v, w)
        return Setpoint(v, w)
