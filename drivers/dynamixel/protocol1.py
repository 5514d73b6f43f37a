"""Dynamixel Protocol 1.0 codec, sans-I/O (bytes in, typed packets out, and back).

Protocol 1.0 is the half-duplex serial protocol of Dynamixel servos with 1.0 firmware; the
Bento Arm's MX servos speak it. The master sends an instruction packet

    FF FF | ID | LEN | INST | params... | CHK

and the addressed servo answers with a status packet of the same shape in which INST is
replaced by an error bit field (`Protocol1Error`). LEN counts INST/ERR, the parameters and
CHK. CHK is the bitwise NOT of the low byte of the sum of every byte from ID to the last
parameter. There is no byte stuffing, so a receiver resynchronises by trying every FF FF
and letting the length bounds and the 8-bit checksum decide.

Nothing here does I/O or keeps time. The pieces:

* register values: `pack_value`, `unpack_value`, `unpack_fields` (little-endian);
* instructions: one frozen dataclass per instruction (`Ping`, `Read`, `Write`, `RegWrite`,
  `Action`, `FactoryReset`, `SyncWrite`, `BulkRead`, and `RawInstruction` for anything
  else), each with `encode()`. A dataclass accepts anything the wire can carry, so a
  simulator sees exactly what a client sent; the `encode_*` functions are the master-side
  API and also refuse requests no servo would answer sensibly (a broadcast Read, duplicate
  IDs in a group instruction, an empty group);
* status packets: `StatusPacket` and `encode_status`;
* stream parsers: `StatusParser` (master side) and `InstructionParser` (simulator side).
  `feed(data)` returns typed events and never raises; `flush()` gives up on a partial
  packet (call it on a reply timeout or an inter-byte gap) and drains the buffer;
* reply helpers: `check_reply`, `decode_bulk_read_reply`.

Invalid arguments raise `DynamixelEncodeError` (a `ValueError`).
"""

from __future__ import annotations

import enum
from collections.abc import Collection, Iterable, Mapping
from dataclasses import dataclass, field
from typing import ClassVar, Generic, NamedTuple, TypeAlias, TypeVar

from .errors import (
    BadChecksum,
    DynamixelDecodeError,
    DynamixelEncodeError,
    Garbage,
    Protocol1Error,
)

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

HEADER = b"\xff\xff"
BROADCAST_ID = 0xFE
MAX_ID = 0xFD  # 253: highest addressable servo ID
MAX_LENGTH = 0xFF  # LEN is one byte
MAX_PARAMS = MAX_LENGTH - 2  # LEN also counts INST/ERR and CHK
MAX_ERROR = 0x7F  # bit 7 of the status error byte is always 0


class Opcode(enum.IntEnum):
    """Protocol 1.0 instruction codes."""

    PING = 0x01
    READ = 0x02
    WRITE = 0x03
    REG_WRITE = 0x04
    ACTION = 0x05
    FACTORY_RESET = 0x06
    SYNC_WRITE = 0x83
    BULK_READ = 0x92  # MX series only


# --------------------------------------------------------------------------- validation


def _check_int(name: str, value: object, lo: int, hi: int) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or not lo <= value <= hi:
        raise DynamixelEncodeError(f"{name} must be an integer in {lo}..{hi}, got {value!r}")
    return value


def _check_id(value: object, *, broadcast: bool, max_id: int = MAX_ID) -> int:
    """Servo ID 0..max_id, or the broadcast ID where the instruction allows it."""
    is_int = isinstance(value, int) and not isinstance(value, bool)
    if is_int and (0 <= value <= max_id or (broadcast and value == BROADCAST_ID)):
        return value
    suffix = f" or {BROADCAST_ID} (broadcast)" if broadcast else ""
    raise DynamixelEncodeError(f"id must be an integer in 0..{max_id}{suffix}, got {value!r}")


def _tuples(name: str, items: object, width: int) -> list[tuple[object, ...]]:
    """`items` as a list of `width`-tuples (a mapping gives its (key, value) pairs)."""
    if isinstance(items, Mapping):
        items = items.items()
    try:
        rows = [tuple(row) for row in items]  # type: ignore[attr-defined]
    except TypeError:
        raise DynamixelEncodeError(f"{name} must be an iterable of tuples") from None
    for row in rows:
        if len(row) != width:
            raise DynamixelEncodeError(f"each of {name} must have {width} fields, got {row!r}")
    return rows


