"""Supervision's one reconnect loop, without a daemon."""

from __future__ import annotations

import asyncio
from typing import Any

from daemon.core.supervision import BACKOFF_S, DeviceHealth, Supervised, supervise
from drivers.base import DeviceDisconnected, DeviceProtocolError, DeviceTimeout


async def test_one_loop_reconnects_with_backoff_and_resets_it_on_success() -> None:
    stop = asyncio.Event()
    health = DeviceHealth()
    log: list[Any] = []
    connects = {"n": 0}

    async def connect() -> None:
        connects["n"] += 1
        log.append(("connect", connects["n"]))
        if connects["n"] in (1, 2):
            raise DeviceDisconnected("emg", "gone")

    async def serve() -> None:
        log.append(("serve", health.connected))
        if connects["n"] == 3:
            raise DeviceProtocolError("emg", "garbage")
        stop.set()

    async def close() -> None:
        log.append("close")

    device = Supervised(connect, serve, lambda exc: log.append(("failed", type(exc))), close)
    await asyncio.wait_for(supervise(device, health, stop), 5)
    assert log == [("connect", 1), ("failed", DeviceDisconnected), "close",
                   ("connect", 2), ("failed", DeviceDisconnected), "close",
                   ("connect", 3), ("serve", True), ("failed", DeviceProtocolError), "close",
                   ("connect", 4), ("serve", True)]
    assert health.reconnects == 3 and health.connected
    assert BACKOFF_S[0] < BACKOFF_S[-1]


async def test_a_device_without_close_is_not_closed() -> None:
    stop = asyncio.Event()
    seen: list[str] = []

    async def connect() -> None:
        stop.set()
        raise DeviceTimeout("arm", "no reply")

    async def serve() -> None:
        raise AssertionError("not connected")

    await supervise(Supervised(connect, serve, lambda exc: seen.append(str(exc))),
                    DeviceHealth(), stop)
    assert seen == ["arm: no reply"]
