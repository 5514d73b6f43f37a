"""In-process fake devices for fast daemon tests: an arm, a Trigno EMG stream and a glove.

They implement :class:`~drivers.base.ArmDriver`, :class:`~drivers.base.EmgDriver` and
:class:`~drivers.base.GloveDriver` with no sockets, ptys or threads (the wire-level simulators
in ``drivers/sim`` exercise the codecs and transports; these exercise the daemon). The EMG and
the glove are fed by the one :class:`~drivers.sim.person.VirtualPerson`, so the movement they
show is the same one the demonstration generator and the wire simulators show.

Time
----
Every fake takes a ``clock`` (default ``time.monotonic``) and a ``sleep`` coroutine function
(default ``asyncio.sleep``), the same injection the daemon's scheduler uses, so a test can run
them on a fake clock. Waits are on absolute deadlines and re-check the clock after every sleep
(a sleep may wake early); nothing blocks the event loop.

The streams live on a sample grid anchored at ``start_t`` (a clock time; default: the clock
at the first ``connect()``), which is also the virtual person's ``t = 0``: sample ``i`` of the
EMG is taken at clock time ``start_t + i / rate`` and person time ``i / rate`` (so its noise
is the same as the demonstration generator's), glove record ``k`` at ``start_t + k / rate``.
A stream begins at ``connect()`` with the first whole frame that starts after it and never
delivers a frame before its last sample is due. After a disconnection it resumes on the same
grid, so the frames missed show up as a gap in ``EmgBlock.first_index``.

With ``realtime=False`` the streams ignore the clock after ``connect()``: each ``read()``
returns the next frame at once and the stream's virtual time advances by one frame, which
makes long EMG or glove sequences fast and deterministic.

Fault injection (all fakes)
---------------------------
``fail_next(n, kind)`` makes the next ``n`` transactions raise ``DeviceError(kind=kind)``;
``vanish()`` makes every call except ``close()`` raise ``DeviceDisconnected``
(a pending wait is woken and raises too) until ``restore()`` and a new ``connect()``;
``stall(seconds)`` makes transactions hang (a hung bus, a stalled stream). Any call before
``connect()`` (or after ``close()``) raises ``DeviceDisconnected``.
"""

from __future__ import annotations

import asyncio
import math
import time
from collections import deque
from collections.abc import Awaitable, Callable, Mapping, Sequence
from typing import Any, Protocol

import numpy as np

from drivers.base import ArmReading, DeviceFault, EmgBlock, GloveRecord, error_class
from drivers.sim.person import GLOVE_18, GLOVE_22, MUSCLES, VirtualPerson, hashed_normal

__all__ = [
    "GLOVE_RAW_GAIN",
    "GLOVE_RAW_OFFSET",
    "FakeArm",
    "FakeEmg",
    "FakeGlove",
    "fakes_from_config",
]

Clock = Callable[[], float]
Sleep = Callable[[float], Awaitable[Any]]

#: The fake glove's linear calibration, angle = GAIN * raw + OFFSET (rad, raw in 1..254):
#: spans -1.2 ... +1.85 rad, which holds the virtual person's wrist and finger angles.
GLOVE_RAW_GAIN = 0.012
GLOVE_RAW_OFFSET = -1.2

# Hash stream of the idle EMG channels' noise (the person's streams are below 0x5EED0000).
_S_IDLE_NOISE = 0x1D1E0000


