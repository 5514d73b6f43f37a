"""The fakes for a daemon configuration: an arm, EMG and glove fed by one virtual person."""

from __future__ import annotations

import time
from collections.abc import Mapping
from typing import Any, Protocol

from drivers.sim.person import VirtualPerson

from .arm import FakeArm
from .device import Clock, Sleep
from .streams import FakeEmg, FakeGlove

__all__ = ["fakes_from_config"]


class _ConfigLike(Protocol):
    """What :func:`fakes_from_config` reads of ``daemon.config.Config`` (drivers must not
    import the daemon)."""

    arm: Any
    emg: Any
    glove: Any

    def joint_limits(self, name: str) -> tuple[float, float]: ...

    def velocity_bound(self, name: str) -> float: ...


def fakes_from_config(cfg: _ConfigLike, person: VirtualPerson, *, realtime: bool = True,
                      clock: Clock = time.monotonic, sleep: Sleep | None = None,
                      start_t: float | None = None, emg_rate_hz: float = 2000.0,
                      start: Mapping[str, float] | None = None, watch_elbow: bool = True,
                      latency_s: float = 0.0005) -> tuple[FakeArm, FakeEmg, FakeGlove]:
    """An arm, EMG and glove for ``cfg``, fed by ``person`` (the daemon passes
    ``daemon.devices.simulated.person_for(cfg, seed)``).

    Joints in ``cfg.arm.joints`` order with the configured limits and velocity bounds, each
    starting mid-range unless ``start`` names its angle. EMG on the configured biceps/triceps
    slots with the roll of ``emg.wrist_imu``; glove with ``glove.sensors`` at
    ``glove.rate_hz``. EMG and glove share ``start_t`` (default: the clock now), so they
    show the same movement at the same clock time. With ``watch_elbow`` the person watches
    the fake arm's elbow (closed loop, as in the demonstration generator).
    """
    names = tuple(cfg.arm.joints.names())
    limits = [cfg.joint_limits(j) for j in names]
    lo = [a for a, _ in limits]
    hi = [b for _, b in limits]
    start = dict(start or {})
    unknown = set(start) - set(names)
    if unknown:
        raise ValueError(f"start: unknown joint(s) {sorted(unknown)}")
    p0 = [start.get(j, 0.5 * (a + b)) for j, (a, b) in zip(names, limits, strict=True)]
    arm = FakeArm(names, lo, hi, [cfg.velocity_bound(j) for j in names], p0, clock=clock,
                  sleep=sleep, latency_s=latency_s,
                  horizon_s=getattr(cfg.arm, "lookahead_s", None))
    t0 = float(clock()) if start_t is None else float(start_t)
    slots = {s: "biceps" for s in cfg.emg.biceps} | {s: "triceps" for s in cfg.emg.triceps}
    elbow_error = None
    if watch_elbow and "elbow" in names:
        e = arm.index("elbow")

        def elbow_error(pt: float) -> float:
            return float(person.intended_elbow(pt)) - float(arm.positions[e])

    emg = FakeEmg(person, slots, rate_hz=emg_rate_hz, clock=clock, sleep=sleep, start_t=t0,
                  realtime=realtime, roll_slot=cfg.emg.wrist_imu, elbow_error=elbow_error)
    glove = FakeGlove(person, n_sensors=cfg.glove.sensors, rate_hz=cfg.glove.rate_hz,
                      clock=clock, sleep=sleep, start_t=t0, realtime=realtime)
    return arm, emg, glove
