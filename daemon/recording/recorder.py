"""Crash-safe recording of a daemon session: one directory, one append-only file per stream.

The daemon records every stream with its own timestamps (raw EMG at full rate, AUX/IMU, glove
records, arm states, commands before and after the safety gate, targets, tick timing) plus
events (mode changes, faults, notes) and a manifest (configuration, versions, device
information). A power cut or ``kill -9`` loses at most about one second; what is on disk always
reads back, with any torn or corrupt piece skipped and reported. Every stream file describes
itself, so a recording whose manifest is lost or damaged still reads and exports.

Writing
=======

:class:`Recorder` is used from the asyncio event loop. :meth:`Stream.append` and
:meth:`Recorder.event` only copy into an in-memory buffer (microseconds, no I/O, no waiting on
the writer). A dedicated writer thread wakes every ``flush_s`` (default 0.5 s), appends each
stream's buffered rows to its file as one or more chunks and calls ``os.fsync`` on every file
it wrote, so data appended before a cycle starts is durable when the cycle ends: a crash loses
at most ``flush_s`` plus one write-and-fsync. Buffers are bounded: when the writer falls more
than ``max_buffer_s`` of data behind (``max_buffer_s × rate_hint_hz`` rows, at least 64), the
*oldest* buffered rows of that stream are dropped and counted (:meth:`Recorder.stats`; the
writer also logs a warning and writes a ``recorder_dropped`` event). A failed write (disk full,
I/O error) is cut back off the file, logged, counted and retried on the next cycle.

:class:`Recorder` construction, :meth:`Recorder.stream` and :meth:`Recorder.close` do blocking
file I/O (create, fsync, rename, join): call them at setup and shutdown, not per tick (or
through ``asyncio.to_thread``). A recorder that is never closed is flushed when the
interpreter's main thread ends, so a forgotten ``close()`` cannot hang the process at exit.

On-disk format (version 2)
==========================

A recording is a directory holding exactly these files (a reader ignores any others):

``manifest.json``
    One UTF-8 JSON object. It is replaced atomically (written to ``.manifest.json.tmp``,
    fsynced, renamed over ``manifest.json``, directory fsynced) when the recording starts, when
    a stream is added and when the recording is closed, so it is always complete. Keys:

    - ``"format": "bento-lfd-recording"``, ``"format_version": 2``;
    - ``"created"``: ``{"wall": ISO 8601 UTC time, "monotonic": the time origin}`` — the
      origin is the host's ``time.monotonic()`` value that stream ``t`` columns and event
      ``t`` values count from;
    - ``"recorder"``: ``{"python", "numpy", "platform", "hostname", "pid"}``;
    - every key of the caller's manifest (configuration, versions, device information);
    - ``"streams"``: stream name → ``{"file": "NAME.bin", "fields": [[column, dtype], ...],
      "record_size": bytes per row, "rate_hint_hz": float}``. ``dtype`` is a numpy type
      string, always little-endian or byte-order free (``"<f8"``, ``"<i8"``, ``"<f4"``,
      ``"|u1"``, ``"|b1"``); an optional third element is a sub-array shape, e.g.
      ``["emg", "<f4", [16]]`` (16 values per row). A row is the packed (no padding) record of
      the fields in order, i.e. ``numpy.dtype([(column, dtype, *shape), ...])``;
    - ``"events": {"file": "events.jsonl"}``;
    - ``"closed"`` — only after a clean :meth:`Recorder.close`: ``{"wall", "t", "streams":
      {name: {"rows", "dropped"}}, "events": {"rows", "dropped"}, "write_errors"}``. A
      recording without it was cut short (crash, kill, power loss).

    Stream names match ``[a-z0-9_]+``; column names ``[A-Za-z_][A-Za-z0-9_]*``. The recorder
    adds no implicit column: by convention the daemon puts ``t`` (``<f8``, monotonic seconds
    since the origin) first in every stream.

``NAME.bin``
    A *stream header* chunk, then a sequence of data chunks, and nothing else. Each chunk is a
    24-byte header followed by its payload; all integers are little-endian (``struct`` format
    ``"<4sHHIIII"``):

    ====== ==== ===== ==========================================================
    offset size type  field
    ====== ==== ===== ==========================================================
    0      4    bytes magic: ``b"BLFC"`` (data), ``b"BLFS"`` (stream header)
    4      2    u16   chunk format version, 1
    6      2    u16   header size in bytes, 24
    8      4    u32   row count N (0 in the stream header)
    12     4    u32   payload length L in bytes (data: N × record_size)
    16     4    u32   ``zlib.crc32`` of the L payload bytes
    20     4    u32   ``zlib.crc32`` of header bytes 0..19
    24     L          payload: data, N records of the stream's dtype, back to back;
                      stream header, one UTF-8 JSON object (below)
    ====== ==== ===== ==========================================================

    The stream header is written and fsynced when the stream is declared, before the manifest
    lists it, and never changes. Its JSON repeats everything the manifest says about the
    stream and the session, so that the file can be read without the manifest: ``"format"``,
    ``"format_version": 2``, ``"stream"`` (NAME), ``"index"`` (declaration order, from 0),
    ``"fields"``, ``"record_size"``, ``"rate_hint_hz"`` (as in the manifest's stream entry) and
    ``"session"``: the manifest's ``created``, ``recorder`` and every key of the caller's
    manifest. It is *valid* when the magic, CRCs, version and header size are as in the table,
    N = 0, all L payload bytes are present, and the payload is such a JSON object with a
    usable schema.

    A data chunk is *valid* when the magic matches, the header CRC matches, version is 1,
    header size is 24, L = N × record_size, all L payload bytes are present and the payload
    CRC matches. Data chunks are in append order; one holds the rows buffered during one
    writer cycle, split so that a payload exceeds 1 MiB only when a single row does.

``events.jsonl``
    One JSON object per ``\\n``-terminated UTF-8 line, in append order:
    ``{"t": seconds since the origin, "wall": ISO 8601 UTC, "kind": str, ...data}``.
    Non-finite floats are written as ``NaN``/``Infinity``/``-Infinity`` (Python's ``json``
    reads them); values JSON cannot hold are written as their ``str()``.

Format 1 (still read) is the same without stream headers: a ``NAME.bin`` is data chunks from
offset 0, and only the manifest (``"format_version": 1``) gives its layout.

Reading
=======

:func:`read_stream` and :func:`read_session` need only numpy and the standard library. A
stream file is decoded from just after its stream header (offset 0 in a format-1 file): a
valid chunk contributes its rows and reading continues right after it; anything else is
*damage* — reading resynchronises at the next offset holding ``b"BLFC"`` followed by a valid
header (magic, CRCs and sizes as above), so one bad chunk loses only itself. Damage that runs
to the end of the file is a *torn tail* (what a crash leaves: a partial header, a partial
payload, a bad CRC in the last chunk, or zeros); damage followed by valid chunks is a corrupt
chunk in the middle. Both are skipped and described in the :class:`ReadReport` (offset,
length, reason); neither raises. In ``events.jsonl`` a line that is not a JSON object, or a
last line without its ``\\n``, is skipped and reported the same way. Reading a recording that
is still being written reports the chunk in progress as a torn tail.

A stream's layout comes from its own header when that is valid (CRC-checked, unlike the
manifest; a manifest that disagrees is logged and overruled), else from the manifest (format
1, or a damaged header, which is then skipped as damage). The session's manifest is
``manifest.json``; when that is missing, unreadable, truncated or not a manifest, it is
rebuilt from the stream headers — every stream and the session metadata, but no ``closed``
summary, so :attr:`Session.closed_cleanly` is then False — and a warning names the problem
and the files used (:attr:`Session.manifest_source` says ``"stream headers"``). A manifest of
a newer format version is refused, never guessed around. :class:`RecordingError`, whose
message names the path, is raised only for a missing directory, an unknown stream name, a
newer format, or a recording with neither a usable manifest nor a stream header.

A minimal reader with numpy only (``d`` the directory, ``name`` the stream)::

    import json, struct, zlib, numpy as np
    from pathlib import Path
    buf, pos, parts = Path(d, name + ".bin").read_bytes(), 0, []
    if buf[:4] == b"BLFS":  # format 2: the stream header holds the schema
        pos = 24 + struct.unpack_from("<I", buf, 12)[0]
        s = json.loads(buf[24:pos])
    else:  # format 1: only the manifest has it
        s = json.loads(Path(d, "manifest.json").read_text("utf-8"))["streams"][name]
    dt = np.dtype([(f[0], f[1], tuple(f[2])) if len(f) > 2 else (f[0], f[1])
                   for f in s["fields"]])
    while pos + 24 <= len(buf):
        magic, ver, hsize, n, size, pcrc, hcrc = struct.unpack_from("<4sHHIIII", buf, pos)
        payload = buf[pos + 24:pos + 24 + size]
        if (magic != b"BLFC" or zlib.crc32(buf[pos:pos + 20]) != hcrc or len(payload) != size
                or zlib.crc32(payload) != pcrc):
            break  # torn tail (read_stream also resynchronises past corrupt chunks)
        parts.append(np.frombuffer(payload, dt))
        pos += 24 + size
    rows = np.concatenate(parts) if parts else np.empty(0, dt)
"""

