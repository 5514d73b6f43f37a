"""Teaching in minutes: `learn` mode for 3 minutes on the wire-level simulators, from empty
weights, against the virtual person's movement; then the policy it ended with against what
`train` reaches offline on the same 3-minute demonstration.

    python benchmarks/bench_learn_session.py [--minutes 3] [--realtime-priority N]

`bento-lfd simulate all` runs in its own process (the Dynamixel bus on a pty, the Trigno SDK on
loopback TCP, the CyberGlove on a pty); the daemon runs here through its real drivers, in learn
mode with the default background replay learner (teleoperating the wrist and hand meanwhile),
recording every stream. Every 15 s the benchmark asks the status socket what the operator would
see (policy version, replayed experience, error on the last 2 minutes). At the end the daemon
saves the policy in use (shutdown does); the recording's demonstration is then trained offline
exactly as `bento-lfd train` does (training.minutes, 45 by default, seed 0), and both policies
are evaluated greedily on that demonstration.

Targets (issue 14): the learn-mode policy's greedy error within 1.2x of the offline one per
joint; tick lateness p99 <= 1 ms, max <= 5 ms, 0 overruns while the learner runs.
"""

from __future__ import annotations

import argparse
import asyncio
import math
import os
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchmarks._machine import describe
from benchmarks.bench_daemon import start_wire
from daemon.app.status_client import query
from daemon.config import Config, from_mapping
from daemon.core import learners
from daemon.core.controller import Mode
from daemon.core.runtime import Daemon
from daemon.core.startup import RunOptions
from daemon.devices.registry import build_devices
from daemon.recording.export import demonstration_checks, demonstration_from_recording
from daemon.recording.reader import read_session
from policy.evaluation import evaluate
from policy.training import Replay, train, warm_up

RATIO = 1.2


async def _session(cfg: Config, tmp: Path, seconds: float) -> tuple[dict[str, Any], list[str]]:
    """The daemon in learn mode for `seconds`; its run summary and the status lines seen."""
    opts = RunOptions(mode=Mode.LEARN, duration_s=None, record_dir=tmp / "rec",
                      weights=tmp / "learned.npz")
    daemon = Daemon(cfg, build_devices(cfg), opts)
    task = asyncio.create_task(daemon.run())
    lines = []
    t0 = time.monotonic()
    while (left := seconds - (time.monotonic() - t0)) > 0:
        await asyncio.sleep(min(15.0, left))
        try:
            st = await query(daemon.status_path, {"cmd": "status"}, timeout=5.0)
        except Exception as exc:  # the report says so; the run goes on
            lines.append(f"status unavailable: {exc}")
            continue
        r = st["learning"]["replay"]
        errs = {j: v["error"] for j, v in r["joints"].items()}
        shown = " / ".join("-" if e is None else f"{e:.3f}" for e in errs.values())
        lines.append(f"| {time.monotonic() - t0:5.0f} | {r['state']} | {r.get('version')} | "
                     f"{r['demo_s']:.0f} | {r['experience_min']:.0f} | {shown} |")
    daemon.request_stop()
    summary = (await task).as_dict()
    return summary, lines


def _late_ticks(tmp: Path, n: int = 5) -> list[str]:
    """The latest ticks, with the session time and the events within 1 s before them."""
    session = read_session(tmp / "rec")
    ticks = session.streams["tick"]
    lateness = np.nan_to_num(ticks["lateness_s"], nan=-1.0)  # the final stop is no tick
    worst = np.argsort(lateness)[::-1][:n]
    events = [(e.get("t", math.nan), e.get("kind")) for e in session.events]
    out = []
    for i in worst:
        t = float(ticks["t_sched"][i])
        near = sorted({k for te, k in events if t - 1.0 <= te <= t})
        out.append(f"  tick {int(ticks['index'][i])} at {t:.2f} s: "
                   f"{ticks['lateness_s'][i] * 1e3:.2f} ms late"
                   + (f" (events in the second before: {', '.join(near)})" if near else ""))
    return out


