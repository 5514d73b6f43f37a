"""ACRL learners: Algorithm 1 against a dense reference, sparse lazy traces, vectorisation."""

import math
import types

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from policy.acrl import AcrlParams, LearnerBank
from policy.acrl_reference import ReferenceLearner, reference_replay
from policy.tiles import TileCoder
from policy.training import Replay, StateSpace

CODER = TileCoder()
PARAMS = AcrlParams.paper(CODER.n_active)


def test_paper_hyper_parameters() -> None:
    p = AcrlParams.paper(51)
    assert (p.gamma, p.lambda_) == (0.96, 0.7)
    assert p.alpha_v == pytest.approx(0.1 / 51)
    assert p.alpha_mu == pytest.approx(0.02 / 51)
    assert p.alpha_sigma == pytest.approx(0.25 * 0.02 / 51)
    assert (p.sigma_c, p.sigma_min) == (1.0, 0.01)
    q = AcrlParams.from_scaled(51, 0.96, 0.7, 0.1, 0.02, 0.25, 1.0, 0.01, 1e-8)
    assert q == p


def test_initial_policy_is_zero_mean_unit_sigma() -> None:
    bank = LearnerBank(3, CODER.memory, CODER.n_active)
    feats = CODER.encode(np.random.default_rng(0).random((3, 4)))
    mu, sigma = bank.policy(feats, PARAMS)
    assert np.all(mu == 0.0) and np.all(sigma == 1.0)
    for a in bank.arrays(PARAMS).values():
        assert not a.any()


def _random_steps(n: int, seed: int) -> list[tuple]:
    rng = np.random.default_rng(seed)
    x = rng.random(4)
    steps = []
    for _ in range(n):
        # A slowly wandering state, as the replay produces: consecutive states share features.
        y = np.clip(x + rng.normal(0, 0.02, 4), 0, 1)
        steps.append((CODER.encode(x), CODER.encode(y), -abs(rng.normal()), rng.normal()))
        x = y
    return steps


@pytest.mark.parametrize("seed", [0, 1])
def test_updates_match_the_dense_reference(seed: int) -> None:
    bank = LearnerBank(1, CODER.memory, CODER.n_active)
    ref = ReferenceLearner(CODER.memory, PARAMS)
    for x, y, r, a in _random_steps(600, seed):
        mu, sigma = bank.policy(x[None], PARAMS)
        mu_r, sigma_r = ref.policy(x)
        assert mu[0] == pytest.approx(mu_r, abs=1e-9)
        assert sigma[0] == pytest.approx(sigma_r, rel=1e-9)
        d = bank.update(x[None], y[None], np.array([r]), np.array([a]), mu, sigma, PARAMS)
        d_r = ref.update(x, y, r, a, mu_r, sigma_r)
        assert d[0] == pytest.approx(d_r, abs=1e-9)
    w = bank.arrays(PARAMS)
    np.testing.assert_allclose(w["v"][0], ref.v, atol=1e-9)
    np.testing.assert_allclose(w["w_mu"][0], ref.w_mu, atol=1e-9)
    np.testing.assert_allclose(w["w_sigma"][0], ref.w_sigma, atol=1e-9)
    tr = bank.traces(PARAMS)
    np.testing.assert_allclose(tr["e_v"][0], ref.e_v, atol=1e-7)
    np.testing.assert_allclose(tr["e_mu"][0], ref.e_mu, atol=1e-7)


def test_first_step_is_algorithm_1_by_hand() -> None:
    bank = LearnerBank(1, CODER.memory, CODER.n_active)
    x, y = CODER.encode([0.1, 0.2, 0.3, 0.4]), CODER.encode([0.9, 0.8, 0.7, 0.6])
    r, a = -0.5, 0.3
    mu, sigma = bank.policy(x[None], PARAMS)
    d = bank.update(x[None], y[None], np.array([r]), np.array([a]), mu, sigma, PARAMS)
    assert d[0] == r  # all weights zero: delta = r
    w = bank.arrays(PARAMS)
    m = CODER.n_active
    assert w["v"][0, x] == pytest.approx(np.full(m, PARAMS.alpha_v * r))
    assert w["w_mu"][0, x] == pytest.approx(np.full(m, PARAMS.alpha_mu * r * (a - 0)))
    assert w["w_sigma"][0, x] == pytest.approx(np.full(m, PARAMS.alpha_sigma * r * (a**2 - 1)))
    untouched = np.setdiff1d(np.arange(CODER.memory), x)
    assert not w["v"][0, untouched].any()


def test_traces_never_subnormal() -> None:
    bank = LearnerBank(1, CODER.memory, CODER.n_active)
    steps = _random_steps(3000, 5)
    for x, y, r, a in steps:
        mu, sigma = bank.policy(x[None], PARAMS)
        bank.update(x[None], y[None], np.array([r]), np.array([a]), mu, sigma, PARAMS)
    tiny = np.finfo(np.float64).tiny
    for arr in (bank.data, *bank.traces(PARAMS).values()):
        a = np.abs(arr[arr != 0])
        assert a.size == 0 or a.min() >= tiny
    # Stored scaled traces stay far from the subnormal range too.
    assert bank.scal[0, 0] >= 1e-6
    # The live list is sparse: far fewer than all 2048 weights.
    assert 51 <= bank.live_n[0] < 1500


