"""The linearm driver: the `drivers.base.ArmDriver` interface over the line protocol."""

from __future__ import annotations

import asyncio
import time

import numpy as np

from drivers.base import ArmReading, DeviceDisconnected, DeviceProtocolError, DeviceTimeout

from . import protocol

REPLY_TIMEOUT_S = 0.02


class LineArm:
    def __init__(self, path: str, joints: tuple[str, ...], max_velocity: float) -> None:
        self.path = path
        self.joints = joints
        self.max_velocity = max_velocity
        self._reader: asyncio.StreamReader | None = None
        self._writer: asyncio.StreamWriter | None = None

    async def connect(self) -> None:
        await self.close()
        try:
            self._reader, self._writer = await asyncio.open_unix_connection(self.path)
        except OSError as exc:
            raise DeviceDisconnected("linearm", f"cannot connect to {self.path}: {exc}") from None
        verb, values = protocol.parse_line(await self._ask(b"HELLO\n"))
        if verb != "LINEARM" or values != [len(self.joints)]:
            raise DeviceProtocolError("linearm", f"not a {len(self.joints)}-joint linearm")

    async def close(self) -> None:
        if self._writer is not None:
            self._writer.close()
        self._reader = self._writer = None

    async def _ask(self, line: bytes) -> bytes:
        if self._writer is None or self._reader is None:
            raise DeviceDisconnected("linearm", "not connected")
        try:
            self._writer.write(line)
            return (await asyncio.wait_for(self._reader.readline(), REPLY_TIMEOUT_S)).rstrip()
        except TimeoutError:
            raise DeviceTimeout("linearm", f"no reply to {line!r}") from None
        except OSError as exc:
            raise DeviceDisconnected("linearm", str(exc)) from None

    async def read(self) -> ArmReading:
        reply = await self._ask(b"READ\n")
        try:
            pos, vel = protocol.parse_state(reply, len(self.joints))
        except protocol.LineProtocolError as exc:
            raise DeviceProtocolError("linearm", str(exc)) from None
        return ArmReading(time.monotonic(), np.array(pos), np.array(vel))

    async def _ok(self, line: bytes) -> None:
        reply = await self._ask(line)
        if reply != b"OK":
            raise DeviceProtocolError("linearm", f"{line!r} refused: {reply!r}")

    async def command(self, velocities: np.ndarray) -> None:
        # Clamped again here: the daemon's safety gate is the first line, not the only one.
        v = np.clip(np.nan_to_num(velocities), -self.max_velocity, self.max_velocity)
        await self._ok(protocol.request("MOVE", *v))

    async def hold(self) -> None:
        await self._ok(b"HOLD\n")

    async def torque(self, on: bool) -> None:
        await self._ok(protocol.request("TORQUE", int(on)))


async def probe(path: str, n_joints: int) -> dict[str, object]:
    arm = LineArm(path, tuple(f"j{i}" for i in range(n_joints)), 0.0)
    await arm.connect()
    try:
        reading = await arm.read()
        return {"socket": path, "positions": [round(p, 3) for p in reading.positions]}
    finally:
        await arm.close()
