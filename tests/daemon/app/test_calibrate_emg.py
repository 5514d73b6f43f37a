"""EMG calibration that cannot be forgotten: `run` refuses an uncalibrated Trigno (exit 2,
naming `bento-lfd calibrate emg`) unless `emg.uncalibrated` says otherwise, and `calibrate emg
--timed` runs without a keyboard, its printed cues followed by the simulated person in another
process, writing a file `run` then uses."""

from __future__ import annotations

import dataclasses
import json
import os
import shutil
import subprocess
import sys
import threading
from pathlib import Path

import numpy as np
import pytest

from daemon.config import Config, from_mapping
from daemon.core.controller import Mode
from daemon.core.runtime import Daemon
from daemon.core.startup import RunOptions, StartupError
from daemon.devices.simulated import person_for
from drivers.sim.fakes import fakes_from_config
from policy.emg import EmgNormalisation
from policy.emg_calibration import load_calibration, save_calibration

ROOT = Path(__file__).resolve().parents[3]
BIN = shutil.which("bento-lfd") or str(Path(sys.executable).with_name("bento-lfd"))


def _env() -> dict[str, str]:
    return {k: v for k, v in os.environ.items()
            if k not in ("RUNTIME_DIRECTORY", "NOTIFY_SOCKET", "WATCHDOG_USEC")}


def _trigno_cfg(tmp_path: Path, **emg: object) -> Config:
    return from_mapping({"daemon": {"state_dir": str(tmp_path / "state")},
                         "emg": {"driver": "trigno", **emg}})


def _daemon(cfg: Config, tmp_path: Path) -> Daemon:
    # The check is the configuration's: in-process fakes stand in for the devices.
    sim_cfg = dataclasses.replace(cfg, emg=dataclasses.replace(cfg.emg, driver="sim"))
    arm, emg, glove = fakes_from_config(sim_cfg, person_for(sim_cfg, 0))
    from daemon.devices.registry import Devices

    return Daemon(cfg, Devices(arm, emg, glove), RunOptions(mode=Mode.RECORD, duration_s=1.0,
                                                            record_dir=tmp_path / "rec"))


def test_an_uncalibrated_trigno_is_refused_naming_the_command(tmp_path: Path) -> None:
    with pytest.raises(StartupError, match=r"bento-lfd calibrate emg") as e:
        _daemon(_trigno_cfg(tmp_path), tmp_path)
    assert str(e.value).startswith("emg.calibration:") and "uncalibrated = true" in str(e.value)


def test_the_explicit_override_uses_rest_and_mvc(tmp_path: Path) -> None:
    d = _daemon(_trigno_cfg(tmp_path, uncalibrated=True, rest=2e-6, mvc=4e-4), tmp_path)
    assert d.pipeline.normalisation == EmgNormalisation.uniform(16, 2e-6, 4e-4)


def test_a_calibration_file_is_used(tmp_path: Path) -> None:
    path = tmp_path / "cal.json"
    norm = EmgNormalisation(np.full(16, 3e-6), np.linspace(2e-4, 5e-4, 16))
    save_calibration(path, norm, tau=0.037)
    d = _daemon(_trigno_cfg(tmp_path, calibration=str(path)), tmp_path)
    assert d.pipeline.normalisation == norm


@pytest.mark.parametrize("mode", ["record", "learn", "deploy"])
def test_run_refuses_every_mode_with_exit_2(tmp_path: Path, mode: str) -> None:
    cfg = tmp_path / "trigno.toml"
    cfg.write_text(f'[daemon]\nstate_dir = "{tmp_path / "state"}"\n'
                   '[emg]\ndriver = "trigno"\ncommand_port = 1\n')
    r = subprocess.run([BIN, "run", "--config", str(cfg), "--mode", mode, "--duration", "1"],
                       env=_env(), capture_output=True, text=True, timeout=120)
    assert r.returncode == 2, r.stderr
    assert "bento-lfd calibrate emg" in r.stderr and "emg.calibration" in r.stderr
    assert "uncalibrated = true" in r.stderr and "Traceback" not in r.stderr