def _check_bytes(name: str, value: object, lo: int, hi: int) -> bytes:
    if not isinstance(value, bytes | bytearray | memoryview):
        raise DynamixelEncodeError(f"{name} must be bytes, got {type(value).__name__}")
    data = bytes(value)
    if not lo <= len(data) <= hi:
        raise DynamixelEncodeError(f"{name} must be {lo}..{hi} bytes long, got {len(data)}")
    return data


def _check_unique(ids: Iterable[int]) -> None:
    seen: set[int] = set()
    for servo_id in ids:
        if servo_id in seen:
            raise DynamixelEncodeError(f"id {servo_id} appears twice in one group instruction")
        seen.add(servo_id)


def _check_nonempty(items: Collection[object]) -> None:
    if not items:
        raise DynamixelEncodeError("a group instruction needs at least one servo")


def _expect_params(params: bytes, n: int) -> None:
    if len(params) != n:
        raise DynamixelDecodeError(f"expected {n} parameter bytes, got {len(params)}")


def _expect_address(params: bytes) -> None:
    if not params:
        raise DynamixelDecodeError("a write needs an address")


# --------------------------------------------------------------------------- register values


def pack_value(value: int, size: int, *, signed: bool = False) -> bytes:
    """Little-endian bytes of a 1-, 2- or 4-byte register value."""
    _check_int("value", value, -(2**31), 2**32 - 1)
    if size not in (1, 2, 4):
        raise DynamixelEncodeError(f"register size must be 1, 2 or 4, got {size!r}")
    try:
        return int(value).to_bytes(size, "little", signed=signed)
    except OverflowError:
        kind = "signed" if signed else "unsigned"
        raise DynamixelEncodeError(f"{value} does not fit a {kind} {size}-byte register") from None


def unpack_value(data: bytes, *, signed: bool = False) -> int:
    """Integer from the little-endian bytes of a 1-, 2- or 4-byte register."""
    if len(data) not in (1, 2, 4):
        raise DynamixelDecodeError(f"register data must be 1, 2 or 4 bytes, got {len(data)}")
    return int.from_bytes(data, "little", signed=signed)


_K = TypeVar("_K")


def unpack_fields(
    data: bytes,
    start: int,
    fields: Mapping[_K, tuple[int, int]],
    *,
    signed: Collection[_K] = (),
) -> dict[_K, int]:
    """Split a block read from address `start` into registers.

    `fields` maps a name to (address, size); names in `signed` are two's complement.
    """
    values: dict[_K, int] = {}
    for name, (address, size) in fields.items():
        offset = address - start
        if offset < 0 or offset + size > len(data):
            raise DynamixelDecodeError(
                f"{name!r} at {address} (+{size} bytes) lies outside the block of"
                f" {len(data)} bytes read from {start}"
            )
        values[name] = unpack_value(data[offset : offset + size], signed=name in signed)
    return values


# --------------------------------------------------------------------------- framing


def checksum(body: bytes) -> int:
    """Protocol 1.0 checksum of the bytes from ID to the last parameter."""
    return ~sum(body) & 0xFF


def _frame(servo_id: int, code: int, params: bytes) -> bytes:
    if len(params) > MAX_PARAMS:
        raise DynamixelEncodeError(
            f"{len(params)} parameter bytes exceed the Protocol 1.0 maximum of {MAX_PARAMS}"
        )
    body = bytes((servo_id, len(params) + 2, code)) + params
    return HEADER + body + bytes((checksum(body),))


# --------------------------------------------------------------------------- instructions


class _InstructionBase:
    """Shared behaviour of the instruction dataclasses."""

    __slots__ = ()
    opcode: ClassVar[int]
    id: int

    def _params(self) -> bytes:
        return b""

    def encode(self) -> bytes:
        """The instruction packet's wire bytes."""
        return _frame(self.id, self.opcode, self._params())


