"""Dynamixel Protocol 1.0 codec, sans-I/O (bytes in, typed packets out, and back).

Protocol 1.0 is the half-duplex serial protocol of Dynamixel servos with 1.0 firmware; the
Bento Arm's MX servos speak it. The master sends an instruction packet

    FF FF | ID | LEN | INST | params... | CHK

and the addressed servo answers with a status packet of the same shape in which INST is
replaced by an error bit field (`Protocol1Error`). LEN counts INST/ERR, the parameters and
CHK. CHK is the bitwise NOT of the low byte of the sum of every byte from ID to the last
parameter. There is no byte stuffing, so a receiver resynchronises by trying every FF FF
and letting the length bounds and the 8-bit checksum decide.

Nothing here does I/O or keeps time. This module is the codec's one namespace (the bus and
the simulator use it as such); the pieces:

* register values: `pack_value`, `unpack_value`, `unpack_fields` (little-endian; from
  `registers`, shared with Protocol 2.0);
* framing: the constants, `checksum` (from `protocol1_wire`);
* instructions: one frozen dataclass per instruction (`Ping`, `Read`, `Write`, `RegWrite`,
  `Action`, `FactoryReset`, `SyncWrite`, `BulkRead`, and `RawInstruction` for anything
  else), each with `encode()` (from `protocol1_instructions`). A dataclass accepts anything
  the wire can carry, so a simulator sees exactly what a client sent; the `encode_*`
  functions here are the master-side API and also refuse requests no servo would answer
  sensibly (a broadcast Read, duplicate IDs in a group instruction, an empty group);
* status packets: `StatusPacket` and `encode_status`;
* stream parsers: `StatusParser` (master side) and `InstructionParser` (simulator side).
  `feed(data)` returns typed events and never raises; `flush()` gives up on a partial
  packet (call it on a reply timeout or an inter-byte gap) and drains the buffer;
* reply helpers: `check_reply`, `decode_bulk_read_reply`.

Invalid arguments raise `DynamixelEncodeError` (a `ValueError`).
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from typing import TypeAlias

from .errors import (
    BadChecksum,
    DynamixelDecodeError,
    DynamixelEncodeError,
    Garbage,
    Protocol1Error,
)
from .framing import FrameScanner, Verdict
from .protocol1_instructions import (
    Action,
    BulkRead,
    BulkReadItem,
    FactoryReset,
    Instruction,
    Ping,
    RawInstruction,
    Read,
    RegWrite,
    SyncWrite,
    SyncWriteItem,
    Write,
    decode_instruction,
)
from .protocol1_wire import (
    BROADCAST_ID,
    HEADER,
    MAX_ERROR,
    MAX_ID,
    MAX_LENGTH,
    MAX_PARAMS,
    Opcode,
    check_max_length,
    check_servo_id,
    checksum,
    frame,
    split_frame,
)
from .registers import pack_value, unpack_fields, unpack_value
from .validation import check_bytes, check_int, check_nonempty, check_unique

__all__ = [
    "BROADCAST_ID",
    "HEADER",
    "MAX_ERROR",
    "MAX_ID",
    "MAX_LENGTH",
    "MAX_PARAMS",
    "Action",
    "BadChecksum",
    "BulkRead",
    "BulkReadItem",
    "FactoryReset",
    "Garbage",
    "Instruction",
    "InstructionEvent",
    "InstructionParser",
    "Opcode",
    "Ping",
    "Protocol1Error",
    "RawInstruction",
    "Read",
    "RegWrite",
    "StatusEvent",
    "StatusPacket",
    "StatusParser",
    "SyncWrite",
    "SyncWriteItem",
    "Write",
    "check_reply",
    "checksum",
    "decode_bulk_read_reply",
    "decode_instruction",
    "encode_action",
    "encode_bulk_read",
    "encode_factory_reset",
    "encode_ping",
    "encode_read",
    "encode_reg_write",
    "encode_status",
    "encode_sync_write",
    "encode_write",
    "pack_value",
    "unpack_fields",
    "unpack_value",
]

# --------------------------------------------------------------------------- encoders


def encode_ping(id: int) -> bytes:
    return Ping(id).encode()


def encode_read(id: int, address: int, length: int) -> bytes:
    if id == BROADCAST_ID:
        raise DynamixelEncodeError("a Read sent to broadcast is never answered")
    return Read(id, address, length).encode()


def encode_write(id: int, address: int, data: bytes) -> bytes:
    return Write(id, address, data).encode()


def encode_reg_write(id: int, address: int, data: bytes) -> bytes:
    return RegWrite(id, address, data).encode()


def encode_action(id: int = BROADCAST_ID) -> bytes:
    return Action(id).encode()


def encode_factory_reset(id: int) -> bytes:
    return FactoryReset(id).encode()


def encode_sync_write(
    address: int, length: int, items: Mapping[int, bytes] | Iterable[tuple[int, bytes]]
) -> bytes:
    """Sync Write: `items` maps servo ID to exactly `length` data bytes."""
    packet = SyncWrite(address, length, items)  # type: ignore[arg-type]
    check_nonempty(packet.items)
    check_unique(item.id for item in packet.items)
    return packet.encode()


def encode_bulk_read(items: Iterable[tuple[int, int, int]]) -> bytes:
    """Bulk Read: `items` are (id, address, length); replies come back in this order."""
    packet = BulkRead(items)  # type: ignore[arg-type]
    check_nonempty(packet.items)
    check_unique(item.id for item in packet.items)
    return packet.encode()


# --------------------------------------------------------------------------- status packets


_NO_ERROR = Protocol1Error(0)


@dataclass(frozen=True, slots=True)
class StatusPacket:
    """A servo's reply: its ID, the error bits and the data (empty unless it was a read)."""

    id: int
    error: Protocol1Error = _NO_ERROR
    params: bytes = b""

    def __post_init__(self) -> None:
        check_servo_id(self.id, broadcast=False)
        error = check_int("error", self.error, 0, MAX_ERROR)
        object.__setattr__(self, "error", Protocol1Error(error))
        object.__setattr__(self, "params", check_bytes("params", self.params, 0, MAX_PARAMS))

    def encode(self) -> bytes:
        return frame(self.id, int(self.error), self.params)


