"""The shared non-blocking serial port, on real ptys (os.openpty): the test holds the master
side (the "device"), the port opens the slave path as a driver would.

Assertions are on bytes, calls and states, never on how long something took.
"""

from __future__ import annotations

import asyncio
import contextlib
import errno
import logging
import os
import termios
import threading
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import pytest

from drivers import serial_port
from drivers.base import DeviceDisconnected, DeviceError
from drivers.serial_port import SerialPort

LIMIT = 5.0  # seconds: only a bound against hanging, never a measurement


class Pty:
    """A pty whose master side the test reads and writes; `vanish()` pulls the plug."""

    def __init__(self) -> None:
        self.master, slave = os.openpty()
        self.path = os.ttyname(slave)
        os.close(slave)  # only the port under test has the slave open
        os.set_blocking(self.master, False)

    def send(self, data: bytes) -> None:
        assert os.write(self.master, data) == len(data)

    async def receive(self, n: int) -> bytes:
        """`n` bytes from the master side, read on the loop as they come."""
        loop = asyncio.get_running_loop()
        got = bytearray()
        ready = asyncio.Event()
        loop.add_reader(self.master, ready.set)
        try:
            async with asyncio.timeout(LIMIT):
                while len(got) < n:
                    await ready.wait()
                    ready.clear()
                    with contextlib.suppress(BlockingIOError):
                        got += os.read(self.master, n - len(got))
        finally:
            loop.remove_reader(self.master)
        return bytes(got)

    def vanish(self) -> None:
        if self.master >= 0:
            os.close(self.master)
            self.master = -1


class Port:
    """A SerialPort on `path` that records what it delivers and reports."""

    def __init__(self, path: str, **kw: Any) -> None:
        self.chunks: list[bytes] = []
        self.lost: list[str] = []
        kw.setdefault("on_lost", self._lost)
        self.port = SerialPort(path, 115200, name="dev", on_data=self.chunks.append, **kw)

    def _lost(self, why: str) -> DeviceError:
        self.lost.append(why)
        return DeviceDisconnected("dev", f"gone: {why}")

    @property
    def received(self) -> bytes:
        return b"".join(self.chunks)

    async def receive(self, n: int) -> bytes:
        async with asyncio.timeout(LIMIT):
            while len(self.received) < n:
                await self.port.wait()
        return self.received


@pytest.fixture
def pty() -> Iterator[Pty]:
    p = Pty()
    yield p
    p.vanish()


@pytest.fixture
async def dev(pty: Pty) -> Any:
    d = Port(pty.path)
    await d.port.open()
    yield d
    await d.port.close()


@pytest.fixture
async def calls(monkeypatch: pytest.MonkeyPatch) -> dict[str, list[int]]:
    """The descriptors the running loop is asked to watch (the real methods still run)."""
    loop = asyncio.get_running_loop()
    seen: dict[str, list[int]] = {"add_reader": [], "add_writer": []}

    def spy(name: str) -> Callable[..., Any]:
        real = getattr(loop, name)

        def wrapper(fd: int, *args: Any) -> Any:
            seen[name].append(fd)
            return real(fd, *args)
        return wrapper

    for name in seen:
        monkeypatch.setattr(loop, name, spy(name))
    return seen


async def ticking(stop: asyncio.Event) -> int:
    """Loop iterations until `stop`: proof that the loop was free meanwhile."""
    n = 0
    while not stop.is_set():
        n += 1
        await asyncio.sleep(0)
    return n


# --------------------------------------------------------------------------- reading


async def test_bytes_arrive_through_the_reader_in_order(pty: Pty,
                                                        calls: dict[str, list[int]]) -> None:
    d = Port(pty.path)
    await d.port.open()
    try:
        assert calls["add_reader"] == [d.port.fd]
        data = bytes(range(256)) * 8  # every byte value: raw mode, nothing translated
        for i in range(0, len(data), 300):
            pty.send(data[i:i + 300])
            await asyncio.sleep(0)
        assert await d.receive(len(data)) == data
        assert d.port.bytes_in == len(data) and d.lost == []
    finally:
        await d.port.close()


async def test_wait_returns_after_on_data_has_seen_the_bytes(pty: Pty, dev: Port) -> None:
    waiter = asyncio.create_task(dev.port.wait())
    await asyncio.sleep(0)
    assert not waiter.done()
    pty.send(b"hello")
    await asyncio.wait_for(waiter, LIMIT)
    assert dev.received == b"hello"
    await dev.port.wait(0.01)  # nothing more comes: the timeout ends the wait
    assert dev.received == b"hello"


async def test_no_data_reads_as_eagain_not_as_end_of_file(dev: Port) -> None:
    # pyserial's timeout=0 leaves VMIN=0, where an empty read looks like a hang-up.
    assert dev.port.fd is not None
    assert termios.tcgetattr(dev.port.fd)[6][termios.VMIN] == 1
    with pytest.raises(BlockingIOError):
        os.read(dev.port.fd, 1)
    dev.port._on_readable()  # a spurious readiness: no data, no loss
    assert dev.port.is_open and dev.lost == []


