"""The vehicle model shared by ``vfmav sim`` and the built-in SITL.

A unicycle (paper eq. 1) stepped at a fixed period, with first-order lags on speed and yaw
rate (time constants in s; 0 = ideal, the paper's case) and the vehicle's physical limits
(:class:`vfmav.law.Limits`) applied to what it is asked for. Positions integrate exactly along
the arc the step's speed and yaw rate describe. Pure: no clock, no I/O.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from vfmav.geometry import wrap_pi
from vfmav.law import Limits


@dataclass(frozen=True, slots=True)
class Lags:
    """First-order time constants (s) of the speed and yaw-rate responses; 0 = ideal."""

    speed_tau_s: float = 0.0
    yaw_rate_tau_s: float = 0.0


@dataclass(frozen=True, slots=True)
class UnicycleState:
    """True state: NED position (m), heading (rad), speed (m/s), yaw rate (rad/s)."""

    x_m: float
    y_m: float
    heading_rad: float
    speed_m_s: float = 0.0
    yaw_rate_rad_s: float = 0.0

    @property
    def velocity_ned(self) -> tuple[float, float]:
        return (
            self.speed_m_s * math.cos(self.heading_rad),
            self.speed_m_s * math.sin(self.heading_rad),
        )


def _lag(current: float, target: float, tau_s: float, dt_s: float) -> float:
    if tau_s <= 0.0:
        return target
    return current + (target - current) * (1.0 - math.exp(-dt_s / tau_s))


@dataclass(frozen=True, slots=True)
class Unicycle:
    """Vehicle dynamics: limits and lags; :meth:`step` advances one period."""

    limits: Limits = Limits()
    lags: Lags = Lags()

    def step(
        self, state: UnicycleState, speed_cmd_m_s: float, yaw_rate_cmd_rad_s: float, dt_s: float
    ) -> UnicycleState:
        lim = self.limits
        v_target = min(max(speed_cmd_m_s, lim.speed_min_m_s), lim.speed_max_m_s)
        w_max = lim.yaw_rate_max_rad_s
        w_target = max(-w_max, min(w_max, yaw_rate_cmd_rad_s))
        v = _lag(state.speed_m_s, v_target, self.lags.speed_tau_s, dt_s)
        dv_max = lim.accel_max_m_s2 * dt_s
        v = min(max(v, state.speed_m_s - dv_max), state.speed_m_s + dv_max)
        w = _lag(state.yaw_rate_rad_s, w_target, self.lags.yaw_rate_tau_s, dt_s)
        psi = state.heading_rad
        dpsi = w * dt_s
        if abs(dpsi) > 1e-9:
            radius = v / w
            x = state.x_m + radius * (math.sin(psi + dpsi) - math.sin(psi))
            y = state.y_m - radius * (math.cos(psi + dpsi) - math.cos(psi))
        else:
            x = state.x_m + v * dt_s * math.cos(psi + 0.5 * dpsi)
            y = state.y_m + v * dt_s * math.sin(psi + 0.5 * dpsi)
        return UnicycleState(x, y, wrap_pi(psi + dpsi), v, w)