@dataclass(frozen=True, slots=True)
class Ping(_InstructionBase):
    """Ask a servo to answer; the reply carries no data in Protocol 1.0."""

    id: int
    opcode: ClassVar[int] = Opcode.PING

    def __post_init__(self) -> None:
        _check_id(self.id, broadcast=True)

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
        _check_id(self.id, broadcast=True)
        _check_int("address", self.address, 0, 0xFF)
        _check_int("length", self.length, 1, MAX_PARAMS)  # the reply must fit too

    def _params(self) -> bytes:
        return bytes((self.address, self.length))

    @classmethod
    def _from_params(cls, servo_id: int, params: bytes) -> Read:
        _expect_params(params, 2)
        return cls(servo_id, params[0], params[1])


def _check_write(obj: Write | RegWrite) -> None:
    _check_id(obj.id, broadcast=True)
    _check_int("address", obj.address, 0, 0xFF)
    object.__setattr__(obj, "data", _check_bytes("data", obj.data, 1, MAX_PARAMS - 1))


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
        _expect_address(params)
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
        _expect_address(params)
        return cls(servo_id, params[0], params[1:])


@dataclass(frozen=True, slots=True)
class Action(_InstructionBase):
    """Execute the registered writes (usually sent to broadcast)."""

    id: int = BROADCAST_ID
    opcode: ClassVar[int] = Opcode.ACTION

    def __post_init__(self) -> None:
        _check_id(self.id, broadcast=True)

    @classmethod
    def _from_params(cls, servo_id: int, params: bytes) -> Action:
        _expect_params(params, 0)
        return cls(servo_id)


@dataclass(frozen=True, slots=True)
class FactoryReset(_InstructionBase):
    """Restore the control table to factory defaults (ID becomes 1)."""

    id: int
    opcode: ClassVar[int] = Opcode.FACTORY_RESET

    def __post_init__(self) -> None:
        _check_id(self.id, broadcast=True)

    @classmethod
    def _from_params(cls, servo_id: int, params: bytes) -> FactoryReset:
        _expect_params(params, 0)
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
        _check_id(self.id, broadcast=True)
        _check_int("address", self.address, 0, 0xFF)
        _check_int("length", self.length, 1, MAX_PARAMS - 3)
        items = []
        for servo_id, data in _tuples("items", self.items, 2):
            _check_id(servo_id, broadcast=False)
            size = self.length
            items.append(SyncWriteItem(servo_id, _check_bytes("data", data, size, size)))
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
        _check_id(self.id, broadcast=True)
        items = []
        for servo_id, address, length in _tuples("items", self.items, 3):
            _check_id(servo_id, broadcast=False)
            _check_int("address", address, 0, 0xFF)
            _check_int("length", length, 1, MAX_PARAMS)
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
        _check_id(self.id, broadcast=True)
        _check_int("instruction", self.instruction, 0, 0xFF)
        object.__setattr__(self, "params", _check_bytes("params", self.params, 0, MAX_PARAMS))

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
    _check_nonempty(packet.items)
    _check_unique(item.id for item in packet.items)
    return packet.encode()


def encode_bulk_read(items: Iterable[tuple[int, int, int]]) -> bytes:
    """Bulk Read: `items` are (id, address, length); replies come back in this order."""
    packet = BulkRead(items)  # type: ignore[arg-type]
    _check_nonempty(packet.items)
    _check_unique(item.id for item in packet.items)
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
        _check_id(self.id, broadcast=False)
        error = _check_int("error", self.error, 0, MAX_ERROR)
        object.__setattr__(self, "error", Protocol1Error(error))
        object.__setattr__(self, "params", _check_bytes("params", self.params, 0, MAX_PARAMS))

    def encode(self) -> bytes:
        return _frame(self.id, int(self.error), self.params)


def encode_status(id: int, error: int = 0, params: bytes = b"") -> bytes:
    """A status packet as a servo (or the simulator) sends it."""
    return StatusPacket(id, error, params).encode()  # type: ignore[arg-type]


# --------------------------------------------------------------------------- stream parsing


class _Verdict(enum.Enum):
    NEED_MORE = enum.auto()  # the candidate may still become a packet
    REJECT = enum.auto()  # not a packet: skip one byte


_E = TypeVar("_E")


def _partial_header(buf: bytearray, pos: int, header: bytes) -> int:
    """Length of the longest tail of buf[pos:] that could still grow into a header."""
    for k in range(min(len(header) - 1, len(buf) - pos), 0, -1):
        if buf.endswith(header[:k]):
            return k
    return 0