class _Device:
    """Connection state and fault injection shared by the fakes."""

    def __init__(self, name: str, clock: Clock, sleep: Sleep | None) -> None:
        self.name = name
        self._clock = clock
        self._sleep: Sleep = sleep if sleep is not None else asyncio.sleep
        self._connected = False
        self._vanished = False
        self._fail_left = 0
        self._fail_kind = "timeout"
        self._fail_delay = 0.0
        self._fail_only: str | None = None
        self._waiters: set[asyncio.Future[None]] = set()
        self.connect_count = 0  # successful connect() calls

    # -- injection ---------------------------------------------------------------------------

    def fail_next(self, n: int = 1, kind: str = "timeout", *, delay_s: float = 0.0,
                  only: str | None = None) -> None:
        """The next ``n`` transactions (of kind ``only``, e.g. "read", if given) raise
        ``DeviceError(kind=kind)``, each after ``delay_s`` (a real timeout takes its time).
        ``connect``/``close`` are not counted."""
        if n < 0 or delay_s < 0:
            raise ValueError("n and delay_s must be >= 0")
        self._fail_left = int(n)
        self._fail_kind = kind
        self._fail_delay = float(delay_s)
        self._fail_only = only

    def vanish(self) -> None:
        """Unplug: every call but ``close()`` raises "disconnected" until :meth:`restore`."""
        self._vanished = True
        self._connected = False
        self._wake_waiters()

    def restore(self) -> None:
        """Plug back in; the client must ``connect()`` again."""
        self._vanished = False

    @property
    def connected(self) -> bool:
        return self._connected

    @property
    def vanished(self) -> bool:
        return self._vanished

    # -- helpers -----------------------------------------------------------------------------

    def _raise(self, message: str, kind: str) -> None:
        raise error_class(kind)(self.name, message)

    def _check_link(self) -> None:
        if self._vanished:
            self._raise("device vanished (injected)", "disconnected")
        if not self._connected:
            self._raise("not connected", "disconnected")

    def _connect_link(self) -> None:
        if self._vanished:
            self._raise("device vanished (injected)", "disconnected")
        self._connected = True
        self.connect_count += 1

    def _close_link(self) -> None:
        self._connected = False
        self._wake_waiters()

    async def _maybe_fail(self, what: str = "") -> None:
        if self._fail_left > 0 and self._fail_only in (None, what):
            self._fail_left -= 1
            if self._fail_delay > 0:
                await self._wait_until(self._clock() + self._fail_delay)
            self._raise(f"injected {self._fail_kind}", self._fail_kind)

    def _wake_waiters(self) -> None:
        for fut in self._waiters:
            if not fut.done():
                fut.set_result(None)
        self._waiters.clear()

    async def _wait_until(self, due: float) -> None:
        """Wait until ``clock() >= due`` (never early); raise as soon as the link drops."""
        while True:
            self._check_link()
            now = self._clock()
            if now >= due:
                return
            loop = asyncio.get_running_loop()
            woken: asyncio.Future[None] = loop.create_future()
            self._waiters.add(woken)
            sleeper = asyncio.ensure_future(self._sleep(due - now))
            try:
                await asyncio.wait((sleeper, woken), return_when=asyncio.FIRST_COMPLETED)
            finally:
                sleeper.cancel()
                self._waiters.discard(woken)
                if not woken.done():
                    woken.cancel()


# -- arm ------------------------------------------------------------------------------------


def _per_joint(value: float | Sequence[float] | np.ndarray, n: int, what: str) -> np.ndarray:
    a = np.asarray(value, dtype=np.float64)
    if a.ndim == 0:
        a = np.full(n, float(a))
    if a.shape != (n,):
        raise ValueError(f"{what}: expected {n} values, got shape {a.shape}")
    if not np.isfinite(a).all():
        raise ValueError(f"{what}: values must be finite")
    return a.copy()


class FakeArm(_Device):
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


# -- streams --------------------------------------------------------------------------------


