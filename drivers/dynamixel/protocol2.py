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

The module mirrors `protocol1`: one frozen dataclass per instruction with `encode()`
(accepting anything the wire can carry), `encode_*` functions for the master side (which
also refuse requests no servo would answer sensibly), `StatusPacket`/`encode_status`,
`StatusParser` and `InstructionParser` (never raise; `flush()` abandons a partial packet),
and reply helpers. Register-value helpers are shared with `protocol1` and re-exported.
"""

from __future__ import annotations

import enum
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import ClassVar, NamedTuple, TypeAlias

from .errors import (
    ALERT_BIT,
    BadChecksum,
    DynamixelDecodeError,
    DynamixelEncodeError,
    Garbage,
    Protocol2Error,
    Protocol2ErrorCode,
)
from .protocol1 import (
    _check_bytes,
    _check_id,
    _check_int,
    _check_nonempty,
    _check_unique,
    _expect_params,
    _FrameScanner,
    _tuples,
    _Verdict,
    pack_value,
    unpack_fields,
    unpack_value,
)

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

HEADER = b"\xff\xff\xfd"
_RESERVED = 0x00
BROADCAST_ID = 0xFE
MAX_ID = 0xFC  # 252: 0xFD and 0xFF are never IDs
MAX_PACKET_SIZE = 1024  # the SDK refuses to send or accept more (its buffer size)
MAX_LENGTH = MAX_PACKET_SIZE - 7  # LEN of the largest packet
_STUFF_FROM = HEADER
_STUFF_TO = HEADER + b"\xfd"
_CLEAR_MULTI_TURN = b"\x01\x44\x58\x4c\x22"  # option 1 then the fixed key "DXL\""


class Opcode(enum.IntEnum):
    """Protocol 2.0 instruction codes (STATUS marks a reply)."""

    PING = 0x01
    READ = 0x02
    WRITE = 0x03
    REG_WRITE = 0x04
    ACTION = 0x05
    FACTORY_RESET = 0x06
    REBOOT = 0x08
    CLEAR = 0x10
    STATUS = 0x55
    SYNC_READ = 0x82
    SYNC_WRITE = 0x83
    FAST_SYNC_READ = 0x8A
    BULK_READ = 0x92
    BULK_WRITE = 0x93
    FAST_BULK_READ = 0x9A  # not implemented: decoded as RawInstruction


class ResetOption(enum.IntEnum):
    """Factory Reset parameter: what to keep."""

    ALL = 0xFF
    EXCEPT_ID = 0x01
    EXCEPT_ID_AND_BAUD = 0x02


def _id(value: object, *, broadcast: bool = True) -> int:
    return _check_id(value, broadcast=broadcast, max_id=MAX_ID)


def _u16(value: int) -> bytes:
    return value.to_bytes(2, "little")


# --------------------------------------------------------------------------- CRC and stuffing


def _make_crc_table() -> tuple[int, ...]:
    table = []
    for index in range(256):
        crc = index << 8
        for _ in range(8):
            crc = ((crc << 1) ^ 0x8005) if crc & 0x8000 else (crc << 1)
        table.append(crc & 0xFFFF)
    return tuple(table)


_CRC_TABLE = _make_crc_table()


def crc16(data: bytes, crc: int = 0) -> int:
    """CRC-16/BUYPASS (poly 0x8005, init 0, not reflected); pass `crc` to continue one."""
    table = _CRC_TABLE
    for byte in data:
        crc = ((crc << 8) & 0xFFFF) ^ table[(crc >> 8) ^ byte]
    return crc


def add_stuffing(data: bytes) -> bytes:
    """FF FF FD → FF FF FD FD. Occurrences cannot overlap (FD ≠ FF), so replace is exact."""
    return data.replace(_STUFF_FROM, _STUFF_TO)


def remove_stuffing(data: bytes) -> bytes:
    """Inverse of `add_stuffing`; an unstuffed FF FF FD is left as it is."""
    return data.replace(_STUFF_TO, _STUFF_FROM)


def _frame(servo_id: int, code: int, payload: bytes, *, stuff: bool = True) -> bytes:
    """Header, ID, LEN, then INST + payload (stuffed) and the CRC."""
    body = bytes((code,)) + payload
    if stuff:
        # The SDK's scan also looks back at the two LEN bytes, but FF FF FD can only start
        # there if LEN >= 0xFF00, far beyond MAX_LENGTH, so stuffing from INST is the same.
        body = add_stuffing(body)
    size = 7 + len(body) + 2
    if size > MAX_PACKET_SIZE:
        raise DynamixelEncodeError(
            f"packet of {size} bytes exceeds the Protocol 2.0 maximum of {MAX_PACKET_SIZE}"
        )
    packet = HEADER + bytes((_RESERVED, servo_id)) + _u16(len(body) + 2) + body
    return packet + _u16(crc16(packet))


# --------------------------------------------------------------------------- instructions


class _InstructionBase:
    """Shared behaviour of the instruction dataclasses."""

    __slots__ = ()
    opcode: ClassVar[int]
    id: int

    def _params(self) -> bytes:
        return b""

    def encode(self) -> bytes:
        """The instruction packet's wire bytes (stuffed, with CRC)."""
        return _frame(self.id, self.opcode, self._params())


