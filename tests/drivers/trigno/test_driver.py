"""Trigno SDK client: the sans-I/O codec (framing, routing, reassembly, sample clock) and the
transport's behaviour against a scripted base station (replies, refusals, timeouts, EOF)."""

from __future__ import annotations

import asyncio
import contextlib
import logging
import math
import struct

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from drivers.base import DeviceError, EmgDriver
from drivers.trigno.driver import (
    BANNER_PREFIX,
    IMU_9DOF,
    ImuLayout,
    MessageDecoder,
    PacketDecoder,
    ReplyRouter,
    SampleAssembler,
    SampleClock,
    TrignoCommandChannel,
    TrignoCommandError,
    TrignoEmg,
    encode_command,
    encode_reply,
    imu_layout_from_units,
    is_rejection,
    is_unsolicited,
    parse_banner,
)

BANNER = b"Delsys Trigno System Digital Protocol Version 3.6.0\r\n\r\n"


# -- command framing --------------------------------------------------------------------------


def test_command_packets_are_byte_exact() -> None:
    assert encode_command("START") == b"START\r\n\r\n"
    assert encode_command("SENSOR 1 PAIRED?") == b"SENSOR 1 PAIRED?\r\n\r\n"
    assert encode_command("TRIGGER START OFF", "TRIGGER STOP OFF", "UPSAMPLE OFF") == \
        b"TRIGGER START OFF\r\nTRIGGER STOP OFF\r\nUPSAMPLE OFF\r\n\r\n"
    assert encode_reply("OK") == b"OK\r\n\r\n"
    assert encode_reply("\xb0/s") == b"\xb0/s\r\n\r\n"
    for bad in ("", "A\r\nB", "A\nB", "UNITS \xb0"):
        with pytest.raises(ValueError):
            encode_command(bad)


def test_banner_and_replies_split_anywhere() -> None:
    stream = BANNER + b"YES\r\n\r\n" + b"\xb0/s\r\n\r\n" + b"Firmware: 1.2\n\r\n\r\n" \
        + b"BID: 77\r\n\n\r\n" + b"\r\n\r\n" + b"OK\r\n\r\n"
    want = [f"{BANNER_PREFIX} 3.6.0", "YES", "°/s", "Firmware: 1.2", "BID: 77", "OK"]
    assert MessageDecoder().feed(stream) == want
    dec = MessageDecoder()
    got = [m for i in range(len(stream)) for m in dec.feed(stream[i:i + 1])]
    assert got == want


def test_message_decoder_refuses_endless_garbage() -> None:
    dec = MessageDecoder(max_bytes=100)
    with pytest.raises(ValueError, match="no message end"):
        dec.feed(b"x" * 101)


@given(st.binary(max_size=300))
def test_decoders_never_crash_on_garbage(data: bytes) -> None:
    MessageDecoder().feed(data)
    PacketDecoder().feed(data)


def test_server_side_packets() -> None:
    dec = PacketDecoder()
    assert dec.feed(b"START\r\n") == []
    assert dec.feed(b"\r\n") == [["START"]]
    assert dec.feed(b"\r\n\r\nA\r\nB\r\n\r\nC\n\n") == [["A", "B"], ["C"]]


def test_banner_and_reply_classification() -> None:
    assert parse_banner(f"{BANNER_PREFIX} 3.6.0") == "3.6.0"
    assert parse_banner("Hello") is None
    assert is_rejection("INVALID COMMAND") and is_rejection("CANNOT COMPLETE")
    assert not is_rejection("OK")
    assert is_unsolicited("SENSOR 3 PAIRING COMPLETE")
    assert not is_unsolicited("CANNOT COMPLETE") and not is_unsolicited("YES")


