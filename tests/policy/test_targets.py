"""Training-arm pose → robot targets (paper §II mirror mapping)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from policy.targets import TARGET_JOINTS, TargetMap

BENTO = {"wrist_flex": (1.212, 5.105), "wrist_rot": (1.577, 4.714), "hand": (2.958, 4.295)}


@pytest.fixture
def tm() -> TargetMap:
    return TargetMap(limits=BENTO)


def test_formulas(tm: TargetMap) -> None:
    pitch = np.array([0.0, 0.5, -0.7])
    roll = np.array([0.0, 0.5, -0.7])
    fingers = np.array([0.0, 0.7, 1.4])
    out = tm.map(pitch, roll, fingers)
    assert set(out) == set(TARGET_JOINTS)
    np.testing.assert_allclose(out["wrist_flex"], math.pi + pitch)
    np.testing.assert_allclose(out["wrist_rot"], 2 * math.pi - (math.pi + roll))
    np.testing.assert_allclose(out["hand"], [3.0, 3.6, 4.2])
    for v in out.values():
        assert v.dtype == np.float64 and v.shape == (3,)


def test_gain_offsets_and_mirror() -> None:
    tm = TargetMap(limits=BENTO, wrist_flex_offset=3.0, wrist_flex_gain=-0.5,
                   roll_offset=2.0, finger_closed_rad=1.0, hand_open_rad=4.0,
                   hand_closed_rad=3.0)
    out = tm.map(0.4, 0.3, 0.25)
    assert out["wrist_flex"] == pytest.approx(3.0 - 0.2)
    assert out["wrist_rot"] == pytest.approx(2 * math.pi - 2.3)
    assert out["hand"] == pytest.approx(3.75)  # a reversed hand servo closes downward
    assert out["hand"].shape == ()


def test_supination_lowers_wrist_rot(tm: TargetMap) -> None:
    # the mirror: the training wrist rolls one way, the robot's the other
    out = tm.map(np.zeros(2), np.array([-0.5, 0.5]), np.zeros(2))
    assert out["wrist_rot"][0] > out["wrist_rot"][1]


def test_finger_flexion_is_clipped_and_averaged(tm: TargetMap) -> None:
    out = tm.map(np.zeros(3), np.zeros(3), np.array([-0.3, 2.0, 1.4]))
    np.testing.assert_allclose(out["hand"], [3.0, 4.2, 4.2])
    per_sensor = np.array([[0.2, 0.4, 0.6, 0.8], [1.4, 1.4, 1.4, 1.4]])
    out = tm.map(np.zeros(2), np.zeros(2), per_sensor)
    np.testing.assert_allclose(out["hand"], [3.0 + 1.2 * 0.5 / 1.4, 4.2])


def test_clamped_to_limits() -> None:
    tm = TargetMap(limits={"wrist_flex": (2.5, 3.5), "wrist_rot": (3.0, 3.3),
                           "hand": (3.1, 4.0)})
    out = tm.map(np.array([-2.0, 2.0]), np.array([1.0, -1.0]), np.array([0.0, 1.4]))
    np.testing.assert_allclose(out["wrist_flex"], [2.5, 3.5])
    np.testing.assert_allclose(out["wrist_rot"], [3.0, 3.3])
    np.testing.assert_allclose(out["hand"], [3.1, 4.0])


def test_non_finite_input_holds_the_last_valid_target(tm: TargetMap) -> None:
    pitch = np.array([math.nan, 0.1, math.nan, math.inf, 0.3])
    roll = np.array([0.2, -math.inf, 0.1, math.nan, math.nan])
    fingers = np.array([[0.7, 0.7], [math.nan, 0.7], [1.4, 1.4], [0.0, 0.0], [0.7, 0.7]])
    targets, valid = tm.map_masked(pitch, roll, fingers)
    np.testing.assert_array_equal(valid["wrist_flex"], [False, True, False, False, True])
    np.testing.assert_array_equal(valid["wrist_rot"], [True, False, True, False, False])
    np.testing.assert_array_equal(valid["hand"], [True, False, True, True, True])
    neutral = tm.neutral()
    np.testing.assert_allclose(targets["wrist_flex"],
                               [neutral["wrist_flex"], math.pi + 0.1, math.pi + 0.1,
                                math.pi + 0.1, math.pi + 0.3])
    np.testing.assert_allclose(targets["wrist_rot"], [math.pi - 0.2, math.pi - 0.2,
                                                      math.pi - 0.1, math.pi - 0.1,
                                                      math.pi - 0.1])
    np.testing.assert_allclose(targets["hand"], [3.6, 3.6, 4.2, 3.0, 3.6])
    for v in targets.values():
        assert np.all(np.isfinite(v))


def test_hold_carries_over_from_the_previous_call(tm: TargetMap) -> None:
    out = tm.map(math.nan, math.nan, math.nan,
                 hold={"wrist_flex": 2.0, "wrist_rot": 9.0, "hand": math.nan})
    assert out["wrist_flex"] == 2.0
    assert out["wrist_rot"] == BENTO["wrist_rot"][1]  # a held value is clamped too
    assert out["hand"] == tm.neutral()["hand"]  # a non-finite hold falls back to neutral
    assert tm.neutral() == {"wrist_flex": math.pi, "wrist_rot": math.pi, "hand": 3.0}


def test_inverse_round_trip(tm: TargetMap) -> None:
    pitch, roll, fingers = np.array([0.3, -0.4]), np.array([-0.2, 0.6]), np.array([0.2, 1.1])
    back = tm.inverse(tm.map(pitch, roll, fingers))
    np.testing.assert_allclose(back["pitch"], pitch)
    np.testing.assert_allclose(back["roll"], roll)
    np.testing.assert_allclose(back["finger_flexion"], fingers)


@pytest.mark.parametrize("kwargs, match", [
    ({"limits": {"wrist_flex": (1.0, 2.0), "wrist_rot": (1.0, 2.0)}}, "hand"),
    ({"limits": {**BENTO, "hand": (4.0, 3.0)}}, "min < max"),
    ({"limits": {**BENTO, "hand": (math.nan, 3.0)}}, "finite"),
    ({"limits": BENTO, "finger_closed_rad": 0.0}, "finger_closed_rad"),
    ({"limits": BENTO, "hand_open_rad": 3.5, "hand_closed_rad": 3.5}, "differ"),
    ({"limits": BENTO, "roll_offset": math.inf}, "roll_offset"),
])
def test_parameters_are_validated(kwargs: dict, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        TargetMap(**kwargs)


def test_limits_are_read_only(tm: TargetMap) -> None:
    with pytest.raises(TypeError):
        tm.limits["hand"] = (0.0, 1.0)  # type: ignore[index]


any_float = st.floats(allow_nan=True, allow_infinity=True, width=64)


@settings(max_examples=200, deadline=None)
@given(st.lists(st.tuples(any_float, any_float, any_float), min_size=1, max_size=20))
def test_never_nan_and_always_within_limits(samples: list[tuple[float, float, float]]) -> None:
    tm = TargetMap(limits=BENTO)
    p, r, f = (np.array(c) for c in zip(*samples, strict=True))
    for j, v in tm.map(p, r, f).items():
        lo, hi = BENTO[j]
        assert np.all(np.isfinite(v)) and np.all((v >= lo) & (v <= hi))
