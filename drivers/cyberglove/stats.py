"""The CyberGlove driver's counters, shown in status and by the benchmarks."""

from __future__ import annotations

from dataclasses import dataclass


@dataclass
class GloveStats:
    """Counters since the last connect."""

    records: int = 0  # records queued
    gaps: int = 0  # breaks in the timestamp sequence (timestamps on)
    lost: int = 0  # records missing according to the timestamps
    garbage_bytes: int = 0  # bytes skipped while resynchronising
    overruns: int = 0  # records dropped because nobody read them (queue full)
    record_errors: int = 0  # records or stream frames carrying an error code
    touch_commands: int = 0  # CyberTouch commands answered (the connect probes included)
    touch_failures: int = 0  # CyberTouch commands refused or not answered
    pauses: int = 0  # stream pauses for a CyberTouch command
    max_pause_gap_s: float = 0.0  # longest gap between two records around a pause