def _address_length(params: bytes) -> tuple[int, int, bytes]:
    """Split the leading 2-byte address and 2-byte length off group parameters."""
    if len(params) < 4:
        raise DynamixelDecodeError("expected a 2-byte address and a 2-byte length")
    return params[0] | params[1] << 8, params[2] | params[3] << 8, params[4:]


@dataclass(frozen=True, slots=True)
class Ping(_InstructionBase):
    """Ask for model number and firmware; every servo answers a broadcast ping."""

    id: int
    opcode: ClassVar[int] = Opcode.PING

    def __post_init__(self) -> None:
        _id(self.id)

    @classmethod
    def _from_params(cls, servo_id: int, params: bytes) -> Ping:
        _expect_params(params, 0)
        return cls(servo_id)


@dataclass(frozen=True, slots=True)
class Read(_InstructionBase):
    """Read `length` bytes of the control table from `address`."""

    id: int
    address: int
    length: int
    opcode: ClassVar[int] = Opcode.READ

    def __post_init__(self) -> None:
        _id(self.id)
        _check_int("address", self.address, 0, 0xFFFF)
        _check_int("length", self.length, 1, 0xFFFF)

    def _params(self) -> bytes:
        return _u16(self.address) + _u16(self.length)

    @classmethod
    def _from_params(cls, servo_id: int, params: bytes) -> Read:
        _expect_params(params, 4)
        address, length, _ = _address_length(params)
        return cls(servo_id, address, length)


def _check_write(obj: Write | RegWrite) -> None:
    _id(obj.id)
    _check_int("address", obj.address, 0, 0xFFFF)
    object.__setattr__(obj, "data", _check_bytes("data", obj.data, 1, MAX_PACKET_SIZE))


def _split_write(params: bytes) -> tuple[int, bytes]:
    if len(params) < 2:
        raise DynamixelDecodeError("a write needs a 2-byte address")
    return params[0] | params[1] << 8, params[2:]


@dataclass(frozen=True, slots=True)
class Write(_InstructionBase):
    """Write `data` to the control table from `address`."""

    id: int
    address: int
    data: bytes
    opcode: ClassVar[int] = Opcode.WRITE

    def __post_init__(self) -> None:
        _check_write(self)

    def _params(self) -> bytes:
        return _u16(self.address) + self.data

    @classmethod
    def _from_params(cls, servo_id: int, params: bytes) -> Write:
        return cls(servo_id, *_split_write(params))


@dataclass(frozen=True, slots=True)
class RegWrite(_InstructionBase):
    """Like Write, but held until an Action instruction."""

    id: int
    address: int
    data: bytes
    opcode: ClassVar[int] = Opcode.REG_WRITE

    def __post_init__(self) -> None:
        _check_write(self)

    def _params(self) -> bytes:
        return _u16(self.address) + self.data

    @classmethod
    def _from_params(cls, servo_id: int, params: bytes) -> RegWrite:
        return cls(servo_id, *_split_write(params))


