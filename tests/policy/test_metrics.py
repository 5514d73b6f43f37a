"""policy.metrics: time lag, jerk, MAE, mean ± sd."""

from __future__ import annotations

import math

import numpy as np
import pytest

from policy.metrics import jerk, lag_correlation, mean_absolute_error, mean_sd, time_lag

DT = 0.04


def test_lag_of_a_shifted_sine_is_the_shift() -> None:
    t = np.arange(3000) * DT
    target = 3.0 + 0.5 * np.sin(2 * np.pi * t / 6.0)
    for lag_ticks in (0, 1, 7, 12, 30):
        shifted = 3.0 + 0.5 * np.sin(2 * np.pi * (t - lag_ticks * DT) / 6.0)
        assert time_lag(target, shifted, DT) == pytest.approx(lag_ticks * DT, abs=1e-12)


def test_a_trajectory_that_anticipates_has_a_negative_lag() -> None:
    t = np.arange(3000) * DT
    target = np.sin(2 * np.pi * t / 7.0)
    early = np.sin(2 * np.pi * (t + 0.32) / 7.0)  # 8 ticks ahead
    assert time_lag(target, early, DT) == pytest.approx(-0.32, abs=1e-12)


def test_lag_ignores_offset_and_amplitude() -> None:
    t = np.arange(2000) * DT
    target = np.sin(2 * np.pi * t / 5.0)
    follower = 0.3 + 0.4 * np.sin(2 * np.pi * (t - 0.48) / 5.0)
    lag, r = lag_correlation(target, follower, DT)
    assert lag == pytest.approx(0.48, abs=1e-12)
    assert r == pytest.approx(1.0, abs=1e-9)


def test_lag_of_shifted_noise_is_found_and_unrelated_noise_correlates_weakly() -> None:
    rng = np.random.default_rng(3)
    target = rng.standard_normal(2500)
    follower = np.concatenate([rng.standard_normal(9), target[:-9]])  # 9 ticks behind
    lag, r = lag_correlation(target, follower, DT)
    assert lag == pytest.approx(9 * DT, abs=1e-12)
    assert r > 0.99
    _, r_unrelated = lag_correlation(target, rng.standard_normal(2500), DT)
    assert abs(r_unrelated) < 0.15  # the best of 101 lags of independent noise stays small


def test_lag_is_bounded_by_max_lag() -> None:
    t = np.arange(1500) * DT
    target = np.sin(2 * np.pi * t / 20.0)
    late = np.sin(2 * np.pi * (t - 3.0) / 20.0)  # 3 s behind, beyond a 2 s search
    assert time_lag(target, late, DT, max_lag_s=2.0) == pytest.approx(2.0, abs=1e-12)
    assert time_lag(target, late, DT, max_lag_s=4.0) == pytest.approx(3.0, abs=1e-12)
    assert time_lag(target, late, DT, max_lag_s=0.0) == 0.0


def test_lag_of_a_constant_is_nan() -> None:
    target = np.sin(np.arange(500) * 0.1)
    assert math.isnan(time_lag(target, np.full(500, 2.0), DT))
    assert all(math.isnan(v) for v in lag_correlation(np.full(500, 1.0), target, DT))


def test_lag_rejects_bad_input() -> None:
    with pytest.raises(ValueError, match="samples"):
        time_lag(np.zeros(10), np.zeros(11), DT)
    with pytest.raises(ValueError, match="dt"):
        time_lag(np.zeros(10), np.zeros(10), 0.0)
    with pytest.raises(ValueError, match="not finite"):
        time_lag(np.array([0.0, np.nan, 1.0]), np.zeros(3), DT)
    with pytest.raises(ValueError, match="max_lag_s"):
        time_lag(np.zeros(10), np.zeros(10), DT, max_lag_s=-1.0)


def test_jerk_of_a_cubic_is_its_third_derivative() -> None:
    t = np.arange(200) * DT
    c = 0.7
    x = 1.0 - 2.0 * t + 0.5 * t**2 + c * t**3  # x''' = 6c everywhere
    assert jerk(x, DT) == pytest.approx(6 * c, rel=1e-6)


def test_jerk_of_a_constant_and_of_a_ramp_is_zero() -> None:
    assert jerk(np.full(50, 3.1), DT) == 0.0
    assert jerk(2.0 + 0.3 * np.arange(50) * DT, DT) == pytest.approx(0.0, abs=1e-6)


def test_jerk_of_a_step_is_large() -> None:
    x = np.where(np.arange(100) < 50, 0.0, 0.1)
    # One step of h gives third differences h, -2h, h: RMS over 97 values.
    assert jerk(x, DT) == pytest.approx(0.1 * math.sqrt(6 / 97) / DT**3, rel=1e-12)


def test_jerk_needs_four_samples() -> None:
    with pytest.raises(ValueError, match="4 samples"):
        jerk(np.zeros(3), DT)


def test_mae_and_mean_sd() -> None:
    assert mean_absolute_error([1.0, 2.0, 3.0], [1.5, 2.0, 2.0]) == pytest.approx(0.5)
    assert mean_sd([1.0, 2.0, 3.0]) == (2.0, 1.0)
    assert mean_sd([4.0]) == (4.0, 0.0)
    assert mean_sd([1.0, math.nan, 3.0]) == (2.0, pytest.approx(math.sqrt(2)))
    assert all(math.isnan(v) for v in mean_sd([math.nan]))
    with pytest.raises(ValueError):
        mean_absolute_error([], [])
