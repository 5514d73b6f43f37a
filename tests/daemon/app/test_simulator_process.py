"""`SimulatorProcess`: the demo's simulators in a process of their own, stopped on the way
out whatever happens, and a process that fails to start reported with its stderr."""

from __future__ import annotations

import asyncio
import os
from pathlib import Path

import pytest

from daemon.app import simulator_process
from daemon.app.simulator_process import SimulatorProcess, SimulatorProcessError
from daemon.config import Config


def _gone(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return True
    return False


def test_the_rig_runs_in_another_process_and_stops_cleanly_on_an_error() -> None:
    rig = SimulatorProcess(Config(), seed=4)

    async def use() -> None:
        async with rig as (cfg, devices):
            assert (cfg.arm.driver, cfg.emg.driver, cfg.glove.driver) == (
                "dynamixel", "trigno", "cyberglove")
            assert type(devices.emg).__name__ == "TrignoEmg"
            assert rig.pid is not None and rig.pid != os.getpid()
            raise ZeroDivisionError  # an error inside the phase

    with pytest.raises(ZeroDivisionError):
        asyncio.run(use())
    assert rig.pid is not None and _gone(rig.pid)
    assert rig.info == {"pid": rig.pid, "seed": 4, "follow_cues": False, "exit_code": 0}


def test_a_process_that_fails_to_start_is_an_error_with_its_stderr(
        monkeypatch: pytest.MonkeyPatch) -> None:
    def failing(self: SimulatorProcess, base: Path, out: Path) -> list[str]:
        return [simulator_process.sys.executable, "-c",
                "import sys; sys.stderr.write('no pty here'); sys.exit(3)"]

    monkeypatch.setattr(SimulatorProcess, "_command", failing)
    rig = SimulatorProcess(Config())

    async def use() -> None:
        async with rig:
            raise AssertionError("unreachable")

    with pytest.raises(SimulatorProcessError, match="exited 3: no pty here"):
        asyncio.run(use())
    assert rig.pid is not None and _gone(rig.pid)
