"""The crash-safe session recorder: format, round trips, damage, crash, bounded buffers."""

from __future__ import annotations

import json
import os
import selectors
import signal
import struct
import subprocess
import sys
import textwrap
import threading
import time
import zlib
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import daemon.recording.buffers as buffers_mod
import daemon.recording.format as format_mod
from daemon.recording.format import MAGIC, RecordingError, encode_chunk
from daemon.recording.manifest import is_recording, read_manifest
from daemon.recording.reader import Session, read_events, read_session, read_stream
from daemon.recording.writer import DROP_EVENT, Recorder

REPO = Path(__file__).resolve().parents[3]
TICK = [("t", "<f8"), ("n", "<i8"), ("x", "<f8")]
EMG = [("t", "<f8"), ("n", "<i8"), ("emg", "<f4", (16,))]
XDT = np.dtype([("n", "<i8"), ("v", "<f8")])


def _tick_rows(start: int, count: int) -> np.ndarray:
    rows = np.empty(count, np.dtype([(n, d) for n, d in TICK]))
    rows["n"] = np.arange(start, start + count)
    rows["t"] = rows["n"] * 0.04
    rows["x"] = np.sin(rows["n"])
    return rows


def _format_1_copy(src: Path, dst: Path, manifest: dict) -> Path:
    """The recording a format-1 writer made: the same chunks without stream headers, and a
    manifest saying format_version 1."""
    dst.mkdir()
    for f in src.iterdir():
        data = f.read_bytes()
        if f.suffix == ".bin" and data[:4] == b"BLFS":
            data = data[24 + struct.unpack_from("<I", data, 12)[0]:]
        (dst / f.name).write_bytes(data)
    (dst / "manifest.json").write_text(json.dumps({**manifest, "format_version": 1}))
    return dst


# ---------------------------------------------------------------------------------------------
# round trips


def test_round_trip_streams_events_and_manifest(tmp_path: Path) -> None:
    d = tmp_path / "rec"
    info = {"config": {"daemon": {"tick_s": 0.04}}, "versions": {"bento_lfd": "0.1.0"},
            "devices": [{"kind": "sim", "serial": np.int64(7)}]}
    with Recorder(d, info, flush_s=0.02) as rec:
        tick = rec.stream("tick", TICK, 25)
        emg = rec.stream("emg", EMG, 2000)
        flags = rec.stream("flags", [("t", "<f8"), ("ok", "|b1"), ("code", "<u1")], 5)
        # The manifest lists each stream as soon as it is declared.
        assert set(read_manifest(d)["streams"]) == {"tick", "emg", "flags"}
        assert rec.stream("tick", TICK, 25) is tick  # same schema: the same stream
        tick.append(_tick_rows(0, 3))  # structured array
        tick.append({"t": 0.12, "n": 3, "x": np.sin(3)})  # dict of scalars
        tick.append({"t": [0.16, 0.2], "n": np.array([4, 5]), "x": np.sin([4, 5])})
        tick.append(np.column_stack([[0.24, 0.28], [6, 7], np.sin([6, 7])]))  # 2-D floats
        rng = np.random.default_rng(0)
        blocks = [rng.normal(size=(27, 16)).astype(np.float32) for _ in range(5)]
        for k, b in enumerate(blocks):
            n = np.arange(27 * k, 27 * (k + 1))
            emg.append({"t": n / 2000.0, "n": n, "emg": b})
        flags.append({"t": 1.0, "ok": True, "code": 200})
        rec.event("mode", mode="record")
        rec.event("fault", joint="elbow", bits=np.uint8(32), temperature=np.float64(71.5))
        rec.event("note", t=12.5, text="ünïcode\nand a newline")
        stats = rec.stats()
    assert stats["streams"]["tick"]["rows_appended"] == 8
    assert stats["streams"]["emg"]["rows_appended"] == 135
    assert stats["streams"]["tick"]["last_flush_age_s"] >= 0.0

    s = read_session(d)
    assert s.ok and s.closed_cleanly
    np.testing.assert_array_equal(s.streams["tick"], _tick_rows(0, 8))
    assert s.streams["emg"].dtype == np.dtype([("t", "<f8"), ("n", "<i8"), ("emg", "<f4", 16)])
    np.testing.assert_array_equal(s.streams["emg"]["n"], np.arange(135))
    np.testing.assert_array_equal(s.streams["emg"]["emg"], np.concatenate(blocks))
    assert s.streams["flags"].tolist() == [(1.0, True, 200)]
    assert [e["kind"] for e in s.events] == ["mode", "fault", "note"]
    assert s.events[1] == {**s.events[1], "joint": "elbow", "bits": 32, "temperature": 71.5}
    assert s.events[2]["t"] == 12.5 and s.events[2]["text"] == "ünïcode\nand a newline"
    assert all(isinstance(e["wall"], str) and "T" in e["wall"] for e in s.events)
    assert 0.0 <= s.events[0]["t"] < 60.0
    m = s.manifest
    assert m["format"] == "bento-lfd-recording" and m["format_version"] == 2
    assert s.manifest_source == "manifest.json"
    assert m["config"] == info["config"] and m["devices"] == [{"kind": "sim", "serial": 7}]
    assert m["streams"]["emg"]["fields"][2] == ["emg", "<f4", [16]]
    assert m["streams"]["emg"]["record_size"] == 8 + 8 + 64
    assert m["closed"]["streams"]["tick"] == {"rows": 8, "dropped": 0}
    assert is_recording(d) and not is_recording(tmp_path)
    # The bin files are a stream header and chunks; no temporary manifest is left behind.
    assert sorted(p.name for p in d.iterdir()) == ["emg.bin", "events.jsonl", "flags.bin",
                                                   "manifest.json", "tick.bin"]


