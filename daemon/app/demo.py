"""`bento-lfd demo`: the paper's three phases end to end on simulated hardware.

First the EMG is calibrated as a clinician would: the timed procedure of `bento-lfd calibrate
emg --timed` (rest, then a maximal contraction of each muscle) runs through the real Trigno
driver against the simulator, the simulated person following its printed cues; the file it
writes is the `emg.calibration` of both phases (the simulated Trigno streams surface-EMG
amplitudes, and the daemon refuses an uncalibrated Trigno).
Phase I records a demonstration by the virtual person with the daemon in `record` mode
(elbow by proportional EMG control, wrist and hand teleoperated toward the glove/IMU targets);
Phase II trains the learners on it (45 minutes of experience by default); Phase III runs the
daemon in `deploy` mode with a *fresh* performance of the same person (another seed) and
measures how closely the learned policies follow the movement the person now shows, beside
the reactive teleoperation baseline, which sees the targets. Writes `learning_curve.png`
(paper Fig. 4), `trajectories.png` (Fig. 5), `report.md`, both recordings and the weights
into the output directory.
"""

from __future__ import annotations

import asyncio
import contextlib
import dataclasses
import json
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from daemon.config import Config
from daemon.core import learners
from daemon.core.controller import Mode
from daemon.core.runtime import Daemon, RunOptions
from daemon.recording.export import demonstration_checks, demonstration_from_recording
from policy.emg_calibration import load_calibration, save_calibration
from policy.training import Replay, reactive_replay, train, warm_up

# A factory of (configuration, devices) contexts: the wire-level simulators by default.
RigFactory = Callable[[Config, int], Any]


# The demo's calibration: shorter holds than a clinic's 5 s, ample for the simulated person
# (it reacts within 0.45 s and reaches the new level 0.4 s later).
CALIBRATION_HOLD_S = 3.0
CALIBRATION_PREPARE_S = 2.0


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

    def as_json(self) -> dict[str, Any]:
        return {"joints": {j: {"deployed_mae": self.deployed_mae[j],
                               "reactive_mae": self.reactive_mae[j],
                               "training_first_window_mae": self.curve_first[j],
                               "training_last_window_mae": self.curve_last[j]}
                           for j in self.joints},
                "training": self.training, "demonstration_rows": self.demonstration_rows,
                "deploy_rows": self.deploy_rows, "emg_calibration": self.calibration,
                "wall_s": dataclasses.asdict(self.times), "files": self.files}


class Reporter:
    """Phase lines and a time bar on stderr (a terminal only for the bar)."""

    def __init__(self, enabled: bool) -> None:
        self.enabled = enabled
        self.tty = enabled and sys.stderr.isatty()
        self.t0 = time.perf_counter()

    def phase(self, text: str) -> None:
        if self.enabled:
            sys.stderr.write(f"[{time.perf_counter() - self.t0:6.1f} s] {text}\n")
            sys.stderr.flush()

    def bar(self, label: str, done: float, total: float) -> None:
        if not self.tty:
            return
        frac = min(1.0, done / total) if total else 1.0
        sys.stderr.write(f"\r  {label} [{'#' * int(frac * 30):<30}] {frac * 100:5.1f}%")
        if frac >= 1.0:
            sys.stderr.write("\n")
        sys.stderr.flush()


async def _run_phase(make_rig: RigFactory, cfg: Config, seed: int, options: RunOptions,
                     seconds: float, label: str, rep: Reporter) -> Any:
    async with make_rig(cfg, seed) as (real_cfg, devices):
        daemon = Daemon(real_cfg, devices, options)
        return await _watch(daemon, seconds, label, rep)