def test_sigma_floor_and_finite_when_weights_explode() -> None:
    bank = LearnerBank(2, CODER.memory, CODER.n_active)
    x = CODER.encode(np.full((2, 4), 0.5))
    bank.load_arrays({"v": np.zeros((2, 2048)), "w_mu": np.zeros((2, 2048)),
                      "w_sigma": np.stack([np.full(2048, -10.0), np.full(2048, 1e3)])})
    _mu, sigma = bank.policy(x, PARAMS)
    assert sigma[0] == 0.01
    assert math.isfinite(sigma[1])


def test_vectorised_bank_equals_separate_learners() -> None:
    steps = [_random_steps(200, s) for s in (10, 11, 12)]
    bank = LearnerBank(3, CODER.memory, CODER.n_active)
    singles = [LearnerBank(1, CODER.memory, CODER.n_active) for _ in range(3)]
    for i in range(200):
        xs = np.stack([steps[k][i][0] for k in range(3)])
        ys = np.stack([steps[k][i][1] for k in range(3)])
        r = np.array([steps[k][i][2] for k in range(3)])
        a = np.array([steps[k][i][3] for k in range(3)])
        mu, sigma = bank.policy(xs, PARAMS)
        bank.update(xs, ys, r, a, mu, sigma, PARAMS)
        for k, b in enumerate(singles):
            m1, s1 = b.policy(xs[k:k + 1], PARAMS)
            b.update(xs[k:k + 1], ys[k:k + 1], r[k:k + 1], a[k:k + 1], m1, s1, PARAMS)
    w = bank.arrays(PARAMS)
    for k, b in enumerate(singles):
        np.testing.assert_array_equal(w["w_mu"][k], b.arrays(PARAMS)["w_mu"][0])


def _toy_demo(n: int = 400) -> types.SimpleNamespace:
    t = np.arange(n) * 0.04
    elbow = 3.3 + 0.5 * np.sin(t)
    vel = 0.5 * np.cos(t)
    return types.SimpleNamespace(t=t, emg_diff=np.clip(vel / 2, -1, 1), elbow=elbow,
                                 elbow_vel=vel, targets={"a": 3 + 0.6 * np.sin(t - 0.2),
                                                         "b": 3 - 0.5 * np.sin(t)})


@settings(max_examples=5, deadline=None)
@given(st.integers(0, 2**32 - 1))
def test_compiled_replay_equals_reference_replay(seed: int) -> None:
    demo = _toy_demo()
    lim = {"a": (1.5, 4.5), "b": (2.0, 4.0)}
    bounds = {"a": 2.0, "b": 1.5}
    space = StateSpace(elbow=(2.7, 3.9), elbow_velocity=2.0, joints=lim)
    bank = LearnerBank(2, CODER.memory, CODER.n_active)
    rp = Replay(demo, ["a", "b"], space, CODER, PARAMS, bank, 0.04, 0.075, bounds, seed=seed)
    got = rp.run(700).errors
    fixed = space.fixed_inputs(demo.emg_diff, demo.elbow, demo.elbow_vel)
    want = reference_replay(fixed, demo.targets, ["a", "b"], lim, bounds, CODER, PARAMS, 0.04,
                            0.075, 700, seed)
    np.testing.assert_allclose(got, want, atol=1e-8)


def test_replay_in_chunks_equals_one_run() -> None:
    demo = _toy_demo()
    lim = {"a": (1.5, 4.5), "b": (2.0, 4.0)}
    space = StateSpace(elbow=(2.7, 3.9), elbow_velocity=2.0, joints=lim)
    banks = [LearnerBank(2, CODER.memory, CODER.n_active) for _ in range(2)]
    rps = [Replay(demo, ["a", "b"], space, CODER, PARAMS, b, 0.04, 0.075,
                  {"a": 2.0, "b": 2.0}, seed=9) for b in banks]
    # Chunks draw their noise separately, so compare greedy (noise-free) learning replays.
    for rp in rps:
        rp.reset(greedy=True)
    g1 = rps[0].run(600, learn=True, greedy=True).errors
    g2 = np.concatenate([rps[1].run(n, learn=True, greedy=True).errors for n in (1, 99, 250, 250)])
    assert g1.shape == (600, 2)
    np.testing.assert_array_equal(g1, g2)


def test_joints_stay_within_limits_and_velocity_bound() -> None:
    demo = _toy_demo()
    lim = {"a": (2.9, 3.1), "b": (2.0, 4.0)}
    space = StateSpace(elbow=(2.7, 3.9), elbow_velocity=2.0, joints=lim)
    bank = LearnerBank(2, CODER.memory, CODER.n_active)
    rp = Replay(demo, ["a", "b"], space, CODER, PARAMS, bank, 0.04, 0.075,
                {"a": 0.5, "b": 0.5}, seed=1)
    pos = rp.run(2000).positions
    assert pos[:, 0].min() >= 2.9 and pos[:, 0].max() <= 3.1
    step = np.abs(np.diff(pos, axis=0))
    assert step.max() <= 0.5 * 0.04 + 1e-12


def test_warm_up_compiles_the_daemons_per_tick_entry_points() -> None:
    # With a cold numba cache, the first online tick once stalled ~0.8 s compiling these
    # (longer than the CANopen drives' controller watchdog): warm_up must cover them. A
    # fresh process, so that no other test has compiled them already.
    import subprocess
    import sys
    from pathlib import Path

    code = ("from policy import acrl, acrl_normalised as an, tiles; "
            "from policy.training import warm_up; warm_up(); "
            "print(all(k.signatures for k in (acrl.learn_all, acrl.policy_all, acrl.step_all, "
            "acrl.renormalise, an.renormalise_normalised, tiles.encode_many)))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         cwd=Path(__file__).resolve().parents[2], timeout=300)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "True"