@dataclass(frozen=True, slots=True)
class Action(_InstructionBase):
    """Execute the registered writes."""

    id: int = BROADCAST_ID
    opcode: ClassVar[int] = Opcode.ACTION

    def __post_init__(self) -> None:
        _id(self.id)

    @classmethod
    def _from_params(cls, servo_id: int, params: bytes) -> Action:
        _expect_params(params, 0)
        return cls(servo_id)


@dataclass(frozen=True, slots=True)
class FactoryReset(_InstructionBase):
    """Restore factory defaults, keeping what `option` says (see `ResetOption`)."""

    id: int
    option: int = ResetOption.ALL
    opcode: ClassVar[int] = Opcode.FACTORY_RESET

    def __post_init__(self) -> None:
        _id(self.id)
        _check_int("option", self.option, 0, 0xFF)

    def _params(self) -> bytes:
        return bytes((self.option,))

    @classmethod
    def _from_params(cls, servo_id: int, params: bytes) -> FactoryReset:
        _expect_params(params, 1)
        return cls(servo_id, params[0])


@dataclass(frozen=True, slots=True)
class Reboot(_InstructionBase):
    """Restart the servo; the only way (besides power) to restore torque after a shutdown."""

    id: int
    opcode: ClassVar[int] = Opcode.REBOOT

    def __post_init__(self) -> None:
        _id(self.id)

    @classmethod
    def _from_params(cls, servo_id: int, params: bytes) -> Reboot:
        _expect_params(params, 0)
        return cls(servo_id)


@dataclass(frozen=True, slots=True)
class Clear(_InstructionBase):
    """Reset the multi-turn revolution count (option 0x01 and its fixed key)."""

    id: int
    opcode: ClassVar[int] = Opcode.CLEAR

    def __post_init__(self) -> None:
        _id(self.id)

    def _params(self) -> bytes:
        return _CLEAR_MULTI_TURN

    @classmethod
    def _from_params(cls, servo_id: int, params: bytes) -> Clear:
        if params != _CLEAR_MULTI_TURN:
            raise DynamixelDecodeError("only the multi-turn Clear (01 44 58 4C 22) is known")
        return cls(servo_id)


def _check_group_ids(ids: object) -> tuple[int, ...]:
    try:
        values = tuple(ids)  # type: ignore[arg-type]
    except TypeError:
        raise DynamixelEncodeError("ids must be an iterable of servo IDs") from None
    for servo_id in values:
        _id(servo_id, broadcast=False)
    return values


def _group_read_params(address: int, length: int, ids: tuple[int, ...]) -> bytes:
    return _u16(address) + _u16(length) + bytes(ids)


@dataclass(frozen=True, slots=True)
class SyncRead(_InstructionBase):
    """Read the same block from several servos; each sends its own status packet in turn."""

    address: int
    length: int
    ids: tuple[int, ...]
    id: int = BROADCAST_ID
    opcode: ClassVar[int] = Opcode.SYNC_READ

    def __post_init__(self) -> None:
        _id(self.id)
        _check_int("address", self.address, 0, 0xFFFF)
        _check_int("length", self.length, 1, 0xFFFF)
        object.__setattr__(self, "ids", _check_group_ids(self.ids))

    def _params(self) -> bytes:
        return _group_read_params(self.address, self.length, self.ids)

    @classmethod
    def _from_params(cls, servo_id: int, params: bytes) -> SyncRead:
        address, length, ids = _address_length(params)
        return cls(address, length, tuple(ids), servo_id)


@dataclass(frozen=True, slots=True)
class FastSyncRead(_InstructionBase):
    """Sync Read answered by one combined, unstuffed status packet from ID 0xFE.

    The reference lists no MX(2.0) firmware that supports it.
    """

    address: int
    length: int
    ids: tuple[int, ...]
    id: int = BROADCAST_ID
    opcode: ClassVar[int] = Opcode.FAST_SYNC_READ

    def __post_init__(self) -> None:
        _id(self.id)
        _check_int("address", self.address, 0, 0xFFFF)
        _check_int("length", self.length, 1, 0xFFFF)
        object.__setattr__(self, "ids", _check_group_ids(self.ids))

    def _params(self) -> bytes:
        return _group_read_params(self.address, self.length, self.ids)

    @classmethod
    def _from_params(cls, servo_id: int, params: bytes) -> FastSyncRead:
        address, length, ids = _address_length(params)
        return cls(address, length, tuple(ids), servo_id)


