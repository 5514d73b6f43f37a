"""The tick-rate demonstration table of a recording (``bento-lfd export``; ``train``/``evaluate``).

The daemon records one row per learning tick in the stream named ``tick``. Its columns include
``t``, ``emg_diff``, ``elbow``, ``elbow_vel`` and, for each learned joint J, ``target_J`` (NaN
on ticks without a target, e.g. before the glove answers) and ``pos_J`` (J's measured angle);
other columns are ignored. A row is a *demonstration row* when every one of those values for
the requested joints is finite. The demonstration is the longest contiguous run of such rows:
an incomplete row or a time gap breaks the run — a time step outside [0.5, 1.5] ticks (the
tolerance :func:`policy.demonstration.read_csv` applies), e.g. a skipped tick, rows the
recorder dropped or a corrupt chunk. ``t`` is re-based to start at 0. How many rows were left
out, and why, is returned in an :class:`ExportReport` and logged as a warning.

The result satisfies what :func:`policy.demonstration.read_csv` checks (finite values,
increasing ``t``, tick spacing, ``emg_diff`` in [-1, 1], and with ``limits`` and
``velocity_bounds`` the same ranges and margins: targets within the joint limits, measured
angles — ``pos_J`` and, with ``"elbow"`` in ``limits``, ``elbow`` — within them give or take
0.1 rad, ``|elbow_vel|`` within 1.5 × the elbow's bound); a kept row that violates a range
check raises :class:`RecordingError` naming the column and the time: it is not missing data
but a recording that does not fit the configuration (or a bug upstream).
:func:`demonstration_checks` gives the limits and bounds a configuration implies.

The recording is read with :func:`daemon.recording.reader.read_stream`, so a recording whose
``manifest.json`` is lost or damaged still exports (from its self-describing stream files; a
warning says so).
"""

from __future__ import annotations

import logging
import math
import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from daemon.config import Config
from daemon.recording.format import RecordingError
from daemon.recording.reader import ReadReport, read_stream
from policy.demonstration import TICK_TOLERANCE, Demonstration, check_demonstration, write_csv

__all__ = ["TICK_STREAM", "ExportReport", "demonstration_checks", "demonstration_from_recording",
           "export_csv"]

log = logging.getLogger(__name__)

TICK_STREAM = "tick"
BASE_COLUMNS = ("t", "emg_diff", "elbow", "elbow_vel")


@dataclass(frozen=True)
class ExportReport:
    """How the demonstration was cut from the tick stream."""

    rows_total: int  # rows in the tick stream
    rows_kept: int
    rows_incomplete: int  # rows with a NaN target or another non-finite required value
    runs: int  # contiguous runs of complete rows found
    first_row: int  # index of the first kept row in the tick stream
    t_start: float  # recording time of the first kept row [s]
    t_end: float  # recording time of the last kept row [s]
    tick_s: float  # the tick used to detect time gaps [s]
    stream: ReadReport  # what reading the tick stream found (torn tail, corrupt chunks)

    @property
    def rows_dropped(self) -> int:
        """Rows of the tick stream not in the demonstration."""
        return self.rows_total - self.rows_kept

    def __str__(self) -> str:
        text = (f"kept {self.rows_kept} of {self.rows_total} tick rows "
                f"(t {self.t_start:.3f}..{self.t_end:.3f} s)")
        if self.rows_dropped:
            text += (f"; dropped {self.rows_dropped}: {self.rows_incomplete} incomplete, the "
                     f"rest in {self.runs - 1} other runs")
        if not self.stream.ok:
            text += f"; {self.stream.describe()}"
        return text


def demonstration_checks(cfg: Config, joints: Sequence[str]
                         ) -> tuple[dict[str, tuple[float, float]], dict[str, float]]:
    """``(limits, velocity_bounds)`` for a demonstration of ``joints`` under ``cfg``: the
    learned joints' and the elbow's limits, the elbow's velocity bound (the arguments of
    :func:`policy.demonstration.read_csv` and :func:`demonstration_from_recording`)."""
    limits = {j: cfg.joint_limits(j) for j in (*joints, "elbow")}
    return limits, {"elbow": cfg.velocity_bound("elbow")}


def _runs(good: np.ndarray, t: np.ndarray, tick_s: float | None) -> tuple[list[tuple[int, int]],
                                                                          float]:
    """Contiguous [start, stop) runs of complete rows, and the tick used for gaps."""
    idx = np.flatnonzero(good)
    if idx.size == 0:
        return [], math.nan if tick_s is None else tick_s
    adjacent = np.diff(idx) == 1
    dt = np.diff(t[idx])
    if tick_s is None:
        steps = dt[adjacent & (dt > 0)]
        tick_s = float(np.median(steps)) if steps.size else math.nan
    lo, hi = TICK_TOLERANCE
    slack = 1e-9 * tick_s if math.isfinite(tick_s) else 0.0
    ok = adjacent & (dt > 0)
    if math.isfinite(tick_s):
        ok &= (dt >= lo * tick_s - slack) & (dt <= hi * tick_s + slack)
    breaks = np.flatnonzero(~ok) + 1  # positions in idx where a new run starts
    starts = np.concatenate([[0], breaks])
    stops = np.concatenate([breaks, [idx.size]])
    return [(int(idx[a]), int(idx[b - 1]) + 1) for a, b in zip(starts, stops, strict=True)], \
        tick_s


