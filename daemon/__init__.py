"""The bento-lfd daemon: CLI, configuration, scheduling, safety gate, recording, status."""

from __future__ import annotations

import platform
from importlib import metadata
from typing import Any


def version_info() -> dict[str, Any]:
    """Versions worth recording with every session and weights file."""
    out: dict[str, Any] = {"python": platform.python_version(), "platform": platform.platform()}
    for dist in ("bento-lfd", "numpy", "numba", "uvloop", "pyserial", "python-can"):
        try:
            out[dist] = metadata.version(dist)
        except metadata.PackageNotFoundError:
            out[dist] = None
    return out