def test_documented_format_parses_with_struct_alone(tmp_path: Path) -> None:
    """Decode a stream exactly as the module docstring's table describes."""
    d = tmp_path / "rec"
    with Recorder(d, {}, flush_s=0.01) as rec:
        s = rec.stream("tick", TICK)
        for k in range(5):
            s.append(_tick_rows(10 * k, 10))
            time.sleep(0.03)  # a few writer cycles: several chunks
    m = json.loads((d / "manifest.json").read_text())
    entry = m["streams"]["tick"]
    dt = np.dtype([tuple(f) for f in entry["fields"]])
    assert dt.itemsize == entry["record_size"] == 24
    buf = (d / entry["file"]).read_bytes()
    # The stream header: the same 24-byte layout, magic BLFS, no rows, a JSON payload.
    magic, version, hsize, rows, length = struct.unpack_from("<4sHHII", buf, 0)
    pcrc, hcrc = struct.unpack_from("<II", buf, 16)
    assert (magic, version, hsize, rows) == (b"BLFS", 1, 24, 0)
    assert hcrc == zlib.crc32(buf[:20]) and pcrc == zlib.crc32(buf[24:24 + length])
    head = json.loads(buf[24:24 + length].decode("utf-8"))
    assert head["format"] == "bento-lfd-recording" and head["format_version"] == 2
    assert (head["stream"], head["index"]) == ("tick", 0)
    assert {k: head[k] for k in ("fields", "record_size", "rate_hint_hz")} == {
        k: entry[k] for k in ("fields", "record_size", "rate_hint_hz")}
    assert head["session"] == {k: m[k] for k in ("created", "recorder")}
    pos, parts = 24 + length, []
    while pos < len(buf):
        magic, version, hsize, rows, length = struct.unpack_from("<4sHHII", buf, pos)
        pcrc, hcrc = struct.unpack_from("<II", buf, pos + 16)
        assert (magic, version, hsize) == (b"BLFC", 1, 24)
        assert hcrc == zlib.crc32(buf[pos:pos + 20])
        assert length == rows * dt.itemsize
        payload = buf[pos + 24:pos + 24 + length]
        assert zlib.crc32(payload) == pcrc
        parts.append(np.frombuffer(payload, dt))
        pos += 24 + length
    assert len(parts) >= 2
    np.testing.assert_array_equal(np.concatenate(parts), _tick_rows(0, 50))
    # The module docstring's minimal reader is runnable as written.
    doc = format_mod.__doc__ or ""
    snippet = doc.split("A minimal reader with numpy only", 1)[1].split("::", 1)[1]
    code = textwrap.dedent("\n".join(
        line for line in snippet.splitlines() if not line or line.startswith("    ")))
    scope: dict[str, object] = {"d": str(d), "name": "tick"}
    exec(compile(code, "recorder-docstring", "exec"), scope)
    np.testing.assert_array_equal(scope["rows"], _tick_rows(0, 50))
    # It needs no manifest; given a format-1 file (no stream header) it uses the manifest.
    (d / "manifest.json").unlink()
    scope = {"d": str(d), "name": "tick"}
    exec(compile(code, "recorder-docstring", "exec"), scope)
    np.testing.assert_array_equal(scope["rows"], _tick_rows(0, 50))
    v1 = _format_1_copy(d, tmp_path / "v1", m)
    scope = {"d": str(v1), "name": "tick"}
    exec(compile(code, "recorder-docstring", "exec"), scope)
    np.testing.assert_array_equal(scope["rows"], _tick_rows(0, 50))


