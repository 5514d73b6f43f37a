"""`bento-lfd demo`, shortened: the three phases through the real drivers and the three
wire-level simulators, with its report, plots and JSON."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

from policy.emg_calibration import load_calibration

BIN = shutil.which("bento-lfd") or str(Path(sys.executable).with_name("bento-lfd"))


def test_short_demo_through_the_wire_level_simulators(tmp_path: Path) -> None:
    out = tmp_path / "demo"
    r = subprocess.run([BIN, "demo", "--out", str(out), "--record-s", "15", "--deploy-s", "8",
                        "--minutes", "10", "--json"], capture_output=True, text=True,
                       timeout=300)
    assert r.returncode == 0, r.stderr
    doc = json.loads(r.stdout)
    assert set(doc["joints"]) == {"wrist_flex", "wrist_rot", "hand"}
    for j, v in doc["joints"].items():
        assert 0 <= v["reactive_mae"] < 0.1, j
        assert 0 <= v["deployed_mae"] < 0.5, j   # ten minutes of training on 15 s
        assert v["training_last_window_mae"] < v["training_first_window_mae"], j
    for name in ("learning_curve.png", "trajectories.png"):
        assert (out / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n", name
    report = (out / "report.md").read_text()
    assert "| wrist_flex |" in report and "reactive baseline" in report
    # It calibrated the EMG first, through the real driver, and both phases used the file.
    assert "bento-lfd calibrate emg --timed" in report and "emg-calibration.json" in report
    cal = doc["emg_calibration"]
    assert cal["file"] == str(out / "emg-calibration.json")
    c = load_calibration(cal["file"], n_channels=16, tau=0.037)
    assert c.how["cues"] == "timed" and c.how["by"] == "bento-lfd demo"
    for slot in ("1", "2", "3", "4"):  # surface EMG: µV at rest, tenths of a mV at MVC
        assert 1e-6 < cal["slots"][slot]["rest_v"] < 1e-5
        assert 1.5e-4 < cal["slots"][slot]["mvc_v"] < 6e-4
    for rec in ("phase1-recording", "phase3-recording"):
        manifest = json.loads((out / rec / "manifest.json").read_text())
        assert manifest["devices"] == {"arm": "BentoArm", "emg": "TrignoEmg",
                                       "glove": "CyberGlove"}
        emg = manifest["config"]["emg"]
        assert emg["calibration"] == cal["file"] and emg["uncalibrated"] is False
    assert "Traceback" not in r.stderr
