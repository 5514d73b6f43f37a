"""The curl schedule of the virtual person: when each bicep curl rises, holds, lowers, rests.

Curl schedule
-------------
Cycle k (k = 0, 1, …) starts at ``S_k = lead_in + Σ_{i<k} D_i`` and has base period
``P_k ~ U(period)`` and amplitude ``A_k ~ U(amplitude)``. It is four segments:

* rise ``r_k = ρ_k P_k`` (ρ ~ U(rise_fraction)): ``q = A_k m(τ / r_k)``
* top hold ``h_k = η_k P_k + H_k`` (η ~ U(top_fraction); with probability ``top_pause_p``
  an extra pause ``H_k ~ U(top_pause_s)``, else 0): ``q = A_k``
* lower ``l_k = λ_k P_k`` (λ ~ U(rise_fraction)): ``q = A_k (1 − m(τ' / l_k))``
* bottom rest ``b_k = (1 − ρ − η − λ) P_k + B_k`` (with probability ``bottom_pause_p`` an
  extra pause ``B_k ~ U(bottom_pause_s)``): ``q = 0``

with ``D_k = r_k + h_k + l_k + b_k``, the minimum-jerk profile ``m(x) = 10x³ − 15x⁴ + 6x⁵``
and ``q ∈ [0, 1]`` the normalised elbow flexion (0 extended, 1 fully flexed). The curl phase
is ``φ = (t − S_k) / D_k ∈ [0, 1)``. Intended elbow angle and velocity (robot frame; flexion
is the positive direction, as biceps-minus-triceps EMG drives the robot elbow positively)::

    θe*(t) = elbow_extended + q(t) (elbow_flexed − elbow_extended)           [rad]
    θ̇e*(t) = q̇(t) (elbow_flexed − elbow_extended)                            [rad/s]
"""

from __future__ import annotations

import threading
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from .hashed_random import between, hashed_uniform
from .params import (
    S_AMP,
    S_BOT_LEN,
    S_BOT_P,
    S_LOWER,
    S_PERIOD,
    S_RISE,
    S_TOP,
    S_TOP_LEN,
    S_TOP_P,
    PersonParams,
)

__all__ = ["MAX_TIME_S", "Curl", "CurlSchedule"]

MAX_TIME_S = 1e7  # ~4 months: bounds the cached curl schedule (~3e6 cycles at most)


def _minjerk(x: np.ndarray) -> np.ndarray:
    return x * x * x * (10.0 + x * (-15.0 + 6.0 * x))


def _minjerk_rate(x: np.ndarray) -> np.ndarray:
    return 30.0 * x * x * (1.0 - x) * (1.0 - x)


class Curl(NamedTuple):
    """The curl at some times: cycle number (−1 before the first), phase in [0, 1),
    normalised flexion q in [0, 1] and its rate [1/s]."""

    cycle: np.ndarray
    phase: np.ndarray
    flexion: np.ndarray
    flexion_rate: np.ndarray


@dataclass(frozen=True)
class _Schedule:
    """The cycles drawn so far, each array indexed by the cycle number."""

    start: np.ndarray  # (K+1,) cycle start times; start[K] is the end of the last cycle
    amp: np.ndarray
    rise: np.ndarray  # durations [s]
    top: np.ndarray
    lower: np.ndarray
    dur: np.ndarray


class CurlSchedule:
    """The curl cycles of the person of ``seed``: drawn per cycle, cached as far as asked for
    (every cycle's parameters depend on (seed, cycle) only, so the cache never changes a
    value)."""

    _CHUNK = 512  # cycles added to the cached schedule at a time

    def __init__(self, seed: int, params: PersonParams) -> None:
        self.seed = seed
        self.params = params
        self._lock = threading.Lock()
        self._schedule = self._build(self._CHUNK)

    def _build(self, n: int) -> _Schedule:
        p = self.params
        k = np.arange(n)

        def u(stream: int) -> np.ndarray:
            return hashed_uniform(self.seed, stream, k)

        period = between(u(S_PERIOD), p.period)
        amp = between(u(S_AMP), p.amplitude)
        rise = between(u(S_RISE), p.rise_fraction) * period
        lower = between(u(S_LOWER), p.rise_fraction) * period
        top_base = between(u(S_TOP), p.top_fraction) * period
        top = top_base + np.where(u(S_TOP_P) < p.top_pause_p,
                                  between(u(S_TOP_LEN), p.top_pause_s), 0.0)
        bottom = period - rise - lower - top_base + np.where(
            u(S_BOT_P) < p.bottom_pause_p, between(u(S_BOT_LEN), p.bottom_pause_s), 0.0)
        dur = rise + top + lower + bottom
        # Sequential accumulation, so a longer schedule has exactly the same prefix.
        start = np.concatenate(([p.lead_in_s], p.lead_in_s + np.cumsum(dur)))
        return _Schedule(start, amp, rise, top, lower, dur)

    def covering(self, t_max: float) -> _Schedule:
        """The cached schedule, extended first if it ends before ``t_max``."""
        sched = self._schedule
        if t_max < sched.start[-1]:
            return sched
        with self._lock:
            sched = self._schedule
            n = len(sched.amp)
            while t_max >= sched.start[-1]:
                n += self._CHUNK
                sched = self._build(n)
            self._schedule = sched
        return sched

    def curl(self, t: np.ndarray | float) -> Curl:
        """Cycle, phase, normalised flexion q(t) and q̇(t) at times ``t`` [s]."""
        ta = np.asarray(t, dtype=np.float64)
        flat = ta.ravel()
        finite = np.isfinite(flat)
        if not finite.all():
            raise ValueError("times must be finite")
        if flat.size and flat.max() > MAX_TIME_S:
            raise ValueError(f"times beyond {MAX_TIME_S:g} s are not supported "
                             f"(got {flat.max():g} s)")
        sched = self.covering(float(flat.max()) if flat.size else 0.0)
        k = np.searchsorted(sched.start, flat, side="right") - 1
        active = k >= 0
        kk = np.where(active, k, 0)
        tau = np.where(active, flat - sched.start[kk], 0.0)
        a, r, h, lo = sched.amp[kk], sched.rise[kk], sched.top[kk], sched.lower[kk]
        q = np.zeros_like(flat)
        qd = np.zeros_like(flat)
        rising = active & (tau < r)
        x = np.clip(tau / r, 0.0, 1.0)
        q = np.where(rising, a * _minjerk(x), q)
        qd = np.where(rising, a * _minjerk_rate(x) / r, qd)
        top = active & (tau >= r) & (tau < r + h)
        q = np.where(top, a, q)
        lowering = active & (tau >= r + h) & (tau < r + h + lo)
        x = np.clip((tau - r - h) / lo, 0.0, 1.0)
        q = np.where(lowering, a * (1.0 - _minjerk(x)), q)
        qd = np.where(lowering, -a * _minjerk_rate(x) / lo, qd)
        phase = np.where(active, tau / sched.dur[kk], 0.0)
        shape = ta.shape
        return Curl(k.reshape(shape), phase.reshape(shape), q.reshape(shape), qd.reshape(shape))