async def test_a_bug_in_on_data_is_logged_and_reading_goes_on(
        pty: Pty, caplog: pytest.LogCaptureFixture) -> None:
    got: list[bytes] = []

    def on_data(data: bytes) -> None:
        got.append(data)
        if len(got) == 1:
            raise RuntimeError("decoder bug")

    port = SerialPort(pty.path, 115200, name="dev", on_data=on_data)
    await port.open()
    try:
        with caplog.at_level(logging.ERROR, logger=serial_port.__name__):
            pty.send(b"a")
            async with asyncio.timeout(LIMIT):
                while not got:
                    await port.wait()
            pty.send(b"b")
            async with asyncio.timeout(LIMIT):
                while len(got) < 2:
                    await port.wait()
        assert b"".join(got) == b"ab" and port.is_open
        assert "decoder bug" in caplog.text
    finally:
        await port.close()


# --------------------------------------------------------------------------- writing


async def test_a_write_that_would_block_waits_on_the_loop(pty: Pty, dev: Port,
                                                          calls: dict[str, list[int]]) -> None:
    big = bytes(range(256)) * 1024  # far more than a pty buffers
    first = asyncio.create_task(dev.port.write(big, LIMIT))
    second = asyncio.create_task(dev.port.write(b"after", LIMIT))
    stop = asyncio.Event()
    ticker = asyncio.create_task(ticking(stop))
    for _ in range(20):
        await asyncio.sleep(0)
    # Nobody reads the master: the write is parked on add_writer, the loop runs on.
    assert not first.done() and not second.done()
    assert calls["add_writer"] and set(calls["add_writer"]) == {dev.port.fd}
    assert 0 < dev.port.bytes_out < len(big)
    stop.set()
    assert await ticker >= 20
    assert await pty.receive(len(big) + 5) == big + b"after"  # whole, in order, unmixed
    await asyncio.wait_for(asyncio.gather(first, second), LIMIT)
    assert dev.port.bytes_out == len(big) + 5
    assert dev.port.write_nowait(b"!") == 1
    assert await pty.receive(1) == b"!"


async def test_a_stalled_port_times_out_and_stays_open(dev: Port) -> None:
    with pytest.raises(TimeoutError, match="took no data"):
        await dev.port.write(b"\x55" * (1 << 20), 0.05)
    assert dev.port.is_open and dev.lost == []


async def test_write_nowait_does_not_cut_into_a_write_in_progress(dev: Port) -> None:
    task = asyncio.create_task(dev.port.write(b"\x55" * (1 << 20), LIMIT))
    for _ in range(5):
        await asyncio.sleep(0)
    assert not task.done()
    assert dev.port.write_nowait(b"\x03") == 0
    await dev.port.close()
    with pytest.raises(DeviceError) as info:
        await task  # closing fails the parked write at once
    assert info.value.kind == "disconnected"


# --------------------------------------------------------------------------- vanishing


async def test_the_pty_vanishing_is_the_disconnect_error(pty: Pty, dev: Port) -> None:
    waiter = asyncio.create_task(dev.port.wait())  # no timeout: only the loss can end it
    await asyncio.sleep(0)
    fd = dev.port.fd
    pty.vanish()
    await asyncio.wait_for(waiter, LIMIT)
    assert dev.lost == ["the port hung up"]  # a hung-up tty reads as end of file
    err = dev.port.error
    assert isinstance(err, DeviceError) and err.kind == "disconnected"
    assert str(err) == "dev: gone: the port hung up"
    assert not dev.port.is_open and dev.port.fd == fd  # open until close()
    loop = asyncio.get_running_loop()
    assert fd is not None and loop.remove_reader(fd) is False  # no longer watched
    with pytest.raises(DeviceError) as info:
        await dev.port.write(b"x", LIMIT)
    assert info.value is err
    await dev.port.wait()  # returns at once
    assert dev.lost == ["the port hung up"]  # reported once
    assert not os.path.exists(pty.path)  # the device node went with it
    with pytest.raises(DeviceError) as info:
        await dev.port.open()
    assert info.value.kind == "disconnected" and "cannot open" in str(info.value)


async def test_a_write_can_be_the_first_to_find_the_loss(pty: Pty, dev: Port) -> None:
    pty.vanish()
    with pytest.raises(DeviceError) as info:
        await dev.port.write(b"x", LIMIT)  # before the loop has run the reader
    assert info.value.kind == "disconnected" and info.value is dev.port.error
    assert len(dev.lost) == 1 and dev.lost[0].startswith("write failed: [Errno 5]")


@pytest.mark.parametrize("code", [errno.EIO, errno.ENXIO])
async def test_a_failed_read_is_the_disconnect_error(pty: Pty, dev: Port,
                                                     monkeypatch: pytest.MonkeyPatch,
                                                     code: int) -> None:
    class FailingRead:  # the module's `os`, with reads failing as an unplugged adapter's
        def __getattr__(self, name: str) -> Any:
            return getattr(os, name)

        @staticmethod
        def read(fd: int, n: int) -> bytes:
            raise OSError(code, os.strerror(code))

    monkeypatch.setattr(serial_port, "os", FailingRead())
    pty.send(b"x")  # makes the port readable
    async with asyncio.timeout(LIMIT):
        await dev.port.wait()
    assert dev.lost == [f"read failed: [Errno {code}] {os.strerror(code)}"]
    assert dev.port.error is not None and dev.port.error.kind == "disconnected"


