"""The learners as the configuration describes them, and weights files checked against it.

`policy/` knows nothing of the configuration; this module turns `Config` into the tile coder,
hyper-parameters (with the update form, ``policy.update``) and state ranges, and refuses a
weights file whose learners were made for a different tile coder, state space, set of joints,
update form, learning tick or action hold: the daemon never moves on weights it cannot vouch
for.

Why the update form must match: the form decides what the learners' state means when learning
goes on from a file (the normalised form keeps the critic for a true-online update and bounds
sigma, so the same weights explore differently), and a file must say how it was made. Every
file records the form's description (``update_form``) and its hyper-parameters (the
normalised form's ``update``, ``td_rate`` and ``sigma_max`` among them); a file of the other
form is refused, naming both.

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
from daemon.config import Config, ConfigError
from policy.acrl import ARRAY_NAMES, UPDATE_FORMS, AcrlParams, LearnerBank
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
    params = _params(p, coder.n_active)
    joints = tuple(p.joints)
    space = StateSpace(elbow=cfg.joint_limits("elbow"),
                       elbow_velocity=cfg.velocity_bound("elbow"),
                       joints={j: cfg.joint_limits(j) for j in joints})
    bounds = {j: cfg.velocity_bound(j) for j in joints}
    return LearnerSetup(joints, coder, params, space, bounds, cfg.daemon.tick_s,
                        cfg.daemon.action_hold_s)


def _params(p: Any, m: int) -> AcrlParams:
    """The hyper-parameters of `policy.update`'s form, from the [policy] section."""
    if p.update == "paper":
        return AcrlParams.from_scaled(m, p.gamma, p.lambda_, p.alpha_v, p.alpha_mu,
                                      p.alpha_sigma_ratio, p.sigma_c, p.sigma_min,
                                      p.trace_cutoff)
    if p.normalised_sigma_max < p.sigma_min:
        raise ConfigError(f"policy.normalised_sigma_max: {p.normalised_sigma_max!r} is below "
                          f"policy.sigma_min ({p.sigma_min!r})")
    return AcrlParams.from_scaled(m, p.gamma, p.lambda_, p.normalised_alpha_v,
                                  p.normalised_alpha_mu, p.alpha_sigma_ratio, p.sigma_c,
                                  p.sigma_min, p.trace_cutoff, update=p.update,
                                  td_rate=p.normalised_td_rate,
                                  sigma_max=p.normalised_sigma_max)


def save(path: str | Path, setup: LearnerSetup, bank: LearnerBank,
         training: dict[str, Any]) -> None:
    """Write the learners atomically with everything needed to check them on load."""
    if bank.n_learners != len(setup.joints):
        raise ValueError("a weights file holds one learner per joint (one run)")
    meta = {**setup.describe(), "hyper_parameters": setup.params.describe(),
            "update_form": setup.params.form, "tick_s": setup.tick_s,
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


def _check_form(path: str | Path, meta: dict[str, Any], setup: LearnerSetup) -> None:
    """Refuse weights of another update form (see the module docstring), naming both."""
    have, want = meta.get("update_form"), setup.params.form
    if have == want:
        return
    names = {form: name for name, form in UPDATE_FORMS.items()}
    if have in names:
        raise WeightsError(f"{path}: trained with policy.update = {names[have]!r} ({have}), "
                           f"this configuration has {setup.params.update!r} ({want}): "
                           f"retrain, or set policy.update = {names[have]!r}")
    raise WeightsError(f"{path}: update form {have!r} is not one this version knows; this "
                       f"configuration has policy.update = {setup.params.update!r} ({want})")


def load(path: str | Path, setup: LearnerSetup) -> tuple[LearnerBank, dict[str, Any]]:
    """Learners from a weights file that matches `setup` (tile coder, state ranges, joints,
    update form, tick and action hold); WeightsError names the problem."""
    shape = (len(setup.joints), setup.coder.memory)
    arrays, meta = load_weights(path, expect=_dotted(setup.describe()),
                                arrays={name: shape for name in ARRAY_NAMES})
    _check_form(path, meta, setup)
    _check_timing(path, meta, setup)
    bank = setup.new_bank()
    bank.load_arrays(arrays)
    return bank, meta
