"""Dynamixel Protocol 1.0 packet framing, both ways (sans-I/O).

A packet is ``FF FF | ID | LEN | INST/ERR | params... | CHK``: LEN counts INST/ERR, the
parameters and CHK; CHK is the bitwise NOT of the low byte of the sum of every byte from
ID to the last parameter. Here: the constants, the instruction codes (`Opcode`), `frame`
to build a packet and `split_frame` to judge a candidate in a receive buffer (for the
stream parsers).
"""

from __future__ import annotations

import enum

from .errors import BadChecksum, DynamixelEncodeError
from .framing import Verdict
from .validation import check_id, check_int

__all__ = [
    "BROADCAST_ID",
    "HEADER",
    "MAX_ERROR",
    "MAX_ID",
    "MAX_LENGTH",
    "MAX_PARAMS",
    "Opcode",
    "check_max_length",
    "check_servo_id",
    "checksum",
    "frame",
    "split_frame",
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


def check_servo_id(value: object, *, broadcast: bool) -> int:
    """A Protocol 1.0 servo ID (0..253), or broadcast where the instruction allows it."""
    return check_id(value, broadcast=broadcast, max_id=MAX_ID)


def checksum(body: bytes) -> int:
    """Protocol 1.0 checksum of the bytes from ID to the last parameter."""
    return ~sum(body) & 0xFF


def frame(servo_id: int, code: int, params: bytes) -> bytes:
    """A packet: header, ID, LEN, the instruction (or error) byte, params, checksum."""
    if len(params) > MAX_PARAMS:
        raise DynamixelEncodeError(
            f"{len(params)} parameter bytes exceed the Protocol 1.0 maximum of {MAX_PARAMS}"
        )
    body = bytes((servo_id, len(params) + 2, code)) + params
    return HEADER + body + bytes((checksum(body),))


def split_frame(
    buf: bytearray, pos: int, *, status: bool, max_length: int
) -> Verdict | BadChecksum | tuple[int, int, bytes, int]:
    """Check the Protocol 1.0 candidate at `pos`: (id, inst/err, params, size) if valid.

    A status packet must come from a servo ID and have bit 7 of ERR clear; an instruction
    may go to broadcast. Every such bound halves the false headers the checksum must catch.
    """
    max_id = MAX_ID if status else BROADCAST_ID
    avail = len(buf) - pos
    if avail < 3:
        return Verdict.NEED_MORE
    servo_id = buf[pos + 2]
    if servo_id > max_id:
        return Verdict.REJECT
    if avail < 4:
        return Verdict.NEED_MORE
    length = buf[pos + 3]
    if not 2 <= length <= max_length:
        return Verdict.REJECT
    if avail < 5:
        return Verdict.NEED_MORE
    if status and buf[pos + 4] > MAX_ERROR:
        return Verdict.REJECT
    size = 4 + length
    if avail < size:
        return Verdict.NEED_MORE
    end = pos + size - 1
    if checksum(buf[pos + 2 : end]) != buf[end]:
        return BadChecksum(servo_id)
    return servo_id, buf[pos + 4], bytes(buf[pos + 5 : end]), size


def check_max_length(max_length: int) -> int:
    return check_int("max_length", max_length, 2, MAX_LENGTH)