class _Stream(_Device):
    """A device that delivers item ``k`` at the absolute grid time ``due(k)``."""

    def __init__(self, name: str, clock: Clock, sleep: Sleep | None, start_t: float | None,
                 realtime: bool) -> None:
        super().__init__(name, clock, sleep)
        self.start_t = None if start_t is None else float(start_t)
        self.realtime = bool(realtime)
        self._next = 0  # grid index of the next item
        self._now: float | None = None  # virtual time (realtime=False)
        self._stall = (math.inf, -math.inf)  # window [from, until) of due times
        self._stall_drop = True
        self.delivered = 0  # items returned by read()
        self.dropped = 0  # items lost to stalls and disconnections

    def _begin(self, k: int) -> float:
        """Clock time of the first data in item ``k``."""
        raise NotImplementedError

    def _due(self, k: int) -> float:
        """Clock time at which item ``k`` is complete and may be delivered."""
        raise NotImplementedError

    def _first(self, f: Callable[[int], float], t: float, period: float) -> int:
        """The smallest k >= 0 with f(k) >= t (f increasing)."""
        assert self.start_t is not None
        k = max(0, math.ceil((t - self.start_t) / period) - 1)
        while f(k) < t:
            k += 1
        while k > 0 and f(k - 1) >= t:
            k -= 1
        return k

    def _period(self) -> float:
        raise NotImplementedError

    def person_time(self, t: float) -> float:
        """The virtual person's time at clock time ``t``."""
        assert self.start_t is not None, "not started"
        return t - self.start_t

    def _virtual_now(self) -> float:
        if self.realtime or self._now is None:
            return float(self._clock())
        return self._now

    def stall(self, seconds: float, *, drop: bool = True) -> None:
        """No items due in the next ``seconds`` (stale data). With ``drop`` they are lost (a
        gap in the counter); without it they arrive in a burst when the stall ends. Items
        already due and not yet read (a backlog in the socket) still arrive at once."""
        if seconds < 0:
            raise ValueError("seconds must be >= 0")
        now = self._virtual_now()
        self._stall = (now, now + seconds)
        self._stall_drop = drop

    async def connect(self) -> None:
        self._connect_link()
        now = float(self._clock())
        if self.start_t is None:
            self.start_t = now
        if self.realtime or self._now is None:
            first = self._first(self._begin, now, self._period())
            if first > self._next and self.delivered:
                self.dropped += first - self._next  # missed while disconnected
            self._next = max(self._next, first)
            self._now = now

    async def close(self) -> None:
        """Never raises (closing is local)."""
        self._close_link()

    async def _next_index(self) -> int:
        """Wait for the next item (realtime) and return its grid index."""
        self._check_link()
        await self._maybe_fail()
        k = self._next
        a, b = self._stall
        if a <= self._due(k) < b:
            if self._stall_drop:
                skip = self._first(self._due, b, self._period())
                self.dropped += skip - k
                k = skip
            elif self.realtime:
                await self._wait_until(b)
        if self.realtime:
            await self._wait_until(self._due(k))
        self._check_link()
        self._next = k + 1
        self._now = self._due(k)
        self.delivered += 1
        return k


