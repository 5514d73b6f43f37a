"""Dynamixel Protocol 2.0 codec: reference vectors, CRC, stuffing, parser resync, properties.

Reference vectors are the example packets of /work/shared/reference/dynamixel.md §3.6 and
§3.7 (restated from the ROBOTIS Protocol 2.0 e-manual).
"""

from __future__ import annotations

import itertools

import hypothesis
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from drivers.dynamixel import protocol2 as p2
from drivers.dynamixel import protocol2_wire
from drivers.dynamixel.errors import (
    BadChecksum,
    DynamixelDecodeError,
    DynamixelEncodeError,
    Garbage,
    HardwareErrorStatus,
    Protocol2Error,
    Protocol2ErrorCode,
)

h = bytes.fromhex
FAST = settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
FF_FF_FD = b"\xff\xff\xfd"


def parse_status(data: bytes) -> list[object]:
    parser = p2.StatusParser()
    return parser.feed(data) + parser.flush()


def parse_instructions(data: bytes) -> list[object]:
    parser = p2.InstructionParser()
    return parser.feed(data) + parser.flush()


def u32(value: int) -> bytes:
    return p2.pack_value(value, 4)


# --------------------------------------------------------------------------- reference vectors

# (name, wire bytes, encoder output, typed instruction)
INSTRUCTION_VECTORS = [
    # §3.6 ping ID 1
    ("ping", "FF FF FD 00 01 03 00 01 19 4E", lambda: p2.encode_ping(1), p2.Ping(1)),
    # §3.6 broadcast ping
    (
        "ping-broadcast",
        "FF FF FD 00 FE 03 00 01 31 42",
        lambda: p2.encode_ping(p2.BROADCAST_ID),
        p2.Ping(0xFE),
    ),
    # §3.7 read ID 1, addr 132, 4 bytes
    (
        "read",
        "FF FF FD 00 01 07 00 02 84 00 04 00 1D 15",
        lambda: p2.encode_read(1, 132, 4),
        p2.Read(1, 132, 4),
    ),
    # §3.7 write ID 1, addr 116, value 512
    (
        "write",
        "FF FF FD 00 01 09 00 03 74 00 00 02 00 00 CA 89",
        lambda: p2.encode_write(1, 116, u32(512)),
        p2.Write(1, 116, u32(512)),
    ),
    # §3.7 reg write ID 1, addr 104, value 200 (the reference elides the FF FF FD 00 header)
    (
        "reg-write",
        "FF FF FD 00 01 09 00 04 68 00 C8 00 00 00 AE 8E",
        lambda: p2.encode_reg_write(1, 104, u32(200)),
        p2.RegWrite(1, 104, u32(200)),
    ),
    # §3.7 action ID 1
    ("action", "FF FF FD 00 01 03 00 05 02 CE", lambda: p2.encode_action(1), p2.Action(1)),
    # §3.7 reboot ID 1
    ("reboot", "FF FF FD 00 01 03 00 08 2F 4E", lambda: p2.encode_reboot(1), p2.Reboot(1)),
    # §3.7 factory reset ID 1, option 0x01
    (
        "factory-reset",
        "FF FF FD 00 01 04 00 06 01 A1 E6",
        lambda: p2.encode_factory_reset(1, p2.ResetOption.EXCEPT_ID),
        p2.FactoryReset(1, 0x01),
    ),
    # §3.7 clear ID 1
    (
        "clear",
        "FF FF FD 00 01 08 00 10 01 44 58 4C 22 B1 DC",
        lambda: p2.encode_clear(1),
        p2.Clear(1),
    ),
    # §3.7 sync read IDs 1, 2 at addr 132, 4 bytes
    (
        "sync-read",
        "FF FF FD 00 FE 09 00 82 84 00 04 00 01 02 CE FA",
        lambda: p2.encode_sync_read(132, 4, [1, 2]),
        p2.SyncRead(132, 4, (1, 2)),
    ),
    # §3.7 sync write addr 116, 4 bytes: ID 1 = 150, ID 2 = 170
    (
        "sync-write",
        "FF FF FD 00 FE 11 00 83 74 00 04 00 01 96 00 00 00 02 AA 00 00 00 82 87",
        lambda: p2.encode_sync_write(116, 4, {1: u32(150), 2: u32(170)}),
        p2.SyncWrite(116, 4, ((1, u32(150)), (2, u32(170)))),
    ),
    # §3.7 bulk read: ID 1 addr 144 len 2, ID 2 addr 146 len 1
    (
        "bulk-read",
        "FF FF FD 00 FE 0D 00 92 01 90 00 02 00 02 92 00 01 00 1A 05",
        lambda: p2.encode_bulk_read([(1, 144, 2), (2, 146, 1)]),
        p2.BulkRead(((1, 144, 2), (2, 146, 1))),
    ),
    # §3.7 bulk write: ID 1 addr 0x20 data A0 00, ID 2 addr 0x1F data 50
    (
        "bulk-write",
        "FF FF FD 00 FE 10 00 93 01 20 00 02 00 A0 00 02 1F 00 01 00 50 B7 68",
        lambda: p2.encode_bulk_write([(1, 0x20, h("A0 00")), (2, 0x1F, h("50"))]),
        p2.BulkWrite(((1, 0x20, h("A0 00")), (2, 0x1F, h("50")))),
    ),
    # §3.7 fast sync read IDs 3, 7, 4 at addr 132, 4 bytes
    (
        "fast-sync-read",
        "FF FF FD 00 FE 0A 00 8A 84 00 04 00 03 07 04 20 F2",
        lambda: p2.encode_fast_sync_read(132, 4, [3, 7, 4]),
        p2.FastSyncRead(132, 4, (3, 7, 4)),
    ),
]