from __future__ import annotations

import collections
import contextlib
import dataclasses
import datetime
import enum
import json
import logging
import math
import mmap
import os
import platform
import re
import socket
import struct
import threading
import time
import zlib
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from types import TracebackType
from typing import Any

import numpy as np

__all__ = [
    "CHUNK_HEADER",
    "FORMAT",
    "FORMAT_VERSION",
    "MAGIC",
    "STREAM_MAGIC",
    "SUPPORTED_FORMAT_VERSIONS",
    "Damage",
    "ReadReport",
    "Recorder",
    "RecordingError",
    "Session",
    "Stream",
    "encode_chunk",
    "encode_stream_header",
    "is_recording",
    "read_events",
    "read_manifest",
    "read_session",
    "read_stream",
]

log = logging.getLogger(__name__)

FORMAT = "bento-lfd-recording"
FORMAT_VERSION = 2
SUPPORTED_FORMAT_VERSIONS = (1, 2)  # 1: the same without stream headers
MAGIC = b"BLFC"
STREAM_MAGIC = b"BLFS"  # the stream header chunk, first in every NAME.bin of format 2
CHUNK_VERSION = 1
CHUNK_HEADER = struct.Struct("<4sHHIIII")
HEADER_SIZE = CHUNK_HEADER.size  # 24
_HEAD = struct.Struct("<4sHHIII")  # the header bytes covered by the header CRC
MAX_CHUNK_BYTES = 1 << 20  # payload cap: a corrupt chunk loses little, a reader never needs much
MIN_BUFFER_ROWS = 64  # a low rate hint must not make a short burst look like a stalled writer
MAX_BUFFER_EVENTS = 10_000
MANIFEST = "manifest.json"
EVENTS = "events.jsonl"
DROP_EVENT = "recorder_dropped"

_STREAM_NAME = re.compile(r"[a-z0-9_]+\Z")
_COLUMN_NAME = re.compile(r"[A-Za-z_][A-Za-z0-9_]*\Z")
_RESERVED_KEYS = frozenset({"format", "format_version", "created", "recorder", "streams",
                            "events", "closed"})
_RESERVED_EVENT_KEYS = frozenset({"t", "wall", "kind"})
_NEW_FILE = os.O_WRONLY | os.O_CREAT | os.O_EXCL | os.O_APPEND | getattr(os, "O_CLOEXEC", 0)


class RecordingError(ValueError):
    """A missing or unreadable recording (directory, manifest, stream); names the path."""


# ---------------------------------------------------------------------------------------------
# small helpers


def _wall(now_monotonic: float | None = None, origin: tuple[float, datetime.datetime] | None
          = None) -> str:
    """ISO 8601 UTC; derived from the monotonic clock when an origin is given (no NTP jumps)."""
    if origin is None or now_monotonic is None:
        return datetime.datetime.now(datetime.UTC).isoformat(timespec="microseconds")
    t0, wall0 = origin
    return (wall0 + datetime.timedelta(seconds=now_monotonic - t0)).isoformat(
        timespec="microseconds")


def _json_default(obj: Any) -> Any:
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, os.PathLike):
        return os.fspath(obj)
    if isinstance(obj, enum.Enum):
        return obj.value
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return dataclasses.asdict(obj)
    if isinstance(obj, (set, frozenset)):
        return sorted(obj, key=repr)
    if isinstance(obj, bytes):
        return obj.hex()
    return str(obj)  # a recording must never fail because a value is exotic


def _dumps(obj: Any, indent: int | None = None) -> str:
    return json.dumps(obj, default=_json_default, ensure_ascii=False, indent=indent,
                      separators=None if indent else (",", ":"))


def _write_all(fd: int, data: bytes) -> None:
    """os.write until every byte is out (regular files may write short on signals)."""
    view = memoryview(data)
    while view:
        n = os.write(fd, view)
        view = view[n:]


