"""The Delsys Trigno EMG driver: :class:`TrignoEmg`, an ``EmgDriver`` over the Trigno Control
Utility's SDK TCP server (reference ``reference/trigno-and-cyberglove.md`` Part A).

:meth:`TrignoEmg.connect` opens the command connection (:mod:`.channel`) and, before START,
the EMG data connection (and the AUX one, for the wrist IMU: :mod:`.data_port`); asks the
base what it has (:mod:`.query`: master, paired and active sensors, frame, rates, IMU
layout); then sends ``START``. The data ports' bytes become whole samples with sample times
(:mod:`.data`), read as :class:`~drivers.base.EmgBlock` objects with the wrist roll.
``STOP`` and ``QUIT`` at :meth:`TrignoEmg.close`.

Time
----
Each data port keeps a running sample counter anchored to the host clock
(:class:`~drivers.trigno.data.SampleClock`): block times never lie in the future and follow
the counter, not the network jitter. ``EmgBlock.first_index`` continues across reconnections
on the old anchor, so the samples missed while disconnected show up as a gap.

Failures
--------
EOF or a socket error on any port, a command timeout, and silence while started (no EMG for
``stale_timeout_s``; the first data after START may take ``first_data_timeout_s``) raise
:class:`~drivers.base.DeviceError` from :meth:`TrignoEmg.read` (kinds ``disconnected``,
``timeout``, ``stale``, ``protocol``); :meth:`TrignoEmg.connect` also raises kind ``sensor``
(a used slot without a paired, active sensor) and ``not_master``. The daemon faults, calls
``close()`` and later ``connect()`` again, which opens fresh connections.

Units: EMG volts (as sent); accelerometer g → m/s², gyroscope °/s → rad/s at this boundary.
"""

from __future__ import annotations

import asyncio
import logging
import math
import time
from collections import deque
from collections.abc import Callable, Iterable, Mapping
from typing import Any

import numpy as np

from drivers.base import (
    DeviceDisconnected,
    DeviceError,
    DeviceProtocolError,
    DeviceStale,
    EmgBlock,
)

from .channel import TrignoCommandChannel
from .data import SampleAssembler, SampleClock
from .data_port import DataPort, open_data_port
from .info import ImuLayout, TrignoInfo
from .protocol import (
    AUX_FLOATS_IM,
    AUX_FLOATS_LEGACY,
    IM_PORTS,
    LEGACY_PORTS,
    N_SLOTS,
    PortSet,
    parse_banner,
)
from .query import BaseQuery

__all__ = ["TrignoEmg"]

log = logging.getLogger(__name__)

STANDARD_GRAVITY = 9.80665
_DEG = math.pi / 180.0


class _Session:
    """One connection's sockets, counters and failure state (a reconnect makes a new one)."""

    def __init__(self) -> None:
        self.channel: TrignoCommandChannel | None = None
        self.ports: list[DataPort] = []
        self.failure: DeviceError | None = None
        self.waiter: asyncio.Future[None] | None = None  # read() waiting for data
        self.watchdog: asyncio.TimerHandle | None = None
        self.started = False
        self.started_at = math.inf
        self.emg_count = 0
        self.aux_count = 0
        self.emg_clock: SampleClock | None = None
        self.aux_clock: SampleClock | None = None
        self.index_base: int | None = None
        self.last_data = -math.inf
        self.emg_first: tuple[float, int] | None = None  # (arrival, count) of the first chunk
        self.emg_last: tuple[float, int] | None = None
        self.aux_first: tuple[float, int] | None = None
        self.aux_last: tuple[float, int] | None = None

    def fail(self, exc: DeviceError) -> None:
        if self.failure is None:
            self.failure = exc
        if self.watchdog is not None:
            self.watchdog.cancel()
            self.watchdog = None
        self.wake()

    def wake(self) -> None:
        w = self.waiter
        if w is not None and not w.done():
            w.set_result(None)


