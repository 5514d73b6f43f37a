"""``export --all``: every stream of a recording, its events and its manifest, in one format.

Each stream keeps its own time base (its ``t`` column) and is read chunk by chunk
(:mod:`daemon.recording.chunks`) and written batch by batch, so memory is bounded by a batch
(:data:`~daemon.recording.formats.columns.BATCH_BYTES`), not by the recording. Damaged chunks
are skipped and reported as the reader reports them; what was skipped is in the returned
:class:`ExportSummary`. The writers: :mod:`.csv_files`, :mod:`.parquet_files`,
:mod:`.mcap_file`.
"""

from __future__ import annotations

import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

from daemon.recording.chunks import open_stream
from daemon.recording.format import EVENTS, RecordingError
from daemon.recording.formats.columns import (
    BATCH_BYTES,
    Column,
    ExtraMissing,
    batches,
    flat_columns,
    require,
    write_manifest,
)
from daemon.recording.manifest import resolve_manifest
from daemon.recording.reader import ReadReport, _read_events_file

__all__ = ["FORMATS", "ExportSummary", "ExtraMissing", "export_all"]

FORMATS = ("csv", "parquet", "mcap")


class Writer(Protocol):
    files: list[Path]

    def stream(self, name: str, columns: Sequence[Column], rate_hz: float,
               batches: Any) -> None: ...

    def events(self, events: Sequence[Mapping[str, Any]]) -> None: ...

    def close(self) -> None: ...


@dataclass
class ExportSummary:
    """What ``export --all`` wrote and what it skipped."""

    out: Path
    format: str
    files: list[Path] = field(default_factory=list)
    reports: dict[str, ReadReport] = field(default_factory=dict)  # per stream
    events_report: ReadReport | None = None
    manifest_source: str = "manifest.json"

    def lines(self) -> list[str]:
        """One line per stream and for the events: rows written, and any damage skipped."""
        out = [f"{name}: {r.rows} rows" + ("" if r.ok else f" ({_damage(r)})")
               for name, r in self.reports.items()]
        if self.events_report is not None:
            r = self.events_report
            out.append(f"events: {r.rows}" + ("" if r.ok else f" ({_damage(r)})"))
        if self.manifest_source != "manifest.json":
            out.append(f"manifest: rebuilt from the {self.manifest_source}")
        return out


def _damage(r: ReadReport) -> str:
    """The reader's description less its leading path and counts."""
    if r.missing:
        return "file missing"
    return r.describe().split("; ", 1)[-1]


#: The optional package each format needs, and the extra that installs it.
EXTRAS = {"parquet": "pyarrow.parquet", "mcap": "mcap.writer"}


def _writer(fmt: str, out: Path, manifest: Mapping[str, Any]) -> Writer:
    if fmt == "parquet":
        from daemon.recording.formats.parquet_files import ParquetWriter
        return ParquetWriter(out)
    if fmt == "mcap":
        from daemon.recording.formats.mcap_file import McapWriter
        return McapWriter(out, manifest)
    from daemon.recording.formats.csv_files import CsvWriter
    return CsvWriter(out)


def _rate(entry: Any) -> float:
    try:
        return float(entry["rate_hint_hz"])
    except (KeyError, TypeError, ValueError):
        return 25.0  # unknown: a per-row format is the safe choice


def export_all(recording: str | os.PathLike[str], out: str | os.PathLike[str], fmt: str,
               batch_bytes: int = BATCH_BYTES) -> ExportSummary:
    """Export every stream, the events and the manifest of ``recording`` into directory
    ``out`` (created if missing) as ``fmt`` (one of :data:`FORMATS`). Raises
    :class:`RecordingError` for an unreadable recording or an unusable ``out``,
    :class:`ExtraMissing` when the format's package is not installed, ``ValueError`` for an
    unknown format. ``batch_bytes`` bounds what is read before it is written."""
    if fmt not in FORMATS:
        raise ValueError(f"unknown export format {fmt!r} (choose from {', '.join(FORMATS)})")
    if fmt in EXTRAS:
        require(EXTRAS[fmt], fmt)  # before anything is read or created
    d, dest = Path(recording), Path(out)
    manifest, source = resolve_manifest(d)
    try:
        dest.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise RecordingError(f"{dest}: cannot create the output directory "
                             f"({exc.strerror or exc})") from None
    summary = ExportSummary(dest, fmt, manifest_source=source)
    writer = _writer(fmt, dest, manifest)
    try:
        for name, entry in manifest.get("streams", {}).items():
            with open_stream(d, manifest, name) as chunks:
                writer.stream(name, flat_columns(chunks.dtype), _rate(entry),
                              batches(iter(chunks), batch_bytes))
                summary.reports[name] = chunks.report
        events, summary.events_report = _read_events_file(d / EVENTS)
        writer.events(events)
    finally:
        writer.close()
    summary.files = [*writer.files, write_manifest(dest, manifest)]
    return summary
