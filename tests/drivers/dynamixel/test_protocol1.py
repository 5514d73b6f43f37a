"""Dynamixel Protocol 1.0 codec: reference vectors, validation, parser resync, properties.

Reference vectors are the example packets of /work/shared/reference/dynamixel.md §4
(restated from the ROBOTIS Protocol 1.0 e-manual).
"""

from __future__ import annotations

import itertools

import hypothesis
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from drivers.dynamixel import protocol1 as p1
from drivers.dynamixel.errors import (
    BadChecksum,
    DynamixelDecodeError,
    DynamixelEncodeError,
    Garbage,
    Protocol1Error,
)

h = bytes.fromhex
FAST = settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])


def parse_status(data: bytes) -> list[object]:
    parser = p1.StatusParser()
    return parser.feed(data) + parser.flush()


def parse_instructions(data: bytes) -> list[object]:
    parser = p1.InstructionParser()
    return parser.feed(data) + parser.flush()


# --------------------------------------------------------------------------- reference vectors

# (name, wire bytes, encoder output, typed instruction), all from reference §4.
INSTRUCTION_VECTORS = [
    # §4 checksum example: ID 1, LEN 5, INST 3 (write), params 0C 64 AA -> CHK DC
    (
        "write-checksum-example",
        "FF FF 01 05 03 0C 64 AA DC",
        lambda: p1.encode_write(1, 0x0C, h("64 AA")),
        p1.Write(1, 0x0C, h("64 AA")),
    ),
    # §4 "Other examples": ping ID 1
    ("ping", "FF FF 01 02 01 FB", lambda: p1.encode_ping(1), p1.Ping(1)),
    # §4 "Other examples": read temperature (addr 0x2B, 1 byte) of ID 1
    (
        "read-temperature",
        "FF FF 01 04 02 2B 01 CC",
        lambda: p1.encode_read(1, 0x2B, 1),
        p1.Read(1, 0x2B, 1),
    ),
    # §4 Bulk Read example: ID 1 reads 2 bytes at 0x1E, ID 2 reads 2 bytes at 0x24
    (
        "bulk-read",
        "FF FF FE 09 92 00 02 01 1E 02 02 24 1D",
        lambda: p1.encode_bulk_read([(1, 0x1E, 2), (2, 0x24, 2)]),
        p1.BulkRead(((1, 0x1E, 2), (2, 0x24, 2))),
    ),
    # §4 Sync Write example: 4 bytes at 0x1E to ID 0 and ID 1
    (
        "sync-write",
        "FF FF FE 0E 83 1E 04 00 10 00 50 01 01 20 02 60 03 67",
        lambda: p1.encode_sync_write(0x1E, 4, {0: h("10 00 50 01"), 1: h("20 02 60 03")}),
        p1.SyncWrite(0x1E, 4, ((0, h("10 00 50 01")), (1, h("20 02 60 03")))),
    ),
]

# (name, wire bytes, status packet), all from reference §4.
STATUS_VECTORS = [
    ("ping-reply", "FF FF 01 02 00 FC", p1.StatusPacket(1, 0, b"")),  # §4 other examples
    ("read-temperature-reply", "FF FF 01 03 00 20 DB", p1.StatusPacket(1, 0, h("20"))),  # §4
    ("bulk-read-reply-1", "FF FF 01 04 00 00 80 7A", p1.StatusPacket(1, 0, h("00 80"))),  # §4
    ("bulk-read-reply-2", "FF FF 02 04 00 00 80 79", p1.StatusPacket(2, 0, h("00 80"))),  # §4
]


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
def test_status_vectors(wire: str, packet: p1.StatusPacket) -> None:
    assert p1.encode_status(packet.id, packet.error, packet.params) == h(wire)
    assert parse_status(h(wire)) == [packet]


def test_checksum_example_sum() -> None:
    # §4: sum of ID..params is 0x123, NOT of the low byte is 0xDC.
    assert p1.checksum(h("01 05 03 0C 64 AA")) == 0xDC


def test_reference_values_decode() -> None:
    # §4: temperature reply carries 0x20 = 32 °C; bulk reply data 00 80 = 0x8000.
    (temp,) = parse_status(h("FF FF 01 03 00 20 DB"))
    assert p1.unpack_value(temp.params) == 32
    request = p1.BulkRead(((1, 0x1E, 2), (2, 0x24, 2)))
    replies = parse_status(h("FF FF 01 04 00 00 80 7A FF FF 02 04 00 00 80 79"))
    decoded = p1.decode_bulk_read_reply(request, replies)
    assert list(decoded) == [1, 2]
    assert {k: p1.unpack_value(v.params) for k, v in decoded.items()} == {1: 0x8000, 2: 0x8000}


