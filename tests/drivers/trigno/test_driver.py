"""Trigno SDK client: the transport's behaviour against a scripted base station (replies,
refusals, timeouts, EOF), the command channel and the driver."""

from __future__ import annotations

import asyncio
import contextlib
import logging
import math

import numpy as np
import pytest

from drivers.base import DeviceError, EmgDriver
from drivers.trigno.channel import TrignoCommandChannel
from drivers.trigno.driver import TrignoEmg
from drivers.trigno.protocol import BANNER_PREFIX, PacketDecoder, TrignoCommandError, encode_reply

BANNER = b"Delsys Trigno System Digital Protocol Version 3.6.0\r\n\r\n"


# -- transport against a scripted base --------------------------------------------------------


class ScriptedBase:
    """A minimal, deliberately odd base: a reply table, silence, refusals, raw data."""

    def __init__(self, replies: dict[str, str | list[str] | None], *,
                 banner: bytes = BANNER) -> None:
        self.replies = replies
        self.banner = banner
        self.received: list[str] = []
        self.emg_writers: list[asyncio.StreamWriter] = []
        self.cmd_writers: list[asyncio.StreamWriter] = []
        self.servers: list[asyncio.Server] = []
        self.ports: dict[str, int] = {}
        self.emg_connected = asyncio.Event()
        self.aux_writers: list[asyncio.StreamWriter] = []
        self.handlers: set[asyncio.Task] = set()

    async def start(self) -> dict[str, int]:
        for name, handler in (("command", self._command), ("emg", self._emg),
                              ("aux", self._aux)):
            srv = await asyncio.start_server(handler, "127.0.0.1", 0)
            self.servers.append(srv)
            self.ports[name] = srv.sockets[0].getsockname()[1]
        return self.ports

    async def stop(self) -> None:
        for srv in self.servers:
            srv.close()
        for w in self.emg_writers + self.cmd_writers + self.aux_writers:
            w.transport.abort()
        # let the handlers see the abort and finish before the loop closes
        await asyncio.wait(self.handlers, timeout=1.0) if self.handlers else None

    def _track(self) -> None:
        task = asyncio.current_task()
        assert task is not None
        self.handlers.add(task)

    async def _command(self, reader, writer) -> None:
        self._track()
        self.cmd_writers.append(writer)
        writer.write(self.banner)
        dec = PacketDecoder()
        with contextlib.suppress(ConnectionError):
            while data := await reader.read(4096):
                for packet in dec.feed(data):
                    for cmd in packet:
                        self.received.append(cmd)
                        reply = self.replies.get(cmd, "INVALID COMMAND")
                        if reply is None:
                            continue  # silence
                        for r in [reply] if isinstance(reply, str) else reply:
                            writer.write(encode_reply(r))

    async def _emg(self, reader, writer) -> None:
        self._track()
        self.emg_writers.append(writer)
        self.emg_connected.set()
        with contextlib.suppress(ConnectionError):
            while await reader.read(4096):
                pass

    async def _aux(self, reader, writer) -> None:
        self._track()
        self.aux_writers.append(writer)
        with contextlib.suppress(ConnectionError):
            while await reader.read(4096):
                pass


def minimal_replies(**extra) -> dict:
    r: dict = {f"SENSOR {n} PAIRED?": "NO" for n in range(1, 17)}
    r.update({"SENSOR 1 PAIRED?": "YES", "SENSOR 1 TYPE?": "O", "SENSOR 1 MODE?": "40",
              "SENSOR 1 CHANNEL 1 RATE?": "1925.92592592593", "START": "OK", "STOP": "OK",
              "QUIT": "BYE"})
    r.update(extra)
    return r


@pytest.fixture
async def base():
    bases: list[ScriptedBase] = []

    async def make(replies, **kw) -> ScriptedBase:
        b = ScriptedBase(replies, **kw)
        await b.start()
        bases.append(b)
        return b

    yield make
    for b in bases:
        await b.stop()


def driver(b: ScriptedBase, **kw) -> TrignoEmg:
    kw.setdefault("command_timeout_s", 1.0)
    return TrignoEmg("127.0.0.1", b.ports["command"], b.ports["emg"], b.ports["aux"], **kw)


async def test_unsolicited_pairing_message_does_not_desynchronise_replies(base) -> None:
    b = await base({"SENSOR 3 PAIR": "SENSOR 3 PAIRING INITIATED",
                    # the event lands between the query and its reply
                    "SENSOR 1 PAIRED?": ["SENSOR 3 PAIRING COMPLETE", "YES"],
                    "SENSOR 2 PAIRED?": "NO"})
    ch = TrignoCommandChannel("127.0.0.1", b.ports["command"], command_timeout_s=1.0)
    assert await ch.open() == f"{BANNER_PREFIX} 3.6.0"
    assert await ch.command("SENSOR 3 PAIR") == "SENSOR 3 PAIRING INITIATED"
    assert await ch.command("SENSOR 1 PAIRED?") == "YES"
    assert await ch.command("SENSOR 2 PAIRED?") == "NO"
    assert ch.events.get_nowait() == "SENSOR 3 PAIRING COMPLETE"
    with pytest.raises(TrignoCommandError) as e:
        await ch.command("BOGUS")
    assert e.value.reply == "INVALID COMMAND" and e.value.kind == "protocol"
    assert await ch.optional("BOGUS") is None
    await ch.close()


