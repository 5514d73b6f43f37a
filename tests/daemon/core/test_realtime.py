"""Real-time settings: requests not permitted give one warning each and never an exception.

Every system call is monkeypatched: the test process must never really switch to
SCHED_FIFO or lock its memory (the tests may run as root).
"""

from __future__ import annotations

import errno
import gc
import logging
import os

import pytest

from daemon.core import realtime


@pytest.fixture(autouse=True)
def no_real_calls(monkeypatch: pytest.MonkeyPatch) -> list[tuple]:
    calls: list[tuple] = []

    def fake_sched(pid: int, policy: int, param: object) -> None:
        calls.append(("sched", pid, policy, param.sched_priority))

    def fake_mlockall(flags: int) -> int:
        calls.append(("mlockall", flags))
        return 0

    monkeypatch.setattr(os, "sched_setscheduler", fake_sched)
    monkeypatch.setattr(realtime, "_mlockall", fake_mlockall)
    monkeypatch.setattr(realtime, "_memlock_bounded", lambda: None)
    return calls


def _warnings(caplog: pytest.LogCaptureFixture) -> list[str]:
    return [r.getMessage() for r in caplog.records
            if r.levelno == logging.WARNING and r.name == "daemon.core.realtime"]


def test_nothing_requested_does_nothing(no_real_calls: list[tuple],
                                        caplog: pytest.LogCaptureFixture) -> None:
    caplog.set_level(logging.DEBUG)
    assert realtime.apply_realtime(0, False) == []
    assert no_real_calls == []
    assert _warnings(caplog) == []


def test_permitted_requests_are_applied_silently(no_real_calls: list[tuple],
                                                 caplog: pytest.LogCaptureFixture) -> None:
    caplog.set_level(logging.INFO)
    assert realtime.apply_realtime(40, True) == []
    assert ("sched", 0, os.SCHED_FIFO | os.SCHED_RESET_ON_FORK, 40) in no_real_calls
    assert ("mlockall", realtime._mcl_flags()) in no_real_calls
    assert _warnings(caplog) == []


def test_mcl_flags_are_current_and_future() -> None:
    # 1 | 2 on x86 and ARM (<sys/mman.h>); other architectures have their own pair.
    assert realtime._mcl_flags() in (3, 0x6000, 8192 | 16384)


def test_eperm_priority_gives_one_warning(monkeypatch: pytest.MonkeyPatch,
                                          caplog: pytest.LogCaptureFixture) -> None:
    def denied(*_a: object) -> None:
        raise PermissionError(errno.EPERM, "Operation not permitted")

    monkeypatch.setattr(os, "sched_setscheduler", denied)
    out = realtime.apply_realtime(50, False)
    assert len(out) == 1 and _warnings(caplog) == out
    msg = out[0]
    assert "realtime_priority = 50" in msg and "not permitted" in msg
    assert "LimitRTPRIO" in msg and "CAP_SYS_NICE" in msg
    assert "\n" not in msg


def test_eperm_mlockall_gives_one_warning(monkeypatch: pytest.MonkeyPatch,
                                          caplog: pytest.LogCaptureFixture) -> None:
    monkeypatch.setattr(realtime, "_mlockall", lambda flags: errno.EPERM)
    out = realtime.apply_realtime(0, True)
    assert len(out) == 1 and _warnings(caplog) == out
    assert "lock_memory" in out[0] and "not permitted" in out[0]
    assert "LimitMEMLOCK" in out[0] and "CAP_IPC_LOCK" in out[0]


def test_both_denied_gives_exactly_two_warnings(monkeypatch: pytest.MonkeyPatch,
                                                caplog: pytest.LogCaptureFixture) -> None:
    def denied(*_a: object) -> None:
        raise PermissionError(errno.EPERM, "Operation not permitted")

    monkeypatch.setattr(os, "sched_setscheduler", denied)
    monkeypatch.setattr(realtime, "_mlockall", lambda flags: errno.ENOMEM)
    out = realtime.apply_realtime(99, True)
    assert len(out) == 2 and _warnings(caplog) == out
    assert "LimitRTPRIO" in out[0] and "LimitMEMLOCK" in out[1]


def test_finite_memlock_limit_refuses_to_lock_future_memory(
        monkeypatch: pytest.MonkeyPatch, no_real_calls: list[tuple],
        caplog: pytest.LogCaptureFixture) -> None:
    monkeypatch.setattr(realtime, "_memlock_bounded", lambda: 8 << 20)
    out = realtime.apply_realtime(0, True)
    assert len(out) == 1 and _warnings(caplog) == out
    assert "LimitMEMLOCK=infinity" in out[0] and str(8 << 20) in out[0]
    assert not any(c[0] == "mlockall" for c in no_real_calls)


def test_unsupported_gives_one_warning_each(monkeypatch: pytest.MonkeyPatch,
                                            caplog: pytest.LogCaptureFixture) -> None:
    def missing(*_a: object) -> None:
        raise AttributeError("module 'os' has no attribute 'sched_setscheduler'")

    monkeypatch.setattr(os, "sched_setscheduler", missing)
    monkeypatch.setattr(realtime, "_mlockall", lambda flags: errno.ENOSYS)
    out = realtime.apply_realtime(10, True)
    assert len(out) == 2 and _warnings(caplog) == out
    assert all("not supported" in m for m in out)


def test_bad_priority_is_a_usage_error() -> None:
    for bad in (-1, 100, 1.5, True):
        with pytest.raises(ValueError, match=r"0\.\.99"):
            realtime.apply_realtime(bad, False)  # type: ignore[arg-type]


def test_has_capability_reads_proc_status() -> None:
    assert isinstance(realtime._has_capability(14), bool)


def test_freeze_gc_moves_objects_to_the_permanent_generation() -> None:
    try:
        realtime.freeze_gc()
        assert gc.get_freeze_count() > 0
    finally:
        gc.unfreeze()
