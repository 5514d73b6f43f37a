"""The daemon's per-tick scalar target map agrees with the vectorised one."""

import math

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from daemon.config import Config
from daemon.core.inputs import target_map

TM = target_map(Config())
angle = st.floats(-10, 10, allow_nan=False)


@settings(max_examples=200, deadline=None)
@given(angle, angle, st.floats(-5, 5, allow_nan=False))
def test_map_one_equals_map_masked(pitch: float, roll: float, fingers: float) -> None:
    one = TM.map_one(pitch, roll, fingers)
    many = TM.map(np.array([pitch]), np.array([roll]), np.array([fingers]))
    for j in ("wrist_flex", "wrist_rot", "hand"):
        assert math.isclose(one[j], float(many[j][0]), rel_tol=0, abs_tol=1e-12)
        lo, hi = TM.limits[j]
        assert lo <= one[j] <= hi


def test_non_finite_input_gives_no_target() -> None:
    one = TM.map_one(math.nan, math.inf, math.nan)
    assert all(math.isnan(v) for v in one.values())
    one = TM.map_one(0.1, math.nan, 0.5)
    assert math.isfinite(one["wrist_flex"]) and math.isnan(one["wrist_rot"])
    assert math.isfinite(one["hand"])
