"""Dynamixel Protocol 1.0 instructions: one frozen dataclass per instruction (sans-I/O).

`Ping`, `Read`, `Write`, `RegWrite`, `Action`, `FactoryReset`, `SyncWrite`, `BulkRead`, and
`RawInstruction` for a well-framed packet this codec does not understand; each has
`encode()`. A dataclass accepts anything the wire can carry, so a simulator sees exactly
what a client sent (the master-side `protocol1.encode_*` functions refuse more).
`decode_instruction` turns a received frame into one of them.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import ClassVar, NamedTuple, TypeAlias

from .errors import DynamixelDecodeError
from .protocol1_wire import BROADCAST_ID, MAX_PARAMS, Opcode, check_servo_id, frame
from .validation import as_tuples, check_bytes, check_int, expect_address, expect_params

__all__ = [
    "Action",
    "BulkRead",
    "BulkReadItem",
    "FactoryReset",
    "Instruction",
    "Ping",
    "RawInstruction",
    "Read",
    "RegWrite",
    "SyncWrite",
    "SyncWriteItem",
    "Write",
    "decode_instruction",
]


class _InstructionBase:
    """Shared behaviour of the instruction dataclasses."""

    __slots__ = ()
    opcode: ClassVar[int]
    id: int

    def _params(self) -> bytes:
        return b""

    def encode(self) -> bytes:
        """The instruction packet's wire bytes."""
        return frame(self.id, self.opcode, self._params())


@dataclass(frozen=True, slots=True)
class Ping(_InstructionBase):
    """Ask a servo to answer; the reply carries no data in Protocol 1.0."""

    id: int
    opcode: ClassVar[int] = Opcode.PING

    def __post_init__(self) -> None:
        check_servo_id(self.id, broadcast=True)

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
        check_servo_id(self.id, broadcast=True)
        check_int("address", self.address, 0, 0xFF)
        check_int("length", self.length, 1, MAX_PARAMS)  # the reply must fit too

    def _params(self) -> bytes:
        return bytes((self.address, self.length))

    @classmethod
    def _from_params(cls, servo_id: int, params: bytes) -> Read:
        expect_params(params, 2)
        return cls(servo_id, params[0], params[1])


def _check_write(obj: Write | RegWrite) -> None:
    check_servo_id(obj.id, broadcast=True)
    check_int("address", obj.address, 0, 0xFF)
    object.__setattr__(obj, "data", check_bytes("data", obj.data, 1, MAX_PARAMS - 1))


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
        return bytes((self.address,)) + self.data

    @classmethod
    def _from_params(cls, servo_id: int, params: bytes) -> Write:
        expect_address(params)
        return cls(servo_id, params[0], params[1:])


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
        return bytes((self.address,)) + self.data

    @classmethod
    def _from_params(cls, servo_id: int, params: bytes) -> RegWrite:
        expect_address(params)
        return cls(servo_id, params[0], params[1:])


@dataclass(frozen=True, slots=True)
class Action(_InstructionBase):
    """Execute the registered writes (usually sent to broadcast)."""

    id: int = BROADCAST_ID
    opcode: ClassVar[int] = Opcode.ACTION

    def __post_init__(self) -> None:
        check_servo_id(self.id, broadcast=True)

    @classmethod
    def _from_params(cls, servo_id: int, params: bytes) -> Action:
        expect_params(params, 0)
        return cls(servo_id)


@dataclass(frozen=True, slots=True)
class FactoryReset(_InstructionBase):
    """Restore the control table to factory defaults (ID becomes 1)."""

    id: int
    opcode: ClassVar[int] = Opcode.FACTORY_RESET

    def __post_init__(self) -> None:
        check_servo_id(self.id, broadcast=True)

    @classmethod
    def _from_params(cls, servo_id: int, params: bytes) -> FactoryReset:
        expect_params(params, 0)
        return cls(servo_id)


class SyncWriteItem(NamedTuple):
    id: int
    data: bytes


