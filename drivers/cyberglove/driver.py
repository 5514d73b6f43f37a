"""asyncio driver for a CyberGlove II / CyberTouch on a serial port (a ``GloveDriver``).

Transport
---------
A :class:`drivers.serial_port.SerialPort` (baud, 8-N-1, raw, no flow control, an exclusive
lock so two daemons cannot share a glove) does non-blocking I/O on the port's file
descriptor with ``loop.add_reader`` / ``loop.add_writer``. No reader thread: a record is
20–24 bytes at 100 Hz, so the event loop wakes once per record (or per burst), decodes it in
microseconds, and nothing blocks the loop or needs a hand-off between threads. Opening and
closing the port (which can take a while on USB/Bluetooth) run in a worker thread.

Connecting
----------
1. open the port; send Ctrl-C and drain until the line has been quiet for ``drain_quiet_s``
   (the glove may still be streaming from an earlier session, reference §B.10);
2. ``?G`` must be 3 (initialised and plugged in), ``?S``/``?N`` give the sensor count (set
   ``N`` if needed), ``?R`` the hand, ``?P`` the options (CyberTouch fitted or not);
3. set ``U`` (status byte), ``D`` (timestamp), optionally ``F`` (filter) and ``T`` (rate);
   every command's echo and NUL are checked;
4. ``S``: stream. Each record is calibrated (``angle = gain·raw + offset``) and queued with
   the monotonic time its bytes were read;
5. around 3 and 4, find out once how the CyberTouch can be driven ("CyberTouch feedback").

Failures are :class:`drivers.base.DeviceError` with ``kind``:
``"disconnected"`` (the port cannot be opened, vanished, or read/write failed),
``"stale"`` (no record for ``stale_periods`` sample periods), ``"unplugged"`` (the glove
reports it is not plugged into its interface: ``?G`` ≠ 3, an ``e g`` record or a status byte
without bit 0), ``"timeout"`` (a command got no reply), ``"error"`` (an error reply, a
sensor-count mismatch, a glove that will not stop streaming). ``connect()`` again after any
of them starts afresh (reconnection).

CyberTouch feedback
-------------------
:meth:`CyberGlove.buzz` plays a named pattern (:data:`BUZZ_PATTERNS`) in the background,
one ``A 255 a0..a5`` (all six actuators at once) per step, ending with all off:

* ``"record_start"`` — one short palm buzz (150 ms at 200/255);
* ``"record_stop"`` — two short palm buzzes (80 ms on, 80 ms off, 80 ms on);
* ``"fault"`` — three long strong buzzes on every actuator (300 ms at 255, 150 ms apart).

No document says whether the glove takes commands while it streams (the known clients
actuate polled, as VESS does, or stop the stream first, as CyberGlove.cpp does), and one
glove has been seen to ignore everything but Ctrl-C while streaming. So ``connect()`` finds
out once: with the glove idle it sends all-off (which also silences actuators an earlier
session left on) and times the answer; then, streaming, it sends all-off again.

* An answer within ``touch_probe_s``: :attr:`CyberGlove.feedback` is ``"in_stream"`` and
  commands go between records.
* None: ``"pause"``. Each command waits for a record, stops the stream (Ctrl-C), is sent
  (again until answered: it sets absolute amplitudes, so a repeat is harmless) and the
  stream is started again, by a deadline that keeps the gap between two records within
  :data:`PAUSE_SHARE` of ``target_stale_s`` (the daemon's ``safety.target_stale_s``). The
  vibration of a pattern step runs while the stream does. A pause shows as a gap in the
  records' times (the glove did not sample meanwhile: not counted as lost records);
  :attr:`GloveStats.pauses` and ``max_pause_gap_s`` count them.
* ``"none"``, with one log line saying why: no CyberTouch (``?P``), ``A`` refused or not
  answered, or a pause could not fit in the stale bound at this record rate (checked again
  at every buzz: ``target_stale_s`` may be lowered while running).

Feedback never fails the stream: a failed command is logged once per connection and counted
in :attr:`GloveStats.touch_failures`.
"""

from __future__ import annotations

import asyncio
import contextlib
import dataclasses
import logging
import math
import os
import time
from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from drivers.base import (
    DeviceDisconnected,
    DeviceError,
    DeviceRefused,
    DeviceStale,
    DeviceTimeout,
    DeviceUnplugged,
    GloveRecord,
)
from drivers.serial_port import SerialPort

