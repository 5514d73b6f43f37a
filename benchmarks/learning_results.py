"""The learning numbers quoted in the README: train on a generated 5-minute demonstration for
45 minutes of experience, evaluate on a different generated 2-minute demonstration, over
several independent runs (training seeds).

    python benchmarks/learning_results.py [--runs 5]
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchmarks._machine import describe
from daemon.app.synthetic import generate_demonstration
from daemon.config import Config
from daemon.core.learners import setup_from_config
from policy.evaluation import evaluate
from policy.training import Replay, train, warm_up


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=5)
    ap.add_argument("--demo-seed", type=int, default=11)
    ap.add_argument("--test-seed", type=int, default=12)
    args = ap.parse_args()
    print(describe())
    cfg = Config()
    setup = setup_from_config(cfg)
    demo = generate_demonstration(cfg, 300.0, seed=args.demo_seed)
    held_out = generate_demonstration(cfg, 120.0, seed=args.test_seed)
    warm_up()
    rows = {j: [] for j in setup.joints}
    for run in range(args.runs):
        bank = setup.new_bank()
        rp = Replay(demo, setup.joints, setup.space, setup.coder, setup.params, bank,
                    setup.tick_s, setup.hold_s, setup.bounds, seed=run)
        res = train(rp, 45.0, cfg.training.window_s)
        ev = evaluate(held_out, setup.joints, bank, setup.coder, setup.params, setup.space,
                      setup.bounds, setup.tick_s, setup.hold_s, seed=run).summary()
        for k, j in enumerate(setup.joints):
            full = res.curve[:-1, k, 0]  # full two-minute windows only
            rows[j].append((full[0], full[-1], ev[j].acrl_mae, ev[j].acrl_greedy_mae,
                            ev[j].reactive_mae))
    print(f"\n{args.runs} runs; training demonstration seed {args.demo_seed} (5 min), "
          f"held-out seed {args.test_seed} (2 min); median [min, max] over runs, rad\n")
    print("| joint | first 2-min window | last 2-min window | held-out ACRL (sampled) | "
          "held-out ACRL (greedy) | held-out reactive baseline |")
    print("|---|---|---|---|---|---|")
    for j, vals in rows.items():
        a = np.array(vals)
        cells = [f"{np.median(a[:, c]):.3f} [{a[:, c].min():.3f}, {a[:, c].max():.3f}]"
                 for c in range(a.shape[1])]
        print(f"| {j} | " + " | ".join(cells) + " |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
