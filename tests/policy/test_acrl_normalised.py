"""The normalised update form: its compiled kernels against the dense reference, its three
changes one by one, and the paper's form left as it was."""

import dataclasses
import math
import types

import numpy as np
import pytest

from policy.acrl import UPDATE_FORM, UPDATE_FORMS, AcrlParams, LearnerBank
from policy.acrl_reference import ReferenceLearner, reference_replay
from policy.tiles import TileCoder
from policy.training import Replay, StateSpace

CODER = TileCoder()
M = CODER.n_active
NORM = AcrlParams.normalised(M)
PAPER = AcrlParams.paper(M)


def _walk(n: int, seed: int) -> list[tuple]:
    """A slowly wandering state (consecutive states share features), rewards and actions."""
    rng = np.random.default_rng(seed)
    x = rng.random(4)
    steps = []
    for _ in range(n):
        y = np.clip(x + rng.normal(0, 0.02, 4), 0, 1)
        steps.append((CODER.encode(x), CODER.encode(y), -abs(rng.normal()), rng.normal()))
        x = y
    return steps


def test_the_forms_and_their_parameters() -> None:
    assert NORM.update == "normalised" and PAPER.update == "paper"
    assert PAPER.form == UPDATE_FORM and NORM.form == UPDATE_FORMS["normalised"] != UPDATE_FORM
    assert (NORM.alpha_v, NORM.alpha_mu) == pytest.approx((0.5 / M, 0.08 / M))
    assert NORM.alpha_sigma == pytest.approx(0.25 * NORM.alpha_mu)
    assert (NORM.td_rate, NORM.sigma_max) == (0.001, 2.0)
    # The paper's files keep the keys they always had; the option's name its parameters.
    assert set(PAPER.describe()) == {"gamma", "lambda", "alpha_v", "alpha_mu", "alpha_sigma",
                                     "sigma_c", "sigma_min", "trace_cutoff", "update_form"}
    d = NORM.describe()
    assert (d["update"], d["td_rate"], d["sigma_max"], d["update_form"]) == (
        "normalised", 0.001, 2.0, NORM.form)


@pytest.mark.parametrize("kwargs, fragment", [
    ({"update": "fast"}, "update form 'fast'"),
    ({"update": "normalised", "td_rate": 0.0}, "td_rate"),
    ({"update": "normalised", "sigma_max": 0.001}, "sigma_max"),
])
def test_bad_parameters_are_refused(kwargs: dict, fragment: str) -> None:
    with pytest.raises(ValueError, match=fragment):
        AcrlParams(0.96, 0.7, 0.1 / M, 0.02 / M, 0.005 / M, **kwargs)


@pytest.mark.parametrize("seed, cutoff, tol", [(0, 0.0, 1e-9), (1, 1e-8, 1e-8)])
def test_updates_match_the_dense_reference(seed: int, cutoff: float, tol: float) -> None:
    """Every 37th transition is skipped (an unknown target online): the chain breaks there.
    Without a trace cutoff the two agree to rounding (~1e-11 here). With one, the reference
    cuts traces below it every step and the kernel at its renormalisations, which moves the
    normalised actor's larger steps by ~1e-9 over 600 steps."""
    params = dataclasses.replace(NORM, trace_cutoff=cutoff)
    bank = LearnerBank(1, CODER.memory, M)
    ref = ReferenceLearner(CODER.memory, params)
    for i, (x, y, r, a) in enumerate(_walk(600, seed)):
        mu, sigma = bank.policy(x[None], params)
        mu_r, sigma_r = ref.policy(x)
        assert mu[0] == pytest.approx(mu_r, abs=tol)
        assert sigma[0] == pytest.approx(sigma_r, rel=tol)
        learn = i % 37 != 36
        d = bank.update(x[None], y[None], np.array([r]), np.array([a]), mu, sigma, params,
                        mask=np.array([learn]))
        if learn:
            assert d[0] == pytest.approx(ref.update(x, y, r, a, mu_r, sigma_r), abs=10 * tol)
        else:
            ref.skip()
            assert np.isnan(d[0])
    w = bank.arrays(params)
    for name in ("v", "w_mu", "w_sigma"):
        np.testing.assert_allclose(w[name][0], getattr(ref, name), atol=10 * tol, err_msg=name)
    tr = bank.traces(params)
    for name in ("e_v", "e_mu", "e_sigma"):
        np.testing.assert_allclose(tr[name][0], getattr(ref, name), atol=1e-7, err_msg=name)