# (name, wire bytes, status packet)
STATUS_VECTORS = [
    # §3.6 ping reply of an XM430 (model 1030, firmware 38), ID 1 and ID 2
    (
        "ping-reply",
        "FF FF FD 00 01 07 00 55 00 06 04 26 65 5D",
        p2.StatusPacket(1, 0, h("06 04 26")),
    ),
    (
        "ping-reply-id2",
        "FF FF FD 00 02 07 00 55 00 06 04 26 6F 6D",
        p2.StatusPacket(2, 0, h("06 04 26")),
    ),
    # §3.7 read reply, value 166
    ("read-reply", "FF FF FD 00 01 08 00 55 00 A6 00 00 00 8C C0", p2.StatusPacket(1, 0, u32(166))),
    # §3.7 generic "OK, no data" reply from ID 1
    ("write-reply", "FF FF FD 00 01 04 00 55 00 A1 0C", p2.StatusPacket(1)),
    # §3.7 sync read reply of ID 2, value 2079
    (
        "sync-read-reply-id2",
        "FF FF FD 00 02 08 00 55 00 1F 08 00 00 BA BE",
        p2.StatusPacket(2, 0, u32(2079)),
    ),
    # §3.7 bulk read replies: ID 1 2 bytes 0x0077, ID 2 1 byte 0x24
    (
        "bulk-read-reply-1",
        "FF FF FD 00 01 06 00 55 00 77 00 C3 69",
        p2.StatusPacket(1, 0, h("77 00")),
    ),
    ("bulk-read-reply-2", "FF FF FD 00 02 05 00 55 00 24 8B A9", p2.StatusPacket(2, 0, h("24"))),
]

# §3.7 fast sync read reply: one packet from ID 0xFE, blocks (err, id, data[4], crc).
FAST_REPLY = (
    "FF FF FD 00 FE 19 00 55 00 03 A6 00 00 00 84 08 00 07 1F 08 00 00 16 CA 00 04 FF 03 00 00"
    " D1 9E"
)


