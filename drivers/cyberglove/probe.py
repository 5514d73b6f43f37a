"""``bento-lfd probe``'s CyberGlove part: connect, report what answers, measure the rate."""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

from .calibration import Calibration
from .driver import CyberGlove

__all__ = ["probe"]


async def probe(port: str, baud: int = 115200, *, seconds: float = 1.0,
                rate_hz: float | None = None, n_sensors: int | None = None,
                calibration: Calibration | str | Path | None = None) -> dict[str, Any]:
    """Connect to a glove and report what answers: sensor count, handedness, status,
    CyberTouch, the rate it is set to and the record rate measured over ``seconds``.
    Raises DeviceError when nothing usable answers."""
    glove = CyberGlove(port, baud, n_sensors=n_sensors, rate_hz=rate_hz,
                       calibration=calibration, name="glove")
    await glove.connect()
    try:
        t0 = time.monotonic()
        times: list[float] = []
        while time.monotonic() - t0 < seconds:
            times.append((await glove.read()).t)
        measured = ((len(times) - 1) / (times[-1] - times[0])
                    if len(times) > 1 and times[-1] > times[0] else 0.0)
        return {**glove.info, "records": len(times), "rate_hz_measured": measured,
                "garbage_bytes": glove.stats.garbage_bytes}
    finally:
        await glove.close()
