"""The simulated CyberGlove's transport: a pseudo-terminal served from a thread of its own.

:class:`PtyThread` owns a pty (``os.openpty``, raw mode: Ctrl-C and NUL are data) and a
thread running a ``selectors`` loop on its master side, so the glove's timing does not depend
on the client's event loop. The glove is handed in as callbacks, each called in that thread:
``on_data`` with every chunk read, ``due_in`` for how long the loop may sleep (None: until
something arrives) and ``on_wake`` after every wake-up. :meth:`PtyThread.call` runs a
function in the thread, from any thread, and returns its result.

The slave descriptor stays open on this side, so clients can come and go; ``link`` (a path)
is kept a symlink to the current pty, also across :meth:`~PtyThread.unplug` /
:meth:`~PtyThread.replug`.
"""

from __future__ import annotations

import concurrent.futures
import contextlib
import logging
import os
import queue
import selectors
import threading
import tty
from collections.abc import Callable
from pathlib import Path
from typing import Any, TypeVar

from drivers.sim.serving import point_link

__all__ = ["PtyThread"]

T = TypeVar("T")


class PtyThread:
    """A pty and the thread that serves it (see the module docstring)."""

    def __init__(self, link: str | os.PathLike[str] | None, *,
                 on_data: Callable[[bytes], None], due_in: Callable[[], float | None],
                 on_wake: Callable[[], None], log: logging.Logger) -> None:
        self.link = None if link is None else Path(link)
        self.pty_path: str | None = None
        #: Bytes the pty could not take (nobody reading): dropped, as a full UART drops them.
        self.dropped_bytes = 0
        self._on_data = on_data
        self._due_in = due_in
        self._on_wake = on_wake
        self._log = log
        self._master: int | None = None
        self._slave: int | None = None
        self._sel: selectors.BaseSelector | None = None
        self._thread: threading.Thread | None = None
        self._calls: queue.SimpleQueue[tuple[Callable[[], Any],
                                             concurrent.futures.Future[Any]]] = \
            queue.SimpleQueue()
        self._wake_r, self._wake_w = -1, -1
        self._stopping = False

    @property
    def path(self) -> str:
        """The port path for clients: ``link`` if given, else the pty's slave path."""
        if self.link is not None:
            return str(self.link)
        if self.pty_path is None:
            raise RuntimeError("simulator not started")
        return self.pty_path

    @property
    def running(self) -> bool:
        return self._thread is not None

    def open(self) -> None:
        """Open the pty and the loop's selector (:meth:`serve` starts the thread)."""
        self._open_pty()
        self._wake_r, self._wake_w = os.pipe()
        os.set_blocking(self._wake_r, False)
        self._sel = selectors.DefaultSelector()
        self._sel.register(self._wake_r, selectors.EVENT_READ, "wake")
        assert self._master is not None
        self._sel.register(self._master, selectors.EVENT_READ, "master")

    def serve(self) -> None:
        self._thread = threading.Thread(target=self._run, name="glove-sim", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        """Stop the thread and close the pty (idempotent; nothing before :meth:`serve`)."""
        if self._thread is None:
            return
        self._stopping = True
        self._wake()
        self._thread.join(timeout=5.0)
        self._thread = None
        self._close_pty()
        for fd in (self._wake_r, self._wake_w):
            if fd >= 0:
                os.close(fd)
        self._wake_r = self._wake_w = -1
        if self._sel is not None:
            self._sel.close()
            self._sel = None

    def call(self, fn: Callable[[], T]) -> T:
        """``fn()`` run in the serving thread (at once when not serving, or from it)."""
        if self._thread is None or threading.current_thread() is self._thread:
            return fn()
        fut: concurrent.futures.Future[T] = concurrent.futures.Future()
        self._calls.put((fn, fut))
        self._wake()
        return fut.result(timeout=5.0)

    def send(self, data: bytes) -> None:
        """Write to the client; what the pty cannot take now is dropped and counted."""
        if self._master is None:
            return
        try:
            n = os.write(self._master, data)
        except BlockingIOError:
            n = 0
        except OSError:
            n = 0
        if n < len(data):
            self.dropped_bytes += len(data) - n

    def unplug(self) -> bool:
        """The port vanishes: close the pty (clients' reads fail), remove the link. False if
        it was gone already."""
        if self._master is None:
            return False
        if self._sel is not None:
            self._sel.unregister(self._master)
        self._close_pty()
        return True

    def replug(self) -> None:
        """A new pty appears (``link`` points at it)."""
        self._open_pty()
        if self._sel is not None:
            assert self._master is not None
            self._sel.register(self._master, selectors.EVENT_READ, "master")

    # -- the thread --------------------------------------------------------------------------

    def _wake(self) -> None:
        if self._wake_w >= 0:
            with contextlib.suppress(BlockingIOError, OSError):
                os.write(self._wake_w, b"x")

    def _run(self) -> None:
        assert self._sel is not None
        try:
            while not self._stopping:
                for key, _ in self._sel.select(self._due_in()):
                    if key.data == "wake":
                        self._run_calls()
                    elif key.data == "master":
                        self._read()
                self._on_wake()
        except Exception:  # keep a traceback in the log; the client sees a dead glove
            self._log.exception("glove simulator crashed")
        finally:
            self._run_calls()

    def _run_calls(self) -> None:
        try:
            while True:
                os.read(self._wake_r, 4096)
        except (BlockingIOError, OSError):
            pass
        while True:
            try:
                fn, fut = self._calls.get_nowait()
            except queue.Empty:
                return
            try:
                fut.set_result(fn())
            except BaseException as exc:
                fut.set_exception(exc)

    def _read(self) -> None:
        assert self._master is not None
        try:
            data = os.read(self._master, 4096)
        except (BlockingIOError, InterruptedError):
            return
        except OSError as exc:
            self._log.debug("glove simulator: read failed: %s", exc)
            return
        self._on_data(data)

    # -- the pty -----------------------------------------------------------------------------

    def _open_pty(self) -> None:
        master, slave = os.openpty()
        tty.setraw(slave)  # no echo, no line discipline: Ctrl-C and NUL are data
        os.set_blocking(master, False)
        self._master, self._slave = master, slave
        self.pty_path = os.ttyname(slave)
        if self.link is not None:
            point_link(self.link, self.pty_path)
        self._log.info("glove simulator on %s", self.path)

    def _close_pty(self) -> None:
        for fd in (self._master, self._slave):
            if fd is not None:
                with contextlib.suppress(OSError):
                    os.close(fd)
        self._master = self._slave = None
        if self.link is not None:
            self.link.unlink(missing_ok=True)
