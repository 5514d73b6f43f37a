"""What `bento-lfd run` is asked to do, where it keeps its state, and why it may refuse to start.

`RunOptions` is the command line's part of a run (the configuration is the rest),
`StartupError` a refusal (exit 2) whose message says why, `state_dir` the directory for
weights, recordings and the status socket, and `emg_normalisation` the EMG levels the run
normalises with, refusing a Trigno that has no calibration.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

from daemon.config import Config
from daemon.core.controller import Mode
from policy.emg import EmgNormalisation


class StartupError(Exception):
    """The daemon cannot start as configured (exit 2): the message says why."""


@dataclass
class RunOptions:
    mode: Mode = Mode.DEPLOY
    duration_s: float | None = None
    record_dir: Path | None = None
    weights: Path | None = None
    config_path: Path | None = None
    seed: int = 0


def state_dir(cfg: Config) -> Path:
    if cfg.daemon.state_dir:
        return Path(cfg.daemon.state_dir)
    env = os.environ.get("STATE_DIRECTORY")
    if env:
        return Path(env.split(":")[0])
    return Path("bento-lfd-state")


def emg_normalisation(cfg: Config, n_channels: int) -> EmgNormalisation:
    e = cfg.emg
    if e.calibration:
        from policy.emg_calibration import EmgCalibrationError, load_calibration

        try:
            return load_calibration(e.calibration, n_channels=n_channels,
                                    tau=e.tau).normalisation
        except EmgCalibrationError as exc:
            raise StartupError(f"emg.calibration: {exc}") from None
    if e.driver == "trigno" and not e.uncalibrated:
        # A real person's levels differ by sensor, muscle and day (tens of µV to ~1 mV): one
        # guessed rest/mvc pair can leave the elbow still, or make it jump.
        raise StartupError(
            "emg.calibration: no EMG calibration for the Trigno; record one with `bento-lfd "
            "calibrate emg --out FILE.json` and set [emg] calibration = \"FILE.json\" (or set "
            f"[emg] uncalibrated = true to use emg.rest = {e.rest:g} V and emg.mvc = "
            f"{e.mvc:g} V on every channel)")
    return EmgNormalisation.uniform(n_channels, e.rest, e.mvc)
