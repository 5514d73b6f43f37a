"""A serial port for asyncio that never blocks the event loop (shared by the serial drivers).

`SerialPort` only moves bytes; the protocol lives in the owner's sans-I/O codec. The
Dynamixel bus and the CyberGlove driver both sit on it.

Blocking
--------
* `open()` and `close()` do their blocking part in a worker thread: opening a USB serial
  device can take long on a busy hub (and runs the owner's `configure` hook, e.g. FTDI
  latency settings), and closing a tty can wait for unsent output to drain.
* Everything else runs on the loop and never blocks. The descriptor is non-blocking with
  VMIN=1, so a read with no data says EAGAIN and an empty read can only mean end of file
  (pyserial's `timeout=0` leaves VMIN=0, where "no data" and "hung up" both read as b"").
  Reads happen only when `loop.add_reader` says the port is readable. A write the port
  cannot take at once waits for `loop.add_writer`; writes never interleave, and a port
  that takes no byte for `timeout` seconds raises `TimeoutError`.

Reads
-----
Each chunk is passed to `on_data(data)` inside the reader callback, on the loop, in order,
as soon as it is read: the owner can timestamp and decode it with no hand-off. Then every
`wait()` in progress returns. The port keeps no copy (buffering is the codec's job). If
`on_data` raises, the exception is logged and reading goes on.

A vanished port
---------------
Unplugging shows up as a failed read (EIO, ENXIO, ...), end of file (a hung-up tty: the
device node is gone) or a failed write. The port then stops watching the descriptor and
calls `on_lost(why)` once. `why` is "read failed: <error>", "write failed: <error>" or
`eof_reason`. The port keeps the `DeviceDisconnected` that `on_lost` returns
(worded by the owner; by default "<name>: <path>: <why>") as `error`: the write that found
the loss and every later one raises it, and waiters wake. The descriptor stays open until
`close()`. A port that cannot be opened (no device node, locked by another process, bad
settings) raises `DeviceDisconnected(name, "cannot open <path>: <error>")`.

`open()` after `close()`, or after a loss, starts afresh. `close()` is idempotent. Neither
may run concurrently with the other: the owner does its opening and closing in one task.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import os
import termios
from collections.abc import Callable

import serial

from drivers.base import DeviceDisconnected, DeviceError

__all__ = ["SerialPort"]

log = logging.getLogger(__name__)

#: Bytes read per readable event: enough for a whole burst (a glove's backlog).
READ_CHUNK = 65536


def _resolve(fut: asyncio.Future[None]) -> None:
    if not fut.done():
        fut.set_result(None)


def _close_quietly(ser: serial.Serial) -> None:
    with contextlib.suppress(Exception):
        ser.close()


def _close_when_opened(opening: asyncio.Future[serial.Serial]) -> None:
    if not opening.cancelled() and opening.exception() is None:
        _close_quietly(opening.result())


class SerialPort:
    """One serial port (or pty) at `path`: 8N1, no flow control, raw, non-blocking.

    `name` is the device name in errors. `on_data(data)` receives every chunk read.
    `on_lost(why)` is called once when the port vanishes and returns the error to report.
    `configure(ser)` runs in the worker thread right after pyserial opens the port.
    `exclusive` takes an advisory lock, so two daemons cannot share the port.
    """

    def __init__(self, path: str, baud: int, *, name: str,
                 on_data: Callable[[bytes], None],
                 on_lost: Callable[[str], DeviceError] | None = None,
                 configure: Callable[[serial.Serial], None] | None = None,
                 exclusive: bool = True, eof_reason: str = "the port hung up") -> None:
        self.path = str(path)
        self.baud = int(baud)
        self.name = name
        self.exclusive = exclusive
        self.eof_reason = eof_reason
        self._on_data = on_data
        self._on_lost = on_lost or self._default_lost
        self._configure = configure
        #: Why the port vanished (None while it is fine); cleared by `open()`.
        self.error: DeviceError | None = None
        self.bytes_in = 0  # since this object was made (they survive reopening)
        self.bytes_out = 0
        self._serial: serial.Serial | None = None
        self._fd: int | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._waiters: set[asyncio.Future[None]] = set()
        self._write_waiter: asyncio.Future[None] | None = None
        self._write_lock = asyncio.Lock()

    @property
    def fd(self) -> int | None:
        """The open descriptor (still set after a loss, until `close()`)."""
        return self._fd

    @property
    def is_open(self) -> bool:
        """Open and not vanished."""
        return self._fd is not None and self.error is None

    # -- open / close ------------------------------------------------------------------------

    async def open(self) -> None:
        """Open (or re-open) the port and start reading."""
        await self.close()
        loop = asyncio.get_running_loop()
        opening = loop.run_in_executor(None, self._open_serial)
        try:
            ser = await asyncio.shield(opening)
        except asyncio.CancelledError:
            # The thread cannot be stopped: close what it opens, or the port stays locked.
            opening.add_done_callback(_close_when_opened)
            raise
        except (OSError, ValueError, termios.error) as exc:
            raise self._cannot_open(exc) from exc
        fd = ser.fileno()
        try:
            loop.add_reader(fd, self._on_readable)
        except (OSError, ValueError) as exc:  # a descriptor epoll cannot watch
            _close_quietly(ser)
            raise self._cannot_open(exc) from exc
        self._serial, self._fd, self._loop = ser, fd, loop
        self.error = None
        self._write_lock = asyncio.Lock()  # a fresh one: the last may belong to another loop

    def _cannot_open(self, exc: BaseException) -> DeviceError:
        return DeviceDisconnected(self.name, f"cannot open {self.path}: {exc}")

    def _open_serial(self) -> serial.Serial:
        """Worker thread: open and set up the port; closed again if any step fails."""
        ser = serial.Serial(self.path, self.baud, bytesize=serial.EIGHTBITS,
                            parity=serial.PARITY_NONE, stopbits=serial.STOPBITS_ONE,
                            timeout=0, write_timeout=0, xonxoff=False, rtscts=False,
                            dsrdtr=False, exclusive=self.exclusive)
        try:
            fd = ser.fileno()
            os.set_blocking(fd, False)
            if self._configure is not None:
                self._configure(ser)
            # Last, so that nothing the hook changes through pyserial resets VMIN to 0.
            attrs = termios.tcgetattr(fd)
            attrs[6][termios.VMIN] = 1
            attrs[6][termios.VTIME] = 0
            termios.tcsetattr(fd, termios.TCSANOW, attrs)
            termios.tcflush(fd, termios.TCIOFLUSH)  # nothing left over from before
        except BaseException:
            _close_quietly(ser)
            raise
        return ser

    async def close(self) -> None:
        """Stop reading, wake every waiter and close the port. Idempotent; never raises."""
        ser, fd, loop = self._serial, self._fd, self._loop
        self._serial = self._fd = None
        if fd is not None and loop is not None:
            self._unwatch(loop, fd)
        self._wake_all()
        if ser is None:
            return
        try:
            await asyncio.to_thread(_close_quietly, ser)
        except RuntimeError:  # the loop's executor is already shut down
            _close_quietly(ser)

    @staticmethod
    def _unwatch(loop: asyncio.AbstractEventLoop, fd: int) -> None:
        with contextlib.suppress(Exception):  # a closed loop, an fd already gone
            loop.remove_reader(fd)
        with contextlib.suppress(Exception):
            loop.remove_writer(fd)

    # -- receiving ---------------------------------------------------------------------------

    def _on_readable(self) -> None:
        fd = self._fd
        if fd is None or self.error is not None:
            return
        try:
            data = os.read(fd, READ_CHUNK)
        except (BlockingIOError, InterruptedError):
            return
        except OSError as exc:
            self._lose(f"read failed: {exc}")
            return
        if not data:  # VMIN=1: only end of file reads as nothing
            self._lose(self.eof_reason)
            return
        self.bytes_in += len(data)
        try:
            self._on_data(data)
        except Exception:  # a bug in the owner must not turn into a silent, deaf port
            log.exception("%s: handling %d received bytes failed", self.name, len(data))
        self._wake_all()

    async def wait(self, timeout: float | None = None) -> None:
        """Return once bytes have arrived (and `on_data` has seen them), the port is lost
        or closed, or `timeout` seconds have passed; at once if it is not open.

        Check your state and call this with no `await` in between: no wake-up is missed.
        """
        loop = self._loop
        if not self.is_open or loop is None:
            return
        fut: asyncio.Future[None] = loop.create_future()
        self._waiters.add(fut)
        timer = None if timeout is None else loop.call_later(timeout, _resolve, fut)
        try:
            await fut
        finally:
            self._waiters.discard(fut)
            if timer is not None:
                timer.cancel()

    def _wake_all(self) -> None:
        waiters, self._waiters = self._waiters, set()
        for fut in waiters:
            _resolve(fut)
        if self._write_waiter is not None:
            _resolve(self._write_waiter)

    # -- loss --------------------------------------------------------------------------------

    def _lose(self, why: str) -> None:
        fd, loop = self._fd, self._loop
        if self.error is not None or fd is None or loop is None:
            return
        self._unwatch(loop, fd)
        try:
            self.error = self._on_lost(why)
        except Exception:
            log.exception("%s: on_lost failed", self.name)
            self.error = self._default_lost(why)
        self._wake_all()

    def _default_lost(self, why: str) -> DeviceError:
        log.warning("%s: %s vanished (%s)", self.name, self.path, why)
        return DeviceDisconnected(self.name, f"{self.path}: {why}")

    def _live_fd(self) -> int:
        if self.error is not None:
            raise self.error
        if self._fd is None:
            raise DeviceDisconnected(self.name, f"{self.path} is not open")
        return self._fd

    # -- sending -----------------------------------------------------------------------------

    async def write(self, data: bytes, timeout: float) -> None:
        """Write all of `data`, after any write already in progress.

        Raises `TimeoutError` if the port takes no byte for `timeout` seconds, `error` if
        it vanishes, and `DeviceDisconnected` if it is (or gets) closed.
        """
        view = memoryview(data)
        async with self._write_lock:  # no await when uncontended
            while view:
                n = self._write_some(view)
                if n:
                    view = view[n:]
                else:
                    await self._writable(timeout)

    def write_nowait(self, data: bytes) -> int:
        """Write what the port takes now, never waiting; the number of bytes written.

        0 while a `write()` is in progress, so the two never interleave. Raises like
        `write()` when the port is lost or closed.
        """
        self._live_fd()
        if self._write_lock.locked():
            return 0
        return self._write_some(data)

    def _write_some(self, data: bytes | memoryview) -> int:
        fd = self._live_fd()
        try:
            n = os.write(fd, data)
        except (BlockingIOError, InterruptedError):
            return 0
        except OSError as exc:
            self._lose(f"write failed: {exc}")
            assert self.error is not None
            raise self.error from exc
        self.bytes_out += n
        return n

    async def _writable(self, timeout: float) -> None:
        fd, loop = self._fd, self._loop
        assert fd is not None and loop is not None  # `_write_some` just checked
        fut: asyncio.Future[None] = loop.create_future()
        self._write_waiter = fut
        loop.add_writer(fd, _resolve, fut)
        try:
            async with asyncio.timeout(timeout):
                await fut
        except TimeoutError:
            raise TimeoutError(f"{self.path} took no data for {timeout:g} s") from None
        finally:
            self._write_waiter = None
            if self._fd == fd and self.error is None:
                with contextlib.suppress(Exception):
                    loop.remove_writer(fd)