@pytest.mark.parametrize(
    ("wire", "encode", "typed"),
    [v[1:] for v in INSTRUCTION_VECTORS],
    ids=[v[0] for v in INSTRUCTION_VECTORS],
)
def test_instruction_vectors(wire: str, encode, typed) -> None:
    assert encode() == h(wire)
    assert typed.encode() == h(wire)
    assert parse_instructions(h(wire)) == [typed]


@pytest.mark.parametrize(
    ("wire", "packet"), [v[1:] for v in STATUS_VECTORS], ids=[v[0] for v in STATUS_VECTORS]
)
def test_status_vectors(wire: str, packet: p2.StatusPacket) -> None:
    assert p2.encode_status(packet.id, packet.error, packet.params) == h(wire)
    assert parse_status(h(wire)) == [packet]


def test_every_vector_crc_and_length() -> None:
    # §3.1/§3.4: LEN counts the bytes after it; CRC covers all but itself, low byte first.
    wires = [h(v[1]) for v in INSTRUCTION_VECTORS + STATUS_VECTORS] + [h(FAST_REPLY)]
    for wire in wires:
        assert wire[5] | wire[6] << 8 == len(wire) - 7
        assert p2.crc16(wire[:-2]) == wire[-2] | wire[-1] << 8 == bitwise_crc(wire[:-2])


def test_reference_values_decode() -> None:
    (ping,) = parse_status(h(STATUS_VECTORS[0][1]))
    assert p2.decode_ping_reply(ping) == (1030, 38)  # §3.6
    (read,) = parse_status(h(STATUS_VECTORS[2][1]))
    assert p2.unpack_value(p2.check_reply(read, 1, 4).params) == 166  # §3.7
    request = p2.BulkRead(((1, 144, 2), (2, 146, 1)))
    replies = parse_status(h(STATUS_VECTORS[5][1]) + h(STATUS_VECTORS[6][1]))
    decoded = p2.decode_bulk_read_reply(request, replies)
    assert [(k, p2.unpack_value(v.params)) for k, v in decoded.items()] == [(1, 0x77), (2, 0x24)]
    sync = p2.SyncRead(132, 4, (1, 2))
    assert p2.decode_sync_read_reply(sync, [p2.StatusPacket(2, 0, u32(2079))]) == {
        2: p2.StatusPacket(2, 0, u32(2079))
    }


def test_fast_sync_read_reply_vector() -> None:
    # §3.7: the combined reply, with running per-device CRCs, unstuffed.
    replies = [
        p2.StatusPacket(3, 0, u32(166)),
        p2.StatusPacket(7, 0, u32(2079)),
        p2.StatusPacket(4, 0, u32(1023)),
    ]
    assert p2.encode_fast_read_status(replies) == h(FAST_REPLY)
    (packet,) = parse_status(h(FAST_REPLY))
    assert packet.id == p2.BROADCAST_ID and packet.error == 0
    request = p2.FastSyncRead(132, 4, (3, 7, 4))
    assert p2.decode_fast_sync_read_reply(request, packet) == {r.id: r for r in replies}


def test_fast_sync_read_reply_rejects_damage() -> None:
    (packet,) = parse_status(h(FAST_REPLY))
    params = bytearray(packet.params)
    params[8] ^= 0x01  # the middle CRC of ID 3's block: the packet CRC does not cover it alone
    damaged = p2.StatusPacket(packet.id, packet.error, bytes(params))
    for request, reply in [
        (p2.FastSyncRead(132, 4, (3, 7, 4)), damaged),
        (p2.FastSyncRead(132, 4, (3, 4, 7)), packet),
        (p2.FastSyncRead(132, 2, (3, 7, 4)), packet),
        (p2.FastSyncRead(132, 4, (3, 7, 4)), p2.StatusPacket(1, 0, packet.params)),
    ]:
        with pytest.raises(DynamixelDecodeError):
            p2.decode_fast_sync_read_reply(request, reply)


