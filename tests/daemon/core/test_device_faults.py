"""The device-fault policy: which fault or warning a device's trouble gives, and its events."""

from __future__ import annotations

import numpy as np
import pytest

from daemon.core.device_faults import DeviceFaults, fault_kind
from daemon.core.safety import FaultLatch
from daemon.core.supervision import DeviceHealth
from drivers.base import (
    ArmReading,
    DeviceDisconnected,
    DeviceFault,
    DeviceProtocolError,
    DeviceTimeout,
    DeviceUnplugged,
)


class Clock:
    def __init__(self) -> None:
        self.t = 100.0

    def __call__(self) -> float:
        return self.t


def policy(clock: Clock | None = None) -> tuple[DeviceFaults, list[tuple[str, dict]], list]:
    events: list[tuple[str, dict]] = []
    buzzes: list[str] = []
    health = {name: DeviceHealth() for name in ("arm", "emg", "glove")}
    clock = clock or Clock()
    faults = DeviceFaults(FaultLatch(clock), health,
                          lambda kind, **data: events.append((kind, data)),  # type: ignore[arg-type]
                          buzzes.append, clock, arm_stale_s=0.1)
    return faults, events, buzzes


def test_fault_kind_is_the_error_types_name() -> None:
    assert fault_kind(DeviceTimeout("arm", "x"), "error") == "timeout"
    assert fault_kind(DeviceUnplugged("glove", "x"), "error") == "unplugged"
    assert fault_kind(OSError("x"), "OSError") == "OSError"


def test_emg_lost_latches_a_fault_glove_lost_only_warns() -> None:
    faults, events, buzzes = policy()
    faults.stream_lost("glove", DeviceUnplugged("glove", "unplugged"), latch=False)
    assert not faults.latch.faulted and faults.warnings == {"glove": "glove: unplugged"}
    faults.stream_lost("emg", DeviceDisconnected("emg", "reset"), latch=True)
    assert faults.latch.faulted and buzzes == ["fault"]
    assert [f["kind"] for f in faults.latch.faults] == ["disconnected"]
    assert [e[1]["error"] for e in events] == ["unplugged", "disconnected"]
    faults.stream_back("glove")
    faults.stream_back("emg")
    assert faults.warnings == {}
    assert faults.latch.clear() == [("emg", "disconnected")]


def test_missed_arm_reads_stop_a_tick_until_the_silence_lasts() -> None:
    clock = Clock()
    faults, events, _ = policy(clock)
    assert faults.arm_read_missed(DeviceTimeout("arm", "no reply")) is True
    clock.t += 0.05
    assert faults.arm_read_missed(TimeoutError()) is True
    clock.t += 0.06
    assert faults.arm_read_missed(TimeoutError()) is False  # silent for arm_stale_s
    assert faults.health["arm"].missed_reads == 3 and not faults.health["arm"].connected
    assert [(f["kind"], f["message"]) for f in faults.latch.faults] == [
        ("timeout", "no reply from the arm")]
    assert events[-1] == ("device_error", {"device": "arm", "error": "timeout",
                                           "message": "no reply from the arm"})
    faults.arm_connected()
    assert faults.latch.clear() == [("arm", "timeout")]
    # Any other failure latches at once.
    assert faults.arm_read_missed(DeviceProtocolError("arm", "bad checksum")) is False
    assert faults.latch.faults[-1]["kind"] == "protocol"


@pytest.mark.parametrize("active", [True, False])
def test_a_servo_silent_for_arm_stale_s_latches(active: bool) -> None:
    faults, _, _ = policy()

    def reading(t: float, *f: DeviceFault) -> ArmReading:
        return ArmReading(t, np.zeros(5), np.zeros(5), faults=f)

    timeout = DeviceFault("arm.hand", "timeout", "hand: no reply", True)
    faults.arm_reading(reading(1.0, timeout))
    faults.arm_reading(reading(1.05, timeout))
    assert not faults.latch.faulted
    if not active:
        faults.arm_reading(reading(1.08, DeviceFault("arm.hand", "timeout", "x", False)))
    faults.arm_reading(reading(1.11, timeout))
    assert faults.latch.faulted is active