def test_many_chunks(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(buffers_mod, "MAX_CHUNK_BYTES", 24 * 7)  # 7 rows a chunk
    d = tmp_path / "rec"
    with Recorder(d, {}, flush_s=0.01) as rec:
        s = rec.stream("tick", TICK, 2000)
        for k in range(100):
            s.append(_tick_rows(k * 13, 13))
    arr, report = read_stream(d, "tick")
    np.testing.assert_array_equal(arr, _tick_rows(0, 1300))
    assert report.ok and report.chunks >= 1300 // 7 and report.rows == 1300
    assert report.bytes_total == (d / "tick.bin").stat().st_size


def test_empty_streams_and_zero_rows(tmp_path: Path) -> None:
    d = tmp_path / "rec"
    with Recorder(d, {}) as rec:
        s = rec.stream("tick", TICK)
        s.append(_tick_rows(0, 0))
        s.append({"t": [], "n": [], "x": []})
    sess = read_session(d)
    assert sess.ok and sess.streams["tick"].shape == (0,) and sess.events == []


# ---------------------------------------------------------------------------------------------
# validation


def test_constructor_and_schema_errors(tmp_path: Path) -> None:
    (tmp_path / "full").mkdir()
    (tmp_path / "full" / "x").write_text("x")
    with pytest.raises(FileExistsError, match="not empty"):
        Recorder(tmp_path / "full", {})
    with pytest.raises(ValueError, match="reserved"):
        Recorder(tmp_path / "a", {"streams": 1})
    with pytest.raises(ValueError, match="flush_s"):
        Recorder(tmp_path / "b", {}, flush_s=0)
    with Recorder(tmp_path / "ok", {}) as rec:
        for name, fields, msg in [
            ("Tick", TICK, "must match"), ("a-b", TICK, "must match"),
            ("x", [], "non-empty"), ("x", [("t", "<f8"), ("t", "<f8")], "twice"),
            ("x", [("t", "object")], "bool, integer or float"),
            ("x", [("t", ">f8")], "big-endian"), ("x", [("t", "nope")], "not a numpy dtype"),
            ("x", [("1t", "<f8")], "column name"), ("x", [("t",)], "not \\(column, dtype\\)"),
            ("x", [("v", "<f4", (0,))], "positive"),
        ]:
            with pytest.raises(ValueError, match=msg):
                rec.stream(name, fields)
        s = rec.stream("tick", TICK)
        with pytest.raises(ValueError, match="already exists"):
            rec.stream("tick", [("t", "<f8")])
        with pytest.raises(ValueError, match="missing columns \\['x'\\]"):
            s.append({"t": 0.0, "n": 1})
        with pytest.raises(ValueError, match="unknown columns \\['y'\\]"):
            s.append({"t": 0.0, "n": 1, "x": 1.0, "y": 2})
        with pytest.raises(ValueError, match="has 3 rows, others have 2"):
            s.append({"t": [0, 1], "n": [0, 1], "x": [0, 1, 2]})
        with pytest.raises(ValueError, match="expected \\(rows, 3\\)"):
            s.append(np.zeros((2, 4)))
        with pytest.raises(TypeError):
            s.append("abc")
        with pytest.raises(ValueError, match="reserved"):
            rec.event("note", wall="x")
        with pytest.raises(ValueError, match="kind"):
            rec.event("")
    # Nothing bad reached the files.
    assert read_session(tmp_path / "ok").ok


def test_native_and_other_dtypes_are_converted(tmp_path: Path) -> None:
    d = tmp_path / "rec"
    with Recorder(d, {}) as rec:
        s = rec.stream("tick", [("t", "f8"), ("n", "i4")])  # no byte order given
        other = np.zeros(2, [("n", "<i8"), ("t", "<f4")])  # other order and types
        other["n"] = [1, 2]
        other["t"] = [0.5, 1.5]
        s.append(other)
        s.append(other[0])  # a single structured row
    arr, _ = read_stream(d, "tick")
    assert arr.dtype == np.dtype([("t", "<f8"), ("n", "<i4")])
    assert arr.tolist() == [(0.5, 1), (1.5, 2), (0.5, 1)]
    assert read_manifest(d)["streams"]["tick"]["fields"] == [["t", "<f8"], ["n", "<i4"]]


# ---------------------------------------------------------------------------------------------
# damage: torn tails, corrupt chunks, garbage


CHUNK_SIZES = [1, 5, 3, 8, 2, 13, 4]


def _chunked_blob() -> tuple[bytes, list[int], np.ndarray]:
    """A stream file of several chunks, its chunk boundaries (offsets) and all its rows."""
    rows = np.zeros(sum(CHUNK_SIZES), XDT)
    rows["n"] = np.arange(len(rows))
    rows["v"] = np.cos(rows["n"])
    blob, bounds, k = b"", [0], 0
    for size in CHUNK_SIZES:
        blob += encode_chunk(rows[k:k + size])
        bounds.append(len(blob))
        k += size
    return blob, bounds, rows


@pytest.fixture(scope="module")
def damaged_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A recording whose stream file each property example overwrites."""
    d = tmp_path_factory.mktemp("damage") / "rec"
    with Recorder(d, {}) as rec:
        rec.stream("x", [("n", "<i8"), ("v", "<f8")])
    return d


@settings(max_examples=120, deadline=None)
@given(cut_frac=st.floats(0.0, 1.0))
def test_torn_tail_returns_the_good_prefix(damaged_dir: Path, cut_frac: float) -> None:
    blob, bounds, rows = _chunked_blob()
    cut = round(cut_frac * len(blob))
    (damaged_dir / "x.bin").write_bytes(blob[:cut])
    arr, report = read_stream(damaged_dir, "x")
    whole = max(i for i, b in enumerate(bounds) if b <= cut)  # complete chunks kept
    good_end = bounds[whole]
    np.testing.assert_array_equal(arr, rows[:sum(CHUNK_SIZES[:whole])])
    assert report.chunks == whole
    assert report.torn_tail == (cut != good_end)
    if report.torn_tail:
        assert report.tail_offset == good_end
        assert report.bytes_skipped == cut - good_end
        assert len(report.damage) == 1 and report.corrupt == []
        assert str(good_end) in report.describe() and "torn tail" in report.describe()
    else:
        assert report.ok


@settings(max_examples=120, deadline=None)
@given(where=st.floats(0.0, 1.0, exclude_max=True), xor=st.integers(1, 255))
def test_flipped_byte_loses_only_its_chunk(damaged_dir: Path, where: float, xor: int) -> None:
    blob, bounds, rows = _chunked_blob()
    pos = int(where * len(blob))
    bad = bytearray(blob)
    bad[pos] ^= xor
    (damaged_dir / "x.bin").write_bytes(bytes(bad))
    arr, report = read_stream(damaged_dir, "x")
    k = max(i for i, b in enumerate(bounds) if b <= pos)  # the chunk hit
    lost = set(range(sum(CHUNK_SIZES[:k]), sum(CHUNK_SIZES[:k + 1])))
    keep = np.array([i for i in range(len(rows)) if i not in lost], dtype=np.int64)
    np.testing.assert_array_equal(arr, rows[keep])
    assert report.chunks == len(CHUNK_SIZES) - 1
    assert len(report.damage) == 1
    d = report.damage[0]
    assert (d.offset, d.length) == (bounds[k], bounds[k + 1] - bounds[k])
    last = k == len(CHUNK_SIZES) - 1
    assert report.torn_tail == last and len(report.corrupt) == (0 if last else 1)


@settings(max_examples=60, deadline=None)
@given(at=st.integers(0, len(CHUNK_SIZES)), garbage=st.binary(min_size=1, max_size=80),
       magic=st.booleans())
def test_garbage_between_chunks_is_skipped(damaged_dir: Path, at: int, garbage: bytes,
                                           magic: bool) -> None:
    blob, bounds, rows = _chunked_blob()
    if magic:  # a fake magic with a wrong header must not derail resynchronisation
        garbage = MAGIC + garbage
    bad = blob[:bounds[at]] + garbage + blob[bounds[at]:]
    (damaged_dir / "x.bin").write_bytes(bad)
    arr, report = read_stream(damaged_dir, "x")
    np.testing.assert_array_equal(arr, rows)
    assert [(d.offset, d.length) for d in report.damage] == [(bounds[at], len(garbage))]
    assert report.torn_tail == (at == len(CHUNK_SIZES))


def test_corrupt_middle_chunk_in_a_real_recording(tmp_path: Path,
                                                  monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(buffers_mod, "MAX_CHUNK_BYTES", 24 * 10)
    d = tmp_path / "rec"
    with Recorder(d, {}) as rec:
        rec.stream("tick", TICK).append(_tick_rows(0, 100))  # 10 chunks of 10 rows
    path = d / "tick.bin"
    data = bytearray(path.read_bytes())
    h = 24 + struct.unpack_from("<I", data, 12)[0]  # the stream header comes first
    chunk = 24 + 240
    data[h + 4 * chunk + 24 + 5] ^= 0x40  # the payload of the fifth chunk
    data[h + 7 * chunk + 9] ^= 0x01  # the header (row count) of the eighth
    path.write_bytes(bytes(data))
    s = read_session(d)
    n = s.streams["tick"]["n"]
    np.testing.assert_array_equal(n, [i for i in range(100) if i // 10 not in (4, 7)])
    r = s.reports["tick"]
    assert not r.ok and not r.torn_tail
    assert [(x.offset, x.reason) for x in r.corrupt] == [
        (h + 4 * chunk, "payload CRC mismatch"), (h + 7 * chunk, "chunk header CRC mismatch")]
    assert "corrupt" in r.describe()


def test_zero_filled_tail(tmp_path: Path) -> None:
    """After a power cut the file may end in zeros where the last write never landed."""
    d = tmp_path / "rec"
    with Recorder(d, {}) as rec:
        rec.stream("tick", TICK).append(_tick_rows(0, 10))
    path = d / "tick.bin"
    good = path.stat().st_size
    with open(path, "ab") as f:
        f.write(bytes(4096))
    arr, report = read_stream(d, "tick")
    np.testing.assert_array_equal(arr, _tick_rows(0, 10))
    assert report.torn_tail and report.tail_offset == good and report.bytes_skipped == 4096


def test_events_torn_tail_and_bad_lines(tmp_path: Path) -> None:
    d = tmp_path / "rec"
    with Recorder(d, {}) as rec:
        for i in range(6):
            rec.event("note", i=i)
    path = d / "events.jsonl"
    lines = path.read_bytes().split(b"\n")[:-1]
    lines[2] = b'{"t": 1, "kind": "no'  # a corrupt line in the middle
    text = b"\n".join(lines) + b"\n" + b'{"t": 9, "wall": "x", "ki'  # torn last line
    path.write_bytes(text)
    events, report = read_events(d)
    assert [e["i"] for e in events] == [0, 1, 3, 4, 5]
    assert report.torn_tail and len(report.damage) == 2 and len(report.corrupt) == 1
    assert report.tail_offset == len(text) - len(b'{"t": 9, "wall": "x", "ki')
    path.write_bytes(b"")
    events, report = read_events(d)
    assert events == [] and report.ok


def test_missing_or_bad_recordings_raise_clear_errors(tmp_path: Path) -> None:
    with pytest.raises(RecordingError, match="not found"):
        read_session(tmp_path / "nope")
    (tmp_path / "file").write_text("x")
    with pytest.raises(RecordingError, match="not a directory"):
        read_session(tmp_path / "file")
    (tmp_path / "empty").mkdir()
    with pytest.raises(RecordingError, match=r"empty.manifest\.json: manifest missing"):
        read_stream(tmp_path / "empty", "tick")
    d = tmp_path / "rec"
    with Recorder(d, {}) as rec:
        rec.stream("tick", TICK).append(_tick_rows(0, 3))
    with pytest.raises(RecordingError, match="no stream 'emg' \\(streams: tick\\)"):
        read_stream(d, "emg")
    # A stream file gone missing is reported, not raised.
    (d / "tick.bin").unlink()
    (d / "events.jsonl").unlink()
    s = read_session(d)
    assert s.reports["tick"].missing and s.events_report.missing and len(s.streams["tick"]) == 0
    (d / "manifest.json").write_text('{"format": "bento-lfd-recording", "format_ver')
    with pytest.raises(RecordingError, match=r"manifest\.json: manifest is not valid JSON"):
        read_session(d)
    (d / "manifest.json").write_text('{"format": "bento-lfd-recording", "format_version": 9}')
    with pytest.raises(RecordingError, match="unsupported format_version 9"):
        read_session(d)


# ---------------------------------------------------------------------------------------------
# a lost or damaged manifest: every stream file describes itself


def _session_dir(d: Path) -> Path:
    info = {"config": {"daemon": {"tick_s": 0.04}}, "versions": {"bento_lfd": "0.1.0"},
            "devices": {"arm": "FakeArm"}}
    with Recorder(d, info, flush_s=0.01) as rec:
        tick = rec.stream("tick", TICK, 25)
        emg = rec.stream("emg", EMG, 2000)
        rec.stream("empty", [("t", "<f8")], 5)
        for k in range(4):
            tick.append(_tick_rows(10 * k, 10))
            n = np.arange(27 * k, 27 * (k + 1))
            emg.append({"t": n / 2000.0, "n": n,
                        "emg": np.outer(n, np.arange(16)).astype(np.float32)})
            time.sleep(0.02)  # several chunks
        rec.event("mode", mode="record")
        rec.event("note", text="x")
    return d


def _same_session(a: Session, b: Session) -> None:
    assert list(a.streams) == list(b.streams)  # declaration order too
    for name in a.streams:
        assert a.streams[name].dtype == b.streams[name].dtype, name
        np.testing.assert_array_equal(a.streams[name], b.streams[name])
        assert a.reports[name].rows == b.reports[name].rows
    assert a.events == b.events


MANIFEST_DAMAGE = {
    "deleted": None,
    "empty": b"",
    "truncated": "half",
    "garbage": b"\x00\xff" * 40,
    "not a manifest": b'{"hello": "world"}',
    "no version": b'{"format": "bento-lfd-recording"}',
    "streams not an object": b'{"format": "bento-lfd-recording", "format_version": 2, '
                             b'"streams": []}',
}


@pytest.mark.parametrize("damage", list(MANIFEST_DAMAGE))
def test_a_lost_or_damaged_manifest_reads_from_the_stream_headers(
        tmp_path: Path, damage: str, caplog: pytest.LogCaptureFixture) -> None:
    d = _session_dir(tmp_path / "rec")
    original = read_session(d)
    assert original.ok and original.manifest_source == "manifest.json"
    path = d / "manifest.json"
    what = MANIFEST_DAMAGE[damage]
    if what is None:
        path.unlink()
    else:
        path.write_bytes(path.read_bytes()[:len(path.read_bytes()) // 2] if what == "half"
                         else what)
    caplog.set_level("WARNING", logger="daemon.recording")
    back = read_session(d)
    _same_session(original, back)
    assert back.ok and back.manifest_source == "stream headers"
    assert back.manifest == {k: v for k, v in original.manifest.items() if k != "closed"}
    assert not back.closed_cleanly  # the closing summary was in the lost manifest only
    warning = " ".join(r.getMessage() for r in caplog.records if r.levelname == "WARNING")
    assert "manifest.json" in warning and "stream files' own headers" in warning
    assert "(tick.bin, emg.bin, empty.bin)" in warning  # the files used, in stream order
    # Every reader entry point works without it.
    np.testing.assert_array_equal(read_stream(d, "tick")[0], original.streams["tick"])
    assert read_events(d)[0] == original.events
    assert read_manifest(d)["config"] == original.manifest["config"]
    assert is_recording(d)


def test_format_1_recordings_still_read(tmp_path: Path) -> None:
    d = _session_dir(tmp_path / "rec")
    original = read_session(d)
    v1 = _format_1_copy(d, tmp_path / "v1", original.manifest)
    assert (v1 / "tick.bin").read_bytes()[:4] == MAGIC
    back = read_session(v1)
    _same_session(original, back)
    assert back.ok and back.closed_cleanly and back.manifest["format_version"] == 1
    # A format-1 recording has nothing to rebuild a lost manifest from: a clear error.
    (v1 / "manifest.json").unlink()
    assert not is_recording(v1)
    with pytest.raises(RecordingError, match=r"v1.manifest\.json: manifest missing; .*no "
                                             r"self-describing stream file"):
        read_session(v1)


def test_the_stream_header_overrules_a_wrong_manifest_schema(
        tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    d = _session_dir(tmp_path / "rec")
    original = read_session(d)
    m = json.loads((d / "manifest.json").read_text())
    m["streams"]["tick"]["fields"][2] = ["x", "<f4"]  # damaged but still parseable
    m["streams"]["tick"]["record_size"] = 20
    m["streams"]["emg"]["record_size"] = 3  # inconsistent: unusable
    (d / "manifest.json").write_text(json.dumps(m))
    caplog.set_level("WARNING", logger="daemon.recording")
    back = read_session(d)
    _same_session(original, back)
    assert back.manifest_source == "manifest.json"
    text = caplog.text
    assert "differs from the file's own header" in text and "using the layout in emg.bin" in text


def test_a_damaged_stream_header_costs_only_its_own_bytes(tmp_path: Path) -> None:
    d = _session_dir(tmp_path / "rec")
    original = read_session(d)
    path = d / "tick.bin"
    data = bytearray(path.read_bytes())
    h = 24 + struct.unpack_from("<I", data, 12)[0]
    data[30] ^= 0x01  # inside the header's JSON
    path.write_bytes(bytes(data))
    s = read_session(d)  # the manifest still describes it
    np.testing.assert_array_equal(s.streams["tick"], original.streams["tick"])
    r = s.reports["tick"]
    assert [(x.offset, x.length) for x in r.damage] == [(0, h)] and not r.torn_tail
    assert "damaged stream header: stream header payload CRC mismatch" in r.describe()
    # Without the manifest too, the other streams still read; this one cannot.
    (d / "manifest.json").unlink()
    s = read_session(d)
    assert list(s.streams) == ["emg", "empty"]
    np.testing.assert_array_equal(s.streams["emg"], original.streams["emg"])
    with pytest.raises(RecordingError, match="no stream 'tick'"):
        read_stream(d, "tick")


@pytest.fixture(scope="module")
def headed_session(tmp_path_factory: pytest.TempPathFactory
                   ) -> tuple[Path, bytes, bytes, np.ndarray]:
    d = _session_dir(tmp_path_factory.mktemp("headed") / "rec")
    return (d, (d / "tick.bin").read_bytes(), (d / "manifest.json").read_bytes(),
            read_session(d).streams["tick"])


@settings(max_examples=80, deadline=None)
@given(where=st.floats(0.0, 1.0, exclude_max=True), xor=st.integers(1, 255),
       manifest=st.booleans())
def test_a_flipped_byte_never_yields_wrong_rows(
        headed_session: tuple[Path, bytes, bytes, np.ndarray], where: float, xor: int,
        manifest: bool) -> None:
    """Anywhere in a stream file, header included, with or without the manifest: the rows
    read are original rows (at most one chunk lost), or the stream is reported unreadable."""
    d, blob, manifest_bytes, rows = headed_session
    m = d / "manifest.json"
    if manifest:
        m.write_bytes(manifest_bytes)
    elif m.exists():
        m.unlink()
    bad = bytearray(blob)
    bad[int(where * len(blob))] ^= xor
    (d / "tick.bin").write_bytes(bytes(bad))
    s = read_session(d)
    if "tick" not in s.streams:  # header destroyed and no manifest to fall back on
        assert not manifest
        return
    got = s.streams["tick"]
    assert got.dtype == rows.dtype
    pos, biggest = 24 + struct.unpack_from("<I", blob, 12)[0], 0  # the largest chunk's rows
    while pos < len(blob):
        n, length = struct.unpack_from("<II", blob, pos + 8)
        biggest, pos = max(biggest, n), pos + 24 + length
    assert set(got["n"].tolist()) <= set(rows["n"].tolist())
    assert len(got) >= len(rows) - biggest
    np.testing.assert_array_equal(got, rows[np.isin(rows["n"], got["n"])])


def test_a_manifest_of_a_newer_format_is_refused_not_guessed_around(tmp_path: Path) -> None:
    d = _session_dir(tmp_path / "rec")
    m = json.loads((d / "manifest.json").read_text())
    (d / "manifest.json").write_text(json.dumps({**m, "format_version": 3}))
    with pytest.raises(RecordingError, match="unsupported format_version 3"):
        read_session(d)


def test_a_renamed_stream_file_is_found_by_its_header(tmp_path: Path) -> None:
    d = _session_dir(tmp_path / "rec")
    original = read_session(d)
    (d / "manifest.json").unlink()
    (d / "tick.bin").rename(d / "tick-copy.bin")
    back = read_session(d)
    assert back.manifest["streams"]["tick"]["file"] == "tick-copy.bin"
    np.testing.assert_array_equal(back.streams["tick"], original.streams["tick"])


def test_a_failed_append_never_cuts_into_the_stream_header(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """The cut-back after a failed write stops at the header, not at offset 0."""
    real = buffers_mod._append_bytes
    plan = {"fail": 1}

    def append(fd: int, data: bytes) -> None:
        if plan["fail"]:
            plan["fail"] -= 1
            real(fd, data[:10])  # a partial write, then the error
            raise OSError(28, "No space left on device")
        real(fd, data)

    monkeypatch.setattr(buffers_mod, "_append_bytes", append)
    d = tmp_path / "rec"
    with Recorder(d, {}, flush_s=0.01) as rec:
        s = rec.stream("tick", TICK, 25)
        s.append(_tick_rows(0, 5))
        deadline = time.monotonic() + 5.0
        while rec.stats()["streams"]["tick"]["rows_written"] < 5 and \
                time.monotonic() < deadline:
            time.sleep(0.005)
        assert rec.stats()["write_errors"] == 1
    (d / "manifest.json").unlink()
    back = read_session(d)
    assert back.ok and back.manifest_source == "stream headers"
    np.testing.assert_array_equal(back.streams["tick"], _tick_rows(0, 5))


# ---------------------------------------------------------------------------------------------
# the writer thread: bounded buffers, never blocking, errors, close


@pytest.fixture
def stalled_writer(monkeypatch: pytest.MonkeyPatch):
    """Make the writer thread hang inside its first file write until released."""
    entered, release = threading.Event(), threading.Event()
    real = buffers_mod._append_bytes

    def stalled(fd: int, data: bytes) -> None:
        entered.set()
        if not release.wait(10.0):
            raise OSError("test never released the writer")
        real(fd, data)

    monkeypatch.setattr(buffers_mod, "_append_bytes", stalled)
    yield entered, release
    release.set()


def test_stalled_writer_drops_oldest_rows_and_bounds_memory(tmp_path: Path,
                                                            stalled_writer) -> None:
    entered, release = stalled_writer
    d = tmp_path / "rec"
    rec = Recorder(d, {}, flush_s=0.01, max_buffer_s=2.0)
    s = rec.stream("x", [("n", "<i8"), ("v", "<f8")], rate_hint_hz=100)  # bound: 200 rows
    assert s.max_buffered_rows == 200
    s.append({"n": 0, "v": 0.0})
    assert entered.wait(10.0)  # the writer is stuck writing row 0
    for i in range(1, 2001):
        s.append({"n": i, "v": float(i)})
        if i % 100 == 0:
            st_ = rec.stats()["streams"]["x"]
            assert st_["rows_buffered"] <= 200
            assert st_["rows_appended"] == i + 1
    st_ = rec.stats()["streams"]["x"]
    assert (st_["rows_buffered"], st_["rows_dropped"], st_["rows_written"]) == (200, 1800, 0)
    assert st_["last_flush_age_s"] >= 0.0
    release.set()
    rec.close()
    st_ = rec.stats()["streams"]["x"]
    assert (st_["rows_written"], st_["rows_dropped"]) == (201, 1800)
    arr, report = read_stream(d, "x")
    assert report.ok
    np.testing.assert_array_equal(arr["n"], [0, *range(1801, 2001)])  # the newest survive
    events, _ = read_events(d)
    drops = [e for e in events if e["kind"] == DROP_EVENT]
    assert drops and drops[-1]["stream"] == "x" and drops[-1]["total"] == 1800
    assert read_manifest(d)["closed"]["streams"]["x"] == {"rows": 201, "dropped": 1800}


def test_append_never_waits_for_the_writer(tmp_path: Path, stalled_writer) -> None:
    entered, release = stalled_writer
    rec = Recorder(tmp_path / "rec", {}, flush_s=0.01)
    s = rec.stream("tick", TICK, 25)
    s.append(_tick_rows(0, 1))
    assert entered.wait(10.0)
    assert rec._io_lock.locked()  # the writer holds the file lock, stuck in a write
    done = threading.Event()

    def producer() -> None:
        for k in range(1, 500):
            s.append(_tick_rows(k, 1))
            rec.event("note", k=k)
            rec.stats()
        done.set()

    worker = threading.Thread(target=producer)
    worker.start()
    worker.join(10.0)  # generous; it takes milliseconds when nothing blocks
    assert done.is_set(), "append/event/stats blocked on the stalled writer"
    release.set()
    rec.close()
    arr, _ = read_stream(tmp_path / "rec", "tick")
    assert arr["n"][0] == 0 and arr["n"][-1] == 499


def test_write_errors_are_retried_without_loss(tmp_path: Path,
                                               monkeypatch: pytest.MonkeyPatch) -> None:
    real = buffers_mod._append_bytes
    fails = {"left": 3}

    def flaky(fd: int, data: bytes) -> None:
        if fails["left"] > 0:
            fails["left"] -= 1
            os.write(fd, data[:len(data) // 2])  # a partial write, then the error
            raise OSError(28, "No space left on device")
        real(fd, data)

    monkeypatch.setattr(buffers_mod, "_append_bytes", flaky)
    d = tmp_path / "rec"
    with Recorder(d, {}, flush_s=0.01) as rec:
        s = rec.stream("tick", TICK, 25)
        for k in range(20):
            s.append(_tick_rows(k * 5, 5))
            time.sleep(0.003)
        deadline = time.monotonic() + 10.0
        while fails["left"] and time.monotonic() < deadline:
            time.sleep(0.01)
        stats = rec.stats()
    assert stats["write_errors"] >= 1 and "No space left" in stats["last_error"]
    sess = read_session(d)
    assert sess.ok  # the partial chunks were cut back off the file
    np.testing.assert_array_equal(sess.streams["tick"], _tick_rows(0, 100))


def test_a_write_that_fails_at_close_is_retried(tmp_path: Path,
                                                monkeypatch: pytest.MonkeyPatch) -> None:
    real = buffers_mod._append_bytes
    state = {"closing": False, "fails": 2}

    def flaky(fd: int, data: bytes) -> None:
        if state["closing"] and state["fails"] > 0:
            state["fails"] -= 1
            raise OSError(5, "Input/output error")
        real(fd, data)

    monkeypatch.setattr(buffers_mod, "_append_bytes", flaky)
    d = tmp_path / "rec"
    rec = Recorder(d, {}, flush_s=60.0)  # nothing is written before close
    s = rec.stream("tick", TICK, 25)
    s.append(_tick_rows(0, 50))
    state["closing"] = True  # the final write fails twice, then the disk recovers
    rec.close()
    assert state["fails"] == 0
    np.testing.assert_array_equal(read_session(d).streams["tick"], _tick_rows(0, 50))


def test_a_failed_cut_back_never_truncates_good_data(tmp_path: Path,
                                                    monkeypatch: pytest.MonkeyPatch) -> None:
    # Two failures in a row: a partial write whose cut-back (ftruncate) fails too, then later
    # another partial write. The second cut-back must stop at the first's junk, not reach
    # back into chunks already written and fsynced.
    real_append, real_truncate = buffers_mod._append_bytes, os.ftruncate
    plan = {"writes": 0}
    fail_at = {3: "truncate_fails", 6: "truncate_ok"}
    truncate = {"fail": False}

    def append(fd: int, data: bytes) -> None:
        plan["writes"] += 1
        how = fail_at.get(plan["writes"])
        if how is None:
            real_append(fd, data)
            return
        truncate["fail"] = how == "truncate_fails"
        os.write(fd, data[:10])
        raise OSError(5, "Input/output error")

    def ftruncate(fd: int, length: int) -> None:
        if truncate["fail"]:
            truncate["fail"] = False
            raise OSError(5, "Input/output error")
        real_truncate(fd, length)

    monkeypatch.setattr(buffers_mod, "_append_bytes", append)
    monkeypatch.setattr(buffers_mod.os, "ftruncate", ftruncate)
    d = tmp_path / "rec"
    with Recorder(d, {}, flush_s=0.01) as rec:
        s = rec.stream("tick", TICK, 25)
        for k in range(12):
            s.append(_tick_rows(k * 5, 5))
            deadline = time.monotonic() + 5.0
            while rec.stats()["streams"]["tick"]["rows_buffered"] and \
                    time.monotonic() < deadline:
                time.sleep(0.005)
    assert plan["writes"] >= 7  # both failures happened
    sess = read_session(d)
    np.testing.assert_array_equal(sess.streams["tick"], _tick_rows(0, 60))  # nothing lost


def test_close_is_idempotent_and_late_appends_are_counted(tmp_path: Path) -> None:
    d = tmp_path / "rec"
    rec = Recorder(d, {})
    s = rec.stream("tick", TICK)
    s.append(_tick_rows(0, 4))
    rec.close()
    rec.close()
    with rec:
        pass  # __exit__ closes again: no error
    assert not rec._thread.is_alive()
    s.append(_tick_rows(4, 2))  # after close: dropped, counted, no error
    rec.event("late")
    st_ = rec.stats()
    assert st_["closed"] and st_["streams"]["tick"]["rows_dropped"] == 2
    assert st_["events"]["rows_dropped"] == 1
    with pytest.raises(RuntimeError, match="closed"):
        rec.stream("more", TICK)
    np.testing.assert_array_equal(read_stream(d, "tick")[0], _tick_rows(0, 4))


# ---------------------------------------------------------------------------------------------
# real processes: kill -9 mid-recording, and a recorder never closed


CHILD = r"""
import sys, time
import numpy as np
from daemon.recording.writer import Recorder

directory, mode = sys.argv[1], sys.argv[2]
rec = Recorder(directory, {"test": mode}, flush_s=0.5)
tick = rec.stream("tick", [("t", "<f8"), ("n", "<i8"), ("x", "<f8")], 25)
emg = rec.stream("emg", [("t", "<f8"), ("n", "<i8"), ("emg", "<f4", (16,))], 2000)
rec.event("mode", mode="record")
rng = np.random.default_rng(1)
nt = ne = 0
t0 = time.monotonic()
next_tick = next_emg = next_report = t0
end = t0 + (0.6 if mode == "exit" else 30.0)
while time.monotonic() < end:
    now = time.monotonic()
    if now >= next_tick:
        tick.append({"t": now - t0, "n": nt, "x": np.sin(nt)})
        nt += 1
        next_tick += 0.040
    if now >= next_emg:
        n = np.arange(ne, ne + 27)
        emg.append({"t": n / 2000.0, "n": n, "emg": rng.normal(size=(27, 16))})
        ne += 27
        next_emg += 0.0135
    if now >= next_report:
        print(nt, ne, now - t0, flush=True)
        next_report += 0.05
    time.sleep(max(0.0, min(next_tick, next_emg, next_report) - time.monotonic()))
print(nt, ne, time.monotonic() - t0, flush=True)
# mode "exit": fall off the end without close(); the writer must flush and let us exit
"""


def _child(directory: Path, mode: str) -> subprocess.Popen[bytes]:
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    return subprocess.Popen([sys.executable, "-c", CHILD, str(directory), mode], cwd=REPO,
                            env=env, stdout=subprocess.PIPE)


def _reports(proc: subprocess.Popen[bytes], until_s: float, timeout: float = 30.0
             ) -> tuple[int, int, float]:
    """Read the child's (ticks, emg rows, child time) lines until its time reaches until_s."""
    assert proc.stdout is not None
    sel = selectors.DefaultSelector()
    sel.register(proc.stdout, selectors.EVENT_READ)
    deadline = time.monotonic() + timeout
    buf, last = b"", (0, 0, 0.0)
    fd = proc.stdout.fileno()
    while time.monotonic() < deadline:
        if not sel.select(timeout=1.0):
            continue
        chunk = os.read(fd, 4096)
        if not chunk:
            break
        buf += chunk
        *lines, buf = buf.split(b"\n")
        for line in lines:
            nt, ne, tc = line.split()
            last = (int(nt), int(ne), float(tc))
        if last[2] >= until_s:
            return last
    raise AssertionError(f"child did not get to {until_s} s (last report {last})")


def test_sigkill_mid_recording_loses_at_most_about_a_second(tmp_path: Path) -> None:
    d = tmp_path / "rec"
    proc = _child(d, "kill")
    try:
        nt, ne, tc = _reports(proc, until_s=1.7)
        os.kill(proc.pid, signal.SIGKILL)  # right after a report: it is nearly current
        proc.wait(timeout=10.0)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        assert proc.stdout is not None
        proc.stdout.close()
    assert proc.returncode == -signal.SIGKILL

    s = read_session(d)
    assert not s.closed_cleanly and s.manifest["test"] == "kill"
    tick, emg = s.streams["tick"], s.streams["emg"]
    # A gap-free prefix of what was appended ...
    np.testing.assert_array_equal(tick["n"], np.arange(len(tick)))
    np.testing.assert_array_equal(emg["n"], np.arange(len(emg)))
    np.testing.assert_array_equal(tick["x"], np.sin(np.arange(len(tick))))
    # ... missing at most about one second (flush_s = 0.5 plus a write and an fsync).
    assert len(tick) >= nt - 25 * 1.0, (len(tick), nt)
    assert len(emg) >= ne - 2000 * 1.0 - 27, (len(emg), ne)
    assert len(tick) <= nt + 5 and len(emg) <= ne + 5 * 27  # nothing invented
    assert tc - tick["t"][-1] <= 1.0 + 0.04
    # At most a torn tail per file (a chunk cut by the kill), never damage in the middle.
    for r in [*s.reports.values(), s.events_report]:
        assert r.corrupt == [], r.describe()
    assert s.events[0]["kind"] == "mode"
    # Torn tails and all, it reads the same without its manifest.
    (d / "manifest.json").unlink()
    back = read_session(d)
    assert back.manifest_source == "stream headers" and back.manifest["test"] == "kill"
    for name in ("tick", "emg"):
        np.testing.assert_array_equal(back.streams[name], s.streams[name])


def test_unclosed_recorder_is_flushed_at_interpreter_exit(tmp_path: Path) -> None:
    d = tmp_path / "rec"
    proc = _child(d, "exit")
    out, _ = proc.communicate(timeout=30.0)  # generous: it must exit, not hang on the thread
    assert proc.returncode == 0
    nt, ne, _tc = (float(x) for x in out.split(b"\n")[-2].split())
    s = read_session(d)
    assert s.ok and not s.closed_cleanly
    assert len(s.streams["tick"]) == nt and len(s.streams["emg"]) == ne
