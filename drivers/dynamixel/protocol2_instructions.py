"""Dynamixel Protocol 2.0 instructions: one frozen dataclass per instruction (sans-I/O).

`Ping`, `Read`, `Write`, `RegWrite`, `Action`, `FactoryReset`, `Reboot`, `Clear`,
`SyncRead`, `FastSyncRead`, `SyncWrite`, `BulkRead`, `BulkWrite`, and `RawInstruction` for
a well-framed packet this codec does not understand; each has `encode()` (stuffed, with
CRC). A dataclass accepts anything the wire can carry, so a simulator sees exactly what a
client sent (the master-side `protocol2.encode_*` functions refuse more).
`decode_instruction` turns a received frame into one of them.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass, field
from typing import ClassVar, NamedTuple, TypeAlias

from .errors import DynamixelDecodeError, DynamixelEncodeError
from .protocol2_wire import (
    BROADCAST_ID,
    MAX_LENGTH,
    MAX_PACKET_SIZE,
    Opcode,
    check_servo_id,
    frame,
    u16,
)
from .validation import as_tuples, check_bytes, check_int, expect_params

__all__ = [
    "Action",
    "BulkRead",
    "BulkReadItem",
    "BulkWrite",
    "BulkWriteItem",
    "Clear",
    "FactoryReset",
    "FastSyncRead",
    "Instruction",
    "Ping",
    "RawInstruction",
    "Read",
    "Reboot",
    "RegWrite",
    "ResetOption",
    "SyncRead",
    "SyncWrite",
    "SyncWriteItem",
    "Write",
    "check_group_ids",
    "decode_instruction",
]

_CLEAR_MULTI_TURN = b"\x01\x44\x58\x4c\x22"  # option 1 then the fixed key "DXL\""


class ResetOption(enum.IntEnum):
    """Factory Reset parameter: what to keep."""

    ALL = 0xFF
    EXCEPT_ID = 0x01
    EXCEPT_ID_AND_BAUD = 0x02



class _InstructionBase:
    """Shared behaviour of the instruction dataclasses."""

    __slots__ = ()
    opcode: ClassVar[int]
    id: int

    def _params(self) -> bytes:
        return b""

    def encode(self) -> bytes:
        """The instruction packet's wire bytes (stuffed, with CRC)."""
        return frame(self.id, self.opcode, self._params())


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
        check_servo_id(self.id)

    @classmethod
    def _from_params(cls, servo_id: int, params: bytes) -> Ping:
        expect_params(params, 0)
        return cls(servo_id)


@dataclass(frozen=True, slots=True)
class Read(_InstructionBase):
    """Read `length` bytes of the control table from `address`."""

    id: int
    address: int
    length: int
    opcode: ClassVar[int] = Opcode.READ

    def __post_init__(self) -> None:
        check_servo_id(self.id)
        check_int("address", self.address, 0, 0xFFFF)
        check_int("length", self.length, 1, 0xFFFF)

    def _params(self) -> bytes:
        return u16(self.address) + u16(self.length)

    @classmethod
    def _from_params(cls, servo_id: int, params: bytes) -> Read:
        expect_params(params, 4)
        address, length, _ = _address_length(params)
        return cls(servo_id, address, length)


def _check_write(obj: Write | RegWrite) -> None:
    check_servo_id(obj.id)
    check_int("address", obj.address, 0, 0xFFFF)
    object.__setattr__(obj, "data", check_bytes("data", obj.data, 1, MAX_PACKET_SIZE))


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
        return u16(self.address) + self.data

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
        return u16(self.address) + self.data

    @classmethod
    def _from_params(cls, servo_id: int, params: bytes) -> RegWrite:
        return cls(servo_id, *_split_write(params))


@dataclass(frozen=True, slots=True)
class Action(_InstructionBase):
    """Execute the registered writes."""

    id: int = BROADCAST_ID
    opcode: ClassVar[int] = Opcode.ACTION

    def __post_init__(self) -> None:
        check_servo_id(self.id)

    @classmethod
    def _from_params(cls, servo_id: int, params: bytes) -> Action:
        expect_params(params, 0)
        return cls(servo_id)


@dataclass(frozen=True, slots=True)
class FactoryReset(_InstructionBase):
    """Restore factory defaults, keeping what `option` says (see `ResetOption`)."""

    id: int
    option: int = ResetOption.ALL
    opcode: ClassVar[int] = Opcode.FACTORY_RESET

    def __post_init__(self) -> None:
        check_servo_id(self.id)
        check_int("option", self.option, 0, 0xFF)

    def _params(self) -> bytes:
        return bytes((self.option,))

    @classmethod
    def _from_params(cls, servo_id: int, params: bytes) -> FactoryReset:
        expect_params(params, 1)
        return cls(servo_id, params[0])


