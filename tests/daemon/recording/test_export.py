"""Deriving the tick-rate demonstration table from a recording."""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np
import pytest

from daemon.config import Config
from daemon.recording.export import demonstration_from_recording, export_csv
from daemon.recording.format import RecordingError
from daemon.recording.writer import Recorder
from policy.demonstration import read_csv

JOINTS = ("wrist_flex", "hand")
TICK = 0.04
#: These tables last a few seconds: every run of at least two rows is an episode.
ANY = {"min_episode_s": 0.0}


def _fields(joints: tuple[str, ...] = JOINTS) -> list[tuple[str, str]]:
    fields = [("t", "<f8"), ("emg_diff", "<f4"), ("elbow", "<f8"), ("elbow_vel", "<f8")]
    for j in joints:
        fields += [(f"target_{j}", "<f8"), (f"pos_{j}", "<f8"), (f"cmd_{j}", "<f8")]
    return fields


def _table(n: int, joints: tuple[str, ...] = JOINTS) -> dict[str, np.ndarray]:
    k = np.arange(n, dtype=np.float64)
    cols = {"t": 3.0 + k * TICK, "emg_diff": 0.5 * np.sin(k / 7),
            "elbow": 3.2 + 0.1 * np.sin(k / 9), "elbow_vel": 0.1 * np.cos(k / 9)}
    for i, j in enumerate(joints):
        cols[f"target_{j}"] = 3.5 + 0.2 * np.sin(k / 5 + i)
        cols[f"pos_{j}"] = 3.5 + 0.2 * np.sin(k / 5 + i - 0.3)
        cols[f"cmd_{j}"] = np.full(n, np.nan)  # an extra column, NaN: ignored
    return cols


def _record(d: Path, cols: dict[str, np.ndarray], fields: list[tuple[str, str]] | None = None,
            name: str = "tick") -> Path:
    with Recorder(d, {"config": {"daemon": {"tick_s": TICK}}}) as rec:
        s = rec.stream(name, fields or _fields(), 25)
        s.append({n: cols[n] for n, _ in (fields or _fields())})
        rec.stream("emg", [("t", "<f8"), ("emg", "<f4", (16,))], 2000)
    return d


def test_complete_recording_round_trips(tmp_path: Path) -> None:
    cols = _table(50)
    demo, rep = demonstration_from_recording(_record(tmp_path / "r", cols), JOINTS, **ANY)
    assert len(demo) == 50 and demo.joints == JOINTS
    np.testing.assert_allclose(demo.t, cols["t"] - 3.0)
    assert demo.t[0] == 0.0
    np.testing.assert_array_equal(demo.emg_diff, cols["emg_diff"].astype(np.float32))
    np.testing.assert_array_equal(demo.targets["hand"], cols["target_hand"])
    np.testing.assert_array_equal(demo.measured["wrist_flex"], cols["pos_wrist_flex"])
    assert (rep.rows_total, rep.rows_kept, rep.rows_dropped, rep.runs) == (50, 50, 0, 1)
    assert rep.tick_s == pytest.approx(TICK) and rep.t_start == 3.0 and rep.stream.ok