from .calibration import Calibration, load_calibration
from .protocol import (
    CLOCK_HZ,
    TIMESTAMP_HZ,
    ActuateAll,
    Command,
    ErrorReply,
    Garbage,
    GloveClient,
    ParameterFlags,
    Query,
    Record,
    RecordLayout,
    Reply,
    SetByte,
    SetPeriod,
    StartStream,
    StopStream,
    decode_period,
    period_words,
    rate_hz,
)

__all__ = ["BUZZ_PATTERNS", "FEEDBACK_KINDS", "PAUSE_SHARE", "CyberGlove", "CyberGloveRecord",
           "GloveStats", "probe"]

log = logging.getLogger(__name__)

#: How the CyberTouch is driven on this glove (see "CyberTouch feedback" above).
FEEDBACK_KINDS = ("in_stream", "pause", "none")
#: The share of ``target_stale_s`` that the gap between two records around a stream pause
#: may take: the rest is margin for the host and the line.
PAUSE_SHARE = 0.5
_PAUSE_MARGIN_S = 0.005  # on top of the glove's record period, for the line and the host
_MIN_RETRY_S = 0.005  # the shortest wait before a command of a pause is sent again

_OFF = (0, 0, 0, 0, 0, 0)
_PALM = (0, 0, 0, 0, 0, 200)
_ALL = (255, 255, 255, 255, 255, 255)

#: Named CyberTouch patterns: steps of (amplitudes of the six actuators, seconds).
BUZZ_PATTERNS: dict[str, tuple[tuple[tuple[int, ...], float], ...]] = {
    "record_start": ((_PALM, 0.15),),
    "record_stop": ((_PALM, 0.08), (_OFF, 0.08), (_PALM, 0.08)),
    "fault": ((_ALL, 0.30), (_OFF, 0.15), (_ALL, 0.30), (_OFF, 0.15), (_ALL, 0.30)),
}


def _refusal(reply: ErrorReply) -> type[DeviceError]:
    """The error an error reply means: "g" is the glove unplugged from its instrument unit."""
    return DeviceUnplugged if reply.code == "g" else DeviceRefused


@dataclass(frozen=True)
class CyberGloveRecord(GloveRecord):
    """A glove record with what the CyberGlove adds: its timestamp ticks and status byte
    (None unless enabled)."""

    ticks: int | None = None
    status: int | None = None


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