def _append_bytes(fd: int, data: bytes) -> None:
    """The writer thread's one way to add to a stream or event file (a seam for tests)."""
    _write_all(fd, data)


def _fsync_dir(directory: Path) -> None:
    with contextlib.suppress(OSError):  # not every filesystem lets a directory be fsynced
        fd = os.open(directory, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)


def _atomic_write_text(path: Path, text: str) -> None:
    tmp = path.with_name(f".{path.name}.tmp")
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC | getattr(os, "O_CLOEXEC", 0),
                 0o644)
    try:
        _write_all(fd, text.encode("utf-8"))
        os.fsync(fd)
    finally:
        os.close(fd)
    os.replace(tmp, path)
    _fsync_dir(path.parent)


def encode_chunk(records: np.ndarray) -> bytes:
    """One chunk (header + payload) holding ``records``, a 1-D structured array."""
    payload = np.ascontiguousarray(records).tobytes()
    head = _HEAD.pack(MAGIC, CHUNK_VERSION, HEADER_SIZE, len(records), len(payload),
                      zlib.crc32(payload))
    return head + struct.pack("<I", zlib.crc32(head)) + payload


def encode_stream_header(schema: Mapping[str, Any]) -> bytes:
    """The stream header chunk holding ``schema`` (a JSON object) as its payload."""
    payload = _dumps(schema).encode("utf-8")
    head = _HEAD.pack(STREAM_MAGIC, CHUNK_VERSION, HEADER_SIZE, 0, len(payload),
                      zlib.crc32(payload))
    return head + struct.pack("<I", zlib.crc32(head)) + payload


def _make_dtype(where: str, fields: Sequence[Sequence[Any]]) -> tuple[np.dtype, list[list[Any]]]:
    """Packed little-endian structured dtype and its manifest form from (column, dtype[, shape])."""
    if isinstance(fields, (str, bytes)) or not isinstance(fields, Sequence) or not fields:
        raise ValueError(f"{where}: fields must be a non-empty sequence of (column, dtype)")
    specs: list[tuple[Any, ...]] = []
    described: list[list[Any]] = []
    seen: set[str] = set()
    for spec in fields:
        if isinstance(spec, (str, bytes)) or not isinstance(spec, Sequence) or len(spec) not in (
                2, 3):
            raise ValueError(f"{where}: field {spec!r} is not (column, dtype) or "
                             f"(column, dtype, shape)")
        name, type_str = spec[0], spec[1]
        if not isinstance(name, str) or not _COLUMN_NAME.match(name):
            raise ValueError(f"{where}: column name {name!r} must match [A-Za-z_][A-Za-z0-9_]*")
        if name in seen:
            raise ValueError(f"{where}: column {name!r} appears twice")
        seen.add(name)
        try:
            base = np.dtype(type_str)
        except (TypeError, ValueError):
            raise ValueError(f"{where}: column {name!r}: {type_str!r} is not a numpy dtype"
                             ) from None
        if base.names is not None or base.subdtype is not None or base.kind not in "biuf":
            raise ValueError(f"{where}: column {name!r}: dtype {type_str!r} must be a bool, "
                             f"integer or float scalar type")
        if base.byteorder == ">":
            raise ValueError(f"{where}: column {name!r}: dtype {type_str!r} is big-endian; "
                             f"records are little-endian")
        base = base.newbyteorder("<")
        shape: tuple[int, ...] = ()
        if len(spec) == 3:
            raw = spec[2]
            shape = (raw,) if isinstance(raw, int) else tuple(raw)
            if not all(isinstance(k, int) and k > 0 for k in shape):
                raise ValueError(f"{where}: column {name!r}: shape {raw!r} must be positive "
                                 f"integers")
        specs.append((name, base, shape) if shape else (name, base))
        described.append([name, base.str, list(shape)] if shape else [name, base.str])
    return np.dtype(specs), described


def _dtype_from_manifest(where: str, entry: Any) -> np.dtype:
    try:
        fields = [tuple(f[:2]) + ((tuple(f[2]),) if len(f) > 2 else ()) for f in entry["fields"]]
        dtype, _ = _make_dtype(where, fields)
        size = int(entry["record_size"])
    except (KeyError, TypeError, ValueError, IndexError) as exc:
        raise RecordingError(f"{where}: bad stream schema in the manifest ({exc})") from None
    if dtype.itemsize != size:
        raise RecordingError(f"{where}: record_size {size} does not match the fields "
                             f"({dtype.itemsize} bytes)")
    return dtype


# ---------------------------------------------------------------------------------------------
# writing


class _AppendFile:
    """What a stream and the event log share: a bounded buffer's counters and the writer
    thread's append, cut-back-on-failure and fsync of one append-only file.

    ``_size``, ``_dirty`` and ``_synced_at`` belong to the writer thread (under the recorder's
    I/O lock); the counters are guarded by ``_lock``.
    """

    def __init__(self, path: Path, fd: int, max_rows: int) -> None:
        self.path = path
        self.max_buffered_rows = max_rows
        self._fd = fd
        self._lock = threading.Lock()  # buffer and counters only; never held during I/O
        self._appended = 0
        self._dropped = 0
        self._written = 0
        self._size = 0  # file length up to the last complete append
        self._dirty = False  # written since the last successful fsync
        self._synced_at = time.monotonic()
        self._closed = False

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

    def _stats(self, now: float) -> dict[str, Any]:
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


class Stream(_AppendFile):
    """One recorded stream: a fixed record layout and a bounded in-memory buffer.

    Made by :meth:`Recorder.stream`. :meth:`append` is safe to call from the event loop.
    """

    def __init__(self, name: str, dtype: np.dtype, path: Path, fd: int, rate_hint_hz: float,
                 max_rows: int, described: list[list[Any]]) -> None:
        super().__init__(path, fd, max_rows)
        self.name = name
        self.dtype = dtype
        self.rate_hint_hz = rate_hint_hz
        self._described = described
        self._layout = [(n, dtype[n].shape, math.prod(dtype[n].shape)) for n in dtype.names]
        self.width = sum(size for _, _, size in self._layout)
        self._pending: collections.deque[np.ndarray] = collections.deque()
        self._buffered = 0
        self._dropped_reported = 0
        self._chunks = 0
        self._warned_closed = False

    @property
    def fields(self) -> tuple[str, ...]:
        """Column names, in record order."""
        return tuple(self.dtype.names)

    def __repr__(self) -> str:
        return f"Stream({self.name!r}, {self._described!r})"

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

    def _write_pending(self, cycle_start: float) -> None:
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


