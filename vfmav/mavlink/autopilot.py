"""Autopilot profiles: how each autopilot names its guided and stop modes and wants to be
streamed to. The built-in SITL uses the ArduPilot profile."""

from __future__ import annotations

from dataclasses import dataclass

from vfmav.mavlink import codec as mc


@dataclass(frozen=True)
class Profile:
    """guided_mode/hold_mode/manual_mode: custom_mode values (with DO_SET_MODE params).
    prestream_s: how long setpoints must stream before the mode request (PX4: > 1 s).
    min_rate_hz: the least setpoint rate the autopilot needs while guided."""

    name: str
    guided_mode: int
    hold_mode: int
    manual_mode: int
    prestream_s: float
    min_rate_hz: float

    def is_guided(self, custom_mode: int) -> bool:
        return self.main_mode(custom_mode) == self.main_mode(self.guided_mode)

    def main_mode(self, custom_mode: int) -> int:
        if self.name == "px4":
            return (custom_mode >> 16) & 0xFF
        return custom_mode

    def mode_name(self, custom_mode: int) -> str:
        if self.is_guided(custom_mode):
            return "OFFBOARD" if self.name == "px4" else "GUIDED"
        if self.name == "px4":
            return {
                1: "MANUAL",
                2: "ALTCTL",
                3: "POSCTL",
                4: "AUTO",
                5: "ACRO",
                7: "STABILIZED",
            }.get(self.main_mode(custom_mode), f"mode {custom_mode}")
        return {0: "MANUAL", 4: "HOLD", 10: "AUTO", 11: "RTL", 15: "GUIDED"}.get(
            custom_mode, f"mode {custom_mode}"
        )

    def set_mode_params(self, custom_mode: int) -> tuple[float, float, float]:
        """DO_SET_MODE param1..3."""
        base = float(mc.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED)
        if self.name == "px4":
            return base, float((custom_mode >> 16) & 0xFF), float((custom_mode >> 24) & 0xFF)
        return base, float(custom_mode), 0.0

    def failsafe_mode(self, name: str) -> int | None:
        return {"HOLD": self.hold_mode, "MANUAL": self.manual_mode}.get(name)


ARDUPILOT = Profile(
    "ardupilot", guided_mode=15, hold_mode=4, manual_mode=0, prestream_s=0.2, min_rate_hz=5.0
)
PX4 = Profile(
    "px4",
    guided_mode=6 << 16,
    hold_mode=(4 << 16) | (3 << 24),
    manual_mode=1 << 16,
    prestream_s=1.2,
    min_rate_hz=2.0,
)
PROFILES = {"ardupilot": ARDUPILOT, "px4": PX4}


def for_heartbeat(autopilot: int) -> Profile:
    return PX4 if autopilot == mc.MAV_AUTOPILOT_PX4 else ARDUPILOT