async def _calibrate(make_rig: RigFactory, cfg: Config, seed: int, path: Path,
                     rep: Reporter) -> dict[str, Any]:
    """`calibrate emg --timed` against the simulated person; writes `path`, returns what the
    report says about it."""
    from daemon.app.calibrate_emg import run_calibration

    rig = make_rig(cfg, seed)
    async with rig as (real_cfg, devices):
        # The person hears the printed cues (the rig's simulator passes them on).
        ears = getattr(getattr(rig, "sims", None), "trigno", None)

        def say(text: str) -> None:
            rep.phase(f"  {text}")
            if ears is not None:
                ears.hear(text)

        norm, how = await run_calibration(devices.emg, real_cfg, timed=True, say=say,
                                          hold_s=CALIBRATION_HOLD_S,
                                          prepare_s=CALIBRATION_PREPARE_S)
    how.update({"by": "bento-lfd demo", "person_seed": seed})
    save_calibration(path, norm, tau=cfg.emg.tau, how=how)
    load_calibration(path, n_channels=norm.n_channels, tau=cfg.emg.tau)  # as the daemon will
    used = {m: list(getattr(cfg.emg, m)) for m in ("biceps", "triceps")}
    return {"file": str(path), "hold_s": CALIBRATION_HOLD_S,
            "prepare_s": CALIBRATION_PREPARE_S,
            "slots": {str(s): {"muscle": m, "rest_v": float(norm.rest[s - 1]),
                               "mvc_v": float(norm.mvc[s - 1])}
                      for m, slots in used.items() for s in slots}}


async def _watch(daemon: Daemon, seconds: float, label: str, rep: Reporter) -> Any:
    task = asyncio.create_task(daemon.run())
    t0 = time.perf_counter()
    while not task.done():
        rep.bar(label, time.perf_counter() - t0, seconds)
        with contextlib.suppress(TimeoutError):
            await asyncio.wait_for(asyncio.shield(task), 0.5)
    rep.bar(label, seconds, seconds)
    summary = task.result()
    if summary.exit_code != 0:
        raise RuntimeError(f"{label}: the daemon stopped with exit code {summary.exit_code}: "
                           f"{'; '.join(summary.errors)}")
    return summary


def run_demo(cfg: Config, out: Path, make_rig: RigFactory, *, record_s: float = 120.0,
             deploy_s: float = 60.0, minutes: float = 45.0, seed: int = 0,
             progress: bool = True, plots: bool = True) -> DemoResult:
    out.mkdir(parents=True, exist_ok=True)
    cfg = dataclasses.replace(cfg, daemon=dataclasses.replace(
        cfg.daemon, state_dir=str(out / "state"), event_loop="asyncio"))
    rep = Reporter(progress)
    setup = learners.setup_from_config(cfg)
    times = PhaseTimes()
    warm_up()

    # Calibration, as a clinician does before anything moves.
    cal_path = out / "emg-calibration.json"
    rep.phase("Calibrating the EMG: `bento-lfd calibrate emg --timed` with the simulated "
              "person (rest, then a maximal contraction of each muscle)")
    t = time.perf_counter()
    calibration = asyncio.run(_calibrate(make_rig, cfg, seed, cal_path, rep))
    times.calibrate_s = time.perf_counter() - t
    cfg = dataclasses.replace(cfg, emg=dataclasses.replace(cfg.emg, calibration=str(cal_path)))

    # Phase I: record a demonstration.
    rec1 = out / "phase1-recording"
    rep.phase(f"Phase I: recording a {record_s:g} s demonstration by the virtual person "
              "(elbow by EMG, wrist and hand teleoperated)")
    t = time.perf_counter()
    asyncio.run(_run_phase(make_rig, cfg, seed, RunOptions(mode=Mode.RECORD,
                                                           duration_s=record_s,
                                                           record_dir=rec1),
                           record_s, "recording", rep))
    times.record_s = time.perf_counter() - t
    limits, bounds = demonstration_checks(cfg, setup.joints)
    demo, export = demonstration_from_recording(rec1, setup.joints, tick_s=setup.tick_s,
                                                limits=limits, velocity_bounds=bounds)
    rep.phase(f"  {export}")

    # Phase II: learn offline.
    rep.phase(f"Phase II: training {minutes:g} min of experience on it")
    t = time.perf_counter()
    bank = setup.new_bank()
    replay = Replay(demo, setup.joints, setup.space, setup.coder, setup.params, bank,
                    setup.tick_s, setup.hold_s, setup.bounds, seed=seed)
    result = train(replay, minutes, cfg.training.window_s,
                   progress=lambda d, n: rep.bar("training", d, n), keep_trajectory=True)
    times.train_s = time.perf_counter() - t
    weights = out / "weights.npz"
    training = {"ticks": result.ticks, "seconds": result.seconds,
                "realtime_factor": result.realtime_factor, "seed": seed}
    learners.save(weights, setup, bank, {**training, "demonstration": str(rec1)})
    rep.phase(f"  {result.ticks} ticks in {result.wall_s:.2f} s "
              f"({result.realtime_factor:,.0f}x real time)")

    # Phase III: deploy against a fresh performance of the movement.
    rec3 = out / "phase3-recording"
    rep.phase(f"Phase III: deploying the learned policy for {deploy_s:g} s while the person "
              "moves afresh")
    t = time.perf_counter()
    asyncio.run(_run_phase(make_rig, cfg, seed + 1,
                           RunOptions(mode=Mode.DEPLOY, duration_s=deploy_s, record_dir=rec3,
                                      weights=weights), deploy_s, "deploying", rep))
    times.deploy_s = time.perf_counter() - t
    test, _ = demonstration_from_recording(rec3, setup.joints, tick_s=setup.tick_s,
                                           limits=limits, velocity_bounds=bounds)
    deployed = {j: float(np.mean(np.abs(test.targets[j] - test.measured[j])))
                for j in setup.joints}
    base = reactive_replay(test, setup.joints, setup.space.joints, setup.bounds, setup.tick_s)
    n = len(test.t) - 1
    reactive = {j: float(base.errors[:n, k].mean()) for k, j in enumerate(setup.joints)}
    full = result.curve[:-1] if result.curve.shape[0] > 1 else result.curve
    first = {j: float(full[0, k, 0]) for k, j in enumerate(setup.joints)}
    last = {j: float(full[-1, k, 0]) for k, j in enumerate(setup.joints)}

    res = DemoResult(out, setup.joints, deployed, reactive, first, last, training,
                     len(demo.t), len(test.t), times, calibration=calibration)
    res.files = {"weights": str(weights), "recording_phase1": str(rec1),
                 "recording_phase3": str(rec3), "emg_calibration": str(cal_path)}
    if plots:
        from daemon.app.plots import plot_demo_trajectories, plot_learning_curve

        lc = out / "learning_curve.png"
        plot_learning_curve(result.curve, result.window_s, setup.joints, lc,
                            reactive=[reactive[j] for j in setup.joints],
                            title=f"Learning curve: {minutes:g} min of experience on a "
                                  f"{record_s:g} s demonstration", total_s=result.seconds)
        tr = out / "trajectories.png"
        plot_demo_trajectories(demo, result, test, setup.joints, setup.tick_s,
                               cfg.training.window_s, tr)
        res.files.update({"learning_curve": str(lc), "trajectories": str(tr)})
    report = out / "report.md"
    report.write_text(render_report(res, cfg, record_s, deploy_s, minutes), encoding="utf-8")
    res.files["report"] = str(report)
    (out / "results.json").write_text(json.dumps(res.as_json(), indent=2) + "\n")
    rep.phase("done")
    return res


