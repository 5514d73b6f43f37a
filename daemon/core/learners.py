"""The learners as the configuration describes them, and weights files checked against it.

`policy/` knows nothing of the configuration; this module turns `Config` into the tile coder,
hyper-parameters and state ranges, and refuses a weights file whose learners were made for a
different tile coder, state space, set of joints, learning tick or action hold: the daemon
never moves on weights it cannot vouch for.

Why the timing must match: every weights file records the ``daemon.tick_s`` and
``daemon.action_hold_s`` it was trained with (``tick_s``, ``action_hold_s``; every version of
:func:`save` has written them). The learners' temporal scales are per tick, not per second:
the discount γ and the traces' γλ decay apply once a tick, the actor's exploration is shaped by
how long an action is held, and the policy learned which velocity to command given a state
sampled at that rate (its lag and the elbow velocity it sees). With another tick or hold the
same weights describe a different controller, so loading them is refused, naming both values.
A file that lacks the fields was not written by :func:`save` and is refused too.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from daemon import version_info
from daemon.config import Config
from policy.acrl import ARRAY_NAMES, UPDATE_FORM, AcrlParams, LearnerBank
from policy.tiles import TileCoder
from policy.training import StateSpace
from policy.weights import WeightsError, load_weights, save_weights


@dataclass(frozen=True)
class LearnerSetup:
    joints: tuple[str, ...]
    coder: TileCoder
    params: AcrlParams
    space: StateSpace
    bounds: dict[str, float]
    tick_s: float
    hold_s: float

    def new_bank(self, runs: int = 1) -> LearnerBank:
        return LearnerBank(runs * len(self.joints), self.coder.memory, self.coder.n_active)

    def describe(self) -> dict[str, Any]:
        """What a weights file must agree with before its learners may act."""
        return {"joints": list(self.joints), "tiles": self.coder.describe(),
                "state": self.space.describe()}


def setup_from_config(cfg: Config) -> LearnerSetup:
    p = cfg.policy
    coder = TileCoder(tilings=p.tilings, resolutions=tuple(p.resolutions), memory=p.memory,
                      n_inputs=4, hash_seed=p.hash_seed)
    params = AcrlParams.from_scaled(coder.n_active, p.gamma, p.lambda_, p.alpha_v, p.alpha_mu,
                                    p.alpha_sigma_ratio, p.sigma_c, p.sigma_min,
                                    p.trace_cutoff)
    joints = tuple(p.joints)
    space = StateSpace(elbow=cfg.joint_limits("elbow"),
                       elbow_velocity=cfg.velocity_bound("elbow"),
                       joints={j: cfg.joint_limits(j) for j in joints})
    bounds = {j: cfg.velocity_bound(j) for j in joints}
    return LearnerSetup(joints, coder, params, space, bounds, cfg.daemon.tick_s,
                        cfg.daemon.action_hold_s)


def save(path: str | Path, setup: LearnerSetup, bank: LearnerBank,
         training: dict[str, Any]) -> None:
    """Write the learners atomically with everything needed to check them on load."""
    if bank.n_learners != len(setup.joints):
        raise ValueError("a weights file holds one learner per joint (one run)")
    meta = {**setup.describe(), "hyper_parameters": setup.params.describe(),
            "update_form": UPDATE_FORM, "tick_s": setup.tick_s,
            "action_hold_s": setup.hold_s, "training": training,
            "software": version_info()}
    save_weights(path, bank.arrays(setup.params), meta)


def _dotted(d: dict[str, Any], prefix: str = "") -> dict[str, Any]:
    """Nested expectations as dotted keys, so a mismatch names the exact parameter."""
    out: dict[str, Any] = {}
    for k, v in d.items():
        key = f"{prefix}{k}"
        if isinstance(v, dict) and v:
            out.update(_dotted(v, key + "."))
        else:
            out[key] = v
    return out


def _check_timing(path: str | Path, meta: dict[str, Any], setup: LearnerSetup) -> None:
    """Refuse weights trained with another tick or action hold (see the module docstring)."""
    problems = []
    for key, config_key, want in (("tick_s", "daemon.tick_s", setup.tick_s),
                                  ("action_hold_s", "daemon.action_hold_s", setup.hold_s)):
        have = meta.get(key)
        if have is None:
            problems.append(f"records no {key} (the {config_key} it was trained with), so it "
                            f"cannot be checked against this configuration's {want!r} s")
        elif isinstance(have, bool) or not isinstance(have, int | float):
            problems.append(f"{key} is {have!r}, not a time in seconds")
        # JSON round-trips floats exactly; the tolerance only forgives arithmetic noise.
        elif not math.isclose(have, want, rel_tol=1e-9, abs_tol=0.0):
            problems.append(f"trained with {config_key} = {float(have)!r} s, this "
                            f"configuration has {want!r} s")
    if problems:
        raise WeightsError(f"{path}: " + "; ".join(problems) + ": retrain")


def load(path: str | Path, setup: LearnerSetup) -> tuple[LearnerBank, dict[str, Any]]:
    """Learners from a weights file that matches `setup` (tile coder, state ranges, joints,
    update form, tick and action hold); WeightsError names the problem."""
    shape = (len(setup.joints), setup.coder.memory)
    arrays, meta = load_weights(path, expect=_dotted(setup.describe()),
                                arrays={name: shape for name in ARRAY_NAMES})
    if meta.get("update_form") != UPDATE_FORM:
        raise WeightsError(f"{path}: update form {meta.get('update_form')!r} is not this "
                           f"version's ({UPDATE_FORM!r})")
    _check_timing(path, meta, setup)
    bank = setup.new_bank()
    bank.load_arrays(arrays)
    return bank, meta
