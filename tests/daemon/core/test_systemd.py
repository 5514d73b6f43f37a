"""systemd notify: real datagram sockets (path and abstract), watchdog interval, the gate."""

from __future__ import annotations

import logging
import os
import socket
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

from daemon.core.systemd import Notifier, WatchdogGate


@pytest.fixture
def receiver(tmp_path: Path) -> Iterator[tuple[str, socket.socket]]:
    """A stand-in for systemd's notify socket, bound in tmp_path."""
    path = str(tmp_path / "notify")
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    sock.bind(path)
    sock.settimeout(2.0)
    yield path, sock
    sock.close()


def _recv(sock: socket.socket) -> str:
    return sock.recv(4096).decode()


def test_messages_reach_the_socket(receiver: tuple[str, socket.socket]) -> None:
    path, sock = receiver
    with Notifier({"NOTIFY_SOCKET": path}) as n:
        assert n.enabled
        n.ready()
        assert _recv(sock) == "READY=1"
        n.ready("deploy, 3 joints")
        assert _recv(sock) == "READY=1\nSTATUS=deploy, 3 joints"
        n.status("recording\nto /var/lib")  # a newline cannot start a second assignment
        assert _recv(sock) == "STATUS=recording to /var/lib"
        n.watchdog()
        assert _recv(sock) == "WATCHDOG=1"
        n.stopping()
        assert _recv(sock) == "STOPPING=1"
        before = time.monotonic_ns() // 1000
        n.reloading()
        first, second = _recv(sock).split("\n")
        after = time.monotonic_ns() // 1000
        assert first == "RELOADING=1"
        key, value = second.split("=")
        assert key == "MONOTONIC_USEC" and before <= int(value) <= after
        assert n.send("EXTEND_TIMEOUT_USEC=5000000")
        assert _recv(sock) == "EXTEND_TIMEOUT_USEC=5000000"
    assert not n.enabled
    n.ready()  # after close: a no-op, no exception


def test_abstract_namespace_socket() -> None:
    name = f"bento-lfd-test-{os.getpid()}-{time.monotonic_ns()}"
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    sock.bind("\0" + name)
    sock.settimeout(2.0)
    try:
        with Notifier({"NOTIFY_SOCKET": "@" + name}) as n:
            assert n.enabled
            n.ready()
            n.watchdog()
            assert _recv(sock) == "READY=1"
            assert _recv(sock) == "WATCHDOG=1"
    finally:
        sock.close()


def test_no_socket_is_a_no_op() -> None:
    n = Notifier({})
    assert not n.enabled
    assert n.watchdog_interval_s is None
    n.ready("x")
    n.status("x")
    n.watchdog()
    n.stopping()
    n.reloading()
    assert n.send("READY=1") is False
    n.close()


def test_unsupported_address_disables(caplog: pytest.LogCaptureFixture) -> None:
    n = Notifier({"NOTIFY_SOCKET": "vsock:2:1234"})
    assert not n.enabled
    assert "unsupported NOTIFY_SOCKET" in caplog.text
    n.ready()


def test_default_env_is_os_environ(receiver: tuple[str, socket.socket],
                                   monkeypatch: pytest.MonkeyPatch) -> None:
    path, sock = receiver
    monkeypatch.setenv("NOTIFY_SOCKET", path)
    monkeypatch.delenv("WATCHDOG_USEC", raising=False)
    with Notifier() as n:
        n.ready()
        assert _recv(sock) == "READY=1"
        assert n.watchdog_interval_s is None


def test_vanished_socket_never_raises(receiver: tuple[str, socket.socket],
                                      caplog: pytest.LogCaptureFixture) -> None:
    path, sock = receiver
    n = Notifier({"NOTIFY_SOCKET": path})
    sock.close()
    os.unlink(path)
    caplog.set_level(logging.DEBUG, logger="daemon.core.systemd")
    for _ in range(3):
        n.watchdog()
        n.status("still here")
    assert n.send("WATCHDOG=1") is False
    failures = [r for r in caplog.records if "notify" in r.getMessage()]
    assert len(failures) == 1 and failures[0].levelno == logging.DEBUG  # logged once
    n.close()


