"""A Trigno data connection (EMG or AUX port) as a plain asyncio protocol.

No reader task: at ~150 chunks/s per port the stream machinery would cost more than the
data. :class:`DataPort` hands every chunk to the ``consume`` callback the driver configures
after its queries (bytes that arrive before that are kept, bounded), and reports EOF, a lost
connection or a failing consumer through ``on_failure``.
"""

from __future__ import annotations

import asyncio
import contextlib
import socket
from collections.abc import Callable
from typing import Any

from drivers.base import DeviceDisconnected, DeviceError, DeviceProtocolError

from .channel import connect_within

__all__ = ["DataPort", "open_data_port"]


class DataPort(asyncio.Protocol):
    """One data connection; bytes that arrive before :meth:`configure` are kept (at most
    :attr:`MAX_EARLY`) and fed to the consumer once it is set."""

    MAX_EARLY = 1 << 20

    def __init__(self, name: str, on_failure: Callable[[DeviceError], None]) -> None:
        self.name = name
        self.on_failure = on_failure
        self.consume: Callable[[bytes], None] | None = None
        self.transport: Any = None  # asyncio's or uvloop's TCP transport
        self._early = bytearray()

    def connection_made(self, transport: asyncio.BaseTransport) -> None:
        self.transport = transport

    def wake_at_least(self, nbytes: int) -> None:
        """Ask the kernel to report the socket readable only once ``nbytes`` are buffered
        (EOF and errors still wake at once): one wake per frame, not per TCP segment."""
        sock = self.transport.get_extra_info("socket") if self.transport else None
        if sock is not None and nbytes > 1 and hasattr(socket, "SO_RCVLOWAT"):
            with contextlib.suppress(OSError):
                sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVLOWAT, int(nbytes))

    def configure(self, consume: Callable[[bytes], None]) -> None:
        self.consume = consume
        if self._early:
            data, self._early = bytes(self._early), bytearray()
            self.data_received(data)

    def data_received(self, data: bytes) -> None:
        if self.consume is None:
            self._early += data
            if len(self._early) > self.MAX_EARLY:
                self.fail(f"{len(self._early)} bytes arrived before START")
            return
        try:
            self.consume(data)
        except Exception as exc:  # a bug must not vanish into the loop's handler
            self.fail(f"{type(exc).__name__}: {exc}", DeviceProtocolError)

    def eof_received(self) -> bool:
        self.fail("data connection closed by the server")
        return False

    def connection_lost(self, exc: Exception | None) -> None:
        if exc is not None:
            self.fail(f"data connection lost: {exc}")
        else:
            self.fail("data connection closed")

    def fail(self, message: str, error: type[DeviceError] = DeviceDisconnected) -> None:
        self.on_failure(error(self.name, message))
        if self.transport is not None:
            self.transport.abort()


async def open_data_port(host: str, port: int, timeout_s: float, name: str, what: str,
                         on_failure: Callable[[DeviceError], None]) -> DataPort:
    """Connect to a data port (``what``: "EMG data", "AUX data") within ``timeout_s``."""
    loop = asyncio.get_running_loop()
    _, proto = await connect_within(
        loop.create_connection(lambda: DataPort(name, on_failure), host, port),
        host, port, timeout_s, name, what)
    return proto
