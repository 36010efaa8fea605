"""Control authority: does the vehicle do what it is commanded? Pure: fed samples with their
autopilot time, no clock, no I/O.

Each guidance step gives the commanded speed and yaw rate and what the vehicle did (the
measured forward speed and ATTITUDE's yaw rate). Over a sliding window of ``window_s``:

* yaw rate: the command is first cut to what the autopilot's limits allow at the measured
  speed (:meth:`~vfmav.mavlink.autopilot.AutopilotLimits.yaw_rate_possible`: its yaw-rate
  and lateral-acceleration limits and, for a car, no turn without speed), slewed at its yaw
  acceleration limit (ATC_STR_ACC_MAX, RO_YAW_ACCEL_LIM: the autopilot itself slews its
  setpoint so, and a command flipping sides faster is not followed by design) and delayed by
  the yaw loop's lag (``yaw_lag_s``: one pose period, plus the mission's ``guidance.yaw_lead_s``
  in the autopilot form: a command that changes sides twice a second, as an obstacle's
  can, is met a fifth of a second late by a real inner loop); command and measured rate are
  then smoothed alike (first order, :data:`YAW_FILTER_S`), so the step-to-step jitter a
  noisy pose puts on the command, which no inner loop follows nor needs to, weighs nothing.
  When the mean size of the smoothed command is at least :data:`YAW_MIN_RATE_RAD_S`, the
  vehicle must turn at least :data:`YAW_MIN_SHARE` of it in the commanded direction (the
  smoothed measured rate projected on the command's sign, integrated). Integrals over
  seconds are blind to the inner loops' tenths of a second of lag, and a vehicle that
  ignores the channel turns ~0 of it.
* speed: the command is cut to the autopilot's speed cap. Not following is a shortfall of
  more than :data:`SPEED_TOLERANCE_M_S` or :data:`SPEED_TOLERANCE_SHARE` of the command (or
  an excess of more than that or :data:`SPEED_EXCESS_SHARE`: a speed loop that runs a
  third fast is mistuned, one that drives at its own speed is not following) at every sample
  of the window, while the measured speed moved toward the command by less than
  :data:`SPEED_MIN_PROGRESS` of the mean gap: a vehicle accelerating at its limit toward a
  new command is following. Once failing, the channel follows again when at most half of a
  window's samples are outside the tolerance.

:meth:`Monitor.update` returns the channels that start or stop following at that sample.
"""

from __future__ import annotations

import collections
import math
from dataclasses import dataclass

from vfmav.mavlink.autopilot import AutopilotLimits

YAW_MIN_RATE_RAD_S = 0.12
"""Below this mean commanded yaw rate a window says nothing about the yaw channel."""
YAW_MIN_SHARE = 0.4
YAW_RECOVER_SHARE = 0.7
"""A channel found not following follows again only from this share (no flapping)."""
YAW_PLAUSIBLE_RAD_S = math.pi
"""No ground vehicle turns faster: a rate beyond it (the paper's unlimited vehicle asks for
tens of rad/s when it starts facing away) is a transient whose timing to a frame would decide
the verdict, so the yaw channel is not judged from it until the lag and the smoothing have
let it pass."""
YAW_FILTER_S = 0.5
"""Time constant of the smoothing of both yaw rates (s)."""
SPEED_TOLERANCE_M_S = 0.5
SPEED_TOLERANCE_SHARE = 0.2
SPEED_EXCESS_SHARE = 0.5
SPEED_MIN_PROGRESS = 0.25


@dataclass(frozen=True, slots=True)
class Verdict:
    """A channel that stopped (``following`` False) or started following again."""

    channel: str  # "yaw rate" | "speed"
    following: bool
    commanded: float
    achieved: float
    window_s: float

    def describe(self) -> str:
        if self.channel == "yaw rate":
            return (
                f"yaw rate: commanded a mean {self.commanded:.3f} rad/s (within the autopilot's "
                f"limits) over {self.window_s:.1f} s, the vehicle turned "
                f"{self.achieved:.3f} rad/s of it ({_share(self.achieved, self.commanded)})"
            )
        return (
            f"speed: commanded a mean {self.commanded:.2f} m/s (within the autopilot's cap) over "
            f"{self.window_s:.1f} s, the vehicle held {self.achieved:.2f} m/s"
        )


def _share(part: float, whole: float) -> str:
    return f"{100.0 * part / whole:.0f}%" if whole > 0.0 else "-"


@dataclass(slots=True)
class _Sample:
    t_s: float
    dt_s: float
    asked: float  # |cut yaw command| dt
    done: float  # measured yaw rate along the command's sign, dt
    speed_cmd: float
    speed_meas: float
    over: int  # +1 speed command above the measured speed by more than the tolerance, -1 below