class FakeEmg(_Stream):
    """A Trigno EMG stream of the virtual person (implements EmgDriver).

    ``slots`` maps sensor slots (1..``n_channels``) to "biceps" or "triceps"; those columns
    (slot − 1) carry the person's raw EMG, the others small Gaussian noise. Frames of
    ``round(rate_hz · frame_s)`` samples (27 at 2000 Hz, 26 at 1925.93 Hz) arrive every
    ``frame_s``; a rate that is not a whole number of samples per frame is snapped to one
    (1925.93 → 26 / 0.0135 = 1925.926 Hz, as the base station reports it). With ``roll_slot``
    each block carries the person's training-wrist roll at the block's last sample.

    ``elbow_error``, if given, is called once per frame with the person time of the frame's
    last sample and returns intended − robot elbow [rad] (or None): the person watching the
    robot (see :meth:`VirtualPerson.drive`).
    """

    def __init__(self, person: VirtualPerson, slots: Mapping[int, str], *,
                 n_channels: int = 16, rate_hz: float = 2000.0, frame_s: float = 0.0135,
                 clock: Clock = time.monotonic, sleep: Sleep | None = None,
                 start_t: float | None = None, realtime: bool = True,
                 roll_slot: int | None = None,
                 elbow_error: Callable[[float], float | None] | None = None,
                 idle_noise_v: float = 1e-4, name: str = "emg") -> None:
        super().__init__(name, clock, sleep, start_t, realtime)
        if n_channels < 1:
            raise ValueError("n_channels must be >= 1")
        if not (frame_s > 0 and rate_hz > 0 and math.isfinite(rate_hz * frame_s)):
            raise ValueError("rate_hz and frame_s must be > 0")
        n = round(rate_hz * frame_s)
        if n < 1 or abs(rate_hz * frame_s - n) > 0.01:
            raise ValueError(f"rate_hz · frame_s must be a whole number of samples, got "
                             f"{rate_hz * frame_s:g}")
        if abs(rate_hz * frame_s - n) > 1e-9:
            rate_hz = n / frame_s
        for slot, muscle in slots.items():
            if not 1 <= slot <= n_channels:
                raise ValueError(f"slot {slot}: must be within 1..{n_channels}")
            if muscle not in MUSCLES:
                raise ValueError(f"slot {slot}: muscle must be one of {MUSCLES}, "
                                 f"got {muscle!r}")
        if roll_slot is not None and not 1 <= roll_slot <= n_channels:
            raise ValueError(f"roll_slot {roll_slot}: must be within 1..{n_channels}")
        self.person = person
        self.n_channels = int(n_channels)
        self.rate_hz = float(rate_hz)
        self.frame_s = float(frame_s)
        self.samples_per_frame = int(n)
        self.roll_slot = roll_slot
        self.elbow_error = elbow_error
        self.idle_noise_v = float(idle_noise_v)
        self._sensors = sorted((int(s), m) for s, m in slots.items())
        self._columns = [s - 1 for s, _ in self._sensors]

    def _period(self) -> float:
        return self.frame_s

    def _begin(self, k: int) -> float:
        assert self.start_t is not None
        return self.start_t + k * self.frame_s

    def _due(self, k: int) -> float:
        assert self.start_t is not None
        return self.start_t + (k + 1) * self.frame_s

    def frame(self, k: int) -> EmgBlock:
        """Frame ``k`` of the grid, as ``read()`` returns it (pure in k unless the person
        watches the robot through ``elbow_error``)."""
        assert self.start_t is not None, "not started"
        n, c = self.samples_per_frame, self.n_channels
        i0 = k * n
        idx = np.arange(i0, i0 + n)
        pt = idx / self.rate_hz  # person time of each sample
        key = idx[:, None] * c + np.arange(c)[None, :]
        emg = self.idle_noise_v * hashed_normal(self.person.seed, _S_IDLE_NOISE, key)
        if self._sensors:
            err = self.elbow_error(float(pt[-1])) if self.elbow_error is not None else None
            emg[:, self._columns] = self.person.raw_emg(pt, self._sensors, err)
        t_last = self.start_t + float(pt[-1])
        roll = None
        if self.roll_slot is not None:
            roll = float(self.person.wrist_roll(float(pt[-1])))
        return EmgBlock(t=t_last, rate_hz=self.rate_hz, emg=emg, first_index=i0, roll=roll,
                        roll_t=t_last if roll is not None else None)

    async def read(self) -> EmgBlock:
        return self.frame(await self._next_index())


class FakeGlove(_Stream):
    """A CyberGlove streaming the virtual person's hand and wrist (implements GloveDriver).

    Record ``k`` is taken at clock time ``start_t + k / rate_hz``; ``angles`` are the
    person's glove angles then (rad, CyberGlove order) and ``raw`` the sensor bytes of the
    linear calibration ``angle = raw_gain · raw + raw_offset`` (rounded, clipped to 1..254).
    """

    def __init__(self, person: VirtualPerson, *, n_sensors: int = 18, rate_hz: float = 100.0,
                 clock: Clock = time.monotonic, sleep: Sleep | None = None,
                 start_t: float | None = None, realtime: bool = True,
                 raw_gain: float = GLOVE_RAW_GAIN, raw_offset: float = GLOVE_RAW_OFFSET,
                 name: str = "glove") -> None:
        super().__init__(name, clock, sleep, start_t, realtime)
        if n_sensors not in (18, 22):
            raise ValueError(f"n_sensors must be 18 or 22, got {n_sensors!r}")
        if not (rate_hz > 0 and math.isfinite(rate_hz)) or raw_gain == 0:
            raise ValueError("rate_hz must be > 0 and raw_gain non-zero")
        self.person = person
        self.n_sensors = int(n_sensors)
        self.sensor_names = GLOVE_18 if n_sensors == 18 else GLOVE_22
        self.rate_hz = float(rate_hz)
        self.raw_gain = float(raw_gain)
        self.raw_offset = float(raw_offset)

    def _period(self) -> float:
        return 1.0 / self.rate_hz

    def _begin(self, k: int) -> float:
        assert self.start_t is not None
        return self.start_t + k / self.rate_hz

    def _due(self, k: int) -> float:
        return self._begin(k)

    def record(self, k: int) -> GloveRecord:
        """Record ``k`` of the grid (what ``read()`` returns for it; pure in k)."""
        assert self.start_t is not None, "not started"
        pt = k / self.rate_hz
        angles = np.asarray(self.person.glove(pt, self.n_sensors), dtype=np.float64)
        raw = np.clip(np.rint((angles - self.raw_offset) / self.raw_gain), 1, 254)
        return GloveRecord(t=self.start_t + pt, angles=angles, raw=raw.astype(np.uint8))

    async def read(self) -> GloveRecord:
        return self.record(await self._next_index())


