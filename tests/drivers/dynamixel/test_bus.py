"""The async Dynamixel bus against the servo simulator through a real pty, both protocols.

Assertions are on counters and bytes (what went out, what came back), never on how long
something took.
"""

from __future__ import annotations

import asyncio
from pathlib import Path

import pytest

from drivers.base import DeviceError
from drivers.dynamixel import protocol1 as p1
from drivers.dynamixel import protocol2 as p2
from drivers.dynamixel.bus import (
    BusTimeout,
    DynamixelBus,
    detect_latency_timer,
    reply_timeout,
    wire_time,
)
from drivers.sim.dynamixel.servo_bus import ServoBusSimulator

CODECS = {1: p1, 2: p2}
POSITION = {1: (36, 2), 2: (132, 4)}
MARGIN = 0.25  # generous: the simulator shares the CPU (and the GIL) with the test


@pytest.fixture(params=[1, 2], ids=["p1", "p2"])
def protocol(request: pytest.FixtureRequest) -> int:
    return request.param


@pytest.fixture
def sim(protocol: int, tmp_path: Path):
    s = ServoBusSimulator(protocol, return_delay_us=20, link=tmp_path / "ttyDXL")
    s.start()
    yield s
    s.stop()


@pytest.fixture
async def bus(sim: ServoBusSimulator, protocol: int):
    b = DynamixelBus(sim.path, protocol=protocol, margin_s=MARGIN)
    await b.open()
    yield b
    await b.close()


# --------------------------------------------------------------------------- timeouts (pure)


def test_reply_timeout_is_wire_time_plus_delays_latency_and_margin() -> None:
    # A 1.0 bulk read of 10 bytes from 5 servos at 1 Mbps: 22-byte request, 5 x 16-byte replies.
    request = len(p1.encode_bulk_read([(i, 34, 10) for i in range(1, 6)]))
    assert request == 22
    t = reply_timeout(1_000_000, request, [16] * 5, [20e-6] * 5, 0.001, 0.002)
    assert t == pytest.approx((22 + 80) * 10e-6 + 5 * 20e-6 + 0.001 + 0.002)
    assert wire_time(100, 57_600) == pytest.approx(1000 / 57_600)
    # Far below the SDK's fixed ~34 ms at 1 Mbps with a 1 ms latency timer.
    assert t < 0.005


def test_timeout_for_uses_each_servos_return_delay() -> None:
    bus = DynamixelBus("/dev/null", protocol=1, margin_s=0.0, latency_timer_s=0.0)
    bus.set_return_delay(1, 0.0)
    bus.set_return_delay(2, 0.001)
    assert bus.timeout_for(10, {1: 8, 2: 8}) == pytest.approx(26 * 10e-6 + 0.001)
    assert bus.return_delay(3) == 500e-6  # the MX factory default until told otherwise


def test_latency_timer_only_for_usb_serial_ports(tmp_path: Path) -> None:
    assert detect_latency_timer("/dev/null") is None
    link = tmp_path / "ttyUSB7"
    link.symlink_to("/dev/null")  # the real device's name counts, not the link's
    assert detect_latency_timer(str(link)) is None
    assert detect_latency_timer("/dev/ttyUSB99") == 0.016  # unreadable: the FTDI default


# --------------------------------------------------------------------------- transactions


async def test_ping_read_write(bus: DynamixelBus, sim: ServoBusSimulator, protocol: int) -> None:
    reply = await bus.ping(2)
    assert reply.id == 2
    if protocol == 2:
        assert p2.decode_ping_reply(reply) == (321, 45)
    model = await bus.read(2, 0, 2)
    assert p1.unpack_value(model.params) == (320 if protocol == 1 else 321)
    led = 25 if protocol == 1 else 65
    assert (await bus.write(2, led, b"\x01")).error == 0
    assert sim.register(2, "led") == 1
    assert await bus.write(2, led, b"\x00", reply=False) is None
    assert bus.stats.transactions == 4 and bus.stats.timeouts == 0


async def test_group_read_is_one_transaction(bus: DynamixelBus, sim: ServoBusSimulator,
                                             protocol: int) -> None:
    address, size = POSITION[protocol]
    before = bus.stats.as_dict()
    result = await bus.group_read([(i, address, size) for i in range(1, 6)])
    assert sorted(result.replies) == [1, 2, 3, 4, 5] and result.missing == ()
    assert bus.stats.transactions - before["transactions"] == 1
    (request,) = sim.instructions(["BulkRead", "SyncRead"])
    assert type(request).__name__ == ("BulkRead" if protocol == 1 else "SyncRead")
    assert bus.stats.bytes_out - before["bytes_out"] == len(request.encode())
    overhead = 6 if protocol == 1 else 11
    assert bus.stats.bytes_in - before["bytes_in"] >= 5 * (overhead + size)
    for servo_id, packet in result.replies.items():
        value = p1.unpack_value(packet.params, signed=protocol == 2)
        assert abs(value - sim.position(servo_id)) <= 1


async def test_protocol_2_group_read_of_different_blocks_is_a_bulk_read() -> None:
    with ServoBusSimulator(2, return_delay_us=0) as sim:
        bus = DynamixelBus(sim.path, protocol=2, margin_s=MARGIN)
        await bus.open()
        try:
            result = await bus.group_read([(1, 132, 4), (2, 146, 1)])
            assert result.replies[2].params == bytes((35,))
            assert [type(i).__name__ for i in sim.instructions()] == ["BulkRead"]
        finally:
            await bus.close()


async def test_sync_write_reaches_every_servo(bus: DynamixelBus, sim: ServoBusSimulator,
                                              protocol: int) -> None:
    led = 25 if protocol == 1 else 65
    await bus.sync_write(led, 1, {i: b"\x01" for i in range(1, 6)})
    await bus.ping(1)  # after the write has certainly been handled
    assert [sim.register(i, "led") for i in range(1, 6)] == [1] * 5


