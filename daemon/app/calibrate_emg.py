"""`bento-lfd calibrate emg`: the guided EMG calibration, interactive or timed.

The procedure is :func:`policy.emg_calibration.calibrate`: rest, then a maximum voluntary
contraction of each muscle (`emg.biceps`, `emg.triceps`), each held `hold_s`. Interactive,
each instruction waits for Enter. Timed (`--timed`: scripts, tests, the demo), each
instruction is printed with the time left before its recording, `prepare_s`, and the recording
follows by itself. Every instruction starts with a `[cue NAME]` tag, so a program can follow
the cues as a person follows spoken ones: the simulated person does (`python -m
drivers.sim.trigno.server --follow-cues` reads them from a pipe; the demo hands them over in
process).
"""

from __future__ import annotations

import asyncio
import math
from collections.abc import Awaitable, Callable
from typing import Any

from daemon.config import Config
from policy.emg import EmgNormalisation
from policy.emg_calibration import EmgCalibrationError, calibrate

__all__ = ["HOLD_S", "PREPARE_S", "check_timing", "levels_table", "run_calibration"]

HOLD_S = 5.0  # each recording [s]
PREPARE_S = 3.0  # timed: from a printed cue to its recording [s]


def check_timing(hold_s: float, prepare_s: float) -> str | None:
    """What is wrong with the phase durations, or None (the message names the option)."""
    if not (math.isfinite(hold_s) and 1.0 <= hold_s <= 60.0):
        return f"--hold must be 1-60 seconds, got {hold_s}"
    if not (math.isfinite(prepare_s) and 1.0 <= prepare_s <= 60.0):
        # under a second, nobody has read the cue and reached a steady contraction
        return f"--prepare must be 1-60 seconds, got {prepare_s}"
    return None


async def run_calibration(emg: Any, cfg: Config, *, timed: bool, say: Callable[[str], None],
                          hold_s: float = HOLD_S, prepare_s: float = PREPARE_S,
                          ask: Callable[[str], Awaitable[None]] | None = None,
                          sleep: Callable[[float], Awaitable[Any]] = asyncio.sleep,
                          ) -> tuple[EmgNormalisation, dict[str, Any]]:
    """Connect `emg`, calibrate, close it; the normalisation and the file's `how`.

    `say(text)` shows a line (and, for the demo, tells the simulated person); `ask(text)` waits
    for the user (interactive; default: Enter on the terminal, in a thread so the EMG keeps
    streaming).
    """
    problem = check_timing(hold_s, prepare_s)
    if problem:
        raise ValueError(problem)

    async def enter(text: str) -> None:
        try:
            await asyncio.to_thread(input, f"{text}  [Enter when ready] ")
        except EOFError:
            raise EmgCalibrationError("calibrate emg: stdin closed before Enter; use --timed "
                                      "to run without a keyboard") from None

    async def countdown(text: str) -> None:
        say(f"{text} Recording starts in {prepare_s:g} s.")
        await sleep(prepare_s)

    prompt = countdown if timed else (ask or enter)
    how: dict[str, Any] = {}
    await emg.connect()
    try:
        norm = await calibrate(emg, {"biceps": list(cfg.emg.biceps),
                                     "triceps": list(cfg.emg.triceps)},
                               hold_s, prompt, tau=cfg.emg.tau, report=how, announce=say)
    finally:
        await emg.close()
    how["cues"] = "timed" if timed else "interactive"
    if timed:
        how["prepare_s"] = float(prepare_s)
    return norm, how


def levels_table(norm: EmgNormalisation, cfg: Config) -> list[str]:
    """The levels of the slots in use, for the user to sanity-check (µV rest, mV MVC)."""
    lines = ["slot  muscle    rest [uV]   MVC [mV]"]
    for muscle, slots in (("biceps", cfg.emg.biceps), ("triceps", cfg.emg.triceps)):
        for s in slots:
            lines.append(f"{s:>4}  {muscle:<8} {norm.rest[s - 1] * 1e6:>10.1f} "
                         f"{norm.mvc[s - 1] * 1e3:>10.3f}")
    return lines