class CyberGlove:
    """A CyberGlove II (optionally CyberTouch) on ``port`` (implements ``GloveDriver``).

    ``n_sensors`` 18 or 22 must match the glove (None: take what it reports); ``rate_hz``
    sets the sample period (None: keep the glove's). ``calibration`` is a
    :class:`Calibration`, a JSON path, or None / "" for the shipped default. ``timestamps``
    and ``status_byte`` switch on the record timestamp (gap counting) and status byte.
    ``target_stale_s`` is the age at which the daemon counts the glove's targets stale: a
    stream pause for CyberTouch feedback stays within :data:`PAUSE_SHARE` of it (it may be
    lowered while connected). ``touch_probe_s`` is how long an answer to a command sent
    while streaming is awaited at connect (default: 0.1 s or 3 record periods).
    """

    def __init__(self, port: str, baud: int = 115200, *, n_sensors: int | None = 18,
                 rate_hz: float | None = 100.0,
                 calibration: Calibration | str | os.PathLike[str] | None = None,
                 timestamps: bool = False, status_byte: bool = False,
                 digital_filter: bool | None = None, stale_periods: float = 10.0,
                 reply_timeout_s: float = 0.5, drain_quiet_s: float = 0.05,
                 drain_timeout_s: float = 2.0, queue_size: int = 1000,
                 exclusive: bool = True, timestamp_hz: float = TIMESTAMP_HZ,
                 target_stale_s: float = 0.25, touch_probe_s: float | None = None,
                 name: str = "glove") -> None:
        if n_sensors not in (None, 18, 22):
            raise ValueError(f"n_sensors must be 18, 22 or None, got {n_sensors!r}")
        if rate_hz is not None and not (math.isfinite(rate_hz) and rate_hz > 0):
            raise ValueError(f"rate_hz must be > 0, got {rate_hz!r}")
        if stale_periods <= 0 or reply_timeout_s <= 0 or queue_size < 1:
            raise ValueError("stale_periods, reply_timeout_s and queue_size must be > 0")
        if touch_probe_s is not None and not (math.isfinite(touch_probe_s)
                                              and touch_probe_s > 0):
            raise ValueError(f"touch_probe_s must be > 0 s, got {touch_probe_s!r}")
        self.target_stale_s = target_stale_s  # validated by the property
        self.port = str(port)
        self.baud = int(baud)
        self.name = name
        self._want_n = n_sensors
        self.n_sensors = n_sensors or 18
        self.rate_hz = rate_hz
        self._cal_spec = calibration
        if isinstance(calibration, Calibration):
            self.calibration = calibration.for_sensors(self.n_sensors)
        else:  # validate the file now, so a bad path fails at start-up, not at connect
            self.calibration = load_calibration(calibration, self.n_sensors)
        self.timestamps = bool(timestamps)
        self.status_byte = bool(status_byte)
        self.digital_filter = digital_filter
        self.stale_periods = float(stale_periods)
        self.reply_timeout_s = float(reply_timeout_s)
        self.drain_quiet_s = float(drain_quiet_s)
        self.drain_timeout_s = float(drain_timeout_s)
        self.exclusive = bool(exclusive)
        self.timestamp_hz = float(timestamp_hz)
        self.stats = GloveStats()
        #: What the glove reported at the last connect (see :func:`probe`).
        self.info: dict[str, Any] = {}
        self.cybertouch = False
        #: How the CyberTouch is driven (:data:`FEEDBACK_KINDS`), found at connect.
        self.feedback = "none"
        self.feedback_reason = "not connected"
        self.touch_probe_s = touch_probe_s
        self._touch_rtt = 0.0  # command round trip with the glove idle, measured at connect
        self._pausing = False  # the stream is stopped for a CyberTouch command
        self._resumed_at = -math.inf  # when the stream was last started again
        self._gap_from: float | None = None  # record time before the last pause
        self._touch_on = True  # actuators may be vibrating (unknown until the probe)
        self._touch_disabled: str | None = None  # why feedback was switched off meanwhile
        self._logged: set[str] = set()  # log-once keys for this driver's life
        self._logged_conn: set[str] = set()  # ... and for this connection
        self._queue: deque[CyberGloveRecord] = deque(maxlen=int(queue_size))
        self._loop: asyncio.AbstractEventLoop | None = None
        self._port = self._new_port()
        self._client = GloveClient()
        self._futures: deque[asyncio.Future[Any]] = deque()
        self._lock = asyncio.Lock()
        self._error: DeviceError | None = None
        self._streaming = False
        self._accept = False
        self._last_byte = 0.0
        self._last_record = 0.0
        self._last_ticks: int | None = None
        self._period_s = 1.0 / (rate_hz or 100.0)
        self._period_ticks = 0.0  # timestamp ticks per record
        self._buzz_task: asyncio.Task[None] | None = None

    # -- GloveDriver -----------------------------------------------------------------------

    @property
    def connected(self) -> bool:
        return self._streaming and self._error is None

    @property
    def stale_s(self) -> float:
        return self.stale_periods * self._period_s

    @property
    def queued(self) -> int:
        """Records received and not yet read."""
        return len(self._queue)

    @property
    def pausing(self) -> bool:
        """The stream is stopped for a CyberTouch command (for at most a pause's deadline)."""
        return self._pausing

    @property
    def target_stale_s(self) -> float:
        return self._target_stale_s

    @target_stale_s.setter
    def target_stale_s(self, value: float) -> None:
        if not (isinstance(value, int | float) and math.isfinite(value) and value > 0):
            raise ValueError(f"target_stale_s must be a positive number of seconds, "
                             f"got {value!r}")
        self._target_stale_s = float(value)

    async def connect(self) -> None:
        """Open the port, stop and drain any stream, check and configure the glove, start
        streaming. Raises DeviceError (and leaves the port closed) on failure."""
        await self.close()
        self._loop = asyncio.get_running_loop()
        self._lock = asyncio.Lock()
        self._error = None
        self.stats = GloveStats()
        self._queue.clear()
        self._client = GloveClient(RecordLayout(self.n_sensors))
        self._port = self._new_port()  # `port`, `baud`, ... may have changed since
        await self._port.open()  # DeviceDisconnected("cannot open ...")
        self._logged_conn.clear()
        try:
            await self._write(self._client.send(StopStream()))
            await self._drain()
            await self._configure()
            await self._probe_touch_idle()
            await self._start()
            await self._probe_touch_streaming()
        except BaseException:
            await self.close()
            raise
        self.info.update(feedback=self.feedback, feedback_reason=self.feedback_reason,
                         touch_rtt_ms=round(self._touch_rtt * 1e3, 3))
        touch = {"in_stream": ", CyberTouch (commands while streaming)",
                 "pause": ", CyberTouch (the stream pauses for each command)"}
        log.info("%s: %s streaming %d sensors at %.1f Hz (%s hand%s)", self.name, self.port,
                 self.n_sensors, 1.0 / self._period_s, self.info.get("hand") or "unknown",
                 touch.get(self.feedback, ""))

    async def close(self) -> None:
        """Stop the stream (best effort) and close the port. Never raises."""
        task, self._buzz_task = self._buzz_task, None
        if task is not None and not task.done():
            task.cancel()  # its `finally` switches the actuators off while the port is open
            await asyncio.wait({task}, timeout=0.3)
        self._streaming = self._accept = self._pausing = False
        if self._port.is_open:  # not vanished: leave the glove idle for the next client
            with contextlib.suppress(DeviceError):
                self._port.write_nowait(bytes([0x03]))
        await self._port.close()  # wakes readers
        self._fail_futures(DeviceDisconnected(self.name, "closed"))

    def _new_port(self) -> SerialPort:
        return SerialPort(self.port, self.baud, name=self.name, on_data=self._on_data,
                          on_lost=self._lost, exclusive=self.exclusive,
                          eof_reason="the port closed")

    async def read(self) -> CyberGloveRecord:
        """The next calibrated record (waits for it; DeviceError when stale or lost)."""
        while True:
            if self._queue:
                return self._queue.popleft()
            if self._error is not None:
                raise self._error
            if not self._streaming:
                raise DeviceDisconnected(self.name, "not connected")
            if self._pausing:  # our own pause, bounded by its deadline: not a stale glove
                await self._port.wait(self.stale_s)
                continue
            since = max(self._last_record, self._resumed_at)
            remaining = since + self.stale_s - time.monotonic()
            if remaining <= 0:
                raise DeviceStale(self.name, f"no record for {self.stale_s * 1e3:.0f} ms "
                                  f"({self.stale_periods:g} sample periods)")
            await self._port.wait(remaining)  # woken by every chunk read, a loss, close

    # -- CyberTouch ------------------------------------------------------------------------

    def buzz(self, pattern: str | Sequence[tuple[Sequence[int], float]]
             ) -> asyncio.Task[None] | None:
        """Play a vibration pattern (a :data:`BUZZ_PATTERNS` name or steps of (six
        amplitudes 0..255, seconds)) in the background; a new buzz replaces a running one.
        Returns the task (await it to wait for the end), or None when there is no usable
        CyberTouch (:attr:`feedback` ``"none"``, or a pause would not fit) or no
        connection."""
        if isinstance(pattern, str):
            if pattern not in BUZZ_PATTERNS:
                raise ValueError(f"unknown buzz pattern {pattern!r}; known: "
                                 f"{sorted(BUZZ_PATTERNS)}")
            steps = BUZZ_PATTERNS[pattern]
        else:
            steps = tuple((tuple(int(a) for a in amps), float(s)) for amps, s in pattern)
            for amps, s in steps:
                ActuateAll(amps)  # type: ignore[arg-type]  # validates
                if not (math.isfinite(s) and s >= 0):
                    raise ValueError(f"buzz step durations must be >= 0 s, got {s}")
        why = self._touch_unusable()
        if why is not None or self._loop is None:
            log.debug("%s: buzz %r ignored (%s)", self.name, pattern, why)
            return None
        if self._buzz_task is not None:
            self._buzz_task.cancel()
        self._buzz_task = self._loop.create_task(self._play(steps), name=f"{self.name}.buzz")
        return self._buzz_task

    async def _play(self, steps: Sequence[tuple[Sequence[int], float]]) -> None:
        try:
            for amps, seconds in steps:
                await self._actuate(amps)
                await asyncio.sleep(seconds)
        finally:
            await self._actuate(_OFF)

    def _touch_unusable(self) -> str | None:
        """Why a buzz cannot start now (None: it can)."""
        if not self.connected:
            return "not connected"
        if self.feedback == "none":
            return self.feedback_reason
        if self._touch_disabled is not None:
            return self._touch_disabled
        if self.feedback == "pause" and not self._pause_fits():
            return "a stream pause would not fit in the stale bound"
        return None

    async def _actuate(self, amps: Sequence[int]) -> None:
        if not self.connected or self.feedback == "none":
            return
        on = any(amps)
        if on and self._touch_unusable() is not None:
            return
        if not on and not self._touch_on:
            return  # known to be off already: spare the glove (and a pause)
        # A vibration must not be left running: the all-off still goes out after feedback
        # was switched off mid-pattern (one more pause, bounded like every other).
        cmd = ActuateAll(tuple(amps))  # type: ignore[arg-type]
        self._touch_on = self._touch_on or on  # if the answer is lost, it may be on
        try:
            ev = await (self._actuate_paused(cmd) if self.feedback == "pause"
                        else self._transact(cmd))
        except DeviceError as exc:
            self._touch_failed(str(exc))
            return
        if isinstance(ev, ErrorReply):
            self._touch_failed(f"refused: {ev.meaning}")
        elif ev is None:
            self._touch_failed("no reply before the stream had to start again")
        else:
            self._touch_on = on
            self.stats.touch_commands += 1

    def _touch_failed(self, why: str) -> None:
        self.stats.touch_failures += 1
        self._log_once("touch-failed", logging.WARNING, f"CyberTouch command failed: {why} "
                       f"(later failures on this connection are only counted)", conn=True)

    def _pause_gap_s(self) -> float:
        """The longest gap between two records that a pause is expected to leave: the
        command's round trip, and up to two record periods (the glove may restart its
        sample clock on ``S``, or wait for its next sample)."""
        return 2 * self._period_s + self._touch_rtt + _PAUSE_MARGIN_S

    def _pause_fits(self) -> bool:
        budget = PAUSE_SHARE * self.target_stale_s
        need = self._pause_gap_s()
        if need <= budget:
            return True
        self._log_once("pause-budget", logging.WARNING,
                       f"CyberTouch feedback unavailable: this glove takes commands only "
                       f"with the stream stopped, and a pause would leave the targets without "
                       f"a glove record for up to {need * 1e3:.0f} ms at {1 / self._period_s:g} "
                       f"records/s; {PAUSE_SHARE:g} of safety.target_stale_s is "
                       f"{budget * 1e3:.0f} ms")
        return False

    async def _actuate_paused(self, cmd: ActuateAll) -> Reply | ErrorReply | None:
        """Stop the stream, send ``cmd`` (again until answered), start the stream again
        before the deadline. None: no answer in time (the command may still have worked)."""
        assert self._loop is not None
        budget = PAUSE_SHARE * self.target_stale_s
        async with self._lock:
            self._check()
            await self._next_record(2 * self._period_s)  # the pause starts a record interval
            resume_by = time.monotonic() + budget - self._period_s - _PAUSE_MARGIN_S
            retry_s = max(4 * self._touch_rtt, _MIN_RETRY_S)
            waiting: list[asyncio.Future[Any]] = []
            self._pausing = True
            try:
                await self._write(self._client.send(StopStream()))
                while True:
                    fut: asyncio.Future[Any] = self._loop.create_future()
                    self._futures.append(fut)
                    waiting.append(fut)
                    await self._write(self._client.send(cmd))
                    left = resume_by - time.monotonic()
                    done, _ = await asyncio.wait(waiting, timeout=max(0.0, min(retry_s, left)))
                    if done:
                        ev = done.pop().result()  # a lost port raises its DeviceError
                        assert isinstance(ev, Reply | ErrorReply)
                        return ev
                    if time.monotonic() >= resume_by:
                        return None
            finally:
                for f in waiting:  # replies that may never come must not match later ones
                    if not f.done():
                        f.cancel()
                        if f in self._futures:
                            self._futures.remove(f)
                            self._client.drop_pending()
                await self._resume()

    async def _next_record(self, timeout: float) -> None:
        """Wait until a record arrives (at most ``timeout``)."""
        n0 = self.stats.records
        end = time.monotonic() + timeout
        while self.stats.records == n0:
            left = end - time.monotonic()
            if left <= 0:
                return
            await self._port.wait(left)
            self._check()

    async def _resume(self) -> None:
        """Start the stream again after a pause (never raises: a lost port is latched)."""
        self._gap_from = self._last_record
        self._last_ticks = None  # the glove did not sample during the pause: not lost records
        try:
            await self._write(self._client.send(StartStream()))
        except DeviceError:
            pass
        finally:
            self._resumed_at = time.monotonic()
            self._pausing = False
            self.stats.pauses += 1

    async def _probe_touch_idle(self) -> None:
        """All actuators off with the glove idle: does it take CyberTouch commands at all,
        and how long is the round trip?"""
        self.feedback, self.feedback_reason, self._touch_rtt = "none", "", 0.0
        self._touch_disabled = None
        self._touch_on = False
        if not self.cybertouch:
            self._no_feedback("no-touch", logging.INFO,
                              "the glove reports no CyberTouch actuators (?P)")
            return
        rtts = []
        for _ in range(2):  # the shorter of two round trips: one may meet a busy host
            t0 = time.monotonic()
            try:
                ev = await self._transact(ActuateAll(_OFF))
            except DeviceError as exc:
                if exc.kind != "timeout":
                    raise
                self._no_feedback("touch-silent", logging.WARNING, f"no reply to a "
                                  f"CyberTouch command with the glove idle ({exc})")
                return
            if isinstance(ev, ErrorReply):
                self._no_feedback("touch-refused", logging.WARNING,
                                  f"the glove refuses CyberTouch commands ({ev.meaning})")
                return
            rtts.append(time.monotonic() - t0)
            self.stats.touch_commands += 1
        self._touch_rtt = min(rtts)
        self.feedback = "pause"  # until it shows that it takes commands while streaming

    async def _probe_touch_streaming(self) -> None:
        """All actuators off again, streaming: an answer means commands need no pause."""
        if self.feedback == "none":
            return
        timeout = self.touch_probe_s or max(0.1, 3 * self._period_s)
        try:
            ev = await self._transact(ActuateAll(_OFF), timeout=timeout)
        except DeviceError as exc:
            if exc.kind != "timeout":
                raise
            ev = None
        if isinstance(ev, Reply):
            self.feedback = "in_stream"
            self.stats.touch_commands += 1
        else:  # ignored (or refused) while streaming: pause the stream for each command
            self.feedback = "pause"
            if not self._pause_fits():  # (logged once)
                self.feedback = "none"
                self.feedback_reason = "a stream pause would not fit in the stale bound"

    def _no_feedback(self, key: str, level: int, reason: str) -> None:
        self.feedback, self.feedback_reason = "none", reason
        self._log_once(key, level, f"CyberTouch feedback unavailable: {reason}")

    def _log_once(self, key: str, level: int, message: str, *, conn: bool = False) -> None:
        """Log ``message`` the first time ``key`` comes up (per connection if ``conn``)."""
        seen = self._logged_conn if conn else self._logged
        if key not in seen:
            seen.add(key)
            log.log(level, "%s: %s", self.name, message)

    # -- connection steps ------------------------------------------------------------------

    async def _drain(self) -> None:
        """Wait until the line is quiet after the stop (records in flight are dropped)."""
        start = self._last_byte = time.monotonic()
        while True:
            self._check()
            now = time.monotonic()
            quiet = now - self._last_byte
            if quiet >= self.drain_quiet_s:
                break
            if now - start > self.drain_timeout_s:
                raise DeviceError(self.name, f"still sending {self.drain_timeout_s:g} s after "
                                  f"Ctrl-C: not a CyberGlove, or the baud rate is wrong")
            await asyncio.sleep(self.drain_quiet_s - quiet)
        self._client.reset()  # whatever was in flight is gone; count from here on
        self._futures.clear()
        self.stats = GloveStats()

    async def _configure(self) -> None:
        status = await self._query_byte("G")
        if status != 3:
            raise DeviceUnplugged(self.name, f"glove status {status} (3 = initialised and plugged "
                              f"in): the glove is not plugged into its interface")
        total = await self._query_byte("S")
        sampled = await self._query_byte("N")
        n = self._want_n or sampled
        if n not in (18, 22) or n > total:
            want = f"glove.sensors = {self._want_n}" if self._want_n else "18 or 22"
            raise DeviceError(self.name, f"the glove has {total} sensors and samples "
                              f"{sampled}; {want} needed")
        if sampled != n:
            await self._set(SetByte("N", n))
        hand = await self._query_optional("R")
        await self._set(SetByte.flag("U", self.status_byte))
        await self._set(SetByte.flag("D", self.timestamps))
        if self.digital_filter is not None:
            await self._set(SetByte.flag("F", self.digital_filter))
        if self.rate_hz is not None:
            await self._set(SetPeriod.for_rate(self.rate_hz))
        flags_v = await self._query_optional("P")  # after the sets: it shows them
        flags = ParameterFlags.decode(flags_v) if flags_v is not None else None
        self.cybertouch = bool(flags and flags.cybertouch)
        words = await self._query_optional("T")
        w1, w2 = (decode_period(words) if words is not None
                  else period_words(self.rate_hz or 100.0))
        period_hz = rate_hz(w1, w2)
        self._period_s = 1.0 / period_hz if math.isfinite(period_hz) else 1.0 / 150.0
        self._period_ticks = w1 * w2 * self.timestamp_hz / CLOCK_HZ
        self.n_sensors = n
        if isinstance(self._cal_spec, Calibration):
            self.calibration = self._cal_spec.for_sensors(n)
        elif self.calibration.n_sensors != n:
            self.calibration = load_calibration(self._cal_spec, n)
        self._client.layout = RecordLayout(n, self.timestamps, self.status_byte)
        self.info = {
            "port": self.port, "baud": self.baud, "sensors": total, "sampled": n,
            "hand": None if hand is None else ("right" if hand[0] else "left"),
            "status": status, "status_ok": status == 3, "cybertouch": self.cybertouch,
            "period_words": [w1, w2], "rate_hz_set": period_hz,
            "flags": dataclasses.asdict(flags) if flags is not None else None,
        }

    async def _start(self) -> None:
        self._queue.clear()
        self._last_ticks = None
        self._gap_from = None
        self._resumed_at = -math.inf
        self._accept = True
        self._streaming = True
        self._last_record = time.monotonic()
        await self._write(self._client.send(StartStream()))

    # -- transactions ----------------------------------------------------------------------

    async def _transact(self, cmd: Command, timeout: float | None = None
                        ) -> Reply | ErrorReply | Record:
        assert self._loop is not None
        timeout = self.reply_timeout_s if timeout is None else timeout
        async with self._lock:
            self._check()
            fut: asyncio.Future[Any] = self._loop.create_future()
            self._futures.append(fut)
            await self._write(self._client.send(cmd))
            try:
                async with asyncio.timeout(timeout):
                    return await fut
            except TimeoutError:
                if fut in self._futures:  # the reply never came: later replies must not
                    self._futures.remove(fut)  # be matched to this command
                    self._client.drop_pending()
                if not self._client.streaming:
                    self._count(self._client.flush())
                raise DeviceTimeout(self.name, f"no reply to {cmd.encode()!r} within "
                                  f"{timeout:g} s") from None

    async def _query(self, letter: str) -> Reply | ErrorReply:
        ev = await self._transact(Query(letter))
        assert not isinstance(ev, Record)
        return ev

    async def _query_byte(self, letter: str) -> int:
        ev = await self._query(letter)
        if isinstance(ev, ErrorReply):
            raise _refusal(ev)(self.name, f"?{letter} refused: {ev.meaning}")
        return ev.value[0]

    async def _query_optional(self, letter: str) -> bytes | None:
        ev = await self._query(letter)
        return None if isinstance(ev, ErrorReply) else ev.value

    async def _set(self, cmd: Command) -> None:
        ev = await self._transact(cmd)
        if isinstance(ev, ErrorReply):
            raise _refusal(ev)(self.name, f"{cmd.encode()!r} refused: {ev.meaning}")

    # -- I/O -------------------------------------------------------------------------------

    def _check(self) -> None:
        if self._error is not None:
            raise self._error
        if self._port.fd is None:
            raise DeviceDisconnected(self.name, "not connected")

    async def _write(self, data: bytes) -> None:
        self._check()
        try:
            await self._port.write(data, self.reply_timeout_s)  # a loss raises self._error
        except TimeoutError:
            raise DeviceTimeout(self.name, "the port does not take data") from None

    def _on_data(self, data: bytes) -> None:
        """Called by the port for every chunk read (it logs a decoding bug and goes on)."""
        now = self._last_byte = time.monotonic()
        for ev in self._client.receive(data):
            self._dispatch(ev, now)

    def _dispatch(self, ev: Any, now: float) -> None:
        if isinstance(ev, Record):
            if ev.solicited:
                self._resolve(ev)
            elif self._accept:
                self._on_record(ev, now)
        elif isinstance(ev, Reply):
            self._resolve(ev)
        elif isinstance(ev, ErrorReply):
            if ev.solicited:
                self._resolve(ev)
            elif self._accept:
                self.stats.record_errors += 1
                if ev.code == "g":
                    self._fault("the glove reports it is unplugged from its interface (e g)")
                else:
                    log.warning("%s: glove error: %s", self.name, ev.meaning)
        elif isinstance(ev, Garbage):
            self._count([ev])
        # a StopEcho (a glove answering Ctrl-C) needs nothing

    def _count(self, events: Sequence[Any]) -> None:
        for ev in events:
            if isinstance(ev, Garbage):
                self.stats.garbage_bytes += len(ev.data)
                log.debug("%s: skipped %d bytes resynchronising", self.name, len(ev.data))

    def _on_record(self, rec: Record, now: float) -> None:
        if rec.error is not None:
            self.stats.record_errors += 1
            if rec.error == "g":
                self._fault("the glove reports it is unplugged from its interface (e g)")
                return
            log.warning("%s: record with error: %s", self.name,
                        ErrorReply(rec.error).meaning)
        if rec.status is not None and not rec.status & 1:
            self._fault("status byte: glove not plugged in")
            return
        if rec.timestamp is not None:
            if self._last_ticks is not None and self._period_ticks > 0:
                k = round(((rec.timestamp - self._last_ticks) % (1 << 32))
                          / self._period_ticks)
                if k > 1:
                    self.stats.gaps += 1
                    self.stats.lost += k - 1
            self._last_ticks = rec.timestamp
        raw = np.frombuffer(rec.values, dtype=np.uint8).copy()
        if raw.size != self.calibration.n_sensors:
            return
        if len(self._queue) == self._queue.maxlen:
            self.stats.overruns += 1
        self._queue.append(CyberGloveRecord(t=now, angles=self.calibration.apply(raw),
                                            raw=raw, ticks=rec.timestamp, status=rec.status))
        self.stats.records += 1
        if self._gap_from is not None and not self._pausing:  # the first after a pause
            gap = now - self._gap_from
            self._gap_from = None
            self.stats.max_pause_gap_s = max(self.stats.max_pause_gap_s, gap)
            if gap > self.target_stale_s and self._touch_disabled is None:
                self._touch_disabled = "a stream pause took too long"
                self._log_once("pause-too-long", logging.WARNING,
                               f"CyberTouch feedback unavailable: a stream pause left the "
                               f"targets without a glove record for {gap * 1e3:.0f} ms, more "
                               f"than safety.target_stale_s ({self.target_stale_s * 1e3:.0f} "
                               f"ms); no more pauses on this connection", conn=True)
        self._last_record = now

    def _resolve(self, ev: Any) -> None:
        while self._futures:
            fut = self._futures.popleft()
            if not fut.done():
                fut.set_result(ev)
                return

    def _fault(self, message: str) -> None:
        if self._error is None:
            self._error = DeviceUnplugged(self.name, message)
            log.warning("%s: %s", self.name, message)

    def _lost(self, why: str) -> DeviceError:
        """The port vanished (it has stopped reading and wakes readers): fail every
        command waiting; the error is what the port raises from now on."""
        if self._error is None or self._error.kind != "disconnected":
            self._error = DeviceDisconnected(self.name, f"{self.port}: {why}")
            log.warning("%s: %s", self.name, self._error)
        self._fail_futures(self._error)
        return self._error

    def _fail_futures(self, exc: DeviceError) -> None:
        while self._futures:
            fut = self._futures.popleft()
            if not fut.done():
                fut.set_exception(exc)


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