def encode_status(id: int, error: int = 0, params: bytes = b"") -> bytes:
    """A status packet as a servo (or the simulator) sends it."""
    return StatusPacket(id, error, params).encode()  # type: ignore[arg-type]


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
        servo_id, error, params, size = split
        return StatusPacket(servo_id, Protocol1Error(error), params), size


class InstructionParser(FrameScanner[Instruction]):
    """Servo (simulator) side: bytes from the master → typed instructions and error reports.

    Frames whose content is not understood come out as `RawInstruction`.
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

    A reply that sets error bits and carries no data is accepted (look at `packet.error`);
    data of the wrong size is not. Raises `DynamixelDecodeError`.
    """
    if packet.id != id:
        raise DynamixelDecodeError(f"reply from id {packet.id}, expected id {id}")
    error_without_data = bool(packet.error) and not packet.params
    if length is not None and len(packet.params) != length and not error_without_data:
        raise DynamixelDecodeError(
            f"reply from id {id} has {len(packet.params)} data bytes, expected {length}"
        )
    return packet


def decode_bulk_read_reply(
    request: BulkRead, packets: Iterable[StatusPacket]
) -> dict[int, StatusPacket]:
    """Match the status packets of a Bulk Read to its entries, keyed by servo ID.

    Servos that did not answer are absent; a reply from a servo not in the request, a
    second reply from one servo, or data of the wrong size raises `DynamixelDecodeError`.
    """
    expected: dict[int, int] = {}
    for item in request.items:
        expected.setdefault(item.id, item.length)  # MX: a repeated ID's first entry counts
    replies: dict[int, StatusPacket] = {}
    for packet in packets:
        if packet.id not in expected:
            raise DynamixelDecodeError(f"reply from id {packet.id}, which was not asked")
        if packet.id in replies:
            raise DynamixelDecodeError(f"second reply from id {packet.id}")
        replies[packet.id] = check_reply(packet, packet.id, expected[packet.id])
    return replies
