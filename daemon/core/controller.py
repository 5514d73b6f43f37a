"""What one learning tick does, in every mode: the control law between inputs and the gate.

The controller is synchronous and owns no I/O: the runtime hands it the latest inputs (EMG
difference, training-arm targets, the arm reading) and sends what it returns through the
safety gate to the arm. Per tick (40 ms):

* the elbow follows proportional EMG control (paper §II, all modes);
* the learned joints (wrist flexion, wrist rotation, hand):
  - `record` (Phase I): teleoperated toward the training arm's targets by the reactive
    controller; no learning;
  - `learn` (online ACRL): the learners' held actions move the joints, and each learner is
    updated with reward `-|target - angle|` whenever its target is known;
  - `deploy` (Phase III): the learned policies' mean actions move the joints; with
    `policy.deploy_learning` the actions are sampled and learning continues where targets
    exist;
* joints that nobody controls (the shoulder) are held.

Actions are drawn on their own clock (the 75 ms action hold, `draw_actions`) from the policy
at the latest tick's state, and paired in the update with the mean and sigma they were drawn
from, exactly as in the offline trainer (`policy.training`).
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass, field

import numpy as np

from daemon.config import Config
from daemon.core.learners import LearnerSetup
from daemon.core.safety import GateResult, SafetyGate
from policy.acrl import LearnerBank
from policy.emg import elbow_velocity
from policy.reactive import reactive_velocity
from policy.targets import TargetMap

PITCH_SENSOR = {18: 16, 22: 20}  # CyberGlove wrist pitch (flexion/extension), 0-based


class Mode(enum.StrEnum):
    RECORD = "record"
    LEARN = "learn"
    DEPLOY = "deploy"


MODE_NAMES = ("record", "learn", "deploy")  # the recording's `mode` column holds the index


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


@dataclass
class TickOutput:
    commands_in: np.ndarray        # (N,) before the gate, rad/s
    gate: GateResult               # .out: what goes to the arm
    targets: np.ndarray            # (J,) learned joints' targets, NaN where unknown
    actions: np.ndarray            # (J,) held actions (learn/deploy) or reactive commands
    learned: bool                  # an ACRL update ran this tick
    elbow_vel: float
    emg_age_s: float


@dataclass
class Controller:
    cfg: Config
    setup: LearnerSetup
    gate: SafetyGate
    targets_map: TargetMap
    mode: Mode = Mode.RECORD
    bank: LearnerBank | None = None
    seed: int = 0
    names: tuple[str, ...] = field(init=False)

    def __post_init__(self) -> None:
        self.names = self.cfg.arm.joints.names()
        self.elbow = self.names.index("elbow")
        self.learned = np.array([self.names.index(j) for j in self.setup.joints])
        n_l = len(self.setup.joints)
        self._lo = np.array([self.setup.space.joints[j][0] for j in self.setup.joints])
        self._hi = np.array([self.setup.space.joints[j][1] for j in self.setup.joints])
        self._bounds = np.array([self.setup.bounds[j] for j in self.setup.joints])
        self._rng = np.random.Generator(np.random.PCG64(self.seed))
        self.pitch_sensor = PITCH_SENSOR[self.cfg.glove.sensors]
        self.action = np.zeros(n_l)
        self.action_mu = np.zeros(n_l)
        self.action_sigma = np.ones(n_l)
        self.mu = np.zeros(n_l)
        self.sigma = np.ones(n_l)
        self._x_prev: np.ndarray | None = None
        self._seen_prev = np.ones(n_l, dtype=bool)  # each learner's previous state was known
        self._x = np.empty((n_l, 4))  # the learners' normalised states (the coder clips)
        sp = self.setup.space
        self._ranges = ((sp.emg[0], sp.emg[1] - sp.emg[0]),
                        (sp.elbow[0], sp.elbow[1] - sp.elbow[0]),
                        (-sp.elbow_velocity, 2.0 * sp.elbow_velocity))
        self._have_action = False
        self.updates = 0

    # -- mode --------------------------------------------------------------------------------

    @property
    def acting(self) -> bool:
        """Learners drive the learned joints (learn, deploy)."""
        return self.mode in (Mode.LEARN, Mode.DEPLOY)

    @property
    def learning(self) -> bool:
        return self.mode is Mode.LEARN or (self.mode is Mode.DEPLOY
                                           and self.cfg.policy.deploy_learning)

    @property
    def sampling(self) -> bool:
        return self.learning

    def set_mode(self, mode: Mode, bank: LearnerBank | None = None) -> None:
        """Switch at a tick boundary; the caller has already stopped motion."""
        if mode in (Mode.LEARN, Mode.DEPLOY):
            if bank is not None:
                self.bank = bank
            if self.bank is None:
                raise ValueError(f"mode {mode}: no learners (load weights or learn first)")
            self.bank.reset_traces(self.setup.params)
        self.mode = mode
        self._x_prev = None
        self._have_action = False
        self.action[...] = 0.0

    # -- the tick ----------------------------------------------------------------------------

    def targets(self, inputs: Inputs, now: float) -> np.ndarray:
        """Targets of the learned joints from the training arm, NaN where stale or unknown."""
        stale = self.cfg.safety.target_stale_s
        glove_ok = now - inputs.glove_t <= stale
        roll_ok = now - inputs.roll_t <= stale
        mapped = self.targets_map.map_one(
            inputs.pitch if glove_ok else math.nan, inputs.roll if roll_ok else math.nan,
            inputs.fingers if glove_ok else math.nan)
        return np.array([mapped.get(j, math.nan) for j in self.setup.joints])

    def tick(self, now: float, positions: np.ndarray, velocities: np.ndarray,
             arm_age_s: float, inputs: Inputs, faulted: bool, hold: bool = False) -> TickOutput:
        """One tick; `hold` commands zero everywhere (the tick of a mode switch)."""
        n = len(self.names)
        cmd = np.zeros(n)
        emg_age = now - inputs.emg_t
        if hold:
            targets = self.targets(inputs, now)
            result = self.gate.gate(cmd, positions, arm_age_s=arm_age_s, emg_age_s=emg_age,
                                    faulted=faulted)
            return TickOutput(cmd, result, targets, np.zeros(len(self.setup.joints)), False,
                              float(velocities[self.elbow]), emg_age)
        e = self.cfg.elbow
        cmd[self.elbow] = elbow_velocity(inputs.emg_diff, e.gain, e.deadband,
                                         self.cfg.velocity_bound("elbow"))
        targets = self.targets(inputs, now)
        pos_l = positions[self.learned]
        learned = False
        if self.mode is Mode.RECORD:
            known = np.isfinite(targets)
            act = np.where(known, reactive_velocity(np.where(known, targets, pos_l), pos_l,
                                                    self._bounds, self.setup.tick_s), 0.0)
            cmd[self.learned] = act
        else:
            learned = self._learn_and_act(positions, velocities, targets, arm_age_s, faulted,
                                          inputs)
            act = self.action.copy()
            # The policies' state includes the EMG: when it is stale, stop them too.
            emg_fresh = emg_age <= self.cfg.safety.emg_stale_s
            cmd[self.learned] = self.action if (self._have_action and emg_fresh) else 0.0
        result = self.gate.gate(cmd, positions, arm_age_s=arm_age_s, emg_age_s=emg_age,
                                faulted=faulted)
        return TickOutput(cmd, result, targets, act, learned,
                          float(velocities[self.elbow]), emg_age)

    def _learn_and_act(self, positions: np.ndarray, velocities: np.ndarray,
                       targets: np.ndarray, arm_age_s: float, faulted: bool,
                       inputs: Inputs) -> bool:
        bank = self.bank
        assert bank is not None
        if not (arm_age_s <= self.cfg.safety.arm_stale_s) or faulted:
            # No trustworthy state: nothing to learn from, and motion is stopped by the gate.
            self._x_prev = None
            return False
        pos_l = positions[self.learned]
        # A joint whose reply was missed this tick reads NaN: that learner's state and
        # reward are unknown, so it neither learns from this tick nor from the next (whose
        # previous state this would be). A NaN reward would poison its weights for good.
        seen = np.isfinite(pos_l) & bool(np.isfinite(positions[self.elbow])
                                         and np.isfinite(velocities[self.elbow]))
        x = self._x
        x[:, 0], x[:, 1], x[:, 2] = self._fixed_inputs(inputs.emg_diff, positions[self.elbow],
                                                       velocities[self.elbow])
        x[:, 3] = np.where(seen, (pos_l - self._lo) / (self._hi - self._lo), 0.5)
        feats = self.setup.coder.encode(x)
        learned = False
        if self.learning and self._x_prev is not None and self._have_action:
            # Each learner learns only from ticks where its own target is known.
            known = np.isfinite(targets) & seen & self._seen_prev
            if known.any():
                reward = np.where(known, -np.abs(np.where(known, targets, 0.0)
                                                 - np.where(known, pos_l, 0.0)), 0.0)
                bank.update(self._x_prev, feats, reward, self.action, self.action_mu,
                            self.action_sigma, self.setup.params, mask=known)
                self.updates += 1
                learned = True
        self._x_prev = feats
        self._seen_prev = seen
        self.mu, self.sigma = bank.policy(feats, self.setup.params)
        if not self._have_action:
            self.draw_actions()
        return learned

    def _fixed_inputs(self, emg: float, elbow: float, elbow_vel: float) -> tuple[float, ...]:
        """`StateSpace.fixed_inputs` for one state, in scalars (the per-tick path)."""
        out = []
        for v, (lo, span) in zip((emg, elbow, elbow_vel), self._ranges, strict=True):
            u = (v - lo) / span
            out.append(min(max(u, 0.0), 1.0) if math.isfinite(u) else 0.5)
        return tuple(out)

    def draw_actions(self) -> None:
        """The action hold's clock: a new action per learner from the latest tick's policy."""
        if not self.acting:
            return
        if self.sampling:
            self.action = self.mu + self.sigma * self._rng.standard_normal(len(self.mu))
        else:
            self.action = self.mu.copy()
        self.action_mu = self.mu.copy()
        self.action_sigma = self.sigma.copy()
        self._have_action = True