class _EventLog(_AppendFile):
    """The buffered events.jsonl writer (same discipline as Stream, lines instead of rows)."""

    def __init__(self, path: Path, fd: int, max_events: int) -> None:
        super().__init__(path, fd, max_events)
        self._pending: collections.deque[bytes] = collections.deque()

    def add(self, line: bytes, internal: bool = False) -> None:
        with self._lock:
            self._appended += 1
            if self._closed and not internal:
                self._dropped += 1
                return
            self._pending.append(line)
            if len(self._pending) > self.max_buffered_rows:
                self._pending.popleft()
                self._dropped += 1

    def _write_pending(self, cycle_start: float) -> None:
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


class Recorder:
    """A session recording in ``directory`` (see the module docstring for the format).

    ``manifest``: JSON-serialisable metadata (configuration, versions, device information),
    stored at the top level of ``manifest.json``; the keys the recorder writes itself are
    reserved. ``flush_s``: the writer's cycle (fsync cadence). ``max_buffer_s``: how far the
    writer may fall behind before the oldest rows are dropped. ``t0``: the session's time
    origin on ``time.monotonic()`` (default: now); event times count from it and the daemon
    should count its ``t`` columns from it too (:meth:`now`).
    """

    def __init__(self, directory: str | os.PathLike[str], manifest: Mapping[str, Any],
                 flush_s: float = 0.5, max_buffer_s: float = 10.0, *,
                 t0: float | None = None) -> None:
        if not (math.isfinite(flush_s) and flush_s > 0):
            raise ValueError(f"flush_s must be > 0, got {flush_s}")
        if not (math.isfinite(max_buffer_s) and max_buffer_s > 0):
            raise ValueError(f"max_buffer_s must be > 0, got {max_buffer_s}")
        clash = sorted(_RESERVED_KEYS.intersection(manifest))
        if clash:
            raise ValueError(f"manifest keys {clash} are reserved for the recorder")
        self.directory = Path(directory)
        self.flush_s = float(flush_s)
        self.max_buffer_s = float(max_buffer_s)
        self.t0 = time.monotonic() if t0 is None else float(t0)
        self._origin = (self.t0, datetime.datetime.now(datetime.UTC)
                        - datetime.timedelta(seconds=time.monotonic() - self.t0))
        self._user = dict(manifest)
        self._host = {"python": platform.python_version(), "numpy": np.__version__,
                      "platform": platform.platform(), "hostname": socket.gethostname(),
                      "pid": os.getpid()}
        _dumps(self._user)  # fail here, not later in the writer, on a non-string key
        self.directory.mkdir(parents=True, exist_ok=True)
        if any(self.directory.iterdir()):
            raise FileExistsError(f"{self.directory}: recording directory is not empty")
        self._setup_lock = threading.Lock()  # serialises stream(), close() and manifest writes
        self._meta_lock = threading.Lock()  # the stream table only (held for microseconds)
        self._io_lock = threading.Lock()  # the writer's file I/O; append never takes it
        self._streams: dict[str, Stream] = {}
        events_path = self.directory / EVENTS
        self._events = _EventLog(events_path, os.open(events_path, _NEW_FILE, 0o644),
                                 MAX_BUFFER_EVENTS)
        self._errors = 0
        self._last_error: str | None = None
        self._closed = False
        self._events_drops_reported = 0
        try:
            self._write_manifest()
        except BaseException:
            os.close(self._events._fd)
            raise
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name=f"recorder:{self.directory.name}",
                                        daemon=False)
        self._thread.start()
        log.info("recording to %s (flush every %g s)", self.directory, self.flush_s)

    # -- setup

    def now(self) -> float:
        """Seconds since the time origin (the value for ``t`` columns)."""
        return time.monotonic() - self.t0

    def stream(self, name: str, fields: Sequence[Sequence[Any]], rate_hint_hz: float = 25.0
               ) -> Stream:
        """Declare a stream: ``fields`` = (column, numpy dtype string[, sub-array shape]) in
        record order. Creates ``NAME.bin`` with its stream header (fsynced) and rewrites the
        manifest atomically (blocking I/O: call at setup). Declaring an existing name with the
        same fields returns that stream. ``rate_hint_hz`` (rows per second) sizes the buffer
        bound.
        """
        if not isinstance(name, str) or not _STREAM_NAME.match(name):
            raise ValueError(f"stream name {name!r} must match [a-z0-9_]+")
        if not (math.isfinite(rate_hint_hz) and rate_hint_hz > 0):
            raise ValueError(f"stream {name!r}: rate_hint_hz must be > 0, got {rate_hint_hz}")
        dtype, described = _make_dtype(f"stream {name!r}", fields)
        with self._setup_lock:
            if self._closed or self._stop.is_set():
                raise RuntimeError(f"{self.directory}: recorder is closed")
            old = self._streams.get(name)
            if old is not None:
                if old.dtype != dtype:
                    raise ValueError(f"stream {name!r} already exists with fields "
                                     f"{old._described}")
                return old
            path = self.directory / f"{name}.bin"
            fd = os.open(path, _NEW_FILE, 0o644)
            # The file describes itself before the manifest lists it, so that it never
            # depends on the manifest (durable before the manifest's own fsync).
            header = encode_stream_header({
                "format": FORMAT, "format_version": FORMAT_VERSION, "stream": name,
                "index": len(self._streams), "fields": described,
                "record_size": dtype.itemsize, "rate_hint_hz": float(rate_hint_hz),
                "session": self._session()})
            try:
                _write_all(fd, header)
                os.fsync(fd)
            except BaseException:
                os.close(fd)
                with contextlib.suppress(OSError):
                    path.unlink()
                raise
            max_rows = max(MIN_BUFFER_ROWS, math.ceil(self.max_buffer_s * rate_hint_hz))
            s = Stream(name, dtype, path, fd, float(rate_hint_hz), max_rows, described)
            s._size = len(header)  # a failed append is cut back to here, never into the header
            with self._meta_lock:
                self._streams[name] = s
            try:
                self._write_manifest()
            except BaseException:
                with self._meta_lock:
                    del self._streams[name]
                os.close(fd)
                with contextlib.suppress(OSError):
                    path.unlink()
                raise
        return s

    @property
    def streams(self) -> dict[str, Stream]:
        """The declared streams by name (a copy)."""
        with self._meta_lock:
            return dict(self._streams)

    def _session(self) -> dict[str, Any]:
        """The manifest's session-wide part: what every stream header repeats."""
        return {"created": {"wall": self._origin[1].isoformat(timespec="microseconds"),
                            "monotonic": self.t0},
                "recorder": self._host, **self._user}

    def _manifest(self, closed: Mapping[str, Any] | None = None) -> dict[str, Any]:
        m: dict[str, Any] = {"format": FORMAT, "format_version": FORMAT_VERSION,
                             **self._session()}
        with self._meta_lock:
            streams = dict(self._streams)
        m["streams"] = {n: {"file": s.path.name, "fields": s._described,
                            "record_size": s.dtype.itemsize, "rate_hint_hz": s.rate_hint_hz}
                        for n, s in streams.items()}
        m["events"] = {"file": EVENTS}
        if closed is not None:
            m["closed"] = dict(closed)
        return m

    def _write_manifest(self, closed: Mapping[str, Any] | None = None) -> None:
        _atomic_write_text(self.directory / MANIFEST, _dumps(self._manifest(closed), indent=2)
                           + "\n")

    # -- the cheap part

    def event(self, kind: str, *, t: float | None = None, **data: Any) -> None:
        """Buffer an event line ``{"t", "wall", "kind", **data}`` (mode change, fault, note).

        ``t`` defaults to now on the session clock. Cheap; never blocks, never does I/O.
        """
        if not isinstance(kind, str) or not kind:
            raise ValueError(f"event kind must be a non-empty string, got {kind!r}")
        clash = _RESERVED_EVENT_KEYS.intersection(data)
        if clash:
            raise ValueError(f"event data keys {sorted(clash)} are reserved")
        self._events.add(self._event_line(kind, t, data))

    def _event_line(self, kind: str, t: float | None, data: Mapping[str, Any]) -> bytes:
        now = time.monotonic()
        record = {"t": now - self.t0 if t is None else float(t), "wall": _wall(now, self._origin),
                  "kind": kind, **data}
        return (_dumps(record) + "\n").encode("utf-8")

    def stats(self) -> dict[str, Any]:
        """Counters: per stream and for events (rows appended / written / dropped / buffered,
        file bytes, seconds since everything then buffered was last fsynced), write errors."""
        now = time.monotonic()
        with self._meta_lock:
            streams = dict(self._streams)
        return {
            "streams": {n: s._stats(now) for n, s in streams.items()},
            "events": self._events._stats(now),
            "write_errors": self._errors,
            "last_error": self._last_error,
            "writer_alive": self._thread.is_alive(),
            "closed": self._closed,
        }

    # -- the writer thread

    def _run(self) -> None:
        deadline = time.monotonic() + self.flush_s
        while True:
            stopping = self._stop.wait(max(0.0, deadline - time.monotonic()))
            if not stopping and not threading.main_thread().is_alive():
                log.warning("recorder %s was not closed; flushing at interpreter exit",
                            self.directory)
                stopping = True
            deadline = max(deadline + self.flush_s, time.monotonic())
            try:
                self._cycle()
            except Exception:  # a bug here must not silently end the recording
                self._errors += 1
                log.exception("recorder %s: writer cycle failed", self.directory)
            if stopping:
                self._last_cycles()
                break
        with self._meta_lock:
            streams = list(self._streams.values())
        for fd in [s._fd for s in streams] + [self._events._fd]:
            with contextlib.suppress(OSError):
                os.close(fd)

    def _cycle(self) -> None:
        with self._io_lock:
            with self._meta_lock:
                streams = list(self._streams.values())
            start = time.monotonic()
            for s in streams:
                try:
                    s._write_pending(start)
                except OSError as exc:
                    self._write_failed(s.path, exc)
                self._report_drops(s)
            try:
                self._events._write_pending(start)
            except OSError as exc:
                self._write_failed(self._events.path, exc)
            dropped = self._events._dropped
            if dropped > self._events_drops_reported:
                log.warning("recorder: dropped %d events (%d in total)",
                            dropped - self._events_drops_reported, dropped)
                self._events_drops_reported = dropped

    def _unwritten(self) -> int:
        with self._meta_lock:
            files: list[_AppendFile] = [*self._streams.values(), self._events]
        total = 0
        for f in files:
            with f._lock:
                total += f._buffered_rows()
        return total

    def _last_cycles(self, attempts: int = 5, pause_s: float = 0.1) -> None:
        """At close: rows a failed write put back get a few more tries (a full disk that a
        log rotation just freed, a transient I/O error); what still cannot be written is
        said, not silently lost."""
        for _ in range(attempts):
            if not self._unwritten():
                return
            time.sleep(pause_s)
            with contextlib.suppress(Exception):  # counted and logged inside
                self._cycle()
        lost = self._unwritten()
        if lost:
            log.error("recorder %s: %d rows could not be written at close (%s); they are "
                      "lost", self.directory, lost, self._last_error)

    def _write_failed(self, path: Path, exc: OSError) -> None:
        self._errors += 1
        msg = f"{path}: {exc.strerror or exc}"
        # Log a new problem loudly, a repeat of the same one quietly (every cycle would spam).
        level = logging.DEBUG if msg == self._last_error else logging.ERROR
        log.log(level, "recorder: write failed, will retry: %s", msg)
        self._last_error = msg

    def _report_drops(self, s: Stream) -> None:
        with s._lock:
            total = s._dropped
            new = total - s._dropped_reported
            s._dropped_reported = total
        if new > 0:
            log.warning("recorder: stream %r dropped %d rows (writer behind by more than %g s "
                        "or appended after close; %d in total)", s.name, new, self.max_buffer_s,
                        total)
            # Internal: still recorded when the drops are appends after close.
            self._events.add(self._event_line(DROP_EVENT, None, {
                "stream": s.name, "rows": new, "total": total}), internal=True)

    # -- shutdown

    def close(self, timeout: float | None = None) -> None:
        """Flush everything, fsync, join the writer, mark the manifest closed. Idempotent.

        Blocking. With ``timeout`` (s), gives up waiting for a stuck writer (logged; the
        manifest then stays unmarked and a later call tries again).
        """
        with self._setup_lock:
            if self._closed:
                return
            streams = self.streams
            for s in streams.values():
                with s._lock:
                    s._closed = True  # later appends are counted as dropped
            with self._events._lock:
                self._events._closed = True
            self._stop.set()
            self._thread.join(timeout)
            if self._thread.is_alive():
                log.error("recorder %s: writer still busy after %s s; not marked closed",
                          self.directory, timeout)
                return
            self._closed = True
            now = time.monotonic()
            st = {n: s._stats(now) for n, s in streams.items()}
            ev = self._events._stats(now)
            closed = {
                "wall": _wall(now, self._origin), "t": now - self.t0,
                "streams": {n: {"rows": v["rows_written"], "dropped": v["rows_dropped"]}
                            for n, v in st.items()},
                "events": {"rows": ev["rows_written"], "dropped": ev["rows_dropped"]},
                "write_errors": self._errors,
            }
            try:
                self._write_manifest(closed)
            except OSError as exc:
                log.error("recorder %s: cannot mark the manifest closed: %s", self.directory,
                          exc)
        log.info("recording %s closed", self.directory)

    def __enter__(self) -> Recorder:
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.close()

    def __repr__(self) -> str:
        return f"Recorder({str(self.directory)!r}, streams={list(self._streams)})"


