"""The virtual person (see :mod:`drivers.sim.person`): EMG of the control arm, the
instructions it follows, and the training arm's pose, all following its curl schedule
(:mod:`.curl`).

EMG
---
Neural drive (normalised EMG difference the person aims for), optionally watching the robot
elbow (visual feedback, ``e = θe* − θe_robot``)::

    u = clip(θ̇e* / velocity_scale + feedback_gain · e, −1, 1)

``velocity_scale`` is the elbow velocity the person expects per unit of drive (the elbow gain
of the proportional controller). Muscle activations (0..1), with co-contraction
``c = cocontraction + cocontraction_gain·|u|`` on both muscles so that ``a_BI − a_TRI = u``::

    a_BI = clip(max(u, 0) + c, 0, 1)        a_TRI = clip(max(−u, 0) + c, 0, 1)

Raw EMG of a sensor on muscle M in slot s, with ξ_s(t) ~ N(0, 1) (hashed from seed, slot and
time) and a per-sensor gain ``g_s ~ U(sensor_gain)``::

    x_s(t) = g_s · sqrt((a_M(t) · mvc_volts)² + baseline_volts²) · sqrt(π/2) · ξ_s(t)     [V]

so that the mean rectified value is ``g_s sqrt((a_M mvc_volts)² + baseline_volts²)``: with
the configuration's default normalisation (``emg.rest`` 0, ``emg.mvc`` = ``mvc_volts``) the
smoothed, normalised level of a sensor is ≈ ``g_s a_M`` and the EMG difference ≈ ``u`` (≈ ±0.8
at the peak of a brisk 3 s curl).

Amplitudes are those of surface EMG at the skin, as a Delsys Trigno delivers them (volts, no
gain to undo): ``mvc_volts`` = 0.3 mV mean rectified (≈ 0.38 mV RMS) at full activation and
``baseline_volts`` = 3 µV at complete rest (electrode, skin and amplifier noise), so the
co-contraction of a curl at rest is ~12 µV and a strong contraction a few tenths of a mV.
Sources: Konrad, *The ABC of EMG* (Noraxon, 2005), "EMG amplifier": unamplified surface EMG
"between a few microvolt and 2-3 millivolt"; De Luca, "The use of surface electromyography in
biomechanics", J. Appl. Biomech. 13 (1997) 135-163: 0-10 mV peak-to-peak, 0-1.5 mV RMS;
the Trigno sensors' EMG input range is 11 or 22 mV (Delsys MAN-039-1-1, data-mode tables), so
nothing here clips.

Instructions (calibration)
--------------------------
The person can be told what to do with the control arm, as a clinician tells them during
``bento-lfd calibrate emg``: :meth:`VirtualPerson.hear` takes a cue line such as
``"[cue biceps] Contract your biceps ..."`` heard at person time ``t`` (tags ``rest``,
``biceps``, ``triceps``, ``relax``; other text is ignored). After a reaction time
``ρ_k ~ U(reaction_s)`` the muscles move, over ``task_ramp_s`` (smoothstep), from the level
they were at to the task's: rest → both at 0 (baseline noise only); a muscle → that muscle at
``e_k ~ U(mvc_effort)`` and the antagonist at ``U(mvc_antagonist)``; relax → back to the curl's
activation. The EMG is then a pure function of (seed, t, the cues heard); the training arm's
pose is unaffected.

Training-arm pose
-----------------
Each pose signal follows the elbow with a human lag ``L_j ~ U(lag_s)`` and a per-cycle gain
``γ_{j,k} ~ U(pose_gain)``: ``q_j(t) = clip(γ_{j,k} q(t − L_j), 0, 1)`` (k the cycle at
``t − L_j``). Tremor ``T_j(t)`` is two sines at ``f ~ U(tremor_hz)`` and ``f + U(0.3, 0.9)``
Hz (amplitude ``tremor_rad`` each, so they beat) and drift ``W_j(t)`` is two sines at
``U(drift_hz)`` (amplitude ``drift_rad`` each)::

    wrist pitch  = pitch_extended + (pitch_flexed − pitch_extended) q_p + T_p + W_p
    wrist roll   = roll_extended + (roll_flexed − roll_extended) sin(π q_r / 2) + T_r + W_r
    finger i     = open_i + (closed_i − open_i) S((q_f − 0.1) / 0.7) + T_f + W_f,i
    wrist yaw    = T_y + W_y

(S the clipped smoothstep 3x² − 2x³). Signs: pitch > 0 is wrist flexion, roll > 0 is
supination (zero at the neutral pose), finger flexion > 0 closes the hand. So the wrist flexes,
supinates and the hand closes as the elbow flexes; it extends, pronates and opens as the elbow
extends (the paper's curl). Glove angles come in CyberGlove order (18 sensors: thumb roll, MCP,
IP, abduction, index MCP, PIP, middle MCP, PIP, middle–index abduction, ring MCP, PIP,
ring–middle abduction, pinky MCP, PIP, pinky–ring abduction, palm arch, wrist pitch, wrist
yaw; the 22-sensor layout adds the DIPs ≈ 0.7·PIP). With the default target map
(wrist_flex = π + pitch, wrist_rot = 2π − (π + roll), hand from the index/middle MCP/PIP mean)
the robot targets sweep about π−0.7…π+0.8 (wrist_flex), π−0.75…π+0.75 (wrist_rot) and
3.1…4.15 (hand), inside the Bento limits.
"""

