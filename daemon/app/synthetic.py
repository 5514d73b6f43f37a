"""Synthetic Phase I demonstrations from the virtual person (``bento-lfd simulate demonstration``).

:func:`generate_demonstration` simulates the recording phase at tick rate, in process:

1. The virtual person (:mod:`drivers.sim.person`) curls both arms. Its raw EMG, at the full
   EMG rate on the configured biceps/triceps slots, goes sample by sample through
   :class:`policy.emg.EmgPipeline` (rectify, smooth with ``emg.tau``, normalise with the default
   ``emg.rest``/``emg.mvc``, biceps − triceps). A calibration file is not used: the person's
   EMG is scaled to the default normalisation.
2. At each tick the latest EMG difference drives the simulated robot elbow by
   :func:`policy.emg.elbow_velocity` (``elbow.gain``, ``elbow.deadband``, the elbow's velocity
   bound), integrated over the tick and clamped to the elbow limits; the elbow starts
   mid-range. The person watches the robot elbow: the error intended − robot elbow at a tick
   feeds their drive until the next tick, so the elbow follows the intended curl.
3. The training arm's pose at the tick (glove wrist pitch, wrist IMU roll, glove finger
   flexion of ``targets.finger_sensors``) is mapped by :class:`policy.targets.TargetMap` to
   the targets of ``policy.joints``.
4. The measured joint columns are what Phase I teleoperation achieves: the reactive
   controller (:func:`policy.reactive.reactive_velocity`) moves each joint toward its target
   within its velocity bound, integrated and clamped to the limits, starting at the first
   target.

Row k holds the state read at tick k (time k·tick_s): EMG difference, elbow angle, the elbow
velocity achieved over the previous tick, targets and measured joint angles. Deterministic in
(cfg, seconds, seed).
"""

from __future__ import annotations

import math

import numpy as np

from daemon.config import Config
from daemon.core.inputs import target_map
from daemon.devices.simulated import person_for
from policy.demonstration import Demonstration
from policy.emg import EmgNormalisation, EmgPipeline, elbow_velocity
from policy.reactive import reactive_velocity
from policy.targets import TARGET_JOINTS

__all__ = ["generate_demonstration"]

WARM_UP_S = 0.25  # EMG processed before t = 0 so the smoother starts in steady state


def generate_demonstration(cfg: Config, seconds: float, seed: int,
                           emg_rate_hz: float = 2000.0) -> Demonstration:
    """A synthetic Phase I demonstration of ``seconds`` at ``cfg.daemon.tick_s`` per row."""
    seconds = float(seconds)
    emg_rate_hz = float(emg_rate_hz)
    dt = cfg.daemon.tick_s
    if not (math.isfinite(seconds) and seconds >= dt):
        raise ValueError(f"seconds must be at least one tick ({dt} s), got {seconds!r}")
    if not (math.isfinite(emg_rate_hz) and emg_rate_hz * dt >= 1.0):
        raise ValueError(f"emg_rate_hz must give at least one sample per tick, "
                         f"got {emg_rate_hz!r}")
    joints = list(cfg.policy.joints)
    for j in joints:
        if j not in TARGET_JOINTS:
            raise ValueError(f"policy.joints: no training-arm target for {j!r} "
                             f"(the virtual person demonstrates {', '.join(TARGET_JOINTS)})")
    n_glove = cfg.glove.sensors
    for s in cfg.targets.finger_sensors:
        if s >= n_glove:
            raise ValueError(f"targets.finger_sensors: sensor {s} does not exist on a "
                             f"{n_glove}-sensor glove")

    person = person_for(cfg, seed)
    n_ticks = math.floor(seconds / dt + 1e-9) + 1
    t = np.arange(n_ticks) * dt

    # EMG sample times n / rate from the warm-up to the last tick, and where each tick's
    # block (t_{k-1}, t_k] ends (tick 0's block is the warm-up).
    n0 = -round(WARM_UP_S * emg_rate_hz)
    n1 = math.floor(float(t[-1]) * emg_rate_hz + 1e-9)
    ts = np.arange(n0, n1 + 1) / emg_rate_hz
    ends = np.searchsorted(ts, t, side="right")
    sensors = [(s, "biceps") for s in cfg.emg.biceps] + [(s, "triceps") for s in cfg.emg.triceps]
    nb = len(cfg.emg.biceps)
    pipe = EmgPipeline(len(sensors), range(nb), range(nb, len(sensors)),
                       EmgNormalisation.uniform(len(sensors), cfg.emg.rest, cfg.emg.mvc),
                       cfg.emg.tau)
    feedforward = person.feedforward(ts)  # the open-loop part of the drive, every sample
    noise = person.emg_noise(ts, sensors)  # the expensive part, once for all samples
    intended = person.intended_elbow(t)

    # Training-arm pose at the ticks → targets.
    pose = person.pose(t, n_glove)
    fingers = pose.glove[:, list(cfg.targets.finger_sensors)]
    all_targets = target_map(cfg).map(pose.wrist_pitch, pose.wrist_roll, fingers)
    targets = np.stack([all_targets[j] for j in joints])  # (J, T)
    j_lo = np.array([cfg.joint_limits(j)[0] for j in joints])
    j_hi = np.array([cfg.joint_limits(j)[1] for j in joints])
    j_bound = np.array([cfg.velocity_bound(j) for j in joints])

    e_lo, e_hi = cfg.joint_limits("elbow")
    e_bound = cfg.velocity_bound("elbow")
    gain, deadband = cfg.elbow.gain, cfg.elbow.deadband

    emg_diff = np.empty(n_ticks)
    elbow = np.empty(n_ticks)
    elbow_vel = np.empty(n_ticks)
    measured = np.empty((len(joints), n_ticks))
    pos = 0.5 * (e_lo + e_hi)
    vel = 0.0
    joint_pos = np.clip(targets[:, 0], j_lo, j_hi)
    error = 0.0  # the person starts watching the robot at t = 0
    diff = 0.0
    start = 0
    for k in range(n_ticks):
        end = int(ends[k])
        if end > start:
            act = person.muscle_activation(
                person.closed_loop_drive(feedforward[start:end], error))
            diff = float(pipe.process(person.emg_volts(act, noise[start:end], sensors))[-1])
            start = end
        emg_diff[k] = diff
        elbow[k] = pos
        elbow_vel[k] = vel
        measured[:, k] = joint_pos
        # Commands of this tick, applied until the next one.
        error = intended[k] - pos
        new = min(max(pos + elbow_velocity(diff, gain, deadband, e_bound) * dt, e_lo), e_hi)
        vel = (new - pos) / dt
        pos = new
        joint_pos = np.clip(
            joint_pos + reactive_velocity(targets[:, k], joint_pos, j_bound, dt) * dt,
            j_lo, j_hi)

    return Demonstration(
        t=t, emg_diff=emg_diff, elbow=elbow, elbow_vel=elbow_vel,
        targets={j: targets[i] for i, j in enumerate(joints)},
        measured={j: measured[i] for i, j in enumerate(joints)},
        source=f"synthetic demonstration (seed {seed}, {seconds:g} s)",
    )