# -- wiring from a configuration -------------------------------------------------------------


class _ConfigLike(Protocol):
    """What :func:`fakes_from_config` reads of ``daemon.config.Config`` (drivers must not
    import the daemon)."""

    arm: Any
    emg: Any
    glove: Any

    def joint_limits(self, name: str) -> tuple[float, float]: ...

    def velocity_bound(self, name: str) -> float: ...


def fakes_from_config(cfg: _ConfigLike, person: VirtualPerson, *, realtime: bool = True,
                      clock: Clock = time.monotonic, sleep: Sleep | None = None,
                      start_t: float | None = None, emg_rate_hz: float = 2000.0,
                      start: Mapping[str, float] | None = None, watch_elbow: bool = True,
                      latency_s: float = 0.0005) -> tuple[FakeArm, FakeEmg, FakeGlove]:
    """An arm, EMG and glove for ``cfg``, fed by ``person`` (the daemon passes
    ``daemon.app.synthetic.person_for(cfg, seed)``).

    Joints in ``cfg.arm.joints`` order with the configured limits and velocity bounds, each
    starting mid-range unless ``start`` names its angle. EMG on the configured biceps/triceps
    slots with the roll of ``emg.wrist_imu``; glove with ``glove.sensors`` at
    ``glove.rate_hz``. EMG and glove share ``start_t`` (default: the clock now), so they
    show the same movement at the same clock time. With ``watch_elbow`` the person watches
    the fake arm's elbow (closed loop, as in the demonstration generator).
    """
    names = tuple(cfg.arm.joints.names())
    limits = [cfg.joint_limits(j) for j in names]
    lo = [a for a, _ in limits]
    hi = [b for _, b in limits]
    start = dict(start or {})
    unknown = set(start) - set(names)
    if unknown:
        raise ValueError(f"start: unknown joint(s) {sorted(unknown)}")
    p0 = [start.get(j, 0.5 * (a + b)) for j, (a, b) in zip(names, limits, strict=True)]
    arm = FakeArm(names, lo, hi, [cfg.velocity_bound(j) for j in names], p0, clock=clock,
                  sleep=sleep, latency_s=latency_s,
                  horizon_s=getattr(cfg.arm, "lookahead_s", None))
    t0 = float(clock()) if start_t is None else float(start_t)
    slots = {s: "biceps" for s in cfg.emg.biceps} | {s: "triceps" for s in cfg.emg.triceps}
    elbow_error = None
    if watch_elbow and "elbow" in names:
        e = arm.index("elbow")

        def elbow_error(pt: float) -> float:
            return float(person.intended_elbow(pt)) - float(arm.positions[e])

    emg = FakeEmg(person, slots, rate_hz=emg_rate_hz, clock=clock, sleep=sleep, start_t=t0,
                  realtime=realtime, roll_slot=cfg.emg.wrist_imu, elbow_error=elbow_error)
    glove = FakeGlove(person, n_sensors=cfg.glove.sensors, rate_hz=cfg.glove.rate_hz,
                      clock=clock, sleep=sleep, start_t=t0, realtime=realtime)
    return arm, emg, glove
