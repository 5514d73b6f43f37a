"""Learn mode follows the configured learners (issue 16): the background learner replays with
each learner's inputs, reward and target source, and its weights are refused by a
configuration that describes other learners."""

from __future__ import annotations

import asyncio
from pathlib import Path

import numpy as np
import pytest
from daemon_kit import make_cfg, make_daemon, ticks, until

from daemon.app.status_client import query
from daemon.core import learners
from daemon.core.controller import Mode
from policy.weights import WeightsError

FAST = {"training": {"min_episode_s": 2.0, "minutes": 0.5},
        "learning": {"handover_s": 0.5, "cpu_share": 1.0}}
RESEARCH = {"joints": ["shoulder", "wrist_flex", "wrist_rot", "hand"],
            "learners": {
                "shoulder": {"target": "schedule", "schedule_s": [0.0, 1.0, 2.0],
                             "schedule_rad": [2.8, 3.3, 2.8], "schedule_clock": "session",
                             "inputs": ["emg_diff", "elbow", "movement_time", "shoulder"],
                             "ranges": {"movement_time": [0.0, 4.0]}},
                "hand": {"inputs": ["emg_diff", "emg_biceps", "wrist_roll", "wrist_flex",
                                    "elbow_vel", "hand"],
                         "reward": {"velocity": 0.2, "jerk": 0.1}}}}


async def test_learn_mode_replays_the_configured_learners(tmp_path: Path) -> None:
    cfg = make_cfg(tmp_path, policy=RESEARCH, **FAST)
    weights = tmp_path / "w.npz"
    d, _ = make_daemon(cfg, Mode.LEARN, None, tmp_path, weights=weights)
    task = asyncio.create_task(d.run())
    try:
        await until(lambda: d._status_server is not None and d._status_server.serving,
                    timeout=30)

        async def version() -> int:
            st = await query(d.status_path, {"cmd": "status"}, timeout=30)
            return st["learning"]["replay"].get("version") or 0

        for _ in range(300):
            if await version() > 0:
                break
            await asyncio.sleep(0.2)
        st = (await query(d.status_path, {"cmd": "status"}, timeout=30))["learning"]
        assert set(st["replay"]["joints"]) == set(RESEARCH["joints"])
        assert all(0 <= e["error"] < 1.5 for e in st["replay"]["joints"].values())
        assert (await query(d.status_path, {"cmd": "mode", "mode": "deploy"}))["result"] \
            == "applied"
        assert (await query(d.status_path, {"cmd": "save"}))["ok"]
    finally:
        d.request_stop()
        await asyncio.wait_for(task, 30)
    rows = ticks(tmp_path)
    # The scripted shoulder target was teleoperated toward while the person demonstrated.
    learn = rows["mode"] == 1
    assert np.isfinite(rows["target_shoulder"][learn]).mean() > 0.9  # not before the EMG
    shoulder = rows["pos_shoulder"][learn]
    assert np.nanmax(shoulder) - np.nanmin(shoulder) > 0.2
    assert np.isfinite(rows["wrist_roll"][learn]).mean() > 0.9
    setup = learners.setup_from_config(cfg)
    bank, meta = learners.load(weights, setup)
    assert meta["learners"]["hand"]["reward"]["velocity"] == 0.2
    assert bank.n_learners == 4
    with pytest.raises(WeightsError, match="joints"):
        learners.load(weights, learners.setup_from_config(make_cfg(tmp_path)))
    same_joints = make_cfg(tmp_path, policy={**RESEARCH, "learners": {
        **RESEARCH["learners"], "hand": {"inputs": RESEARCH["learners"]["hand"]["inputs"]}}})
    with pytest.raises(WeightsError, match=r"hand: reward velocity 0\.2 in the file, 0\.0"):
        learners.load(weights, learners.setup_from_config(same_joints))
