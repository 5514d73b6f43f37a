"""A straightforward per-joint numpy implementation of Algorithm 1 and the Phase II replay.

Not used by the controller. It is the readable statement of what the compiled kernels in
`policy.acrl` and `policy.training` compute — dense traces, one joint at a time, numpy
vector operations — and serves as their test oracle and as the benchmark's baseline.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence

import numpy as np

from policy.acrl import AcrlParams
from policy.tiles import TileCoder

_GOLDEN = np.uint64(0x9E3779B97F4A7C15)
_POLY = np.uint64(0x100000001B3)


def _mix(z: np.ndarray) -> np.ndarray:
    z = (z ^ (z >> np.uint64(30))) * np.uint64(0xBF58476D1CE4E5B9)
    z = (z ^ (z >> np.uint64(27))) * np.uint64(0x94D049BB133111EB)
    return z ^ (z >> np.uint64(31))


def encode_numpy(coder: TileCoder, x: np.ndarray) -> np.ndarray:
    """Active indices of one state, vectorised over the tilings."""
    offsets, scale, starts, seed = coder.tables
    v = np.clip(np.nan_to_num(np.asarray(x, dtype=np.float64), nan=0.0), 0.0, 1.0)
    c = np.floor(v[None, :] * scale[:, None] + offsets).astype(np.int64).astype(np.uint64)
    with np.errstate(over="ignore"):  # the hash wraps modulo 2**64 on purpose
        h = seed * _POLY + np.arange(coder.n_tilings, dtype=np.uint64)
        for d in range(coder.n_inputs):
            h = h * _POLY + c[:, d]
        h = _mix(h ^ _GOLDEN)
    sizes = (starts[1:] - starts[:-1]).astype(np.uint64)
    idx = starts[:-1] + (((h >> np.uint64(32)) * sizes) >> np.uint64(32)).astype(np.int64)
    return np.append(idx, starts[-1])


class ReferenceLearner:
    """One joint's learner with dense weight and trace vectors."""

    def __init__(self, memory: int, params: AcrlParams) -> None:
        self.p = params
        self.v = np.zeros(memory)
        self.w_mu = np.zeros(memory)
        self.w_sigma = np.zeros(memory)
        self.e_v = np.zeros(memory)
        self.e_mu = np.zeros(memory)
        self.e_sigma = np.zeros(memory)

    def policy(self, x: np.ndarray) -> tuple[float, float]:
        mu = float(self.w_mu[x].sum())
        s = min(float(self.w_sigma[x].sum()) + math.log(self.p.sigma_c), 20.0)
        return mu, max(math.exp(s), self.p.sigma_min)

    def update(self, x: np.ndarray, x_next: np.ndarray, r: float, a: float, mu: float,
               sigma: float) -> float:
        p = self.p
        gl = p.gamma * p.lambda_
        delta = r + p.gamma * self.v[x_next].sum() - self.v[x].sum()
        for e in (self.e_v, self.e_mu, self.e_sigma):
            e *= gl
        dead = ((np.abs(self.e_v) < p.trace_cutoff) & (np.abs(self.e_mu) < p.trace_cutoff)
                & (np.abs(self.e_sigma) < p.trace_cutoff))
        for e in (self.e_v, self.e_mu, self.e_sigma):
            e[dead] = 0.0
        self.e_v[x] += 1.0
        self.e_mu[x] += a - mu
        self.e_sigma[x] += (a - mu) ** 2 - sigma**2
        self.v += p.alpha_v * delta * self.e_v
        self.w_mu += p.alpha_mu * delta * self.e_mu
        self.w_sigma += p.alpha_sigma * delta * self.e_sigma
        return float(delta)


def reference_replay(fixed: np.ndarray, targets: Mapping[str, np.ndarray],
                     joints: Sequence[str], limits: Mapping[str, tuple[float, float]],
                     bounds: Mapping[str, float], coder: TileCoder, params: AcrlParams,
                     tick_s: float, hold_s: float, n_ticks: int, seed: int,
                     learners: Sequence[ReferenceLearner] | None = None) -> np.ndarray:
    """Phase II replay, joint by joint; returns |error| (n_ticks, J). Same rules and the same
    random stream as `policy.training.Replay` run in one chunk."""
    rng = np.random.Generator(np.random.PCG64(seed))
    n_j = len(joints)
    first = rng.standard_normal(n_j)
    noise = rng.standard_normal((n_ticks, n_j))
    learners = learners or [ReferenceLearner(coder.memory, params) for _ in joints]
    n_rows = fixed.shape[0]
    errors = np.empty((n_ticks, n_j))
    for k, name in enumerate(joints):
        lo, hi = limits[name]
        bound = bounds[name]
        tgt = targets[name]
        ln = learners[k]
        pos = min(max(float(tgt[0]), lo), hi)
        x = encode_numpy(coder, np.append(fixed[0], (pos - lo) / (hi - lo)))
        mu, sigma = ln.policy(x)
        action = mu + sigma * first[k]
        a_mu, a_sigma = mu, sigma  # the policy the held action was drawn from
        hold_left = hold_s
        row = 0
        for i in range(n_ticks):
            draw = hold_left < tick_s - 1e-9
            seg1 = hold_left if draw else tick_s
            pos = min(max(pos + min(max(action, -bound), bound) * seg1, lo), hi)
            if draw:
                action = mu + sigma * noise[i, k]
                a_mu, a_sigma = mu, sigma
                pos = min(max(pos + min(max(action, -bound), bound) * (tick_s - seg1), lo), hi)
            hold_left = hold_s - (tick_s - seg1) if draw else hold_left - tick_s
            row = (row + 1) % n_rows
            err = abs(float(tgt[row]) - pos)
            errors[i, k] = err
            x_next = encode_numpy(coder, np.append(fixed[row], (pos - lo) / (hi - lo)))
            ln.update(x, x_next, -err, action, a_mu, a_sigma)
            x = x_next
            mu, sigma = ln.policy(x)
    return errors
