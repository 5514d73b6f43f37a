"""The Trigno SDK server's command port, sans I/O: packets, messages, replies, typed errors.

Command port (default 50040; see ``reference/trigno-and-cyberglove.md`` Part A)
==============================================================================

ASCII. On connect the server sends a banner, ``Delsys Trigno System Digital Protocol
Version x.y.z`` ended by CR LF CR LF. A command is sent as ``CMD\\r\\n\\r\\n`` (each command
ends with CR LF, a packet ends with one more CR LF); each reply is text ended by CR LF CR LF
(some base queries carry an extra LF, which is tolerated). Some messages arrive unprompted
(``... PAIRING COMPLETE`` after ``PAIR``), so the reader routes every message
(:class:`ReplyRouter`): unsolicited ones to nobody, the rest to the oldest outstanding
command. Rejections contain ``INVALID`` or ``CANNOT COMPLETE``.

Both sides are here: the client's :func:`encode_command` / :class:`MessageDecoder` and the
server's :class:`PacketDecoder` / :func:`encode_reply` (the simulator uses them), with the
port numbers and slot counts both sides share.
"""

from __future__ import annotations

import math
import re
from collections import deque
from typing import Literal

from drivers.base import DeviceMismatch, DeviceProtocolError

__all__ = [
    "AUX_FLOATS_IM",
    "AUX_FLOATS_LEGACY",
    "BANNER_PREFIX",
    "IM_PORTS",
    "LEGACY_PORTS",
    "N_SLOTS",
    "MessageDecoder",
    "NotMaster",
    "PacketDecoder",
    "PortSet",
    "ReplyRouter",
    "SensorMismatch",
    "TrignoCommandError",
    "encode_command",
    "encode_reply",
    "is_rejection",
    "is_unsolicited",
    "maybe_yes_no",
    "parse_banner",
    "parse_number",
    "yes_no",
]

BANNER_PREFIX = "Delsys Trigno System Digital Protocol Version"
N_SLOTS = 16
AUX_FLOATS_IM = 9  # per slot on the IM/Avanti AUX port: acc xyz, gyro xyz, mag xyz
AUX_FLOATS_LEGACY = 3  # per slot on the legacy ACC port: acc xyz
IM_PORTS = (50040, 50043, 50044)  # command, EMG, AUX
LEGACY_PORTS = (50040, 50041, 50042)

PortSet = Literal["im", "legacy"]


# -- typed errors ------------------------------------------------------------------------------


class NotMaster(DeviceMismatch):
    """This connection is not the SDK server's master, and cannot become it."""

    kind = "not_master"


class SensorMismatch(DeviceMismatch):
    """A slot the configuration uses holds no paired, active sensor."""

    kind = "sensor"


class TrignoCommandError(DeviceProtocolError):
    """The base station refused a command (a reply containing INVALID / CANNOT COMPLETE)."""

    def __init__(self, device: str, command: str, reply: str) -> None:
        super().__init__(device, f"{command!r} refused: {reply!r}")
        self.command = command
        self.reply = reply


# -- framing -----------------------------------------------------------------------------------


def _check_command(text: str) -> str:
    if not text or any(c in text for c in "\r\n") or not text.isascii():
        raise ValueError(f"a Trigno command is one line of ASCII, got {text!r}")
    return text


def encode_command(*commands: str) -> bytes:
    """One packet: each command ended by CR LF, then one more CR LF (``CMD\\r\\n\\r\\n``)."""
    if not commands:
        raise ValueError("at least one command is required")
    return "".join(_check_command(c) + "\r\n" for c in commands).encode("ascii") + b"\r\n"


def encode_reply(text: str) -> bytes:
    """A server message: text ended by CR LF CR LF (latin-1, so ``°`` survives)."""
    return text.encode("latin-1") + b"\r\n\r\n"


# A message ends with CR LF CR LF; base queries may slip an extra LF in between.
_MESSAGE_END = re.compile(rb"\r\n\n?\r\n")


