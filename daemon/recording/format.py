"""The on-disk format of a session recording, and the encoding and validation of its chunks.

A recording is one directory, one append-only file per stream (:mod:`daemon.recording.writer`
writes it, :mod:`daemon.recording.reader` reads it back; either needs only numpy and the
standard library). Every stream file describes itself, so a recording whose manifest is lost
or damaged still reads and exports. This module is the specification, with what the writer
and the reader share: the constants, chunk encoding, and what makes a chunk header or a
stream header valid.

On-disk format (version 2)
==========================

A recording is a directory holding exactly these files (a reader ignores any others):

``manifest.json``
    One UTF-8 JSON object. It is replaced atomically (written to a temporary file
    ``.manifest.json.*.tmp``, fsynced, renamed over ``manifest.json``, directory fsynced)
    when the recording starts, when a stream is added and when the recording is closed, so
    it is always complete. Keys:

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

import dataclasses
import enum
import json
import os
import re
import struct
import zlib
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

__all__ = [
    "CHUNK_HEADER",
    "EVENTS",
    "FORMAT",
    "FORMAT_VERSION",
    "HEADER_SIZE",
    "MAGIC",
    "MANIFEST",
    "STREAM_MAGIC",
    "SUPPORTED_FORMAT_VERSIONS",
    "RecordingError",
    "encode_chunk",
    "encode_stream_header",
]

FORMAT = "bento-lfd-recording"
FORMAT_VERSION = 2
SUPPORTED_FORMAT_VERSIONS = (1, 2)  # 1: the same without stream headers
MAGIC = b"BLFC"
STREAM_MAGIC = b"BLFS"  # the stream header chunk, first in every NAME.bin of format 2
CHUNK_VERSION = 1
CHUNK_HEADER = struct.Struct("<4sHHIIII")
HEADER_SIZE = CHUNK_HEADER.size  # 24
_HEAD = struct.Struct("<4sHHIII")  # the header bytes covered by the header CRC
MANIFEST = "manifest.json"
EVENTS = "events.jsonl"

STREAM_NAME = re.compile(r"[a-z0-9_]+\Z")
_COLUMN_NAME = re.compile(r"[A-Za-z_][A-Za-z0-9_]*\Z")


class RecordingError(ValueError):
    """A missing or unreadable recording (directory, manifest, stream); names the path."""


# ---------------------------------------------------------------------------------------------
# JSON as the manifest, the stream headers and the event lines hold it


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


def dumps(obj: Any, indent: int | None = None) -> str:
    """Compact JSON (indented with ``indent``); never fails on a value JSON cannot hold."""
    return json.dumps(obj, default=_json_default, ensure_ascii=False, indent=indent,
                      separators=None if indent else (",", ":"))


# ---------------------------------------------------------------------------------------------
# encoding


def encode_chunk(records: np.ndarray) -> bytes:
    """One chunk (header + payload) holding ``records``, a 1-D structured array."""
    payload = np.ascontiguousarray(records).tobytes()
    head = _HEAD.pack(MAGIC, CHUNK_VERSION, HEADER_SIZE, len(records), len(payload),
                      zlib.crc32(payload))
    return head + struct.pack("<I", zlib.crc32(head)) + payload


def encode_stream_header(schema: Mapping[str, Any]) -> bytes:
    """The stream header chunk holding ``schema`` (a JSON object) as its payload."""
    payload = dumps(schema).encode("utf-8")
    head = _HEAD.pack(STREAM_MAGIC, CHUNK_VERSION, HEADER_SIZE, 0, len(payload),
                      zlib.crc32(payload))
    return head + struct.pack("<I", zlib.crc32(head)) + payload


def make_dtype(where: str, fields: Sequence[Sequence[Any]]) -> tuple[np.dtype, list[list[Any]]]:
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


def dtype_from_schema(where: str, entry: Any) -> np.dtype:
    """The record dtype a manifest stream entry or a stream header describes, checked against
    its ``record_size``; :class:`RecordingError` (prefixed ``where``) when unusable."""
    try:
        fields = [tuple(f[:2]) + ((tuple(f[2]),) if len(f) > 2 else ()) for f in entry["fields"]]
        dtype, _ = make_dtype(where, fields)
        size = int(entry["record_size"])
    except (KeyError, TypeError, ValueError, IndexError) as exc:
        raise RecordingError(f"{where}: bad stream schema in the manifest ({exc})") from None
    if dtype.itemsize != size:
        raise RecordingError(f"{where}: record_size {size} does not match the fields "
                             f"({dtype.itemsize} bytes)")
    return dtype


# ---------------------------------------------------------------------------------------------
# validating the two header kinds


def chunk_header_at(src: Any, pos: int, size: int) -> tuple[int, int, int] | str:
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


def parse_stream_header(buf: Any, size: int) -> tuple[dict[str, Any], np.dtype, int] | str | None:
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
    if not isinstance(name, str) or not STREAM_NAME.match(name):
        return f"bad stream name {name!r} in the stream header"
    try:
        dtype = dtype_from_schema(f"stream {name!r} header", schema)
    except RecordingError as exc:
        return str(exc)
    return schema, dtype, end
