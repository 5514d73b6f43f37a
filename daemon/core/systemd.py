"""systemd ``Type=notify`` support, written directly against the notify protocol.

The protocol is one datagram per message to the AF_UNIX socket named by ``$NOTIFY_SOCKET``
(a filesystem path, or a Linux abstract-namespace name when it starts with "@"); a message is
newline-separated ``KEY=VALUE`` assignments. Sending never blocks and never raises into the
control loop: the socket is non-blocking, and a failed send is logged at debug level once
(until a send succeeds again). With ``NOTIFY_SOCKET`` unset every call is a no-op, so the
daemon runs the same in a terminal.

The watchdog (``WatchdogSec=``) must prove that the *control loop* is alive, not merely the
process: `WatchdogGate` sends ``WATCHDOG=1`` only while the control tick's heartbeat is
fresh, so a stalled loop stops feeding systemd and gets restarted.
"""

from __future__ import annotations

import logging
import os
import socket
import time
from collections.abc import Callable, Mapping
from types import TracebackType

log = logging.getLogger(__name__)


def _address(value: str) -> str | None:
    if value.startswith("@"):
        return "\0" + value[1:]  # abstract namespace: a leading NUL byte, no file
    if value.startswith("/"):
        return value
    return None


def _watchdog_interval(env: Mapping[str, str]) -> float | None:
    usec = env.get("WATCHDOG_USEC")
    if not usec:
        return None
    pid = env.get("WATCHDOG_PID")
    try:
        if pid and int(pid) != os.getpid():
            return None  # the watchdog was meant for another process (e.g. our parent)
        timeout = int(usec)
    except ValueError:
        log.debug("ignoring malformed WATCHDOG_USEC=%r / WATCHDOG_PID=%r", usec, pid)
        return None
    if timeout <= 0:
        return None
    return timeout / 2e6  # ping at half the timeout, as sd_watchdog_enabled(3) advises


class Notifier:
    """Sends notifications to systemd; every method is a cheap no-op when not enabled."""

    enabled: bool
    watchdog_interval_s: float | None

    def __init__(self, env: Mapping[str, str] | None = None) -> None:
        env = os.environ if env is None else env
        self.watchdog_interval_s = _watchdog_interval(env)
        self._sock: socket.socket | None = None
        self._addr: str | None = None
        self._failing = False
        raw = env.get("NOTIFY_SOCKET", "")
        addr = _address(raw) if raw else None
        if raw and addr is None:
            log.warning("unsupported NOTIFY_SOCKET %r (expected a path or @name); "
                        "systemd notifications disabled", raw)
        if addr is not None:
            try:
                sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM | socket.SOCK_CLOEXEC)
                sock.setblocking(False)
            except OSError as e:
                log.warning("cannot create the systemd notify socket: %s", e)
            else:
                self._sock, self._addr = sock, addr
        self.enabled = self._sock is not None

    def send(self, message: str) -> bool:
        """Send one raw notify message; True if the datagram was sent."""
        if self._sock is None or self._addr is None:
            return False
        try:
            self._sock.sendto(message.encode(), self._addr)
        except OSError as e:
            # ENOENT/ECONNREFUSED (socket gone), EAGAIN (systemd busy): the daemon goes on.
            if not self._failing:
                log.debug("systemd notify to %r failed: %s (further failures not logged)",
                          self._addr.replace("\0", "@"), e)
            self._failing = True
            return False
        self._failing = False
        return True

    def ready(self, status: str | None = None) -> None:
        """Start-up (or a reload) is complete."""
        self.send("READY=1" if status is None else f"READY=1\nSTATUS={_one_line(status)}")

    def status(self, text: str) -> None:
        """A one-line status shown by ``systemctl status``."""
        self.send(f"STATUS={_one_line(text)}")

    def watchdog(self) -> None:
        """Feed the watchdog; prefer `WatchdogGate.maybe_ping` in the daemon."""
        self.send("WATCHDOG=1")

    def stopping(self) -> None:
        """Shutdown has begun."""
        self.send("STOPPING=1")

    def reloading(self) -> None:
        """A reload (SIGHUP) has begun; send `ready` when it is done."""
        # systemd >= 253 matches RELOADING=1 against the reload request by this timestamp,
        # which is CLOCK_MONOTONIC in microseconds (time.monotonic's clock on Linux).
        self.send(f"RELOADING=1\nMONOTONIC_USEC={time.monotonic_ns() // 1000}")

    def close(self) -> None:
        if self._sock is not None:
            self._sock.close()
        self._sock = None
        self.enabled = False

    def __enter__(self) -> Notifier:
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.close()


def _one_line(text: str) -> str:
    # A newline would start a new assignment inside the datagram.
    return " ".join(text.splitlines())


class WatchdogGate:
    """Pings the systemd watchdog only while the control loop's heartbeat is fresh.

    The control tick calls `beat`; a periodic task (or the tick itself) calls `maybe_ping`,
    which sends ``WATCHDOG=1`` when the last beat is younger than `max_age_s` and at most
    once per `interval_s` (default: the notifier's `watchdog_interval_s`). With no interval
    (no ``WatchdogSec=``) it never pings. A hung loop is detected after at most
    ``max_age_s + WatchdogSec``; keep `max_age_s` well under ``WatchdogSec``.
    """

    def __init__(self, notifier: Notifier, max_age_s: float, *,
                 interval_s: float | None = None,
                 clock: Callable[[], float] = time.monotonic) -> None:
        if max_age_s <= 0:
            raise ValueError("max_age_s must be positive")
        self.notifier = notifier
        self.max_age_s = max_age_s
        self.interval_s = notifier.watchdog_interval_s if interval_s is None else interval_s
        self._clock = clock
        self.last_beat: float | None = None
        self.last_ping: float | None = None

    def beat(self, now: float | None = None) -> None:
        """The control loop is alive (call once per control tick)."""
        self.last_beat = self._clock() if now is None else now

    def maybe_ping(self, now: float | None = None) -> bool:
        """Send ``WATCHDOG=1`` if the heartbeat is fresh and a ping is due; True if sent."""
        if self.interval_s is None or self.last_beat is None:
            return False
        now = self._clock() if now is None else now
        if now - self.last_beat >= self.max_age_s:
            return False
        if self.last_ping is not None and now - self.last_ping < self.interval_s:
            return False
        self.last_ping = now
        self.notifier.watchdog()
        return True
