"""Dynamixel Protocol 2.0 codec, sans-I/O (bytes in, typed packets out, and back).

Protocol 2.0 is the half-duplex serial protocol of Dynamixel servos with 2.0 firmware
(X series, and MX servos flashed with "MX(2.0)" firmware). A packet is

    FF FF FD | 00 | ID | LEN_L LEN_H | INST | [ERR] | params... | CRC_L CRC_H

Status packets carry INST 0x55 and an error byte (alert bit 0x80 + error number 1-7).
LEN counts everything after itself: INST, ERR, the parameters and the CRC. Addresses and
lengths are 2 bytes, little-endian. Because a packet body may contain the header, the
sender inserts an extra 0xFD after every FF FF FD from INST to the last parameter (byte
stuffing); LEN and the CRC are taken over the stuffed bytes, and the receiver removes the
extra 0xFD after checking the CRC. The CRC is CRC-16 with polynomial 0x8005, initial
value 0, MSB first, no final XOR (CRC-16/BUYPASS), over everything but the CRC itself.
Fast Sync Read replies (status ID 0xFE) are the exception: they are never stuffed.

The module mirrors `protocol1` and is the codec's one namespace: one frozen dataclass per
instruction with `encode()` (accepting anything the wire can carry; from
`protocol2_instructions`), the framing constants, CRC and stuffing (from `protocol2_wire`),
`encode_*` functions for the master side (which also refuse requests no servo would answer
sensibly), `StatusPacket`/`encode_status`, `StatusParser` and `InstructionParser` (never
raise; `flush()` abandons a partial packet), and reply helpers. Register-value helpers are
shared with `protocol1` (from `registers`) and re-exported.
"""


from __future__ import annotations

from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from typing import TypeAlias

from .errors import (
    ALERT_BIT,
    BadChecksum,
    DynamixelDecodeError,
    DynamixelEncodeError,
    Garbage,
    Protocol2Error,
    Protocol2ErrorCode,
)
from .framing import FrameScanner, Verdict
from .protocol2_instructions import (
    Action,
    BulkRead,
    BulkReadItem,
    BulkWrite,
    BulkWriteItem,
    Clear,
    FactoryReset,
    FastSyncRead,
    Instruction,
    Ping,
    RawInstruction,
    Read,
    Reboot,
    RegWrite,
    ResetOption,
    SyncRead,
    SyncWrite,
    SyncWriteItem,
    Write,
    check_group_ids,
    decode_instruction,
)
from .protocol2_wire import (
    BROADCAST_ID,
    HEADER,
    MAX_ID,
    MAX_LENGTH,
    MAX_PACKET_SIZE,
    RESERVED,
    Opcode,
    add_stuffing,
    check_max_length,
    check_servo_id,
    crc16,
    frame,
    remove_stuffing,
    split_frame,
    u16,
)
from .registers import pack_value, unpack_fields, unpack_value
from .validation import check_bytes, check_int, check_nonempty, check_unique

__all__ = [
    "BROADCAST_ID",
    "HEADER",
    "MAX_ID",
    "MAX_LENGTH",
    "MAX_PACKET_SIZE",
    "Action",
    "BadChecksum",
    "BulkRead",
    "BulkReadItem",
    "BulkWrite",
    "BulkWriteItem",
    "Clear",
    "FactoryReset",
    "FastSyncRead",
    "Garbage",
    "Instruction",
    "InstructionEvent",
    "InstructionParser",
    "Opcode",
    "Ping",
    "Protocol2Error",
    "Protocol2ErrorCode",
    "RawInstruction",
    "Read",
    "Reboot",
    "RegWrite",
    "ResetOption",
    "StatusEvent",
    "StatusPacket",
    "StatusParser",
    "SyncRead",
    "SyncWrite",
    "SyncWriteItem",
    "Write",
    "add_stuffing",
    "check_reply",
    "crc16",
    "decode_bulk_read_reply",
    "decode_fast_sync_read_reply",
    "decode_instruction",
    "decode_ping_reply",
    "decode_sync_read_reply",
    "encode_action",
    "encode_bulk_read",
    "encode_bulk_write",
    "encode_clear",
    "encode_factory_reset",
    "encode_fast_read_status",
    "encode_fast_sync_read",
    "encode_ping",
    "encode_read",
    "encode_reboot",
    "encode_reg_write",
    "encode_status",
    "encode_sync_read",
    "encode_sync_write",
    "encode_write",
    "pack_value",
    "remove_stuffing",
    "unpack_fields",
    "unpack_value",
]

