"""Counter-based random values: each depends only on (seed, stream, index).

Every random quantity is drawn by a counter-based hash (splitmix64 finaliser) of
``(seed, stream, index)``, never by a stateful generator, so no value depends on which other
values were asked for first. Per-cycle parameters use the cycle number as index; per-person
constants (lags, tremor, drift, sensor gains) use a fixed index; EMG noise uses the sample time
rounded to 1 ns (compute sample times as ``t0 + n / rate`` to get identical samples however a
stream is cut into blocks).

A hash stream is a number naming one random quantity; the person's are in :mod:`.params`.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Sequence

import numpy as np

__all__ = ["between", "hashed_normal", "hashed_normal_streams", "hashed_uniform", "time_key"]

_U64 = 0xFFFF_FFFF_FFFF_FFFF
_GOLDEN = np.uint64(0x9E3779B97F4A7C15)
_M1 = np.uint64(0xBF58476D1CE4E5B9)
_M2 = np.uint64(0x94D049BB133111EB)


def _mix(x: np.ndarray) -> np.ndarray:
    """splitmix64 finaliser on a uint64 array (wrap-around arithmetic)."""
    x = x ^ (x >> np.uint64(30))
    x = x * _M1
    x = x ^ (x >> np.uint64(27))
    x = x * _M2
    return x ^ (x >> np.uint64(31))


@functools.lru_cache(maxsize=1024)
def _key(seed: int, stream: int) -> np.uint64:
    # Cached: the simulators hash the same few (seed, stream) pairs thousands of times a
    # second, and this is most of a small array's hashing cost.
    s = np.array([seed & _U64], dtype=np.uint64)
    return _mix(_mix(s) ^ (np.array([stream & _U64], dtype=np.uint64) * _GOLDEN))[0]


def _uniform_bits(keys: np.ndarray | np.uint64, flat: np.ndarray) -> np.ndarray:
    # keys broadcasts against flat (uint64 views of the indices); same arithmetic for one
    # stream or a row of streams, so both give identical values.
    h = _mix(_mix(flat ^ keys) + _GOLDEN)
    return (h >> np.uint64(11)).astype(np.float64) * (1.0 / 9007199254740992.0)


def _flat_index(index: np.ndarray | int) -> tuple[np.ndarray, tuple[int, ...]]:
    idx = np.asarray(index)
    return np.atleast_1d(idx).astype(np.int64, copy=False).ravel().view(np.uint64), idx.shape


def hashed_uniform(seed: int, stream: int, index: np.ndarray | int) -> np.ndarray:
    """Uniform [0, 1) values that depend only on (seed, stream, index) (uint64 index)."""
    flat, shape = _flat_index(index)
    return _uniform_bits(_key(seed, stream), flat).reshape(shape)


def _box_muller(u1: np.ndarray, u2: np.ndarray) -> np.ndarray:
    return np.sqrt(-2.0 * np.log1p(-u1)) * np.cos(2.0 * math.pi * u2)


def hashed_normal(seed: int, stream: int, index: np.ndarray | int) -> np.ndarray:
    """Standard normal values that depend only on (seed, stream, index) (Box–Muller)."""
    return _box_muller(hashed_uniform(seed, stream, index),
                       hashed_uniform(seed, stream + 0x5EED0000, index))


def hashed_normal_streams(seed: int, streams: Sequence[int],
                          index: np.ndarray | int) -> np.ndarray:
    """``hashed_normal`` for several streams at once: shape ``index.shape + (len(streams),)``,
    column c equal to ``hashed_normal(seed, streams[c], index)`` bit for bit."""
    flat, shape = _flat_index(index)
    k1 = np.array([_key(seed, s) for s in streams], dtype=np.uint64)
    k2 = np.array([_key(seed, s + 0x5EED0000) for s in streams], dtype=np.uint64)
    z = _box_muller(_uniform_bits(k1[None, :], flat[:, None]),
                    _uniform_bits(k2[None, :], flat[:, None]))
    return z.reshape((*shape, len(streams)))


def time_key(t: np.ndarray) -> np.ndarray:
    """The index of sample times ``t`` [s]: the time on a 1 ns grid."""
    # 1 ns grid: identical for identically computed sample times, distinct for any real rate.
    return np.rint(t * 1e9).astype(np.int64)


def between(u: np.ndarray, bounds: tuple[float, float]) -> np.ndarray:
    """Uniform [0, 1) values ``u`` scaled to ``bounds`` (low, high)."""
    return bounds[0] + (bounds[1] - bounds[0]) * u
