"""The live snapshot (`daemon.core.live.LiveSnapshot`): what a frame holds, read from a daemon
on in-process devices, before its first tick and after."""

from __future__ import annotations

import asyncio
import dataclasses
import json
import math
from pathlib import Path

import numpy as np
import pytest
from daemon_kit import make_cfg, make_daemon, until

from daemon.config import Config
from daemon.core.clock import ring_tail as _ring_tail
from daemon.core.controller import Mode, TickOutput
from daemon.core.live import LiveSnapshot, _window_ms, grid_rate, json_dumps
from daemon.core.runtime import Daemon
from drivers.base import ArmReading


@pytest.fixture
def daemon(tmp_path: Path) -> Daemon:
    d, _ = make_daemon(make_cfg(tmp_path), Mode.RECORD, None, tmp_path, record=False)
    return d


def test_before_the_first_tick_every_measurement_is_null(daemon: Daemon) -> None:
    f = LiveSnapshot(daemon)()
    json_dumps(f)  # strictly JSON: no NaN anywhere
    assert f["mode"] == "record" and f["faulted"] is False and f["faults"] == []
    assert list(f["joints"]) == list(daemon.names)
    for j in f["joints"].values():
        assert j["pos"] is None and j["target"] is None and j["cmd_in"] is None
        assert j["temp_c"] is None and j["load"] is None and j["gate"] == ""
    assert f["emg"]["age_ms"] is None and f["emg"]["elbow_cmd"] is None
    t = f["timing"]
    assert t["ticks"] == 0 and t["run_max_ms"] is None
    assert t["lateness_ms"] == {"last": None, "p50": None, "p99": None, "max": None}
    assert f["devices"] == {k: {"connected": False, "reconnects": 0, "missed_reads": 0,
                                "last_error": None} for k in ("arm", "emg", "glove")}


def _output(d: Daemon, targets: np.ndarray, positions: np.ndarray) -> TickOutput:
    n = len(d.names)
    cmd = np.full(n, 5.0)  # over the bound: the gate clamps every joint
    gate = d.gate.gate(cmd, positions, arm_age_s=0.0, emg_age_s=0.0, faulted=False)
    return TickOutput(cmd, gate, targets, np.zeros(len(targets)), False, 0.0, 0.0)


def test_a_frame_maps_each_value_to_its_joint(daemon: Daemon) -> None:
    d = daemon
    n = len(d.names)
    positions = np.array([d.cfg.joint_limits(j)[0] + 0.5 for j in d.names])
    # Targets come in the learned joints' order, which is not the arm's.
    learned = d.setup.joints
    targets = np.array([1.0 + k for k in range(len(learned))])
    targets[1] = math.nan
    d.reading = ArmReading(0.0, positions, np.zeros(n), temperatures=np.arange(n) + 30.0,
                           loads=np.full(n, 0.25))
    d.last_output = _output(d, targets, positions)
    d.last_command = np.asarray(d.last_output.gate.out)
    f = LiveSnapshot(d)()
    json_dumps(f)
    for k, name in enumerate(d.names):
        j = f["joints"][name]
        assert j["pos"] == pytest.approx(positions[k], abs=1e-4)
        assert (j["lo"], j["hi"]) == d.cfg.joint_limits(name)
        assert j["temp_c"] == 30.0 + k and j["load"] == 0.25
        assert j["cmd_in"] == 5.0 and j["cmd"] == pytest.approx(d.cfg.velocity_bound(name))
        assert "VELOCITY_CLAMP" in j["gate"]
        assert j["learned"] is (name in learned)
    assert f["joints"][learned[0]]["target"] == 1.0
    assert f["joints"][learned[1]]["target"] is None  # NaN: unknown
    assert f["joints"][learned[2]]["target"] == 3.0
    assert f["joints"]["shoulder"]["target"] is None
    assert f["emg"]["elbow_cmd"] == 5.0
    assert f["emg"]["elbow_out"] == pytest.approx(d.cfg.velocity_bound("elbow"))


