"""What `bento-lfd demo` reports: `DemoResult` (results.json), `render_report` (report.md),
and what each phase contributes to them: the daemon's tick timing (`phase_timing`, from its
run summary), the demonstration rows used (`rows_used`, from the export's report) and where
the simulators ran (`simulator_modules`)."""

from __future__ import annotations

import dataclasses
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from daemon.config import Config

# The run summary's timing keys (daemon.core.telemetry.RunSummary.as_dict), taken verbatim.
TIMING_KEYS = ("ticks", "lateness_ms", "overruns", "skipped", "late", "late_threshold_ms",
               "emg_to_command_ms", "arm_missed_reads")
PHASE_NAMES = {"record": "Phase I (record)", "deploy": "Phase III (deploy)"}


@dataclass
class PhaseTimes:
    calibrate_s: float = 0.0
    record_s: float = 0.0
    train_s: float = 0.0
    deploy_s: float = 0.0


@dataclass
class DemoResult:
    out: Path
    joints: tuple[str, ...]
    deployed_mae: dict[str, float]
    reactive_mae: dict[str, float]
    curve_first: dict[str, float]
    curve_last: dict[str, float]
    training: dict[str, Any]
    demonstration_rows: int
    deploy_rows: int
    times: PhaseTimes = field(default_factory=PhaseTimes)
    files: dict[str, str] = field(default_factory=dict)
    calibration: dict[str, Any] = field(default_factory=dict)
    timing: dict[str, dict[str, Any]] = field(default_factory=dict)  # phase → tick timing
    rows_used: dict[str, dict[str, Any]] = field(default_factory=dict)  # phase → export
    simulators: dict[str, Any] = field(default_factory=dict)

    def as_json(self) -> dict[str, Any]:
        return {"joints": {j: {"deployed_mae": self.deployed_mae[j],
                               "reactive_mae": self.reactive_mae[j],
                               "training_first_window_mae": self.curve_first[j],
                               "training_last_window_mae": self.curve_last[j]}
                           for j in self.joints},
                "training": self.training, "demonstration_rows": self.demonstration_rows,
                "deploy_rows": self.deploy_rows, "rows_used": self.rows_used,
                "timing": self.timing, "simulators": self.simulators,
                "emg_calibration": self.calibration,
                "wall_s": dataclasses.asdict(self.times), "files": self.files}


def phase_timing(summary: Any) -> dict[str, Any]:
    """The tick timing of a phase's daemon run, from its `RunSummary`."""
    d = summary.as_dict()
    return {k: d.get(k) for k in TIMING_KEYS}


def rows_used(report: Any) -> dict[str, Any]:
    """The rows of a recording the demonstration used: the export's report, and its line."""
    return {**report.as_dict(), "summary": str(report)}


def simulator_modules() -> list[str]:
    """The simulator modules loaded in this process (none, when the simulators run in their
    own)."""
    return sorted(m for m in sys.modules if m == "drivers.sim" or m.startswith("drivers.sim."))


def _ms(v: Any) -> str:
    return "–" if v is None else f"{v:.2f}"


def timing_table(timing: dict[str, dict[str, Any]]) -> list[str]:
    """The tick timing of each phase as a Markdown table."""
    threshold = next((t["late_threshold_ms"] for t in timing.values()
                      if t.get("late_threshold_ms") is not None), 5)
    lines = ["| phase | ticks | lateness p50 | p99 | max | overruns | skipped | "
             f"late (≥ {threshold:g} ms) | EMG→command p50 | p99 | max |",
             "|---|---|---|---|---|---|---|---|---|---|---|"]
    for phase, t in timing.items():
        late, emg = t.get("lateness_ms") or {}, t.get("emg_to_command_ms") or {}
        lines.append(f"| {PHASE_NAMES.get(phase, phase)} | {t.get('ticks', 0)} | "
                     f"{_ms(late.get('p50'))} | {_ms(late.get('p99'))} | "
                     f"{_ms(late.get('max'))} | {t.get('overruns', 0)} | "
                     f"{t.get('skipped', 0)} | {t.get('late', 0)} | "
                     f"{_ms(emg.get('p50_ms'))} | {_ms(emg.get('p99_ms'))} | "
                     f"{_ms(emg.get('max_ms'))} |")
    return lines