from __future__ import annotations

import math
import re
import threading
from collections.abc import Sequence
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from drivers.cyberglove.protocol import SENSORS_18, SENSORS_22

from .curl import Curl, CurlSchedule
from .hashed_random import between, hashed_normal_streams, hashed_uniform, time_key
from .params import S_CONST, S_CUE, S_GAIN, S_NOISE, S_POSE_GAIN, PersonParams

__all__ = ["CUE_TASKS", "GLOVE_18", "GLOVE_22", "MUSCLES", "TASKS", "Activation", "Pose",
           "VirtualPerson"]

MUSCLES = ("biceps", "triceps")
#: What the control arm can be told to do (:meth:`VirtualPerson.hear`): go on curling, rest
#: completely, or contract one muscle as hard as possible.
TASKS = ("curl", "rest", "biceps", "triceps")
#: Cue tags understood, and the task each asks for ("relax": the calibration is over).
CUE_TASKS = {"rest": "rest", "biceps": "biceps", "triceps": "triceps", "relax": "curl"}
_CUE = re.compile(r"\[cue ([a-z]+)\]")

#: CyberGlove sensor names in record order: the codec's tables (reference §B.4).
GLOVE_18 = SENSORS_18
GLOVE_22 = SENSORS_22

# Open and closed angle [rad] of each hand sensor of GLOVE_22 except the wrist (DIPs follow
# PIPs); abductions and the thumb roll move less and in the opposite sense.
_HAND_OPEN_CLOSED: dict[str, tuple[float, float]] = {
    "thumb_roll": (0.20, 0.60), "thumb_mcp": (0.10, 0.70), "thumb_ip": (0.10, 0.80),
    "thumb_abduction": (0.50, 0.20),
    "index_mcp": (0.10, 1.30), "index_pip": (0.12, 1.40), "index_dip": (0.08, 0.98),
    "middle_mcp": (0.10, 1.30), "middle_pip": (0.12, 1.40), "middle_dip": (0.08, 0.98),
    "middle_index_abduction": (0.25, 0.05),
    "ring_mcp": (0.10, 1.25), "ring_pip": (0.12, 1.35), "ring_dip": (0.08, 0.95),
    "ring_middle_abduction": (0.20, 0.05),
    "pinky_mcp": (0.10, 1.20), "pinky_pip": (0.12, 1.30), "pinky_dip": (0.08, 0.90),
    "pinky_ring_abduction": (0.30, 0.05), "palm_arch": (0.05, 0.40),
}


def _smoothstep(x: np.ndarray) -> np.ndarray:
    x = np.clip(x, 0.0, 1.0)
    return x * x * (3.0 - 2.0 * x)


class Activation(NamedTuple):
    """Muscle activation envelopes in [0, 1]."""

    biceps: np.ndarray
    triceps: np.ndarray


