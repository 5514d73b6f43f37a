"""Reactive baseline controller (paper §IV): offline stand-in for direct teleoperation.

It observes the target angle θ*_j and commands the velocity that moves the joint towards it as
fast as the velocity bound allows, without overshooting within one control step of length dt.
It assumes the target is known, so it is only a yardstick for the learned policies.
"""

from __future__ import annotations

import numpy as np

__all__ = ["reactive_velocity"]


def reactive_velocity(target, position, bound, dt: float):
    """Velocity [rad/s] ``clip((target − position)/dt, −bound, bound)``, element-wise.

    ``target``/``position`` [rad] and ``bound`` [rad/s] broadcast together (``bound`` may be
    per joint). A non-finite target or position gives 0 for that element. Scalars in → float
    out; any array in → array out. ``dt`` must be finite and > 0 and ``bound`` finite and
    >= 0 (these are configuration, so a bad value raises ValueError rather than hiding).
    """
    dt = float(dt)
    if not (np.isfinite(dt) and dt > 0.0):
        raise ValueError(f"dt must be finite and > 0, got {dt!r}")
    b = np.asarray(bound, dtype=np.float64)
    if not np.all(np.isfinite(b) & (b >= 0.0)):
        raise ValueError(f"bound must be finite and >= 0, got {bound!r}")
    t = np.asarray(target, dtype=np.float64)
    p = np.asarray(position, dtype=np.float64)
    with np.errstate(over="ignore", invalid="ignore"):
        # A finite error can still overflow to ±inf over a small dt; the clip handles it.
        v = np.clip((t - p) / dt, -b, b)
    v = np.where(np.isfinite(t) & np.isfinite(p) & np.isfinite(v), v, 0.0)
    if v.ndim or any(isinstance(x, np.ndarray) for x in (target, position, bound)):
        return v
    return float(v)
