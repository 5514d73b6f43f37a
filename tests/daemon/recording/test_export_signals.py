"""The tick stream's learner signals (emg_biceps, emg_triceps, wrist_roll) and their way into a
demonstration: recorded by `SessionRecording.tick`, exported with the columns the configured
learners read (issue 16), and older recordings still exporting when none is needed."""

from __future__ import annotations

import math
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from daemon.app.synthetic import generate_demonstration
from daemon.config import Config, from_mapping
from daemon.core import learners
from daemon.core.clock import TickInfo
from daemon.core.controller import Mode
from daemon.core.inputs import Inputs
from daemon.core.telemetry import SessionRecording, tick_columns
from daemon.recording.export import (
    demonstration_checks,
    demonstration_from_recording,
    export_csv,
    signal_needs,
)
from daemon.recording.format import RecordingError
from daemon.recording.reader import read_stream
from daemon.recording.writer import Recorder
from policy.demonstration import Demonstration, read_csv

ARM = ("shoulder", "elbow", "wrist_rot", "wrist_flex", "hand")
LEARNED = ("wrist_flex", "wrist_rot", "hand")
HAND_INPUTS = ["emg_diff", "elbow", "elbow_vel", "hand", "wrist_roll", "emg_biceps",
               "shoulder_vel"]
WIDE = from_mapping({"policy": {"learners": {"hand": {"inputs": HAND_INPUTS}}}})


@pytest.fixture(scope="module")
def demo() -> Demonstration:
    return generate_demonstration(Config(), 30.0, seed=4)  # 751 rows


def _rows(demo: Demonstration, names: tuple[str, ...] | None = None) -> np.ndarray:
    """The demonstration as tick rows (index from 0), the new columns filled from it; with
    `names`, only those columns (an older recording)."""
    cols = tick_columns(ARM, LEARNED)
    if names is not None:
        cols = [c for c in cols if c[0] in names]
    rows = np.zeros(len(demo), dtype=np.dtype(cols))
    have = rows.dtype.names or ()
    rows["index"] = np.arange(len(demo))
    rows["t"] = rows["t_sched"] = 1.0 + np.arange(len(demo)) * 0.04
    rows["emg_diff"], rows["elbow"], rows["elbow_vel"] = demo.emg_diff, demo.elbow, demo.elbow_vel
    for j in LEARNED:
        rows[f"target_{j}"] = demo.targets[j]
        rows[f"pos_{j}"] = demo.measured[j]
    rows["pos_shoulder"] = 3.0 + 0.1 * np.sin(np.arange(len(demo)) * 0.05)
    rows["vel_shoulder"] = np.cos(np.arange(len(demo)) * 0.05)
    for name in ("emg_biceps", "emg_triceps", "wrist_roll"):
        if name in have:
            rows[name] = demo.signals[name]
    return rows


def _record(d: Path, rows: np.ndarray) -> Path:
    with Recorder(d, {"config": {"daemon": {"tick_s": 0.04}}}, max_buffer_s=120.0) as rec:
        rec.stream("tick", [(n, rows.dtype[n].str) for n in rows.dtype.names], 25.0
                   ).append({n: rows[n] for n in rows.dtype.names})
    return d


def _export(d: Path, cfg: Config, **kw: object) -> tuple[Demonstration, object]:
    setup = learners.setup_from_config(cfg)
    limits, bounds = demonstration_checks(cfg, setup.joints)
    return demonstration_from_recording(
        d, setup.joints, tick_s=0.04, limits=limits, velocity_bounds=bounds,
        signals=signal_needs(setup.space, setup.joints), **kw)  # type: ignore[arg-type]


def test_the_tick_stream_records_muscle_levels_and_the_roll_nan_when_stale(
        tmp_path: Path) -> None:
    cfg = Config()
    devices = SimpleNamespace(emg=SimpleNamespace(n_channels=2),
                              glove=SimpleNamespace(n_sensors=18))
    with Recorder(tmp_path / "r", {}, t0=0.0) as rec:
        recording = SessionRecording(rec, tmp_path / "r", 0.0, cfg, devices,  # type: ignore
                                     ARM, LEARNED)
        controller = SimpleNamespace(mode=Mode.RECORD, elbow=1, mu=np.zeros(3),
                                     sigma=np.ones(3))
        out = SimpleNamespace(emg_age_s=0.0, commands_in=np.zeros(5),
                              gate=SimpleNamespace(out=np.zeros(5), reasons=(0,) * 5),
                              targets=np.full(3, 3.0), actions=np.zeros(3))
        stale = cfg.safety.target_stale_s
        for k in range(4):
            now = 1.0 + k
            inputs = Inputs(emg_diff=0.1 * k, biceps=0.2 + k, triceps=0.1 * k, roll=0.5 + k,
                            roll_t=now - (2 * stale if k == 2 else 0.5 * stale))
            recording.tick(TickInfo(k, now, now, 0.0, 0), now, np.full(5, 3.0), np.zeros(5),
                           0.0, out, False, controller, inputs.emg_diff,  # type: ignore
                           inputs if k < 3 else None)
    rows, _ = read_stream(tmp_path / "r", "tick")
    np.testing.assert_array_equal(rows["emg_biceps"][:3], [0.2, 1.2, 2.2])
    np.testing.assert_allclose(rows["emg_triceps"][:3], [0.0, 0.1, 0.2])
    assert rows["wrist_roll"][:2].tolist() == [0.5, 1.5]
    assert math.isnan(rows["wrist_roll"][2])  # older than safety.target_stale_s
    assert all(math.isnan(rows[c][3]) for c in ("emg_biceps", "emg_triceps", "wrist_roll"))


