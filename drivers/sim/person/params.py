"""The virtual person's parameters, and the hash streams of its random quantities."""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

__all__ = ["PersonParams"]

# Hash streams (fixed forever: changing one changes every simulated person).
S_PERIOD, S_AMP, S_RISE, S_TOP, S_LOWER = 1, 2, 3, 4, 5
S_TOP_P, S_TOP_LEN, S_BOT_P, S_BOT_LEN = 6, 7, 8, 9
S_POSE_GAIN = 20  # + joint index
S_CONST = 100  # per-person constants: index selects which
S_GAIN = 200  # + slot: sensor gain
S_NOISE = 1000  # + 2*slot (+1): EMG noise uniforms
S_CUE = 300  # + 0/1/2: reaction, effort, antagonist of the k-th cue heard


@dataclass(frozen=True)
class PersonParams:
    """Parameters of the virtual person (ranges are (low, high) of a uniform draw)."""

    # Curl schedule
    lead_in_s: float = 1.0  # rest before the first curl [s]
    period: tuple[float, float] = (3.0, 6.0)  # base period per cycle [s]
    amplitude: tuple[float, float] = (0.8, 1.0)  # peak normalised flexion per cycle
    rise_fraction: tuple[float, float] = (0.36, 0.44)  # rise (and lower) share of the period
    top_fraction: tuple[float, float] = (0.04, 0.10)  # hold at the top, share of the period
    top_pause_p: float = 0.12  # chance of an extra hold at the top
    top_pause_s: tuple[float, float] = (1.0, 2.5)
    bottom_pause_p: float = 0.25  # chance of an extra rest at the bottom
    bottom_pause_s: tuple[float, float] = (1.5, 4.0)
    # Intended robot elbow [rad] (Bento elbow 2.737–3.942: 8 % margins each side)
    elbow_extended: float = 2.833
    elbow_flexed: float = 3.846
    # EMG
    velocity_scale: float = 2.0  # elbow velocity per unit drive the person expects [rad/s]
    feedback_gain: float = 2.0  # drive per radian of elbow error when watching [1/rad]
    cocontraction: float = 0.04  # baseline activation of both muscles
    cocontraction_gain: float = 0.10  # extra co-contraction per unit |drive|
    mvc_volts: float = 3.0e-4  # mean rectified surface EMG at full activation [V]
    baseline_volts: float = 3.0e-6  # mean rectified electrode/amplifier noise at rest [V]
    sensor_gain: tuple[float, float] = (0.85, 1.15)  # per-sensor gain spread
    # Following instructions (calibration)
    reaction_s: tuple[float, float] = (0.25, 0.45)  # from a cue to acting on it [s]
    task_ramp_s: float = 0.4  # time to reach a new activation level [s]
    mvc_effort: tuple[float, float] = (0.92, 1.0)  # activation of a maximal contraction
    mvc_antagonist: tuple[float, float] = (0.05, 0.15)  # antagonist co-activation meanwhile
    # Training-arm pose [rad]
    pitch_extended: float = -0.70
    pitch_flexed: float = 0.80
    roll_extended: float = -0.75  # pronated
    roll_flexed: float = 0.75  # supinated
    lag_s: tuple[float, float] = (0.10, 0.25)  # human lag behind the elbow [s]
    pose_gain: tuple[float, float] = (0.92, 1.08)  # per-cycle gain of each pose signal
    tremor_hz: tuple[float, float] = (8.0, 12.0)
    tremor_rad: float = 0.006  # amplitude of each of the two tremor sines
    drift_hz: tuple[float, float] = (0.01, 0.06)
    drift_rad: float = 0.025  # amplitude of each of the two drift sines

    def __post_init__(self) -> None:
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            vals = v if isinstance(v, tuple) else (v,)
            if not all(math.isfinite(x) for x in vals):
                raise ValueError(f"PersonParams.{f.name}: must be finite, got {v!r}")
            if isinstance(v, tuple) and (len(v) != 2 or v[0] > v[1]):
                raise ValueError(f"PersonParams.{f.name}: must be (low, high), got {v!r}")
        if self.period[0] <= 0:
            raise ValueError("PersonParams.period: must be > 0")
        if 2 * self.rise_fraction[1] + self.top_fraction[1] >= 1.0:
            raise ValueError("PersonParams: rise, top and lower fractions leave no rest")
        if self.velocity_scale <= 0 or self.mvc_volts <= 0:
            raise ValueError("PersonParams: velocity_scale and mvc_volts must be > 0")
        if min(self.cocontraction, self.cocontraction_gain, self.baseline_volts) < 0:
            raise ValueError("PersonParams: co-contraction and baseline must be >= 0")
        if self.reaction_s[0] < 0 or self.task_ramp_s <= 0:
            raise ValueError("PersonParams: reaction_s must be >= 0 and task_ramp_s > 0")
        for name in ("mvc_effort", "mvc_antagonist"):
            lo, hi = getattr(self, name)
            if not 0.0 <= lo <= hi <= 1.0:
                raise ValueError(f"PersonParams.{name}: must lie within [0, 1]")