# ---------------------------------------------------------------------------------------------
# reading


@dataclass(frozen=True)
class Damage:
    """A skipped byte range of a file: where, how long, why."""

    offset: int
    length: int
    reason: str

    @property
    def end(self) -> int:
        return self.offset + self.length


@dataclass
class ReadReport:
    """What reading one file found. For events.jsonl, ``chunks`` counts good lines."""

    path: Path
    chunks: int = 0
    rows: int = 0
    bytes_total: int = 0
    bytes_skipped: int = 0
    damage: list[Damage] = field(default_factory=list)
    torn_tail: bool = False
    tail_offset: int | None = None  # where the torn tail starts (the good data ends)
    missing: bool = False

    @property
    def ok(self) -> bool:
        """Nothing skipped and nothing missing."""
        return not self.damage and not self.missing

    @property
    def corrupt(self) -> list[Damage]:
        """Damage followed by good data (not the torn tail)."""
        return self.damage[:-1] if self.torn_tail else list(self.damage)

    def _skip(self, offset: int, length: int, reason: str) -> None:
        self.damage.append(Damage(offset, length, reason))
        self.bytes_skipped += length

    def _finish(self) -> None:
        if self.damage and self.damage[-1].end >= self.bytes_total:
            self.torn_tail = True
            self.tail_offset = self.damage[-1].offset

    def describe(self) -> str:
        """One line for logs and CLI output."""
        if self.missing:
            return f"{self.path}: missing"
        text = f"{self.path}: {self.rows} rows in {self.chunks} chunks"
        if self.corrupt:
            text += "; skipped corrupt " + ", ".join(
                f"{d.length} bytes at {d.offset} ({d.reason})" for d in self.corrupt)
        if self.torn_tail:
            d = self.damage[-1]
            text += f"; torn tail of {d.length} bytes at {d.offset} ({d.reason})"
        return text