class SyncWriteItem(NamedTuple):
    id: int
    data: bytes


@dataclass(frozen=True, slots=True)
class SyncWrite(_InstructionBase):
    """Write `length` bytes at `address` on several servos; never answered.

    Wire parameters: address (2), length (2), then [ID, data...] per servo.
    """

    address: int
    length: int
    items: tuple[SyncWriteItem, ...]
    id: int = BROADCAST_ID
    opcode: ClassVar[int] = Opcode.SYNC_WRITE

    def __post_init__(self) -> None:
        _id(self.id)
        _check_int("address", self.address, 0, 0xFFFF)
        _check_int("length", self.length, 1, 0xFFFF)
        items = []
        for servo_id, data in _tuples("items", self.items, 2):
            _id(servo_id, broadcast=False)
            checked = _check_bytes("data", data, self.length, self.length)
            items.append(SyncWriteItem(servo_id, checked))  # type: ignore[arg-type]
        object.__setattr__(self, "items", tuple(items))

    def _params(self) -> bytes:
        head = _u16(self.address) + _u16(self.length)
        return head + b"".join(bytes((item.id,)) + item.data for item in self.items)

    @classmethod
    def _from_params(cls, servo_id: int, params: bytes) -> SyncWrite:
        address, length, body = _address_length(params)
        stride = length + 1
        if length == 0 or len(body) % stride:
            raise DynamixelDecodeError(f"sync write body of {len(body)} bytes for length {length}")
        items = [
            SyncWriteItem(body[i], body[i + 1 : i + stride]) for i in range(0, len(body), stride)
        ]
        return cls(address, length, tuple(items), servo_id)


class BulkReadItem(NamedTuple):
    id: int
    address: int
    length: int


@dataclass(frozen=True, slots=True)
class BulkRead(_InstructionBase):
    """Read a different block from each servo; replies come in list order.

    Wire parameters: [ID, address (2), length (2)] per servo.
    """

    items: tuple[BulkReadItem, ...]
    id: int = BROADCAST_ID
    opcode: ClassVar[int] = Opcode.BULK_READ

    def __post_init__(self) -> None:
        _id(self.id)
        items = []
        for servo_id, address, length in _tuples("items", self.items, 3):
            _id(servo_id, broadcast=False)
            _check_int("address", address, 0, 0xFFFF)
            _check_int("length", length, 1, 0xFFFF)
            items.append(BulkReadItem(servo_id, address, length))  # type: ignore[arg-type]
        object.__setattr__(self, "items", tuple(items))

    def _params(self) -> bytes:
        return b"".join(bytes((it.id,)) + _u16(it.address) + _u16(it.length) for it in self.items)

    @classmethod
    def _from_params(cls, servo_id: int, params: bytes) -> BulkRead:
        if len(params) % 5:
            raise DynamixelDecodeError("bulk read parameters must be [id, addr(2), len(2)]*")
        items = []
        for i in range(0, len(params), 5):
            address, length, _ = _address_length(params[i + 1 : i + 5])
            items.append(BulkReadItem(params[i], address, length))
        return cls(tuple(items), servo_id)


class BulkWriteItem(NamedTuple):
    id: int
    address: int
    data: bytes


