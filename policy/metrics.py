"""Trajectory metrics for comparing learned policies (`bento-lfd compare`): how far behind
the target a joint runs (time lag), how smooth it moves (jerk), and mean ± sd over seeds.

Pure numpy, no I/O. Every function takes 1-D arrays sampled every `dt` seconds.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

MIN_OVERLAP = 8  # samples a lag's correlation must rest on, or the lag is not tried


def _series(x: np.ndarray | Sequence[float], name: str) -> np.ndarray:
    a = np.asarray(x, dtype=np.float64)
    if a.ndim != 1:
        raise ValueError(f"{name}: expected a 1-D series, got shape {a.shape}")
    if not np.all(np.isfinite(a)):
        raise ValueError(f"{name}: holds a value that is not finite")
    return a


def _check_dt(dt: float) -> None:
    if not (math.isfinite(dt) and dt > 0):
        raise ValueError(f"dt must be > 0 s, got {dt}")


def lag_correlation(target: np.ndarray | Sequence[float],
                    trajectory: np.ndarray | Sequence[float], dt: float,
                    max_lag_s: float = 2.0) -> tuple[float, float]:
    """(lag s, correlation): the delay at which `trajectory` best matches `target`, and the
    Pearson correlation of the two at that delay. See :func:`time_lag`; (nan, nan) when no
    lag can be measured (either series is constant over every overlap)."""
    tgt = _series(target, "target")
    traj = _series(trajectory, "trajectory")
    _check_dt(dt)
    if len(tgt) != len(traj):
        raise ValueError(f"target has {len(tgt)} samples, trajectory {len(traj)}")
    if not (math.isfinite(max_lag_s) and max_lag_s >= 0):
        raise ValueError(f"max_lag_s must be >= 0 s, got {max_lag_s}")
    n = len(tgt)
    max_lag = min(math.floor(max_lag_s / dt + 1e-9), n - MIN_OVERLAP)
    best_lag, best_r = None, -math.inf
    # Smallest |lag| first, so that a tie keeps the shorter delay.
    for lag in sorted(range(-max_lag, max_lag + 1), key=lambda k: (abs(k), k < 0)):
        # trajectory[t] against target[t - lag]: a positive lag means the joint runs behind.
        a = tgt[:n - lag] if lag >= 0 else tgt[-lag:]
        b = traj[lag:] if lag >= 0 else traj[:n + lag]
        a = a - a.mean()
        b = b - b.mean()
        den = math.sqrt(float(a @ a) * float(b @ b))
        if den <= 1e-12 * len(a):  # a constant stretch has no timing to match
            continue
        r = float(a @ b) / den
        if r > best_r:
            best_lag, best_r = lag, r
    if best_lag is None:
        return math.nan, math.nan
    return best_lag * dt, best_r


def time_lag(target: np.ndarray | Sequence[float], trajectory: np.ndarray | Sequence[float],
             dt: float, max_lag_s: float = 2.0) -> float:
    """The lag in seconds (-max_lag_s..max_lag_s, a multiple of dt) by which `trajectory`
    follows `target`: the shift that maximises the Pearson correlation of the mean-removed
    signals over their overlap, trajectory[t] against target[t - lag]; nan when it cannot be
    measured. Positive: the joint runs behind the target; negative: it anticipates it (a
    learner sees the EMG, which leads the movement, so it can), which a search over 0..max
    would report as 0. Of equally good lags the shortest wins.

    Why correlation rather than the shift that minimises mean |error|: a learned policy often
    sits off the target by a steady offset or moves with a smaller amplitude (it stops short
    of a turning point), and the |error| criterion then trades timing against those, finding
    a lag that is not the delay. Correlation of mean-removed signals ignores offset and scale,
    so it measures timing alone; the correlation at the lag (:func:`lag_correlation`) says how
    well the shapes agree, and a low one means the lag means little (as for noise).
    """
    return lag_correlation(target, trajectory, dt, max_lag_s)[0]


def jerk(trajectory: np.ndarray | Sequence[float], dt: float) -> float:
    """RMS jerk (rad/s³): the root mean square of the third difference over dt³, the third
    derivative of a trajectory sampled every dt (exact for a cubic)."""
    x = _series(trajectory, "trajectory")
    _check_dt(dt)
    if len(x) < 4:
        raise ValueError(f"jerk needs at least 4 samples, got {len(x)}")
    d3 = np.diff(x, n=3) / dt**3
    return float(np.sqrt(np.mean(d3 * d3)))


def mean_absolute_error(target: np.ndarray | Sequence[float],
                        trajectory: np.ndarray | Sequence[float]) -> float:
    tgt = _series(target, "target")
    traj = _series(trajectory, "trajectory")
    if len(tgt) != len(traj) or len(tgt) == 0:
        raise ValueError(f"target has {len(tgt)} samples, trajectory {len(traj)}")
    return float(np.mean(np.abs(tgt - traj)))


def mean_sd(values: np.ndarray | Sequence[float]) -> tuple[float, float]:
    """Mean and sample standard deviation (ddof 1; 0.0 for one value) of the finite values;
    (nan, nan) when there are none (a lag that could not be measured is left out)."""
    a = np.asarray(values, dtype=np.float64).ravel()
    a = a[np.isfinite(a)]
    if len(a) == 0:
        return math.nan, math.nan
    return float(a.mean()), float(a.std(ddof=1)) if len(a) > 1 else 0.0