def test_router_skips_unsolicited_messages() -> None:
    r = ReplyRouter()
    assert r.receive("banner") is None  # nothing outstanding
    a, b = r.expect("SENSOR 3 PAIR"), r.expect("SENSOR 1 PAIRED?")
    assert r.receive("SENSOR 3 PAIRING INITIATED") == a
    assert r.receive("SENSOR 3 PAIRING COMPLETE") is None  # not the PAIRED? reply
    assert r.outstanding == ("SENSOR 1 PAIRED?",)
    assert r.receive("CANNOT COMPLETE") == b  # a refusal is a reply
    assert r.receive("YES") is None


# -- sample reassembly ------------------------------------------------------------------------


@settings(max_examples=60)
@given(st.integers(1, 40), st.sampled_from([16, 144, 48]), st.sampled_from(["<", ">"]),
       st.data())
def test_whole_samples_from_any_split(n: int, width: int, order: str, data) -> None:
    """However TCP cuts the stream, the samples come out whole and unshifted."""
    values = np.arange(n * width, dtype=np.float32).reshape(n, width) * np.float32(0.5) - 7
    raw = values.astype(order + "f4").tobytes()
    cuts = sorted(data.draw(st.lists(st.integers(0, len(raw)), max_size=12)))
    asm = SampleAssembler(width, order)
    out = [asm.feed(raw[a:b]) for a, b in zip([0, *cuts], [*cuts, len(raw)], strict=True)]
    got = np.concatenate(out)
    assert got.dtype == np.float32 and got.dtype.isnative
    np.testing.assert_array_equal(got, values)
    assert asm.pending == 0


def test_partial_sample_is_held_back() -> None:
    asm = SampleAssembler(16)
    one = struct.pack("<16f", *range(16))
    assert asm.feed(one[:37]).shape == (0, 16)
    assert asm.pending == 37
    np.testing.assert_array_equal(asm.feed(one[37:] + one[:5])[0], np.arange(16))
    assert asm.pending == 5


# -- sample clock -----------------------------------------------------------------------------


def test_sample_clock_follows_the_least_delayed_chunk_and_never_stamps_the_future() -> None:
    rate, spf = 2000.0, 27
    rng = np.random.default_rng(0)
    clk = SampleClock(rate)
    t0 = 100.0
    for k in range(1, 2000):
        count = k * spf
        true_last = t0 + (count - 1) / rate
        arrival = true_last + 0.0005 + rng.exponential(0.002)  # latency >= 0.5 ms
        t = clk.stamp(count, arrival)
        assert t <= arrival
        if k > 100:
            assert 0.0 <= t - true_last <= 0.0012
    assert clk.time_of(0) == pytest.approx(t0 + 0.0005, abs=0.0007)


def test_sample_clock_tracks_a_fast_base_clock() -> None:
    """A base whose crystal runs 50 ppm fast: samples arrive earlier than the nominal rate
    says, the anchor creeps up (leak 100 ppm) and the stamps stay close."""
    rate, spf = 2000.0, 27
    clk = SampleClock(rate, clock_leak=1e-4)
    worst = 0.0
    for k in range(1, 20000):  # ~4.5 min
        count = k * spf
        true_last = 5.0 + (count - 1) / (rate * (1 + 50e-6))
        arrival = true_last + 0.001
        worst = max(worst, abs(clk.stamp(count, arrival) - true_last))
    assert worst < 0.002


# -- IMU layouts ------------------------------------------------------------------------------


def test_imu_layout_from_units() -> None:
    im = ["g", "g", "g", "\xb0/s", "\xb0/s", "\xb0/s", "uT", "uT", "uT"]
    assert imu_layout_from_units(im) == IMU_9DOF
    assert imu_layout_from_units(["Q"] * 4) == ImuLayout(quaternion=0)
    assert imu_layout_from_units(["?/s"] * 3) == ImuLayout(gyro=0)
    assert imu_layout_from_units(["g", "g", "g", "deg/s", "deg/s", "deg/s"]) == \
        ImuLayout(acc=0, gyro=3)
    assert imu_layout_from_units(["V"]).kind == "none"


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
