"""Learning as in the paper: 45 minutes of replayed experience on a 5-minute demonstration,
tested on a different 2-minute demonstration (issue "Must show")."""

import numpy as np
import pytest

from daemon.app.synthetic import generate_demonstration
from daemon.config import Config, from_mapping
from daemon.core.learners import setup_from_config
from policy.evaluation import evaluate
from policy.training import Replay, train


@pytest.fixture(scope="module")
def demos() -> tuple:
    cfg = Config()
    return generate_demonstration(cfg, 300.0, seed=11), generate_demonstration(cfg, 120.0, seed=12)


@pytest.fixture(scope="module")
def trained(demos: tuple) -> tuple:
    setup = setup_from_config(Config())
    demo, held_out = demos
    bank = setup.new_bank()
    replay = Replay(demo, setup.joints, setup.space, setup.coder, setup.params, bank,
                    setup.tick_s, setup.hold_s, setup.bounds, seed=3)
    result = train(replay, 45.0, 120.0)
    ev = evaluate(held_out, setup.joints, bank, setup.coder, setup.params, setup.space,
                  setup.bounds, setup.tick_s, setup.hold_s)
    return setup, result, ev


def test_learning_curve_falls_steadily(trained: tuple) -> None:
    setup, result, _ = trained
    mean = result.curve[:, :, 0]          # (windows, joints)
    assert mean.shape == (23, 3)           # 22.5 two-minute windows of 45 min
    for k, joint in enumerate(setup.joints):
        curve = mean[:, k]
        assert curve[-1] < curve[0] / 5, joint
        # Steady: every later window stays well below the first, and the second half of
        # training is better than the first half.
        assert curve[1:].max() < curve[0], joint
        assert curve[len(curve) // 2:].mean() < curve[: len(curve) // 2].mean(), joint


def test_greedy_error_on_held_out_demonstration(trained: tuple) -> None:
    _, _, ev = trained
    for joint, s in ev.summary().items():
        assert s.acrl_greedy_mae < 0.1, (joint, s)
        assert s.reactive_mae < 0.1, (joint, s)
        assert np.isfinite(s.acrl_mae)


def test_training_is_reproducible_with_a_seed() -> None:
    cfg = Config()
    setup = setup_from_config(cfg)
    demo = generate_demonstration(cfg, 30.0, seed=1)
    curves = []
    for _ in range(2):
        replay = Replay(demo, setup.joints, setup.space, setup.coder, setup.params,
                        setup.new_bank(), setup.tick_s, setup.hold_s, setup.bounds, seed=42)
        curves.append(train(replay, 3.0, 60.0).curve)
    np.testing.assert_array_equal(curves[0], curves[1])
    other = Replay(demo, setup.joints, setup.space, setup.coder, setup.params,
                   setup.new_bank(), setup.tick_s, setup.hold_s, setup.bounds, seed=43)
    assert not np.array_equal(train(other, 3.0, 60.0).curve, curves[0])


def test_the_normalised_update_learns_in_a_third_of_the_experience(demos: tuple) -> None:
    """policy.update = "normalised" (issue 14) after 15 minutes: on the paper's form the last
    two-minute window of training is 0.084-0.134 rad and the held-out greedy error 0.07-0.10
    (10 seeds); the option's were at most 0.074 and 0.080 in the same 10 seeds."""
    setup = setup_from_config(from_mapping({"policy": {"update": "normalised"}}))
    assert setup.params.update == "normalised"
    demo, held_out = demos
    bank = setup.new_bank()
    replay = Replay(demo, setup.joints, setup.space, setup.coder, setup.params, bank,
                    setup.tick_s, setup.hold_s, setup.bounds, seed=3)
    result = train(replay, 15.0, 120.0)
    ev = evaluate(held_out, setup.joints, bank, setup.coder, setup.params, setup.space,
                  setup.bounds, setup.tick_s, setup.hold_s)
    for k, (joint, s) in enumerate(ev.summary().items()):
        assert result.curve[-1, k, 0] < 0.08, joint
        assert s.acrl_greedy_mae < 0.085, (joint, s)