def test_full_socket_never_blocks(receiver: tuple[str, socket.socket]) -> None:
    path, _ = receiver  # nobody reads: the receive queue fills up
    n = Notifier({"NOTIFY_SOCKET": path})
    t0 = time.perf_counter()
    results = [n.send("STATUS=" + "x" * 1000) for _ in range(2000)]
    assert time.perf_counter() - t0 < 5  # generous: it would hang forever if blocking
    assert results[0] and not all(results)
    n.close()


@pytest.mark.parametrize(("env", "expected"), [
    ({"WATCHDOG_USEC": "2000000"}, 1.0),
    ({"WATCHDOG_USEC": "2000000", "WATCHDOG_PID": str(os.getpid())}, 1.0),
    ({"WATCHDOG_USEC": "2000000", "WATCHDOG_PID": "1"}, None),  # meant for another process
    ({"WATCHDOG_USEC": "0"}, None),
    ({"WATCHDOG_USEC": "soon"}, None),
    ({"WATCHDOG_USEC": "500000", "WATCHDOG_PID": "x"}, None),
    ({}, None),
])
def test_watchdog_interval_from_env(tmp_path: Path, env: dict[str, str],
                                    expected: float | None) -> None:
    n = Notifier({"NOTIFY_SOCKET": str(tmp_path / "nobody"), **env})
    assert n.watchdog_interval_s == expected
    n.close()


class FakeClock:
    def __init__(self) -> None:
        self.t = 100.0

    def __call__(self) -> float:
        return self.t


class RecordingNotifier(Notifier):
    def __init__(self, interval: float | None) -> None:
        super().__init__({})
        self.watchdog_interval_s = interval
        self.pings = 0

    def watchdog(self) -> None:
        self.pings += 1


def test_gate_pings_only_while_the_heartbeat_is_fresh() -> None:
    clock = FakeClock()
    n = RecordingNotifier(interval=1.0)
    gate = WatchdogGate(n, max_age_s=0.5, clock=clock)
    assert gate.interval_s == 1.0
    assert not gate.maybe_ping()  # no beat yet: the control loop has not proved itself
    gate.beat()
    assert gate.maybe_ping() and n.pings == 1
    # Beats every 40 ms for 3 s, maybe_ping every 100 ms: one ping per interval.
    for step in range(1, 76):
        clock.t = 100.0 + 0.04 * step
        gate.beat()
        if step % 2 == 0:
            gate.maybe_ping()
    assert n.pings == 3  # at 100.0, ~101.0, ~102.0
    # The control loop stalls: pings stop once the last beat is max_age_s old.
    last_beat = clock.t
    clock.t = last_beat + 1.2
    assert not gate.maybe_ping()
    clock.t = last_beat + 5.0
    assert not gate.maybe_ping()
    assert n.pings == 3
    # It recovers.
    gate.beat()
    assert gate.maybe_ping() and n.pings == 4


def test_gate_age_boundary_and_explicit_now() -> None:
    n = RecordingNotifier(interval=0.1)
    gate = WatchdogGate(n, max_age_s=0.5, clock=lambda: 0.0)
    gate.beat(now=10.0)
    assert not gate.maybe_ping(now=10.5)  # exactly max_age_s old is stale
    assert gate.maybe_ping(now=10.49)
    assert not gate.maybe_ping(now=10.495)  # too soon after the last ping
    assert n.pings == 1


def test_gate_without_watchdog_never_pings() -> None:
    n = RecordingNotifier(interval=None)
    gate = WatchdogGate(n, max_age_s=0.5, clock=lambda: 1.0)
    gate.beat()
    assert not gate.maybe_ping()
    assert n.pings == 0
    override = WatchdogGate(n, max_age_s=0.5, interval_s=0.2, clock=lambda: 1.0)
    override.beat()
    assert override.maybe_ping() and n.pings == 1


def test_gate_rejects_bad_age() -> None:
    with pytest.raises(ValueError):
        WatchdogGate(RecordingNotifier(1.0), max_age_s=0)


def test_gate_sends_real_datagrams(receiver: tuple[str, socket.socket]) -> None:
    path, sock = receiver
    clock = FakeClock()
    with Notifier({"NOTIFY_SOCKET": path, "WATCHDOG_USEC": "2000000"}) as n:
        gate = WatchdogGate(n, max_age_s=0.5, clock=clock)
        gate.beat()
        assert gate.maybe_ping()
        assert _recv(sock) == "WATCHDOG=1"
