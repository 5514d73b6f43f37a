"""Training-wrist roll: synthetic rotations whose roll is known by construction."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from policy.roll import (
    STANDARD_GRAVITY,
    ComplementaryRoll,
    QuaternionRoll,
    Unwrapper,
    accelerometer_roll,
    estimator_for,
    quat_conjugate,
    quat_from_axis_angle,
    quat_multiply,
    twist_angle,
    wrap_angle,
)

X = (1.0, 0.0, 0.0)
angles = st.floats(-math.pi + 1e-3, math.pi - 1e-3)
unit3 = st.tuples(*[st.floats(-1, 1)] * 3).filter(lambda v: np.linalg.norm(v) > 0.2)


def matrix(q: np.ndarray) -> np.ndarray:
    """Rotation matrix of a unit quaternion (w, x, y, z), written out independently."""
    w, x, y, z = q / np.linalg.norm(q)
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ])


def rot_x(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])


def rot_y(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])


def perpendicular(u: np.ndarray, v: np.ndarray) -> np.ndarray:
    p = np.cross(u, v)
    if np.linalg.norm(p) < 1e-3:
        p = np.cross(u, [0.3, -0.5, 0.8])
    return p / np.linalg.norm(p)


# -- quaternion algebra against matrices ------------------------------------------------------


@given(unit3, angles, unit3, angles)
def test_quaternion_product_is_matrix_product(a1, t1, a2, t2) -> None:
    q1, q2 = quat_from_axis_angle(a1, t1), quat_from_axis_angle(a2, t2)
    np.testing.assert_allclose(matrix(quat_multiply(q1, q2)), matrix(q1) @ matrix(q2),
                               atol=1e-12)
    np.testing.assert_allclose(matrix(quat_conjugate(q1)), matrix(q1).T, atol=1e-12)
    u = np.asarray(a1) / np.linalg.norm(a1)
    np.testing.assert_allclose(matrix(q1) @ u, u, atol=1e-12)  # the axis is fixed


# -- twist ------------------------------------------------------------------------------------


@given(unit3, angles)
def test_twist_of_a_pure_rotation_about_the_axis_is_its_angle(axis, theta) -> None:
    q = quat_from_axis_angle(axis, theta)
    assert twist_angle(q, axis) == pytest.approx(theta, abs=1e-9)
    assert twist_angle(-q, axis) == pytest.approx(theta, abs=1e-9)  # same rotation


@given(unit3, unit3, angles, st.floats(-3.0, 3.0))
def test_swing_does_not_leak_into_the_twist(axis, other, theta, beta) -> None:
    """q = swing ⊗ twist with the swing about any axis ⟂ u: the twist comes back exactly."""
    u = np.asarray(axis) / np.linalg.norm(axis)
    swing = quat_from_axis_angle(perpendicular(u, np.asarray(other)), beta)
    q = quat_multiply(swing, quat_from_axis_angle(u, theta))
    assert float(wrap_angle(twist_angle(q, u) - theta)) == pytest.approx(0.0, abs=1e-7)


def test_twist_equals_the_euler_roll_for_a_curl_and_survives_a_vertical_forearm() -> None:
    """With the forearm along x and a swing about one axis ⟂ x (the elbow's, y), the twist is
    the aerospace roll atan2(2(wx+yz), 1−2(x²+y²)). Unlike that Euler roll it stays defined
    with the forearm vertical (pitch ±90°). (With yaw *and* pitch the two differ: a ZYX
    Euler roll is not a swing–twist split, so the reference's "equals the Euler roll" only
    holds for single-axis swings.)"""
    rng = np.random.default_rng(1)
    for _ in range(200):
        pitch, roll = rng.uniform(-1.4, 1.4), rng.uniform(-3, 3)
        q = quat_multiply(quat_from_axis_angle((0, 1, 0), pitch), quat_from_axis_angle(X, roll))
        w, x, y, z = q
        euler = math.atan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y))
        assert euler == pytest.approx(roll, abs=1e-9)
        assert float(twist_angle(q, X)) == pytest.approx(roll, abs=1e-9)
    for pitch in (math.pi / 2, -math.pi / 2, math.pi / 2 - 1e-9):
        q = quat_multiply(quat_from_axis_angle((0, 1, 0), pitch), quat_from_axis_angle(X, 0.8))
        assert float(twist_angle(q, X)) == pytest.approx(0.8, abs=1e-9)


# -- QuaternionRoll ---------------------------------------------------------------------------


def test_quaternion_roll_is_zero_at_the_neutral_pose_and_follows_pronation() -> None:
    rng = np.random.default_rng(2)
    mount = quat_from_axis_angle((0.2, 0.9, -0.4), 1.1)  # arbitrary neutral orientation
    est = QuaternionRoll(X, neutral=mount)
    assert est.update(mount[None])[0] == pytest.approx(0.0, abs=1e-12)
    t = np.linspace(0, 6, 600)
    roll = 1.3 * np.sin(2 * np.pi * 0.4 * t)
    elbow = 1.2 * np.sin(2 * np.pi * 0.25 * t)  # the forearm swings about the elbow (y)
    q = quat_multiply(quat_multiply(mount, quat_from_axis_angle((0, 1, 0), elbow)),
                      quat_from_axis_angle(X, roll))
    q[rng.random(len(t)) < 0.5] *= -1  # sign flips mean nothing
    np.testing.assert_allclose(est.update(q), roll, atol=1e-9)


def test_quaternion_roll_is_continuous_across_turns_and_block_boundaries() -> None:
    t = np.linspace(0, 10, 2001)
    roll = 3.5 * math.pi * np.sin(2 * np.pi * 0.1 * t)  # beyond ±π: several turns
    q = quat_from_axis_angle(X, roll)
    whole = QuaternionRoll(X).update(q)
    np.testing.assert_allclose(whole, roll, atol=1e-9)
    est = QuaternionRoll(X)
    cuts = np.sort(np.random.default_rng(3).choice(np.arange(1, len(t)), 30, replace=False))
    parts = [est.update(p) for p in np.split(q, cuts)]
    np.testing.assert_allclose(np.concatenate(parts), whole, atol=1e-12)


def test_quaternion_roll_gives_nan_for_invalid_rows_and_keeps_continuity() -> None:
    roll = np.linspace(0, 4 * math.pi, 41)
    q = quat_from_axis_angle(X, roll)
    q[10] = 0.0  # an idle slot sends zeros
    q[11] = np.nan
    out = QuaternionRoll(X).update(q)
    assert np.isnan(out[10]) and np.isnan(out[11])
    keep = np.ones(41, bool)
    keep[[10, 11]] = False
    np.testing.assert_allclose(out[keep], roll[keep], atol=1e-9)


def test_quaternion_neutral_must_be_a_unit_quaternion() -> None:
    with pytest.raises(ValueError, match="neutral"):
        QuaternionRoll(X, neutral=(0, 0, 0, 0))
    with pytest.raises(ValueError, match="axis"):
        QuaternionRoll((0, 0, 0))


# -- accelerometer and complementary filter ---------------------------------------------------


def gravity_in_sensor(pitch: np.ndarray, roll: np.ndarray) -> np.ndarray:
    """Specific force (1 g up) seen by a sensor with orientation R_y(pitch)·R_x(roll)."""
    return np.stack([(rot_y(p) @ rot_x(r)).T @ np.array([0, 0, 1.0])
                     for p, r in zip(pitch, roll, strict=True)])


def body_rate(pitch, pitch_rate, roll, roll_rate) -> np.ndarray:
    """Body angular velocity of R_y(p)·R_x(r): ṙ e_x + ṗ R_x(r)ᵀ e_y."""
    return np.stack([roll_rate + 0 * roll, pitch_rate * np.cos(roll),
                     -pitch_rate * np.sin(roll)], axis=-1)


@given(st.floats(-1.3, 1.3), angles)
def test_accelerometer_roll_of_static_poses(pitch, roll) -> None:
    acc = gravity_in_sensor(np.array([pitch]), np.array([roll]))
    r, w = accelerometer_roll(acc, X, (0, 0, 1))
    assert float(wrap_angle(r[0] - roll)) == pytest.approx(0.0, abs=1e-9)
    assert w[0] == pytest.approx(math.cos(pitch), abs=1e-9)  # sin of angle(gravity, forearm)


def curl_motion(seconds: float = 20.0, rate: float = 148.148):
    t = np.arange(0, seconds, 1 / rate)
    roll = 1.1 * np.sin(2 * np.pi * 0.3 * t) + 0.4 * t  # plus a slow full turn and more
    roll_rate = 1.1 * 2 * np.pi * 0.3 * np.cos(2 * np.pi * 0.3 * t) + 0.4
    pitch = 0.5 + 0.5 * np.sin(2 * np.pi * 0.2 * t)
    pitch_rate = 0.5 * 2 * np.pi * 0.2 * np.cos(2 * np.pi * 0.2 * t)
    return t, roll, body_rate(pitch, pitch_rate, roll, roll_rate), gravity_in_sensor(pitch,
                                                                                      roll)


def test_complementary_roll_tracks_a_curl_with_gyro_bias_and_noise() -> None:
    t, roll, gyro, acc = curl_motion()
    rng = np.random.default_rng(4)
    gyro = gyro + np.array([0.02, -0.01, 0.03]) + rng.normal(0, 0.005, gyro.shape)
    acc = (acc + rng.normal(0, 0.003, acc.shape)) * STANDARD_GRAVITY
    out = ComplementaryRoll(X).update(t, gyro, acc)
    settled = t > 3.0
    err = out[settled] - roll[settled]  # unwrapped: several turns in, still no 2π jumps
    assert np.max(np.abs(err)) < 0.05
    assert roll[-1] > 2 * math.pi


def test_complementary_roll_does_not_depend_on_block_boundaries() -> None:
    t, _, gyro, acc = curl_motion(5.0)
    acc = acc * STANDARD_GRAVITY
    whole = ComplementaryRoll(X).update(t, gyro, acc)
    est = ComplementaryRoll(X)
    cuts = np.sort(np.random.default_rng(5).choice(np.arange(1, len(t)), 40, replace=False))
    parts = [est.update(a, b, c) for a, b, c in zip(np.split(t, cuts), np.split(gyro, cuts),
                                                     np.split(acc, cuts), strict=True)]
    np.testing.assert_allclose(np.concatenate(parts), whole, atol=1e-12)


def test_gyroscope_only_integrates_the_rate_about_the_forearm() -> None:
    t, roll, gyro, _ = curl_motion(5.0, rate=1000.0)
    out = ComplementaryRoll(X).update(t, gyro, None)
    np.testing.assert_allclose(out, roll - roll[0], atol=1e-5)  # starts from zero


def test_accelerometer_only_converges_to_the_tilt_roll() -> None:
    t = np.arange(0, 5, 1 / 148.0)
    roll = np.full(t.size, 0.7)
    acc = gravity_in_sensor(np.full(t.size, 0.3), roll) * STANDARD_GRAVITY
    out = ComplementaryRoll(X).update(t, None, acc)
    assert out[-1] == pytest.approx(0.7, abs=1e-9)


def test_forearm_near_vertical_trusts_the_gyroscope() -> None:
    """Gravity along the forearm says nothing about roll: the accelerometer is ignored."""
    t = np.arange(0, 4, 1 / 148.0)
    rng = np.random.default_rng(6)
    acc = np.tile([STANDARD_GRAVITY, 0, 0], (t.size, 1)) + rng.normal(0, 0.3, (t.size, 3))
    gyro = np.tile([0.25, 0, 0], (t.size, 1))
    est = ComplementaryRoll(X)
    est.update(t[:1] - 1.0, np.zeros((1, 3)), gravity_in_sensor([0.0], [0.5]) * 9.80665)
    out = est.update(t, gyro, acc)  # roll starts at 0.5 (seeded) and turns at 0.25 rad/s
    np.testing.assert_allclose(out, 0.5 + 0.25 * (t - t[0]), atol=1e-9)


def test_neutral_pose_of_the_complementary_filter() -> None:
    """The zero is where the sensor's reference direction points up; set_neutral moves it."""
    acc0 = gravity_in_sensor([0.2], [0.9])[0] * STANDARD_GRAVITY
    est = ComplementaryRoll(X, reference=acc0)
    t = np.arange(0, 3, 1 / 148.0)
    acc = gravity_in_sensor(np.full(t.size, 0.2), np.full(t.size, 1.4)) * STANDARD_GRAVITY
    assert est.update(t, np.zeros((t.size, 3)), acc)[-1] == pytest.approx(0.5, abs=1e-9)
    est.set_neutral(acc[-1])
    assert est.roll == 0.0
    out = est.update(t + 3.0, np.zeros((t.size, 3)), acc)
    assert out[-1] == pytest.approx(0.0, abs=1e-9)


def test_reconnection_gap_reseeds_on_the_same_turn() -> None:
    est = ComplementaryRoll(X, time_constant_s=0.2)
    t = np.arange(0, 2, 0.01)
    spin = np.tile([math.pi, 0, 0], (t.size, 1))  # one turn every 2 s
    est.update(t, spin, None)
    base = est.roll
    assert base == pytest.approx(2 * math.pi - 0.01 * math.pi, abs=1e-9)
    acc = gravity_in_sensor([0.0], [0.3]) * STANDARD_GRAVITY
    out = est.update([5.0], np.zeros((1, 3)), acc)  # after a 3 s gap
    assert out[0] == pytest.approx(2 * math.pi + 0.3, abs=1e-9)


def test_invalid_arguments() -> None:
    with pytest.raises(ValueError, match="parallel"):
        ComplementaryRoll(X, reference=(2, 0, 0))
    with pytest.raises(ValueError, match="gyroscope or an accelerometer"):
        ComplementaryRoll(X).update([0.0])
    with pytest.raises(ValueError, match="kind"):
        estimator_for("magic")
    assert isinstance(estimator_for("quaternion"), QuaternionRoll)
    assert isinstance(estimator_for("imu", axis=(0, 1, 0)), ComplementaryRoll)


def test_unwrapper_carries_state() -> None:
    u = Unwrapper()
    a = wrap_angle(np.linspace(0, 10, 50))
    out = np.concatenate([u(a[:20]), u(a[20:])])
    np.testing.assert_allclose(out, np.linspace(0, 10, 50), atol=1e-9)


@settings(max_examples=25)
@given(st.lists(angles, min_size=2, max_size=30))
def test_unwrapped_quaternion_roll_never_jumps(steps) -> None:
    """Consecutive outputs differ by the wrapped step, whatever the path."""
    path = np.cumsum(np.asarray(steps) * 0.9)
    out = QuaternionRoll(X).update(quat_from_axis_angle(X, path))
    np.testing.assert_allclose(np.diff(out), wrap_angle(np.diff(path)), atol=1e-7)