def test_the_online_step_is_the_same_computation() -> None:
    """`LearnerBank.step`, what the daemon calls each tick, against the reference, with
    learners that do not learn on some ticks."""
    steps = [_walk(300, s) for s in (3, 4)]
    bank = LearnerBank(2, CODER.memory, M)
    refs = [ReferenceLearner(CODER.memory, NORM) for _ in range(2)]
    x0 = np.stack([steps[k][0][0] for k in range(2)])
    mu, sigma = bank.policy(x0, NORM)
    for i in range(300):
        xs = np.stack([steps[k][i][0] for k in range(2)])
        ys = np.stack([steps[k][i][1] for k in range(2)])
        r = np.array([steps[k][i][2] for k in range(2)])
        a = np.array([steps[k][i][3] for k in range(2)])
        learn = np.array([i % 11 != 0, i % 7 != 0])
        want = []
        for k, ref in enumerate(refs):
            m_r, s_r = ref.policy(xs[k])
            assert (mu[k], sigma[k]) == pytest.approx((m_r, s_r), abs=1e-9)
            if learn[k]:
                ref.update(xs[k], ys[k], r[k], a[k], m_r, s_r)
            else:
                ref.skip()
            want.append(ref.policy(ys[k]))
        mu, sigma = bank.step(xs, ys, r, a, mu, sigma, NORM, learn=learn)
        np.testing.assert_allclose(np.stack([mu, sigma], axis=1), want, atol=1e-9)


def test_first_step_by_hand() -> None:
    """All weights zero: delta = r, its RMS after one sample is |r|, so the actor steps on
    sign(delta) = -1; the critic's dutch trace on its first visit is x."""
    bank = LearnerBank(1, CODER.memory, M)
    x, y = CODER.encode([0.1, 0.2, 0.3, 0.4]), CODER.encode([0.9, 0.8, 0.7, 0.6])
    r, a = -0.5, 0.3
    mu, sigma = bank.policy(x[None], NORM)
    assert bank.update(x[None], y[None], np.array([r]), np.array([a]), mu, sigma, NORM)[0] == r
    w = bank.arrays(NORM)
    assert w["v"][0, x] == pytest.approx(np.full(M, NORM.alpha_v * r))
    assert w["w_mu"][0, x] == pytest.approx(np.full(M, -NORM.alpha_mu * a))
    assert w["w_sigma"][0, x] == pytest.approx(np.full(M, -NORM.alpha_sigma * (a**2 - 1)))
    assert not w["v"][0, np.setdiff1d(np.arange(CODER.memory), x)].any()


def test_the_actor_does_not_depend_on_the_reward_scale() -> None:
    """What the RMS normalisation is for: rewards (errors) ten times smaller give the same
    actor, where the paper's actor would step ten times less."""
    def actor(params: AcrlParams, scale: float) -> np.ndarray:
        bank = LearnerBank(1, CODER.memory, M)
        for x, y, r, a in _walk(400, 7):
            mu, sigma = bank.policy(x[None], params)
            bank.update(x[None], y[None], np.array([r * scale]), np.array([a]), mu, sigma,
                        params)
        return bank.arrays(params)["w_mu"][0]

    np.testing.assert_allclose(actor(NORM, 0.1), actor(NORM, 1.0), rtol=1e-6, atol=1e-12)
    ratio = np.linalg.norm(actor(PAPER, 0.1)) / np.linalg.norm(actor(PAPER, 1.0))
    assert ratio < 0.2  # the paper's actor shrinks with the rewards (here ~0.04)


def test_sigma_is_bounded_above_in_the_normalised_form_only() -> None:
    bank = LearnerBank(2, CODER.memory, M)
    x = CODER.encode(np.full((2, 4), 0.5))
    bank.load_arrays({"v": np.zeros((2, 2048)), "w_mu": np.zeros((2, 2048)),
                      "w_sigma": np.stack([np.full(2048, -10.0), np.full(2048, 1e3)])})
    _, sigma = bank.policy(x, NORM)
    assert (sigma[0], sigma[1]) == (0.01, NORM.sigma_max)
    _, sigma = bank.policy(x, PAPER)
    assert sigma[1] == math.exp(20.0)


