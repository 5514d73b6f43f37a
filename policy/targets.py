"""Training-arm pose → robot joint targets, mirrored to the other side (paper §II).

The training arm is the contralateral limb, so its pose is reflected onto the robot:

* wrist flexion: pitch and yaw axes agree for both arms, so the glove's wrist pitch is used
  directly: ``wrist_flex* = wrist_flex_offset + wrist_flex_gain · pitch``;
* wrist rotation: the two wrists roll in opposite senses, so the target is the mirror
  ``wrist_rot* = 2π − (roll_offset + roll)`` (roll zero at the neutral pose);
* hand: mean finger flexion scaled between open and closed,
  ``hand* = hand_open + (hand_closed − hand_open) · clip(flexion / finger_closed, 0, 1)``.

Every target is clamped to its joint's limits. All angles are radians.

Non-finite input
----------------
The daemon must never move on NaN, so a non-finite input never reaches a target. A target
whose input is NaN or ±inf **holds the last valid target** of the same call (earlier in time);
before any valid value it holds ``hold`` (the caller's previous target, e.g. from the last
tick) or, without one, the joint's neutral target (pitch 0, roll 0, open hand) clamped to the
limits. :meth:`TargetMap.map_masked` also returns which samples were valid. Finger flexion
given per sensor, shape (T, k), is averaged; any non-finite sensor invalidates the sample.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Mapping
from dataclasses import dataclass
from types import MappingProxyType

import numpy as np

__all__ = ["TARGET_JOINTS", "Schedule", "TargetMap"]

#: The joints a training-arm pose gives targets for, in this order.
TARGET_JOINTS = ("wrist_flex", "wrist_rot", "hand")


def _hold_fill(values: np.ndarray, valid: np.ndarray, initial: float) -> np.ndarray:
    """Replace invalid entries of a 1-D array by the last valid one before them (or initial)."""
    if valid.all():
        return values
    idx = np.where(valid, np.arange(values.size), -1)
    np.maximum.accumulate(idx, out=idx)
    return np.where(idx >= 0, values[np.maximum(idx, 0)], initial)


@dataclass(frozen=True)
class TargetMap:
    """Parameters of the pose → target map, from plain numbers (no config import).

    ``limits`` maps each of :data:`TARGET_JOINTS` to its (min_rad, max_rad).
    """

    limits: Mapping[str, tuple[float, float]]
    wrist_flex_offset: float = math.pi
    wrist_flex_gain: float = 1.0
    roll_offset: float = math.pi
    finger_closed_rad: float = 1.4
    hand_open_rad: float = 3.0
    hand_closed_rad: float = 4.2

    def __post_init__(self) -> None:
        lim: dict[str, tuple[float, float]] = {}
        for name in TARGET_JOINTS:
            if name not in self.limits:
                raise ValueError(f"TargetMap.limits: no limits for joint {name!r}")
            lo, hi = (float(v) for v in self.limits[name])
            if not (math.isfinite(lo) and math.isfinite(hi) and lo < hi):
                raise ValueError(f"TargetMap.limits[{name!r}]: must be finite with min < max, "
                                 f"got ({lo}, {hi})")
            lim[name] = (lo, hi)
        for attr in ("wrist_flex_offset", "wrist_flex_gain", "roll_offset",
                     "finger_closed_rad", "hand_open_rad", "hand_closed_rad"):
            if not math.isfinite(getattr(self, attr)):
                raise ValueError(f"TargetMap.{attr}: must be finite, got {getattr(self, attr)}")
        if self.finger_closed_rad <= 0:
            raise ValueError(f"TargetMap.finger_closed_rad: must be > 0, "
                             f"got {self.finger_closed_rad}")
        if self.hand_open_rad == self.hand_closed_rad:
            raise ValueError("TargetMap.hand_closed_rad: must differ from hand_open_rad")
        object.__setattr__(self, "limits", MappingProxyType(dict(lim)))

    def neutral(self) -> dict[str, float]:
        """Targets of the neutral pose (pitch 0, roll 0, open hand), clamped to the limits."""
        raw = {"wrist_flex": self.wrist_flex_offset,
               "wrist_rot": 2.0 * math.pi - self.roll_offset,
               "hand": self.hand_open_rad}
        return {j: float(np.clip(v, *self.limits[j])) for j, v in raw.items()}

    def map_masked(
        self,
        pitch: np.ndarray | float,
        roll: np.ndarray | float,
        finger_flexion: np.ndarray | float,
        hold: Mapping[str, float] | None = None,
    ) -> tuple[dict[str, np.ndarray], dict[str, np.ndarray]]:
        """Targets and validity masks per joint, vectorised over time.

        ``pitch`` and ``roll`` [rad] are (T,) (or scalars); ``finger_flexion`` [rad] is (T,)
        mean flexion or (T, k) per-sensor flexion (averaged). Returns ``(targets, valid)``:
        float64 (T,) targets, NaN-free and within limits, and boolean (T,) masks of samples
        whose input was finite. Scalar inputs give 0-d arrays.
        """
        p = np.asarray(pitch, dtype=np.float64)
        r = np.asarray(roll, dtype=np.float64)
        f = np.asarray(finger_flexion, dtype=np.float64)
        if f.ndim == p.ndim + 1:
            f = f.mean(axis=-1)  # NaN in any sensor propagates, marking the sample invalid
        shape = np.broadcast_shapes(p.shape, r.shape, f.shape)
        start = self.neutral()
        if hold is not None:
            for j in TARGET_JOINTS:
                v = hold.get(j)
                if v is not None and math.isfinite(v):
                    start[j] = float(np.clip(v, *self.limits[j]))
        with np.errstate(invalid="ignore", over="ignore"):
            raw = {
                "wrist_flex": self.wrist_flex_offset + self.wrist_flex_gain * p,
                "wrist_rot": 2.0 * math.pi - (self.roll_offset + r),
                "hand": self.hand_open_rad + (self.hand_closed_rad - self.hand_open_rad)
                * np.clip(f / self.finger_closed_rad, 0.0, 1.0),
            }
        inputs = {"wrist_flex": p, "wrist_rot": r, "hand": f}
        targets: dict[str, np.ndarray] = {}
        valid: dict[str, np.ndarray] = {}
        for j in TARGET_JOINTS:
            ok = np.broadcast_to(np.isfinite(inputs[j]) & np.isfinite(raw[j]), shape).ravel()
            val = np.clip(np.broadcast_to(raw[j], shape).ravel(), *self.limits[j])
            targets[j] = _hold_fill(val, ok, start[j]).reshape(shape)
            valid[j] = ok.copy().reshape(shape)
        return targets, valid

    def map_one(self, pitch: float, roll: float, finger_flexion: float) -> dict[str, float]:
        """One sample's targets as floats, NaN where the input is not finite (the per-tick
        path of the daemon, which treats NaN as "no target"); same formulas as `map_masked`."""
        raw = {
            "wrist_flex": self.wrist_flex_offset + self.wrist_flex_gain * pitch,
            "wrist_rot": 2.0 * math.pi - (self.roll_offset + roll),
            "hand": self.hand_open_rad + (self.hand_closed_rad - self.hand_open_rad)
            * min(max(finger_flexion / self.finger_closed_rad, 0.0), 1.0),
        }
        if not math.isfinite(finger_flexion):
            raw["hand"] = math.nan
        out = {}
        for j, v in raw.items():
            lo, hi = self.limits[j]
            out[j] = min(max(v, lo), hi) if math.isfinite(v) else math.nan
        return out

    def map(
        self,
        pitch: np.ndarray | float,
        roll: np.ndarray | float,
        finger_flexion: np.ndarray | float,
        hold: Mapping[str, float] | None = None,
    ) -> dict[str, np.ndarray]:
        """Targets per joint (see :meth:`map_masked`; non-finite input holds)."""
        return self.map_masked(pitch, roll, finger_flexion, hold)[0]

    def inverse(self, targets: Mapping[str, np.ndarray | float]) -> dict[str, np.ndarray]:
        """Pitch, roll and mean finger flexion giving ``targets`` (unclamped; for simulators
        and tests). Keys ``pitch``, ``roll``, ``finger_flexion``."""
        out: dict[str, np.ndarray] = {}
        if "wrist_flex" in targets:
            if self.wrist_flex_gain == 0:
                raise ValueError("wrist_flex_gain is 0: pitch cannot be recovered")
            out["pitch"] = (np.asarray(targets["wrist_flex"], float)
                            - self.wrist_flex_offset) / self.wrist_flex_gain
        if "wrist_rot" in targets:
            out["roll"] = 2.0 * math.pi - self.roll_offset - np.asarray(targets["wrist_rot"],
                                                                        float)
        if "hand" in targets:
            frac = ((np.asarray(targets["hand"], float) - self.hand_open_rad)
                    / (self.hand_closed_rad - self.hand_open_rad))
            out["finger_flexion"] = frac * self.finger_closed_rad
        return out


@dataclass(frozen=True)
class Schedule:
    """A scripted target (for tests and research rigs): piecewise-linear through the points
    ``(times[i], values[i])`` [s, rad], repeating with period ``times[-1]`` when that is > 0
    (a single point is a constant). Times start at 0 and strictly increase."""

    times: tuple[float, ...]
    values: tuple[float, ...]

    def __post_init__(self) -> None:
        t = tuple(float(v) for v in self.times)
        v = tuple(float(x) for x in self.values)
        if not t or len(t) != len(v):
            raise ValueError(f"Schedule: needs as many values as times (at least one), got "
                             f"{len(t)} times and {len(v)} values")
        if t[0] != 0.0 or any(b <= a for a, b in itertools.pairwise(t)):
            raise ValueError(f"Schedule.times: must start at 0 and strictly increase, got {t}")
        if not all(math.isfinite(x) for x in t + v):
            raise ValueError("Schedule: times and values must be finite")
        object.__setattr__(self, "times", t)
        object.__setattr__(self, "values", v)

    def at(self, t: np.ndarray | float) -> np.ndarray | float:
        """The target at clock time ``t`` [s] (NaN stays NaN)."""
        x = np.asarray(t, dtype=np.float64)
        period = self.times[-1]
        if period > 0:
            x = np.mod(x, period)
        out = np.interp(x, self.times, self.values)
        out = np.where(np.isfinite(x), out, np.nan)
        return float(out) if np.ndim(t) == 0 else out
