"""Tests for policy.emg: smoothing, normalisation, the pipeline and the elbow map."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from policy.emg import (
    DEFAULT_TAU,
    EmgNormalisation,
    EmgPipeline,
    _pipeline_kernel,
    _smooth_kernel,
    elbow_velocity,
    smooth_rectified,
    warm_up,
)

TAU = DEFAULT_TAU


def reference_smooth(block: np.ndarray, state0: np.ndarray, tau: float) -> np.ndarray:
    """Direct, obviously-correct per-sample recursion."""
    s = np.array(state0, dtype=np.float64)
    out = np.empty(block.shape, dtype=np.float64)
    for i in range(block.shape[0]):
        for k in range(block.shape[1]):
            x = float(block[i, k])
            a = abs(x) if math.isfinite(x) else 0.0
            s[k] = (1.0 - tau) * s[k] + tau * a
            out[i, k] = s[k]
    return out


def reference_diff(block, rest, mvc, biceps, triceps, tau):
    sm = reference_smooth(block, np.zeros(block.shape[1]), tau)
    lev = np.clip((sm - rest) / (mvc - rest), 0.0, 1.0)
    return lev[:, biceps].mean(axis=1) - lev[:, triceps].mean(axis=1)


def make_pipeline(n=6, biceps=(0, 1), triceps=(2, 3), rest=0.0, mvc=1.0, tau=TAU):
    return EmgPipeline(n, list(biceps), list(triceps), EmgNormalisation.uniform(n, rest, mvc), tau)


# --- smoothing ---------------------------------------------------------------------------------


def test_smooth_matches_reference_and_updates_state_in_place():
    rng = np.random.default_rng(1)
    block = rng.normal(0.0, 0.3, size=(200, 5))
    state = rng.uniform(0.0, 0.2, size=5)
    state0 = state.copy()
    out = smooth_rectified(block, state, TAU)
    ref = reference_smooth(block, state0, TAU)
    assert out.dtype == np.float64 and out.shape == block.shape
    np.testing.assert_allclose(out, ref, rtol=1e-12, atol=0.0)
    np.testing.assert_array_equal(state, out[-1])


def test_step_response_reaches_one_minus_decay_power():
    n = np.arange(1, 301)
    out = smooth_rectified(np.ones((300, 1)), np.zeros(1), TAU)[:, 0]
    np.testing.assert_allclose(out, 1.0 - (1.0 - TAU) ** n, rtol=1e-12)
    # A negative step rectifies to the same response.
    neg = smooth_rectified(-np.ones((300, 1)), np.zeros(1), TAU)[:, 0]
    np.testing.assert_array_equal(neg, out)


def test_smooth_empty_block_leaves_state():
    state = np.array([0.25, 0.5])
    out = smooth_rectified(np.empty((0, 2)), state, TAU)
    assert out.shape == (0, 2)
    np.testing.assert_array_equal(state, [0.25, 0.5])


def test_smooth_float32_matches_float64():
    rng = np.random.default_rng(2)
    b32 = rng.normal(size=(50, 3)).astype(np.float32)
    out32 = smooth_rectified(b32, np.zeros(3), TAU)
    out64 = smooth_rectified(b32.astype(np.float64), np.zeros(3), TAU)
    assert out32.dtype == np.float64
    np.testing.assert_array_equal(out32, out64)


def test_smooth_accepts_noncontiguous_readonly_and_integer_blocks():
    rng = np.random.default_rng(3)
    wide = rng.normal(size=(40, 8))
    view = wide[:, ::2]
    view.flags.writeable = False
    ref = reference_smooth(np.ascontiguousarray(view), np.zeros(4), TAU)
    np.testing.assert_allclose(smooth_rectified(view, np.zeros(4), TAU), ref, rtol=1e-12)
    ints = np.arange(-6, 6, dtype=np.int16).reshape(6, 2)
    ref = reference_smooth(ints.astype(float), np.zeros(2), TAU)
    np.testing.assert_allclose(smooth_rectified(ints, np.zeros(2), TAU), ref, rtol=1e-12)


def test_smooth_nonfinite_treated_as_zero():
    block = np.array([[1.0], [np.nan], [np.inf], [-np.inf], [1.0]])
    out = smooth_rectified(block, np.zeros(1), TAU)
    assert np.all(np.isfinite(out))
    np.testing.assert_allclose(out[:, 0], reference_smooth(block, np.zeros(1), TAU)[:, 0])
    assert out[3, 0] == pytest.approx(TAU * (1 - TAU) ** 3)


@pytest.mark.parametrize(
    ("block", "state", "tau", "exc"),
    [
        (np.zeros(3), np.zeros(3), TAU, ValueError),  # 1-D block
        (np.zeros((2, 3)), np.zeros(2), TAU, ValueError),  # state shape
        (np.zeros((2, 3)), np.zeros(3, np.float32), TAU, TypeError),  # state dtype
        (np.zeros((2, 3)), [0.0, 0.0, 0.0], TAU, TypeError),  # state not an array
        (np.zeros((2, 3)), np.zeros(3), 0.0, ValueError),
        (np.zeros((2, 3)), np.zeros(3), 1.5, ValueError),
        (np.zeros((2, 3)), np.zeros(3), math.nan, ValueError),
    ],
)
def test_smooth_validation(block, state, tau, exc):
    with pytest.raises(exc):
        smooth_rectified(block, state, tau)


# --- normalisation -----------------------------------------------------------------------------


def test_normalisation_uniform_and_readonly():
    norm = EmgNormalisation.uniform(4, 0.01, 0.5)
    assert norm.n_channels == 4
    np.testing.assert_array_equal(norm.rest, [0.01] * 4)
    np.testing.assert_array_equal(norm.mvc, [0.5] * 4)
    with pytest.raises(ValueError):
        norm.rest[0] = 1.0
    assert norm == EmgNormalisation.uniform(4, 0.01, 0.5)
    assert norm != EmgNormalisation.uniform(4, 0.01, 0.6)


@pytest.mark.parametrize(
    ("rest", "mvc", "match"),
    [
        ([0.0, 0.1, 0.2], [1.0, 0.1, 1.0], "channel 1"),  # mvc == rest
        ([0.0, 0.1, 0.2], [1.0, 1.0, 0.1], "channel 2"),  # mvc < rest
        ([0.0, math.nan], [1.0, 1.0], "channel 1"),
        ([0.0, 0.0], [math.inf, 1.0], "channel 0"),
        ([-0.1, 0.0], [1.0, 1.0], "channel 0"),
        ([0.0, 0.0], [1.0, 1.0, 1.0], "shape"),
        ([], [], "non-empty"),
        ([[0.0]], [[1.0]], "1-D"),
    ],
)
def test_normalisation_validation_names_channel(rest, mvc, match):
    with pytest.raises(ValueError, match=match):
        EmgNormalisation(np.array(rest), np.array(mvc))


def test_normalisation_from_recordings():
    rng = np.random.default_rng(4)
    rest = rng.normal(0.0, 0.01, size=(4000, 2))
    mvc = rng.normal(0.0, 0.5, size=(4000, 2))
    mvc[100, 0] = 50.0  # one spike must not set the MVC level
    norm = EmgNormalisation.from_recordings(rest, mvc)
    # E|N(0, σ)| = σ·sqrt(2/π)
    np.testing.assert_allclose(norm.rest, 0.01 * math.sqrt(2 / math.pi), rtol=0.05)
    assert np.all(norm.mvc > 0.5 * math.sqrt(2 / math.pi))
    assert np.all(norm.mvc < 0.6)
    with pytest.raises(ValueError, match="channel 1"):
        EmgNormalisation.from_recordings(rest, np.c_[mvc[:, 0], rest[:, 1] * 0.0])


def test_normalisation_clips_at_zero_and_one():
    pipe = make_pipeline(n=2, biceps=[0], triceps=[1], rest=0.2, mvc=0.6, tau=1.0)
    # tau = 1: no smoothing, so each sample's level is (|x| - rest) / (mvc - rest).
    block = np.array([[0.0, 0.0], [0.1, 0.9], [0.4, 0.4], [5.0, 0.2], [-0.6, -0.2]])
    out = pipe.process(block)
    np.testing.assert_allclose(out, [0.0, -1.0, 0.0, 1.0, 1.0], atol=1e-15)
    np.testing.assert_allclose(pipe.levels, [1.0, 0.0])
    pipe.process(np.array([[0.3, 0.5]]))
    np.testing.assert_allclose(pipe.levels, [0.25, 0.75])
    assert pipe.diff == pytest.approx(-0.5)


# --- pipeline ----------------------------------------------------------------------------------


def test_pipeline_matches_reference():
    rng = np.random.default_rng(5)
    rest = rng.uniform(0.0, 0.05, size=8)
    mvc = rest + rng.uniform(0.1, 0.5, size=8)
    block = rng.normal(0.0, 0.4, size=(500, 8))
    pipe = EmgPipeline(8, [1, 5, 6], [0, 3], EmgNormalisation(rest, mvc))
    out = pipe.process(block)
    ref = reference_diff(block, rest, mvc, [1, 5, 6], [0, 3], TAU)
    np.testing.assert_allclose(out, ref, rtol=1e-12, atol=1e-15)
    assert pipe.diff == out[-1]
    sm = reference_smooth(block, np.zeros(8), TAU)[-1]
    lev = np.clip((sm - rest) / (mvc - rest), 0, 1)
    np.testing.assert_allclose(pipe.levels, lev, rtol=1e-12)
    np.testing.assert_allclose(pipe.state, sm, rtol=1e-12)
    bi, tri = pipe.muscles
    assert bi == pytest.approx(lev[[1, 5, 6]].mean(), rel=1e-12)
    assert tri == pytest.approx(lev[[0, 3]].mean(), rel=1e-12)


def test_averaging_of_several_sensors():
    pipe = make_pipeline(n=4, biceps=[0, 1, 2], triceps=[3], tau=1.0)
    pipe.process(np.array([[0.3, 0.6, 0.9, 0.0]]))
    assert pipe.muscles == pytest.approx((0.6, 0.0))
    # Averaged after normalisation: a saturated sensor counts as 1, not as its raw value.
    pipe.process(np.array([[3.0, 0.0, 0.0, 0.0]]))
    assert pipe.muscles == pytest.approx((1.0 / 3.0, 0.0))


def test_diff_sign():
    pipe = make_pipeline()
    rng = np.random.default_rng(6)
    noise = rng.normal(0.0, 0.01, size=(400, 6))
    biceps_on = noise.copy()
    biceps_on[:, :2] += rng.normal(0.0, 0.8, size=(400, 2))
    out = pipe.process(biceps_on)
    assert pipe.diff > 0.3 and np.all(out[100:] > 0)
    triceps_on = noise.copy()
    triceps_on[:, 2:4] += rng.normal(0.0, 0.8, size=(400, 2))
    pipe.reset()
    out = pipe.process(triceps_on)
    assert pipe.diff < -0.3 and np.all(out[100:] < 0)
    assert np.all((out >= -1.0) & (out <= 1.0))


def test_initial_values_and_reset():
    pipe = make_pipeline()
    assert pipe.diff == 0.0
    assert pipe.muscles == (0.0, 0.0)
    np.testing.assert_array_equal(pipe.levels, np.zeros(6))
    first = pipe.process(np.full((30, 6), [0.5, 0.5, 0.1, 0.1, 0.0, 0.0]))
    assert pipe.diff != 0.0
    pipe.levels[:] = 7.0  # a copy: must not change the pipeline
    assert np.all(pipe.levels <= 1.0)
    pipe.reset()
    assert pipe.diff == 0.0 and pipe.muscles == (0.0, 0.0)
    np.testing.assert_array_equal(pipe.levels, np.zeros(6))
    again = pipe.process(np.full((30, 6), [0.5, 0.5, 0.1, 0.1, 0.0, 0.0]))
    np.testing.assert_array_equal(first, again)


def test_empty_block_changes_nothing():
    pipe = make_pipeline()
    pipe.process(np.random.default_rng(7).normal(size=(20, 6)))
    before = (pipe.diff, pipe.muscles, pipe.levels, pipe.state)
    out = pipe.process(np.empty((0, 6)))
    assert out.shape == (0,) and out.dtype == np.float64
    assert (pipe.diff, pipe.muscles) == before[:2]
    np.testing.assert_array_equal(pipe.levels, before[2])
    np.testing.assert_array_equal(pipe.state, before[3])


@settings(max_examples=40, deadline=None)
@given(
    seed=st.integers(0, 2**32 - 1),
    n=st.integers(0, 120),
    cuts=st.lists(st.integers(0, 120), max_size=8),
    float32=st.booleans(),
)
def test_block_split_invariance(seed, n, cuts, float32):
    rng = np.random.default_rng(seed)
    signal = rng.normal(0.0, 0.5, size=(n, 5))
    signal[rng.random(size=signal.shape) < 0.01] = np.nan
    if float32:
        signal = signal.astype(np.float32)
    whole_pipe = EmgPipeline(5, [0, 4], [2], EmgNormalisation.uniform(5, 0.02, 0.4))
    split_pipe = EmgPipeline(5, [0, 4], [2], EmgNormalisation.uniform(5, 0.02, 0.4))
    whole = whole_pipe.process(signal)
    # Repeated and out-of-range cut points give empty blocks, which must be harmless.
    edges = [0, *sorted(min(c, n) for c in cuts), n]
    parts = [split_pipe.process(signal[a:b]) for a, b in itertools.pairwise(edges)]
    np.testing.assert_allclose(np.concatenate(parts), whole, rtol=1e-12, atol=1e-15)
    assert split_pipe.diff == pytest.approx(whole_pipe.diff, rel=1e-12, abs=1e-15)
    np.testing.assert_allclose(split_pipe.levels, whole_pipe.levels, rtol=1e-12, atol=1e-15)
    assert split_pipe.nonfinite == whole_pipe.nonfinite == int(np.sum(~np.isfinite(signal)))


def test_nonfinite_samples_do_not_poison_state():
    pipe = make_pipeline(n=2, biceps=[0], triceps=[1])
    bad = np.array([[np.nan, np.inf], [-np.inf, np.nan], [np.nan, 0.0]])
    out = pipe.process(bad)
    assert np.all(np.isfinite(out))
    assert pipe.nonfinite == 5
    out = pipe.process(np.full((200, 2), [0.5, 0.0]))
    assert np.all(np.isfinite(out)) and np.all(np.isfinite(pipe.levels))
    assert pipe.diff == pytest.approx(0.5 * (1 - (1 - TAU) ** 200), rel=1e-9)
    pipe.reset()
    assert pipe.nonfinite == 5  # a lifetime diagnostic counter


def test_float32_input_matches_float64():
    rng = np.random.default_rng(8)
    b32 = rng.normal(0.0, 0.3, size=(100, 6)).astype(np.float32)
    p32, p64 = make_pipeline(), make_pipeline()
    np.testing.assert_array_equal(p32.process(b32), p64.process(b32.astype(np.float64)))


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"biceps": []}, "biceps"),
        ({"triceps": []}, "triceps"),
        ({"biceps": [0, 6]}, "out of range"),
        ({"triceps": [-1]}, "out of range"),
        ({"biceps": [0, 0]}, "duplicate"),
        ({"biceps": [0, 1], "triceps": [1, 2]}, r"both"),
        ({"biceps": [0.0]}, "integer"),
        ({"biceps": [True]}, "integer"),
        ({"n_channels": 0}, "n_channels"),
        ({"tau": 0.0}, "tau"),
        ({"normalisation": EmgNormalisation.uniform(5, 0.0, 1.0)}, "channels"),
    ],
)
def test_pipeline_validation(kwargs, match):
    args = {
        "n_channels": 6,
        "biceps": [0, 1],
        "triceps": [2, 3],
        "normalisation": EmgNormalisation.uniform(6, 0.0, 1.0),
    }
    args.update(kwargs)
    if "n_channels" in kwargs:
        args["normalisation"] = EmgNormalisation.uniform(1, 0.0, 1.0)
    with pytest.raises(ValueError, match=match):
        EmgPipeline(**args)


def test_process_rejects_wrong_shape():
    pipe = make_pipeline()
    with pytest.raises(ValueError, match="channels"):
        pipe.process(np.zeros((3, 5)))
    with pytest.raises(ValueError, match="2-D"):
        pipe.process(np.zeros(6))


def test_warm_up_covers_daemon_input_variants():
    warm_up()
    before = (len(_pipeline_kernel.signatures), len(_smooth_kernel.signatures))
    pipe = make_pipeline(n=16, biceps=[0, 1], triceps=[2, 3])
    raw = np.random.default_rng(9).normal(size=27 * 16).astype("<f4").tobytes()
    frame = np.frombuffer(raw, dtype="<f4").reshape(27, 16)  # read-only, as a driver gives
    assert not frame.flags.writeable
    for block in (frame, frame.astype(np.float64), frame.copy(), frame.astype(">f4")):
        pipe.process(block)
        smooth_rectified(block, np.zeros(16), TAU)
    assert (len(_pipeline_kernel.signatures), len(_smooth_kernel.signatures)) == before


# --- elbow velocity ----------------------------------------------------------------------------


def test_elbow_velocity_values():
    d = np.array([-1.0, -0.5, -0.05, -0.01, 0.0, 0.04, 0.05, 0.525, 1.0, 3.0])
    v = elbow_velocity(d, gain=2.0, deadband=0.05, bound=2.0)
    expected = np.array([-2.0, -2 * 0.45 / 0.95, 0, 0, 0, 0, 0, 1.0, 2.0, 2.0])
    np.testing.assert_allclose(v, expected, atol=1e-15)
    assert elbow_velocity(1.0, 4.0, 0.0, 1.5) == 1.5
    assert isinstance(elbow_velocity(0.3, 1.0, 0.1, 1.0), float)
    assert elbow_velocity([0.3, -0.3], 1.0, 0.0, 1.0).shape == (2,)
    assert elbow_velocity(np.zeros((2, 3)), 1.0, 0.1, 1.0).shape == (2, 3)


def test_elbow_velocity_continuous_at_deadband_edge():
    db = 0.05
    eps = 1e-9
    for sign in (1.0, -1.0):
        inside = elbow_velocity(sign * db, 2.0, db, 2.0)
        outside = elbow_velocity(sign * (db + eps), 2.0, db, 2.0)
        assert inside == 0.0
        assert abs(outside) <= 2.0 * eps / (1 - db) * 1.0001
        assert math.copysign(1.0, outside) == sign


def test_elbow_velocity_nonfinite_gives_zero():
    v = elbow_velocity(np.array([np.nan, np.inf, -np.inf, 0.5]), 2.0, 0.0, 2.0)
    np.testing.assert_array_equal(v, [0.0, 0.0, 0.0, 1.0])
    assert elbow_velocity(math.nan, 2.0, 0.0, 2.0) == 0.0


@pytest.mark.parametrize(
    ("gain", "deadband", "bound"),
    [
        (2.0, 1.0, 2.0),
        (2.0, -0.1, 2.0),
        (2.0, math.nan, 2.0),
        (math.inf, 0.0, 2.0),
        (-1.0, 0.0, 2.0),
        (2.0, 0.0, -1.0),
        (2.0, 0.0, math.inf),
    ],
)
def test_elbow_velocity_validation(gain, deadband, bound):
    with pytest.raises(ValueError):
        elbow_velocity(0.5, gain, deadband, bound)


@settings(max_examples=200, deadline=None)
@given(
    d=st.floats(allow_nan=True, allow_infinity=True),
    gain=st.floats(0.0, 1e6),
    deadband=st.floats(0.0, 0.999),
    bound=st.floats(0.0, 1e3),
)
def test_elbow_velocity_always_bounded_and_finite(d, gain, deadband, bound):
    v = elbow_velocity(d, gain, deadband, bound)
    assert math.isfinite(v) and -bound <= v <= bound
    if math.isfinite(d) and v != 0.0:
        assert math.copysign(1.0, v) == math.copysign(1.0, d)
    arr = elbow_velocity(np.array([d, -d]), gain, deadband, bound)
    assert np.all(np.isfinite(arr)) and np.all(np.abs(arr) <= bound)


@settings(max_examples=100, deadline=None)
@given(
    a=st.floats(-1.0, 1.0),
    b=st.floats(-1.0, 1.0),
    deadband=st.floats(0.0, 0.9),
)
def test_elbow_velocity_monotone(a, b, deadband):
    lo, hi = sorted((a, b))
    assert elbow_velocity(lo, 2.0, deadband, 2.0) <= elbow_velocity(hi, 2.0, deadband, 2.0)
