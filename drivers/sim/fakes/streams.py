"""The fake streams: items on a sample grid anchored at ``start_t``, the virtual person's EMG
(:class:`FakeEmg`, an ``EmgDriver``) and glove (:class:`FakeGlove`, a ``GloveDriver``).

See :mod:`drivers.sim.fakes` for the grid, ``realtime`` and the injections.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Mapping

import numpy as np

from drivers.base import EmgBlock, GloveRecord
from drivers.sim.person import GLOVE_18, GLOVE_22, MUSCLES, VirtualPerson, hashed_normal

from .device import Clock, FakeDevice, Sleep

__all__ = ["GLOVE_RAW_GAIN", "GLOVE_RAW_OFFSET", "FakeEmg", "FakeGlove", "GridStream"]

#: The fake glove's linear calibration, angle = GAIN * raw + OFFSET (rad, raw in 1..254):
#: spans -1.2 ... +1.85 rad, which holds the virtual person's wrist and finger angles.
GLOVE_RAW_GAIN = 0.012
GLOVE_RAW_OFFSET = -1.2

# Hash stream of the idle EMG channels' noise (the person's streams are below 0x5EED0000).
_S_IDLE_NOISE = 0x1D1E0000


class GridStream(FakeDevice):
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


class FakeEmg(GridStream):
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


class FakeGlove(GridStream):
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
