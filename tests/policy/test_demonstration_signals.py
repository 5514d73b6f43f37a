"""The demonstration's extra signal columns, and scripted (scheduled) targets."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from policy.demonstration import Demonstration, DemonstrationError, read_csv, write_csv
from policy.targets import Schedule


def _demo(signals: dict[str, np.ndarray]) -> Demonstration:
    t = np.arange(6) * 0.04
    z = np.zeros(6)
    return Demonstration(t, z, z + 3.0, z, {"hand": z + 3.5}, {"hand": z + 3.4},
                         signals=signals)


def test_signals_round_trip_through_csv(tmp_path: Path) -> None:
    roll = np.linspace(-0.5, 0.5, 6)
    demo = _demo({"wrist_roll": roll, "shoulder": np.full(6, 3.1)})
    write_csv(demo, tmp_path / "d.csv")
    header = (tmp_path / "d.csv").read_text().splitlines()[0]
    assert header == "t,emg_diff,elbow,elbow_vel,target_hand,hand,wrist_roll,shoulder"
    back = read_csv(tmp_path / "d.csv", signals=("wrist_roll",))
    assert list(back.signals) == ["wrist_roll"]
    np.testing.assert_array_equal(back.signals["wrist_roll"], roll)
    assert read_csv(tmp_path / "d.csv").signals == {}  # read only when asked for
    np.testing.assert_array_equal(back.slice(2, 4).signals["wrist_roll"], roll[2:4])


def test_a_missing_signal_column_is_named(tmp_path: Path) -> None:
    write_csv(_demo({}), tmp_path / "d.csv")
    with pytest.raises(DemonstrationError, match=r"column 'emg_biceps', line 1: missing column"):
        read_csv(tmp_path / "d.csv", signals=("emg_biceps",))


def test_an_absent_velocity_is_the_angles_difference(tmp_path: Path) -> None:
    angle = np.array([3.0, 3.0, 3.04, 3.12, 3.12, 3.0])
    write_csv(_demo({"shoulder": angle}), tmp_path / "d.csv")
    back = read_csv(tmp_path / "d.csv", signals=("shoulder", "shoulder_vel"))
    np.testing.assert_allclose(back.signals["shoulder_vel"], [0, 0, 1.0, 2.0, 0, -3.0])
    with pytest.raises(DemonstrationError, match="'shoulder_vel'"):
        read_csv(tmp_path / "d.csv", signals=("shoulder_vel",))  # no angle to difference


def test_a_non_finite_signal_is_refused(tmp_path: Path) -> None:
    p = tmp_path / "d.csv"
    write_csv(_demo({"wrist_roll": np.zeros(6)}), p)
    text = p.read_text().replace("\n0.12,0.0,3.0,0.0,3.5,3.4,0.0", "\n0.12,0.0,3.0,0.0,3.5,3.4,nan")
    p.write_text(text)
    with pytest.raises(DemonstrationError, match="'wrist_roll', line 5"):
        read_csv(p, signals=("wrist_roll",))


def test_signals_may_not_clash_with_table_columns() -> None:
    with pytest.raises(ValueError, match="clashes"):
        _demo({"elbow": np.zeros(6)})


def test_a_schedule_is_piecewise_linear_and_repeats() -> None:
    s = Schedule((0.0, 1.0, 3.0), (3.0, 3.5, 3.0))
    np.testing.assert_allclose(s.at(np.array([0.0, 0.5, 1.0, 2.0, 3.0, 3.5, 7.0])),
                               [3.0, 3.25, 3.5, 3.25, 3.0, 3.25, 3.5])
    assert s.at(0.5) == pytest.approx(3.25)
    assert math.isnan(s.at(math.nan))
    assert Schedule((0.0,), (3.2,)).at(100.0) == 3.2


@pytest.mark.parametrize(("times", "values", "match"), [
    ((), (), "at least one"), ((0.0, 1.0), (3.0,), "as many values"),
    ((0.5, 1.0), (3.0, 3.1), "start at 0"), ((0.0, 1.0, 1.0), (3, 3, 3), "strictly increase"),
    ((0.0, 1.0), (3.0, math.inf), "finite")])
def test_a_bad_schedule_is_refused(times: tuple, values: tuple, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        Schedule(times, values)