@dataclass(frozen=True, slots=True)
class BulkWrite(_InstructionBase):
    """Write a different block to each servo; never answered.

    Wire parameters: [ID, address (2), length (2), data...] per servo.
    """

    items: tuple[BulkWriteItem, ...]
    id: int = BROADCAST_ID
    opcode: ClassVar[int] = Opcode.BULK_WRITE

    def __post_init__(self) -> None:
        _id(self.id)
        items = []
        for servo_id, address, data in _tuples("items", self.items, 3):
            _id(servo_id, broadcast=False)
            _check_int("address", address, 0, 0xFFFF)
            checked = _check_bytes("data", data, 1, MAX_PACKET_SIZE)
            items.append(BulkWriteItem(servo_id, address, checked))  # type: ignore[arg-type]
        object.__setattr__(self, "items", tuple(items))

    def _params(self) -> bytes:
        return b"".join(
            bytes((it.id,)) + _u16(it.address) + _u16(len(it.data)) + it.data for it in self.items
        )

    @classmethod
    def _from_params(cls, servo_id: int, params: bytes) -> BulkWrite:
        items = []
        pos = 0
        while pos < len(params):
            if len(params) - pos < 5:
                raise DynamixelDecodeError("bulk write entry shorter than its 5-byte head")
            address, length, _ = _address_length(params[pos + 1 : pos + 5])
            end = pos + 5 + length
            if end > len(params):
                raise DynamixelDecodeError(f"bulk write entry for id {params[pos]} overruns")
            items.append(BulkWriteItem(params[pos], address, params[pos + 5 : end]))
            pos = end
        return cls(tuple(items), servo_id)


@dataclass(frozen=True, slots=True)
class RawInstruction(_InstructionBase):
    """A well-framed instruction this codec does not understand (unknown code or bad params).

    A simulated servo answers it with Instruction Error (2).
    """

    id: int
    instruction: int
    params: bytes = b""
    reason: str = field(default="", compare=False)

    def __post_init__(self) -> None:
        _id(self.id)
        _check_int("instruction", self.instruction, 0, 0xFF)
        object.__setattr__(self, "params", _check_bytes("params", self.params, 0, MAX_LENGTH))

    @property
    def opcode(self) -> int:  # type: ignore[override]
        return self.instruction

    def _params(self) -> bytes:
        return self.params


Instruction: TypeAlias = (
    Ping
    | Read
    | Write
    | RegWrite
    | Action
    | FactoryReset
    | Reboot
    | Clear
    | SyncRead
    | FastSyncRead
    | SyncWrite
    | BulkRead
    | BulkWrite
    | RawInstruction
)

_DECODERS: dict[int, type[Instruction]] = {
    cls.opcode: cls
    for cls in (
        Ping,
        Read,
        Write,
        RegWrite,
        Action,
        FactoryReset,
        Reboot,
        Clear,
        SyncRead,
        FastSyncRead,
        SyncWrite,
        BulkRead,
        BulkWrite,
    )
}


def decode_instruction(servo_id: int, instruction: int, params: bytes) -> Instruction:
    """Typed instruction for a received frame; `RawInstruction` if it is not understood."""
    cls = _DECODERS.get(instruction)
    if cls is None:
        return RawInstruction(servo_id, instruction, params, reason="unknown instruction")
    try:
        return cls._from_params(servo_id, params)
    except ValueError as exc:  # DynamixelEncodeError / DynamixelDecodeError
        return RawInstruction(servo_id, instruction, params, reason=str(exc))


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
    values = _check_group_ids(ids)
    _check_nonempty(values)
    _check_unique(values)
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
        _id(self.id)
        _check_int("error", self.error, 0, 0xFF)
        object.__setattr__(self, "params", _check_bytes("params", self.params, 0, MAX_LENGTH))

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
        return _frame(self.id, Opcode.STATUS, payload, stuff=self.id != BROADCAST_ID)


def encode_status(id: int, error: int = 0, params: bytes = b"") -> bytes:
    """A status packet as a servo (or the simulator) sends it."""
    return StatusPacket(id, error, params).encode()


def encode_fast_read_status(replies: Sequence[StatusPacket]) -> bytes:
    """The combined Fast Sync Read reply that the servos build together, for a simulator.

    Each device appends [error, ID, data, CRC], the CRC running over the whole packet
    so far; the last device's CRC is the packet CRC. No byte stuffing.
    """
    _check_nonempty(replies)
    length = 1 + sum(len(reply.params) + 4 for reply in replies)
    if 7 + length > MAX_PACKET_SIZE:
        raise DynamixelEncodeError(f"fast read reply of {7 + length} bytes is too long")
    packet = bytearray(HEADER + bytes((_RESERVED, BROADCAST_ID)) + _u16(length))
    packet.append(Opcode.STATUS)
    for reply in replies:
        packet += bytes((reply.error, _id(reply.id, broadcast=False))) + reply.params
        packet += _u16(crc16(packet))
    return bytes(packet)


