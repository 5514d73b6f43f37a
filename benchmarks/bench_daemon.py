"""The daemon soak: `bento-lfd run` on simulated devices for 10 minutes (default), learning
online with the 3 learners, on uvloop.

    python benchmarks/bench_daemon.py [--minutes 10] [--mode learn] [--loop uvloop|asyncio]

Prints tick lateness p50/p99/max, early ticks, overruns and skipped ticks, the controller's
own compute per tick, the latency from EMG sample to servo command, and how long shutdown
took after the stop request. Targets (issue 3): lateness p99 <= 1 ms and max <= 5 ms, no early
tick, zero overruns, the tick's own compute <= 1 ms for the 3 learners.
"""

from __future__ import annotations

import argparse
import asyncio
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchmarks._machine import describe
from daemon.config import from_mapping
from daemon.controller import Mode
from daemon.runtime import Daemon, Devices, RunOptions
from daemon.synthetic import person_for
from drivers.fake import fakes_from_config


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--minutes", type=float, default=10.0)
    ap.add_argument("--mode", default="learn", choices=["record", "learn", "deploy"])
    ap.add_argument("--loop", default="uvloop", choices=["uvloop", "asyncio"])
    ap.add_argument("--record", action="store_true", help="also record every stream")
    args = ap.parse_args()
    print(describe())
    with tempfile.TemporaryDirectory() as tmp:
        cfg = from_mapping({"daemon": {"state_dir": tmp, "event_loop": args.loop}})
        arm, emg, glove = fakes_from_config(cfg, person_for(cfg, 0))
        opts = RunOptions(mode=Mode(args.mode), duration_s=args.minutes * 60,
                          record_dir=Path(tmp) / "rec" if args.record else None,
                          weights=Path(tmp) / "w.npz")
        daemon = Daemon(cfg, Devices(arm, emg, glove), opts)
        stop_at: list[float] = []

        async def run() -> object:
            task = asyncio.create_task(daemon.run())
            await asyncio.sleep(args.minutes * 60 - 0.5)
            stop_at.append(time.monotonic())
            daemon.request_stop()
            return await task

        factory = None
        if args.loop == "uvloop":
            import uvloop

            factory = uvloop.new_event_loop
        with asyncio.Runner(loop_factory=factory) as runner:
            summary = runner.run(run()).as_dict()
        shutdown_s = time.monotonic() - stop_at[0]
    lat, comp = summary["lateness_ms"], summary["control_ms"]
    e2c = summary["emg_to_command_ms"]
    print(f"run: {args.minutes:g} min, mode {args.mode}, loop {args.loop}, "
          f"{summary['ticks']} ticks of {cfg.daemon.tick_s * 1e3:g} ms")
    print(f"tick lateness    : p50 {lat['p50']:.3f} ms, p99 {lat['p99']:.3f} ms, "
          f"max {lat['max']:.3f} ms; early {summary['early']}; overruns {summary['overruns']}; "
          f"skipped {summary['skipped']}")
    print(f"controller compute: p50 {comp['p50_ms']:.3f} ms, p99 {comp['p99_ms']:.3f} ms, "
          f"max {comp['max_ms']:.3f} ms per tick (3 learners, tile coding, gate)")
    print(f"EMG sample -> servo command: p50 {e2c['p50_ms']:.2f} ms, p99 {e2c['p99_ms']:.2f} ms,"
          f" max {e2c['max_ms']:.2f} ms")
    print(f"shutdown after the stop request: {shutdown_s * 1e3:.0f} ms; "
          f"learning updates {summary['learning_updates']}; faults {len(summary['faults'])}")
    ok = (lat["p99"] <= 1.0 and lat["max"] <= 5.0 and summary["early"] == 0
          and summary["overruns"] == 0 and comp["p99_ms"] <= 1.0)
    print(f"targets (p99 <= 1 ms, max <= 5 ms, no early tick, no overrun, compute <= 1 ms): "
          f"{'met' if ok else 'NOT met'}")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