@dataclass(frozen=True, slots=True)
class SyncWrite(_InstructionBase):
    """Write `length` bytes at `address` on several servos at once; never answered.

    Wire parameters: address, length, then [ID, data...] per servo.
    """

    address: int
    length: int
    items: tuple[SyncWriteItem, ...]
    id: int = BROADCAST_ID
    opcode: ClassVar[int] = Opcode.SYNC_WRITE

    def __post_init__(self) -> None:
        check_servo_id(self.id, broadcast=True)
        check_int("address", self.address, 0, 0xFF)
        check_int("length", self.length, 1, MAX_PARAMS - 3)
        items = []
        for servo_id, data in as_tuples("items", self.items, 2):
            check_servo_id(servo_id, broadcast=False)
            size = self.length
            items.append(SyncWriteItem(servo_id, check_bytes("data", data, size, size)))
        object.__setattr__(self, "items", tuple(items))

    def _params(self) -> bytes:
        chunks = [bytes((self.address, self.length))]
        for item in self.items:
            chunks.append(bytes((item.id,)) + item.data)
        return b"".join(chunks)

    @classmethod
    def _from_params(cls, servo_id: int, params: bytes) -> SyncWrite:
        if len(params) < 2:
            raise DynamixelDecodeError("sync write needs address and length")
        address, length = params[0], params[1]
        stride = length + 1
        body = params[2:]
        if length == 0 or len(body) % stride:
            raise DynamixelDecodeError(f"sync write body of {len(body)} bytes for length {length}")
        items = [(body[i], body[i + 1 : i + stride]) for i in range(0, len(body), stride)]
        return cls(address, length, tuple(SyncWriteItem(*item) for item in items), servo_id)


class BulkReadItem(NamedTuple):
    id: int
    address: int
    length: int


@dataclass(frozen=True, slots=True)
class BulkRead(_InstructionBase):
    """Read a different block from each servo; each answers in turn, in list order.

    Wire parameters (MX firmware): 0x00, then [length, ID, address] per servo.
    """

    items: tuple[BulkReadItem, ...]
    id: int = BROADCAST_ID
    opcode: ClassVar[int] = Opcode.BULK_READ

    def __post_init__(self) -> None:
        check_servo_id(self.id, broadcast=True)
        items = []
        for servo_id, address, length in as_tuples("items", self.items, 3):
            check_servo_id(servo_id, broadcast=False)
            check_int("address", address, 0, 0xFF)
            check_int("length", length, 1, MAX_PARAMS)
            items.append(BulkReadItem(servo_id, address, length))
        object.__setattr__(self, "items", tuple(items))

    def _params(self) -> bytes:
        body = b"".join(bytes((it.length, it.id, it.address)) for it in self.items)
        return b"\x00" + body

    @classmethod
    def _from_params(cls, servo_id: int, params: bytes) -> BulkRead:
        if not params or params[0] != 0 or (len(params) - 1) % 3:
            raise DynamixelDecodeError("bulk read parameters must be 0x00 then [length, id, addr]*")
        triples = [params[i : i + 3] for i in range(1, len(params), 3)]
        return cls(tuple(BulkReadItem(t[1], t[2], t[0]) for t in triples), servo_id)


@dataclass(frozen=True, slots=True)
class RawInstruction(_InstructionBase):
    """A well-framed instruction this codec does not understand (unknown code or bad params).

    A simulated servo answers it with the Instruction error bit.
    """

    id: int
    instruction: int
    params: bytes = b""
    reason: str = field(default="", compare=False)

    def __post_init__(self) -> None:
        check_servo_id(self.id, broadcast=True)
        check_int("instruction", self.instruction, 0, 0xFF)
        object.__setattr__(self, "params", check_bytes("params", self.params, 0, MAX_PARAMS))

    @property
    def opcode(self) -> int:  # type: ignore[override]
        return self.instruction

    def _params(self) -> bytes:
        return self.params


Instruction: TypeAlias = (
    Ping | Read | Write | RegWrite | Action | FactoryReset | SyncWrite | BulkRead | RawInstruction
)

_DECODERS: dict[int, type[Instruction]] = {
    cls.opcode: cls
    for cls in (Ping, Read, Write, RegWrite, Action, FactoryReset, SyncWrite, BulkRead)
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
