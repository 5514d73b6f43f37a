"""Argument checks shared by the Protocol 1.0 and 2.0 codecs.

Encoders raise `DynamixelEncodeError` for a value the wire cannot carry; the instruction
decoders raise `DynamixelDecodeError` for parameters of the wrong shape (the parsers turn
that into a `RawInstruction`). Both are `ValueError`s.
"""

from __future__ import annotations

from collections.abc import Collection, Iterable, Mapping

from .errors import DynamixelDecodeError, DynamixelEncodeError

__all__ = [
    "as_tuples",
    "check_bytes",
    "check_id",
    "check_int",
    "check_nonempty",
    "check_unique",
    "expect_address",
    "expect_params",
]

_BROADCAST_ID = 0xFE  # the same in both protocols


def check_int(name: str, value: object, lo: int, hi: int) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or not lo <= value <= hi:
        raise DynamixelEncodeError(f"{name} must be an integer in {lo}..{hi}, got {value!r}")
    return value


def check_id(value: object, *, broadcast: bool, max_id: int) -> int:
    """Servo ID 0..max_id, or the broadcast ID where the instruction allows it."""
    is_int = isinstance(value, int) and not isinstance(value, bool)
    if is_int and (0 <= value <= max_id or (broadcast and value == _BROADCAST_ID)):
        return value
    suffix = f" or {_BROADCAST_ID} (broadcast)" if broadcast else ""
    raise DynamixelEncodeError(f"id must be an integer in 0..{max_id}{suffix}, got {value!r}")


def as_tuples(name: str, items: object, width: int) -> list[tuple[object, ...]]:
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


def check_bytes(name: str, value: object, lo: int, hi: int) -> bytes:
    if not isinstance(value, bytes | bytearray | memoryview):
        raise DynamixelEncodeError(f"{name} must be bytes, got {type(value).__name__}")
    data = bytes(value)
    if not lo <= len(data) <= hi:
        raise DynamixelEncodeError(f"{name} must be {lo}..{hi} bytes long, got {len(data)}")
    return data


def check_unique(ids: Iterable[int]) -> None:
    seen: set[int] = set()
    for servo_id in ids:
        if servo_id in seen:
            raise DynamixelEncodeError(f"id {servo_id} appears twice in one group instruction")
        seen.add(servo_id)


def check_nonempty(items: Collection[object]) -> None:
    if not items:
        raise DynamixelEncodeError("a group instruction needs at least one servo")


def expect_params(params: bytes, n: int) -> None:
    if len(params) != n:
        raise DynamixelDecodeError(f"expected {n} parameter bytes, got {len(params)}")


def expect_address(params: bytes) -> None:
    if not params:
        raise DynamixelDecodeError("a write needs an address")