# --------------------------------------------------------------------------- failures


async def test_silent_servo_times_out_is_retried_and_counted(bus: DynamixelBus,
                                                             sim: ServoBusSimulator,
                                                             protocol: int) -> None:
    sim.set_mute(3)
    address, size = POSITION[protocol]
    result = await bus.group_read([(i, address, size) for i in range(1, 6)])
    # Servo 3 silenced 4 and 5 too; the retry put it last, so they answered.
    assert sorted(result.replies) == [1, 2, 4, 5] and result.missing == (3,)
    assert bus.stats.transactions == 2 and bus.stats.retries == 1
    assert bus.stats.timeouts == 2
    retry = sim.instructions(["BulkRead", "SyncRead"])[-1]
    ids = [it.id for it in retry.items] if protocol == 1 else list(retry.ids)
    assert ids == [4, 5, 3]
    with pytest.raises(BusTimeout) as info:
        await bus.read(3, address, size)
    assert info.value.kind == "timeout" and info.value.ids == (3,)
    assert bus.stats.timeouts == 4 and bus.stats.retries == 2


async def test_damaged_reply_is_counted_and_retried(bus: DynamixelBus, sim: ServoBusSimulator,
                                                    protocol: int) -> None:
    sim.corrupt_next_replies(1)
    reply = await bus.read(1, *POSITION[protocol])
    assert reply.id == 1
    assert bus.stats.checksum_errors == 1 and bus.stats.retries == 1
    assert bus.stats.garbage_bytes > 0  # the broken packet's bytes


async def test_garbage_is_resynchronised_without_a_retry(bus: DynamixelBus,
                                                         sim: ServoBusSimulator,
                                                         protocol: int) -> None:
    junk = b"\x00\x13\xff\xff\x42\xff" if protocol == 1 else b"\xff\xff\xfd\x00\x07\x00"
    sim.inject_garbage(junk)
    result = await bus.group_read([(i, *POSITION[protocol]) for i in range(1, 6)])
    assert len(result.replies) == 5
    assert bus.stats.garbage_bytes == len(junk)
    assert bus.stats.retries == 0 and bus.stats.timeouts == 0


async def test_late_reply_is_counted_not_mistaken(bus: DynamixelBus, protocol: int) -> None:
    codec = CODECS[protocol]
    await bus.transact(codec.encode_ping(4), {})  # the reply comes after we stopped waiting
    await asyncio.sleep(0.05)
    reply = await bus.read(5, *POSITION[protocol])
    assert reply.id == 5
    assert bus.stats.late_replies == 1 and bus.stats.unexpected_replies == 0


async def test_reply_from_the_wrong_servo_is_not_accepted(bus: DynamixelBus,
                                                          protocol: int) -> None:
    codec = CODECS[protocol]
    # Ask id 2 but wait for id 1: the valid reply is unexpected, so the wait times out.
    replies = await bus.transact(codec.encode_ping(2), {1: None}, timeout=0.1)
    assert replies == {}
    assert bus.stats.unexpected_replies == 1 and bus.stats.timeouts == 1


async def test_unplug_gives_disconnected_then_reopen_works(bus: DynamixelBus,
                                                           sim: ServoBusSimulator,
                                                           protocol: int) -> None:
    await bus.ping(1)
    sim.unplug()
    with pytest.raises(DeviceError) as info:
        for _ in range(3):  # the hang-up may be noticed by the reader or by the write
            await bus.read(1, *POSITION[protocol])
            await asyncio.sleep(0.02)
    assert info.value.kind == "disconnected"
    assert not bus.is_open and bus.stats.disconnects == 1
    with pytest.raises(DeviceError) as info:
        await bus.open()  # still unplugged
    assert info.value.kind == "disconnected"
    sim.replug()
    await bus.open()
    assert (await bus.ping(1)).id == 1


async def test_missing_port_is_disconnected(tmp_path: Path) -> None:
    bus = DynamixelBus(str(tmp_path / "nothing"), protocol=1)
    with pytest.raises(DeviceError) as info:
        await bus.open()
    assert info.value.kind == "disconnected"
    with pytest.raises(DeviceError):
        await bus.ping(1)


async def test_waiting_does_not_block_the_event_loop(bus: DynamixelBus,
                                                     sim: ServoBusSimulator,
                                                     protocol: int) -> None:
    sim.set_mute(1)
    ticks = 0
    stop = asyncio.Event()

    async def ticker() -> None:
        nonlocal ticks
        while not stop.is_set():
            ticks += 1
            await asyncio.sleep(0.01)

    task = asyncio.create_task(ticker())
    with pytest.raises(BusTimeout):
        await bus.ping(1)  # two attempts of >= MARGIN seconds each
    stop.set()
    await task
    assert ticks >= 10


async def test_concurrent_callers_take_turns(bus: DynamixelBus, protocol: int) -> None:
    address, size = POSITION[protocol]
    replies = await asyncio.gather(*(bus.read(i, address, size) for i in (1, 2, 3, 4, 5) * 4))
    assert [r.id for r in replies] == [1, 2, 3, 4, 5] * 4
    assert bus.stats.unexpected_replies == 0 and bus.stats.timeouts == 0


async def test_reboot_only_in_protocol_2(bus: DynamixelBus, sim: ServoBusSimulator,
                                         protocol: int) -> None:
    if protocol == 1:
        with pytest.raises(DeviceError) as info:
            await bus.reboot(1)
        assert info.value.kind == "unsupported"
    else:
        assert (await bus.reboot(1)).id == 1
        assert sim.instructions("Reboot")
