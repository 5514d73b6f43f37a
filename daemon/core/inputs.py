"""What the daemon senses, turned into what the learners see, in one place.

The device tasks write the latest readings into :class:`Inputs` (the EMG difference, the
IMU's forearm roll, the CyberGlove's wrist pitch and finger flexion, each with the time it
was measured). Each tick the controller turns them into the learned joints' targets
(:func:`learned_targets`: the training arm's pose through the :class:`TargetMap`, NaN where a
reading is stale) and the learners' normalised states (:class:`LearnerState`).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from daemon.config import Config
from policy.targets import TARGET_JOINTS, TargetMap
from policy.training import StateSpace

__all__ = ["PITCH_SENSOR", "GlovePose", "Inputs", "LearnerState", "learned_targets",
           "target_map"]

PITCH_SENSOR = {18: 16, 22: 20}  # CyberGlove wrist pitch (flexion/extension), 0-based


@dataclass
class Inputs:
    """Latest values from the device tasks, with the monotonic time each was measured."""

    emg_diff: float = 0.0
    biceps: float = 0.0
    triceps: float = 0.0
    emg_t: float = -math.inf
    roll: float = math.nan
    roll_t: float = -math.inf
    pitch: float = math.nan
    fingers: float = math.nan
    glove_t: float = -math.inf


@dataclass(frozen=True)
class GlovePose:
    """Which CyberGlove sensors give the training arm's pose: the wrist pitch, and the
    finger sensors averaged into one flexion."""

    pitch: int
    fingers: tuple[int, ...]

    @classmethod
    def from_config(cls, cfg: Config) -> GlovePose:
        return cls(PITCH_SENSOR[cfg.glove.sensors], tuple(cfg.targets.finger_sensors))

    def read_into(self, inputs: Inputs, angles: np.ndarray, t: float) -> None:
        """Store one glove record's pose (NaN for a sensor the record lacks)."""
        inputs.pitch = float(angles[self.pitch]) if angles.size > self.pitch else math.nan
        inputs.fingers = (float(np.mean(angles[list(self.fingers)]))
                          if angles.size > max(self.fingers) else math.nan)
        inputs.glove_t = t


def target_map(cfg: Config) -> TargetMap:
    """The pose → target map of ``cfg.targets`` with the configured joint limits."""
    t = cfg.targets
    return TargetMap(
        limits={j: cfg.joint_limits(j) for j in TARGET_JOINTS},
        wrist_flex_offset=t.wrist_flex_offset,
        wrist_flex_gain=t.wrist_flex_gain,
        roll_offset=t.roll_offset,
        finger_closed_rad=t.finger_closed_rad,
        hand_open_rad=t.hand_open_rad,
        hand_closed_rad=t.hand_closed_rad,
    )


def learned_targets(targets_map: TargetMap, joints: Sequence[str], inputs: Inputs, now: float,
                    stale_s: float) -> np.ndarray:
    """Targets of the learned ``joints`` from the training arm, NaN where a reading is older
    than ``stale_s`` or unknown."""
    glove_ok = now - inputs.glove_t <= stale_s
    roll_ok = now - inputs.roll_t <= stale_s
    mapped = targets_map.map_one(
        inputs.pitch if glove_ok else math.nan, inputs.roll if roll_ok else math.nan,
        inputs.fingers if glove_ok else math.nan)
    return np.array([mapped.get(j, math.nan) for j in joints])


class LearnerState:
    """The learners' normalised states <emg_diff, elbow, elbow_vel, theta_j>, one row per
    learned joint, as the offline replay builds them (:class:`StateSpace`)."""

    def __init__(self, space: StateSpace, joints: Sequence[str]) -> None:
        self.space = space
        self._lo = np.array([space.joints[j][0] for j in joints])
        self._hi = np.array([space.joints[j][1] for j in joints])
        self._x = np.empty((len(joints), 4))  # reused every tick (the coder clips)

    def of(self, emg_diff: float, elbow: float, elbow_vel: float, positions: np.ndarray,
           seen: np.ndarray) -> np.ndarray:
        """The states for one tick; a joint not ``seen`` (its reply missed) sits mid-range.
        The array is reused: encode it before the next call."""
        x = self._x
        x[:, :3] = self.space.fixed_inputs(np.array([emg_diff]), np.array([elbow]),
                                           np.array([elbow_vel]))[0]
        x[:, 3] = np.where(seen, (positions - self._lo) / (self._hi - self._lo), 0.5)
        return x