def test_emg_channels_follow_the_configured_slots(daemon: Daemon) -> None:
    f = LiveSnapshot(daemon)()["emg"]
    cfg = daemon.cfg
    assert [(c["slot"], c["role"]) for c in f["channels"]] == (
        [(s, "biceps") for s in cfg.emg.biceps] + [(s, "triceps") for s in cfg.emg.triceps])
    assert f["deadband"] == cfg.elbow.deadband and f["gain"] == cfg.elbow.gain
    assert all(c["mvc_v"] == cfg.emg.mvc for c in f["channels"])


def test_latched_faults_show_until_they_are_gone(daemon: Daemon) -> None:
    live = LiveSnapshot(daemon)
    daemon.latch.raise_fault("arm", "overload", "servo 3 overload", active=True)
    f = live()
    assert f["faulted"] is True
    assert f["faults"] == [{"source": "arm", "kind": "overload", "message": "servo 3 overload",
                            "latched": True, "active": True, "count": 1}]
    daemon.latch.condition_cleared("arm", "overload")
    assert live()["faults"][0]["active"] is False  # still latched: shown, can be cleared
    daemon.latch.clear()
    assert live()["faults"] == [] and live()["faulted"] is False


def test_a_reloaded_configuration_shows_at_once(daemon: Daemon) -> None:
    live = LiveSnapshot(daemon)
    live()
    cfg: Config = daemon.cfg
    daemon.cfg = dataclasses.replace(cfg, elbow=dataclasses.replace(cfg.elbow, deadband=0.2))
    assert live()["emg"]["deadband"] == 0.2


def test_ring_tail_reads_the_newest_values_across_the_wrap() -> None:
    ring = np.zeros(5)
    for k in range(1, 8):  # 7 writes into 5 slots: 6, 7 wrapped round to the start
        ring[(k - 1) % 5] = k
    assert sorted(_ring_tail(ring, 7, 3)) == [5, 6, 7]
    assert sorted(_ring_tail(ring, 7, 99)) == [3, 4, 5, 6, 7]
    fresh = np.array([1.0, 2.0, 0.0, 0.0, 0.0])  # two writes, no wrap yet
    assert sorted(_ring_tail(fresh, 2, 3)) == [1, 2]
    assert _ring_tail(fresh, 0, 3).size == 0


def test_window_figures_are_nearest_rank_in_ms() -> None:
    values = np.arange(1, 101) * 1e-3  # 1..100 ms
    assert _window_ms(values, 0.0421) == {"last": 42.1, "p50": 50.0, "p99": 99.0,
                                          "max": 100.0}


@pytest.mark.parametrize(("hz", "every"), [(50, 2), (20, 5), (10, 10), (1, 100), (33, 3)])
def test_grid_rate(hz: float, every: int) -> None:
    assert grid_rate(hz) == (every, pytest.approx(100.0 / every))


async def test_a_running_daemon_gives_a_cheap_complete_frame(daemon: Daemon) -> None:
    run = asyncio.create_task(daemon.run())
    await until(lambda: daemon.tick_sched.stats().ticks >= 15
                and all(h.connected for h in daemon.health.values()))
    live = LiveSnapshot(daemon)
    f = live()
    text = json_dumps(f)
    stats = daemon.tick_sched.stats()
    daemon.request_stop()
    await asyncio.wait_for(run, 30)
    assert len(text) < 4096  # compact: one frame is a few kB at most
    assert json.loads(text) == f
    assert all(j["pos"] is not None and j["temp_c"] is not None for j in f["joints"].values())
    assert all(c["raw_v"] > 0 for c in f["emg"]["channels"])
    t = f["timing"]
    assert t["ticks"] <= stats.ticks and t["tick_ms"] == 40.0
    lat = t["lateness_ms"]
    assert 0 <= lat["p50"] <= lat["p99"] <= lat["max"] <= t["run_max_ms"]
    assert t["emg_to_command_ms"]["p50"] > 0
    assert all(dev["connected"] for dev in f["devices"].values())
    assert f["thresholds"]["temp_error_c"] == daemon.cfg.arm.temperature_error_c
