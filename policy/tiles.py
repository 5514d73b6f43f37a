"""Tile coding of the learner's state into a hashed binary feature vector (paper §III).

Layout, for `n_inputs` inputs in [0, 1], `tilings` T offset tilings at each resolution R in
`resolutions`, and a weight vector of `memory` entries:

* Tiling (r, t) covers each input with R tiles of width 1/R, displaced by
  `((t * disp_d) mod T) / T` of a tile in dimension d. The displacements `disp_d` are the first
  odd integers coprime with T (1, 3, 7, 9 for T = 25), so every dimension sees T distinct
  offsets; Sutton's 1, 3, 5, 7 would give dimension 3 only 5 of them when T = 25.
* The last weight (`memory - 1`) is the always-on baseline unit. The other `memory - 1`
  weights are split into one contiguous block per tiling. A tile's index is a deterministic
  64-bit hash of (seed, tiling, tile coordinates) — a wrapping polynomial over the integers
  followed by the splitmix64 finaliser — reduced into its tiling's block by a multiply-shift.
  Two active features of one state therefore never share a weight, and the same state gives
  the same indices in every process and on every machine (no Python `hash()`).

Active features per state: m = T * len(resolutions) + 1 (51 for the defaults).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numba as nb
import numpy as np

HASH_NAME = "poly-splitmix64-blocked-v1"

_GOLDEN = np.uint64(0x9E3779B97F4A7C15)
_MIX1 = np.uint64(0xBF58476D1CE4E5B9)
_MIX2 = np.uint64(0x94D049BB133111EB)
_POLY = np.uint64(0x100000001B3)  # odd multiplier of the polynomial accumulation (FNV prime)
_MASK64 = (1 << 64) - 1


def displacements(tilings: int, n_inputs: int) -> tuple[int, ...]:
    """The first `n_inputs` odd integers coprime with `tilings`."""
    out: list[int] = []
    k = 1
    while len(out) < n_inputs:
        if math.gcd(k, tilings) == 1:
            out.append(k)
        k += 2
    return tuple(out)


@dataclass(frozen=True)
class TileCoder:
    """Tile-coder parameters; everything needed to rebuild identical indices."""

    tilings: int = 25
    resolutions: tuple[int, ...] = (4, 8)
    memory: int = 2048
    n_inputs: int = 4
    hash_seed: int = 20170717

    def __post_init__(self) -> None:
        if self.tilings < 1:
            raise ValueError("tilings must be >= 1")
        if not self.resolutions or min(self.resolutions) < 1:
            raise ValueError("every resolution must be >= 1")
        if self.n_inputs < 1:
            raise ValueError("n_inputs must be >= 1")
        if self.memory < self.n_active:
            raise ValueError(f"memory {self.memory} is smaller than the {self.n_active} "
                             "active features")
        if not 0 <= self.hash_seed < 2**64:
            raise ValueError("hash_seed must fit in 64 bits")
        # Derived tables, built once; the dataclass stays frozen and hashable.
        n_tl = self.n_tilings
        disp = np.array(displacements(self.tilings, self.n_inputs), dtype=np.int64)
        t = np.arange(self.tilings, dtype=np.int64)
        frac = ((t[:, None] * disp[None, :]) % self.tilings) / self.tilings  # (T, D)
        offsets = np.tile(frac, (len(self.resolutions), 1))                  # (R*T, D)
        scale = np.repeat(np.asarray(self.resolutions, dtype=np.float64), self.tilings)
        hashed = self.memory - 1
        starts = (np.arange(n_tl + 1, dtype=np.int64) * hashed) // n_tl
        for name, value in (("_offsets", offsets), ("_scale", scale), ("_starts", starts)):
            value.setflags(write=False)
            object.__setattr__(self, name, value)

    @property
    def n_tilings(self) -> int:
        return self.tilings * len(self.resolutions)

    @property
    def n_active(self) -> int:
        return self.n_tilings + 1

    @property
    def baseline_index(self) -> int:
        return self.memory - 1

    @property
    def n_features_unhashed(self) -> int:
        """Nominal feature count before hashing: sum over tilings of R**D, plus the baseline."""
        return sum(self.tilings * r**self.n_inputs for r in self.resolutions) + 1

    @property
    def tables(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.uint64]:
        """(offsets (R*T, D), scale (R*T,), block starts (R*T+1,), seed) for the kernels."""
        return self._offsets, self._scale, self._starts, np.uint64(self.hash_seed)

    def offsets_per_dimension(self) -> list[int]:
        """How many distinct offsets each input dimension gets across one resolution's tilings."""
        frac = self._offsets[: self.tilings]
        return [len(np.unique(frac[:, d])) for d in range(self.n_inputs)]

    def encode(self, inputs: Any) -> np.ndarray:
        """Active indices (m,) for one state (n_inputs,), or (N, m) for states (N, n_inputs)."""
        x = np.asarray(inputs, dtype=np.float64)
        single = x.ndim == 1
        x2 = np.atleast_2d(x)
        if x2.shape[1] != self.n_inputs:
            raise ValueError(f"expected {self.n_inputs} inputs, got {x2.shape[1]}")
        out = np.empty((x2.shape[0], self.n_active), dtype=np.int64)
        offsets, scale, starts, seed = self.tables
        encode_many(x2, offsets, scale, starts, seed, out)
        return out[0] if single else out

    def describe(self) -> dict[str, Any]:
        """Parameters saved with the weights; a loaded file must match them exactly."""
        return {
            "tilings": self.tilings,
            "resolutions": list(self.resolutions),
            "memory": self.memory,
            "n_inputs": self.n_inputs,
            "hash": HASH_NAME,
            "hash_seed": self.hash_seed,
            "displacements": list(displacements(self.tilings, self.n_inputs)),
            "active_features": self.n_active,
        }


