"""Trigno SDK client: the wrist IMU's AUX layout from its channels' units."""

from __future__ import annotations

from drivers.trigno.info import IMU_9DOF, ImuLayout, imu_layout_from_units

# -- IMU layouts ------------------------------------------------------------------------------


def test_imu_layout_from_units() -> None:
    im = ["g", "g", "g", "\xb0/s", "\xb0/s", "\xb0/s", "uT", "uT", "uT"]
    assert imu_layout_from_units(im) == IMU_9DOF
    assert imu_layout_from_units(["Q"] * 4) == ImuLayout(quaternion=0)
    assert imu_layout_from_units(["?/s"] * 3) == ImuLayout(gyro=0)
    assert imu_layout_from_units(["g", "g", "g", "deg/s", "deg/s", "deg/s"]) == \
        ImuLayout(acc=0, gyro=3)
    assert imu_layout_from_units(["V"]).kind == "none"