# --------------------------------------------------------------------------- encoders


def encode_ping(id: int) -> bytes:
    return Ping(id).encode()


def encode_read(id: int, address: int, length: int) -> bytes:
    if id == BROADCAST_ID:
        raise DynamixelEncodeError("a Read sent to broadcast is not executed")
    return Read(id, address, length).encode()


def encode_write(id: int, address: int, data: bytes) -> bytes:
    return Write(id, address, data).encode()


def encode_reg_write(id: int, address: int, data: bytes) -> bytes:
    return RegWrite(id, address, data).encode()


def encode_action(id: int = BROADCAST_ID) -> bytes:
    return Action(id).encode()


def encode_factory_reset(id: int, option: int = ResetOption.ALL) -> bytes:
    try:
        option = ResetOption(option)
    except ValueError:
        raise DynamixelEncodeError(f"unknown factory reset option {option!r}") from None
    if id == BROADCAST_ID and option == ResetOption.ALL:
        raise DynamixelEncodeError("servos ignore a broadcast Factory Reset of everything")
    return FactoryReset(id, option).encode()


def encode_reboot(id: int) -> bytes:
    return Reboot(id).encode()


def encode_clear(id: int) -> bytes:
    return Clear(id).encode()


def _checked_group(ids: Iterable[int]) -> tuple[int, ...]:
    values = check_group_ids(ids)
    check_nonempty(values)
    check_unique(values)
    return values


def encode_sync_read(address: int, length: int, ids: Iterable[int]) -> bytes:
    """Sync Read: each listed servo answers with its own status packet, in list order."""
    return SyncRead(address, length, _checked_group(ids)).encode()


def encode_fast_sync_read(address: int, length: int, ids: Iterable[int]) -> bytes:
    """Fast Sync Read: one combined reply (see `decode_fast_sync_read_reply`)."""
    return FastSyncRead(address, length, _checked_group(ids)).encode()


def encode_sync_write(
    address: int, length: int, items: Mapping[int, bytes] | Iterable[tuple[int, bytes]]
) -> bytes:
    """Sync Write: `items` maps servo ID to exactly `length` data bytes."""
    packet = SyncWrite(address, length, items)  # type: ignore[arg-type]
    _checked_group(item.id for item in packet.items)
    return packet.encode()


def encode_bulk_read(items: Iterable[tuple[int, int, int]]) -> bytes:
    """Bulk Read: `items` are (id, address, length); replies come back in this order."""
    packet = BulkRead(items)  # type: ignore[arg-type]
    _checked_group(item.id for item in packet.items)
    return packet.encode()


def encode_bulk_write(items: Iterable[tuple[int, int, bytes]]) -> bytes:
    """Bulk Write: `items` are (id, address, data)."""
    packet = BulkWrite(items)  # type: ignore[arg-type]
    _checked_group(item.id for item in packet.items)
    return packet.encode()


# --------------------------------------------------------------------------- status packets


