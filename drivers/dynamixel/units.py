"""Device units <-> SI for MX servos: the one place where ticks and speed units become SI.

`ticks_to_rad` / `rad_to_ticks` are the joint-angle convention of the whole project
(brachIOplexus's: 4096 ticks per revolution, 2048 = pi; a servo mounted reversed,
direction -1, reads (4096 - ticks)). `Units` adds what differs between Protocol 1.0 and
2.0 firmware: speed units and how speed and load are signed. `watchdog_units` converts
seconds to the 2.0 Bus Watchdog's 20 ms units.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from .models import STALL_CURRENT_A

__all__ = [
    "RAD_PER_TICK",
    "RAD_S_PER_RPM",
    "TICKS_PER_REV",
    "WATCHDOG_MAX_UNITS",
    "WATCHDOG_UNIT_S",
    "Units",
    "rad_to_ticks",
    "ticks_to_rad",
    "watchdog_units",
]

TICKS_PER_REV = 4096
RAD_PER_TICK = 2.0 * math.pi / TICKS_PER_REV
RAD_S_PER_RPM = 2.0 * math.pi / 60.0


def ticks_to_rad(ticks: float, direction: int = 1) -> float:
    """Joint angle [rad] of a servo position in ticks; `direction` -1 for a reversed servo."""
    return (ticks if direction > 0 else TICKS_PER_REV - ticks) * RAD_PER_TICK


def rad_to_ticks(rad: float, direction: int = 1) -> float:
    """Servo position in ticks (unrounded) of a joint angle [rad]; inverse of `ticks_to_rad`."""
    ticks = rad / RAD_PER_TICK
    return ticks if direction > 0 else TICKS_PER_REV - ticks


def _signed_11bit(raw: int) -> int:
    """1.0 Present Speed / Load: bits 0-9 magnitude, bit 10 set = clockwise (negative)."""
    return -(raw & 0x3FF) if raw & 0x400 else raw & 0x3FF


@dataclass(frozen=True)
class Units:
    """Device units <-> SI for one protocol (MX servos).

    Position: 4096 ticks per revolution. Speed: 1.0 Moving/Present Speed 0.114 rpm/unit
    (bit 10 of Present Speed = clockwise); 2.0 Profile/Present Velocity 0.229 rpm/unit
    (signed). Load: 0.1 % of maximum torque (1.0: bit 10 = clockwise; 2.0 MX-28: signed);
    MX-64/106(2.0) report current (3.36 mA/unit), taken as a fraction of stall current.
    Voltage 0.1 V/unit, temperature 1 degC/unit. "CCW" (increasing ticks) is positive.
    """

    protocol: int

    @property
    def rpm_per_unit(self) -> float:
        return 0.114 if self.protocol == 1 else 0.229

    @property
    def rad_s_per_unit(self) -> float:
        return self.rpm_per_unit * RAD_S_PER_RPM

    ticks_to_rad = staticmethod(ticks_to_rad)
    rad_to_ticks = staticmethod(rad_to_ticks)

    def speed_units(self, rad_s: float) -> float:
        """|rad/s| in speed units, unrounded."""
        return abs(rad_s) / self.rad_s_per_unit

    def present_speed_rad_s(self, raw: int, direction: int = 1) -> float:
        units = raw if self.protocol == 2 else _signed_11bit(raw)
        return direction * units * self.rad_s_per_unit

    def load_fraction(self, raw: int, direction: int = 1, model: int | None = None) -> float:
        if self.protocol == 1:
            return direction * _signed_11bit(raw) / 1000.0
        stall = STALL_CURRENT_A.get(model or 0)
        if stall is not None:
            return direction * raw * 0.00336 / stall
        return direction * raw / 1000.0

    @staticmethod
    def volts(raw: int) -> float:
        return raw / 10.0

    @staticmethod
    def celsius(raw: int) -> float:
        return float(raw)


#: The 2.0 Bus Watchdog counts 20 ms units; 0 switches it off, 127 is the most.
WATCHDOG_UNIT_S = 0.020
WATCHDOG_MAX_UNITS = 127


def watchdog_units(seconds: float) -> int:
    """Bus Watchdog register value for `seconds` (nearest 20 ms unit; the configuration
    validates with this same rounding)."""
    return round(seconds / WATCHDOG_UNIT_S)
