"""The CyberGlove driver's configuration keys (in `[glove]`) and its rules across them.

`CyberGloveSettings` declares the keys with their defaults, units and bounds; the daemon's
`GloveConfig` inherits them (`sensors`, which the target map uses too, stays there). The driver
registry runs `check` for `glove.driver = "cyberglove"` and for "sim" (`bento-lfd simulate
glove` serves the simulated glove as a CyberGlove).
"""

from __future__ import annotations

from dataclasses import dataclass

from drivers.schema import one_of, opt, within

#: The CyberGlove's serial rates (115200 as shipped; 9600-57600 on older units).
GLOVE_BAUDS = (9600, 19200, 38400, 57600, 115200)


@dataclass(frozen=True)
class CyberGloveSettings:
    port: str = opt("/dev/ttyUSB1", "glove serial port")
    baud: int = opt(115200, "glove baud rate", "bit/s", one_of(*GLOVE_BAUDS))
    rate_hz: float = opt(100.0, "streaming rate", "Hz", within(1.0, 150.0))


def check(section: CyberGloveSettings, tick_s: float) -> None:
    """Raise ValueError("glove.KEY: problem, got VALUE") for a rule across these keys; there
    is none so far (each key's own bound is checked as it is read)."""


__all__ = ["GLOVE_BAUDS", "CyberGloveSettings", "check"]