@dataclass(frozen=True, slots=True)
class StatusPacket:
    """A servo's reply. `error` is the raw error byte; see `alert` and `error_code`.

    ID 0xFE is allowed: it is the combined reply to a Fast Sync Read, which is sent
    without byte stuffing (its first device's error byte sits in `error`).
    """

    id: int
    error: int = 0
    params: bytes = b""

    def __post_init__(self) -> None:
        check_servo_id(self.id)
        check_int("error", self.error, 0, 0xFF)
        object.__setattr__(self, "params", check_bytes("params", self.params, 0, MAX_LENGTH))

    @property
    def alert(self) -> bool:
        """The device has a hardware fault (read Hardware Error Status, address 70)."""
        return bool(self.error & ALERT_BIT)

    @property
    def error_code(self) -> Protocol2ErrorCode | int:
        """Result of the instruction; `Protocol2ErrorCode.NONE` if it was processed."""
        return Protocol2Error.from_byte(self.error).code

    @property
    def decoded_error(self) -> Protocol2Error:
        return Protocol2Error.from_byte(self.error)

    def encode(self) -> bytes:
        payload = bytes((self.error,)) + self.params
        return frame(self.id, Opcode.STATUS, payload, stuff=self.id != BROADCAST_ID)


def encode_status(id: int, error: int = 0, params: bytes = b"") -> bytes:
    """A status packet as a servo (or the simulator) sends it."""
    return StatusPacket(id, error, params).encode()


def encode_fast_read_status(replies: Sequence[StatusPacket]) -> bytes:
    """The combined Fast Sync Read reply that the servos build together, for a simulator.

    Each device appends [error, ID, data, CRC], the CRC running over the whole packet
    so far; the last device's CRC is the packet CRC. No byte stuffing.
    """
    check_nonempty(replies)
    length = 1 + sum(len(reply.params) + 4 for reply in replies)
    if 7 + length > MAX_PACKET_SIZE:
        raise DynamixelEncodeError(f"fast read reply of {7 + length} bytes is too long")
    packet = bytearray(HEADER + bytes((RESERVED, BROADCAST_ID)) + u16(length))
    packet.append(Opcode.STATUS)
    for reply in replies:
        packet += bytes((reply.error, check_servo_id(reply.id, broadcast=False))) + reply.params
        packet += u16(crc16(packet))
    return bytes(packet)


# --------------------------------------------------------------------------- stream parsing

StatusEvent: TypeAlias = StatusPacket | Garbage | BadChecksum
InstructionEvent: TypeAlias = Instruction | Garbage | BadChecksum


class StatusParser(FrameScanner[StatusPacket]):
    """Master side: bytes from the bus → `StatusPacket`, `Garbage`, `BadChecksum` events.

    `max_length` bounds LEN; lower it to what your requests can produce to resynchronise
    faster after a false header.
    """

    _header = HEADER

    def __init__(self, max_length: int = MAX_LENGTH) -> None:
        super().__init__()
        self._max_length = check_max_length(max_length)

    def _try_frame(
        self, buf: bytearray, pos: int
    ) -> Verdict | BadChecksum | tuple[StatusPacket, int]:
        split = split_frame(buf, pos, status=True, max_length=self._max_length)
        if not isinstance(split, tuple):
            return split
        servo_id, _, payload, size = split
        return StatusPacket(servo_id, payload[0], payload[1:]), size


class InstructionParser(FrameScanner[Instruction]):
    """Servo (simulator) side: bytes from the master → typed instructions and error reports.

    Frames whose content is not understood come out as `RawInstruction`; status packets
    (INST 0x55) are not instructions and count as garbage.
    """

    _header = HEADER

    def __init__(self, max_length: int = MAX_LENGTH) -> None:
        super().__init__()
        self._max_length = check_max_length(max_length)

    def _try_frame(
        self, buf: bytearray, pos: int
    ) -> Verdict | BadChecksum | tuple[Instruction, int]:
        split = split_frame(buf, pos, status=False, max_length=self._max_length)
        if not isinstance(split, tuple):
            return split
        servo_id, code, params, size = split
        return decode_instruction(servo_id, code, params), size


# --------------------------------------------------------------------------- reply helpers


