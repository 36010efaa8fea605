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
