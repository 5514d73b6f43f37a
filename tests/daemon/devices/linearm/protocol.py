"""The linearm wire protocol, sans I/O: one ASCII line per request, one per reply.

    HELLO                -> LINEARM <n joints>
    READ                 -> STATE <position rad> ... <velocity rad/s> ...
    MOVE <v rad/s> ...   -> OK
    HOLD                 -> OK
    TORQUE 0|1           -> OK
    anything else        -> ERR <why>
"""

from __future__ import annotations

from collections.abc import Sequence


class LineProtocolError(ValueError):
    """A line the protocol does not allow."""


def request(verb: str, *values: float) -> bytes:
    return (" ".join([verb, *(repr(float(v)) for v in values)]) + "\n").encode("ascii")


def parse_line(line: bytes) -> tuple[str, list[float]]:
    """(verb, numbers) of one line (without its newline)."""
    try:
        words = line.decode("ascii").split()
        return words[0], [float(w) for w in words[1:]]
    except (UnicodeDecodeError, IndexError, ValueError):
        raise LineProtocolError(f"not a linearm line: {line!r}") from None


def state_reply(positions: Sequence[float], velocities: Sequence[float]) -> bytes:
    return request("STATE", *positions, *velocities)


def parse_state(line: bytes, n: int) -> tuple[list[float], list[float]]:
    verb, values = parse_line(line)
    if verb != "STATE" or len(values) != 2 * n:
        raise LineProtocolError(f"expected STATE with {2 * n} numbers, got {line!r}")
    return values[:n], values[n:]