def check_reply(packet: StatusPacket, id: int, length: int | None = None) -> StatusPacket:
    """Return `packet` if it answers servo `id` with `length` data bytes, else raise.

    A reply with a non-zero error number and no data is accepted (look at
    `packet.error_code`); data of the wrong size is not. Raises `DynamixelDecodeError`.
    """
    if packet.id != id:
        raise DynamixelDecodeError(f"reply from id {packet.id}, expected id {id}")
    failed_without_data = packet.error_code != Protocol2ErrorCode.NONE and not packet.params
    if length is not None and len(packet.params) != length and not failed_without_data:
        raise DynamixelDecodeError(
            f"reply from id {id} has {len(packet.params)} data bytes, expected {length}"
        )
    return packet


def decode_ping_reply(packet: StatusPacket) -> tuple[int, int]:
    """(model number, firmware version) from a ping reply."""
    if len(packet.params) != 3:
        raise DynamixelDecodeError(f"ping reply has {len(packet.params)} data bytes, expected 3")
    return unpack_value(packet.params[:2]), packet.params[2]


def _match_replies(
    expected: Mapping[int, int], packets: Iterable[StatusPacket]
) -> dict[int, StatusPacket]:
    replies: dict[int, StatusPacket] = {}
    for packet in packets:
        if packet.id not in expected:
            raise DynamixelDecodeError(f"reply from id {packet.id}, which was not asked")
        if packet.id in replies:
            raise DynamixelDecodeError(f"second reply from id {packet.id}")
        replies[packet.id] = check_reply(packet, packet.id, expected[packet.id])
    return replies


def decode_sync_read_reply(
    request: SyncRead, packets: Iterable[StatusPacket]
) -> dict[int, StatusPacket]:
    """Match the status packets of a Sync Read to its IDs (servos that did not answer are
    absent). A stranger, a repeat or data of the wrong size raises `DynamixelDecodeError`."""
    return _match_replies(dict.fromkeys(request.ids, request.length), packets)


def decode_bulk_read_reply(
    request: BulkRead, packets: Iterable[StatusPacket]
) -> dict[int, StatusPacket]:
    """Match the status packets of a Bulk Read to its entries, as `decode_sync_read_reply`."""
    expected: dict[int, int] = {}
    for item in request.items:
        expected.setdefault(item.id, item.length)
    return _match_replies(expected, packets)


def decode_fast_sync_read_reply(
    request: FastSyncRead, packet: StatusPacket
) -> dict[int, StatusPacket]:
    """Split the combined Fast Sync Read reply into one `StatusPacket` per servo.

    Checks the layout, the IDs (in request order) and every per-device running CRC (the
    parser has already checked the last one). Raises `DynamixelDecodeError`.
    """
    if packet.id != BROADCAST_ID:
        raise DynamixelDecodeError(f"fast sync read reply from id {packet.id}, expected 0xFE")
    stride = request.length + 4  # error, id, data, crc
    length = 1 + stride * len(request.ids)
    raw = HEADER + bytes((RESERVED, BROADCAST_ID)) + u16(length) + bytes((Opcode.STATUS,))
    raw += bytes((packet.error,)) + packet.params
    if len(raw) != 8 + stride * len(request.ids) - 2:
        raise DynamixelDecodeError(
            f"fast sync read reply of {len(raw)} bytes does not fit {len(request.ids)} servos"
        )
    replies: dict[int, StatusPacket] = {}
    for index, servo_id in enumerate(request.ids):
        start = 8 + index * stride
        data_end = start + 2 + request.length
        if raw[start + 1] != servo_id:
            raise DynamixelDecodeError(f"fast sync read block {index} is from id {raw[start + 1]}")
        last = index == len(request.ids) - 1
        if not last and crc16(raw[:data_end]) != unpack_value(raw[data_end : data_end + 2]):
            raise DynamixelDecodeError(f"fast sync read block of id {servo_id} has a bad CRC")
        replies[servo_id] = StatusPacket(servo_id, raw[start], raw[start + 2 : data_end])
    return replies