def render_report(r: DemoResult, cfg: Config, record_s: float, deploy_s: float,
                  minutes: float) -> str:
    cal = r.calibration
    slots = cal.get("slots", {})
    levels = ", ".join(f"slot {s} ({v['muscle']}) {v['rest_v'] * 1e6:.1f} µV / "
                       f"{v['mvc_v'] * 1e3:.3f} mV" for s, v in slots.items())
    lines = [
        "# bento-lfd demo report", "",
        "The EMG was calibrated first, as a clinician would: the timed procedure of "
        f"`bento-lfd calibrate emg --timed` ({cal.get('hold_s', 0):g} s holds, cues "
        f"{cal.get('prepare_s', 0):g} s ahead) ran through the real Trigno driver against the "
        "simulator, the simulated person following its printed cues (rest, then a maximal "
        f"contraction of biceps and triceps), and both phases used the file it wrote, "
        f"`{Path(cal.get('file', 'emg-calibration.json')).name}` (rest / MVC: {levels}).", "",
        f"Phase I recorded {record_s:g} s of the virtual person's bicep curls "
        f"({r.demonstration_rows} demonstration rows at {cfg.daemon.tick_s * 1e3:g} ms); "
        f"Phase II trained {minutes:g} min of experience in {r.times.train_s:.1f} s; "
        f"Phase III deployed the learned policy for {deploy_s:g} s on a fresh performance "
        f"({r.deploy_rows} rows).", "",
        "Mean absolute joint-angle error, radians:", "",
        "| joint | training, first 2-min window | training, last 2-min window | "
        "deployed learned policy | reactive baseline |",
        "|---|---|---|---|---|",
    ]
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
