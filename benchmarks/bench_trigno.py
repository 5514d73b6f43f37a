"""Trigno ingest: CPU cost of 16 channels at 2 kHz into the EMG pipeline, and the stream soak.

    python benchmarks/bench_trigno.py [--cpu-seconds 30] [--minutes 10] [--time-scale 1]

The simulated base station runs in a subprocess (``python -m drivers.sim.trigno.server``),
so this process's CPU time is the client's alone: sockets, reassembly, sample clock, the
wrist-roll filter on the AUX stream and :class:`policy.emg.EmgPipeline` on every sample.

1. CPU: ``time.process_time()`` over ``--cpu-seconds`` of real-time streaming divided by the
   wall time (target: < 2 % of one core), for the EMG port alone and for the daemon's
   configuration (EMG + AUX ports and the wrist-roll filter). For scale it also prints what
   an event loop that only wakes once per 13.5 ms frame costs on the machine (the floor of
   any frame-driven client) and the same work without sockets per second of data. The
   simulator writes frames in random pieces (the stress case); the client coalesces them
   with ``SO_RCVLOWAT``.
2. Soak: ``--minutes`` of stream (real time by default; ``--time-scale`` speeds the simulator
   up) with one slot carrying the sample index: every sample must arrive once, in order and
   in its own column (no lost or shifted sample), and ``first_index`` must agree.
"""

from __future__ import annotations

import argparse
import asyncio
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from benchmarks._machine import describe  # noqa: E402
from daemon.config import EmgConfig  # noqa: E402
from drivers.trigno.data import SampleAssembler  # noqa: E402
from drivers.trigno.driver import TrignoEmg  # noqa: E402
from policy.emg import EmgNormalisation, EmgPipeline, warm_up  # noqa: E402
from policy.roll import estimator_for  # noqa: E402

COUNTER = 16


def start_simulator(time_scale: float, seed: int) -> tuple[subprocess.Popen[str], dict[str, int]]:
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    proc = subprocess.Popen(
        [sys.executable, "-m", "drivers.sim.trigno.server", "--seed", str(seed),
         "--counter-slot", str(COUNTER), "--time-scale", str(time_scale)],
        cwd=ROOT, env=env, stdout=subprocess.PIPE, text=True)
    assert proc.stdout is not None
    words = proc.stdout.readline().split()
    ports = {k: int(words[words.index(k) + 1]) for k in ("command", "emg", "aux")}
    return proc, ports


def stop_simulator(proc: subprocess.Popen[str]) -> None:
    proc.terminate()
    try:
        proc.wait(timeout=5)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait()


def pipeline() -> EmgPipeline:
    e = EmgConfig()  # the simulated person's levels: emg.rest / emg.mvc
    return EmgPipeline(16, [0, 1], [2, 3], EmgNormalisation.uniform(16, e.rest, e.mvc))


def driver(ports: dict[str, int], roll: bool = True) -> TrignoEmg:
    if not roll:  # the EMG port alone: the AUX port is not even opened
        return TrignoEmg("127.0.0.1", ports["command"], ports["emg"], ports["aux"])
    return TrignoEmg("127.0.0.1", ports["command"], ports["emg"], ports["aux"], wrist_imu=5,
                     roll_factory=estimator_for)


async def measure_cpu(ports: dict[str, int], seconds: float,
                      roll: bool = True) -> dict[str, float]:
    drv = driver(ports, roll)
    pipe = pipeline()
    await drv.connect()
    try:
        for _ in range(20):  # settle: first frames, allocations
            pipe.process((await drv.read()).emg)
        samples = 0
        w0, c0 = time.perf_counter(), time.process_time()
        while time.perf_counter() - w0 < seconds:
            b = await drv.read()
            pipe.process(b.emg)
            samples += b.emg.shape[0]
        wall, cpu = time.perf_counter() - w0, time.process_time() - c0
    finally:
        await drv.close()
    return {"wall_s": wall, "cpu_s": cpu, "samples": samples, "rate_hz": samples / wall}


def loop_factory(name: str):
    """(factory, label) of the event loop: "daemon" is what `bento-lfd run` uses by default
    (uvloop when installed, see daemon.event_loop)."""
    if name in ("daemon", "uvloop"):
        try:
            import uvloop

            return uvloop.new_event_loop, f"uvloop {uvloop.__version__}"
        except ImportError:
            if name == "uvloop":
                raise
    return None, "standard asyncio loop"


async def measure_idle(seconds: float) -> float:
    """CPU share of a loop that does nothing but wake every frame interval (the floor)."""
    c0, w0 = time.process_time(), time.perf_counter()
    deadline = w0
    while time.perf_counter() - w0 < seconds:
        deadline += 0.0135
        await asyncio.sleep(max(deadline - time.perf_counter(), 0.0))
    return 100.0 * (time.process_time() - c0) / (time.perf_counter() - w0)