@dataclass
class Session:
    """A whole recording read back."""

    directory: Path
    manifest: dict[str, Any]
    streams: dict[str, np.ndarray]
    events: list[dict[str, Any]]
    reports: dict[str, ReadReport]
    events_report: ReadReport
    #: ``"manifest.json"``, or ``"stream headers"`` when the manifest was missing or unusable
    #: and was rebuilt from the stream files' own headers.
    manifest_source: str = MANIFEST

    @property
    def closed_cleanly(self) -> bool:
        """Whether the recorder closed normally (else it was cut short, or the manifest that
        says so was lost: a manifest rebuilt from stream headers has no ``closed``)."""
        return "closed" in self.manifest

    @property
    def ok(self) -> bool:
        """Nothing damaged or missing in any file."""
        return self.events_report.ok and all(r.ok for r in self.reports.values())


def _header_at(src: Any, pos: int, size: int) -> tuple[int, int, int] | str:
    """(rows, payload length, payload CRC) of a valid chunk header at ``pos``, else why not."""
    if size - pos < HEADER_SIZE:
        return f"incomplete chunk header ({size - pos} of {HEADER_SIZE} bytes)"
    magic, version, hsize, rows, length, pcrc, hcrc = CHUNK_HEADER.unpack_from(src, pos)
    if magic != MAGIC:
        return "no chunk magic"
    if zlib.crc32(src[pos:pos + HEADER_SIZE - 4]) != hcrc:
        return "chunk header CRC mismatch"
    if version != CHUNK_VERSION or hsize != HEADER_SIZE:
        return f"unsupported chunk version {version} / header size {hsize}"
    return rows, length, pcrc


def _resync(src: Any, start: int, size: int) -> int | None:
    """The next offset >= start holding a valid chunk header."""
    while True:
        i = src.find(MAGIC, start)
        if i < 0:
            return None
        if not isinstance(_header_at(src, i, size), str):
            return i
        start = i + 1


def _decode_chunks(buf: Any, dtype: np.dtype, report: ReadReport, start: int = 0
                   ) -> np.ndarray:
    """All rows of the valid chunks in ``buf`` (bytes or mmap) from offset ``start``; damage
    goes in ``report``."""
    size = len(buf)
    report.bytes_total = size
    src = np.frombuffer(buf, dtype=np.uint8) if size else np.empty(0, np.uint8)
    spans: list[tuple[int, int]] = []
    pos = start
    while pos < size:
        head = _header_at(buf, pos, size)
        if isinstance(head, str):
            problem = head
        else:
            rows, length, pcrc = head
            start, end = pos + HEADER_SIZE, pos + HEADER_SIZE + length
            if length != rows * dtype.itemsize:
                problem = (f"payload length {length} is not {rows} rows × {dtype.itemsize} "
                           f"bytes")
            elif end > size:
                problem = f"incomplete payload ({size - start} of {length} bytes)"
            elif zlib.crc32(src[start:end]) != pcrc:
                problem = "payload CRC mismatch"
            else:
                spans.append((start, end))
                report.chunks += 1
                report.rows += rows
                pos = end
                continue
        # Scan from the next byte, not from the declared end: a torn write may have been
        # followed by good chunks that start inside the declared payload.
        nxt = _resync(buf, pos + 1, size)
        end = size if nxt is None else nxt
        report._skip(pos, end - pos, problem)
        pos = end
    report._finish()
    out = np.empty(report.rows, dtype)
    raw = out.view(np.uint8)
    k = 0
    for a, b in spans:
        raw[k:k + b - a] = src[a:b]
        k += b - a
    del src, raw
    return out


class _NewerFormat(RecordingError):
    """A manifest of a format version this reader does not know: never guessed around."""