def test_a_volt_scale_mvc_is_a_configuration_error(tmp_path: Path) -> None:
    cfg = tmp_path / "old.toml"
    cfg.write_text("[emg]\nmvc = 1.0\n")
    r = subprocess.run([BIN, "run", "--config", str(cfg), "--duration", "1"], env=_env(),
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 2 and "emg.mvc" in r.stderr and "old.toml" in r.stderr


@pytest.mark.parametrize(("args", "needle"), [
    (["--hold", "0"], "--hold must be 1-60 seconds"),
    (["--timed", "--prepare", "0.1"], "--prepare must be 1-60 seconds"),
    ([], "--out FILE.json is required"),
])
def test_calibrate_emg_usage_errors(tmp_path: Path, args: list[str], needle: str) -> None:
    cfg = tmp_path / "t.toml"
    cfg.write_text('[emg]\ndriver = "trigno"\ncommand_port = 1\n')
    out = [] if "--out" in needle else ["--out", str(tmp_path / "c.json")]
    r = subprocess.run([BIN, "calibrate", "emg", "--config", str(cfg), *out, *args],
                       env=_env(), capture_output=True, text=True, timeout=120)
    assert r.returncode == 2 and needle in r.stderr and "Traceback" not in r.stderr


def test_calibrating_the_in_process_simulation_is_refused(tmp_path: Path) -> None:
    r = subprocess.run([BIN, "calibrate", "emg", "--timed", "--out", str(tmp_path / "c.json")],
                       env=_env(), capture_output=True, text=True, timeout=120)
    assert r.returncode == 2 and "driver" in r.stderr and "sim" in r.stderr


def test_a_base_with_nothing_listening_is_one_clear_line(tmp_path: Path) -> None:
    cfg = tmp_path / "t.toml"
    cfg.write_text('[emg]\ndriver = "trigno"\ncommand_port = 1\n')
    r = subprocess.run([BIN, "calibrate", "emg", "--config", str(cfg), "--timed", "--out",
                        str(tmp_path / "c.json")], env=_env(), capture_output=True, text=True,
                       timeout=120)
    assert r.returncode == 1 and "cannot connect" in r.stderr and "Traceback" not in r.stderr
    assert not (tmp_path / "c.json").exists()


def test_interactive_calibration_without_a_keyboard_says_use_timed(tmp_path: Path) -> None:
    sim = subprocess.Popen([sys.executable, "-m", "drivers.sim.trigno.server", "--seed", "1"],
                           cwd=ROOT, env={**_env(), "PYTHONPATH": str(ROOT)},
                           stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        assert sim.stdout is not None
        words = sim.stdout.readline().split()
        ports = {k: int(words[words.index(k) + 1]) for k in ("command", "emg", "aux")}
        cfg = tmp_path / "t.toml"
        cfg.write_text(f'[emg]\ndriver = "trigno"\ncommand_port = {ports["command"]}\n'
                       f'emg_port = {ports["emg"]}\naux_port = {ports["aux"]}\n')
        r = subprocess.run([BIN, "calibrate", "emg", "--config", str(cfg), "--out",
                            str(tmp_path / "c.json")], env=_env(), stdin=subprocess.DEVNULL,
                           capture_output=True, text=True, timeout=120)
    finally:
        sim.terminate()
        sim.wait(timeout=10)
    assert r.returncode == 1 and "--timed" in r.stderr and "Traceback" not in r.stderr
    assert "[cue rest]" in r.stdout and not (tmp_path / "c.json").exists()


def test_timed_calibration_against_the_simulated_person_then_run(tmp_path: Path) -> None:
    """`calibrate emg --timed` prints its cues; relayed to a simulator serving the person
    (`--follow-cues`), the person rests and contracts on cue, and the file holds surface-EMG
    levels. `run` then starts with that file and the elbow moves."""
    sim = subprocess.Popen([sys.executable, "-m", "drivers.sim.trigno.server", "--seed", "2",
                            "--follow-cues"], cwd=ROOT, env={**_env(), "PYTHONPATH": str(ROOT)},
                           stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                           stderr=subprocess.PIPE, text=True)
    try:
        assert sim.stdout is not None and sim.stdin is not None
        words = sim.stdout.readline().split()
        ports = {k: int(words[words.index(k) + 1]) for k in ("command", "emg", "aux")}
        cfg = tmp_path / "trigno.toml"
        cfg.write_text(f'[daemon]\nstate_dir = "{tmp_path / "state"}"\n'
                       f'[emg]\ndriver = "trigno"\ncommand_port = {ports["command"]}\n'
                       f'emg_port = {ports["emg"]}\naux_port = {ports["aux"]}\n')
        out = tmp_path / "cal.json"
        cal = subprocess.Popen([BIN, "calibrate", "emg", "--config", str(cfg), "--timed",
                                "--hold", "1.5", "--prepare", "1.5", "--out", str(out)],
                               env=_env(), stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                               text=True)
        printed: list[str] = []

        def relay() -> None:  # what the person hears is what the user reads
            assert cal.stdout is not None and sim.stdin is not None
            for line in cal.stdout:
                printed.append(line)
                sim.stdin.write(line)
                sim.stdin.flush()

        reader = threading.Thread(target=relay)
        reader.start()
        err = cal.stderr.read() if cal.stderr else ""
        assert cal.wait(timeout=120) == 0, err
        reader.join(timeout=10)
        text = "".join(printed)
        for tag in ("[cue rest]", "[cue biceps]", "[cue triceps]", "[cue relax]"):
            assert tag in text, text
        assert f"written to {out}" in text
        c = load_calibration(out, n_channels=16, tau=0.037)
        assert c.how["cues"] == "timed" and c.how["muscles"] == {"biceps": [1, 2],
                                                                  "triceps": [3, 4]}
        assert np.all((c.normalisation.rest[:4] > 1e-6) & (c.normalisation.rest[:4] < 1e-5))
        assert np.all((c.normalisation.mvc[:4] > 1.5e-4) & (c.normalisation.mvc[:4] < 6e-4))

        with cfg.open("a") as f:
            f.write(f'calibration = "{out}"\n')
        run = subprocess.run([BIN, "run", "--config", str(cfg), "--mode", "record",
                              "--duration", "4", "--json"], env=_env(), capture_output=True,
                             text=True, timeout=180)
        assert run.returncode == 0, run.stderr
        summary = json.loads(run.stdout)
        assert summary["max_abs_command"]["elbow"] > 0.1  # the EMG drove the elbow
    finally:
        if sim.poll() is None:
            sim.terminate()
            sim.wait(timeout=10)
