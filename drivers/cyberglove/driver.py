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
   the monotonic time its bytes were read.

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
sending ``A 255 a0..a5`` (all six actuators at once) per step and ending with all off:

* ``"record_start"`` — one short palm buzz (150 ms at 200/255);
* ``"record_stop"`` — two short palm buzzes (80 ms on, 80 ms off, 80 ms on);
* ``"fault"`` — three long strong buzzes on every actuator (300 ms at 255, 150 ms apart).

A glove without CyberTouch (``?P`` byte 3 bit 1 clear) ignores buzz(). Feedback never
fails the stream: a lost reply is logged.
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

from drivers.base import DeviceError, GloveRecord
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

__all__ = ["BUZZ_PATTERNS", "CyberGlove", "CyberGloveRecord", "GloveStats", "probe"]

log = logging.getLogger(__name__)

_OFF = (0, 0, 0, 0, 0, 0)
_PALM = (0, 0, 0, 0, 0, 200)
_ALL = (255, 255, 255, 255, 255, 255)

#: Named CyberTouch patterns: steps of (amplitudes of the six actuators, seconds).
BUZZ_PATTERNS: dict[str, tuple[tuple[tuple[int, ...], float], ...]] = {
    "record_start": ((_PALM, 0.15),),
    "record_stop": ((_PALM, 0.08), (_OFF, 0.08), (_PALM, 0.08)),
    "fault": ((_ALL, 0.30), (_OFF, 0.15), (_ALL, 0.30), (_OFF, 0.15), (_ALL, 0.30)),
}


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