def test_error_byte_bits() -> None:
    # §4: 0x24 means overload and overheating; bit 7 is unused.
    error = Protocol1Error(0x24)
    assert error == Protocol1Error.OVERLOAD | Protocol1Error.OVERHEATING
    assert error.is_device_fault
    assert not Protocol1Error.ANGLE_LIMIT.is_device_fault
    bits = [
        Protocol1Error.INPUT_VOLTAGE,
        Protocol1Error.ANGLE_LIMIT,
        Protocol1Error.OVERHEATING,
        Protocol1Error.RANGE,
        Protocol1Error.CHECKSUM,
        Protocol1Error.OVERLOAD,
        Protocol1Error.INSTRUCTION,
    ]
    assert [int(b) for b in bits] == [1 << i for i in range(7)]
    (reply,) = parse_status(p1.encode_status(3, 0x24, h("01")))
    assert reply.error == Protocol1Error.OVERLOAD | Protocol1Error.OVERHEATING
    assert isinstance(reply.error, Protocol1Error)


# --------------------------------------------------------------------------- other encoders


def test_reg_write_action_factory_reset() -> None:
    # Hand-computed (not in the reference): 01+05+04+1E+00+02 = 0x2A, NOT -> D5.
    assert p1.encode_reg_write(1, 30, h("00 02")) == h("FF FF 01 05 04 1E 00 02 D5")
    assert p1.encode_action() == h("FF FF FE 02 05 FA")
    assert p1.encode_factory_reset(1) == h("FF FF 01 02 06 F6")
    assert parse_instructions(p1.encode_action()) == [p1.Action()]


def test_raw_and_malformed_instructions() -> None:
    # An unknown code, and a known code with impossible parameters, both stay framed.
    unknown = p1.RawInstruction(1, 0x42, h("01 02")).encode()
    short_read = p1.RawInstruction(1, p1.Opcode.READ, h("2B")).encode()
    events = parse_instructions(unknown + short_read)
    assert events == [p1.RawInstruction(1, 0x42, h("01 02")), p1.RawInstruction(1, 2, h("2B"))]
    assert events[0].reason == "unknown instruction"
    assert "parameter" in events[1].reason


# --------------------------------------------------------------------------- validation


@pytest.mark.parametrize(
    "call",
    [
        lambda: p1.encode_ping(255),
        lambda: p1.encode_ping(-1),
        lambda: p1.encode_ping(True),
        lambda: p1.encode_read(p1.BROADCAST_ID, 0, 1),  # broadcast read is never answered
        lambda: p1.encode_read(1, 256, 1),
        lambda: p1.encode_read(1, 0, 0),
        lambda: p1.encode_read(1, 0, 254),  # reply would not fit
        lambda: p1.encode_write(1, 0, b""),
        lambda: p1.encode_write(1, 0, bytes(253)),
        lambda: p1.encode_write(1, 0, "text"),
        lambda: p1.encode_sync_write(30, 2, {1: b"\x00"}),  # wrong data size
        lambda: p1.encode_sync_write(30, 2, {}),  # empty group
        lambda: p1.encode_sync_write(30, 2, [(1, b"\x00\x00"), (1, b"\x00\x00")]),
        lambda: p1.encode_sync_write(30, 2, {254: b"\x00\x00"}),  # broadcast inside a group
        lambda: p1.encode_sync_write(30, 4, {i: bytes(4) for i in range(60)}),  # too long
        lambda: p1.encode_bulk_read([(1, 30, 2), (1, 36, 2)]),
        lambda: p1.encode_bulk_read([(1, 30)]),
        lambda: p1.encode_bulk_read(5),
        lambda: p1.encode_status(254),
        lambda: p1.encode_status(1, 0x80),  # bit 7 is always 0
        lambda: p1.StatusParser(max_length=1),
    ],
)
def test_invalid_arguments_raise_typed_error(call) -> None:
    with pytest.raises(DynamixelEncodeError):
        call()


def test_encode_error_is_value_error() -> None:
    assert issubclass(DynamixelEncodeError, ValueError)