@dataclass(frozen=True, slots=True)
class Reboot(_InstructionBase):
    """Restart the servo; the only way (besides power) to restore torque after a shutdown."""

    id: int
    opcode: ClassVar[int] = Opcode.REBOOT

    def __post_init__(self) -> None:
        check_servo_id(self.id)

    @classmethod
    def _from_params(cls, servo_id: int, params: bytes) -> Reboot:
        expect_params(params, 0)
        return cls(servo_id)


@dataclass(frozen=True, slots=True)
class Clear(_InstructionBase):
    """Reset the multi-turn revolution count (option 0x01 and its fixed key)."""

    id: int
    opcode: ClassVar[int] = Opcode.CLEAR

    def __post_init__(self) -> None:
        check_servo_id(self.id)

    def _params(self) -> bytes:
        return _CLEAR_MULTI_TURN

    @classmethod
    def _from_params(cls, servo_id: int, params: bytes) -> Clear:
        if params != _CLEAR_MULTI_TURN:
            raise DynamixelDecodeError("only the multi-turn Clear (01 44 58 4C 22) is known")
        return cls(servo_id)


def check_group_ids(ids: object) -> tuple[int, ...]:
    """The servo IDs of a group instruction as a tuple (none may be broadcast)."""
    try:
        values = tuple(ids)  # type: ignore[arg-type]
    except TypeError:
        raise DynamixelEncodeError("ids must be an iterable of servo IDs") from None
    for servo_id in values:
        check_servo_id(servo_id, broadcast=False)
    return values


def _group_read_params(address: int, length: int, ids: tuple[int, ...]) -> bytes:
    return u16(address) + u16(length) + bytes(ids)


@dataclass(frozen=True, slots=True)
class SyncRead(_InstructionBase):
    """Read the same block from several servos; each sends its own status packet in turn."""

    address: int
    length: int
    ids: tuple[int, ...]
    id: int = BROADCAST_ID
    opcode: ClassVar[int] = Opcode.SYNC_READ

    def __post_init__(self) -> None:
        check_servo_id(self.id)
        check_int("address", self.address, 0, 0xFFFF)
        check_int("length", self.length, 1, 0xFFFF)
        object.__setattr__(self, "ids", check_group_ids(self.ids))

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
        check_servo_id(self.id)
        check_int("address", self.address, 0, 0xFFFF)
        check_int("length", self.length, 1, 0xFFFF)
        object.__setattr__(self, "ids", check_group_ids(self.ids))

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
        check_servo_id(self.id)
        check_int("address", self.address, 0, 0xFFFF)
        check_int("length", self.length, 1, 0xFFFF)
        items = []
        for servo_id, data in as_tuples("items", self.items, 2):
            check_servo_id(servo_id, broadcast=False)
            checked = check_bytes("data", data, self.length, self.length)
            items.append(SyncWriteItem(servo_id, checked))  # type: ignore[arg-type]
        object.__setattr__(self, "items", tuple(items))

    def _params(self) -> bytes:
        head = u16(self.address) + u16(self.length)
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
        check_servo_id(self.id)
        items = []
        for servo_id, address, length in as_tuples("items", self.items, 3):
            check_servo_id(servo_id, broadcast=False)
            check_int("address", address, 0, 0xFFFF)
            check_int("length", length, 1, 0xFFFF)
            items.append(BulkReadItem(servo_id, address, length))  # type: ignore[arg-type]
        object.__setattr__(self, "items", tuple(items))

    def _params(self) -> bytes:
        return b"".join(bytes((it.id,)) + u16(it.address) + u16(it.length) for it in self.items)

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
        check_servo_id(self.id)
        items = []
        for servo_id, address, data in as_tuples("items", self.items, 3):
            check_servo_id(servo_id, broadcast=False)
            check_int("address", address, 0, 0xFFFF)
            checked = check_bytes("data", data, 1, MAX_PACKET_SIZE)
            items.append(BulkWriteItem(servo_id, address, checked))  # type: ignore[arg-type]
        object.__setattr__(self, "items", tuple(items))

    def _params(self) -> bytes:
        return b"".join(
            bytes((it.id,)) + u16(it.address) + u16(len(it.data)) + it.data for it in self.items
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
        check_servo_id(self.id)
        check_int("instruction", self.instruction, 0, 0xFF)
        object.__setattr__(self, "params", check_bytes("params", self.params, 0, MAX_LENGTH))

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