class TrignoEmg:
    """EMG (16 slots, volts) and the training-wrist roll from a Trigno base (EmgDriver).

    ``wrist_imu`` is the 1-based slot of the training-wrist IMU (None: no roll, the AUX port
    is not opened). ``slots`` maps the other slots the caller uses to their role (e.g.
    ``{1: "biceps", 3: "triceps"}``): each must hold a paired, active sensor at connect, as
    must ``wrist_imu``. ``port_set`` picks the default data ports and the AUX layout: ``"im"``
    (50043/50044, 9 floats per slot) or ``"legacy"`` (50041/50042, 3 accelerometer floats
    per slot). ``imu_layout`` "auto" reads the IMU's AUX channel units (fallback: the mode);
    or force "quaternion", "imu" (acc 0–2, gyro 3–5, mag 6–8), "acc" or "gyro".
    ``roll_factory(kind)`` builds the roll estimator once the layout is known (``kind`` is
    "quaternion" or "imu"; the daemon passes :func:`policy.roll.estimator_for` with the
    configured forearm axis and neutral pose — drivers never import ``policy``). A
    quaternion estimator has ``update(q (n, 4) wxyz) -> roll (n,)``, an IMU one
    ``update(t (n,), gyro (n, 3) rad/s | None, acc (n, 3) m/s² | None) -> roll (n,)``; both
    have ``set_neutral``. The estimator is kept across reconnections while the layout stays
    the same. Without a factory the blocks carry no roll. ``setup_commands`` are sent (each
    must not be refused) before the queries, e.g. ``("UPSAMPLE ON",)``. ``aux_callback(t,
    samples)`` receives every AUX chunk (sample times, raw (n, 16 × floats per slot) float32
    in device units), e.g. to record the raw IMU.

    Wake-ups cost more than the data (~150 a second): the EMG socket reports readable only
    once a whole frame is buffered (``SO_RCVLOWAT``), the AUX socket once
    ``aux_frames_per_wake`` frames are (default 2: the roll updates every 27 ms, at most one
    frame later than it could, with its own exact ``roll_t``; the tick reads it every 40 ms).
    """

    def __init__(self, host: str = "127.0.0.1", command_port: int = IM_PORTS[0],
                 emg_port: int | None = None, aux_port: int | None = None, *,
                 port_set: PortSet = "im", wrist_imu: int | None = None,
                 slots: Mapping[int, str] | None = None,
                 imu_layout: str = "auto", quaternion_order: str = "wxyz",
                 roll_factory: Callable[[str], Any] | None = None,
                 setup_commands: Iterable[str] = (), open_aux: bool | None = None,
                 aux_callback: Callable[[np.ndarray, np.ndarray], None] | None = None,
                 aux_frames_per_wake: int = 2,
                 connect_timeout_s: float = 3.0, command_timeout_s: float = 5.0,
                 first_data_timeout_s: float = 5.0, stale_timeout_s: float = 0.5,
                 close_timeout_s: float = 0.4, max_backlog_s: float = 5.0,
                 clock_leak: float = 1e-4, clock: Callable[[], float] = time.monotonic,
                 name: str = "emg") -> None:
        self.roles = _checked_roles(port_set, wrist_imu, slots, imu_layout, quaternion_order)
        defaults = IM_PORTS if port_set == "im" else LEGACY_PORTS
        self.host = host
        self.command_port = int(command_port)
        self.emg_port = int(emg_port if emg_port is not None else defaults[1])
        self.aux_port = int(aux_port if aux_port is not None else defaults[2])
        self.port_set = port_set
        self.aux_floats = AUX_FLOATS_IM if port_set == "im" else AUX_FLOATS_LEGACY
        self.wrist_imu = wrist_imu
        self.imu_layout = imu_layout
        self.quaternion_order = quaternion_order
        self.roll_factory = roll_factory
        self.setup_commands = tuple(setup_commands)
        self.aux_callback = aux_callback
        if not 1 <= int(aux_frames_per_wake) <= 8:
            raise ValueError(f"aux_frames_per_wake must be 1..8, got {aux_frames_per_wake!r}")
        self.aux_frames_per_wake = int(aux_frames_per_wake)
        if open_aux is None:
            open_aux = wrist_imu is not None or aux_callback is not None
        self.open_aux = bool(open_aux)
        self.connect_timeout_s = float(connect_timeout_s)
        self.command_timeout_s = float(command_timeout_s)
        self.first_data_timeout_s = float(first_data_timeout_s)
        self.stale_timeout_s = float(stale_timeout_s)
        self.close_timeout_s = float(close_timeout_s)
        self.max_backlog_s = float(max_backlog_s)
        self.clock_leak = float(clock_leak)
        self.clock = clock
        self.name = name
        self.n_channels = N_SLOTS
        self.info: TrignoInfo | None = None
        self._init_state()

    def _init_state(self) -> None:
        """A new driver's streaming state and statistics."""
        self._roll_estimator: Any = None
        self._layout: ImuLayout | None = None
        self._session: _Session | None = None
        self._blocks: deque[tuple[int, float, np.ndarray]] = deque()  # (first, t, emg)
        self._queued = 0
        self._anchor: float | None = None  # time of global sample index 0
        self._next_index = 0
        self.roll: float | None = None
        self.roll_t: float | None = None
        self.last_aux: list[float] | None = None  # latest raw AUX block of the IMU slot
        # statistics
        self.connects = 0
        self.samples = 0
        self.aux_samples = 0
        self.dropped = 0  # samples dropped from an unread backlog
        self._dropping = False

    # -- connection --------------------------------------------------------------------------

    async def connect(self) -> None:
        """Open the command and data connections, query the base and START."""
        if self._session is not None:
            await self.close()
        s = _Session()
        self._blocks.clear()
        self._queued = 0
        try:
            ch = TrignoCommandChannel(self.host, self.command_port, name=self.name,
                                      connect_timeout_s=self.connect_timeout_s,
                                      command_timeout_s=self.command_timeout_s,
                                      on_failure=s.fail)
            s.channel = ch
            banner = await ch.open()
            version = parse_banner(banner)
            if version is None:
                log.warning("%s: unexpected banner %r (continuing)", self.name, banner)
            # Data sockets before START (reference A.2, A.12.7).
            emg_port = await open_data_port(self.host, self.emg_port, self.connect_timeout_s,
                                            self.name, "EMG data", s.fail)
            s.ports.append(emg_port)
            aux_port = None
            if self.open_aux:
                aux_port = await open_data_port(self.host, self.aux_port,
                                                self.connect_timeout_s, self.name, "AUX data",
                                                s.fail)
                s.ports.append(aux_port)
            query = BaseQuery(self.name, self.roles, self.wrist_imu, self.port_set,
                              self.imu_layout, self.open_aux)
            master = await query.check_master(ch)
            for cmd in self.setup_commands:  # before the queries, so they see the result
                await ch.command(cmd)
            info = await query.query(ch, banner, version, master)
            self.info = info
            self._choose_roll(info)
            self._configure_ports(s, info, emg_port, aux_port)
            reply = await ch.command("START")
            if reply.strip().upper() != "OK":
                log.warning("%s: START replied %r", self.name, reply)
            s.started_at = self.clock()
            s.started = True
            self._watchdog(s, min(self.stale_timeout_s, self.first_data_timeout_s) / 4)
        except BaseException:
            await self._shutdown(s)
            raise
        self._session = s
        self.connects += 1
        log.info("%s: streaming from %s:%d (EMG %.3f Hz, %d paired sensor(s))", self.name,
                 self.host, self.emg_port, info.emg_rate_hz, len(info.sensors))

    def _configure_ports(self, s: _Session, info: TrignoInfo, emg_port: DataPort,
                         aux_port: DataPort | None) -> None:
        """Sample clocks, wake-up sizes and consumers of the data ports, for what the base
        reported."""
        s.emg_clock = SampleClock(info.emg_rate_hz, self.clock_leak)
        if info.emg_samples_per_frame:
            emg_port.wake_at_least(info.emg_samples_per_frame * N_SLOTS * 4)
        emg_port.configure(self._consumer(
            s, SampleAssembler(N_SLOTS, info.byteorder, np.float64), self._on_emg))
        if aux_port is not None:
            if info.aux_rate_hz:
                s.aux_clock = SampleClock(info.aux_rate_hz, self.clock_leak)
            if info.aux_samples_per_frame:
                aux_port.wake_at_least(self.aux_frames_per_wake
                                       * info.aux_samples_per_frame * N_SLOTS
                                       * self.aux_floats * 4)
            aux_port.configure(self._consumer(
                s, SampleAssembler(N_SLOTS * self.aux_floats, info.byteorder),
                self._on_aux))

    def _choose_roll(self, info: TrignoInfo) -> None:
        layout = info.imu
        if layout is None or layout.kind == "none" or self.roll_factory is None:
            if layout is not None and layout.kind != "none":
                log.warning("%s: no roll estimator configured: blocks carry no roll",
                            self.name)
            self._layout = None
            self._roll_estimator = None
            return
        if layout != self._layout or self._roll_estimator is None:
            # Kept across reconnections (continuity, neutral); a new layout gets a new one.
            self._roll_estimator = self.roll_factory(layout.kind)
        self._layout = layout
        log.info("%s: wrist roll from slot %d (%s)", self.name, self.wrist_imu, layout)

    async def close(self) -> None:
        """STOP and QUIT (best effort, bounded time), then drop the connections. Never
        raises."""
        s, self._session = self._session, None
        if s is None:
            return
        s.fail(DeviceDisconnected(self.name, "closed"))
        ch = s.channel
        if ch is not None and ch.failure is None:
            for cmd in (("STOP",) if s.started else ()) + ("QUIT",):
                try:
                    await ch.command(cmd, self.close_timeout_s, check=False)
                except (DeviceError, OSError):
                    break
        await self._shutdown(s)

    async def _shutdown(self, s: _Session) -> None:
        s.fail(DeviceDisconnected(self.name, "closed"))
        for port in s.ports:
            port.consume = None
            if port.transport is not None:
                port.transport.abort()
        if s.channel is not None:
            await s.channel.close()

    # -- data --------------------------------------------------------------------------------

    def _consumer(self, s: _Session, assembler: SampleAssembler,
                  handle: Callable[[_Session, np.ndarray, float], None]
                  ) -> Callable[[bytes], None]:
        def consume(data: bytes) -> None:
            if s.failure is not None:
                return
            samples = assembler.feed(data)
            if samples.shape[0]:
                handle(s, samples, self.clock())

        return consume

    def _on_emg(self, s: _Session, samples: np.ndarray, arrival: float) -> None:
        assert s.emg_clock is not None and self.info is not None
        n = samples.shape[0]
        rate = self.info.emg_rate_hz
        s.emg_count += n
        t_last = s.emg_clock.stamp(s.emg_count, arrival)
        if s.index_base is None:
            t_first = t_last - (n - 1) / rate
            if self._anchor is None:
                self._anchor = t_first
                base = 0
            else:  # continue the counter on the first connection's anchor: gaps show
                base = max(self._next_index, round((t_first - self._anchor) * rate))
            s.index_base = base
            s.emg_first = (arrival, s.emg_count)
        s.emg_last = (arrival, s.emg_count)
        first = s.index_base + s.emg_count - n
        self._next_index = first + n
        s.last_data = arrival
        self.samples += n
        self._blocks.append((first, t_last, samples))  # an EmgBlock is made in read()
        self._queued += n
        limit = max(self.max_backlog_s * rate, n)
        while self._queued > limit and len(self._blocks) > 1:
            old = self._blocks.popleft()[2].shape[0]
            self._queued -= old
            self.dropped += old
            if not self._dropping:  # once per episode, not once per frame
                self._dropping = True
                log.warning("%s: nobody reads the EMG: backlog over %.1f s, dropping the "
                            "oldest samples (a gap in first_index)", self.name,
                            self.max_backlog_s)
        s.wake()

    def _on_aux(self, s: _Session, samples: np.ndarray, arrival: float) -> None:
        n = samples.shape[0]
        s.aux_count += n
        if s.aux_first is None:
            s.aux_first = (arrival, s.aux_count)
        s.aux_last = (arrival, s.aux_count)
        self.aux_samples += n
        if s.aux_clock is None:
            return
        t_last = s.aux_clock.stamp(s.aux_count, arrival)
        period = 1.0 / s.aux_clock.rate_hz
        times = [t_last - (n - 1 - i) * period for i in range(n)]
        if self.aux_callback is not None:
            self.aux_callback(np.array(times), samples)
        if self.wrist_imu is None or self._layout is None:
            return
        o = (self.wrist_imu - 1) * self.aux_floats
        rows = samples[:, o:o + self.aux_floats].tolist()  # a few samples: plain Python
        self.last_aux = rows[-1]
        roll = self._update_roll(times, rows)
        if roll is not None and math.isfinite(roll):
            self.roll = roll
            self.roll_t = times[-1]

    def _update_roll(self, times: list[float], rows: list[list[float]]) -> float | None:
        """Feed the IMU rows to the estimator; returns the latest roll."""
        est, lay = self._roll_estimator, self._layout
        if est is None or lay is None:
            return None
        if lay.quaternion is not None:
            i = lay.quaternion
            q = [r[i:i + 4] for r in rows]
            if self.quaternion_order == "xyzw":
                q = [[x[3], x[0], x[1], x[2]] for x in q]
            return float(est.update(np.array(q))[-1])
        gyro = acc = None
        if lay.gyro is not None:
            i = lay.gyro
            gyro = [[v * _DEG for v in r[i:i + 3]] for r in rows]  # °/s → rad/s
        if lay.acc is not None:
            i = lay.acc
            acc = [[v * STANDARD_GRAVITY for v in r[i:i + 3]] for r in rows]  # g → m/s²
        return float(est.update(times, gyro, acc)[-1])

    def capture_neutral(self) -> tuple[float, ...]:
        """Make the wrist's current pose the zero of the roll; returns the value to configure
        (the quaternion w,x,y,z or the accelerometer direction). Raises if no IMU data."""
        lay, est, raw = self._layout, self._roll_estimator, self.last_aux
        if lay is None or est is None or raw is None:
            raise DeviceStale(self.name, "no wrist IMU data to take the neutral pose from")
        raw = np.asarray(raw, dtype=np.float64)
        if lay.quaternion is not None:
            q = raw[lay.quaternion:lay.quaternion + 4]
            if self.quaternion_order == "xyzw":
                q = q[[3, 0, 1, 2]]
            q = q / np.linalg.norm(q)
            est.set_neutral(q)
            return tuple(float(v) for v in q)
        if lay.acc is None:
            raise DeviceProtocolError(self.name, "the wrist IMU streams no accelerometer: the "
                              "neutral pose cannot be taken")
        a = raw[lay.acc:lay.acc + 3]
        est.set_neutral(a)
        return tuple(float(v) for v in a / np.linalg.norm(a))

    async def read(self) -> EmgBlock:
        """The whole samples that arrived since the last read (waits for at least one)."""
        s = self._session
        if s is None:
            raise DeviceDisconnected(self.name, "not connected")
        while True:
            if self._blocks:
                return self._take()
            if s.failure is not None:
                raise s.failure
            now = self.clock()
            deadline, what, limit = self._deadline(s)
            if now >= deadline:
                s.fail(DeviceStale(self.name, f"{what} {limit:g} s while started (stream "
                                   f"stalled)"))
                continue
            # A bare future, woken by data, a failure or the session's stale watchdog (no
            # timer per read: this runs 74 times a second).
            s.waiter = waiter = asyncio.get_running_loop().create_future()
            try:
                await waiter
            finally:
                s.waiter = None

    def _deadline(self, s: _Session) -> tuple[float, str, float]:
        if s.emg_count:
            return s.last_data + self.stale_timeout_s, "no EMG data for", self.stale_timeout_s
        return (s.started_at + self.first_data_timeout_s, "no EMG data within",
                self.first_data_timeout_s)

    def _watchdog(self, s: _Session, period: float) -> None:
        """Runs every ``period`` while the session lives: wakes a waiting read() once the
        stream is stale, so read() needs no timer of its own."""
        if s.failure is not None:
            return
        if self.clock() >= self._deadline(s)[0]:
            s.wake()  # read() re-checks and raises "stale"
        loop = asyncio.get_running_loop()
        s.watchdog = loop.call_later(period, self._watchdog, s, period)

    def _take(self) -> EmgBlock:
        self._dropping = False
        first, t_last, emg = self._blocks.popleft()
        expect = first + emg.shape[0]
        if self._blocks and self._blocks[0][0] == expect:  # a backlog: one contiguous block
            parts = [emg]
            while self._blocks and self._blocks[0][0] == expect:
                _, t_last, e = self._blocks.popleft()
                parts.append(e)
                expect += e.shape[0]
            emg = np.concatenate(parts)
        self._queued -= emg.shape[0]
        assert self.info is not None
        return EmgBlock(t=t_last, rate_hz=self.info.emg_rate_hz, emg=emg, first_index=first,
                        roll=self.roll, roll_t=self.roll_t if self.roll is not None else None)

    # -- measurement -------------------------------------------------------------------------

    def measured_rates(self) -> dict[str, float | None]:
        """Sample rates measured on the current connection (samples after the first chunk
        over the time since it), EMG and AUX."""
        s = self._session
        out: dict[str, float | None] = {"emg_rate_hz": None, "aux_rate_hz": None}
        if s is None:
            return out
        for key, a, b in (("emg_rate_hz", s.emg_first, s.emg_last),
                          ("aux_rate_hz", s.aux_first, s.aux_last)):
            if a is not None and b is not None and b[0] > a[0]:
                out[key] = (b[1] - a[1]) / (b[0] - a[0])
        return out

    def connection_samples(self) -> dict[str, int]:
        """EMG and AUX samples received on the current connection (0 when not connected)."""
        s = self._session
        return {"emg_samples": s.emg_count if s else 0,
                "aux_samples": s.aux_count if s else 0}