class CyberGlove:
    """A CyberGlove II (optionally CyberTouch) on ``port`` (implements ``GloveDriver``).

    ``n_sensors`` 18 or 22 must match the glove (None: take what it reports); ``rate_hz``
    sets the sample period (None: keep the glove's). ``calibration`` is a
    :class:`Calibration`, a JSON path, or None / "" for the shipped default. ``timestamps``
    and ``status_byte`` switch on the record timestamp (gap counting) and status byte.
    """

    def __init__(self, port: str, baud: int = 115200, *, n_sensors: int | None = 18,
                 rate_hz: float | None = 100.0,
                 calibration: Calibration | str | os.PathLike[str] | None = None,
                 timestamps: bool = False, status_byte: bool = False,
                 digital_filter: bool | None = None, stale_periods: float = 10.0,
                 reply_timeout_s: float = 0.5, drain_quiet_s: float = 0.05,
                 drain_timeout_s: float = 2.0, queue_size: int = 1000,
                 exclusive: bool = True, timestamp_hz: float = TIMESTAMP_HZ,
                 name: str = "glove") -> None:
        if n_sensors not in (None, 18, 22):
            raise ValueError(f"n_sensors must be 18, 22 or None, got {n_sensors!r}")
        if rate_hz is not None and not (math.isfinite(rate_hz) and rate_hz > 0):
            raise ValueError(f"rate_hz must be > 0, got {rate_hz!r}")
        if stale_periods <= 0 or reply_timeout_s <= 0 or queue_size < 1:
            raise ValueError("stale_periods, reply_timeout_s and queue_size must be > 0")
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
        await self._port.open()  # DeviceError("cannot open ...", kind="disconnected")
        try:
            await self._write(self._client.send(StopStream()))
            await self._drain()
            await self._configure()
            await self._start()
        except BaseException:
            await self.close()
            raise
        log.info("%s: %s streaming %d sensors at %.1f Hz (%s hand%s)", self.name, self.port,
                 self.n_sensors, 1.0 / self._period_s, self.info.get("hand") or "unknown",
                 ", CyberTouch" if self.cybertouch else "")

    async def close(self) -> None:
        """Stop the stream (best effort) and close the port. Never raises."""
        task, self._buzz_task = self._buzz_task, None
        if task is not None and not task.done():
            task.cancel()  # its `finally` switches the actuators off while the port is open
            await asyncio.wait({task}, timeout=0.3)
        self._streaming = self._accept = False
        if self._port.is_open:  # not vanished: leave the glove idle for the next client
            with contextlib.suppress(DeviceError):
                self._port.write_nowait(bytes([0x03]))
        await self._port.close()  # wakes readers
        self._fail_futures(DeviceError(self.name, "closed", kind="disconnected"))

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
                raise DeviceError(self.name, "not connected", kind="disconnected")
            remaining = self._last_record + self.stale_s - time.monotonic()
            if remaining <= 0:
                raise DeviceError(self.name, f"no record for {self.stale_s * 1e3:.0f} ms "
                                  f"({self.stale_periods:g} sample periods)", kind="stale")
            await self._port.wait(remaining)  # woken by every chunk read, a loss, close

    # -- CyberTouch ------------------------------------------------------------------------

    def buzz(self, pattern: str | Sequence[tuple[Sequence[int], float]]
             ) -> asyncio.Task[None] | None:
        """Play a vibration pattern (a :data:`BUZZ_PATTERNS` name or steps of (six
        amplitudes 0..255, seconds)) in the background; a new buzz replaces a running one.
        Returns the task (await it to wait for the end), or None when there is no
        CyberTouch or no connection."""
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
        if not (self.connected and self.cybertouch) or self._loop is None:
            log.debug("%s: buzz %r ignored (%s)", self.name, pattern,
                      "no CyberTouch" if self.connected else "not connected")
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

    async def _actuate(self, amps: Sequence[int]) -> None:
        if not self.connected:
            return
        try:
            ev = await self._transact(ActuateAll(tuple(amps)))  # type: ignore[arg-type]
        except DeviceError as exc:
            log.warning("%s: CyberTouch command failed: %s", self.name, exc)
            return
        if isinstance(ev, ErrorReply):
            log.warning("%s: CyberTouch command refused: %s", self.name, ev.meaning)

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
                                  f"Ctrl-C: not a CyberGlove, or the baud rate is wrong",
                                  kind="error")
            await asyncio.sleep(self.drain_quiet_s - quiet)
        self._client.reset()  # whatever was in flight is gone; count from here on
        self._futures.clear()
        self.stats = GloveStats()

    async def _configure(self) -> None:
        status = await self._query_byte("G")
        if status != 3:
            raise DeviceError(self.name, f"glove status {status} (3 = initialised and plugged "
                              f"in): the glove is not plugged into its interface",
                              kind="unplugged")
        total = await self._query_byte("S")
        sampled = await self._query_byte("N")
        n = self._want_n or sampled
        if n not in (18, 22) or n > total:
            want = f"glove.sensors = {self._want_n}" if self._want_n else "18 or 22"
            raise DeviceError(self.name, f"the glove has {total} sensors and samples "
                              f"{sampled}; {want} needed", kind="error")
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
        self._accept = True
        self._streaming = True
        self._last_record = time.monotonic()
        await self._write(self._client.send(StartStream()))

    # -- transactions ----------------------------------------------------------------------

    async def _transact(self, cmd: Command) -> Reply | ErrorReply | Record:
        assert self._loop is not None
        async with self._lock:
            self._check()
            fut: asyncio.Future[Any] = self._loop.create_future()
            self._futures.append(fut)
            await self._write(self._client.send(cmd))
            try:
                async with asyncio.timeout(self.reply_timeout_s):
                    return await fut
            except TimeoutError:
                if fut in self._futures:  # the reply never came: later replies must not
                    self._futures.remove(fut)  # be matched to this command
                    self._client.drop_pending()
                if not self._client.streaming:
                    self._count(self._client.flush())
                raise DeviceError(self.name, f"no reply to {cmd.encode()!r} within "
                                  f"{self.reply_timeout_s:g} s", kind="timeout") from None

    async def _query(self, letter: str) -> Reply | ErrorReply:
        ev = await self._transact(Query(letter))
        assert not isinstance(ev, Record)
        return ev

    async def _query_byte(self, letter: str) -> int:
        ev = await self._query(letter)
        if isinstance(ev, ErrorReply):
            raise DeviceError(self.name, f"?{letter} refused: {ev.meaning}",
                              kind="unplugged" if ev.code == "g" else "error")
        return ev.value[0]

    async def _query_optional(self, letter: str) -> bytes | None:
        ev = await self._query(letter)
        return None if isinstance(ev, ErrorReply) else ev.value

    async def _set(self, cmd: Command) -> None:
        ev = await self._transact(cmd)
        if isinstance(ev, ErrorReply):
            raise DeviceError(self.name, f"{cmd.encode()!r} refused: {ev.meaning}",
                              kind="unplugged" if ev.code == "g" else "error")

    # -- I/O -------------------------------------------------------------------------------

    def _check(self) -> None:
        if self._error is not None:
            raise self._error
        if self._port.fd is None:
            raise DeviceError(self.name, "not connected", kind="disconnected")

    async def _write(self, data: bytes) -> None:
        self._check()
        try:
            await self._port.write(data, self.reply_timeout_s)  # a loss raises self._error
        except TimeoutError:
            raise DeviceError(self.name, "the port does not take data", kind="timeout") from None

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
        self._last_record = now

    def _resolve(self, ev: Any) -> None:
        while self._futures:
            fut = self._futures.popleft()
            if not fut.done():
                fut.set_result(ev)
                return

    def _fault(self, message: str) -> None:
        if self._error is None:
            self._error = DeviceError(self.name, message, kind="unplugged")
            log.warning("%s: %s", self.name, message)

    def _lost(self, why: str) -> DeviceError:
        """The port vanished (it has stopped reading and wakes readers): fail every
        command waiting; the error is what the port raises from now on."""
        if self._error is None or self._error.kind != "disconnected":
            self._error = DeviceError(self.name, f"{self.port}: {why}", kind="disconnected")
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
