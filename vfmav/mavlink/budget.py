"""A link budget: the bytes/s the streams and setpoints need against what the link carries.

Pure arithmetic on MAVLink 2 worst-case frame sizes (no payload truncation). When a
direction needs more than the usable share of the link, :func:`plan` lowers the pose rate.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass

from vfmav.mavlink import codec as mc

USABLE_SHARE = 0.8
HOUSEKEEPING_HZ = 1.0
"""Messages at this rate or slower (heartbeat, timesync) keep their rate."""
SETPOINTS = ("SET_POSITION_TARGET_LOCAL_NED", "SET_POSITION_TARGET_GLOBAL_INT")
"""Uplink messages that answer each pose: never faster than the pose rate."""
_EPS = 1e-9


def frame_bytes(name: str, signed: bool = False) -> int:
    """The MAVLink 2 wire size of message ``name`` (e.g. "ATTITUDE") with its full payload,
    extensions included; KeyError if the dialect has no such message."""
    cls = getattr(mc.mav, f"MAVLink_{name.lower()}_message", None)
    if cls is None:
        raise KeyError(f"no MAVLink message {name!r}")
    payload = int(cls.unpacker.size)
    return mc.frame_len(payload, signed)


def bytes_per_s(rates_hz: Mapping[str, float], signed: bool = False) -> float:
    """What messages at these rates put on the link, in bytes/s."""
    return sum(frame_bytes(name, signed) * rate for name, rate in rates_hz.items())


@dataclass(frozen=True)
class Plan:
    """The asked rates, what they need, and the rates chosen (the asked ones if they fit)."""

    capacity_bytes_per_s: float
    share: float
    asked_down: dict[str, float]
    asked_up: dict[str, float]
    down_rates: dict[str, float]
    up_rates: dict[str, float]
    down_bytes_per_s: float
    """Needed at the asked rates."""
    up_bytes_per_s: float
    planned_down_bytes_per_s: float
    """Needed at the chosen rates."""
    planned_up_bytes_per_s: float
    link: str = "the link"

    @property
    def usable_bytes_per_s(self) -> float:
        return self.share * self.capacity_bytes_per_s

    @property
    def lowered(self) -> bool:
        return self.down_rates != self.asked_down or self.up_rates != self.asked_up

    @property
    def fits(self) -> bool:
        """Whether the chosen rates fit the usable share both ways."""
        limit = self.usable_bytes_per_s + _EPS
        return self.planned_down_bytes_per_s <= limit and self.planned_up_bytes_per_s <= limit

    @property
    def pose_rate_hz(self) -> float | None:
        """The chosen rate of the fastest downlink stream (None: no streams)."""
        return _top_rate(self.down_rates, self.asked_down)

    def describe(self) -> str:
        """One line, e.g. "57600 baud carries 5760 B/s each way; the streams need ...: pose
        rate lowered to 17 Hz"."""
        text = (
            f"{self.link} carries {self.capacity_bytes_per_s:.0f} B/s each way; the streams "
            f"need {self.down_bytes_per_s:.0f} B/s ({_rates(self.asked_down)}) and the uplink "
            f"{self.up_bytes_per_s:.0f} B/s ({_rates(self.asked_up)})"
        )
        if not self.lowered:
            return f"{text}: fits ({self.share:.0%} usable)"
        verdict = "pose rate lowered to" if self.fits else "does not fit even at"
        return (
            f"{text}: {verdict} {self.pose_rate_hz:g} Hz ({self.planned_down_bytes_per_s:.0f} "
            f"and {self.planned_up_bytes_per_s:.0f} B/s of {self.usable_bytes_per_s:.0f} usable)"
        )


def plan(
    downlink: Mapping[str, float],
    uplink: Mapping[str, float],
    capacity_bytes_per_s: float,
    share: float = USABLE_SHARE,
    signed: bool = False,
    link: str = "the link",
) -> Plan:
    """Fit the streams asked of the autopilot (``downlink``, name -> Hz) and the messages sent
    to it (``uplink``) into ``share`` of the link's capacity each way.

    If either direction needs more, every message faster than 1 Hz is slowed by one common
    factor: the pose rate (the fastest downlink stream's) goes to the highest integer Hz (at
    least 1) at which both directions fit, the other fast messages to ``floor(rate * factor)``
    (at least 1 Hz). A setpoint answers each pose, so setpoints (SET_POSITION_TARGET_*) go no
    faster than the chosen pose rate. If nothing fits even at 1 Hz, the plan is at 1 Hz
    and :attr:`Plan.fits` is False.
    """
    down, up = dict(downlink), dict(uplink)

    def result(down_rates: dict[str, float], up_rates: dict[str, float]) -> Plan:
        return Plan(
            capacity_bytes_per_s,
            share,
            down,
            up,
            down_rates,
            up_rates,
            bytes_per_s(down, signed),
            bytes_per_s(up, signed),
            bytes_per_s(down_rates, signed),
            bytes_per_s(up_rates, signed),
            link,
        )

    candidate = result(dict(down), dict(up))
    top = max(down.values(), default=0.0)
    if candidate.fits or top <= HOUSEKEEPING_HZ:
        return candidate
    for pose_hz in range(math.ceil(top) - 1, 0, -1):  # integers below the asked rate
        factor = pose_hz / top
        down_rates = {n: _scaled(r, factor) for n, r in down.items()}
        up_rates = {
            n: min(r, float(pose_hz)) if n in SETPOINTS else _scaled(r, factor)
            for n, r in up.items()
        }
        candidate = result(down_rates, up_rates)
        if candidate.fits:
            return candidate
    return candidate


def _scaled(rate_hz: float, factor: float) -> float:
    if rate_hz <= HOUSEKEEPING_HZ:
        return rate_hz
    return max(HOUSEKEEPING_HZ, float(math.floor(rate_hz * factor + _EPS)))


def _top_rate(rates: dict[str, float], asked: dict[str, float]) -> float | None:
    if not asked:
        return None
    fastest = max(asked, key=lambda n: asked[n])
    return rates[fastest]


def _rates(rates: Mapping[str, float]) -> str:
    return ", ".join(f"{n} {r:g} Hz" for n, r in rates.items()) or "none"
