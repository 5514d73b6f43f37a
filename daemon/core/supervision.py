"""Device supervision: one reconnect/backoff loop for every device.

`supervise` keeps a device connected for as long as the daemon runs: connect, serve (stream
its data; for the arm, whose I/O the tick does, wait until the tick finds the link lost), and
on a failure hand the exception to the device's failure policy (`daemon.core.device_faults`:
a fault or a warning, an event), close it if it is closed after failures, wait out the
backoff and connect again. A device failure never ends the run.
"""

from __future__ import annotations

import asyncio
import contextlib
from collections.abc import Awaitable, Callable
from dataclasses import dataclass

#: Waits before each reconnect after a failure, in order; the last repeats.
BACKOFF_S = (0.1, 0.2, 0.5, 1.0, 2.0, 5.0)


@dataclass
class DeviceHealth:
    """What status shows of one device's link."""

    connected: bool = False
    last_error: str = ""
    reconnects: int = 0
    missed_reads: int = 0  # arm reads no joint answered in time (each stopped every joint)


@dataclass(frozen=True)
class Supervised:
    """One device as supervision drives it."""

    connect: Callable[[], Awaitable[None]]     # connect and make ready; raises on failure
    serve: Callable[[], Awaitable[None]]       # while connected; raises (or returns) once lost
    failed: Callable[[Exception], None]        # the failure policy: fault or warning, event
    close: Callable[[], Awaitable[None]] | None = None  # after a failure; None: left open


async def wait_stop(stop: asyncio.Event, timeout_s: float) -> None:
    """Wait until `stop` is set, or `timeout_s` has passed."""
    with contextlib.suppress(TimeoutError):
        await asyncio.wait_for(stop.wait(), timeout_s)


async def supervise(device: Supervised, health: DeviceHealth, stop: asyncio.Event) -> None:
    """Run `device` until `stop`: connect, serve, and after a failure reconnect with backoff
    (reset by every successful connect)."""
    attempt = 0
    while not stop.is_set():
        try:
            await device.connect()
            health.connected = True
            attempt = 0
            await device.serve()
        except asyncio.CancelledError:
            raise
        except Exception as exc:
            health.connected = False
            device.failed(exc)
            if device.close is not None:
                with contextlib.suppress(Exception):
                    await device.close()
            delay = BACKOFF_S[min(attempt, len(BACKOFF_S) - 1)]
            attempt += 1
            health.reconnects += 1
            await wait_stop(stop, delay)
