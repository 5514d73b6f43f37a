"""`bento-lfd simulate all`: the three wire-level simulators in one process, and a daemon in
another talking to them through its real drivers."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from daemon.config import load
from daemon.recording.reader import read_session

BIN = shutil.which("bento-lfd") or str(Path(sys.executable).with_name("bento-lfd"))


def _env() -> dict[str, str]:
    # Not under systemd: the status socket goes to the state directory, no notify socket.
    return {k: v for k, v in os.environ.items()
            if k not in ("RUNTIME_DIRECTORY", "NOTIFY_SOCKET", "WATCHDOG_USEC")}


def _wait_for(path: Path, proc: subprocess.Popen, timeout: float = 120.0) -> None:
    end = time.monotonic() + timeout
    while not path.exists():
        if proc.poll() is not None:
            _, err = proc.communicate()
            raise AssertionError(f"simulate all exited {proc.returncode}: {err}")
        if time.monotonic() > end:
            raise AssertionError(f"{path} never appeared")
        time.sleep(0.05)


def test_a_daemon_in_another_process_runs_against_simulate_all(tmp_path: Path) -> None:
    base = tmp_path / "base.toml"
    base.write_text(f'[daemon]\nstate_dir = "{tmp_path / "state"}"\n'
                    "[safety]\nmax_velocity = 1.5\n")
    out, links, rec = tmp_path / "sim.toml", tmp_path / "links", tmp_path / "rec"
    sim = subprocess.Popen([BIN, "simulate", "all", "--config", str(base), "--seed", "3",
                            "--config-out", str(out), "--link-dir", str(links)],
                           env=_env(), stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                           text=True)
    try:
        _wait_for(out, sim)
        cfg = load(out)
        assert (cfg.arm.driver, cfg.emg.driver, cfg.glove.driver) == (
            "dynamixel", "trigno", "cyberglove")
        assert cfg.safety.max_velocity == 1.5  # the base configuration carried over
        assert cfg.arm.port == str(links / "arm") and cfg.glove.port == str(links / "glove")
        assert os.readlink(cfg.arm.port).startswith("/dev/")
        assert min(cfg.emg.command_port, cfg.emg.emg_port, cfg.emg.aux_port) > 0
        run = subprocess.run([BIN, "run", "--config", str(out), "--mode", "record",
                              "--duration", "3", "--record", str(rec), "--json"],
                             env=_env(), capture_output=True, text=True, timeout=180)
        assert run.returncode == 0, run.stderr
        summary = json.loads(run.stdout)
        sim.send_signal(signal.SIGTERM)
        stdout, stderr = sim.communicate(timeout=60)
    finally:
        if sim.poll() is None:
            sim.kill()
            sim.wait()
    assert summary["ticks"] > 0
    assert [f for f in summary["faults"] if f.get("latched")] == []
    assert 0 < summary["max_abs_command"]["elbow"] <= 1.5  # EMG drove the elbow
    ticks = read_session(rec).streams["tick"]
    moved = [j for j in ("elbow", "wrist_rot", "wrist_flex", "hand")
             if np.nanmax(ticks[f"pos_{j}"]) - np.nanmin(ticks[f"pos_{j}"]) > 0.05]
    assert moved, "no joint of the simulated arm moved"

    assert sim.returncode == 0, stderr
    lines = stdout.splitlines()
    for device in ("arm", "emg", "glove"):
        assert any(line.startswith(f"{device}: ") for line in lines), (device, stdout)
    assert any(f"command {cfg.emg.command_port} " in line for line in lines)
    assert not out.exists()  # the file exists only while the simulators serve
    assert not (links / "arm").exists() and not (links / "glove").exists()
    assert "Traceback" not in stderr


@pytest.mark.parametrize(("table", "key"), [
    ("[arm]\nbaud = -5\n", "arm.baud"),
    ("[emg]\nbiceps = [99]\n", "emg.biceps"),
    ("[glove]\nsensors = \"many\"\n", "glove.sensors"),
])
def test_a_bad_configuration_exits_2_naming_the_key(tmp_path: Path, table: str,
                                                     key: str) -> None:
    bad = tmp_path / "bad.toml"
    bad.write_text(table)
    out = tmp_path / "sim.toml"
    r = subprocess.run([BIN, "simulate", "all", "--config", str(bad), "--config-out",
                        str(out)], env=_env(), capture_output=True, text=True, timeout=120)
    assert r.returncode == 2
    assert key in r.stderr and "bad.toml" in r.stderr
    assert "Traceback" not in r.stderr
    assert not out.exists()


def test_a_negative_seed_is_a_usage_error(tmp_path: Path) -> None:
    r = subprocess.run([BIN, "simulate", "all", "--seed", "-1"], env=_env(),
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 2 and "--seed" in r.stderr and "Traceback" not in r.stderr


def test_the_module_entry_point_reports_a_bad_configuration(tmp_path: Path) -> None:
    """`python -m daemon.app.simulate_all` (what `bento-lfd demo` starts) exits 2 on a bad
    configuration, naming the key and the file."""
    bad = tmp_path / "bad.toml"
    bad.write_text("[arm]\nbaud = -5\n")
    out = tmp_path / "sim.toml"
    r = subprocess.run([sys.executable, "-m", "daemon.app.simulate_all", "--config", str(bad),
                        "--config-out", str(out), "--follow-cues"], env=_env(),
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 2
    assert "arm.baud" in r.stderr and "bad.toml" in r.stderr and "Traceback" not in r.stderr
    assert not out.exists()
