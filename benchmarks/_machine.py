"""What machine a benchmark ran on, printed at the top of every benchmark."""

from __future__ import annotations

import os
import platform
import sys


def describe() -> str:
    cpu = platform.processor() or "unknown CPU"
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    cpu = line.split(":", 1)[1].strip()
                    break
    except OSError:
        pass
    import numba
    import numpy

    return (f"machine: {cpu}, {os.cpu_count()} logical cores, {platform.system()} "
            f"{platform.release()}; Python {sys.version.split()[0]}, numpy {numpy.__version__}, "
            f"numba {numba.__version__}")