def _offline(cfg: Config, tmp: Path) -> tuple[dict[str, float], dict[str, float], float, Any]:
    """Greedy MAE per joint of the learn-mode policy and of offline training, on the
    recording's demonstration; and the offline training's real-time factor."""
    setup = learners.setup_from_config(cfg)
    limits, bounds = demonstration_checks(cfg, list(setup.joints))
    demo, report = demonstration_from_recording(
        tmp / "rec", setup.joints, tick_s=setup.tick_s, limits=limits, velocity_bounds=bounds,
        min_episode_s=cfg.training.min_episode_s)
    warm_up()
    offline = setup.new_bank()
    rp = Replay(demo, setup.joints, setup.space, setup.coder, setup.params, offline,
                setup.tick_s, setup.hold_s, setup.bounds, seed=cfg.training.seed)
    result = train(rp, cfg.training.minutes, cfg.training.window_s)
    learned, _ = learners.load(tmp / "learned.npz", setup)
    out = []
    for bank in (learned, offline):
        ev = evaluate(demo, setup.joints, bank, setup.coder, setup.params, setup.space,
                      setup.bounds, setup.tick_s, setup.hold_s).summary()
        out.append({j: e.acrl_greedy_mae for j, e in ev.items()})
    return out[0], out[1], result.realtime_factor, report


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--minutes", type=float, default=3.0)
    ap.add_argument("--realtime-priority", type=int, default=0, metavar="N",
                    help="SCHED_FIFO priority 1-99 with memory locked (0: normal scheduler)")
    args = ap.parse_args()
    print(describe())
    print(f"load average at the start: {os.getloadavg()[0]:.2f}")
    with tempfile.TemporaryDirectory() as tmp_name:
        tmp = Path(tmp_name)
        base = from_mapping({"daemon": {"state_dir": str(tmp),
                                        "realtime_priority": args.realtime_priority,
                                        "lock_memory": args.realtime_priority > 0}})
        proc, cfg = start_wire(tmp, base)
        try:
            import uvloop

            with asyncio.Runner(loop_factory=uvloop.new_event_loop) as runner:
                summary, lines = runner.run(_session(cfg, tmp, args.minutes * 60))
        finally:
            proc.terminate()
            proc.wait(10)
        session_mae, offline_mae, rtf, report = _offline(cfg, tmp)
        late = _late_ticks(tmp)
    print("\nthe latest ticks:\n" + "\n".join(late))
    return _print(args, cfg, summary, lines, session_mae, offline_mae, rtf, report)


def _print(args: argparse.Namespace, cfg: Config, summary: dict[str, Any], lines: list[str],
           session_mae: dict[str, float], offline_mae: dict[str, float], rtf: float,
           report: Any) -> int:
    sched = (f"SCHED_FIFO {args.realtime_priority}" if args.realtime_priority else "normal")
    print(f"\nlearn mode for {args.minutes:g} min on the wire-level simulators, scheduler "
          f"{sched}; learner cpu_share {cfg.learning.cpu_share:g}, nice {cfg.learning.nice}")
    print("\n| s | learner | version | demonstration s | replayed min | error last 2 min "
          "(wrist_flex / wrist_rot / hand, rad) |\n|---|---|---|---|---|---|")
    print("\n".join(lines))
    print(f"\nrecording's demonstration: {report}")
    print(f"offline train: {cfg.training.minutes:g} min of experience, {rtf:,.0f}x real time")
    print("\n| joint | learn-mode policy, greedy MAE | offline train, greedy MAE | ratio |\n"
          "|---|---|---|---|")
    worst = 0.0
    for j, e in session_mae.items():
        ratio = e / offline_mae[j]
        worst = max(worst, ratio)
        print(f"| {j} | {e:.4f} | {offline_mae[j]:.4f} | {ratio:.2f} |")
    lat = summary["lateness_ms"]
    print(f"\ntick lateness: p50 {lat['p50']:.3f} ms, p99 {lat['p99']:.3f} ms, max "
          f"{lat['max']:.3f} ms; overruns {summary['overruns']}; skipped {summary['skipped']}; "
          f"{summary['ticks']} ticks")
    e2c = summary["emg_to_command_ms"]
    print(f"EMG sample -> servo command: p50 {e2c['p50_ms']:.2f} ms, p99 {e2c['p99_ms']:.2f} ms")
    print(f"faults {len(summary['faults'])}; errors {summary['errors']}; weights saved "
          f"{summary['weights_saved']}")
    ok_err = worst <= RATIO
    ok_tick = lat["p99"] <= 1.0 and lat["max"] <= 5.0 and summary["overruns"] == 0
    print(f"targets: error within {RATIO}x of offline: {'met' if ok_err else 'NOT met'} "
          f"(worst {worst:.2f}); tick p99 <= 1 ms, max <= 5 ms, 0 overruns: "
          f"{'met' if ok_tick else 'NOT met'}")
    return 0 if ok_err and ok_tick else 1


if __name__ == "__main__":
    sys.exit(main())
