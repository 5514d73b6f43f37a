"""EMG signal processing for proportional elbow control (paper §III).

Raw surface EMG (volts, one column per sensor) is rectified and smoothed per sample with the
exponential average ``s̄ ← (1−τ)s̄ + τ|s|`` (τ = 0.037), normalised per channel so that the
calibrated rest level maps to 0 and the maximum-voluntary-contraction (MVC) level maps to 1
(clipped to [0, 1]), averaged over the sensors on each muscle, and differenced into
``s̄1 = s̄BI − s̄TRI`` in [−1, 1]. :func:`elbow_velocity` maps ``s̄1`` to an elbow velocity.

The recursion runs per sample at the EMG rate (~2 kHz), so it lives in numba kernels; the
Python wrappers only validate and dispatch. Non-finite samples (NaN, ±inf) are treated as a
rectified value of 0 so that one corrupt sample can never poison the smoothing state.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numba import njit

__all__ = [
    "DEFAULT_TAU",
    "EmgNormalisation",
    "EmgPipeline",
    "elbow_velocity",
    "smooth_rectified",
    "warm_up",
]

DEFAULT_TAU = 0.037


# ---------------------------------------------------------------------------------------------
# numba kernels


@njit(cache=True)
def _smooth_kernel(block, state, tau, out):  # pragma: no cover - compiled
    """Smooth |block| into ``out`` sample by sample; update ``state``; return non-finite count."""
    n, c = block.shape
    keep = 1.0 - tau
    bad = 0
    for i in range(n):
        for k in range(c):
            x = block[i, k]
            if math.isfinite(x):
                a = abs(x)
            else:
                a = 0.0
                bad += 1
            s = keep * state[k] + tau * a
            state[k] = s
            out[i, k] = s
    return bad


@njit(cache=True)
def _level(s, rest, inv_span):  # pragma: no cover - compiled
    v = (s - rest) * inv_span
    if v < 0.0:
        return 0.0
    if v > 1.0:
        return 1.0
    return v


@njit(cache=True)
def _pipeline_kernel(
    block, state, tau, rest, inv_span, biceps, triceps, out, levels, last
):  # pragma: no cover - compiled
    """Fused smoothing, normalisation, averaging and differencing.

    Writes s̄1 per sample into ``out``; after the block, ``levels`` holds every channel's
    normalised level and ``last`` holds (biceps, triceps, diff) of the final sample. Returns the
    number of non-finite samples. Fused so a block costs one small output allocation.
    """
    n, c = block.shape
    keep = 1.0 - tau
    nb = biceps.size
    nt = triceps.size
    bad = 0
    bi = 0.0
    tri = 0.0
    for i in range(n):
        for k in range(c):
            x = block[i, k]
            if math.isfinite(x):
                a = abs(x)
            else:
                a = 0.0
                bad += 1
            state[k] = keep * state[k] + tau * a
        bi = 0.0
        for j in range(nb):
            k = biceps[j]
            bi += _level(state[k], rest[k], inv_span[k])
        bi /= nb
        tri = 0.0
        for j in range(nt):
            k = triceps[j]
            tri += _level(state[k], rest[k], inv_span[k])
        tri /= nt
        out[i] = bi - tri
    if n > 0:
        for k in range(c):
            levels[k] = _level(state[k], rest[k], inv_span[k])
        last[0] = bi
        last[1] = tri
        last[2] = bi - tri
    return bad


# ---------------------------------------------------------------------------------------------
# helpers


def _check_tau(tau: float) -> float:
    tau = float(tau)
    if not (math.isfinite(tau) and 0.0 < tau <= 1.0):
        raise ValueError(f"tau must be in (0, 1], got {tau!r}")
    return tau


def _as_block(block: np.ndarray, n_channels: int | None = None) -> np.ndarray:
    """A C-contiguous native float32/float64 (n, C) view of ``block`` (copying only if needed).

    Only those two dtypes (writable or read-only) reach the kernels, so :func:`warm_up` can
    compile every variant before the control loop starts.
    """
    arr = np.asarray(block)
    if arr.ndim != 2:
        raise ValueError(f"EMG block must be 2-D (samples, channels), got shape {arr.shape}")
    if n_channels is not None and arr.shape[1] != n_channels:
        raise ValueError(f"EMG block has {arr.shape[1]} channels, expected {n_channels}")
    if arr.dtype != np.float32 and arr.dtype != np.float64:
        arr = arr.astype(np.float64)
    return np.ascontiguousarray(arr)


def smooth_rectified(block: np.ndarray, state: np.ndarray, tau: float) -> np.ndarray:
    """Rectify and exponentially smooth ``block`` sample by sample.

    ``block`` is (n, C) float32/float64 (other numeric dtypes are converted to float64);
    ``state`` is the (C,) float64 smoothed value before the block and is updated in place to
    the value after its last sample. Returns the (n, C) float64 smoothed |x| of every sample.
    A non-finite sample counts as |x| = 0.
    """
    tau = _check_tau(tau)
    arr = _as_block(block)
    if not isinstance(state, np.ndarray) or state.dtype != np.float64:
        raise TypeError("state must be a float64 numpy array (it is updated in place)")
    if state.shape != (arr.shape[1],):
        raise ValueError(f"state shape {state.shape} does not match {arr.shape[1]} channels")
    if not state.flags.writeable:
        raise ValueError("state must be writable (it is updated in place)")
    out = np.empty(arr.shape, dtype=np.float64)
    _smooth_kernel(arr, state, tau, out)
    return out


# ---------------------------------------------------------------------------------------------
# normalisation


@dataclass(frozen=True, eq=False)
class EmgNormalisation:
    """Per-channel calibration: smoothed |EMG| at rest → 0 and at maximum contraction → 1.

    Both arrays are stored as read-only float64 copies. Channel indices in error messages are
    0-based columns of the EMG block.
    """

    rest: np.ndarray  # (C,) smoothed |EMG| at rest [V]
    mvc: np.ndarray  # (C,) smoothed |EMG| at maximum voluntary contraction [V]

    def __post_init__(self) -> None:
        rest = np.array(self.rest, dtype=np.float64)
        mvc = np.array(self.mvc, dtype=np.float64)
        if rest.ndim != 1 or rest.size == 0:
            raise ValueError(f"rest must be a non-empty 1-D array, got shape {rest.shape}")
        if mvc.shape != rest.shape:
            raise ValueError(f"mvc shape {mvc.shape} does not match rest shape {rest.shape}")
        for k in range(rest.size):
            r, m = rest[k], mvc[k]
            if not math.isfinite(r):
                raise ValueError(f"channel {k}: rest level {r!r} is not finite")
            if not math.isfinite(m):
                raise ValueError(f"channel {k}: mvc level {m!r} is not finite")
            # Smoothed rectified EMG is never negative, so a negative rest level is a bad file.
            if r < 0.0:
                raise ValueError(f"channel {k}: rest level {r!r} is negative")
            if not m > r:
                raise ValueError(f"channel {k}: mvc level {m!r} must exceed rest level {r!r}")
        rest.flags.writeable = False
        mvc.flags.writeable = False
        object.__setattr__(self, "rest", rest)
        object.__setattr__(self, "mvc", mvc)

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, EmgNormalisation):
            return NotImplemented
        return bool(np.array_equal(self.rest, other.rest) and np.array_equal(self.mvc, other.mvc))

    __hash__ = None  # type: ignore[assignment]  # holds arrays

    @property
    def n_channels(self) -> int:
        return int(self.rest.size)

    @classmethod
    def uniform(cls, n_channels: int, rest: float, mvc: float) -> EmgNormalisation:
        """The same rest and MVC level on every channel (the config's defaults)."""
        if int(n_channels) < 1:
            raise ValueError(f"n_channels must be >= 1, got {n_channels!r}")
        return cls(np.full(int(n_channels), rest, float), np.full(int(n_channels), mvc, float))

    @classmethod
    def from_recordings(
        cls,
        rest_block: np.ndarray,
        mvc_block: np.ndarray,
        tau: float = DEFAULT_TAU,
        percentile: float = 95.0,
    ) -> EmgNormalisation:
        """Calibrate from raw EMG recorded at rest and during maximum contractions.

        The rest level is the mean |EMG| at rest (the steady state of the smoother). The MVC
        level is the given percentile of the smoothed contraction recording, so a single spike
        does not set it; the smoother starts at the recording's mean |EMG| to skip the start-up
        transient. Raises ValueError (naming the channel) if a channel shows no contraction.
        """
        if not 0.0 < float(percentile) <= 100.0:
            raise ValueError(f"percentile must be in (0, 100], got {percentile!r}")
        rest_arr = _as_block(rest_block)
        mvc_arr = _as_block(mvc_block, rest_arr.shape[1])
        if rest_arr.shape[0] == 0 or mvc_arr.shape[0] == 0:
            raise ValueError("calibration recordings must not be empty")
        rest = _finite_abs(rest_arr).mean(axis=0)
        state = _finite_abs(mvc_arr).mean(axis=0)
        smoothed = smooth_rectified(mvc_arr, state, tau)
        mvc = np.percentile(smoothed, float(percentile), axis=0)
        return cls(rest, mvc)


def _finite_abs(block: np.ndarray) -> np.ndarray:
    a = np.abs(block.astype(np.float64))
    a[~np.isfinite(a)] = 0.0
    return a


# ---------------------------------------------------------------------------------------------
# pipeline


def _check_indices(name: str, idx: Sequence[int], n_channels: int) -> np.ndarray:
    values = list(idx)
    if not values:
        raise ValueError(f"{name}: at least one channel index is required")
    for v in values:
        if isinstance(v, bool) or not isinstance(v, int | np.integer):
            raise ValueError(f"{name}: channel index {v!r} is not an integer")
        if not 0 <= v < n_channels:
            raise ValueError(f"{name}: channel index {v} out of range 0..{n_channels - 1}")
    if len(set(values)) != len(values):
        raise ValueError(f"{name}: duplicate channel index in {values}")
    return np.array(values, dtype=np.int64)


class EmgPipeline:
    """Stateful per-sample EMG processing from raw blocks to the difference signal s̄1.

    ``biceps``/``triceps`` are 0-based column indices of the blocks; several sensors per
    muscle are averaged after normalisation. Smoothing state is carried across calls, so the
    output does not depend on how a signal is cut into blocks. Non-finite samples are treated
    as |s| = 0 (the channel decays towards zero for that sample) and counted in
    :attr:`nonfinite`.
    """

    def __init__(
        self,
        n_channels: int,
        biceps: Sequence[int],
        triceps: Sequence[int],
        normalisation: EmgNormalisation,
        tau: float = DEFAULT_TAU,
    ) -> None:
        if isinstance(n_channels, bool) or not isinstance(n_channels, int | np.integer):
            raise ValueError(f"n_channels must be an integer, got {n_channels!r}")
        if n_channels < 1:
            raise ValueError(f"n_channels must be >= 1, got {n_channels}")
        self.n_channels = int(n_channels)
        self.tau = _check_tau(tau)
        self._biceps = _check_indices("biceps", biceps, self.n_channels)
        self._triceps = _check_indices("triceps", triceps, self.n_channels)
        common = set(self._biceps.tolist()) & set(self._triceps.tolist())
        if common:
            raise ValueError(f"channels {sorted(common)} are listed for both biceps and triceps")
        if not isinstance(normalisation, EmgNormalisation):
            raise ValueError("normalisation must be an EmgNormalisation")
        if normalisation.n_channels != self.n_channels:
            raise ValueError(
                f"normalisation has {normalisation.n_channels} channels, "
                f"pipeline has {self.n_channels}"
            )
        self.normalisation = normalisation
        self._rest = np.ascontiguousarray(normalisation.rest, dtype=np.float64).copy()
        self._inv_span = 1.0 / (normalisation.mvc - normalisation.rest)
        self._state = np.zeros(self.n_channels)
        self._levels = np.zeros(self.n_channels)
        self._last = np.zeros(3)  # (biceps, triceps, diff) of the latest sample
        self.nonfinite = 0

    @property
    def biceps(self) -> tuple[int, ...]:
        return tuple(self._biceps.tolist())

    @property
    def triceps(self) -> tuple[int, ...]:
        return tuple(self._triceps.tolist())

    def process(self, block: np.ndarray) -> np.ndarray:
        """Consume an (n, C) raw EMG block [V]; return s̄1 of each sample, shape (n,), in [−1, 1]."""
        arr = _as_block(block, self.n_channels)
        out = np.empty(arr.shape[0], dtype=np.float64)
        self.nonfinite += int(
            _pipeline_kernel(
                arr,
                self._state,
                self.tau,
                self._rest,
                self._inv_span,
                self._biceps,
                self._triceps,
                out,
                self._levels,
                self._last,
            )
        )
        return out

    @property
    def diff(self) -> float:
        """Latest s̄1 = biceps − triceps (0.0 before any sample)."""
        return float(self._last[2])

    @property
    def levels(self) -> np.ndarray:
        """Latest normalised level of every channel, (C,) in [0, 1] (a copy)."""
        return self._levels.copy()

    @property
    def muscles(self) -> tuple[float, float]:
        """Latest (biceps, triceps) averages of the normalised levels."""
        return float(self._last[0]), float(self._last[1])

    @property
    def state(self) -> np.ndarray:
        """Smoothed |EMG| per channel in volts, before normalisation (a copy)."""
        return self._state.copy()

    def reset(self) -> None:
        """Forget the signal history (smoothing restarts from 0); :attr:`nonfinite` is kept as a
        lifetime diagnostic counter."""
        self._state[:] = 0.0
        self._levels[:] = 0.0
        self._last[:] = 0.0


# ---------------------------------------------------------------------------------------------
# proportional elbow map


def elbow_velocity(diff, gain: float, deadband: float, bound: float):
    """Proportional elbow velocity [rad/s] from s̄1; scalar in → float out, array in → array.

    ``|d| <= deadband`` gives 0; beyond it ``sign(d)·gain·(|d| − deadband)/(1 − deadband)``,
    which is continuous at the deadband edge and reaches ``gain`` at |d| = 1, clipped to
    ``[−bound, bound]``. Non-finite d gives 0.
    """
    gain = float(gain)
    deadband = float(deadband)
    bound = float(bound)
    if not (math.isfinite(gain) and gain >= 0.0):
        raise ValueError(f"gain must be finite and >= 0, got {gain!r}")
    if not (math.isfinite(deadband) and 0.0 <= deadband < 1.0):
        raise ValueError(f"deadband must be in [0, 1), got {deadband!r}")
    if not (math.isfinite(bound) and bound >= 0.0):
        raise ValueError(f"bound must be finite and >= 0, got {bound!r}")
    d = np.asarray(diff, dtype=np.float64)
    with np.errstate(over="ignore", invalid="ignore"):
        excess = np.maximum(np.abs(d) - deadband, 0.0)
        # Huge finite d may overflow to ±inf here; the clip brings it back to ±bound.
        v = np.clip(np.sign(d) * (gain * excess / (1.0 - deadband)), -bound, bound)
    v = np.where(np.isfinite(d) & np.isfinite(v), v, 0.0)
    if isinstance(diff, np.ndarray) or v.ndim:
        return v
    return float(v)


# ---------------------------------------------------------------------------------------------


def warm_up() -> None:
    """Compile every kernel variant the daemon can hit (float32/float64, writable/read-only).

    Numba compiles lazily per argument type; calling this before the control loop keeps a
    compile (hundreds of ms) out of the first ticks.
    """
    pipe = EmgPipeline(2, [0], [1], EmgNormalisation.uniform(2, 0.0, 1.0))
    for dtype in (np.float32, np.float64):
        for writable in (True, False):
            block = np.zeros((2, 2), dtype=dtype)
            block.flags.writeable = writable
            pipe.process(block)
            smooth_rectified(block, np.zeros(2), DEFAULT_TAU)