def test_dataclass_accepts_what_the_wire_carries() -> None:
    # A simulator must see a broadcast read or a duplicate bulk-read ID as sent.
    assert p1.Read(p1.BROADCAST_ID, 0, 1).encode()[2] == 0xFE
    dup = p1.BulkRead(((1, 30, 2), (1, 36, 2)))
    assert parse_instructions(dup.encode()) == [dup]


# --------------------------------------------------------------------------- register values


def test_pack_unpack_values() -> None:
    assert p1.pack_value(0x1234, 2) == h("34 12")
    assert p1.pack_value(-2, 4, signed=True) == h("FE FF FF FF")
    assert p1.unpack_value(h("FE FF FF FF"), signed=True) == -2
    assert p1.unpack_value(h("FE FF FF FF")) == 0xFFFFFFFE
    assert p1.unpack_value(h("7F")) == 127
    with pytest.raises(DynamixelEncodeError):
        p1.pack_value(256, 1)
    with pytest.raises(DynamixelEncodeError):
        p1.pack_value(-1, 2)
    with pytest.raises(DynamixelEncodeError):
        p1.pack_value(1, 3)
    with pytest.raises(DynamixelDecodeError):
        p1.unpack_value(h("00 00 00"))


def test_unpack_fields() -> None:
    block = h("00 08 64 00 FF 03 7B 2A")  # position, speed, load, voltage, temp from 36
    fields = {"position": (36, 2), "speed": (38, 2), "load": (40, 2), "temp": (43, 1)}
    assert p1.unpack_fields(block, 36, fields) == {
        "position": 2048,
        "speed": 100,
        "load": 1023,
        "temp": 42,
    }
    with pytest.raises(DynamixelDecodeError):
        p1.unpack_fields(block, 36, {"beyond": (44, 1)})


@given(st.integers(0, 2**32 - 1), st.sampled_from([1, 2, 4]))
@FAST
def test_value_round_trip(value: int, size: int) -> None:
    value %= 1 << (8 * size)
    assert p1.unpack_value(p1.pack_value(value, size)) == value
    signed = value - (1 << (8 * size)) if value >> (8 * size - 1) else value
    assert p1.unpack_value(p1.pack_value(signed, size, signed=True), signed=True) == signed


# --------------------------------------------------------------------------- reply helpers


def test_check_reply() -> None:
    ok = p1.StatusPacket(1, 0, h("00 08"))
    assert p1.check_reply(ok, 1, 2) is ok
    with pytest.raises(DynamixelDecodeError):
        p1.check_reply(ok, 2, 2)
    with pytest.raises(DynamixelDecodeError):
        p1.check_reply(ok, 1, 4)
    refused = p1.StatusPacket(1, Protocol1Error.INSTRUCTION, b"")
    assert p1.check_reply(refused, 1, 2) is refused  # error without data: caller looks at bits


def test_decode_bulk_read_reply_rejects_mismatches() -> None:
    request = p1.BulkRead(((1, 36, 2), (2, 36, 4)))
    assert p1.decode_bulk_read_reply(request, [p1.StatusPacket(1, 0, h("00 08"))]) == {
        1: p1.StatusPacket(1, 0, h("00 08"))
    }
    bad = [
        [p1.StatusPacket(3, 0, h("00 08"))],
        [p1.StatusPacket(1, 0, h("00 08")), p1.StatusPacket(1, 0, h("00 08"))],
        [p1.StatusPacket(2, 0, h("00 08"))],
    ]
    for packets in bad:
        with pytest.raises(DynamixelDecodeError):
            p1.decode_bulk_read_reply(request, packets)


# --------------------------------------------------------------------------- parser behaviour


def test_parser_byte_at_a_time() -> None:
    wire = h("FF FF 01 03 00 20 DB")
    parser = p1.StatusParser()
    events = []
    for i in range(len(wire)):
        events += parser.feed(wire[i : i + 1])
        assert parser.pending == (i + 1) % len(wire)
    assert events == [p1.StatusPacket(1, 0, h("20"))]
    assert (parser.packets, parser.garbage_bytes, parser.bad_checksums) == (1, 0, 0)


def test_parser_resyncs_after_bad_checksum_one_byte_at_a_time() -> None:
    good = h("FF FF 01 03 00 20 DB")
    bad = h("FF FF 01 03 00 21 DB")  # data changed, checksum not
    events = parse_status(h("00 13") + bad + good)
    assert events == [Garbage(2), BadChecksum(1), Garbage(len(bad)), p1.StatusPacket(1, 0, h("20"))]