class Monitor:
    """Running sums over the window, so a step costs the same whatever the window."""

    def __init__(self, window_s: float, limits: AutopilotLimits, yaw_lag_s: float = 0.0) -> None:
        self.window_s = window_s
        self.limits = limits
        self.yaw_lag_s = yaw_lag_s
        self._slewed: float | None = None
        self._unjudged_until = -math.inf
        self._late: collections.deque[tuple[float, float]] = collections.deque()
        """(time, cut and slewed yaw command) within the lag: the oldest is what the vehicle
        is answering now."""
        self.samples: collections.deque[_Sample] = collections.deque()
        self.failing: dict[str, bool] = {"yaw rate": False, "speed": False}
        self.episodes: dict[str, int] = {"yaw rate": 0, "speed": 0}
        self._last_t: float | None = None
        self._sums = [0.0, 0.0, 0.0, 0.0, 0.0, 0, 0]  # span, asked, done, cmd, meas, +, -
        self._yaw_cmd = 0.0  # smoothed
        self._yaw_meas = 0.0

    def reset(self) -> None:
        """Forget the window (after a pause: the vehicle was not being commanded)."""
        self.samples.clear()
        self._last_t = None
        self._sums = [0.0, 0.0, 0.0, 0.0, 0.0, 0, 0]
        self._yaw_cmd = self._yaw_meas = 0.0
        self._slewed = None
        self._unjudged_until = -math.inf
        self._late.clear()

    def _add(self, x: _Sample, sign: int) -> None:
        sums = self._sums
        sums[0] += sign * x.dt_s
        sums[1] += sign * x.asked
        sums[2] += sign * x.done
        sums[3] += sign * x.speed_cmd
        sums[4] += sign * x.speed_meas
        if x.over > 0:
            sums[5] += sign
        elif x.over < 0:
            sums[6] += sign

    def update(
        self,
        t_s: float,
        speed_cmd_m_s: float,
        yaw_rate_cmd_rad_s: float,
        speed_m_s: float,
        yaw_rate_rad_s: float,
    ) -> list[Verdict]:
        dt = 0.0 if self._last_t is None else min(max(t_s - self._last_t, 0.0), 1.0)
        self._last_t = t_s
        lim = self.limits
        possible = lim.yaw_rate_possible(speed_m_s)
        if max(abs(yaw_rate_cmd_rad_s), abs(yaw_rate_rad_s)) > YAW_PLAUSIBLE_RAD_S:
            self._unjudged_until = t_s + self.yaw_lag_s + 3.0 * YAW_FILTER_S
        judged = t_s >= self._unjudged_until
        possible = min(possible, YAW_PLAUSIBLE_RAD_S)
        cut = max(-possible, min(possible, yaw_rate_cmd_rad_s))
        yaw_rate_rad_s = max(-YAW_PLAUSIBLE_RAD_S, min(YAW_PLAUSIBLE_RAD_S, yaw_rate_rad_s))
        slew = lim.yaw_accel_max_rad_s2
        if self._slewed is None:
            self._slewed = yaw_rate_rad_s  # from where the vehicle is
        if slew is None:
            self._slewed = cut
        else:
            step = slew * dt
            self._slewed += max(-step, min(step, cut - self._slewed))
        late = self._late
        late.append((t_s, self._slewed))
        while len(late) > 1 and late[1][0] <= t_s - self.yaw_lag_s:
            late.popleft()
        answered = late[0][1]  # the command of a lag ago (the oldest held, at the start)
        a = dt / (YAW_FILTER_S + dt)  # both filters start from rest
        self._yaw_cmd += a * (answered - self._yaw_cmd)
        self._yaw_meas += a * (yaw_rate_rad_s - self._yaw_meas)
        yaw_cmd, yaw_meas = self._yaw_cmd, self._yaw_meas
        cap = lim.speed_max_m_s if lim.speed_max_m_s is not None else math.inf
        v_cmd = min(speed_cmd_m_s, cap)
        gap = v_cmd - speed_m_s
        short_tol = max(SPEED_TOLERANCE_M_S, SPEED_TOLERANCE_SHARE * abs(v_cmd))
        excess_tol = max(SPEED_TOLERANCE_M_S, SPEED_EXCESS_SHARE * abs(v_cmd))
        x = _Sample(
            t_s,
            dt,
            abs(yaw_cmd) * dt if judged else 0.0,
            math.copysign(1.0, yaw_cmd) * yaw_meas * dt if judged and yaw_cmd != 0.0 else 0.0,
            v_cmd,
            speed_m_s,
            1 if gap > short_tol else -1 if gap < -excess_tol else 0,
        )
        self.samples.append(x)
        self._add(x, 1)
        while self.samples[0].t_s < t_s - self.window_s:
            self._add(self.samples.popleft(), -1)
        if t_s - self.samples[0].t_s < 0.9 * self.window_s:
            return []
        out = []
        for channel, judge in (("yaw rate", self._yaw), ("speed", self._speed)):
            verdict = judge()
            if verdict is None:
                continue
            following, commanded, achieved, span = verdict
            if following == self.failing[channel]:  # a change of state
                self.failing[channel] = not following
                if not following:
                    self.episodes[channel] += 1
                out.append(Verdict(channel, following, commanded, achieved, span))
        return out

    def _yaw(self) -> tuple[bool, float, float, float] | None:
        """(following, mean asked, mean done, span), or None when there is nothing to judge."""
        span, asked, done = self._sums[0], self._sums[1], self._sums[2]
        if span <= 0.0:
            return None
        if asked / span < YAW_MIN_RATE_RAD_S:  # too little asked to judge (ends an episode)
            return (True, 0.0, 0.0, span) if self.failing["yaw rate"] else None
        share = YAW_RECOVER_SHARE if self.failing["yaw rate"] else YAW_MIN_SHARE
        ok = done >= share * asked
        return ok, asked / span, max(done, 0.0) / span, span

    def _speed(self) -> tuple[bool, float, float, float]:
        s, n = self.samples, len(self.samples)
        cmd, meas = self._sums[3] / n, self._sums[4] / n
        mean_gap = cmd - meas
        progress = (s[-1].speed_meas - s[0].speed_meas) * math.copysign(1.0, mean_gap)
        if self.failing["speed"]:
            ok = max(self._sums[5], self._sums[6]) <= n / 2
        else:
            one_sign = self._sums[5] == n or self._sums[6] == n
            ok = not (one_sign and progress < SPEED_MIN_PROGRESS * abs(mean_gap))
        return ok, cmd, meas, s[-1].t_s - s[0].t_s