def test_traces_never_subnormal() -> None:
    bank = LearnerBank(1, CODER.memory, M)
    for x, y, r, a in _walk(3000, 5):
        mu, sigma = bank.policy(x[None], NORM)
        bank.update(x[None], y[None], np.array([r]), np.array([a]), mu, sigma, NORM)
    tiny = np.finfo(np.float64).tiny
    for arr in (bank.data, bank.scal, *bank.traces(NORM).values()):
        a = np.abs(arr[arr != 0])
        assert a.size == 0 or a.min() >= tiny
    assert 51 <= bank.live_n[0] < 1500


def test_reset_traces_breaks_the_chain_and_keeps_the_weights() -> None:
    bank = LearnerBank(1, CODER.memory, M)
    ref = ReferenceLearner(CODER.memory, NORM)
    steps = _walk(200, 9)
    for i, (x, y, r, a) in enumerate(steps):
        if i == 120:
            bank.reset_traces(NORM)
            ref.skip()
            for e in (ref.e_v, ref.e_mu, ref.e_sigma):
                e[...] = 0.0
        mu, sigma = bank.policy(x[None], NORM)
        m_r, s_r = ref.policy(x)
        bank.update(x[None], y[None], np.array([r]), np.array([a]), mu, sigma, NORM)
        ref.update(x, y, r, a, m_r, s_r)
    np.testing.assert_allclose(bank.arrays(NORM)["v"][0], ref.v, atol=1e-8)


def _toy_demo(n: int = 400) -> types.SimpleNamespace:
    t = np.arange(n) * 0.04
    elbow = 3.3 + 0.5 * np.sin(t)
    vel = 0.5 * np.cos(t)
    return types.SimpleNamespace(t=t, emg_diff=np.clip(vel / 2, -1, 1), elbow=elbow,
                                 elbow_vel=vel, targets={"a": 3 + 0.6 * np.sin(t - 0.2),
                                                         "b": 3 - 0.5 * np.sin(t)})


@pytest.mark.parametrize("seed", [0, 123456])
def test_compiled_replay_equals_reference_replay(seed: int) -> None:
    demo = _toy_demo()
    lim = {"a": (1.5, 4.5), "b": (2.0, 4.0)}
    bounds = {"a": 2.0, "b": 1.5}
    space = StateSpace(elbow=(2.7, 3.9), elbow_velocity=2.0, joints=lim)
    bank = LearnerBank(2, CODER.memory, M)
    rp = Replay(demo, ["a", "b"], space, CODER, NORM, bank, 0.04, 0.075, bounds, seed=seed)
    got = rp.run(700).errors
    fixed = space.fixed_inputs(demo.emg_diff, demo.elbow, demo.elbow_vel)
    want = reference_replay(fixed, demo.targets, ["a", "b"], lim, bounds, CODER, NORM, 0.04,
                            0.075, 700, seed)
    np.testing.assert_allclose(got, want, atol=1e-8)
    # And it is not the paper's computation.
    paper = reference_replay(fixed, demo.targets, ["a", "b"], lim, bounds, CODER, PAPER, 0.04,
                             0.075, 700, seed)
    assert np.abs(paper - want).max() > 1e-3


def test_the_paper_form_is_untouched_by_the_option() -> None:
    """The kernels read the paper's eight slots as before; a bank stepped with the paper's
    params equals the paper's reference whatever the option's (unused) parameters."""
    odd = AcrlParams(PAPER.gamma, PAPER.lambda_, PAPER.alpha_v, PAPER.alpha_mu,
                     PAPER.alpha_sigma, td_rate=0.5, sigma_max=0.02)
    assert odd.describe() == PAPER.describe()
    np.testing.assert_array_equal(odd.vector()[:8], PAPER.vector()[:8])
    banks = [LearnerBank(1, CODER.memory, M) for _ in range(2)]
    for x, y, r, a in _walk(300, 2):
        for b, p in zip(banks, (PAPER, odd), strict=True):
            mu, sigma = b.policy(x[None], p)
            b.update(x[None], y[None], np.array([r]), np.array([a]), mu, sigma, p)
    for name in ("v", "w_mu", "w_sigma"):
        assert banks[0].arrays(PAPER)[name].tobytes() == banks[1].arrays(odd)[name].tobytes()
