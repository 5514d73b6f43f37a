"""The session's event log, with runs of the same line coalesced.

`events.jsonl` is for people reading what happened in a session. The same event again and
again in a row (a script clearing faults in a loop, a device failing to reconnect at every
backoff step) would drown the rest, so a repeat of the line just written, within `window_s`
of it, is only counted. The count goes out as one more line of that event,
``"repeated": n``, at the time of the last repeat, before the next different event (or when
the log is flushed at the end of the session). Different events are never merged: two
alternating mode changes are two lines each time.
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable
from typing import Any

#: write(kind, when, data): `when` is the clock time of the event (or of the last repeat).
Write = Callable[[str, float, dict[str, Any]], None]


class EventLog:
    def __init__(self, write: Write, clock: Callable[[], float] = time.monotonic,
                 window_s: float = 10.0) -> None:
        self._write = write
        self._clock = clock
        self.window_s = window_s
        self._last: tuple[str, str, dict[str, Any]] | None = None  # key, kind, data
        self._last_written = -float("inf")
        self._repeats = 0
        self._repeat_t = 0.0

    def __call__(self, kind: str, **data: Any) -> None:
        now = self._clock()
        key = kind + json.dumps(data, sort_keys=True, default=str)
        if (self._last is not None and key == self._last[0]
                and now - self._last_written < self.window_s):
            self._repeats += 1
            self._repeat_t = now
            return
        self.flush()
        self._write(kind, now, data)
        self._last = (key, kind, data)
        self._last_written = now

    def flush(self) -> None:
        """Write the outstanding repeat count, if any."""
        if self._repeats and self._last is not None:
            _, kind, data = self._last
            self._write(kind, self._repeat_t, {**data, "repeated": self._repeats})
        self._repeats = 0