# --------------------------------------------------------------------------- CRC and stuffing


def bitwise_crc(data: bytes) -> int:
    """Independent CRC-16/BUYPASS, one bit at a time (§3.4)."""
    crc = 0
    for byte in data:
        crc ^= byte << 8
        for _ in range(8):
            crc = ((crc << 1) ^ 0x8005) & 0xFFFF if crc & 0x8000 else (crc << 1) & 0xFFFF
    return crc


def test_crc_check_value_and_table() -> None:
    assert p2.crc16(b"123456789") == 0xFEE8  # §3.4 check value
    assert protocol2_wire._CRC_TABLE[1] == 0x8005  # §3.4 "table entry 1 is 0x8005"
    assert p2.crc16(b"6789", p2.crc16(b"12345")) == 0xFEE8


@given(st.binary(max_size=200))
@FAST
def test_table_crc_matches_bitwise(data: bytes) -> None:
    assert p2.crc16(data) == bitwise_crc(data)


def test_stuffing_on_encode_and_removal_on_decode() -> None:
    # §3.5 (no stuffed example is given; built by hand): FF FF FD in the data gains an FD,
    # LEN counts it, and the CRC is over the stuffed bytes.
    wire = p2.encode_write(1, 0, h("FF FF FD 00"))
    body = h("FF FF FD 00 01 0A 00 03 00 00 FF FF FD FD 00")
    assert wire == body + p2.crc16(body).to_bytes(2, "little")
    assert bitwise_crc(body) == p2.crc16(body)
    assert parse_instructions(wire) == [p2.Write(1, 0, h("FF FF FD 00"))]
    # The pattern may straddle the error byte and the data of a status packet.
    status = p2.encode_status(1, 0xFF, h("FF FD"))
    assert status[8:-2] == h("FF FF FD FD")
    assert parse_status(status) == [p2.StatusPacket(1, 0xFF, h("FF FD"))]


def test_stuffing_edge_cases() -> None:
    assert p2.add_stuffing(h("FF FF FD FD")) == h("FF FF FD FD FD")
    assert p2.remove_stuffing(h("FF FF FD FD FD")) == h("FF FF FD FD")
    assert p2.add_stuffing(h("FF FF FF FD")) == h("FF FF FF FD FD")
    assert p2.remove_stuffing(h("FF FF FD 00")) == h("FF FF FD 00")  # unstuffed: left alone


@given(st.lists(st.sampled_from([0xFF, 0xFD, 0x00]), max_size=40).map(bytes))
@FAST
def test_stuffing_round_trip(data: bytes) -> None:
    stuffed = p2.add_stuffing(data)
    assert p2.remove_stuffing(stuffed) == data
    assert stuffed.count(FF_FF_FD) == stuffed.count(FF_FF_FD + b"\xfd")  # no bare pattern


def test_fast_reply_is_not_stuffed() -> None:
    # §3.5: Fast Sync/Bulk Read status packets are not stuffed.
    replies = [p2.StatusPacket(1, 0, h("FF FF FD 00"))]
    wire = p2.encode_fast_read_status(replies)
    assert FF_FF_FD + b"\x00" in wire[8:] and FF_FF_FD + b"\xfd" not in wire
    (packet,) = parse_status(wire)
    assert p2.decode_fast_sync_read_reply(p2.FastSyncRead(0, 4, (1,)), packet) == {1: replies[0]}


# --------------------------------------------------------------------------- error byte