def test_parser_skips_false_ff_and_invalid_ids() -> None:
    # FF FF FF ... : the first candidate has ID 0xFF and is dropped by one byte only.
    assert parse_status(h("FF") + h("FF FF 01 02 00 FC")) == [Garbage(1), p1.StatusPacket(1)]
    # ID 0xFE is not a status ID, LEN 1 is too short, ERR 0x80 has the unused bit 7:
    # all are skipped without waiting for their checksum.
    stream = h("FF FF FE 02 00") + h("FF FF 01 01 00") + h("FF FF 01 02 80")
    assert p1.StatusParser().feed(stream + h("FF FF 01 02 00 FC")) == [
        Garbage(15),
        p1.StatusPacket(1),
    ]


def test_flush_finds_packet_behind_false_long_header() -> None:
    # A false header claiming LEN 200 hides a real reply until the caller gives up waiting.
    stream = h("FF FF 05 C8 00") + h("FF FF 01 02 00 FC")
    parser = p1.StatusParser()
    assert parser.feed(stream) == []
    assert parser.pending == len(stream)
    assert parser.flush() == [Garbage(5), p1.StatusPacket(1)]
    assert parser.pending == 0


def test_phantom_packet_is_accounted_for() -> None:
    # The limit of Protocol 1.0: no stuffing and an 8-bit checksum. A cut-off reply whose
    # LEN reaches into the next reply passes the checksum 1 time in 256 (here by
    # construction) and swallows that reply; the events still account for every byte,
    # and check_reply (expected id/length) rejects the phantom.
    cut_off = h("FF FF F7 06 00")
    real = h("FF FF 02 02 00 FB")
    events = parse_status(cut_off + real)
    phantom = p1.StatusPacket(0xF7, 0, h("FF FF 02 02"))
    assert events == [phantom, Garbage(1)]
    with pytest.raises(DynamixelDecodeError):
        p1.check_reply(phantom, 2, 0)


def test_lower_max_length_resyncs_without_flush() -> None:
    stream = h("FF FF 05 C8 00") + h("FF FF 01 02 00 FC")
    assert p1.StatusParser(max_length=10).feed(stream) == [Garbage(5), p1.StatusPacket(1)]


# --------------------------------------------------------------------------- properties

any_id = st.integers(0, p1.BROADCAST_ID)
servo_id = st.integers(0, p1.MAX_ID)
byte = st.integers(0, 255)


@st.composite
def sync_writes(draw: st.DrawFn) -> p1.SyncWrite:
    length = draw(st.integers(1, 6))
    data = st.binary(min_size=length, max_size=length)
    items = draw(st.lists(st.tuples(servo_id, data), max_size=6))
    return p1.SyncWrite(draw(byte), length, tuple(items), draw(any_id))


instructions = st.one_of(
    st.builds(p1.Ping, any_id),
    st.builds(p1.Read, any_id, byte, st.integers(1, p1.MAX_PARAMS)),
    st.builds(p1.Write, any_id, byte, st.binary(min_size=1, max_size=40)),
    st.builds(p1.RegWrite, any_id, byte, st.binary(min_size=1, max_size=40)),
    st.builds(p1.Action, any_id),
    st.builds(p1.FactoryReset, any_id),
    sync_writes(),
    st.builds(
        p1.BulkRead,
        st.lists(st.tuples(servo_id, byte, st.integers(1, 253)), max_size=8).map(tuple),
        any_id,
    ),
    st.builds(
        p1.RawInstruction,
        any_id,
        byte.filter(lambda c: c not in set(p1.Opcode)),
        st.binary(max_size=30),
    ),
)
statuses = st.builds(p1.StatusPacket, servo_id, st.integers(0, 0x7F), st.binary(max_size=40))


@st.composite
def damaged_replies(draw: st.DrawFn) -> bytes:
    """A reply cut short, or with one byte changed: what a collision leaves on the line."""
    wire = bytearray(draw(statuses).encode())
    if draw(st.booleans()):
        return bytes(wire[: draw(st.integers(1, len(wire) - 1))])
    index = draw(st.integers(0, len(wire) - 1))
    wire[index] ^= draw(st.integers(1, 255))
    return bytes(wire)