def _read_ticks(d: Path) -> tuple[np.ndarray, ReadReport]:
    """The tick stream; a recording without one is named as such."""
    try:
        return read_stream(d, TICK_STREAM)
    except RecordingError as exc:
        if f"no stream {TICK_STREAM!r}" in str(exc):
            raise RecordingError(f"{d}: recording has no {TICK_STREAM!r} stream, so no "
                                 f"demonstration table (was it recorded in record mode?)"
                                 ) from None
        raise


def _columns(d: Path, rows: np.ndarray, needed: Sequence[str]) -> dict[str, np.ndarray]:
    """The ``needed`` scalar columns of the tick stream as float64; a missing one is named."""
    names = rows.dtype.names or ()
    for name in needed:
        if name not in names:
            raise RecordingError(f"{d}: stream {TICK_STREAM!r} lacks column {name!r} "
                                 f"(has: {', '.join(names)})")
        if rows.dtype[name].shape:
            raise RecordingError(f"{d}: stream {TICK_STREAM!r} column {name!r} is not a scalar "
                                 f"column (shape {rows.dtype[name].shape})")
    return {n: np.asarray(rows[n], dtype=np.float64) for n in needed}


def demonstration_from_recording(
    directory: str | os.PathLike[str],
    joints: Sequence[str],
    *,
    tick_s: float | None = None,
    limits: Mapping[str, tuple[float, float]] | None = None,
    velocity_bounds: Mapping[str, float] | None = None,
) -> tuple[Demonstration, ExportReport]:
    """The demonstration table of the recording in ``directory`` for the learned ``joints``.

    ``tick_s``: the learning tick, for detecting time gaps (default: the median step of the
    complete rows). ``limits`` (joint → (min, max) rad) and ``velocity_bounds`` (joint →
    rad/s): the range checks of :func:`policy.demonstration.read_csv`; a kept row outside is
    an error.
    Raises :class:`RecordingError` (naming the directory) when there is no ``tick`` stream, a
    needed column is missing (named) or fewer than two complete rows follow one another.
    """
    d = Path(directory)
    joints = [str(j) for j in joints]
    if not joints:
        raise RecordingError(f"{d}: no learned joints requested")
    if tick_s is not None and not (math.isfinite(tick_s) and tick_s > 0):
        raise ValueError(f"tick_s must be > 0, got {tick_s}")
    rows, report = _read_ticks(d)
    needed = [*BASE_COLUMNS, *(f"target_{j}" for j in joints), *(f"pos_{j}" for j in joints)]
    cols = _columns(d, rows, needed)
    good = np.ones(len(rows), dtype=bool)
    for v in cols.values():
        good &= np.isfinite(v)
    runs, tick_used = _runs(good, cols["t"], tick_s)
    if not runs or max(b - a for a, b in runs) < 2:
        raise RecordingError(f"{d}: stream {TICK_STREAM!r} has fewer than 2 consecutive complete "
                             f"rows ({int(good.sum())} of {len(rows)} rows have every value of "
                             f"{', '.join(needed)} finite)")
    start, stop = max(runs, key=lambda r: r[1] - r[0])  # the first of equally long runs
    kept = {n: v[start:stop] for n, v in cols.items()}
    t = kept["t"]
    demo = Demonstration(
        t - t[0], kept["emg_diff"], kept["elbow"], kept["elbow_vel"],
        {j: kept[f"target_{j}"] for j in joints}, {j: kept[f"pos_{j}"] for j in joints},
        source=str(d))
    problem = check_demonstration(demo, limits, velocity_bounds)
    if problem is not None:
        column, i, text = problem
        column = f"pos_{column}" if column in joints else column  # the recording's name
        raise RecordingError(f"{d}: stream {TICK_STREAM!r} column {column!r} at t = "
                             f"{float(t[i])!r} s: {text}")
    out = ExportReport(
        rows_total=len(rows), rows_kept=stop - start, rows_incomplete=int((~good).sum()),
        runs=len(runs), first_row=start, t_start=float(t[0]), t_end=float(t[-1]),
        tick_s=tick_used, stream=report)
    if out.rows_dropped or not report.ok:
        log.warning("export %s: %s", d, out)
    return demo, out


def export_csv(
    directory: str | os.PathLike[str],
    out_path: str | os.PathLike[str],
    joints: Sequence[str],
    *,
    tick_s: float | None = None,
    limits: Mapping[str, tuple[float, float]] | None = None,
    velocity_bounds: Mapping[str, float] | None = None,
) -> ExportReport:
    """Write the demonstration CSV of a recording atomically; returns the export report."""
    demo, report = demonstration_from_recording(directory, joints, tick_s=tick_s, limits=limits,
                                                velocity_bounds=velocity_bounds)
    write_csv(demo, out_path)
    log.info("exported %d rows (%.1f s) of %s to %s", len(demo), demo.duration, directory,
             out_path)
    return report