def measure_offline(seconds_of_data: float = 60.0) -> float:
    """CPU seconds per second of data for reassembly + pipeline alone (no sockets)."""
    rng = np.random.default_rng(0)
    frame = rng.normal(0, 0.1, (27, 16)).astype("<f4").tobytes()
    frames = round(seconds_of_data / 0.0135)
    asm = SampleAssembler(16)
    pipe = pipeline()
    c0 = time.process_time()
    for _ in range(frames):
        pipe.process(asm.feed(frame))
    return (time.process_time() - c0) / seconds_of_data


async def soak(ports: dict[str, int], minutes: float, time_scale: float) -> dict[str, float]:
    drv = driver(ports)
    pipe = pipeline()
    await drv.connect()
    want = round(minutes * 60 * 2000)
    n = lost = shifted = 0
    prev_counter = prev_index = None
    offset = None
    w0 = time.perf_counter()
    next_report = w0 + 60
    try:
        while n < want:
            b = await drv.read()
            pipe.process(b.emg)
            c = b.emg[:, COUNTER - 1].astype(np.int64)
            idx = b.first_index + np.arange(c.size)
            if offset is None:
                offset = int(c[0] - idx[0])
            if prev_counter is not None:
                lost += int(c[0] != prev_counter + 1) + int(idx[0] != prev_index + 1)
            lost += int(np.count_nonzero(np.diff(c) != 1))
            shifted += int(np.count_nonzero(c - idx != offset))
            prev_counter, prev_index = int(c[-1]), int(idx[-1])
            n += c.size
            if time.perf_counter() > next_report:
                next_report += 60
                print(f"  ... {n / 2000 / 60:.1f} min of stream, {lost} gaps, "
                      f"{shifted} shifted", flush=True)
    finally:
        await drv.close()
    return {"samples": n, "gaps": lost, "shifted": shifted, "wall_s": time.perf_counter() - w0,
            "stream_min": n / 2000 / 60, "connects": drv.connects}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cpu-seconds", type=float, default=30.0)
    ap.add_argument("--minutes", type=float, default=10.0, help="soak length (stream time)")
    ap.add_argument("--time-scale", type=float, default=1.0, help="soak speed-up")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--loop", choices=("daemon", "uvloop", "asyncio"), default="daemon",
                    help="event loop: as the daemon runs (uvloop when installed), or forced")
    ap.add_argument("--compare-loops", action="store_true",
                    help="measure the CPU share on both event loops")
    ap.add_argument("--skip-cpu", action="store_true")
    ap.add_argument("--skip-soak", action="store_true")
    args = ap.parse_args()

    print(describe())
    warm_up()
    ok = True
    loop = loop_factory(args.loop)
    if not args.skip_cpu:
        loops = [args.loop] if not args.compare_loops else ["uvloop", "asyncio"]
        for name in loops:
            for roll, what in ((False, "EMG port -> pipeline"),
                               (True, "EMG + AUX ports, wrist roll -> pipeline (as the "
                                      "daemon runs it)")):
                proc, ports = start_simulator(1.0, args.seed)
                try:
                    with asyncio.Runner(loop_factory=loop_factory(name)[0]) as runner:
                        r = runner.run(measure_cpu(ports, args.cpu_seconds, roll))
                finally:
                    stop_simulator(proc)
                share = 100.0 * r["cpu_s"] / r["wall_s"]
                if name == args.loop and roll:
                    ok &= share < 2.0
                print(f"CPU ({loop_factory(name)[1]}), {what}: 16 channels at "
                      f"{r['rate_hz']:.0f} Hz over {r['wall_s']:.1f} s: {r['cpu_s']:.3f} CPU s "
                      f"= {share:.2f} % of one core (target < 2 %: "
                      f"{'PASS' if share < 2.0 else 'FAIL'})")
        proc, ports = start_simulator(1.0, args.seed)
        try:
            with asyncio.Runner(loop_factory=loop[0]) as runner:
                idle = runner.run(measure_idle(args.cpu_seconds / 2))
        finally:
            stop_simulator(proc)
        print(f"  for scale: an event loop that only wakes every 13.5 ms costs "
              f"{idle:.2f} % here; reassembly + pipeline without sockets cost "
              f"{100.0 * measure_offline():.3f} % per second of data")
    if not args.skip_soak:
        proc, ports = start_simulator(args.time_scale, args.seed)
        try:
            with asyncio.Runner(loop_factory=loop[0]) as runner:
                s = runner.run(soak(ports, args.minutes, args.time_scale))
        finally:
            stop_simulator(proc)
        clean = s["gaps"] == 0 and s["shifted"] == 0
        ok &= clean
        print(f"soak: {s['stream_min']:.2f} min of stream ({s['samples']:.0f} samples, "
              f"{args.time_scale:g}x real time, {s['wall_s']:.0f} s wall): {s['gaps']:.0f} "
              f"gaps, {s['shifted']:.0f} shifted samples, {s['connects']:.0f} connection(s): "
              f"{'PASS' if clean else 'FAIL'}")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