def test_error_byte_decoding() -> None:
    # §3.3: bit 7 = alert, bits 0-6 = error number 1..7.
    assert [c.value for c in Protocol2ErrorCode] == list(range(8))
    packet = p2.StatusPacket(1, 0x80 | 7)
    assert packet.alert and packet.error_code == Protocol2ErrorCode.ACCESS
    assert packet.decoded_error == Protocol2Error(alert=True, code=Protocol2ErrorCode.ACCESS)
    assert Protocol2Error.from_byte(0x84).to_byte() == 0x84
    assert Protocol2Error.from_byte(0x80).ok and not Protocol2Error.from_byte(0x01).ok
    assert Protocol2Error.from_byte(0x09).code == 9  # undefined numbers stay plain ints
    assert not p2.StatusPacket(1, 0x02).alert
    # §5.2: Hardware Error Status bits
    assert HardwareErrorStatus(0x34) == (
        HardwareErrorStatus.OVERLOAD
        | HardwareErrorStatus.ELECTRICAL_SHOCK
        | HardwareErrorStatus.OVERHEATING
    )


# --------------------------------------------------------------------------- validation


@pytest.mark.parametrize(
    "call",
    [
        lambda: p2.encode_ping(253),  # 0xFD is never an ID
        lambda: p2.encode_ping(255),
        lambda: p2.encode_ping(-1),
        lambda: p2.encode_read(p2.BROADCAST_ID, 132, 4),  # not executed on broadcast
        lambda: p2.encode_read(1, 0x10000, 4),
        lambda: p2.encode_read(1, 0, 0),
        lambda: p2.encode_write(1, 116, b""),
        lambda: p2.encode_write(1, 116, bytes(1100)),  # over the 1024-byte packet limit
        lambda: p2.encode_write(1, 116, bytes([0xFF, 0xFF, 0xFD]) * 330),  # over after stuffing
        lambda: p2.encode_factory_reset(1, 0x03),
        lambda: p2.encode_factory_reset(p2.BROADCAST_ID),  # §3.2: ignored by MX(2.0) FW42+
        lambda: p2.encode_sync_read(132, 4, []),
        lambda: p2.encode_sync_read(132, 4, [1, 1]),
        lambda: p2.encode_sync_read(132, 4, [1, 254]),
        lambda: p2.encode_sync_read(132, 4, 7),
        lambda: p2.encode_sync_write(116, 4, {1: u32(1)[:2]}),
        lambda: p2.encode_sync_write(116, 4, [(1, u32(1)), (1, u32(2))]),
        lambda: p2.encode_bulk_read([(1, 144, 2), (1, 146, 1)]),
        lambda: p2.encode_bulk_read([(1, 144, 0)]),
        lambda: p2.encode_bulk_write([(1, 116, b"")]),
        lambda: p2.encode_bulk_write([]),
        lambda: p2.encode_status(253),
        lambda: p2.encode_status(1, 0x100),
        lambda: p2.encode_fast_read_status([]),
        lambda: p2.StatusParser(max_length=3),
        lambda: p2.StatusParser(max_length=5000),
    ],
)
def test_invalid_arguments_raise_typed_error(call) -> None:
    with pytest.raises(DynamixelEncodeError):
        call()


def test_reply_helpers_reject_mismatches() -> None:
    with pytest.raises(DynamixelDecodeError):
        p2.decode_ping_reply(p2.StatusPacket(1, 0, h("06 04")))
    with pytest.raises(DynamixelDecodeError):
        p2.check_reply(p2.StatusPacket(1, 0, u32(1)), 1, 2)
    refused = p2.StatusPacket(1, Protocol2ErrorCode.ACCESS)
    assert p2.check_reply(refused, 1, 4) is refused  # §3.3: undefined address → no params
    alert_only = p2.StatusPacket(1, 0x80)
    with pytest.raises(DynamixelDecodeError):  # an alert does not excuse missing data
        p2.check_reply(alert_only, 1, 4)
    sync = p2.SyncRead(132, 4, (1, 2))
    for packets in (
        [p2.StatusPacket(3, 0, u32(0))],
        [p2.StatusPacket(1, 0, u32(0)), p2.StatusPacket(1, 0, u32(0))],
        [p2.StatusPacket(1, 0, h("00"))],
    ):
        with pytest.raises(DynamixelDecodeError):
            p2.decode_sync_read_reply(sync, packets)


