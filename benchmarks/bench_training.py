"""Phase II training throughput: the compiled 3-joint learner beside a straightforward
per-joint numpy implementation of Algorithm 1, measured in the same run.

    python benchmarks/bench_training.py [--minutes 45] [--repeats 3]

Prints seconds of experience per wall second (real-time factor) for both and their ratio.
Targets (issue 2): compiled >= 2,500x real time; >= 30x faster than the numpy reference.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchmarks._machine import describe
from daemon.app.synthetic import generate_demonstration
from daemon.config import Config
from daemon.core.learners import setup_from_config
from policy.acrl_reference import reference_replay
from policy.training import Replay, warm_up


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--minutes", type=float, default=45.0)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--reference-ticks", type=int, default=1500)
    args = ap.parse_args()

    print(describe())
    cfg = Config()
    setup = setup_from_config(cfg)
    demo = generate_demonstration(cfg, 300.0, seed=1)
    warm_up()
    ticks = round(args.minutes * 60 / setup.tick_s)

    best = float("inf")
    for rep in range(args.repeats):
        replay = Replay(demo, setup.joints, setup.space, setup.coder, setup.params,
                        setup.new_bank(), setup.tick_s, setup.hold_s, setup.bounds, seed=rep)
        t0 = time.perf_counter()
        replay.run(ticks, learn=True)
        best = min(best, time.perf_counter() - t0)
    compiled_rtf = ticks * setup.tick_s / best

    fixed = setup.space.fixed_inputs(demo.emg_diff, demo.elbow, demo.elbow_vel)
    n_ref = args.reference_ticks
    best_ref = float("inf")
    for rep in range(max(1, args.repeats - 1)):
        t0 = time.perf_counter()
        reference_replay(fixed, demo.targets, setup.joints, setup.space.joints, setup.bounds,
                         setup.coder, setup.params, setup.tick_s, setup.hold_s, n_ref, rep)
        best_ref = min(best_ref, time.perf_counter() - t0)
    reference_rtf = n_ref * setup.tick_s / best_ref

    j = len(setup.joints)
    print(f"workload: {j} learners x {setup.coder.n_active} active features, memory "
          f"{setup.coder.memory}, tick {setup.tick_s * 1e3:g} ms, hold {setup.hold_s * 1e3:g} ms")
    print(f"compiled kernel : {args.minutes:g} min of experience ({ticks} ticks) in {best:.3f} s "
          f"(best of {args.repeats}) = {best / ticks * 1e6:.2f} us/tick = "
          f"{compiled_rtf:,.0f}x real time")
    print(f"numpy reference : {n_ref} ticks in {best_ref:.3f} s = "
          f"{best_ref / n_ref * 1e6:.1f} us/tick = {reference_rtf:,.0f}x real time")
    ratio = compiled_rtf / reference_rtf
    print(f"ratio           : compiled is {ratio:.1f}x faster than the numpy reference")
    ok = compiled_rtf >= 2500 and ratio >= 30
    print(f"targets (>= 2,500x real time, >= 30x the reference): {'met' if ok else 'NOT met'}")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
