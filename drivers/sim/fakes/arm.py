"""The fake arm: joints that integrate their last commanded velocity (an ``ArmDriver``)."""

from __future__ import annotations

import asyncio
import math
import time
from collections import deque
from collections.abc import Sequence

import numpy as np

from drivers.base import ArmReading, DeviceFault

from .device import Clock, FakeDevice, Sleep

__all__ = ["FakeArm"]


def _per_joint(value: float | Sequence[float] | np.ndarray, n: int, what: str) -> np.ndarray:
    a = np.asarray(value, dtype=np.float64)
    if a.ndim == 0:
        a = np.full(n, float(a))
    if a.shape != (n,):
        raise ValueError(f"{what}: expected {n} values, got shape {a.shape}")
    if not np.isfinite(a).all():
        raise ValueError(f"{what}: values must be finite")
    return a.copy()


class FakeArm(FakeDevice):
    """An arm whose joints integrate their last commanded velocity (implements ArmDriver).

    Each joint moves at its last applied velocity, continuously in time and clamped to its
    limits; a command is clamped to ±``vmax`` (NaN/inf → 0) before it is applied, as a real
    driver clamps again behind the safety gate. ``hold()`` zeroes the velocities;
    ``torque(False)`` makes the joints limp (commands are recorded but move nothing). The
    servos keep executing their last command while the bus is down (``vanish()``), as real
    ones do: for ``horizon_s`` after it arrived (the Bento driver's bounded look-ahead goal,
    present position + v x horizon, ``arm.lookahead_s``), then they stop where they are;
    ``horizon_s=None`` keeps a command in force until the next. Reported faults are only
    reported: the fake never switches itself off.

    For tests: ``commands`` holds ``(t, raw command)`` for every command received (before
    clamping), ``max_abs_command`` the largest ``|raw command|`` per joint (NaN once a NaN
    arrived), ``calls`` ``(t, name)`` of every successful call, plus ``torque_on``,
    ``hold_count``, ``connect_count`` and ``positions`` (exact, no noise; settable).
    """

    def __init__(self, joints: Sequence[str], lo: float | Sequence[float],
                 hi: float | Sequence[float], vmax: float | Sequence[float],
                 start: Sequence[float] | None = None, *, clock: Clock = time.monotonic,
                 sleep: Sleep | None = None, latency_s: float = 0.0005,
                 position_noise: float = 0.0, velocity_noise: float = 0.0, seed: int = 0,
                 temperature_c: float = 35.0, history: int = 100_000,
                 horizon_s: float | None = None, name: str = "arm") -> None:
        super().__init__(name, clock, sleep)
        self.joints = tuple(joints)
        n = len(self.joints)
        if n == 0 or len(set(self.joints)) != n:
            raise ValueError(f"joints must be distinct names, got {self.joints!r}")
        self.lo = _per_joint(lo, n, "lo")
        self.hi = _per_joint(hi, n, "hi")
        self.vmax = _per_joint(vmax, n, "vmax")
        if (self.lo >= self.hi).any() or (self.vmax <= 0).any():
            raise ValueError("need lo < hi and vmax > 0 for every joint")
        if latency_s < 0 or position_noise < 0 or velocity_noise < 0:
            raise ValueError("latency and noise must be >= 0")
        p0 = 0.5 * (self.lo + self.hi) if start is None else _per_joint(start, n, "start")
        self._pos = np.clip(p0, self.lo, self.hi)
        self._vel = np.zeros(n)  # applied (clamped) velocity command
        self._t = float(clock())
        if horizon_s is not None and not horizon_s > 0:
            raise ValueError(f"horizon_s must be > 0 or None, got {horizon_s!r}")
        self.horizon_s = horizon_s
        self._expires = math.inf  # when the last command's look-ahead goal is reached
        self.latency_s = float(latency_s)
        self.position_noise = float(position_noise)
        self.velocity_noise = float(velocity_noise)
        self._rng = np.random.default_rng(seed)
        self.temperatures = np.full(n, float(temperature_c))  # settable per joint [degC]
        self.torque_on = True
        self.hold_count = 0
        self.commands: deque[tuple[float, np.ndarray]] = deque(maxlen=history)
        self.calls: deque[tuple[float, str]] = deque(maxlen=history)
        self.max_abs_command = np.zeros(n)
        self._faults: dict[tuple[str, str], DeviceFault] = {}
        self._stall_until = -math.inf
        self._stall_all = False

    # -- observation -------------------------------------------------------------------------

    def index(self, joint: str) -> int:
        return self.joints.index(joint)

    def _project(self, now: float) -> np.ndarray:
        dt = max(min(now, self._expires) - self._t, 0.0)
        return np.clip(self._pos + self._vel * dt, self.lo, self.hi)

    @property
    def positions(self) -> np.ndarray:
        """Exact joint angles now [rad] (no sensor noise, no side effects)."""
        return self._project(self._clock())

    @positions.setter
    def positions(self, value: Sequence[float] | np.ndarray) -> None:
        self._advance(self._clock())
        self._pos = np.clip(_per_joint(value, len(self.joints), "positions"), self.lo, self.hi)

    @property
    def velocities(self) -> np.ndarray:
        """Actual joint velocities now [rad/s] (0 where a limit or the horizon stops it)."""
        now = self._clock()
        if now >= self._expires:
            return np.zeros(len(self.joints))
        return self._actual_velocity(self._project(now))

    @property
    def faults(self) -> tuple[DeviceFault, ...]:
        return tuple(self._faults.values())

    # -- injection ---------------------------------------------------------------------------

    def add_fault(self, fault: DeviceFault) -> None:
        """Report ``fault`` in every reading until :meth:`clear_fault` (replaces one with the
        same source and kind, e.g. to flip ``active``)."""
        self._faults[(fault.source, fault.kind)] = fault

    def clear_fault(self, source: str, kind: str) -> None:
        self._faults.pop((source, kind), None)

    def stall(self, seconds: float, *, all_calls: bool = False) -> None:
        """A hung bus: ``read()`` (every transaction with ``all_calls``) started in the next
        ``seconds`` waits until they are over, then completes normally."""
        if seconds < 0:
            raise ValueError("seconds must be >= 0")
        self._stall_until = self._clock() + seconds
        self._stall_all = all_calls

    # -- physics -----------------------------------------------------------------------------

    def _advance(self, now: float) -> None:
        self._pos = self._project(now)
        self._t = max(now, self._t)
        if now >= self._expires:
            self._vel[:] = 0.0  # the look-ahead goal is reached: the joint holds there

    def _actual_velocity(self, pos: np.ndarray) -> np.ndarray:
        pinned = ((self._vel > 0) & (pos >= self.hi)) | ((self._vel < 0) & (pos <= self.lo))
        return np.where(pinned, 0.0, self._vel)

    def _loads(self, pos: np.ndarray) -> np.ndarray:
        if not self.torque_on:
            return np.zeros(len(self.joints))
        pushing = (self._vel != 0) & (self._actual_velocity(pos) == 0)
        # Holding costs a little, moving more, pushing against a stop a lot.
        return np.where(pushing, 0.6, 0.05 + 0.25 * np.abs(self._vel) / self.vmax)

    async def _transaction(self, what: str, stallable: bool) -> float:
        """Link check, injected failure, stall and bus latency; returns the completion time."""
        self._check_link()
        await self._maybe_fail(what)
        if stallable and self._clock() < self._stall_until:
            await self._wait_until(self._stall_until)
        if self.latency_s > 0:
            await self._sleep(self.latency_s)
        else:
            await asyncio.sleep(0)
        self._check_link()
        now = float(self._clock())
        self._advance(now)
        self.calls.append((now, what))
        return now

    # -- ArmDriver ---------------------------------------------------------------------------

    async def connect(self) -> None:
        self._connect_link()
        self.calls.append((float(self._clock()), "connect"))

    async def close(self) -> None:
        """Never raises (closing is local); the servos keep their last command."""
        self._close_link()
        self.calls.append((float(self._clock()), "close"))

    async def read(self) -> ArmReading:
        now = await self._transaction("read", stallable=True)
        n = len(self.joints)
        pos = self._pos.copy()
        vel = self._actual_velocity(pos)
        if self.position_noise:
            pos = pos + self._rng.normal(0.0, self.position_noise, n)
        if self.velocity_noise:
            vel = vel + self._rng.normal(0.0, self.velocity_noise, n)
        return ArmReading(t=now, positions=pos, velocities=vel, faults=self.faults,
                          temperatures=self.temperatures.copy(), loads=self._loads(self._pos))

    async def command(self, velocities: np.ndarray) -> None:
        raw = np.array(velocities, dtype=np.float64, copy=True)
        if raw.shape != (len(self.joints),):
            raise ValueError(f"{self.name}: command needs {len(self.joints)} velocities, "
                             f"got shape {raw.shape}")
        now = await self._transaction("command", stallable=self._stall_all)
        self.commands.append((now, raw))
        self.max_abs_command = np.maximum(self.max_abs_command, np.abs(raw))
        if self.torque_on:
            v = np.where(np.isfinite(raw), raw, 0.0)
            self._vel = np.clip(v, -self.vmax, self.vmax)
            if self.horizon_s is not None:
                self._expires = now + self.horizon_s

    async def hold(self) -> None:
        await self._transaction("hold", stallable=self._stall_all)
        self._vel[:] = 0.0
        self.torque_on = True
        self.hold_count += 1

    async def torque(self, on: bool) -> None:
        await self._transaction("torque_on" if on else "torque_off", stallable=self._stall_all)
        self._vel[:] = 0.0  # on: goal = present position, so no jump; off: limp
        self.torque_on = bool(on)