# Realistic line noise: random bytes, header-like fragments, cut-off or damaged replies.
fragments = st.sampled_from([b"\xff", b"\xff\xff", b"\x01", b"\x02", b"\x00"])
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
    for event in events:
        if isinstance(event, Garbage) and merged and isinstance(merged[-1], Garbage):
            merged[-1] = Garbage(merged[-1].size + event.size)
        else:
            merged.append(event)
    return merged


def locate(events: list[object], stream: bytes) -> list[tuple[int, int, object]]:
    """(start, end, packet) of each packet event; checks the events cover the stream."""
    pos, found = 0, []
    for event in events:
        if isinstance(event, Garbage):
            pos += event.size
        elif not isinstance(event, BadChecksum):
            size = 4 + stream[pos + 3]  # what this packet's LEN byte says on the wire
            found.append((pos, pos + size, event))
            pos += size
    assert pos == len(stream)
    return found


@given(instructions, st.lists(st.integers(0, 300), max_size=5))
@FAST
def test_instruction_round_trip(instruction, cuts: list[int]) -> None:
    wire = instruction.encode()
    assert feed_chunks(p1.InstructionParser(), wire, cuts) == [instruction]


@given(statuses, st.lists(st.integers(0, 300), max_size=5))
@FAST
def test_status_round_trip(packet: p1.StatusPacket, cuts: list[int]) -> None:
    assert feed_chunks(p1.StatusParser(), packet.encode(), cuts) == [packet]


@given(
    st.lists(st.one_of(statuses, garbage), max_size=12),
    st.lists(st.integers(0, 2000), max_size=12),
)
@FAST
def test_garbage_stream_recovers_every_packet_not_overlapped(segments, cuts) -> None:
    stream, valid = b"", {}
    for segment in segments:
        if isinstance(segment, p1.StatusPacket):
            wire = segment.encode()
            valid[len(stream)] = (len(stream) + len(wire), segment)
            stream += wire
        else:
            stream += segment
    events = feed_chunks(p1.StatusParser(), stream, cuts)
    assert all(isinstance(e, p1.StatusPacket | Garbage | BadChecksum) for e in events)
    # Chunking changes only how garbage is grouped.
    whole = p1.StatusParser()
    assert merge_garbage(events) == merge_garbage(whole.feed(stream) + whole.flush())
    found = locate(events, stream)
    phantoms = [(s, e) for s, e, _ in found if s not in valid]
    hypothesis.event(f"phantoms: {min(len(phantoms), 1)}")
    hypothesis.event(f"bad checksums: {min(sum(isinstance(e, BadChecksum) for e in events), 2)}")
    for start, end, packet in found:
        if start in valid:
            assert valid[start] == (end, packet)
    for start, (end, packet) in valid.items():
        if not any(s < end and start < e for s, e in phantoms):
            assert (start, end, packet) in found


@given(statuses, st.data())
@FAST
def test_corrupted_byte_never_accepted_with_wrong_content(packet: p1.StatusPacket, data) -> None:
    wire = bytearray(packet.encode())
    index = data.draw(st.integers(0, len(wire) - 1))
    wire[index] ^= data.draw(st.integers(1, 255))
    found = locate(parse_status(bytes(wire)), bytes(wire))
    at_start = [p for s, _, p in found if s == 0]
    assert packet not in [p for _, _, p in found]
    if index != 3:  # checksum catches every single-byte change with the framing intact
        assert at_start == []
    else:  # a new LEN re-frames the packet; whatever passes has a different data size
        assert all(len(p.params) != len(packet.params) for p in at_start)


@given(st.binary(max_size=400), st.lists(st.integers(0, 400), max_size=8))
@FAST
def test_arbitrary_bytes_never_raise(stream: bytes, cuts: list[int]) -> None:
    for parser_type, allowed in (
        (p1.StatusParser, p1.StatusPacket),
        (p1.InstructionParser, p1.Instruction),
    ):
        events = feed_chunks(parser_type(), stream, cuts)
        assert all(isinstance(e, allowed | Garbage | BadChecksum) for e in events)
        locate(events, stream)


@given(st.sampled_from(list(p1.Opcode)), any_id, st.binary(max_size=60))
@FAST
def test_any_params_for_known_opcodes_decode_without_raising(opcode, target, params) -> None:
    (event,) = parse_instructions(p1.RawInstruction(target, opcode, params).encode())
    assert isinstance(event, p1.Instruction)
    assert event.encode() == p1.RawInstruction(target, opcode, params).encode()