# --------------------------------------------------------------------------- parser behaviour


def test_parser_byte_at_a_time_and_counters() -> None:
    wire = h(STATUS_VECTORS[2][1])
    parser = p2.StatusParser()
    events = []
    for i in range(len(wire)):
        events += parser.feed(wire[i : i + 1])
    assert events == [STATUS_VECTORS[2][2]]
    assert (parser.packets, parser.garbage_bytes, parser.bad_checksums, parser.pending) == (
        1,
        0,
        0,
        0,
    )


def test_parser_resyncs_after_bad_crc() -> None:
    good = h(STATUS_VECTORS[3][1])
    bad = bytearray(good)
    bad[8] = 0x01  # error byte changed, CRC not
    parser = p2.StatusParser()
    events = parser.feed(h("00") + bytes(bad) + good)
    assert events == [Garbage(1), BadChecksum(1), Garbage(len(bad)), p2.StatusPacket(1)]
    assert (parser.bad_checksums, parser.garbage_bytes) == (1, 1 + len(bad))


def test_parser_rejects_bad_reserved_id_length_and_instruction() -> None:
    ok = h(STATUS_VECTORS[3][1])
    junk = [
        h("FF FF FD FD 01 04 00 55"),  # stuffed pattern, not a header (reserved = FD)
        h("FF FF FD 00 FD 04 00 55"),  # ID 0xFD
        h("FF FF FD 00 01 03 00 55"),  # LEN 3 is too short for a status packet
        h("FF FF FD 00 01 04 00 02"),  # an instruction, not a status packet
    ]
    for prefix in junk:
        assert p2.StatusParser().feed(prefix + ok) == [Garbage(len(prefix)), p2.StatusPacket(1)]


def test_instruction_parser_ignores_status_packets() -> None:
    events = parse_instructions(h(STATUS_VECTORS[3][1]) + h(INSTRUCTION_VECTORS[0][1]))
    assert events == [Garbage(11), p2.Ping(1)]


def test_raw_and_malformed_instructions() -> None:
    events = parse_instructions(
        p2.RawInstruction(1, 0x9A, h("00")).encode()  # fast bulk read: not implemented
        + p2.RawInstruction(1, p2.Opcode.CLEAR, h("02")).encode()
        + p2.RawInstruction(1, p2.Opcode.BULK_WRITE, h("01 20 00 05 00 A0")).encode()
    )
    assert [type(e) for e in events] == [p2.RawInstruction] * 3
    assert all(e.reason for e in events)


def test_flush_finds_packet_behind_false_long_header() -> None:
    stream = h("FF FF FD 00 05 00 02 55") + h(STATUS_VECTORS[3][1])
    parser = p2.StatusParser()
    assert parser.feed(stream) == []
    assert parser.flush() == [Garbage(8), p2.StatusPacket(1)]
    assert p2.StatusParser(max_length=64).feed(stream) == [Garbage(8), p2.StatusPacket(1)]


# --------------------------------------------------------------------------- properties

any_id = st.integers(0, p2.MAX_ID) | st.just(p2.BROADCAST_ID)
servo_id = st.integers(0, p2.MAX_ID)
byte = st.integers(0, 255)
address = st.integers(0, 0xFFFF)
stuffy_byte = st.sampled_from([0xFF, 0xFD]) | byte
# Data made of header pieces and random bytes, so that packets often need stuffing.
chunks = st.sampled_from([FF_FF_FD, FF_FF_FD, b"\xff", b"\xfd"]) | st.binary(min_size=1, max_size=2)


def stuffy(min_size: int = 0, max_size: int = 24) -> st.SearchStrategy[bytes]:
    def fit(data: bytes) -> bytes:
        return data[:max_size].ljust(min_size, b"\xfd")

    return st.lists(chunks, max_size=max_size).map(b"".join).map(fit)


