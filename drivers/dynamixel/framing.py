"""The resynchronising stream scanner that both codecs' parsers are built on.

A parser subclasses `FrameScanner` with its protocol's header and `_try_frame`, which
judges the candidate packet at a header: need more bytes, reject (skip one byte), a bad
checksum, or a packet and its size.
"""

from __future__ import annotations

import enum
from typing import ClassVar, Generic, TypeVar

from .errors import BadChecksum, Garbage

__all__ = ["FrameScanner", "Verdict", "partial_header"]


class Verdict(enum.Enum):
    NEED_MORE = enum.auto()  # the candidate may still become a packet
    REJECT = enum.auto()  # not a packet: skip one byte


_E = TypeVar("_E")


def partial_header(buf: bytearray, pos: int, header: bytes) -> int:
    """Length of the longest tail of buf[pos:] that could still grow into a header."""
    for k in range(min(len(header) - 1, len(buf) - pos), 0, -1):
        if buf.endswith(header[:k]):
            return k
    return 0


class FrameScanner(Generic[_E]):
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

    def _try_frame(self, buf: bytearray, pos: int) -> Verdict | BadChecksum | tuple[_E, int]:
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
                keep = 0 if final else partial_header(buf, pos, self._header)
                skipped += len(buf) - keep - pos
                pos = len(buf) - keep
                break
            skipped += start - pos
            pos = start
            outcome = self._try_frame(buf, pos)
            if outcome is Verdict.NEED_MORE:
                if not final:
                    break
                outcome = Verdict.REJECT
            if outcome is Verdict.REJECT:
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
