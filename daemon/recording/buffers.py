"""What the recorder buffers, and how its writer thread appends it: one class per file.

A :class:`Stream` (one ``NAME.bin``) and the :class:`EventFile` (``events.jsonl``) each hold a
bounded in-memory buffer that the event loop appends to without I/O or waiting, and the
writer thread's side of one append-only file: append, cut back a failed write, fsync. When the
writer falls too far behind, the oldest buffered rows are dropped and counted. The format of
what is appended is in :mod:`daemon.recording.format`; the thread that drives this is
:class:`daemon.recording.writer.Recorder`.
"""

from __future__ import annotations

import collections
import contextlib
import logging
import math
import os
import threading
import time
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from daemon.recording.format import encode_chunk

__all__ = ["EventFile", "Stream"]

log = logging.getLogger(__name__)

MAX_CHUNK_BYTES = 1 << 20  # payload cap: a corrupt chunk loses little, a reader never needs much


def write_all(fd: int, data: bytes) -> None:
    """os.write until every byte is out (regular files may write short on signals)."""
    view = memoryview(data)
    while view:
        n = os.write(fd, view)
        view = view[n:]


def _append_bytes(fd: int, data: bytes) -> None:
    """The writer thread's one way to add to a stream or event file (a seam for tests)."""
    write_all(fd, data)


class AppendFile:
    """What a stream and the event file share: a bounded buffer's counters and the writer
    thread's append, cut-back-on-failure and fsync of one append-only file.

    ``_size``, ``_dirty`` and ``_synced_at`` belong to the writer thread (under the recorder's
    I/O lock); the counters are guarded by ``_lock``.
    """

    def __init__(self, path: Path, fd: int, max_rows: int, size: int = 0) -> None:
        self.path = path
        self.max_buffered_rows = max_rows
        self._fd = fd
        self._lock = threading.Lock()  # buffer and counters only; never held during I/O
        self._appended = 0
        self._dropped = 0
        self._written = 0
        self._size = size  # file length up to the last complete append
        self._dirty = False  # written since the last successful fsync
        self._synced_at = time.monotonic()
        self._closed = False
        self._dropped_reported = 0

    def _requeue(self, unwritten: Any) -> None:
        """Put what a failed append held back in front of the buffer, within the bound."""
        raise NotImplementedError

    def _buffered_rows(self) -> int:  # holds self._lock
        raise NotImplementedError

    def _extra_stats(self) -> dict[str, Any]:  # holds self._lock
        return {}

    def _append(self, blob: bytes, rows: int, unwritten: Any) -> None:
        """Append ``blob`` (``rows`` rows); on failure requeue ``unwritten`` and re-raise."""
        try:
            _append_bytes(self._fd, blob)
        except OSError:
            # Cut the partial write back off so the file stays a clean sequence; the reader
            # would resynchronise past it anyway if this fails too.
            try:
                os.ftruncate(self._fd, self._size)
            except OSError:
                # The partial write stays, so a later cut-back must not reach below it into
                # good (already fsynced) data: learn where the file really ends now.
                with contextlib.suppress(OSError):
                    self._size = os.fstat(self._fd).st_size
            self._requeue(unwritten)
            raise
        self._size += len(blob)
        self._dirty = True
        with self._lock:
            self._written += rows

    def _sync(self, cycle_start: float) -> None:
        """End of a cycle: fsync whatever is written but not yet durable."""
        if self._dirty:
            os.fsync(self._fd)
            self._dirty = False
        self._synced_at = cycle_start

    def stats(self, now: float) -> dict[str, Any]:
        """The counters :meth:`Recorder.stats` reports for this file."""
        with self._lock:
            return {
                "rows_appended": self._appended,
                "rows_written": self._written,
                "rows_dropped": self._dropped,
                "rows_buffered": self._buffered_rows(),
                "max_buffered_rows": self.max_buffered_rows,
                "bytes": self._size,
                **self._extra_stats(),
                "last_flush_age_s": max(0.0, now - self._synced_at),
            }

    def buffered_rows(self) -> int:
        """Rows (or event lines) buffered and not yet written."""
        with self._lock:
            return self._buffered_rows()

    def mark_closed(self) -> None:
        """The recorder is closing: later appends are counted as dropped."""
        with self._lock:
            self._closed = True

    def take_new_drops(self) -> tuple[int, int]:
        """(rows dropped since the last call, rows dropped in total): what to report."""
        with self._lock:
            total = self._dropped
            new = total - self._dropped_reported
            self._dropped_reported = total
        return new, total

    def close_file(self) -> None:
        """Close the file descriptor (the writer thread, when it ends)."""
        with contextlib.suppress(OSError):
            os.close(self._fd)


