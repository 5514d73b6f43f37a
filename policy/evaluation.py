"""Evaluation of learned policies on a held-out demonstration (paper §IV, Figs. 4 and 5).

The learners' weights are frozen; each learned joint is simulated exactly as in training,
from the demonstration's first target. Three controllers are compared per joint: the learned
policy with sampled actions (as deployed with exploration), the learned policy's mean action
(greedy), and the reactive teleoperation baseline, which sees the target. The policy is read in
the update form of `params` (the normalised form bounds sigma by `sigma_max`, which changes the
sampled controller only).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np

from policy.acrl import AcrlParams, LearnerBank
from policy.demonstration import Demonstration
from policy.tiles import TileCoder
from policy.training import Replay, StateSpace, reactive_replay, window_stats


@dataclass
class JointEvaluation:
    acrl_mae: float
    acrl_greedy_mae: float
    reactive_mae: float


@dataclass
class Evaluation:
    joints: tuple[str, ...]
    t: np.ndarray                         # (T,) time of each row after its tick [s]
    targets: np.ndarray                   # (T, J) target at that time [rad]
    sampled: np.ndarray                   # (T, J) joint angle under the sampled policy [rad]
    greedy: np.ndarray                    # (T, J) under the greedy policy [rad]
    reactive: np.ndarray                  # (T, J) under the reactive baseline [rad]
    windows: np.ndarray                   # (W, J, 3, 4): controller x (mean, q1, median, q3)
    window_s: float

    def summary(self) -> dict[str, JointEvaluation]:
        out = {}
        for k, j in enumerate(self.joints):
            err = np.abs(self.targets[:, k:k + 1] - np.stack(
                [self.sampled[:, k], self.greedy[:, k], self.reactive[:, k]], axis=1))
            m = err.mean(axis=0)
            out[j] = JointEvaluation(float(m[0]), float(m[1]), float(m[2]))
        return out

    def as_json(self) -> dict[str, dict[str, float]]:
        return {j: {"acrl_mae": e.acrl_mae, "acrl_greedy_mae": e.acrl_greedy_mae,
                    "reactive_mae": e.reactive_mae} for j, e in self.summary().items()}


def evaluate(demo: Demonstration, joints: Sequence[str], bank: LearnerBank, coder: TileCoder,
             params: AcrlParams, space: StateSpace, bounds: Mapping[str, float], tick_s: float,
             hold_s: float, window_s: float = 120.0, seed: int = 0) -> Evaluation:
    """Replay `demo` once per controller with frozen weights; nothing is learned.

    The replay covers the rows after the first (len(demo) - 1 ticks) and never wraps."""
    n = len(demo.t) - 1
    if n < 1:
        raise ValueError("an evaluation needs a demonstration of at least two rows")
    runs = []
    for greedy in (False, True):
        rp = Replay(demo, joints, space, coder, params, bank, tick_s, hold_s, bounds, seed=seed)
        rp.reset(greedy=greedy)
        runs.append(rp.run(n, learn=False, greedy=greedy))
    full = reactive_replay(demo, joints, space.joints, bounds, tick_s)
    reactive = type(full)(full.errors[:n], full.positions[:n])
    rows = np.arange(1, n + 1)
    targets = np.stack([np.asarray(demo.targets[j])[rows] for j in joints], axis=1)
    t = demo.t[rows]
    window = max(1, round(window_s / tick_s))
    stats = [window_stats(r.errors, window) for r in (runs[0], runs[1], reactive)]
    windows = np.stack(stats, axis=2)
    return Evaluation(tuple(joints), t, targets, runs[0].positions, runs[1].positions,
                      reactive.positions, windows, window_s)
