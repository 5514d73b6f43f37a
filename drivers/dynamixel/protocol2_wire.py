"""Dynamixel Protocol 2.0 packet framing, both ways (sans-I/O).

A packet is ``FF FF FD | 00 | ID | LEN_L LEN_H | INST | [ERR] | params... | CRC_L CRC_H``.
Here: the constants, the instruction codes (`Opcode`), CRC-16/BUYPASS (`crc16`), byte
stuffing, `frame` to build a packet and `split_frame` to judge a candidate in a receive
buffer (for the stream parsers).
"""

from __future__ import annotations

import enum

from .errors import BadChecksum, DynamixelEncodeError
from .framing import Verdict
from .validation import check_id, check_int

__all__ = [
    "BROADCAST_ID",
    "HEADER",
    "MAX_ID",
    "MAX_LENGTH",
    "MAX_PACKET_SIZE",
    "RESERVED",
    "Opcode",
    "add_stuffing",
    "check_max_length",
    "check_servo_id",
    "crc16",
    "frame",
    "remove_stuffing",
    "split_frame",
    "u16",
]

HEADER = b"\xff\xff\xfd"
RESERVED = 0x00  # the byte after the header
BROADCAST_ID = 0xFE
MAX_ID = 0xFC  # 252: 0xFD and 0xFF are never IDs
MAX_PACKET_SIZE = 1024  # the SDK refuses to send or accept more (its buffer size)
MAX_LENGTH = MAX_PACKET_SIZE - 7  # LEN of the largest packet
_STUFF_FROM = HEADER
_STUFF_TO = HEADER + b"\xfd"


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



def check_servo_id(value: object, *, broadcast: bool = True) -> int:
    return check_id(value, broadcast=broadcast, max_id=MAX_ID)


def u16(value: int) -> bytes:
    """A 2-byte little-endian address, length or CRC."""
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


def frame(servo_id: int, code: int, payload: bytes, *, stuff: bool = True) -> bytes:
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
    packet = HEADER + bytes((RESERVED, servo_id)) + u16(len(body) + 2) + body
    return packet + u16(crc16(packet))



def split_frame(
    buf: bytearray, pos: int, *, status: bool, max_length: int
) -> Verdict | BadChecksum | tuple[int, int, bytes, int]:
    """Check the Protocol 2.0 candidate at `pos`: (id, inst, payload, size) if valid.

    `status` selects status packets (INST 0x55) or instructions (anything else). The
    payload is unstuffed, except in a status packet from ID 0xFE (Fast Sync Read).
    """
    avail = len(buf) - pos
    if avail < 4:
        return Verdict.NEED_MORE
    if buf[pos + 3] != RESERVED:  # also skips a stuffed FF FF FD FD
        return Verdict.REJECT
    if avail < 5:
        return Verdict.NEED_MORE
    servo_id = buf[pos + 4]
    if servo_id > MAX_ID and servo_id != BROADCAST_ID:
        return Verdict.REJECT
    if avail < 8:
        return Verdict.NEED_MORE
    length = buf[pos + 5] | buf[pos + 6] << 8
    code = buf[pos + 7]
    if not (4 if status else 3) <= length <= max_length or (code == Opcode.STATUS) != status:
        return Verdict.REJECT
    size = 7 + length
    if avail < size:
        return Verdict.NEED_MORE
    end = pos + size - 2
    if crc16(buf[pos:end]) != buf[end] | buf[end + 1] << 8:
        return BadChecksum(servo_id)
    body = bytes(buf[pos + 7 : end])  # INST onwards, as the sender stuffed it
    if not (status and servo_id == BROADCAST_ID):
        body = remove_stuffing(body)  # never touches INST: it removes a pattern's 4th byte
    return servo_id, code, body[1:], size


def check_max_length(max_length: int) -> int:
    return check_int("max_length", max_length, 4, MAX_LENGTH)  # packets must stay encodable