async def test_default_loss_wording(pty: Pty) -> None:
    port = SerialPort(pty.path, 115200, name="glove", on_data=lambda _: None,
                      eof_reason="the port closed")
    await port.open()
    pty.vanish()
    async with asyncio.timeout(LIMIT):
        await port.wait()
    assert port.error is not None and port.error.kind == "disconnected"
    assert str(port.error) == f"glove: {pty.path}: the port closed"
    await port.close()


# --------------------------------------------------------------------------- open / close


async def test_close_is_idempotent_wakes_waiters_and_removes_the_reader(pty: Pty) -> None:
    d = Port(pty.path)
    await d.port.close()  # never opened: nothing to do
    await d.port.open()
    fd = d.port.fd
    waiter = asyncio.create_task(d.port.wait())
    await asyncio.sleep(0)
    await d.port.close()
    await asyncio.wait_for(waiter, LIMIT)
    await d.port.close()
    assert d.port.fd is None and not d.port.is_open and d.lost == []  # closing is no loss
    assert fd is not None and asyncio.get_running_loop().remove_reader(fd) is False
    pty.send(b"late")
    await asyncio.sleep(0.01)
    assert d.received == b""
    with pytest.raises(DeviceError, match="is not open") as info:
        await d.port.write(b"x", LIMIT)
    assert info.value.kind == "disconnected"
    with pytest.raises(DeviceError, match="is not open"):
        d.port.write_nowait(b"x")


async def test_reopen_after_close_works(pty: Pty) -> None:
    d = Port(pty.path)
    for n in range(3):
        await d.port.open()
        pty.send(b"ping%d" % n)
        assert (await d.receive(5 * (n + 1))).endswith(b"ping%d" % n)
        await d.port.write(b"pong%d" % n, LIMIT)
        assert await pty.receive(5) == b"pong%d" % n
        await d.port.close()
    assert d.lost == []


async def test_reopen_after_a_loss_works(tmp_path: Path) -> None:
    first, second = Pty(), Pty()
    link = tmp_path / "ttyX"  # a stable name, as udev gives a replugged adapter
    try:
        link.symlink_to(first.path)
        d = Port(str(link))
        await d.port.open()
        first.vanish()
        async with asyncio.timeout(LIMIT):
            await d.port.wait()
        assert d.port.error is not None
        link.unlink()
        link.symlink_to(second.path)
        await d.port.open()
        assert d.port.is_open and d.port.error is None
        second.send(b"back")
        assert await d.receive(4) == b"back"
        await d.port.close()
    finally:
        first.vanish()
        second.vanish()


async def test_missing_port_is_disconnected(tmp_path: Path) -> None:
    port = SerialPort(str(tmp_path / "nothing"), 115200, name="dev", on_data=lambda _: None)
    with pytest.raises(DeviceError, match=r"^dev: cannot open .*nothing") as info:
        await port.open()
    assert info.value.kind == "disconnected" and not port.is_open


async def test_the_port_is_exclusive(pty: Pty, dev: Port) -> None:
    other = Port(pty.path)
    with pytest.raises(DeviceError, match="cannot open") as info:
        await other.port.open()
    assert info.value.kind == "disconnected"
    await dev.port.close()
    await other.port.open()  # free again once closed
    await other.port.close()


async def test_configure_runs_in_a_worker_thread_and_a_failure_closes_the_port(
        pty: Pty) -> None:
    threads: list[int] = []

    def configure(ser: Any) -> None:
        threads.append(threading.get_ident())
        raise OSError(errno.ENOTTY, "no latency timer here")

    bad = Port(pty.path, configure=configure)
    with pytest.raises(DeviceError, match=r"cannot open .*no latency timer") as info:
        await bad.port.open()
    assert info.value.kind == "disconnected" and not bad.port.is_open
    assert threads and threads[0] != threading.get_ident()
    good = Port(pty.path)  # the failed open released the exclusive lock
    await good.port.open()
    await good.port.close()


async def test_an_open_cancelled_midway_leaves_the_port_free(pty: Pty) -> None:
    entered, release = threading.Event(), threading.Event()

    def slow(ser: Any) -> None:  # a slow USB hub
        entered.set()
        release.wait(LIMIT)

    d = Port(pty.path, configure=slow)
    task = asyncio.create_task(d.port.open())
    assert await asyncio.to_thread(entered.wait, LIMIT)
    task.cancel()
    with pytest.raises(asyncio.CancelledError):
        await task
    release.set()
    assert not d.port.is_open
    other = Port(pty.path)
    async with asyncio.timeout(LIMIT):
        while True:  # free once the thread has finished and its port was closed
            try:
                await other.port.open()
                break
            except DeviceError:
                await asyncio.sleep(0.01)
    await other.port.close()
