"""Running a thread-served simulator as a command: until SIGINT or SIGTERM."""

from __future__ import annotations

import contextlib
import os
import signal
import threading
from collections.abc import Iterator


@contextlib.contextmanager
def stop_on_signals() -> Iterator[threading.Event]:
    """An event set by SIGINT or SIGTERM while the block runs; the previous handlers come
    back afterwards. Off the main thread no handler can be installed: the caller stops it."""
    stop = threading.Event()
    previous = {}
    for sig in (signal.SIGINT, signal.SIGTERM):
        with contextlib.suppress(ValueError):
            previous[sig] = signal.signal(sig, lambda *_: stop.set())
    try:
        yield stop
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)


def point_link(link: str | os.PathLike[str], target: str) -> None:
    """Make `link` a symlink to `target` atomically (a new link renamed over the old one), so a
    client opening `link` finds either the old target or the new, never nothing."""
    tmp = f"{os.fspath(link)}.{os.getpid()}.tmp"
    with contextlib.suppress(FileNotFoundError):
        os.unlink(tmp)
    os.symlink(target, tmp)
    os.replace(tmp, link)