@nb.njit(inline="always")
def _mix64(z: np.uint64) -> np.uint64:
    # splitmix64 finaliser: a bijective avalanche mix of 64-bit words
    z = (z ^ (z >> np.uint64(30))) * _MIX1
    z = (z ^ (z >> np.uint64(27))) * _MIX2
    return z ^ (z >> np.uint64(31))


@nb.njit(inline="always")
def _coord(v: float, scale: float, offset: float) -> np.uint64:
    if not (v >= 0.0):  # also catches NaN: an undefined input sits at the low edge
        v = 0.0
    elif v > 1.0:
        v = 1.0
    return np.uint64(np.int64(math.floor(v * scale + offset)))


@nb.njit(cache=True)
def prefix_hash_into(x: np.ndarray, offsets: np.ndarray, scale: np.ndarray, seed: np.uint64,
                     out: np.ndarray) -> None:
    """Hash state of every tiling after the first len(x) inputs (the polynomial is sequential,
    so states sharing those inputs — the learners of one tick — share this work)."""
    for k in range(offsets.shape[0]):
        h = seed * _POLY + np.uint64(k)
        for d in range(x.shape[0]):
            h = h * _POLY + _coord(x[d], scale[k], offsets[k, d])
        out[k] = h


@nb.njit(cache=True)
def finish_into(prefix: np.ndarray, x: np.ndarray, first: int, offsets: np.ndarray,
                scale: np.ndarray, starts: np.ndarray, out: np.ndarray) -> None:
    """Active indices from prefix hashes and the remaining inputs x (inputs first.. onward)."""
    n_tl = offsets.shape[0]
    for k in range(n_tl):
        h = prefix[k]
        for d in range(x.shape[0]):
            h = h * _POLY + _coord(x[d], scale[k], offsets[k, first + d])
        h = _mix64(h ^ _GOLDEN)
        size = starts[k + 1] - starts[k]
        # Multiply-shift range reduction (no 64-bit division): uniform over the block.
        out[k] = starts[k] + np.int64(((h >> np.uint64(32)) * np.uint64(size)) >> np.uint64(32))
    out[n_tl] = starts[n_tl]  # baseline unit: the one weight after the last block


@nb.njit(cache=True)
def encode_into(x: np.ndarray, offsets: np.ndarray, scale: np.ndarray, starts: np.ndarray,
                seed: np.uint64, out: np.ndarray) -> None:
    """Write the active indices of one state `x` (D,) into `out` (R*T + 1,); allocates nothing."""
    n_tl = offsets.shape[0]
    for k in range(n_tl):
        h = seed * _POLY + np.uint64(k)
        for d in range(x.shape[0]):
            h = h * _POLY + _coord(x[d], scale[k], offsets[k, d])
        h = _mix64(h ^ _GOLDEN)
        size = starts[k + 1] - starts[k]
        out[k] = starts[k] + np.int64(((h >> np.uint64(32)) * np.uint64(size)) >> np.uint64(32))
    out[n_tl] = starts[n_tl]


@nb.njit(cache=True)
def prefix_hash_many(xs: np.ndarray, offsets: np.ndarray, scale: np.ndarray, seed: np.uint64,
                     out: np.ndarray) -> None:
    for i in range(xs.shape[0]):
        prefix_hash_into(xs[i], offsets, scale, seed, out[i])


@nb.njit(cache=True)
def encode_many(xs: np.ndarray, offsets: np.ndarray, scale: np.ndarray, starts: np.ndarray,
                seed: np.uint64, out: np.ndarray) -> None:
    for i in range(xs.shape[0]):
        encode_into(xs[i], offsets, scale, starts, seed, out[i])


def encode_reference(coder: TileCoder, x: Any) -> np.ndarray:
    """The same indices computed in plain Python integers: an independent check of the kernel."""
    v = np.clip(np.nan_to_num(np.asarray(x, dtype=np.float64), nan=0.0), 0.0, 1.0)
    offsets, scale, starts, _ = coder.tables
    seed = coder.hash_seed

    def mix(z: int) -> int:
        z &= _MASK64
        z = ((z ^ (z >> 30)) * 0xBF58476D1CE4E5B9) & _MASK64
        z = ((z ^ (z >> 27)) * 0x94D049BB133111EB) & _MASK64
        return z ^ (z >> 31)

    poly = 0x100000001B3
    out = []
    for k in range(coder.n_tilings):
        h = (seed * poly + k) & _MASK64
        for d in range(coder.n_inputs):
            c = math.floor(float(v[d]) * float(scale[k]) + float(offsets[k, d]))
            h = (h * poly + c) & _MASK64
        h = mix(h ^ 0x9E3779B97F4A7C15)
        out.append(int(starts[k]) + (((h >> 32) * int(starts[k + 1] - starts[k])) >> 32))
    out.append(int(starts[-1]))
    return np.asarray(out, dtype=np.int64)
