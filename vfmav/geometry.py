"""Small 2-D helpers shared by the core (see :mod:`vfmav` for the frame convention)."""

from __future__ import annotations

import math

TWO_PI = 2.0 * math.pi


def wrap_pi(angle_rad: float) -> float:
    """Wrap an angle to [-pi, pi)."""
    return (angle_rad + math.pi) % TWO_PI - math.pi


def forward(psi_rad: float) -> tuple[float, float]:
    """Unit forward axis for heading ``psi_rad``."""
    return math.cos(psi_rad), math.sin(psi_rad)


def lateral(psi_rad: float) -> tuple[float, float]:
    """Unit lateral axis (to the right in NED) for heading ``psi_rad``."""
    return -math.sin(psi_rad), math.cos(psi_rad)


def to_frame(dx: float, dy: float, psi_rad: float) -> tuple[float, float]:
    """Components (along, across) of vector (dx, dy) in the frame of heading ``psi_rad``.

    ``across`` is positive to the right of the heading in NED.
    """
    c, s = math.cos(psi_rad), math.sin(psi_rad)
    return dx * c + dy * s, -dx * s + dy * c


def arc(
    x_m: float, y_m: float, psi_rad: float, speed_m_s: float, yaw_rate_rad_s: float, dt_s: float
) -> tuple[float, float, float]:
    """Where a unicycle ends after ``dt_s`` at a constant speed and yaw rate: exactly along
    the arc they describe; (x, y, heading wrapped to [-pi, pi))."""
    dpsi = yaw_rate_rad_s * dt_s
    if abs(dpsi) > 1e-9:
        radius = speed_m_s / yaw_rate_rad_s
        x = x_m + radius * (math.sin(psi_rad + dpsi) - math.sin(psi_rad))
        y = y_m - radius * (math.cos(psi_rad + dpsi) - math.cos(psi_rad))
    else:
        x = x_m + speed_m_s * dt_s * math.cos(psi_rad + 0.5 * dpsi)
        y = y_m + speed_m_s * dt_s * math.sin(psi_rad + 0.5 * dpsi)
    return x, y, wrap_pi(psi_rad + dpsi)
