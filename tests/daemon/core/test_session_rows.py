"""The session's demonstration carries the extra signals the configured learners read (issue 16):
taken from each tick's readings, split by a stale roll like an export, and replayed by the
background learner with the same columns."""

from __future__ import annotations

import asyncio
import math
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import numpy as np
import pytest

from daemon.config import Config, from_mapping
from daemon.core import learners
from daemon.core.controller import Mode
from daemon.core.inputs import Inputs
from daemon.core.learner_worker import Worker
from daemon.core.session import Session
from daemon.core.session_rows import SessionRows, SignalReader, demonstration

ARM = ("shoulder", "elbow", "wrist_rot", "wrist_flex", "hand")
WIDE = from_mapping({"training": {"min_episode_s": 2.0}, "policy": {"learners": {"hand": {
    "inputs": ["emg_diff", "elbow", "elbow_vel", "hand", "wrist_roll", "emg_triceps",
               "shoulder_vel"]}}}})
SIGNALS = ("wrist_roll", "emg_triceps", "shoulder", "shoulder_vel")


def _inputs(k: int, now: float, roll_age: float = 0.0) -> Inputs:
    return Inputs(emg_diff=0.01 * k, biceps=0.5, triceps=0.001 * k, roll=0.2 + 1e-3 * k,
                  roll_t=now - roll_age)


def test_the_reader_takes_levels_roll_and_joints_by_name() -> None:
    reader = SignalReader(("emg_biceps", "wrist_roll", "shoulder", "hand_vel"), ARM, 0.25)
    pos, vel = np.arange(5.0), np.arange(5.0) + 10
    got = reader.read(_inputs(3, 5.0, roll_age=0.1), pos, vel, 5.0)
    assert got.tolist() == [0.5, 0.203, 0.0, 14.0]
    assert math.isnan(reader.read(_inputs(3, 5.0, roll_age=0.3), pos, vel, 5.0)[1])  # stale
    assert np.isnan(reader.read(None, pos, vel, 5.0)).all()  # no readings: no episode
    with pytest.raises(ValueError, match="'thumb' is no reading of this arm"):
        SignalReader(("thumb",), ARM, 0.25)


def test_rows_hold_the_signals_and_a_stale_roll_splits_the_episodes() -> None:
    rows = SessionRows(("hand",), ("wrist_roll", "shoulder"))
    assert rows.width == 7
    for i in range(200):
        roll = math.nan if 100 <= i < 102 else 0.1 * i
        rows.add(i, True, 0.0, 3.0, 0.0, np.array([3.0]), np.array([roll, 2.0 + i]))
    rows.add(200, False, 0.0, 3.0, 0.0, np.array([3.0]), np.array([1.0, 1.0]))
    table = rows.rows()
    assert np.isnan(table[200, 1:]).all()  # not demonstrating: a break
    demo = demonstration(table, ("hand",), 0.04, 2.0, ("wrist_roll", "shoulder"))
    assert demo is not None and len(demo) == 198  # two runs of 100 and 98 rows
    assert list(demo.signals) == ["wrist_roll", "shoulder"]
    np.testing.assert_array_equal(demo.signals["shoulder"],
                                  2.0 + np.r_[np.arange(100), np.arange(102, 200)])
    with pytest.raises(ValueError, match="signals are missing"):
        rows.add(201, True, 0.0, 3.0, 0.0, np.array([3.0]))
    with pytest.raises(ValueError, match="7 columns, expected 5"):
        demonstration(table, ("hand",), 0.04, 2.0)


def _session(cfg: Config, tmp_path: Path) -> Session:
    setup = learners.setup_from_config(cfg)
    controller = SimpleNamespace(mode=Mode.RECORD)
    return Session(cfg, setup, controller, None, lambda *a, **k: None,  # type: ignore[arg-type]
                   lambda: 0.0, asyncio.Event(), tmp_path, None)  # type: ignore[arg-type]


def test_the_session_takes_the_configured_signals_from_each_tick(tmp_path: Path) -> None:
    session = _session(WIDE, tmp_path)
    assert session.rows.signals == SIGNALS
    pos, vel = np.full(5, 3.0), np.zeros(5)
    for k in range(3):
        pos[0], vel[0] = 3.0 + 0.01 * k, 0.25 * k
        session.on_tick(k, False, 0.01 * k, 3.0, 0.0, np.full(3, 3.0),
                        inputs=_inputs(k, 1.0 + k), positions=pos, velocities=vel, now=1.0 + k)
    session.on_tick(3, False, 0.0, 3.0, 0.0, np.full(3, 3.0))  # without readings
    got = session.rows.rows()
    np.testing.assert_allclose(got[:3, 7:], [[0.2, 0.0, 3.0, 0.0], [0.201, 0.001, 3.01, 0.25],
                                              [0.202, 0.002, 3.02, 0.5]])
    assert np.isnan(got[3, 7:]).all()
    # The paper's layout reads no extra signal: the rows are as before issue 16.
    plain = _session(Config(), tmp_path)
    assert plain.rows.signals == () and plain.rows.width == 7
    plain.on_tick(0, False, 0.0, 3.0, 0.0, np.full(3, 3.0))
    assert np.isfinite(plain.rows.rows()).all()


def _worker_after(rows: np.ndarray, tmp_path: Path) -> tuple[Worker, list[dict[str, Any]]]:
    sent: list[dict[str, Any]] = []
    worker = Worker({"config": WIDE, "session_dir": str(tmp_path), "seed": 1}, -1, sent.append)
    worker.handle({"kind": "rows", "rows": rows})
    worker.rebuild()
    assert worker.replay is not None
    worker.replay.run(200, learn=True)
    return worker, sent


def test_the_background_learner_replays_the_rows_with_their_signals(tmp_path: Path) -> None:
    session = _session(WIDE, tmp_path)
    rng = np.random.default_rng(0)
    for k in range(150):  # 6 s
        pos = 3.0 + 0.3 * np.sin(0.05 * k + np.arange(5))
        session.on_tick(k, False, float(np.sin(0.1 * k)), float(pos[1]), 0.0,
                        np.clip(pos[2:] + 0.1, 2.0, 4.0), inputs=_inputs(k, 1.0 + k),
                        positions=pos, velocities=rng.normal(size=5), now=1.0 + k)
    rows = session.rows.take_new()
    worker, sent = _worker_after(rows, tmp_path)
    assert worker.signals == SIGNALS
    demo = worker.demo()
    assert demo is not None and len(demo) == 150 and list(demo.signals) == list(SIGNALS)
    np.testing.assert_array_equal(demo.signals["wrist_roll"], rows[:, 7])
    # The replay reads them: another shoulder velocity column, other hand weights.
    other = rows.copy()
    other[:, 10] = -other[:, 10]
    worker2, _ = _worker_after(other, tmp_path)
    p = worker.setup.params
    hand = worker.setup.joints.index("hand")
    a, b = worker.bank.arrays(p)["w_mu"], worker2.bank.arrays(p)["w_mu"]
    assert not np.array_equal(a[hand], b[hand])
    np.testing.assert_array_equal(a[:hand], b[:hand])  # the other learners do not read it
    # Rows of another layout (the default configuration's) are refused, not misread.
    worker.handle({"kind": "rows", "rows": np.zeros((3, 7))})
    assert sent[-1]["kind"] == "error" and "11" in sent[-1]["error"]
    assert worker.n_rows == 150