@st.composite
def sync_writes(draw: st.DrawFn) -> p2.SyncWrite:
    length = draw(st.integers(1, 6))
    items = draw(st.lists(st.tuples(servo_id, stuffy(length, length)), max_size=6))
    return p2.SyncWrite(draw(address), length, tuple(items), draw(any_id))


id_lists = st.lists(servo_id, max_size=8).map(tuple)
instructions = st.one_of(
    st.builds(p2.Ping, any_id),
    st.builds(p2.Read, any_id, address, st.integers(1, 0xFFFF)),
    st.builds(p2.Write, any_id, address, stuffy(1)),
    st.builds(p2.RegWrite, any_id, address, stuffy(1)),
    st.builds(p2.Action, any_id),
    st.builds(p2.FactoryReset, any_id, byte),
    st.builds(p2.Reboot, any_id),
    st.builds(p2.Clear, any_id),
    st.builds(p2.SyncRead, address, st.integers(1, 0xFFFF), id_lists, any_id),
    st.builds(p2.FastSyncRead, address, st.integers(1, 0xFFFF), id_lists, any_id),
    sync_writes(),
    st.builds(
        p2.BulkRead,
        st.lists(st.tuples(servo_id, address, st.integers(1, 0xFFFF)), max_size=6).map(tuple),
        any_id,
    ),
    st.builds(
        p2.BulkWrite,
        st.lists(st.tuples(servo_id, address, stuffy(1, 8)), max_size=5).map(tuple),
        any_id,
    ),
    st.builds(p2.RawInstruction, any_id, byte.filter(lambda c: c not in set(p2.Opcode)), stuffy()),
)
# Mostly ordinary replies; ID 0xFE (an unstuffed Fast Sync Read reply) now and then.
status_id = st.one_of(servo_id, servo_id, servo_id, st.just(p2.BROADCAST_ID))
statuses = st.builds(p2.StatusPacket, status_id, stuffy_byte, stuffy(0, 40))


@st.composite
def damaged_replies(draw: st.DrawFn) -> bytes:
    """A reply cut short, or with one byte changed."""
    wire = bytearray(draw(statuses).encode())
    if draw(st.booleans()):
        return bytes(wire[: draw(st.integers(1, len(wire) - 1))])
    index = draw(st.integers(0, len(wire) - 1))
    wire[index] ^= draw(st.integers(1, 255))
    return bytes(wire)


fragments = st.sampled_from([b"\xff", b"\xff\xff\xfd", b"\xff\xff\xfd\x00", b"\x01", b"\x55"])
garbage = st.one_of(
    st.binary(min_size=1, max_size=30),
    st.lists(fragments, min_size=1, max_size=12).map(b"".join),
    damaged_replies(),
)


def feed_chunks(parser, data: bytes, cuts: list[int]) -> list[object]:
    events: list[object] = []
    points = sorted({c % (len(data) + 1) for c in cuts} | {0, len(data)})
    for start, end in itertools.pairwise(points):
        events += parser.feed(data[start:end])
    return events + parser.flush()


def merge_garbage(events: list[object]) -> list[object]:
    merged: list[object] = []
    for item in events:
        if isinstance(item, Garbage) and merged and isinstance(merged[-1], Garbage):
            merged[-1] = Garbage(merged[-1].size + item.size)
        else:
            merged.append(item)
    return merged


def locate(events: list[object], stream: bytes) -> list[tuple[int, int, object]]:
    """(start, end, packet) of each packet event; checks the events cover the stream."""
    pos, found = 0, []
    for item in events:
        if isinstance(item, Garbage):
            pos += item.size
        elif not isinstance(item, BadChecksum):
            size = 7 + (stream[pos + 5] | stream[pos + 6] << 8)  # this packet's LEN on the wire
            found.append((pos, pos + size, item))
            pos += size
    assert pos == len(stream)
    return found