class MessageDecoder:
    """Client side: bytes from the command port → whole messages (banner, replies, events).

    Messages are decoded as latin-1 (``UNITS?`` may hold a degree sign) and stripped of
    surrounding whitespace; empty messages (padding) are dropped.
    """

    def __init__(self, max_bytes: int = 65536) -> None:
        self._buf = bytearray()
        self.max_bytes = int(max_bytes)

    def feed(self, data: bytes) -> list[str]:
        self._buf += data
        out: list[str] = []
        pos = 0
        while True:
            m = _MESSAGE_END.search(self._buf, pos)
            if m is None:
                break
            text = bytes(self._buf[pos:m.start()]).decode("latin-1").strip()
            if text:
                out.append(text)
            pos = m.end()
        if pos:
            del self._buf[:pos]
        if len(self._buf) > self.max_bytes:
            raise ValueError(f"no message end (CR LF CR LF) in {len(self._buf)} bytes")
        return out


class PacketDecoder:
    """Server side: bytes → packets (lists of command lines); a blank line ends a packet.

    Lines end with CR LF (a bare LF is accepted too); surrounding whitespace is stripped.
    """

    def __init__(self, max_bytes: int = 65536) -> None:
        self._buf = bytearray()
        self._lines: list[str] = []
        self.max_bytes = int(max_bytes)

    def feed(self, data: bytes) -> list[list[str]]:
        self._buf += data
        packets: list[list[str]] = []
        while True:
            i = self._buf.find(b"\n")
            if i < 0:
                break
            line = bytes(self._buf[:i]).decode("latin-1").strip()
            del self._buf[:i + 1]
            if line:
                self._lines.append(line)
            elif self._lines:
                packets.append(self._lines)
                self._lines = []
        if len(self._buf) > self.max_bytes:
            raise ValueError(f"command line longer than {self.max_bytes} bytes")
        return packets


# -- messages ----------------------------------------------------------------------------------


def is_rejection(reply: str) -> bool:
    """The base refused the command (``INVALID COMMAND``, ``CANNOT COMPLETE``, …)."""
    r = reply.upper()
    return "INVALID" in r or "CANNOT COMPLETE" in r


def is_unsolicited(message: str) -> bool:
    """A message the server sends on its own: the late ``... PAIRING COMPLETE`` line."""
    m = message.upper()
    return "COMPLETE" in m and "CANNOT" not in m


def parse_banner(text: str) -> str | None:
    """The protocol version in a banner (``'3.6.0'``), or None if it is not a Trigno banner."""
    if not text.startswith(BANNER_PREFIX):
        return None
    return text[len(BANNER_PREFIX):].strip() or ""


class ReplyRouter:
    """Matches messages to outstanding commands, oldest first; unsolicited ones to nobody.

    ``expect(command)`` returns a token; ``receive(message)`` returns the token whose reply
    it is, or None for an unsolicited message (a pairing event, the banner, anything that
    arrives with no command outstanding).
    """

    def __init__(self) -> None:
        self._pending: deque[tuple[int, str]] = deque()
        self._next = 0

    def expect(self, command: str) -> int:
        self._next += 1
        self._pending.append((self._next, command))
        return self._next

    def receive(self, message: str) -> int | None:
        if not self._pending or is_unsolicited(message):
            return None
        return self._pending.popleft()[0]

    def clear(self) -> list[int]:
        tokens = [t for t, _ in self._pending]
        self._pending.clear()
        return tokens

    @property
    def outstanding(self) -> tuple[str, ...]:
        return tuple(c for _, c in self._pending)


# -- reply values ------------------------------------------------------------------------------


def maybe_yes_no(reply: str) -> bool | None:
    """YES/NO as a bool, anything else (garbage, a refusal) as None."""
    try:
        return yes_no(reply)
    except ValueError:
        return None


def yes_no(reply: str) -> bool:
    """YES/ON/TRUE (or ``... ON``) as True, NO/OFF/FALSE (or ``... OFF``) as False."""
    r = reply.strip().upper()
    if r in ("YES", "ON", "TRUE") or r.endswith(" ON"):
        return True
    if r in ("NO", "OFF", "FALSE") or r.endswith(" OFF"):
        return False
    raise ValueError(f"expected YES/NO, got {reply!r}")


_NUMBER = re.compile(r"[-+]?(?:\d+\.?\d*|\.\d+)(?:[eE][-+]?\d+)?")


def parse_number(reply: str) -> float:
    """The first number in a reply (``'0.0135'``, ``'1925.92592592593'``); it must be finite."""
    m = _NUMBER.search(reply)
    if m is None:
        raise ValueError(f"expected a number, got {reply!r}")
    v = float(m.group())
    if not math.isfinite(v):
        raise ValueError(f"expected a finite number, got {reply!r}")
    return v