def test_export_takes_the_needed_columns_joint_signals_from_pos_and_vel(
        tmp_path: Path, demo: Demonstration) -> None:
    rows = _rows(demo)
    got, rep = _export(_record(tmp_path / "r", rows), WIDE)
    assert list(got.signals) == ["wrist_roll", "emg_biceps", "shoulder", "shoulder_vel"]
    np.testing.assert_array_equal(got.signals["wrist_roll"], rows["wrist_roll"])
    np.testing.assert_array_equal(got.signals["emg_biceps"], rows["emg_biceps"])
    np.testing.assert_array_equal(got.signals["shoulder"], rows["pos_shoulder"])
    np.testing.assert_array_equal(got.signals["shoulder_vel"], rows["vel_shoulder"])
    assert "emg_triceps" not in got.signals  # only what a learner reads
    assert rep.rows_kept == len(demo)  # type: ignore[attr-defined]


def test_a_stale_roll_makes_its_rows_incomplete_and_splits_the_episode(
        tmp_path: Path, demo: Demonstration) -> None:
    rows = _rows(demo)
    rows["wrist_roll"][300:310] = np.nan
    got, rep = _export(_record(tmp_path / "r", rows), WIDE)
    assert rep.rows_incomplete == 10 and len(rep.episodes) == 2  # type: ignore[attr-defined]
    assert len(got) == len(demo) - 10 and np.isfinite(got.signals["wrist_roll"]).all()
    # The default configuration reads no roll: the same recording is one episode.
    full, rep = _export(tmp_path / "r", Config())
    assert len(full) == len(demo) and full.signals == {}


def test_an_older_recording_exports_unless_a_needed_column_is_missing(
        tmp_path: Path, demo: Demonstration) -> None:
    old = tuple(n for n, _ in tick_columns(ARM, LEARNED)
                if n not in ("emg_biceps", "emg_triceps", "wrist_roll"))
    d = _record(tmp_path / "old", _rows(demo, old))
    got, _ = _export(d, Config())
    for j in LEARNED:
        np.testing.assert_array_equal(got.targets[j], demo.targets[j])
    with pytest.raises(RecordingError, match=r"lacks column 'wrist_roll', needed by "
                       r"policy\.learners\.hand\.inputs 'wrist_roll'"):
        _export(d, WIDE)


def test_a_scheduled_joint_without_a_recorded_target_keeps_its_measured_angle(
        tmp_path: Path, demo: Demonstration) -> None:
    rows = _rows(demo)
    d = _record(tmp_path / "r", rows)
    got, _ = demonstration_from_recording(d, ["shoulder", "hand"], tick_s=0.04,
                                          optional_targets=["shoulder"])
    assert got.joints == ("hand",)
    np.testing.assert_array_equal(got.signals["shoulder"], rows["pos_shoulder"])
    # A joint with a recorded target keeps it, optional or not.
    got, _ = demonstration_from_recording(d, ["hand"], tick_s=0.04, optional_targets=["hand"])
    np.testing.assert_array_equal(got.targets["hand"], rows["target_hand"])


def test_export_csv_writes_the_signal_columns(tmp_path: Path, demo: Demonstration) -> None:
    rows = _rows(demo)
    setup = learners.setup_from_config(WIDE)
    needs = signal_needs(setup.space, setup.joints)
    export_csv(_record(tmp_path / "r", rows), tmp_path / "d.csv", setup.joints, tick_s=0.04,
               signals=needs)
    header = (tmp_path / "d.csv").read_text().splitlines()[0].split(",")
    assert header[-4:] == ["wrist_roll", "emg_biceps", "shoulder", "shoulder_vel"]
    back = read_csv(tmp_path / "d.csv", joints=setup.joints, signals=tuple(needs))
    np.testing.assert_array_equal(back.signals["shoulder_vel"], rows["vel_shoulder"])
