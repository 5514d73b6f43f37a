"""Export benchmark: `export --all` of a long recording in each format, in bounded memory.

    python benchmarks/bench_export.py [--minutes 60] [--formats csv,parquet,mcap] [--dir D]
                                      [--keep]

Generates a recording with the real :class:`~daemon.recording.writer.Recorder` and the
daemon's own stream layouts: 2 kHz × 16 EMG channels appended as the Trigno delivers them
(frames of 27 samples every 13.5 ms), tick rows at 25 Hz (two joints, both learned), the
18-sensor glove at 100 Hz and the IMU roll at 75 Hz, on a synthetic clock (as fast as the
writer takes it, never dropping a row). Then exports it in each format in a child process
(``bento-lfd export REC --all --format F --out DIR``) and prints, per format: seconds, MB
written, the child's peak RSS (its own ``getrusage``, via ``os.wait4``) against the
recording's size, and the machine. Exit status 1 if an export failed.
"""

from __future__ import annotations

import argparse
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchmarks._machine import describe
from daemon.core.telemetry import IMU_COLUMNS, emg_columns, glove_columns, tick_columns
from daemon.recording.writer import Recorder

EMG_HZ, FRAME = 2000.0, 27  # the Trigno: 27 samples a frame at 2 kHz
RATES = {"tick": 25.0, "glove": 100.0, "imu": 75.0}
STEP_S = 10.0  # seconds of data appended before waiting for the writer
JOINTS = ("wrist_flex", "hand")


def _rows(fields: list[tuple[str, str]], t: np.ndarray, rng: np.random.Generator
          ) -> dict[str, np.ndarray]:
    out: dict[str, np.ndarray] = {"t": t}
    for name, dt in fields[1:]:
        kind = np.dtype(dt).kind
        out[name] = (rng.normal(0.0, 1e-4, len(t)) if kind == "f"
                     else rng.integers(0, 3, len(t))).astype(dt)
    return out


def _wait_for_writer(rec: Recorder) -> None:
    while any(s["rows_buffered"] for s in rec.stats()["streams"].values()):
        time.sleep(0.01)


def generate(d: Path, minutes: float, seed: int = 0) -> None:
    rng = np.random.default_rng(seed)
    fields = {"tick": tick_columns(JOINTS, JOINTS), "emg": emg_columns(16),
              "imu": IMU_COLUMNS, "glove": glove_columns(18)}
    with Recorder(d, {"config": {"daemon": {"tick_s": 0.04}}, "benchmark": "bench_export"},
                  flush_s=0.05, max_buffer_s=3 * STEP_S) as rec:
        streams = {n: rec.stream(n, f, EMG_HZ if n == "emg" else RATES[n])
                   for n, f in fields.items()}
        emg_index = 0
        for start in np.arange(0.0, minutes * 60.0, STEP_S):
            n = round(STEP_S * EMG_HZ)
            block = _rows(fields["emg"], start + np.arange(n) / EMG_HZ, rng)
            block["index"] = emg_index + np.arange(n)
            emg_index += n
            for i in range(0, n, FRAME):  # one append per Trigno frame
                streams["emg"].append({k: v[i:i + FRAME] for k, v in block.items()})
            for name, rate in RATES.items():
                t = start + np.arange(round(STEP_S * rate)) / rate
                streams[name].append(_rows(fields[name], t, rng))
            rec.event("progress", seconds=float(start))
            _wait_for_writer(rec)


def _size(path: Path) -> int:
    return sum(p.stat().st_size for p in path.rglob("*") if p.is_file())


def export(rec: Path, out: Path, fmt: str) -> dict[str, float]:
    """One export in a child process: wall seconds, bytes written, the child's peak RSS (its
    own ``getrusage``, from ``os.wait4``)."""
    start = time.perf_counter()
    child = subprocess.Popen([sys.executable, "-m", "daemon.app.cli", "export", str(rec),
                              "--all", "--format", fmt, "--out", str(out)],
                             stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    assert child.stderr is not None
    err = child.stderr.read().decode(errors="replace")
    _, status, usage = os.wait4(child.pid, 0)
    child.returncode = os.waitstatus_to_exitcode(status)
    seconds = time.perf_counter() - start
    if child.returncode != 0:
        raise SystemExit(f"export --format {fmt} failed ({child.returncode}): {err}")
    return {"seconds": seconds, "bytes": _size(out), "peak_bytes": usage.ru_maxrss * 1024}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--minutes", type=float, default=60.0, help="recording length")
    ap.add_argument("--formats", default="csv,parquet,mcap")
    ap.add_argument("--dir", type=Path, default=None, help="work directory (default: a "
                    "temporary one, removed at the end)")
    ap.add_argument("--keep", action="store_true", help="keep the recording and the exports")
    args = ap.parse_args(argv)
    if not args.minutes > 0:
        ap.error("--minutes must be > 0")
    print(describe())
    work = Path(tempfile.mkdtemp(prefix="bench-export-", dir=args.dir))
    try:
        rec = work / "rec"
        t = time.perf_counter()
        generate(rec, args.minutes)
        size = _size(rec)
        print(f"recording: {args.minutes:g} min, {size / 1e6:.0f} MB "
              f"(generated in {time.perf_counter() - t:.0f} s)")
        print(f"{'format':8} {'seconds':>8} {'MB written':>11} {'peak RSS MB':>12} "
              f"{'RSS / recording':>16}")
        for fmt in args.formats.split(","):
            r = export(rec, work / f"out-{fmt}", fmt)
            rss = r["peak_bytes"]
            print(f"{fmt:8} {r['seconds']:8.1f} {r['bytes'] / 1e6:11.0f} {rss / 1e6:12.0f} "
                  f"{rss / size:16.3f}")
    finally:
        if not args.keep:
            shutil.rmtree(work, ignore_errors=True)
        else:
            print(f"kept {work}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
