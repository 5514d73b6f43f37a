"""`bento-lfd calibrate glove`: what the wearer is told, and the file it writes."""

from __future__ import annotations

import argparse
import builtins
from pathlib import Path
from typing import Any

import pytest

from daemon.app.commands import calibrate as command
from daemon.config import from_mapping
from drivers.cyberglove import calibration


class _Glove:
    async def connect(self) -> None: ...

    async def close(self) -> None: ...


def test_each_pose_is_shown_as_its_instruction_and_the_file_loads_back(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    shown: list[str] = []
    monkeypatch.setattr(builtins, "input", lambda text: shown.append(text) or "")
    monkeypatch.setattr(command, "devices", lambda cfg: argparse.Namespace(glove=_Glove()))

    async def calibrate(glove: Any, poses: Any, prompt: Any) -> calibration.Calibration:
        for pose in poses:  # as the real procedure does, pose by pose
            await prompt(pose)
        return calibration.default_calibration(18)

    monkeypatch.setattr(calibration, "calibrate", calibrate)
    cfg = from_mapping({"glove": {"driver": "cyberglove", "sensors": 18}})
    out = tmp_path / "glove.json"
    rc = command._calibrate_glove(cfg, argparse.Namespace(timed=False, out=str(out)))
    assert rc == 0
    assert shown == [f"{p.instruction}  [Enter when ready] " for p in calibration.DEFAULT_POSES]
    written = calibration.load_calibration(out, 18)  # whole, and it loads back
    assert written.to_json() == calibration.default_calibration(18).to_json()
