"""The daemon through the real Bento Arm driver and the Dynamixel wire protocol: the servo
simulator on a pseudo-terminal, in both protocols."""

from __future__ import annotations

import asyncio
from pathlib import Path

import numpy as np
import pytest

from daemon.cli import _bento_arm
from daemon.config import from_mapping
from daemon.controller import Mode
from daemon.recorder import read_session
from daemon.runtime import Daemon, Devices, RunOptions
from daemon.synthetic import person_for
from drivers.fake import fakes_from_config
from drivers.sim.servo_bus import ServoBusSimulator


@pytest.fixture(autouse=True)
def _no_runtime_dir(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv("RUNTIME_DIRECTORY", raising=False)
    monkeypatch.delenv("NOTIFY_SOCKET", raising=False)


@pytest.mark.parametrize("protocol", [1, 2])
async def test_record_mode_moves_the_simulated_bento_arm(tmp_path: Path, protocol: int) -> None:
    sim = ServoBusSimulator(protocol, return_delay_us=0)
    port = sim.start()
    try:
        cfg = from_mapping({"daemon": {"state_dir": str(tmp_path / "s"),
                                       "event_loop": "asyncio"},
                            "arm": {"driver": "dynamixel", "port": port, "protocol": protocol}})
        _, emg, glove = fakes_from_config(cfg, person_for(cfg, 0), watch_elbow=False)
        arm = _bento_arm(cfg)
        start = sim.positions()
        daemon = Daemon(cfg, Devices(arm, emg, glove),
                        RunOptions(mode=Mode.RECORD, duration_s=3.0, record_dir=tmp_path / "r"))
        summary = await asyncio.wait_for(daemon.run(), 60)
        end = sim.positions()
    finally:
        sim.stop()
    assert summary.exit_code == 0, summary.errors
    assert [f for f in summary.faults if f["latched"]] == []
    # The wrist and hand were teleoperated toward the targets through the bus.
    for servo_id in (3, 4, 5):
        assert abs(end[servo_id] - start[servo_id]) > 20, servo_id
    # One read and one write transaction per tick; never a moving speed of 0.
    writes = sim.instructions("SyncWrite")
    assert len(writes) >= 50
    if protocol == 1:  # goal position (30) + moving speed (32): speed 0 would be full speed
        speeds = [int.from_bytes(item.data[2:4], "little") for w in writes if w.address == 30
                  for item in w.items]
        assert speeds and min(speeds) >= 1
    t = read_session(tmp_path / "r").streams["tick"]
    assert np.isfinite(t["pos_elbow"][5:]).all()
    for j in ("wrist_rot", "wrist_flex", "hand"):
        err = np.abs(t[f"target_{j}"][-20:] - t[f"pos_{j}"][-20:])
        assert np.nanmean(err) < 0.25, j


@pytest.mark.parametrize("protocol", [1, 2])
def test_probe_reports_every_servo(tmp_path: Path, protocol: int,
                                   capsys: pytest.CaptureFixture) -> None:
    import json

    from daemon.cli import main

    sim = ServoBusSimulator(protocol, return_delay_us=0)
    port = sim.start()
    try:
        cfg = tmp_path / "c.toml"
        cfg.write_text(f'[arm]\ndriver = "dynamixel"\nport = "{port}"\nprotocol = {protocol}\n')
        assert main(["probe", "--json", "--config", str(cfg)]) == 0
    finally:
        sim.stop()
    doc = json.loads(capsys.readouterr().out)
    servos = doc["arm"]["servos"]
    assert [s["id"] for s in servos] == [1, 2, 3, 4, 5]
    for s in servos:
        assert {"model", "firmware", "position_rad", "temperature_c", "voltage_v", "errors",
                "return_delay_us"} <= set(s)
        assert s["answered"] and s["errors"] == []
