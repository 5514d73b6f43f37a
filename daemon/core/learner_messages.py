"""Messages between the daemon and its background learner process, over the child's stdin and
stdout: each a 4-byte big-endian length and a pickled dict with a ``"kind"``.

Pickle, because the messages carry a `Config` and numpy rows, and both ends are this
package's own code, parent and child (the pipe is never exposed to anyone else). A frame
longer than `MAX_FRAME` or that does not unpickle to a dict with a kind is a `MessageError`:
the stream cannot be trusted after it, so the reader gives up on the process.

Sans-I/O: `encode` makes bytes, `Decoder.feed` turns bytes into messages.

daemon -> learner: ``setup`` (config, session directory, seed, start weights), ``rows`` (new tick
rows), ``replay`` (on/off), ``train`` (id, minutes, seed), ``evaluate`` (id, weights, seconds),
``adopt`` (weights the replay continues from).
learner -> daemon: ``ready``, ``policy`` (a handed-over version), ``progress``, ``trained``,
``evaluated``, ``failed`` (a request that could not be served), ``error`` (logged).
"""

from __future__ import annotations

import pickle
import struct
from typing import Any

MAX_FRAME = 256 * 1024 * 1024
_HEADER = struct.Struct(">I")


class MessageError(ValueError):
    """A frame that is not a message of this protocol."""


def encode(message: dict[str, Any]) -> bytes:
    body = pickle.dumps(message, protocol=pickle.HIGHEST_PROTOCOL)
    if len(body) > MAX_FRAME:
        raise MessageError(f"message {message.get('kind')!r} is {len(body)} bytes, over "
                           f"{MAX_FRAME}")
    return _HEADER.pack(len(body)) + body


class Decoder:
    """Bytes in, whole messages out."""

    def __init__(self) -> None:
        self._buf = bytearray()

    def feed(self, data: bytes) -> list[dict[str, Any]]:
        self._buf += data
        out = []
        while len(self._buf) >= _HEADER.size:
            (n,) = _HEADER.unpack_from(self._buf)
            if n > MAX_FRAME:
                raise MessageError(f"frame of {n} bytes announced, over {MAX_FRAME}")
            if len(self._buf) < _HEADER.size + n:
                break
            body = bytes(self._buf[_HEADER.size:_HEADER.size + n])
            del self._buf[:_HEADER.size + n]
            try:
                msg = pickle.loads(body)
            except Exception as exc:
                raise MessageError(f"frame does not unpickle: {exc}") from None
            if not isinstance(msg, dict) or not isinstance(msg.get("kind"), str):
                raise MessageError(f"frame is not a message: {type(msg).__name__}")
            out.append(msg)
        return out

    @property
    def pending(self) -> int:
        return len(self._buf)