def _calibration_lines(cal: dict[str, Any]) -> list[str]:
    slots = cal.get("slots", {})
    levels = ", ".join(f"slot {s} ({v['muscle']}) {v['rest_v'] * 1e6:.1f} µV / "
                       f"{v['mvc_v'] * 1e3:.3f} mV" for s, v in slots.items())
    return [
        "The EMG was calibrated first, as a clinician would: the timed procedure of "
        f"`bento-lfd calibrate emg --timed` ({cal.get('hold_s', 0):g} s holds, cues "
        f"{cal.get('prepare_s', 0):g} s ahead) ran through the real Trigno driver against the "
        "simulator, the simulated person following its printed cues (rest, then a maximal "
        f"contraction of biceps and triceps), and both phases used the file it wrote, "
        f"`{Path(cal.get('file', 'emg-calibration.json')).name}` (rest / MVC: {levels}).", ""]


def _timing_lines(r: DemoResult) -> list[str]:
    sims = r.simulators
    pids = ", ".join(f"{p} {v['pid']}" for p, v in sims.get("phases", {}).items())
    loaded = sims.get("simulator_modules_in_demo_process") or []
    where = ("which loaded no simulator code" if not loaded
             else f"which had loaded {len(loaded)} simulator modules")
    lines = [f"The three wire-level simulators ran in a process of their own for each phase "
             f"(`simulate all`; pids: {pids}), the daemon in the demo's process "
             f"({sims.get('demo_pid')}, {where}). The daemon's tick timing, ms "
             "(lateness: from each tick's deadline; EMG→command: from the newest EMG sample "
             "to the command it drove):", ""]
    lines += timing_table(r.timing)
    lines += ["", "Demonstration rows used (the export of each phase's recording):", ""]
    lines += [f"- {PHASE_NAMES.get(p, p)}: {u['summary']}" for p, u in r.rows_used.items()]
    return [*lines, ""]


def render_report(r: DemoResult, cfg: Config, record_s: float, deploy_s: float,
                  minutes: float) -> str:
    """report.md."""
    lines = ["# bento-lfd demo report", "", *_calibration_lines(r.calibration),
             f"Phase I recorded {record_s:g} s of the virtual person's bicep curls "
             f"({r.demonstration_rows} demonstration rows at {cfg.daemon.tick_s * 1e3:g} ms); "
             f"Phase II trained {minutes:g} min of experience in {r.times.train_s:.1f} s; "
             f"Phase III deployed the learned policy for {deploy_s:g} s on a fresh performance "
             f"({r.deploy_rows} rows).", "", *_timing_lines(r),
             "Mean absolute joint-angle error, radians:", "",
             "| joint | training, first 2-min window | training, last 2-min window | "
             "deployed learned policy | reactive baseline |",
             "|---|---|---|---|---|"]
    for j in r.joints:
        lines.append(f"| {j} | {r.curve_first[j]:.3f} | {r.curve_last[j]:.3f} | "
                     f"{r.deployed_mae[j]:.3f} | {r.reactive_mae[j]:.3f} |")
    lines += ["", "The reactive baseline is the paper's teleoperation reference: it sees the "
              "target and moves toward it as fast as the velocity bound allows. The learned "
              "policy sees only the EMG, the elbow and its own joint.", "",
              "![learning curve](learning_curve.png)", "",
              "![trajectories](trajectories.png)", "",
              f"Wall time: calibration {r.times.calibrate_s:.0f} s, recording "
              f"{r.times.record_s:.0f} s, training {r.times.train_s:.1f} s, "
              f"deployment {r.times.deploy_s:.0f} s.", ""]
    return "\n".join(lines)