async def test_a_command_timeout_fails_the_channel(base) -> None:
    b = await base({"SLOW?": None, "FAST?": "1"})
    ch = TrignoCommandChannel("127.0.0.1", b.ports["command"], command_timeout_s=0.2)
    await ch.open()
    with pytest.raises(DeviceError) as e:
        await ch.command("SLOW?")
    assert e.value.kind == "timeout"
    with pytest.raises(DeviceError):  # a late reply could not be matched any more
        await ch.command("FAST?")
    await ch.close()


async def test_no_banner_is_a_timeout(base) -> None:
    b = await base({}, banner=b"")
    drv = driver(b, connect_timeout_s=0.2)
    with pytest.raises(DeviceError) as e:
        await drv.connect()
    assert e.value.kind == "timeout" and "banner" in str(e.value)


async def test_nothing_listening_is_a_disconnection() -> None:
    srv = await asyncio.start_server(lambda r, w: None, "127.0.0.1", 0)
    port = srv.sockets[0].getsockname()[1]
    srv.close()
    await srv.wait_closed()
    with pytest.raises(DeviceError) as e:
        await TrignoEmg("127.0.0.1", port, port + 1, connect_timeout_s=0.5).connect()
    assert e.value.kind == "disconnected"


async def test_a_garbled_required_reply_is_a_protocol_error(base) -> None:
    b = await base(minimal_replies(**{"SENSOR 1 PAIRED?": "MAYBE"}))
    with pytest.raises(DeviceError) as e:
        await driver(b).connect()
    assert e.value.kind == "protocol" and "PAIRED?" in str(e.value)


async def test_refused_optional_queries_fall_back_and_data_reassembles(base) -> None:
    """FRAME INTERVAL? and MAX SAMPLES are refused: the channel rate is used. Data cut at odd
    offsets comes out whole; EOF on the data port is a disconnection."""
    b = await base(minimal_replies())
    drv = driver(b)
    assert isinstance(drv, EmgDriver)
    await drv.connect()
    assert drv.info is not None
    assert drv.info.emg_rate_hz == pytest.approx(1925.92592592593)
    assert drv.info.frame_interval_s is None and drv.info.byteorder == "<"
    assert [s.slot for s in drv.info.sensors] == [1]
    assert "START" in b.received
    values = np.arange(10 * 16, dtype=np.float32).reshape(10, 16)
    raw = values.tobytes()
    w = b.emg_writers[0]
    got = []
    for a, c in ((0, 37), (37, 64), (64, 401), (401, 640)):
        w.write(raw[a:c])
        await w.drain()
        while sum(x.shape[0] for x in got) < c // 64:
            got.append((await drv.read()).emg)
    np.testing.assert_array_equal(np.concatenate(got), values)
    w.close()
    with pytest.raises(DeviceError) as e:
        await drv.read()
    assert e.value.kind == "disconnected"
    await drv.close()
    assert b.received[-2:] == ["STOP", "QUIT"]


async def test_block_indices_and_times_follow_the_counter(base) -> None:
    b = await base(minimal_replies(**{"FRAME INTERVAL?": "0.0135", "MAX SAMPLES EMG?": "26"}))
    t = [10.0]
    drv = driver(b, clock=lambda: t[0])
    await drv.connect()
    w = b.emg_writers[0]
    frame = np.zeros((26, 16), np.float32).tobytes()
    for k in range(3):
        t[0] = 10.0 + 0.0135 * (k + 1) + (0.004 if k == 1 else 0.001)  # k = 1 arrives late
        w.write(frame)
        await w.drain()
        blk = await drv.read()
        assert blk.first_index == 26 * k
        assert blk.t <= t[0]
        assert blk.rate_hz == pytest.approx(26 / 0.0135)
    # the late chunk did not move the anchor: sample 77 is 77/rate after the first
    assert blk.t == pytest.approx(10.0135 + 0.001 + 77 / blk.rate_hz - 25 / blk.rate_hz)
    await drv.close()


async def test_silence_while_started_is_stale(base) -> None:
    b = await base(minimal_replies())
    drv = driver(b, first_data_timeout_s=0.2)
    await drv.connect()
    with pytest.raises(DeviceError) as e:
        await drv.read()
    assert e.value.kind == "stale"
    with pytest.raises(DeviceError):  # stays failed until close + connect
        await drv.read()
    await drv.close()


async def test_losing_the_command_connection_is_a_disconnection(base) -> None:
    b = await base(minimal_replies())
    drv = driver(b)
    await drv.connect()
    b.cmd_writers[0].transport.abort()
    with pytest.raises(DeviceError) as e:
        await drv.read()
    assert e.value.kind == "disconnected"
    await drv.close()  # never raises


async def test_unexpected_banner_is_only_a_warning(base, caplog) -> None:
    b = await base(minimal_replies(), banner=b"Some other server 1.0\r\n\r\n")
    drv = driver(b)
    with caplog.at_level(logging.WARNING):
        await drv.connect()
    assert "unexpected banner" in caplog.text
    assert drv.info is not None and drv.info.version is None
    await drv.close()


async def test_read_before_connect_and_close_are_safe() -> None:
    drv = TrignoEmg()
    with pytest.raises(DeviceError) as e:
        await drv.read()
    assert e.value.kind == "disconnected"
    await drv.close()
    with pytest.raises(ValueError):
        TrignoEmg(wrist_imu=17)
    with pytest.raises(ValueError):
        TrignoEmg(port_set="new")  # type: ignore[arg-type]
    legacy = TrignoEmg(port_set="legacy")
    assert (legacy.emg_port, legacy.aux_port, legacy.aux_floats) == (50041, 50042, 3)
    assert (TrignoEmg().emg_port, TrignoEmg().aux_port) == (50043, 50044)


def test_angles_helper_sanity() -> None:
    assert math.isclose(26 / 0.0135, 1925.925925925926)

