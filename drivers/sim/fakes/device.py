"""What the fake devices share: connection state, fault injection and waits on the clock.

See :mod:`drivers.sim.fakes` for the clock and sleep injection and the fault injection.
"""

from __future__ import annotations

import asyncio
from collections.abc import Awaitable, Callable
from typing import Any

from drivers.base import error_class

__all__ = ["Clock", "FakeDevice", "Sleep"]

Clock = Callable[[], float]
Sleep = Callable[[float], Awaitable[Any]]


class FakeDevice:
    """Connection state and fault injection shared by the fakes."""

    def __init__(self, name: str, clock: Clock, sleep: Sleep | None) -> None:
        self.name = name
        self._clock = clock
        self._sleep: Sleep = sleep if sleep is not None else asyncio.sleep
        self._connected = False
        self._vanished = False
        self._fail_left = 0
        self._fail_kind = "timeout"
        self._fail_delay = 0.0
        self._fail_only: str | None = None
        self._waiters: set[asyncio.Future[None]] = set()
        self.connect_count = 0  # successful connect() calls

    # -- injection ---------------------------------------------------------------------------

    def fail_next(self, n: int = 1, kind: str = "timeout", *, delay_s: float = 0.0,
                  only: str | None = None) -> None:
        """The next ``n`` transactions (of kind ``only``, e.g. "read", if given) raise
        the ``DeviceError`` of ``kind``, each after ``delay_s`` (a real timeout takes its time).
        ``connect``/``close`` are not counted."""
        if n < 0 or delay_s < 0:
            raise ValueError("n and delay_s must be >= 0")
        self._fail_left = int(n)
        self._fail_kind = kind
        self._fail_delay = float(delay_s)
        self._fail_only = only

    def vanish(self) -> None:
        """Unplug: every call but ``close()`` raises "disconnected" until :meth:`restore`."""
        self._vanished = True
        self._connected = False
        self._wake_waiters()

    def restore(self) -> None:
        """Plug back in; the client must ``connect()`` again."""
        self._vanished = False

    @property
    def connected(self) -> bool:
        return self._connected

    @property
    def vanished(self) -> bool:
        return self._vanished

    # -- helpers -----------------------------------------------------------------------------

    def _raise(self, message: str, kind: str) -> None:
        raise error_class(kind)(self.name, message)

    def _check_link(self) -> None:
        if self._vanished:
            self._raise("device vanished (injected)", "disconnected")
        if not self._connected:
            self._raise("not connected", "disconnected")

    def _connect_link(self) -> None:
        if self._vanished:
            self._raise("device vanished (injected)", "disconnected")
        self._connected = True
        self.connect_count += 1

    def _close_link(self) -> None:
        self._connected = False
        self._wake_waiters()

    async def _maybe_fail(self, what: str = "") -> None:
        if self._fail_left > 0 and self._fail_only in (None, what):
            self._fail_left -= 1
            if self._fail_delay > 0:
                await self._wait_until(self._clock() + self._fail_delay)
            self._raise(f"injected {self._fail_kind}", self._fail_kind)

    def _wake_waiters(self) -> None:
        for fut in self._waiters:
            if not fut.done():
                fut.set_result(None)
        self._waiters.clear()

    async def _wait_until(self, due: float) -> None:
        """Wait until ``clock() >= due`` (never early); raise as soon as the link drops."""
        while True:
            self._check_link()
            now = self._clock()
            if now >= due:
                return
            loop = asyncio.get_running_loop()
            woken: asyncio.Future[None] = loop.create_future()
            self._waiters.add(woken)
            sleeper = asyncio.ensure_future(self._sleep(due - now))
            try:
                await asyncio.wait((sleeper, woken), return_when=asyncio.FIRST_COMPLETED)
            finally:
                sleeper.cancel()
                self._waiters.discard(woken)
                if not woken.done():
                    woken.cancel()