@given(instructions, st.lists(st.integers(0, 300), max_size=5))
@FAST
def test_instruction_round_trip(instruction, cuts: list[int]) -> None:
    wire = instruction.encode()
    hypothesis.event(f"stuffed: {len(wire) - 10 > len(instruction._params())}")
    assert feed_chunks(p2.InstructionParser(), wire, cuts) == [instruction]


@given(statuses, st.lists(st.integers(0, 300), max_size=5))
@FAST
def test_status_round_trip(packet: p2.StatusPacket, cuts: list[int]) -> None:
    wire = packet.encode()
    hypothesis.event(f"stuffed: {len(wire) - 11 > len(packet.params)}")
    assert feed_chunks(p2.StatusParser(), wire, cuts) == [packet]


@given(
    st.lists(st.one_of(statuses, garbage), max_size=12),
    st.lists(st.integers(0, 2000), max_size=12),
)
@FAST
def test_garbage_stream_recovers_every_packet_not_overlapped(segments, cuts) -> None:
    stream, valid = b"", {}
    for segment in segments:
        if isinstance(segment, p2.StatusPacket):
            wire = segment.encode()
            valid[len(stream)] = (len(stream) + len(wire), segment)
            stream += wire
        else:
            stream += segment
    events = feed_chunks(p2.StatusParser(), stream, cuts)
    assert all(isinstance(e, p2.StatusPacket | Garbage | BadChecksum) for e in events)
    whole = p2.StatusParser()
    assert merge_garbage(events) == merge_garbage(whole.feed(stream) + whole.flush())
    found = locate(events, stream)
    phantoms = [(s, e) for s, e, _ in found if s not in valid]
    hypothesis.event(f"bad checksums: {min(sum(isinstance(e, BadChecksum) for e in events), 2)}")
    for start, end, packet in found:
        if start in valid:
            assert valid[start] == (end, packet)
    for start, (end, packet) in valid.items():
        if not any(s < end and start < e for s, e in phantoms):
            assert (start, end, packet) in found


@given(statuses, st.data())
@FAST
def test_corrupted_byte_never_accepted_with_wrong_content(packet: p2.StatusPacket, data) -> None:
    wire = bytearray(packet.encode())
    index = data.draw(st.integers(0, len(wire) - 1))
    wire[index] ^= data.draw(st.integers(1, 255))
    found = locate(parse_status(bytes(wire)), bytes(wire))
    at_start = [p for s, _, p in found if s == 0]
    if index not in (5, 6):  # CRC-16 catches every single-byte error with the framing intact
        assert at_start == []
    else:  # a new LEN re-frames it: what passes is the same packet or a different data size
        assert all(p == packet or len(p.params) != len(packet.params) for p in at_start)


@given(st.binary(max_size=400), st.lists(st.integers(0, 400), max_size=8))
@FAST
def test_arbitrary_bytes_never_raise(stream: bytes, cuts: list[int]) -> None:
    stream = stream.replace(b"\xff\xff", b"\xff\xff\xfd\x00")  # reach past the header often
    for parser_type, allowed in (
        (p2.StatusParser, p2.StatusPacket),
        (p2.InstructionParser, p2.Instruction),
    ):
        events = feed_chunks(parser_type(), stream, cuts)
        assert all(isinstance(e, allowed | Garbage | BadChecksum) for e in events)
        locate(events, stream)


@given(st.sampled_from([c for c in p2.Opcode if c != p2.Opcode.STATUS]), any_id, stuffy(0, 40))
@FAST
def test_any_params_for_known_opcodes_decode_without_raising(opcode, target, params) -> None:
    raw = p2.RawInstruction(target, opcode, params)
    (decoded,) = parse_instructions(raw.encode())
    assert isinstance(decoded, p2.Instruction)
    assert decoded.encode() == raw.encode()
