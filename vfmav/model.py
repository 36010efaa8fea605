"""The vehicle model shared by ``vfmav sim`` and the built-in SITL.

A unicycle (paper eq. 1) behind an autopilot-like pair of inner loops, and an estimator that
reports the state with bias, noise and slow wander. Pure: no clock, no I/O; the only random
draws of its own are :class:`Wander`'s, from a seed it is given.

Speed loop (what the autopilot does with a speed setpoint): the setpoint is clamped to the
speed limits and ramped at ``limits.accel_max_m_s2`` (ArduPilot's ATC_ACCEL_MAX slews its
target the same way); the speed follows the ramp through a first-order lag ``speed_tau_s``
and, when ``speed_integrator_s`` > 0, an integrator on the speed error (time constant
``speed_integrator_s``) that holds the ramp's lag and so overshoots when the ramp stops.

Yaw-rate loop: the setpoint is clamped to ``limits.yaw_rate_max_rad_s``, delayed by
``yaw_dead_time_s``, slewed at ``yaw_accel_max_rad_s2``, lagged by ``yaw_rate_tau_s``, and
scaled by a gain that starts at ``yaw_initial_gain`` after each change and settles to
``yaw_gain`` with time constant ``yaw_recover_s`` (a steering integrator catching up).
The yaw rate that comes out is bounded by the steering at the speed of the moment
(:meth:`vfmav.types.Limits.yaw_rate_bound`: a car at full lock turns with its speed).

With every parameter at its default (the ``ideal`` preset) the vehicle does what it is told at
once, the paper's case. Positions integrate exactly along the arc each sub-step describes.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from vfmav.geometry import arc, wrap_pi
from vfmav.types import Limits

MAX_SUBSTEP_S = 0.005
"""With any inner-loop dynamics, one :meth:`Unicycle.step` is split into sub-steps this long
at most (a dead time or slew is then resolved to 5 ms whatever the caller's period)."""


@dataclass(frozen=True, slots=True)
class Lags:
    """First-order time constants (s) of the speed and yaw-rate responses; 0 = ideal."""

    speed_tau_s: float = 0.0
    yaw_rate_tau_s: float = 0.0


@dataclass(frozen=True, slots=True)
class InnerLoop:
    """The autopilot's loops beyond first-order lags (see the module text); defaults ideal."""

    speed_integrator_s: float = 0.0
    yaw_dead_time_s: float = 0.0
    yaw_accel_max_rad_s2: float = math.inf
    yaw_gain: float = 1.0
    yaw_initial_gain: float = 1.0
    yaw_recover_s: float = 0.0

    @property
    def ideal(self) -> bool:
        return self == IDEAL_LOOP


IDEAL_LOOP = InnerLoop()


@dataclass(frozen=True, slots=True)
class Estimate:
    """What the autopilot's estimator adds to the truth it reports: a constant heading bias
    (rad, + = reported clockwise of the true heading), white noise (standard deviations) on
    heading (rad), each position axis (m) and each velocity axis (m/s), and a bias of the
    reported velocity's direction against the track the reported positions draw
    (``velocity_bias_rad``, + = clockwise): an estimator that blends inertial prediction
    with its biased heading moves its positions one way and says its velocity points
    another (ArduPilot's EKF, measured by ``vfmav identify``: 0.28 degrees on the car, 0.40
    on the skid-steer)."""

    heading_bias_rad: float = 0.0
    heading_noise_rad: float = 0.0
    position_noise_m: float = 0.0
    velocity_noise_m_s: float = 0.0
    velocity_bias_rad: float = 0.0
    heading_wander_rad: float = 0.0
    """Standard deviation of the heading's slow error against the track (first-order
    Gauss-Markov, correlation time ``heading_wander_s``; PX4's SIH rover: degrees, over
    seconds)."""
    heading_wander_s: float = 10.0
    velocity_wander_rad: float = 0.0
    """The same for the velocity's direction, correlation time ``velocity_wander_s``."""
    velocity_wander_s: float = 3.0
    velocity_wander_m_s: float = 0.0
    """Standard deviation of each axis (north, east) of the reported velocity's slow additive
    error (m/s), first-order Gauss-Markov with the correlation time ``velocity_wander_s``: an
    estimator whose velocity is held by GPS velocity errs by so many m/s at any speed, at
    rest too, and so turns the velocity's direction the more the slower the vehicle goes
    (PX4's SIH rover: 0.28-0.29 m/s per axis over 2.2-2.8 s, by ``vfmav identify``)."""
    velocity_coupling_s: float = 0.0
    """The reported velocity's error from acceleration: an estimator that integrates its
    accelerometers through its heading error (``heading_bias_rad``) gains a lateral velocity
    error of that bias times the acceleration, which its position fusion takes out with this
    time constant (s; 0 = none). ArduPilot's EKF, by ``vfmav identify``: 0.93 s (car), 1.04 s
    (skid)."""

    @property
    def noisy(self) -> bool:
        return (
            self.heading_noise_rad > 0 or self.position_noise_m > 0 or self.velocity_noise_m_s > 0
        )

    @property
    def wanders(self) -> bool:
        return (
            self.heading_wander_rad > 0
            or self.velocity_wander_rad > 0
            or self.velocity_wander_m_s > 0
        )


def lateral_error(est: Estimate, error_m_s: float, speed_change_m_s: float, dt_s: float) -> float:
    """The reported velocity's lateral error (m/s, + = to the right) after ``dt_s`` in which the
    true speed changed by ``speed_change_m_s`` (at a constant acceleration): first order toward
    ``heading_bias_rad`` times the acceleration, time constant ``velocity_coupling_s``."""
    tau = est.velocity_coupling_s
    if tau <= 0.0 or dt_s <= 0.0:
        return 0.0
    decay = math.exp(-dt_s / tau)
    return error_m_s * decay + est.heading_bias_rad * speed_change_m_s / dt_s * tau * (1.0 - decay)


WANDER_STEP_S = 0.05
"""The grid :class:`Wander` draws its processes on (linear between its points)."""


NO_WANDER = (0.0, 0.0, 0.0, 0.0)
"""What :meth:`Wander.at` gives for an estimate that does not wander."""


class Wander:
    """The estimate's slow errors at any time: first-order Gauss-Markov processes (the heading,
    the velocity's direction, and the velocity's north and east additive errors, each with its
    standard deviation and correlation time) drawn on a grid of :data:`WANDER_STEP_S` from
    their own seed and interpolated linearly, so that an instant reads the same however often
    it is sampled. The additive errors draw from a stream of their own, so that adding them
    moves nothing else. Time only goes forward: two grid points are kept, so memory stays flat
    over hours. ``stream`` > 0: the processes of another vehicle of the same seed."""

    def __init__(self, est: Estimate, seed: int, stream: int = 0) -> None:
        self._sd = (
            est.heading_wander_rad,
            est.velocity_wander_rad,
            est.velocity_wander_m_s,
            est.velocity_wander_m_s,
        )
        ah, av = (
            math.exp(-WANDER_STEP_S / max(tau, 1e-9))
            for tau in (est.heading_wander_s, est.velocity_wander_s)
        )
        self._a = (ah, av, av, av)
        extra = (stream,) if stream else ()  # another vehicle of the seed: its own processes
        self._rng = np.random.default_rng((seed, 0x57A9, *extra))
        self._additive = (
            np.random.default_rng((seed, 0x57AA, *extra)) if est.velocity_wander_m_s else None
        )
        self._k = 0
        self._lo = tuple(sd * e for sd, e in zip(self._sd, self._draw(), strict=True))
        self._hi = self._next(self._lo)

    def _draw(self) -> list[float]:
        e = [float(x) for x in self._rng.standard_normal(2)]
        more = self._additive.standard_normal(2) if self._additive else (0.0, 0.0)
        return e + [float(x) for x in more]

    def _next(self, w: tuple[float, ...]) -> tuple[float, ...]:
        return tuple(
            a * x + sd * math.sqrt(1.0 - a**2) * e
            for a, x, sd, e in zip(self._a, w, self._sd, self._draw(), strict=True)
        )

    def at(self, t_s: float) -> tuple[float, float, float, float]:
        """(heading error rad, velocity-direction error rad, velocity's north and east errors
        m/s) at ``t_s`` (s; time only goes forward, to within one grid step)."""
        k = max(0, math.floor(t_s / WANDER_STEP_S))
        if k < self._k:
            raise ValueError(f"the wander was asked for t = {t_s} s, behind its grid")
        while self._k < k:
            self._k, self._lo, self._hi = self._k + 1, self._hi, self._next(self._hi)
        f = min(max(t_s / WANDER_STEP_S - k, 0.0), 1.0)
        lo, hi = self._lo, self._hi
        return (
            lo[0] + f * (hi[0] - lo[0]),
            lo[1] + f * (hi[1] - lo[1]),
            lo[2] + f * (hi[2] - lo[2]),
            lo[3] + f * (hi[3] - lo[3]),
        )


@dataclass(slots=True)
class Measured:
    """The state as reported: NED position (m), velocity (m/s), heading estimate (rad)."""

    x_m: float
    y_m: float
    vx_m_s: float
    vy_m_s: float
    heading_rad: float


@dataclass(slots=True)
class LoopState:
    """The inner loops' memory: clock (s), speed ramp and integrator, yaw-rate pipeline."""

    clock_s: float = 0.0
    speed_ramp_m_s: float | None = None
    speed_integral_m_s: float = 0.0
    pending: tuple[tuple[float, float], ...] = ()  # (time it takes effect, yaw-rate setpoint)
    yaw_delayed_rad_s: float = 0.0
    yaw_slewed_rad_s: float = 0.0
    yaw_lagged_rad_s: float = 0.0
    yaw_catch_up_rad_s: float = 0.0


@dataclass(slots=True)
class UnicycleState:
    """True state: NED position (m), heading (rad), speed (m/s), yaw rate (rad/s)."""

    x_m: float
    y_m: float
    heading_rad: float
    speed_m_s: float = 0.0
    yaw_rate_rad_s: float = 0.0
    loop: LoopState = field(default_factory=LoopState)

    @property
    def velocity_ned(self) -> tuple[float, float]:
        return (
            self.speed_m_s * math.cos(self.heading_rad),
            self.speed_m_s * math.sin(self.heading_rad),
        )


def _lag(current: float, target: float, tau_s: float, dt_s: float) -> float:
    k = _lag_factor(tau_s, dt_s)
    return target if k is None else current + (target - current) * k


def _toward(current: float, target: float, max_change: float) -> float:
    return min(max(target, current - max_change), current + max_change)


@dataclass(frozen=True, slots=True)
class Unicycle:
    """Vehicle dynamics: limits, lags and inner loops; :meth:`step` advances one period."""

    limits: Limits = Limits()
    lags: Lags = Lags()
    inner: InnerLoop = IDEAL_LOOP

    @property
    def exact_over_any_step(self) -> bool:
        """No lag, no inner loop, no acceleration limit: a held command moves the vehicle
        along one exact arc, so one step of ``n dt`` is ``n`` steps of ``dt``."""
        return self.inner.ideal and self.lags == Lags() and math.isinf(self.limits.accel_max_m_s2)

    def step(
        self,
        state: UnicycleState,
        speed_cmd_m_s: float,
        yaw_rate_cmd_rad_s: float,
        dt_s: float,
        periods: int = 1,
        track: list[tuple[float, float]] | None = None,
    ) -> UnicycleState:
        """The state after ``periods`` steps of ``dt_s`` under a held command (the same floats
        as that many calls of one period: the SITL's merged lockstep steps): each period in
        sub-steps of at most :data:`MAX_SUBSTEP_S` with inner loops, each sub-step
        :func:`speed_response`, the yaw dead time, :func:`yaw_response`, the steering's bound
        and one exact :func:`arc`. ``track``, when given, gets the position at the end of
        each period.

        The sub-steps run here in local variables (the same operations in the same order, so
        the same floats; ``tests/test_model_step.py`` holds it to those functions): the SITL steps
        every vehicle at 200 Hz, and a function call and two objects a sub-step were most of
        the cost."""
        lim, lags, ip = self.limits, self.lags, self.inner
        v_target = min(max(speed_cmd_m_s, lim.speed_min_m_s), lim.speed_max_m_s)
        w_max = lim.yaw_rate_max_rad_s
        w_target = max(-w_max, min(w_max, yaw_rate_cmd_rad_s))
        n = 1 if ip.ideal else max(1, math.ceil(dt_s / MAX_SUBSTEP_S - 1e-9))
        h = dt_s / n
        # what every sub-step shares: the slews' steps and the lags' factors
        ramp_step, slew_step = lim.accel_max_m_s2 * h, ip.yaw_accel_max_rad_s2 * h
        k_v = _lag_factor(lags.speed_tau_s, h)
        k_w = _lag_factor(lags.yaw_rate_tau_s, h)
        k_c = _lag_factor(ip.yaw_recover_s, h)
        integrator_s, dead_s = ip.speed_integrator_s, ip.yaw_dead_time_s
        extra_gain, gain0 = ip.yaw_gain - ip.yaw_initial_gain, ip.yaw_initial_gain
        bounded, yaw_rate_bound = lim.speed_bound, lim.yaw_rate_bound
        lp = state.loop
        x, y, psi, v, w = state.x_m, state.y_m, state.heading_rad, state.speed_m_s, 0.0
        ramp = v if lp.speed_ramp_m_s is None else lp.speed_ramp_m_s
        integral, clock, pending = lp.speed_integral_m_s, lp.clock_s, lp.pending
        delayed, slewed = lp.yaw_delayed_rad_s, lp.yaw_slewed_rad_s
        lagged, catch_up = lp.yaw_lagged_rad_s, lp.yaw_catch_up_rad_s
        for i in range(1, n * periods + 1):
            # speed_response (min and max written out: the same results, no calls)
            lo, hi = ramp - ramp_step, ramp + ramp_step
            ramp = lo if lo > v_target else v_target
            ramp = hi if hi < ramp else ramp
            target = ramp + integral
            v = target if k_v is None else v + (target - v) * k_v
            if integrator_s > 0.0:
                integral += (ramp - v) * h / integrator_s
            # the dead time
            clock = clock + h
            if dead_s > 0.0:
                if not pending or pending[-1][1] != w_target:
                    pending = (*pending, (clock + dead_s - 1e-9, w_target))
                while pending and pending[0][0] <= clock:
                    delayed, pending = pending[0][1], pending[1:]
            else:
                delayed = w_target
            # yaw_response
            lo, hi = slewed - slew_step, slewed + slew_step
            slewed = lo if lo > delayed else delayed
            slewed = hi if hi < slewed else slewed
            lagged = slewed if k_w is None else lagged + (slewed - lagged) * k_w
            target = extra_gain * lagged
            catch_up = target if k_c is None else catch_up + (target - catch_up) * k_c
            w = gain0 * lagged + catch_up
            if bounded:  # steering: the turn the vehicle can make at its speed
                bound = yaw_rate_bound(v)
                w = w if w < bound else bound  # max(-bound, min(bound, w))
                w = w if w > -bound else -bound
            x, y, psi = arc(x, y, psi, v, w, h)
            if track is not None and not i % n:
                track.append((x, y))
        loop = LoopState(clock, ramp, integral, pending, delayed, slewed, lagged, catch_up)
        return UnicycleState(x, y, psi, v, w, loop)


def _lag_factor(tau_s: float, dt_s: float) -> float | None:
    """What :func:`_lag` moves toward the target over ``dt_s``; None: at once (no lag)."""
    return None if tau_s <= 0.0 else 1.0 - math.exp(-dt_s / tau_s)


def speed_response(
    car: Unicycle, v: float, ramp: float, integral: float, v_target: float, dt: float
) -> tuple[float, float, float]:
    """One sub-step of the speed loop: (speed, ramp, integrator) after ``dt``."""
    ramp = _toward(ramp, v_target, car.limits.accel_max_m_s2 * dt)
    v = _lag(v, ramp + integral, car.lags.speed_tau_s, dt)
    if car.inner.speed_integrator_s > 0.0:
        integral += (ramp - v) * dt / car.inner.speed_integrator_s
    return v, ramp, integral


def yaw_response(
    car: Unicycle, slewed: float, lagged: float, catch_up: float, delayed: float, dt: float
) -> tuple[float, float, float, float]:
    """One sub-step of the yaw-rate loop after its dead time, from the delayed setpoint:
    (slewed, lagged, catch-up, yaw rate)."""
    ip = car.inner
    slewed = _toward(slewed, delayed, ip.yaw_accel_max_rad_s2 * dt)
    lagged = _lag(lagged, slewed, car.lags.yaw_rate_tau_s, dt)
    catch_up = _lag(catch_up, (ip.yaw_gain - ip.yaw_initial_gain) * lagged, ip.yaw_recover_s, dt)
    return slewed, lagged, catch_up, ip.yaw_initial_gain * lagged + catch_up


def measure(
    state: UnicycleState,
    est: Estimate,
    e: tuple[float, ...] = (),
    wander: tuple[float, float, float, float] = NO_WANDER,
    lateral_m_s: float = 0.0,
) -> Measured:
    """What the estimator reports for ``state``; ``e`` holds five standard-normal draws
    (x, y, vx, vy, heading) when the estimate is noisy, ``wander`` the slow errors of heading,
    velocity direction and velocity at this instant (:meth:`Wander.at`), ``lateral_m_s`` the
    velocity's lateral error from acceleration (:func:`lateral_error`)."""
    turn = est.velocity_bias_rad + wander[1]
    if turn:
        course = state.heading_rad + turn
        vx, vy = state.speed_m_s * math.cos(course), state.speed_m_s * math.sin(course)
    else:
        vx, vy = state.velocity_ned
    vx += wander[2]
    vy += wander[3]
    if lateral_m_s:
        vx -= lateral_m_s * math.sin(state.heading_rad)
        vy += lateral_m_s * math.cos(state.heading_rad)
    x, y, h = state.x_m, state.y_m, state.heading_rad + est.heading_bias_rad + wander[0]
    if e:
        x += est.position_noise_m * e[0]
        y += est.position_noise_m * e[1]
        vx += est.velocity_noise_m_s * e[2]
        vy += est.velocity_noise_m_s * e[3]
        h += est.heading_noise_rad * e[4]
    return Measured(x, y, vx, vy, wrap_pi(h))