class Stream(AppendFile):
    """One recorded stream: a fixed record layout and a bounded in-memory buffer.

    Made by :meth:`Recorder.stream`. :meth:`append` is safe to call from the event loop.
    """

    def __init__(self, name: str, dtype: np.dtype, path: Path, fd: int, rate_hint_hz: float,
                 max_rows: int, described: list[list[Any]], size: int = 0) -> None:
        super().__init__(path, fd, max_rows, size)
        self.name = name
        self.dtype = dtype
        self.rate_hint_hz = rate_hint_hz
        self.described = described  # the fields as the manifest lists them
        self._layout = [(n, dtype[n].shape, math.prod(dtype[n].shape)) for n in dtype.names]
        self.width = sum(size for _, _, size in self._layout)
        self._pending: collections.deque[np.ndarray] = collections.deque()
        self._buffered = 0
        self._chunks = 0
        self._warned_closed = False

    @property
    def fields(self) -> tuple[str, ...]:
        """Column names, in record order."""
        return tuple(self.dtype.names)

    def __repr__(self) -> str:
        return f"Stream({self.name!r}, {self.described!r})"

    # -- the cheap part, on the caller's thread

    def append(self, rows: Any) -> None:
        """Buffer rows: a structured array of the stream's fields, a mapping column → scalar or
        1-D array (scalars broadcast), or a (rows, columns) numeric array whose columns are the
        fields in order (a sub-array field takes its flattened width; values are cast to each
        field's dtype as numpy assignment does). Copies, never blocks, never does I/O.

        Rows beyond the buffer bound drop the oldest buffered rows (counted in stats); rows
        appended after :meth:`Recorder.close` are dropped and counted too.
        """
        arr = self._coerce(rows)
        n = len(arr)
        if n == 0:
            return
        with self._lock:
            self._appended += n
            if self._closed:
                self._dropped += n
                warn = not self._warned_closed
                self._warned_closed = True
            else:
                warn = False
                self._pending.append(arr)
                self._buffered += n
                if self._buffered > self.max_buffered_rows:
                    self._drop_oldest(self._buffered - self.max_buffered_rows)
        if warn:
            log.warning("recorder: rows appended to stream %r after close are dropped", self.name)

    def _drop_oldest(self, excess: int) -> None:  # holds self._lock
        while excess > 0:
            first = self._pending[0]
            if len(first) <= excess:
                self._pending.popleft()
                k = len(first)
            else:
                self._pending[0] = first[excess:]
                k = excess
            excess -= k
            self._buffered -= k
            self._dropped += k

    def _coerce(self, rows: Any) -> np.ndarray:
        dt = self.dtype
        if isinstance(rows, Mapping):
            return self._from_mapping(rows)
        arr = rows if isinstance(rows, np.ndarray) else np.asarray(rows)
        if arr.dtype.names is not None:
            if arr.ndim > 1:
                raise ValueError(f"stream {self.name!r}: structured rows must be 1-D, got shape "
                                 f"{arr.shape}")
            if arr.dtype == dt:
                return np.array(arr, dtype=dt, copy=True).reshape(-1)
            if set(arr.dtype.names) != set(dt.names):
                raise ValueError(f"stream {self.name!r}: fields {arr.dtype.names} do not match "
                                 f"{dt.names}")
            flat = arr.reshape(-1)
            out = np.empty(len(flat), dt)
            for name in dt.names:
                out[name] = flat[name]
            return out
        if arr.dtype.kind not in "biuf":
            raise TypeError(f"stream {self.name!r}: cannot append {type(rows).__name__} of "
                            f"dtype {arr.dtype}; give a structured array, a mapping or a "
                            f"numeric (rows, {self.width}) array")
        if arr.ndim == 1:
            arr = arr.reshape(1, -1)
        if arr.ndim != 2 or arr.shape[1] != self.width:
            raise ValueError(f"stream {self.name!r}: expected (rows, {self.width}) columns "
                             f"{self.fields}, got shape {arr.shape}")
        out = np.empty(arr.shape[0], dt)
        col = 0
        for name, shape, size in self._layout:
            if shape:
                out[name] = arr[:, col:col + size].reshape((-1, *shape))
            else:
                out[name] = arr[:, col]
            col += size
        return out

    def _from_mapping(self, rows: Mapping[str, Any]) -> np.ndarray:
        missing = [n for n in self.dtype.names if n not in rows]
        extra = [k for k in rows if k not in self.dtype.fields]
        if missing or extra:
            raise ValueError(f"stream {self.name!r}: " + "; ".join(
                ([f"missing columns {missing}"] if missing else [])
                + ([f"unknown columns {extra}"] if extra else [])))
        values: dict[str, np.ndarray] = {}
        length: int | None = None
        for name, shape, _ in self._layout:
            v = np.asarray(rows[name])
            lead = v.ndim - len(shape)
            if lead == 1:
                if length is not None and v.shape[0] != length:
                    raise ValueError(f"stream {self.name!r}: column {name!r} has {v.shape[0]} "
                                     f"rows, others have {length}")
                length = v.shape[0]
            elif lead != 0:
                raise ValueError(f"stream {self.name!r}: column {name!r} has shape {v.shape}; "
                                 f"expected (rows, *{shape}) or {shape}")
            values[name] = v
        out = np.empty(1 if length is None else length, self.dtype)
        for name, v in values.items():
            try:
                out[name] = v
            except ValueError as exc:
                raise ValueError(f"stream {self.name!r}: column {name!r}: {exc}") from None
        return out

    # -- the writer thread's part

    def _take(self) -> list[np.ndarray]:
        with self._lock:
            batch = list(self._pending)
            self._pending.clear()
            self._buffered = 0
        return batch

    def _requeue(self, rows: np.ndarray) -> None:
        """Put rows whose write failed back in front, still within the bound."""
        with self._lock:
            self._pending.appendleft(rows)
            self._buffered += len(rows)
            if self._buffered > self.max_buffered_rows:
                self._drop_oldest(self._buffered - self.max_buffered_rows)

    def write_pending(self, cycle_start: float) -> None:
        """Append the buffered rows as chunks, then fsync (the writer thread's cycle)."""
        batch = self._take()
        if batch:
            data = batch[0] if len(batch) == 1 else np.concatenate(batch)
            per = max(1, MAX_CHUNK_BYTES // self.dtype.itemsize)
            for start in range(0, len(data), per):
                piece = data[start:start + per]
                self._append(encode_chunk(piece), len(piece), data[start:])
                self._chunks += 1
        self._sync(cycle_start)

    def _buffered_rows(self) -> int:  # holds self._lock
        return self._buffered

    def _extra_stats(self) -> dict[str, Any]:  # holds self._lock
        return {"chunks": self._chunks}


class EventFile(AppendFile):
    """The buffered events.jsonl writer (same discipline as Stream, lines instead of rows)."""

    def __init__(self, path: Path, fd: int, max_events: int) -> None:
        super().__init__(path, fd, max_events)
        self._pending: collections.deque[bytes] = collections.deque()

    def add(self, line: bytes, internal: bool = False) -> None:
        """Buffer one event line; ``internal`` lines (the writer's own) are kept after
        close."""
        with self._lock:
            self._appended += 1
            if self._closed and not internal:
                self._dropped += 1
                return
            self._pending.append(line)
            if len(self._pending) > self.max_buffered_rows:
                self._pending.popleft()
                self._dropped += 1

    def write_pending(self, cycle_start: float) -> None:
        """Append the buffered lines, then fsync (the writer thread's cycle)."""
        with self._lock:
            lines = list(self._pending)
            self._pending.clear()
        if lines:
            self._append(b"".join(lines), len(lines), lines)
        self._sync(cycle_start)

    def _requeue(self, lines: list[bytes]) -> None:
        """Put lines whose write failed back in front, still within the bound."""
        with self._lock:
            self._pending.extendleft(reversed(lines))
            while len(self._pending) > self.max_buffered_rows:
                self._pending.popleft()
                self._dropped += 1

    def _buffered_rows(self) -> int:  # holds self._lock
        return len(self._pending)

