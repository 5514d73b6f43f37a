"""CyberGlove II / CyberTouch: binary-protocol codec, calibration and asyncio serial driver.

* :mod:`.protocol` — sans-I/O codec (bytes ↔ typed commands, records, replies);
* :mod:`.calibration` — per-sensor linear raw → radians, its JSON file, guided calibration;
* :mod:`.driver` — :class:`CyberGlove` (a ``drivers.base.GloveDriver``) and :func:`probe`.
"""

from .calibration import Calibration, CalibrationError, calibrate, load_calibration
from .driver import BUZZ_PATTERNS, CyberGlove, CyberGloveRecord, probe

__all__ = [
    "BUZZ_PATTERNS",
    "Calibration",
    "CalibrationError",
    "CyberGlove",
    "CyberGloveRecord",
    "calibrate",
    "load_calibration",
    "probe",
]
