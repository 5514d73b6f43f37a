"""Tests for policy.reactive: the teleoperation baseline."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from policy.reactive import reactive_velocity

DT = 0.04


def test_saturates_far_from_target():
    assert reactive_velocity(3.0, 1.0, 2.0, DT) == 2.0
    assert reactive_velocity(1.0, 3.0, 2.0, DT) == -2.0
    v = reactive_velocity(np.array([5.0, -5.0, 0.0]), np.zeros(3), 2.0, DT)
    np.testing.assert_array_equal(v, [2.0, -2.0, 0.0])


def test_reaches_in_one_step_when_close():
    target, position = 1.25, 1.2  # 0.05 rad < 2 rad/s · 0.04 s
    v = reactive_velocity(target, position, 2.0, DT)
    assert v == pytest.approx(0.05 / DT)
    assert position + v * DT == pytest.approx(target, abs=1e-15)
    assert reactive_velocity(1.0, 1.0, 2.0, DT) == 0.0


def test_per_joint_bounds_broadcast():
    v = reactive_velocity(np.array([10.0, 10.0]), np.zeros(2), np.array([1.0, 3.0]), DT)
    np.testing.assert_array_equal(v, [1.0, 3.0])


def test_nonfinite_inputs_give_zero():
    t = np.array([np.nan, np.inf, 1.0, 1.0, -np.inf])
    p = np.array([0.0, 0.0, np.nan, -np.inf, np.inf])
    np.testing.assert_array_equal(reactive_velocity(t, p, 2.0, DT), np.zeros(5))
    assert reactive_velocity(math.nan, 0.0, 2.0, DT) == 0.0
    assert isinstance(reactive_velocity(1.0, 0.0, 2.0, DT), float)


def test_huge_finite_error_saturates():
    assert reactive_velocity(1e308, -1e308, 2.0, 1e-3) == 2.0


@pytest.mark.parametrize(
    ("bound", "dt"),
    [(2.0, 0.0), (2.0, -0.04), (2.0, math.nan), (-1.0, DT), (math.inf, DT), (math.nan, DT)],
)
def test_validation(bound, dt):
    with pytest.raises(ValueError):
        reactive_velocity(1.0, 0.0, bound, dt)


@settings(max_examples=100, deadline=None)
@given(
    target=st.floats(-10.0, 10.0),
    steps=st.floats(-40.0, 40.0),
    bound=st.floats(0.01, 5.0),
    dt=st.floats(1e-3, 0.1),
)
def test_never_overshoots_when_integrated(target, steps, bound, dt):
    # Start `steps` full-speed steps away so the loop stays short.
    start = target + steps * bound * dt
    tol = 1e-12
    pos = start
    for _ in range(math.ceil(abs(steps)) + 2):
        v = reactive_velocity(target, pos, bound, dt)
        assert abs(v) <= bound
        new = pos + v * dt
        # Moves towards the target and never past it (beyond float rounding).
        assert abs(target - new) <= abs(target - pos) + tol
        assert (target - new) * (target - start) >= -tol
        pos = new
    assert pos == pytest.approx(target, abs=1e-9)


@settings(max_examples=200, deadline=None)
@given(
    target=st.floats(allow_nan=True, allow_infinity=True),
    position=st.floats(allow_nan=True, allow_infinity=True),
    bound=st.floats(0.0, 1e3),
    dt=st.floats(1e-6, 1.0),
)
def test_always_bounded_and_finite(target, position, bound, dt):
    v = reactive_velocity(target, position, bound, dt)
    assert math.isfinite(v) and abs(v) <= bound
    if not (math.isfinite(target) and math.isfinite(position)):
        assert v == 0.0