# --------------------------------------------------------------------------- stream parsing


def _split_frame(
    buf: bytearray, pos: int, *, status: bool, max_length: int
) -> _Verdict | BadChecksum | tuple[int, int, bytes, int]:
    """Check the Protocol 2.0 candidate at `pos`: (id, inst, payload, size) if valid.

    `status` selects status packets (INST 0x55) or instructions (anything else). The
    payload is unstuffed, except in a status packet from ID 0xFE (Fast Sync Read).
    """
    avail = len(buf) - pos
    if avail < 4:
        return _Verdict.NEED_MORE
    if buf[pos + 3] != _RESERVED:  # also skips a stuffed FF FF FD FD
        return _Verdict.REJECT
    if avail < 5:
        return _Verdict.NEED_MORE
    servo_id = buf[pos + 4]
    if servo_id > MAX_ID and servo_id != BROADCAST_ID:
        return _Verdict.REJECT
    if avail < 8:
        return _Verdict.NEED_MORE
    length = buf[pos + 5] | buf[pos + 6] << 8
    code = buf[pos + 7]
    if not (4 if status else 3) <= length <= max_length or (code == Opcode.STATUS) != status:
        return _Verdict.REJECT
    size = 7 + length
    if avail < size:
        return _Verdict.NEED_MORE
    end = pos + size - 2
    if crc16(buf[pos:end]) != buf[end] | buf[end + 1] << 8:
        return BadChecksum(servo_id)
    body = bytes(buf[pos + 7 : end])  # INST onwards, as the sender stuffed it
    if not (status and servo_id == BROADCAST_ID):
        body = remove_stuffing(body)  # never touches INST: it removes a pattern's 4th byte
    return servo_id, code, body[1:], size


def _check_max_length(max_length: int) -> int:
    return _check_int("max_length", max_length, 4, MAX_LENGTH)  # packets must stay encodable


StatusEvent: TypeAlias = StatusPacket | Garbage | BadChecksum
InstructionEvent: TypeAlias = Instruction | Garbage | BadChecksum


class StatusParser(_FrameScanner[StatusPacket]):
    """Master side: bytes from the bus → `StatusPacket`, `Garbage`, `BadChecksum` events.

    `max_length` bounds LEN; lower it to what your requests can produce to resynchronise
    faster after a false header.
    """

    _header = HEADER

    def __init__(self, max_length: int = MAX_LENGTH) -> None:
        super().__init__()
        self._max_length = _check_max_length(max_length)

    def _try_frame(
        self, buf: bytearray, pos: int
    ) -> _Verdict | BadChecksum | tuple[StatusPacket, int]:
        frame = _split_frame(buf, pos, status=True, max_length=self._max_length)
        if not isinstance(frame, tuple):
            return frame
        servo_id, _, payload, size = frame
        return StatusPacket(servo_id, payload[0], payload[1:]), size


class InstructionParser(_FrameScanner[Instruction]):
    """Servo (simulator) side: bytes from the master → typed instructions and error reports.

    Frames whose content is not understood come out as `RawInstruction`; status packets
    (INST 0x55) are not instructions and count as garbage.
    """

    _header = HEADER

    def __init__(self, max_length: int = MAX_LENGTH) -> None:
        super().__init__()
        self._max_length = _check_max_length(max_length)

    def _try_frame(
        self, buf: bytearray, pos: int
    ) -> _Verdict | BadChecksum | tuple[Instruction, int]:
        frame = _split_frame(buf, pos, status=False, max_length=self._max_length)
        if not isinstance(frame, tuple):
            return frame
        servo_id, code, params, size = frame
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
    raw = HEADER + bytes((_RESERVED, BROADCAST_ID)) + _u16(length) + bytes((Opcode.STATUS,))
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