def test_every_complete_run_is_an_episode_and_drops_are_reported(
        tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    cols = _table(100)
    cols["target_wrist_flex"][:5] = np.nan  # glove not ready yet
    cols["target_hand"][40] = np.nan  # one tick without a target: breaks the run
    cols["elbow_vel"][90] = np.inf  # a non-finite required value
    d = _record(tmp_path / "r", cols)
    with caplog.at_level(logging.WARNING, logger="daemon.recording.export"):
        demo, rep = demonstration_from_recording(d, JOINTS, **ANY)
    # Runs: 5..39 (35 rows), 41..89 (49 rows), 91..99 (9 rows): all three are episodes.
    assert (rep.first_row, rep.rows_kept, rep.runs) == (5, 93, 3)
    assert [(e.first_row, e.rows) for e in rep.episodes] == [(5, 35), (41, 49), (91, 9)]
    assert (rep.rows_incomplete, rep.rows_dropped, rep.rows_short) == (7, 7, 0)
    np.testing.assert_allclose(demo.t, np.arange(93) * TICK, atol=1e-12)
    kept = np.r_[5:40, 41:90, 91:100]
    np.testing.assert_array_equal(demo.targets["wrist_flex"], cols["target_wrist_flex"][kept])
    assert rep.t_start == pytest.approx(3.0 + 5 * TICK)
    assert rep.seconds_kept == pytest.approx(93 * TICK)
    assert "left out 7: 7 incomplete" in caplog.text
    assert str(rep).startswith("kept 93 of 100 tick rows (3.7 s) in 3 episodes")
    # A minimum of 1 s (25 rows) leaves the 9-row run out, and names it.
    demo, rep = demonstration_from_recording(d, JOINTS, min_episode_s=1.0)
    assert [(e.first_row, e.rows) for e in rep.episodes] == [(5, 35), (41, 49)]
    assert (rep.rows_kept, rep.runs_short, rep.rows_short) == (84, 1, 9)
    assert "left out 16: 7 incomplete, 9 in 1 run shorter than 1 s" in str(rep)
    # Asking for fewer joints ignores the others' gaps.
    demo, rep = demonstration_from_recording(d, ["wrist_flex"], **ANY)
    assert (rep.first_row, rep.rows_kept) == (5, 94) and demo.joints == ("wrist_flex",)
    assert [e.rows for e in rep.episodes] == [85, 9]


def test_time_gaps_break_contiguity(tmp_path: Path) -> None:
    """A recording without an ``index`` column: its index is ``t`` on the tick grid."""
    cols = _table(100)
    keep = np.ones(100, dtype=bool)
    keep[30:33] = False  # three skipped ticks (or rows the recorder dropped)
    cols = {n: v[keep] for n, v in cols.items()}
    d = _record(tmp_path / "r", cols)
    _, rep = demonstration_from_recording(d, JOINTS, **ANY)
    assert [(e.first_row, e.rows) for e in rep.episodes] == [(0, 30), (30, 67)]
    assert (rep.rows_kept, rep.runs, rep.rows_incomplete, rep.ticks_absent) == (97, 2, 0, 3)
    assert [e.first_index for e in rep.episodes] == [0, 33]
    _, rep = demonstration_from_recording(d, JOINTS, tick_s=TICK, **ANY)
    assert [(e.first_row, e.rows) for e in rep.episodes] == [(0, 30), (30, 67)]
    # A repeated or backwards time stamp breaks a run too (and so does the long step after).
    cols["t"][10] = cols["t"][9]  # runs 0..9, 10, 11..29, 30..96
    _, rep = demonstration_from_recording(_record(tmp_path / "r2", cols), JOINTS, **ANY)
    assert [(e.first_row, e.rows) for e in rep.episodes] == [(0, 10), (11, 19), (30, 67)]
    assert (rep.runs, rep.runs_short, rep.rows_short) == (4, 1, 1)  # a one-row run is no episode
    cols["t"][50] = cols["t"][49] - 0.01  # ..., 30..49, 50, 51..96
    _, rep = demonstration_from_recording(_record(tmp_path / "r3", cols), JOINTS, **ANY)
    assert [(e.first_row, e.rows) for e in rep.episodes] == [(0, 10), (11, 19), (30, 20),
                                                             (51, 46)]
    assert rep.runs == 6


def test_export_csv_reads_back_with_the_contract_reader(tmp_path: Path) -> None:
    cols = _table(60)
    cols["target_hand"][:3] = np.nan
    d = _record(tmp_path / "r", cols)
    out = tmp_path / "demo.csv"
    rep = export_csv(d, out, JOINTS, tick_s=TICK, limits={"hand": (2.958, 4.295)}, **ANY)
    assert rep.rows_kept == 57
    demo = read_csv(out, joints=list(JOINTS), tick_s=TICK,
                    limits={"wrist_flex": (1.212, 5.105), "hand": (2.958, 4.295)})
    assert len(demo) == 57 and demo.t[0] == 0.0
    np.testing.assert_array_equal(demo.targets["hand"], cols["target_hand"][3:])
    np.testing.assert_array_equal(demo.measured["hand"], cols["pos_hand"][3:])
    header = out.read_text().splitlines()[0]
    assert header == ("t,emg_diff,elbow,elbow_vel,target_wrist_flex,wrist_flex,"
                      "target_hand,hand")


def test_torn_tail_is_tolerated(tmp_path: Path) -> None:
    d = _record(tmp_path / "r", _table(40))
    path = d / "tick.bin"
    path.write_bytes(path.read_bytes()[:-7])  # one chunk, torn: nothing survives
    with pytest.raises(RecordingError, match="fewer than 2"):
        demonstration_from_recording(d, JOINTS, **ANY)


def test_clear_errors(tmp_path: Path) -> None:
    with pytest.raises(RecordingError, match="not found"):
        demonstration_from_recording(tmp_path / "missing", JOINTS, **ANY)
    d = _record(tmp_path / "a", _table(10), name="ticks")
    with pytest.raises(RecordingError, match="no 'tick' stream"):
        demonstration_from_recording(d, JOINTS, **ANY)
    fields = [f for f in _fields() if f[0] != "pos_hand"]
    d = _record(tmp_path / "b", _table(10), fields=fields)
    with pytest.raises(RecordingError, match="lacks column 'pos_hand'"):
        demonstration_from_recording(d, JOINTS, **ANY)
    with pytest.raises(RecordingError, match="lacks column 'target_wrist_rot'"):
        demonstration_from_recording(d, ["wrist_rot"], **ANY)
    cols = _table(10)
    cols["target_hand"][::2] = np.nan  # never two complete rows in a row
    d = _record(tmp_path / "c", cols)
    with pytest.raises(RecordingError, match="fewer than 2 consecutive complete rows"):
        demonstration_from_recording(d, JOINTS, **ANY)
    cols = _table(10)
    cols["emg_diff"][4] = 1.5
    d = _record(tmp_path / "d", cols)
    with pytest.raises(RecordingError, match=r"'emg_diff' at t = 3\.16 s: value 1\.5 is outside"):
        demonstration_from_recording(d, JOINTS, **ANY)
    with pytest.raises(RecordingError, match=r"'target_hand' .* outside the joint limits"):
        demonstration_from_recording(_record(tmp_path / "e", _table(10)), JOINTS,
                                     limits={"hand": (0.0, 3.4)}, **ANY)


@pytest.mark.parametrize("column, value, fragments", [
    ("elbow", 1e308, ["column 'elbow' at t = 3.2 s", "measured angle 1e+308 rad",
                      "[2.737, 3.942] of elbow"]),
    ("elbow", 2.737 - 0.2, ["column 'elbow'", "measured angle"]),
    ("pos_hand", 9.0, ["column 'pos_hand' at t = 3.2 s", "measured angle 9.0 rad",
                       "[2.958, 4.295] of hand"]),
    ("elbow_vel", -4.0, ["column 'elbow_vel' at t = 3.2 s", "measured velocity -4.0 rad/s",
                         "±3 rad/s"]),
])
def test_measured_values_are_range_checked(tmp_path: Path, column: str, value: float,
                                           fragments: list[str]) -> None:
    limits = {"elbow": (2.737, 3.942), "wrist_flex": (1.212, 5.105), "hand": (2.958, 4.295)}
    cols = _table(10)
    d = _record(tmp_path / "ok", cols)
    demo, _ = demonstration_from_recording(d, JOINTS, limits=limits,
                                           velocity_bounds={"elbow": 2.0}, **ANY)
    assert len(demo) == 10
    cols[column][5] = value
    d = _record(tmp_path / "bad", cols)
    with pytest.raises(RecordingError) as info:
        demonstration_from_recording(d, JOINTS, limits=limits, velocity_bounds={"elbow": 2.0},
                                     **ANY)
    msg = str(info.value)
    assert msg.startswith(f"{d}: stream 'tick' ")
    for f in fragments:
        assert f in msg, msg
    assert len(demonstration_from_recording(d, JOINTS, **ANY)[0]) == 10  # no bounds given: kept


def test_demonstration_checks_come_from_the_configuration() -> None:
    from daemon.config import load
    from daemon.recording.export import demonstration_checks

    cfg = load(None)
    limits, bounds = demonstration_checks(cfg, ["hand"])
    assert limits == {"hand": cfg.joint_limits("hand"), "elbow": cfg.joint_limits("elbow")}
    assert bounds == {"elbow": cfg.velocity_bound("elbow")}


# ---- a recording whose manifest is lost still exports ------------------------------------------


@pytest.fixture(scope="module")
def daemon_recording(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Config]:
    """Three seconds of the daemon in record mode on the in-process fakes."""
    import asyncio
    import os

    from daemon.config import from_mapping
    from daemon.core.controller import Mode
    from daemon.core.runtime import Daemon
    from daemon.core.startup import RunOptions
    from daemon.devices.registry import Devices
    from daemon.devices.simulated import person_for
    from drivers.sim.fakes import fakes_from_config

    base = tmp_path_factory.mktemp("daemon")
    saved = {k: os.environ.pop(k, None) for k in ("RUNTIME_DIRECTORY", "NOTIFY_SOCKET")}
    try:
        cfg = from_mapping({"daemon": {"state_dir": str(base / "state"),
                                       "event_loop": "asyncio"}})
        arm, emg, glove = fakes_from_config(cfg, person_for(cfg, 0))
        daemon = Daemon(cfg, Devices(arm, emg, glove),
                        RunOptions(mode=Mode.RECORD, duration_s=3.0, record_dir=base / "rec"))
        assert asyncio.run(daemon.run()).exit_code == 0
    finally:
        for k, v in saved.items():
            if v is not None:
                os.environ[k] = v
    return base / "rec", cfg


def _copy(src: Path, dst: Path) -> Path:
    dst.mkdir()
    for f in src.iterdir():
        (dst / f.name).write_bytes(f.read_bytes())
    return dst


@pytest.mark.parametrize("damage", ["deleted", "truncated"])
def test_a_daemon_recording_without_its_manifest_reads_and_exports_the_same(
        tmp_path: Path, daemon_recording: tuple[Path, Config], damage: str,
        caplog: pytest.LogCaptureFixture) -> None:
    from daemon.recording.export import demonstration_checks
    from daemon.recording.reader import read_session

    rec, cfg = daemon_recording
    joints = list(cfg.policy.joints)
    limits, bounds = demonstration_checks(cfg, joints)
    original = read_session(rec)
    assert original.ok and set(original.streams) == {"tick", "emg", "imu", "glove"}
    before = tmp_path / "before.csv"
    export_csv(rec, before, joints, tick_s=cfg.daemon.tick_s, limits=limits,
               velocity_bounds=bounds, **ANY)
    d = _copy(rec, tmp_path / "rec")
    manifest = d / "manifest.json"
    if damage == "deleted":
        manifest.unlink()
    else:
        manifest.write_bytes(manifest.read_bytes()[:100])
    caplog.set_level(logging.WARNING)
    back = read_session(d)
    assert back.manifest_source == "stream headers"
    assert list(back.streams) == list(original.streams)
    for name, rows in original.streams.items():  # bit for bit (NaN != NaN field-wise)
        assert back.streams[name].dtype == rows.dtype
        assert back.streams[name].tobytes() == rows.tobytes(), name
    assert back.events == original.events
    assert back.manifest["config"] == original.manifest["config"]
    after = tmp_path / "after.csv"
    rep = export_csv(d, after, joints, tick_s=cfg.daemon.tick_s, limits=limits,
                     velocity_bounds=bounds, **ANY)
    assert after.read_bytes() == before.read_bytes() and rep.rows_kept >= 2
    assert "manifest.json" in caplog.text and "stream files' own headers" in caplog.text