def _checked_roles(port_set: str, wrist_imu: int | None, slots: Mapping[int, str] | None,
                   imu_layout: str, quaternion_order: str) -> dict[int, str]:
    """Check TrignoEmg's settings; every slot that must hold a paired, active sensor (the
    configured ``slots`` and ``wrist_imu``) → its role."""
    if port_set not in ("im", "legacy"):
        raise ValueError(f"port_set must be 'im' or 'legacy', got {port_set!r}")
    if wrist_imu is not None and not 1 <= wrist_imu <= N_SLOTS:
        raise ValueError(f"wrist_imu must be a slot 1..{N_SLOTS}, got {wrist_imu!r}")
    roles: dict[int, str] = {}
    for slot, role in (slots or {}).items():
        if not 1 <= int(slot) <= N_SLOTS:
            raise ValueError(f"slot {slot} ({role}) must be within 1..{N_SLOTS}")
        roles[int(slot)] = str(role)
    if wrist_imu is not None:
        roles.setdefault(int(wrist_imu), "wrist IMU")
    if imu_layout not in ("auto", "quaternion", "imu", "acc", "gyro"):
        raise ValueError(f"imu_layout: unknown {imu_layout!r}")
    if quaternion_order not in ("wxyz", "xyzw"):
        raise ValueError(f"quaternion_order must be 'wxyz' or 'xyzw', got "
                         f"{quaternion_order!r}")
    return roles