def _stream_header(buf: Any, size: int) -> tuple[dict[str, Any], np.dtype, int] | str | None:
    """The stream header chunk at offset 0 of a stream file: (schema, dtype, offset where the
    data chunks start); a text saying why it is unusable; None if the file has none (format
    1, or the first bytes are not a header at all)."""
    if size < len(STREAM_MAGIC) or buf[:len(STREAM_MAGIC)] != STREAM_MAGIC:
        return None
    if size < HEADER_SIZE:
        return f"incomplete stream header ({size} of {HEADER_SIZE} bytes)"
    _magic, version, hsize, rows, length, pcrc, hcrc = CHUNK_HEADER.unpack_from(buf, 0)
    if zlib.crc32(buf[:HEADER_SIZE - 4]) != hcrc:
        return "stream header CRC mismatch"
    if version != CHUNK_VERSION or hsize != HEADER_SIZE or rows != 0:
        return f"unsupported stream header version {version} / header size {hsize}"
    end = HEADER_SIZE + length
    if end > size:
        return f"incomplete stream header ({size - HEADER_SIZE} of {length} payload bytes)"
    payload = bytes(buf[HEADER_SIZE:end])
    if zlib.crc32(payload) != pcrc:
        return "stream header payload CRC mismatch"
    try:
        schema = json.loads(payload.decode("utf-8"))
    except (ValueError, RecursionError):  # includes bad UTF-8
        return "stream header is not UTF-8 JSON"
    if not isinstance(schema, dict) or schema.get("format") != FORMAT:
        return f"not a {FORMAT} stream header"
    if schema.get("format_version") not in SUPPORTED_FORMAT_VERSIONS[1:]:
        return f"unsupported stream header format_version {schema.get('format_version')!r}"
    name = schema.get("stream")
    if not isinstance(name, str) or not _STREAM_NAME.match(name):
        return f"bad stream name {name!r} in the stream header"
    try:
        dtype = _dtype_from_manifest(f"stream {name!r} header", schema)
    except RecordingError as exc:
        return str(exc)
    return schema, dtype, end


def _decode_file(buf: Any, path: Path, name: str, planned: np.dtype | RecordingError,
                 report: ReadReport) -> np.ndarray:
    """A stream file's rows, laid out as its own header says (format 2) or, without a header,
    as the manifest says (``planned``: its dtype, or why the manifest could not give one)."""
    size = len(buf)
    head = _stream_header(buf, size)
    if isinstance(head, tuple):
        schema, dtype, start = head
        if isinstance(planned, RecordingError):
            log.warning("recording: %s; using the layout in %s's own header", planned,
                        path.name)
        elif planned != dtype or schema["stream"] != name:
            log.warning("recording: %s: the manifest's layout of stream %r differs from the "
                        "file's own header (stream %r); using the header", path, name,
                        schema["stream"])
        return _decode_chunks(buf, dtype, report, start)
    if isinstance(planned, RecordingError):
        if isinstance(head, str):
            raise RecordingError(f"{path}: damaged stream header ({head}), and {planned}")
        raise planned
    start = 0
    if isinstance(head, str):  # the data chunks after it are still good
        nxt = _resync(buf, 1, size)
        start = size if nxt is None else nxt
        report._skip(0, start, f"damaged stream header: {head}")
    return _decode_chunks(buf, planned, report, start)


def _read_stream_file(path: Path, name: str, planned: np.dtype | RecordingError
                      ) -> tuple[np.ndarray, ReadReport]:
    report = ReadReport(path=path)
    try:
        f = open(path, "rb")  # noqa: SIM115 - closed below, after the mmap
    except FileNotFoundError:
        if isinstance(planned, RecordingError):
            raise planned from None
        report.missing = True
        return np.empty(0, planned), report
    except OSError as exc:
        raise RecordingError(f"{path}: cannot read ({exc.strerror or exc})") from None
    with f:
        size = os.fstat(f.fileno()).st_size
        if size == 0:
            if isinstance(planned, RecordingError):
                raise planned
            return np.empty(0, planned), report
        try:
            mm = mmap.mmap(f.fileno(), 0, access=mmap.ACCESS_READ)
        except (OSError, ValueError):  # a filesystem without mmap: read it whole
            return _decode_file(f.read(), path, name, planned, report), report
        try:
            return _decode_file(mm, path, name, planned, report), report
        finally:
            with contextlib.suppress(BufferError):
                mm.close()


def _starts_with_stream_header(path: Path) -> bool:
    try:
        with open(path, "rb") as f:
            return f.read(len(STREAM_MAGIC)) == STREAM_MAGIC
    except OSError:
        return False


def is_recording(path: str | os.PathLike[str]) -> bool:
    """Whether ``path`` is a directory holding a recording manifest or a self-describing
    stream file (a recording whose manifest was lost)."""
    p = Path(path)
    if not p.is_dir():
        return False
    return (p / MANIFEST).is_file() or any(
        _starts_with_stream_header(f) for f in p.glob("*.bin") if f.is_file())


def _check_directory(d: Path) -> None:
    if not d.exists():
        raise RecordingError(f"{d}: recording directory not found")
    if not d.is_dir():
        raise RecordingError(f"{d}: not a directory (a recording is a directory)")


def _read_manifest_file(d: Path) -> dict[str, Any]:
    p = d / MANIFEST
    try:
        text = p.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise RecordingError(f"{p}: manifest missing") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise RecordingError(f"{p}: cannot read the manifest ({exc})") from None
    try:
        m = json.loads(text)
    except (ValueError, RecursionError) as exc:
        raise RecordingError(f"{p}: manifest is not valid JSON ({exc})") from None
    if not isinstance(m, dict) or m.get("format") != FORMAT:
        raise RecordingError(f"{p}: not a {FORMAT} manifest")
    version = m.get("format_version")
    if version not in SUPPORTED_FORMAT_VERSIONS:
        known = ", ".join(map(str, SUPPORTED_FORMAT_VERSIONS))
        newer = (isinstance(version, int) and not isinstance(version, bool)
                 and version > max(SUPPORTED_FORMAT_VERSIONS))
        raise (_NewerFormat if newer else RecordingError)(
            f"{p}: unsupported format_version {version!r} (this reader knows {known})")
    if not isinstance(m.get("streams", {}), dict):
        raise RecordingError(f"{p}: 'streams' is not an object")
    return m