class Pose(NamedTuple):
    """Training-arm pose [rad]: wrist pitch (flexion > 0), roll (supination > 0, 0 at
    neutral), yaw, and the glove's joint angles (…, n_sensors) in CyberGlove order."""

    wrist_pitch: np.ndarray
    wrist_roll: np.ndarray
    wrist_yaw: np.ndarray
    glove: np.ndarray


@dataclass(frozen=True)
class _Cue:
    heard: float  # person time the cue was heard [s]
    start: float  # when the person starts acting on it [s]
    task: str
    target: tuple[float, float] | None  # (biceps, triceps) activation; None: the curl's
    prev: tuple[float, float] | None  # the activation when it takes over; None: the curl's


# Pose signal indices (lags, gains, tremor and drift streams).
_PITCH, _ROLL, _FINGERS, _YAW = 0, 1, 2, 3


class VirtualPerson:
    """A seeded virtual person; every method is a pure function of (seed, t).

    Methods accept scalars or arrays of times of any shape and return arrays of that shape
    (EMG and glove outputs add a trailing channel axis).
    """

    def __init__(self, seed: int, params: PersonParams | None = None) -> None:
        self.seed = int(seed)
        self.params = params or PersonParams()
        p = self.params
        c = self._constants(64)
        # per pose signal j: lag, tremor f1, f2, phases, drift f1, f2, phases
        self._lag = between(c[0:4], p.lag_s)
        self._tremor_f = between(c[4:8], p.tremor_hz)
        self._tremor_f2 = self._tremor_f + between(c[8:12], (0.3, 0.9))
        self._tremor_ph = 2 * math.pi * c[12:20].reshape(2, 4)
        self._drift_f = between(c[20:28], p.drift_hz).reshape(2, 4)
        self._drift_ph = 2 * math.pi * c[28:36].reshape(2, 4)
        # per-finger drift phase (22 sensors) so the hand sensors do not move in lockstep
        self._finger_drift_ph = 2 * math.pi * c[36:58]
        self._gains: dict[int, float] = {}
        self._lock = threading.Lock()  # guards the instructions heard
        #: The curl cycles every output follows.
        self.schedule = CurlSchedule(self.seed, self.params)
        self._cues: tuple[_Cue, ...] = ()  # instructions heard, in time order

    # -- randomness ------------------------------------------------------------------------

    def _constants(self, n: int) -> np.ndarray:
        return hashed_uniform(self.seed, S_CONST, np.arange(n))

    def sensor_gain(self, slot: int) -> float:
        """The gain of the sensor in ``slot`` (fixed per seed and slot)."""
        gain = self._gains.get(slot)
        if gain is None:
            u = hashed_uniform(self.seed, S_GAIN + int(slot), np.zeros(1, np.int64))[0]
            gain = self._gains[slot] = float(between(np.asarray(u), self.params.sensor_gain))
        return gain

    # -- curl --------------------------------------------------------------------------------

    def curl(self, t: np.ndarray | float) -> Curl:
        """Cycle, phase, normalised flexion q(t) and q̇(t) at times ``t`` [s]."""
        return self.schedule.curl(t)

    def intended_elbow(self, t: np.ndarray | float) -> np.ndarray:
        """The robot elbow angle the person intends [rad]."""
        p = self.params
        return p.elbow_extended + self.curl(t).flexion * (p.elbow_flexed - p.elbow_extended)

    def intended_elbow_velocity(self, t: np.ndarray | float) -> np.ndarray:
        """The robot elbow velocity the person intends [rad/s]."""
        p = self.params
        return self.curl(t).flexion_rate * (p.elbow_flexed - p.elbow_extended)

    # -- EMG ---------------------------------------------------------------------------------

    def feedforward(self, t: np.ndarray | float) -> np.ndarray:
        """Open-loop drive before clipping: intended elbow velocity / ``velocity_scale``."""
        return self.intended_elbow_velocity(t) / self.params.velocity_scale

    def closed_loop_drive(self, feedforward: np.ndarray | float,
                          elbow_error: np.ndarray | float | None = None) -> np.ndarray:
        """``clip(feedforward + feedback_gain · elbow_error, −1, 1)`` (error may be None)."""
        u = np.asarray(feedforward, dtype=np.float64)
        if elbow_error is not None:
            u = u + self.params.feedback_gain * np.asarray(elbow_error, dtype=np.float64)
        return np.clip(u, -1.0, 1.0)

    def drive(self, t: np.ndarray | float,
              elbow_error: np.ndarray | float | None = None) -> np.ndarray:
        """Neural drive u in [−1, 1]: the EMG difference the person aims for.

        Open loop (``elbow_error=None``) it is the intended elbow velocity over
        ``velocity_scale``; watching the robot, ``elbow_error`` = intended − robot elbow [rad]
        (broadcast against ``t``) adds ``feedback_gain · error``.
        """
        return self.closed_loop_drive(self.feedforward(t), elbow_error)

    def muscle_activation(self, drive: np.ndarray | float) -> Activation:
        """Biceps/triceps envelopes for a drive u (``biceps − triceps = u`` unless clipped)."""
        p = self.params
        u = np.clip(np.asarray(drive, dtype=np.float64), -1.0, 1.0)
        co = p.cocontraction + p.cocontraction_gain * np.abs(u)  # >= 0 (validated)
        return Activation(np.minimum(np.maximum(u, 0.0) + co, 1.0),
                          np.minimum(np.maximum(-u, 0.0) + co, 1.0))

    def activation(self, t: np.ndarray | float,
                   elbow_error: np.ndarray | float | None = None) -> Activation:
        """Muscle activation envelopes (0..1) at ``t``; see :meth:`drive` for the feedback."""
        return self.muscle_activation(self.drive(t, elbow_error))

    @staticmethod
    def _check_sensors(sensors: Sequence[tuple[int, str]]) -> list[tuple[int, str]]:
        out = []
        for slot, muscle in sensors:
            if muscle not in MUSCLES:
                raise ValueError(f"sensor in slot {slot}: muscle must be one of {MUSCLES}, "
                                 f"got {muscle!r}")
            out.append((int(slot), muscle))
        return out

    def emg_noise(self, t: np.ndarray | float, sensors: Sequence[tuple[int, str]]) -> np.ndarray:
        """Unit-variance noise times each sensor's gain, shape ``t.shape + (len(sensors),)``.

        Depends on (seed, slot, sample time rounded to 1 ns) only.
        """
        sens = self._check_sensors(sensors)
        ta = np.asarray(t, dtype=np.float64)
        key = time_key(ta.ravel())
        gains = np.array([self.sensor_gain(slot) for slot, _ in sens])
        out = gains * hashed_normal_streams(self.seed, [S_NOISE + 2 * slot for slot, _ in sens],
                                            key)
        return out.reshape((*ta.shape, len(sens)))

    def emg_volts(self, activation: Activation, noise: np.ndarray,
                  sensors: Sequence[tuple[int, str]]) -> np.ndarray:
        """Raw EMG [V] from envelopes (shape S) and :meth:`emg_noise` (shape S + (C,))."""
        p = self.params
        column = [MUSCLES.index(m) for _, m in self._check_sensors(sensors)]
        a = np.stack(np.broadcast_arrays(*activation), axis=-1)[..., column]
        # sqrt(pi/2) turns the Gaussian's std into its mean absolute value
        return np.sqrt((a * p.mvc_volts) ** 2 + p.baseline_volts ** 2) * (
            math.sqrt(math.pi / 2.0) * noise)

    def raw_emg(self, t: np.ndarray | float, sensors: Sequence[tuple[int, str]],
                elbow_error: np.ndarray | float | None = None) -> np.ndarray:
        """Raw EMG [V] per sensor at times ``t``: shape ``t.shape + (len(sensors),)``.

        ``sensors`` is a list of (slot, muscle) pairs, muscle "biceps" or "triceps"; several
        sensors may share a muscle. Open loop unless ``elbow_error`` is given. Follows the
        instructions heard (:meth:`hear`).
        """
        act = self.instructed(t, self.activation(t, elbow_error))
        return self.emg_volts(act, self.emg_noise(t, sensors), sensors)

    # -- instructions ----------------------------------------------------------------------

    @property
    def cues(self) -> tuple[tuple[float, str], ...]:
        """(time the person starts acting, task) of every instruction heard."""
        return tuple((c.start, c.task) for c in self._cues)

    def hear(self, text: str, t: float) -> str | None:
        """Hear a cue line at person time ``t``: ``[cue rest|biceps|triceps|relax] ...``.
        Returns the task it asks for, or None for text with no known cue (ignored)."""
        m = _CUE.search(text)
        task = CUE_TASKS.get(m.group(1)) if m else None
        if task is not None:
            self.instruct(task, t)
        return task

    def instruct(self, task: str, t: float) -> None:
        """Be told at person time ``t`` to do ``task`` (one of :data:`TASKS`) from now on.
        Instructions come in time order."""
        if task not in TASKS:
            raise ValueError(f"task must be one of {TASKS}, got {task!r}")
        t = float(t)
        if not math.isfinite(t):
            raise ValueError("the time of an instruction must be finite")
        p = self.params
        with self._lock:
            cues = self._cues
            k = len(cues)
            u = hashed_uniform(self.seed, S_CUE, np.arange(3 * k, 3 * k + 3))
            start = t + float(between(u[0], p.reaction_s))
            if cues and start < cues[-1].start:
                if t < cues[-1].heard:
                    raise ValueError(f"instructions come in time order: t = {t:g} s is "
                                     f"before the last one ({cues[-1].heard:g} s)")
                start = cues[-1].start  # a quicker reaction cannot overtake the last cue
            effort = float(between(u[1], p.mvc_effort))
            other = float(between(u[2], p.mvc_antagonist))
            target = {"rest": (0.0, 0.0), "biceps": (effort, other),
                      "triceps": (other, effort)}.get(task)
            # Where the muscles are when this cue takes over: the last task's level then, or
            # (after curling) the curl's own activation at each instant, feedback included.
            prev = None
            if cues and cues[-1].task != "curl":
                at = self.instructed(np.array([start]), self.activation(np.array([start])))
                prev = (float(at.biceps[0]), float(at.triceps[0]))
            self._cues = (*cues, _Cue(t, start, task, target, prev))

    def instructed(self, t: np.ndarray | float, act: Activation) -> Activation:
        """The activation ``act`` (what the curl asks for at ``t``) as the instructions heard
        change it."""
        cues = self._cues
        if not cues:
            return act
        ta = np.asarray(t, dtype=np.float64)
        bi, tri = (np.array(np.broadcast_to(a, ta.shape), dtype=np.float64) for a in act)
        starts = np.array([c.start for c in cues])
        k = np.searchsorted(starts, ta, side="right") - 1
        ramp = self.params.task_ramp_s
        for j in np.unique(k[k >= 0]):
            c = cues[int(j)]
            sel = k == j
            w = _smoothstep((ta[sel] - c.start) / ramp)
            for out, i in ((bi, 0), (tri, 1)):
                here = out[sel]  # what the curl asks for now
                prev = here if c.prev is None else c.prev[i]
                goal = here if c.target is None else c.target[i]
                out[sel] = prev + (goal - prev) * w
        return Activation(bi, tri)

    # -- training-arm pose -------------------------------------------------------------------

    def _tremor(self, j: int, t: np.ndarray) -> np.ndarray:
        """Physiological tremor of pose signal ``j`` [rad]: two close 8–12 Hz sines."""
        a = self.params.tremor_rad
        w = 2.0 * math.pi * t
        return a * (np.sin(w * self._tremor_f[j] + self._tremor_ph[0, j])
                    + np.sin(w * self._tremor_f2[j] + self._tremor_ph[1, j]))

    def _drift(self, j: int, t: np.ndarray, phase: float = 0.0) -> np.ndarray:
        """Slow drift of pose signal ``j`` [rad]."""
        a = self.params.drift_rad
        w = 2.0 * math.pi * t
        return a * (np.sin(w * self._drift_f[0, j] + self._drift_ph[0, j] + phase)
                    + np.sin(w * self._drift_f[1, j] + self._drift_ph[1, j] + phase))

    def _lagged_flexion(self, j: int, t: np.ndarray) -> np.ndarray:
        c = self.curl(t - self._lag[j])
        k = np.maximum(c.cycle, 0)
        gain = between(hashed_uniform(self.seed, S_POSE_GAIN + j, k), self.params.pose_gain)
        return np.clip(gain * c.flexion, 0.0, 1.0)

    def wrist_pitch(self, t: np.ndarray | float) -> np.ndarray:
        """Training-wrist pitch [rad], flexion > 0 (the glove's wrist pitch sensor)."""
        p = self.params
        ta = np.asarray(t, dtype=np.float64)
        q = self._lagged_flexion(_PITCH, ta)
        return (p.pitch_extended + (p.pitch_flexed - p.pitch_extended) * q
                + self._tremor(_PITCH, ta) + self._drift(_PITCH, ta))

    def wrist_roll(self, t: np.ndarray | float) -> np.ndarray:
        """Training-wrist roll [rad], supination > 0, zero at the neutral pose (the IMU)."""
        p = self.params
        ta = np.asarray(t, dtype=np.float64)
        q = self._lagged_flexion(_ROLL, ta)
        return (p.roll_extended + (p.roll_flexed - p.roll_extended) * np.sin(0.5 * math.pi * q)
                + self._tremor(_ROLL, ta) + self._drift(_ROLL, ta))

    def wrist_yaw(self, t: np.ndarray | float) -> np.ndarray:
        """Training-wrist yaw (radial/ulnar deviation) [rad]: tremor and drift only."""
        ta = np.asarray(t, dtype=np.float64)
        return self._tremor(_YAW, ta) + self._drift(_YAW, ta)

    def hand_closure(self, t: np.ndarray | float) -> np.ndarray:
        """Normalised hand closure in [0, 1] (0 open, 1 fist) before tremor and drift."""
        ta = np.asarray(t, dtype=np.float64)
        return _smoothstep((self._lagged_flexion(_FINGERS, ta) - 0.1) / 0.7)

    def glove(self, t: np.ndarray | float, n_sensors: int = 18) -> np.ndarray:
        """Glove joint angles [rad], shape ``t.shape + (n_sensors,)``, CyberGlove order
        (:data:`GLOVE_18` or :data:`GLOVE_22`); wrist pitch and yaw included."""
        names = {18: GLOVE_18, 22: GLOVE_22}.get(n_sensors)
        if names is None:
            raise ValueError(f"n_sensors must be 18 or 22, got {n_sensors!r}")
        ta = np.asarray(t, dtype=np.float64)
        flat = ta.ravel()
        s = self.hand_closure(flat)
        tremor = self._tremor(_FINGERS, flat)
        out = np.empty((flat.size, len(names)))
        for i, name in enumerate(names):
            if name == "wrist_pitch":
                out[:, i] = self.wrist_pitch(flat)
            elif name == "wrist_yaw":
                out[:, i] = self.wrist_yaw(flat)
            else:
                lo, hi = _HAND_OPEN_CLOSED[name]
                gi = GLOVE_22.index(name)
                drift = self._drift(_FINGERS, flat, self._finger_drift_ph[gi])
                out[:, i] = lo + (hi - lo) * s + tremor + drift
        return out.reshape((*ta.shape, len(names)))

    def finger_flexion(self, t: np.ndarray | float,
                       sensors: Sequence[str] = ("index_mcp", "index_pip", "middle_mcp",
                                                 "middle_pip")) -> np.ndarray:
        """Mean flexion [rad] of the named glove sensors (default index/middle MCP and PIP)."""
        g = self.glove(t, 22)
        idx = [GLOVE_22.index(s) for s in sensors]
        return g[..., idx].mean(axis=-1)

    def pose(self, t: np.ndarray | float, n_sensors: int = 18) -> Pose:
        """The whole training-arm pose at ``t``."""
        g = self.glove(t, n_sensors)
        names = GLOVE_18 if n_sensors == 18 else GLOVE_22
        return Pose(g[..., names.index("wrist_pitch")], self.wrist_roll(t),
                    g[..., names.index("wrist_yaw")], g)