class _FrameScanner(Generic[_E]):
    """Resynchronising scanner shared by the parsers of both protocols.

    Subclasses give the header and `_try_frame`, which judges the candidate at `pos`.
    Every input byte ends up either in a packet or in a `Garbage` event, so the events
    account for the whole stream (`BadChecksum` is a zero-size marker).
    """

    _header: ClassVar[bytes]

    def __init__(self) -> None:
        self._buffer = bytearray()
        self.packets = 0
        self.garbage_bytes = 0
        self.bad_checksums = 0

    @property
    def pending(self) -> int:
        """Bytes held back because they may be the start of a packet."""
        return len(self._buffer)

    def feed(self, data: bytes) -> list[_E | Garbage | BadChecksum]:
        """Add received bytes; return the packets and error reports they complete."""
        self._buffer += data
        return self._scan(final=False)

    def flush(self) -> list[_E | Garbage | BadChecksum]:
        """Declare that no more bytes belong to what is buffered (timeout, end of stream).

        An incomplete candidate is abandoned one byte at a time, so complete packets
        behind a false header are still found; the buffer is empty afterwards.
        """
        return self._scan(final=True)

    def _try_frame(self, buf: bytearray, pos: int) -> _Verdict | BadChecksum | tuple[_E, int]:
        raise NotImplementedError

    def _garbage(self, events: list[_E | Garbage | BadChecksum], size: int) -> int:
        if size:
            events.append(Garbage(size))
            self.garbage_bytes += size
        return 0

    def _scan(self, *, final: bool) -> list[_E | Garbage | BadChecksum]:
        buf = self._buffer
        events: list[_E | Garbage | BadChecksum] = []
        pos = skipped = 0
        while pos < len(buf):
            start = buf.find(self._header, pos)
            if start < 0:
                keep = 0 if final else _partial_header(buf, pos, self._header)
                skipped += len(buf) - keep - pos
                pos = len(buf) - keep
                break
            skipped += start - pos
            pos = start
            outcome = self._try_frame(buf, pos)
            if outcome is _Verdict.NEED_MORE:
                if not final:
                    break
                outcome = _Verdict.REJECT
            if outcome is _Verdict.REJECT:
                skipped += 1
                pos += 1
            elif isinstance(outcome, BadChecksum):
                skipped = self._garbage(events, skipped)
                events.append(outcome)
                self.bad_checksums += 1
                skipped, pos = 1, pos + 1
            else:
                packet, size = outcome
                skipped = self._garbage(events, skipped)
                events.append(packet)
                self.packets += 1
                pos += size
        self._garbage(events, skipped)
        del buf[:pos]
        return events


def _split_frame(
    buf: bytearray, pos: int, *, status: bool, max_length: int
) -> _Verdict | BadChecksum | tuple[int, int, bytes, int]:
    """Check the Protocol 1.0 candidate at `pos`: (id, inst/err, params, size) if valid.

    A status packet must come from a servo ID and have bit 7 of ERR clear; an instruction
    may go to broadcast. Every such bound halves the false headers the checksum must catch.
    """
    max_id = MAX_ID if status else BROADCAST_ID
    avail = len(buf) - pos
    if avail < 3:
        return _Verdict.NEED_MORE
    servo_id = buf[pos + 2]
    if servo_id > max_id:
        return _Verdict.REJECT
    if avail < 4:
        return _Verdict.NEED_MORE
    length = buf[pos + 3]
    if not 2 <= length <= max_length:
        return _Verdict.REJECT
    if avail < 5:
        return _Verdict.NEED_MORE
    if status and buf[pos + 4] > MAX_ERROR:
        return _Verdict.REJECT
    size = 4 + length
    if avail < size:
        return _Verdict.NEED_MORE
    end = pos + size - 1
    if checksum(buf[pos + 2 : end]) != buf[end]:
        return BadChecksum(servo_id)
    return servo_id, buf[pos + 4], bytes(buf[pos + 5 : end]), size


def _check_max_length(max_length: int) -> int:
    return _check_int("max_length", max_length, 2, MAX_LENGTH)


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
        servo_id, error, params, size = frame
        return StatusPacket(servo_id, Protocol1Error(error), params), size


class InstructionParser(_FrameScanner[Instruction]):
    """Servo (simulator) side: bytes from the master → typed instructions and error reports.

    Frames whose content is not understood come out as `RawInstruction`.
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
