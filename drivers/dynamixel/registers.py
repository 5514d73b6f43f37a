"""Register values: the little-endian integers of a Dynamixel control table (both protocols).

`pack_value` / `unpack_value` convert one 1-, 2- or 4-byte register; `unpack_fields` splits
a block read from one address into named registers.
"""

from __future__ import annotations

from collections.abc import Collection, Mapping
from typing import TypeVar

from .errors import DynamixelDecodeError, DynamixelEncodeError
from .validation import check_int

__all__ = ["pack_value", "unpack_fields", "unpack_value"]


def pack_value(value: int, size: int, *, signed: bool = False) -> bytes:
    """Little-endian bytes of a 1-, 2- or 4-byte register value."""
    check_int("value", value, -(2**31), 2**32 - 1)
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
