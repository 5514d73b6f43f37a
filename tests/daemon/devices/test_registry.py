"""The driver registry: a driver added by one entry, and no simulator code in a daemon
configured for hardware."""

from __future__ import annotations

import json
import subprocess
import sys
import threading
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from daemon_kit import make_cfg, run_with

from daemon.config import Config, ConfigError, from_mapping
from daemon.core.controller import Mode
from daemon.core.runtime import Daemon
from daemon.core.startup import RunOptions
from daemon.devices import registry

from .linearm.driver import LineArm, probe
from .linearm.simulator import LineArmSimulator

ROOT = Path(__file__).resolve().parents[3]
SIMULATORS: list[LineArmSimulator] = []


def _build(ctx: registry.BuildContext) -> LineArm:
    cfg = ctx.cfg
    return LineArm(cfg.arm.port, cfg.arm.joints.names(), cfg.safety.max_velocity)


async def _probe(cfg: Config) -> dict[str, Any]:
    return await probe(cfg.arm.port, len(cfg.arm.joints.names()))


def _simulate(cfg: Config, request: registry.SimulateRequest) -> int:
    names = cfg.arm.joints.names()
    limits = [cfg.joint_limits(n) for n in names]
    sim = LineArmSimulator(cfg.arm.port, [0.5 * (lo + hi) for lo, hi in limits], limits)
    SIMULATORS.append(sim)
    sim.serve()
    return 0


@pytest.fixture
def linearm() -> Iterator[registry.DriverEntry]:
    """The one entry that adds the test-only driver package tests/daemon/devices/linearm."""
    entry = registry.register(registry.DriverEntry(
        "arm", "linearm", "a test-only arm on a line protocol", _build, _simulate, _probe))
    yield entry
    registry.unregister("arm", "linearm")
    for sim in SIMULATORS:
        sim.stop()
    SIMULATORS.clear()


def _serve(cfg: Config) -> LineArmSimulator:
    """`bento-lfd simulate arm` for the configured driver, on a thread."""
    thread = threading.Thread(target=registry.simulate,
                              args=("arm", cfg, registry.SimulateRequest()), daemon=True)
    thread.start()
    while not SIMULATORS:
        threading.Event().wait(0.01)
    return SIMULATORS[0]


async def test_a_driver_added_by_one_registry_entry_is_configured_probed_simulated_and_run(
        linearm: registry.DriverEntry, tmp_path: Path) -> None:
    sock = str(tmp_path / "linearm.sock")
    cfg = make_cfg(tmp_path, arm={"driver": "linearm", "port": sock})
    sim = _serve(cfg)
    start = list(sim.positions)

    report = await registry.probe_report(cfg)
    assert report["arm"]["driver"] == "linearm"
    assert report["arm"]["positions"] == pytest.approx(start, abs=1e-3)
    assert report["emg"] == {"driver": "sim", "note": "simulated in process"}

    devices = registry.build_devices(cfg)
    assert isinstance(devices.arm, LineArm)
    daemon = Daemon(cfg, devices, RunOptions(mode=Mode.RECORD, duration_s=2.0))
    summary = await run_with(daemon)
    assert summary.as_dict()["ticks"] > 20
    assert len(sim.moves) > 20  # every tick's command went over the socket
    assert np.max(np.abs(np.array(sim.positions) - np.array(start))) > 0.01  # and moved it
    assert max(max(abs(v) for v in m) for m in sim.moves) <= cfg.safety.max_velocity


def test_the_driver_key_takes_the_registered_names(linearm: registry.DriverEntry,
                                                   tmp_path: Path) -> None:
    assert "linearm" in registry.names("arm")
    with pytest.raises(ConfigError, match=r"arm\.driver: .*'linearm'"):
        from_mapping({"arm": {"driver": "no-such-arm"}})
    registry.unregister("arm", "linearm")
    with pytest.raises(ConfigError, match=r"arm\.driver"):
        from_mapping({"arm": {"driver": "linearm"}})


def test_a_second_entry_under_one_name_is_refused(linearm: registry.DriverEntry) -> None:
    with pytest.raises(ValueError, match="registered already"):
        registry.register(linearm)
    assert registry.register(linearm, replace=True) is linearm


# A daemon run the way systemd runs it, on hardware drivers whose devices are absent (it keeps
# reconnecting until --duration ends); afterwards the simulator modules it loaded.
_RUN = """
import json, sys
from daemon.app.cli import main
rc = main(["--log-level", "error", "run", "--mode", "record", "--config", sys.argv[1],
           "--duration", "0.5"])
sim = ("drivers.sim", "daemon.devices.simulated", "daemon.app.synthetic")
print(json.dumps({"rc": rc, "loaded": sorted(m for m in sys.modules
                                             if m.startswith(sim))}))
"""


def _modules_loaded_by_run(tmp_path: Path, tables: str) -> dict[str, Any]:
    config = tmp_path / "config.toml"
    config.write_text(f'[daemon]\nstate_dir = "{tmp_path / "state"}"\n' + tables)
    out = subprocess.run([sys.executable, "-c", _RUN, str(config)], cwd=ROOT, timeout=120,
                         capture_output=True, text=True)
    assert out.returncode == 0, out.stderr
    return json.loads(out.stdout.strip().splitlines()[-1])


def test_a_daemon_configured_for_hardware_imports_no_simulator_code(tmp_path: Path) -> None:
    hardware = (f'[arm]\ndriver = "dynamixel"\nport = "{tmp_path / "no-servo-bus"}"\n'
                f'[emg]\ndriver = "trigno"\nuncalibrated = true\ncommand_port = 9\n'
                f'[glove]\ndriver = "cyberglove"\nport = "{tmp_path / "no-glove"}"\n')
    run = _modules_loaded_by_run(tmp_path, hardware)
    assert run["rc"] in (0, 1)  # ran (1: it ended with its devices faulted, as they are absent)
    assert run["loaded"] == []


def test_a_simulated_driver_does_load_the_simulator(tmp_path: Path) -> None:
    """The check above can fail: configured for the in-process simulator, it loads it."""
    run = _modules_loaded_by_run(tmp_path, "")
    assert run["rc"] == 0
    assert "drivers.sim.fakes" in run["loaded"]
    assert "daemon.devices.simulated" in run["loaded"]