def _manifest_from_headers(d: Path) -> tuple[dict[str, Any], list[str]] | None:
    """A manifest rebuilt from the self-describing stream files (format 2), and the files
    used; None when there is none. It lacks only ``closed``."""
    found: list[tuple[dict[str, Any], str]] = []
    for path in sorted(d.glob("*.bin")):
        try:
            with open(path, "rb") as f:
                size = os.fstat(f.fileno()).st_size
                head = f.read(HEADER_SIZE)
                if head[:len(STREAM_MAGIC)] != STREAM_MAGIC:
                    # A format-1 file (or a destroyed header): only a manifest describes it.
                    log.warning("recording: %s has no stream header; without the manifest "
                                "it cannot be read", path)
                    continue
                buf = head
                # The payload only behind a sound header: a damaged length must not make
                # this read a whole (possibly huge) file.
                if len(head) == HEADER_SIZE and zlib.crc32(head[:HEADER_SIZE - 4]) == \
                        struct.unpack_from("<I", head, HEADER_SIZE - 4)[0]:
                    length = struct.unpack_from("<I", head, 12)[0]
                    buf += f.read(min(length, max(0, size - HEADER_SIZE)))
        except OSError as exc:
            log.warning("recording: %s: cannot read (%s)", path, exc.strerror or exc)
            continue
        parsed = _stream_header(buf, len(buf))
        if isinstance(parsed, tuple):
            found.append((parsed[0], path.name))
        elif isinstance(parsed, str):
            log.warning("recording: %s: %s; without the manifest this stream cannot be read",
                        path, parsed)
    if not found:
        return None

    def order(item: tuple[dict[str, Any], str]) -> tuple[int, str]:
        index = item[0].get("index")
        return (index if isinstance(index, int) else 1 << 62), item[1]

    found.sort(key=order)
    first = found[0][0]
    session = first.get("session")
    m: dict[str, Any] = {"format": FORMAT, "format_version": first["format_version"]}
    if isinstance(session, dict):
        m.update({k: v for k, v in session.items()
                  if k not in ("format", "format_version", "streams", "events", "closed")})
    streams: dict[str, Any] = {}
    used: list[str] = []
    for schema, file in found:
        name = schema["stream"]
        if name in streams:
            log.warning("recording: %s and %s both hold stream %r; reading %s", d /
                        streams[name]["file"], d / file, name, streams[name]["file"])
            continue
        streams[name] = {"file": file, "fields": schema["fields"],
                         "record_size": schema["record_size"],
                         "rate_hint_hz": schema.get("rate_hint_hz")}
        used.append(file)
    m["streams"] = streams
    m["events"] = {"file": EVENTS}
    return m, used


def _resolve_manifest(d: Path) -> tuple[dict[str, Any], str]:
    """The manifest and where it came from: ``manifest.json``, else (missing, unreadable,
    truncated, not a manifest) rebuilt from the stream headers, with a warning."""
    _check_directory(d)
    try:
        return _read_manifest_file(d), MANIFEST
    except _NewerFormat:
        raise
    except RecordingError as exc:
        problem = exc
    rebuilt = _manifest_from_headers(d)
    if rebuilt is None:
        if not (d / MANIFEST).exists():
            raise RecordingError(f"{problem}; {d} is not a bento-lfd recording (no manifest "
                                 f"and no self-describing stream file)") from None
        raise problem
    manifest, used = rebuilt
    log.warning("recording %s: %s; read the stream layout and the session metadata from the "
                "stream files' own headers instead (%s); the closing summary is lost", d,
                problem, ", ".join(used))
    return manifest, "stream headers"


def read_manifest(directory: str | os.PathLike[str]) -> dict[str, Any]:
    """The manifest of a recording; if ``manifest.json`` is missing or unusable, the one
    rebuilt from the stream headers (logged as a warning). :class:`RecordingError` naming the
    path if neither exists."""
    return _resolve_manifest(Path(directory))[0]


def _stream_path(d: Path, name: str, entry: Any) -> Path:
    file = entry.get("file") if isinstance(entry, dict) else None
    if not isinstance(file, str) or not file or "/" in file or "\\" in file or file in (
            ".", ".."):
        raise RecordingError(f"{d / MANIFEST}: stream {name!r} has a bad file name {file!r}")
    return d / file


def _read_one(d: Path, manifest: Mapping[str, Any], name: str
              ) -> tuple[np.ndarray, ReadReport]:
    streams = manifest.get("streams", {})
    if name not in streams:
        raise RecordingError(f"{d}: no stream {name!r} (streams: "
                             f"{', '.join(streams) or 'none'})")
    entry = streams[name]
    planned: np.dtype | RecordingError
    try:
        planned = _dtype_from_manifest(f"{d / MANIFEST}: stream {name!r}", entry)
    except RecordingError as exc:  # the file's own header may still describe it
        planned = exc
    arr, report = _read_stream_file(_stream_path(d, name, entry), name, planned)
    if not report.ok:
        log.warning("recording: %s", report.describe())
    return arr, report


def read_stream(directory: str | os.PathLike[str], name: str
                ) -> tuple[np.ndarray, ReadReport]:
    """All good rows of one stream (a structured array of its fields) and what was skipped."""
    d = Path(directory)
    return _read_one(d, read_manifest(d), name)


def read_events(directory: str | os.PathLike[str]) -> tuple[list[dict[str, Any]], ReadReport]:
    """The events of a recording, in order, and what was skipped."""
    d = Path(directory)
    read_manifest(d)
    return _read_events_file(d / EVENTS)


def _read_events_file(path: Path) -> tuple[list[dict[str, Any]], ReadReport]:
    report = ReadReport(path=path)
    try:
        data = path.read_bytes()
    except FileNotFoundError:
        report.missing = True
        return [], report
    except OSError as exc:
        raise RecordingError(f"{path}: cannot read ({exc.strerror or exc})") from None
    report.bytes_total = len(data)
    events: list[dict[str, Any]] = []
    pos = 0
    while pos < len(data):
        nl = data.find(b"\n", pos)
        if nl < 0:
            report._skip(pos, len(data) - pos, "last line has no newline")
            break
        try:
            obj = json.loads(data[pos:nl])
        except ValueError:  # includes bad UTF-8
            obj = None
        if isinstance(obj, dict) and isinstance(obj.get("kind"), str):
            events.append(obj)
            report.chunks += 1
            report.rows += 1
        else:
            prev = report.damage[-1] if report.damage else None
            if prev is not None and prev.end == pos:  # one entry for a run of bad lines
                report.damage[-1] = Damage(prev.offset, nl + 1 - prev.offset, prev.reason)
                report.bytes_skipped += nl + 1 - pos
            else:
                report._skip(pos, nl + 1 - pos, "not a JSON event line")
        pos = nl + 1
    report._finish()
    if not report.ok:
        log.warning("recording: %s", report.describe())
    return events, report


def read_session(directory: str | os.PathLike[str]) -> Session:
    """Everything in a recording: manifest, every stream, events, and a report per file."""
    d = Path(directory)
    manifest, source = _resolve_manifest(d)
    streams: dict[str, np.ndarray] = {}
    reports: dict[str, ReadReport] = {}
    for name in manifest.get("streams", {}):
        streams[name], reports[name] = _read_one(d, manifest, name)
    events, events_report = _read_events_file(d / EVENTS)
    return Session(d, manifest, streams, events, reports, events_report, source)
