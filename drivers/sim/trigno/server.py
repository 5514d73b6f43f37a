"""A Trigno SDK server on loopback TCP, driven by the virtual person (``bento-lfd simulate emg``).

It speaks the wire protocol of the Trigno Control Utility's SDK server (reference Part A): a
command port that sends the banner and answers the SDK commands like a base station with the
configured sensors paired, and EMG and AUX data ports that stream float32 samples in 13.5 ms
frames while started. Any client written from the protocol description works with it.

Documented rules it enforces
----------------------------
=========================================================  ==================================
rule                                                       source
=========================================================  ==================================
banner ``Delsys Trigno System Digital Protocol Version     BCI2000 DelsysClient.cpp
x.y.z`` + CR LF CR LF on connect                           (checkServerProtocolVersion);
                                                           trignoclient Interface::connect
a command ends with CR LF, a packet with one more CR LF;   SDK User Guide §6.2 (quoted by a
a reply ends with CR LF CR LF                              Python client); BCI2000
                                                           SendCommandWithResponse
an unknown command → ``INVALID COMMAND``                   louisgevers mock.py; BCI2000 and
                                                           trignoclient test for "INVALID"
sensor numbers are 1-based (0 is invalid)                  trignoclient configuration.cpp
``SENSOR n PAIRED?`` → YES/NO                              every client
``SENSOR n ACTIVE?`` → YES/NO, asked of paired sensors;    trignoclient SensorConfiguration::
an inactive sensor answers later queries with garbage      get (comments)
the first connection is master; ``MASTER?`` → YES/NO;      trignoclient configuration.hpp
``MASTER`` → ``NEW MASTER`` makes the asking connection    (isMaster, setMaster: "for
master; master is what starts and stops the stream (what   starting/stopping data
a server does with a non-master START: a switch below)     streaming") and SystemControl::
                                                           start/stop; louisgevers
                                                           client.py (MASTER at connect)
``START``/``STOP`` → OK; ``QUIT`` → BYE                    aceglia sdk_client; BCI2000;
                                                           louisgevers mock
``UPSAMPLE ON|OFF`` sets, ``UPSAMPLING?`` → UPSAMPLING     BCI2000 setUpsampling/
ON|OFF; ``ENDIAN``/``ENDIANNESS?``                         getUpsampling, ENDIANNESS?
``FRAME INTERVAL?`` 0.0135; ``MAX SAMPLES EMG?`` 26/27     BCI2000 readFrame; trignoclient
(UPSAMPLE OFF/ON), ``AUX?`` 2: EMG 1925.926/2000 Hz, AUX   configuration.hpp (upsampling())
148.148 Hz
data: IEEE float32, little-endian, sample-major; EMG 16    SDK guide §6 ("All data values
per sample; AUX 9 per slot (144) on the IM set, 3 per      are IEEE floats"); pytrigno;
slot (48) on the legacy set                                trignoclient AUX_DATA_CHANNELS_
                                                           PER_SENSOR
unpaired or inactive slots stream 0.0                      axopy/pytrigno issue #5
``BASE FIRMWARE?``/``SERIAL?`` replies carry an extra LF   trignoclient BaseInformation::get
``SENSOR n PAIR`` → ``... INITIATED``, later an            louisgevers client.py pair_sensor;
unsolicited ``... COMPLETE``                               trignoclient pair()
EMG in volts at the skin; input range 11 or 22 mV          pytrigno README; Delsys MAN-039-1-1
                                                           (data-mode tables)
=========================================================  ==================================

Not documented (inferred): settings (UPSAMPLE, BACKWARDS COMPATIBILITY, ENDIAN, SETMODE) are
refused with ``CANNOT COMPLETE`` while streaming (clients configure before START: libemg,
pytrigno, BCI2000).

Where the documents are silent, a switch for each plausible behaviour
------------------------------------------------------------------------
* ``master_query``: "yes" (``MASTER?``/``MASTER`` answered) or "invalid" (an older Trigno
  Control Utility that knows neither answers ``INVALID COMMAND``, and lets anyone START).
* ``non_master_start``: what START from a connection that is not the master does: "ok"
  (streams anyway), "refuse" (``CANNOT COMPLETE``) or "ignore" (``OK``, but nothing streams).
* ``master_taken``: another client (or a stale connection of our own) holds master when we
  connect, until someone sends ``MASTER``.
* ``master_claim``: ``MASTER`` while another connection is master: "granted" (``NEW
  MASTER``, as louisgevers' client expects at every connect) or "refused" (``CANNOT
  COMPLETE``).
* ``active_query``: "yes" or "invalid" (``ACTIVE?`` unknown).
* ``paired_query``: "yes" or "invalid" (``PAIRED?`` unknown: only ``ACTIVE?`` tells).
* ``unpaired_active``: what ``ACTIVE?`` answers for an unpaired slot: "no", "garbage" or
  "invalid".
* ``inactive_replies``: what an inactive (paired, switched-off) sensor answers to TYPE?,
  MODE?, CHANNELCOUNT?, ...: "garbage" (trignoclient's report) or "cannot"
  (``CANNOT COMPLETE``). ``inactive`` lists such slots.

Content
-------
The EMG sample grid is anchored at ``start_t`` (a clock time, default the clock at
:meth:`TrignoSimulator.start`), which is the person's ``t = 0``: EMG sample ``i`` is at
person time ``i / rate`` (2000 Hz with UPSAMPLE ON, else 1925.926 Hz), AUX sample ``j`` at
``j / 148.148``. Slots listed as biceps/triceps carry the person's raw EMG (open loop, or
watching the robot elbow through ``elbow_error``), volts at the skin (µV at rest, tenths
of a mV in a strong contraction: ``drivers/sim/person.py``); other paired slots carry the
person's 3 µV baseline noise; unpaired and inactive slots are 0.0. The wrist-IMU slot's AUX
block follows the person's training arm: the forearm (sensor x axis) swings from 30° to 130°
from hanging straight down as the elbow curls (``curl().flexion``) and rolls about its own
axis by ``wrist_roll(t)``. The sensor's orientation is ``R = R_y(π/2 − elevation) ·
R_x(roll)`` (sensor → world, z up), so at roll 0 the sensor's z axis points up out of the
plane ⟂ forearm, and:

* ``imu_mode="im"`` (a Trigno IM, 9 floats): accelerometer ``Rᵀ·(0, 0, 1)`` g, gyroscope the
  body rate in °/s (with a small constant bias), magnetometer ``Rᵀ·(20, 0, −45)`` µT, plus
  small hashed noise;
* ``imu_mode="orientation"`` (an Avanti in mode 66): the quaternion of ``R`` (w, x, y, z) in
  slots 0–3, the rest 0.

With ``port_set="legacy"`` the AUX port carries 3 accelerometer floats per slot.

The person hears the calibration's cues: :meth:`TrignoSimulator.hear` passes a cue line to
:meth:`VirtualPerson.hear` at the current person time (``--follow-cues`` reads them from
stdin, e.g. ``bento-lfd calibrate emg --timed`` piped in), so a calibration against the
simulator records the person at rest and in maximal contractions.

Test mode: ``counter_slot`` makes that slot's EMG channel carry the EMG sample index and the
first float of its AUX block the AUX sample index (exact in float32 up to 2²⁴, 2.3 h at
2 kHz), so a client can prove that no sample was lost or shifted.

Timing and faults
-----------------
Frames are written on absolute deadlines ``start_t + (k + 1)·frame / time_scale`` (a late
loop catches up by sending the overdue frames; nothing drifts or is skipped).
``time_scale > 1`` streams faster than real time and reports ``FRAME INTERVAL``, sample rates
and gyroscope rates scaled to match, so a client's timing and integration stay consistent.
With ``split_writes`` every frame is written in random pieces, and sometimes a random tail is
held back until the next frame, so clients see partial samples. Injection:
:meth:`TrignoSimulator.disconnect` (close every connection in the middle of a frame),
:meth:`TrignoSimulator.stall` (silence while started).
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import logging
import math
import re
import signal
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from drivers.sim.person import VirtualPerson, hashed_normal, hashed_uniform
from drivers.trigno.driver import (
    AUX_FLOATS_IM,
    AUX_FLOATS_LEGACY,
    BANNER_PREFIX,
    N_SLOTS,
    ORIENTATION_MODES,
    PacketDecoder,
    encode_reply,
)

__all__ = ["SimSensor", "TrignoSimulator", "forearm_imu", "main"]

log = logging.getLogger(__name__)

FRAME_S = 0.0135
ELEVATION_EXTENDED = math.radians(30.0)  # forearm angle from hanging down, elbow extended
ELEVATION_FLEXED = math.radians(130.0)
EARTH_FIELD_UT = np.array([20.0, 0.0, -45.0])  # world frame (x north, z up) [µT]
IDLE_NOISE_V = 3e-6  # EMG of a paired sensor on no working muscle: the person's baseline [V]
GARBAGE = "\xbf\x03?"  # what an inactive sensor or a confused server says (latin-1)
_CHOICES = {"master_query": ("yes", "invalid"), "non_master_start": ("ok", "refuse", "ignore"),
            "master_claim": ("granted", "refused"),
            "active_query": ("yes", "invalid"), "paired_query": ("yes", "invalid"),
            "unpaired_active": ("no", "garbage", "invalid"),
            "inactive_replies": ("garbage", "cannot")}

# Hash streams of the simulator's own noise (the person's are below 0x5EED0000).
_S_IDLE = 0x7A160000
_S_IMU = 0x7A170000


# ---------------------------------------------------------------------------------------------
# kinematics of the training forearm


def forearm_imu(person: VirtualPerson, t: np.ndarray) -> dict[str, np.ndarray]:
    """The wrist IMU's ideal signals at person times ``t`` (n,): rotation ``R`` (n, 3, 3)
    sensor → world, ``quat`` (n, 4) w,x,y,z, ``acc`` (n, 3) g, ``gyro`` (n, 3) rad/s,
    ``mag`` (n, 3) µT, and the person's ``roll`` (n,) and ``elevation`` (n,) [rad]."""
    t = np.asarray(t, dtype=np.float64)
    roll = np.asarray(person.wrist_roll(t))
    h = 1e-4
    roll_rate = (np.asarray(person.wrist_roll(t + h)) - np.asarray(person.wrist_roll(t - h))) \
        / (2 * h)
    curl = person.curl(t)
    span = ELEVATION_FLEXED - ELEVATION_EXTENDED
    elevation = ELEVATION_EXTENDED + span * curl.flexion
    pitch = 0.5 * math.pi - elevation  # rotation about world y
    pitch_rate = -span * curl.flexion_rate
    cp, sp = np.cos(pitch), np.sin(pitch)
    cr, sr = np.cos(roll), np.sin(roll)
    n = t.size
    ry = np.zeros((n, 3, 3))
    ry[:, 0, 0], ry[:, 0, 2], ry[:, 1, 1], ry[:, 2, 0], ry[:, 2, 2] = cp, sp, 1.0, -sp, cp
    rx = np.zeros((n, 3, 3))
    rx[:, 0, 0], rx[:, 1, 1], rx[:, 1, 2], rx[:, 2, 1], rx[:, 2, 2] = 1.0, cr, -sr, sr, cr
    rot = ry @ rx
    rt = np.transpose(rot, (0, 2, 1))
    acc = rt @ np.array([0.0, 0.0, 1.0])
    mag = rt @ EARTH_FIELD_UT
    # body rate of R_y(p) R_x(r): ṙ e_x + ṗ R_x(r)ᵀ e_y
    gyro = np.stack([roll_rate, pitch_rate * cr, -pitch_rate * sr], axis=-1)
    hp, hr = 0.5 * pitch, 0.5 * roll
    quat = np.stack([np.cos(hp) * np.cos(hr), np.cos(hp) * np.sin(hr),
                     np.sin(hp) * np.cos(hr), -np.sin(hp) * np.sin(hr)], axis=-1)
    return {"R": rot, "quat": quat, "acc": acc, "gyro": gyro, "mag": mag, "roll": roll,
            "elevation": elevation}


# ---------------------------------------------------------------------------------------------
# sensors


@dataclass
class SimSensor:
    """A paired sensor: ``role`` "biceps", "triceps", "imu", "counter" or "idle"."""

    slot: int
    role: str
    type: str
    mode: int
    aux_units: tuple[str, ...]
    active: bool = True  # False: paired but switched off / out of range (streams zeros)

    @property
    def channel_count(self) -> int:
        return 1 + len(self.aux_units)


_IM_UNITS = ("g", "g", "g", "\xb0/s", "\xb0/s", "\xb0/s", "uT", "uT", "uT")
_Q_UNITS = ("Q", "Q", "Q", "Q")


def _imu_sensor(slot: int, imu_mode: str) -> SimSensor:
    if imu_mode == "orientation":
        return SimSensor(slot, "imu", "O", 66, _Q_UNITS)
    return SimSensor(slot, "imu", "A", 0, _IM_UNITS)


class _Conn:
    """One client connection (command or data) and its held-back bytes."""

    def __init__(self, kind: str, writer: asyncio.StreamWriter) -> None:
        self.kind = kind
        self.writer = writer
        self.holdback = b""
        self.started_stream = False

    def abort(self) -> None:
        with contextlib.suppress(Exception):
            self.writer.transport.abort()


class TrignoSimulator:
    """The simulated base station (see the module docstring). ``await start()`` returns the
    ports; ``await stop()`` closes everything."""

    def __init__(self, person: VirtualPerson | None = None, *, seed: int = 0,
                 host: str = "127.0.0.1", command_port: int = 0, emg_port: int = 0,
                 aux_port: int = 0, port_set: str = "im",
                 biceps: Sequence[int] = (1, 2), triceps: Sequence[int] = (3, 4),
                 wrist_imu: int | None = 5, imu_mode: str = "im",
                 counter_slot: int | None = None, extra_paired: Sequence[int] = (),
                 upsample: bool = True, aux_samples_per_frame: int = 2,
                 split_writes: bool = True, holdback_p: float = 0.3,
                 start_delay_s: float = 0.0, time_scale: float = 1.0,
                 start_t: float | None = None, pairing_delay_s: float = 0.2,
                 elbow_error: Callable[[float], float | None] | None = None,
                 imu_noise: bool = True, write_limit: int = 8 << 20,
                 clock: Callable[[], float] = time.monotonic, version: str = "3.6.0",
                 inactive: Sequence[int] = (), master_query: str = "yes",
                 non_master_start: str = "ok", master_taken: bool = False,
                 master_claim: str = "granted",
                 active_query: str = "yes", paired_query: str = "yes",
                 unpaired_active: str = "no", inactive_replies: str = "garbage") -> None:
        switches = {"master_query": master_query, "non_master_start": non_master_start,
                    "master_claim": master_claim,
                    "active_query": active_query, "paired_query": paired_query,
                    "unpaired_active": unpaired_active, "inactive_replies": inactive_replies}
        for key, value in switches.items():
            if value not in _CHOICES[key]:
                raise ValueError(f"{key} must be one of {_CHOICES[key]}, got {value!r}")
        self.master_query = master_query
        self.non_master_start = non_master_start
        self.master_claim = master_claim
        self.active_query = active_query
        self.paired_query = paired_query
        self.unpaired_active = unpaired_active
        self.inactive_replies = inactive_replies
        if port_set not in ("im", "legacy"):
            raise ValueError(f"port_set must be 'im' or 'legacy', got {port_set!r}")
        if imu_mode not in ("im", "orientation"):
            raise ValueError(f"imu_mode must be 'im' or 'orientation', got {imu_mode!r}")
        if not (math.isfinite(time_scale) and time_scale > 0):
            raise ValueError(f"time_scale must be > 0, got {time_scale!r}")
        self.person = person if person is not None else VirtualPerson(seed)
        self.seed = self.person.seed
        self.host = host
        self._ports_req = (int(command_port), int(emg_port), int(aux_port))
        self.port_set = port_set
        self.aux_floats = AUX_FLOATS_IM if port_set == "im" else AUX_FLOATS_LEGACY
        self.time_scale = float(time_scale)
        self.split_writes = bool(split_writes)
        self.holdback_p = float(holdback_p)
        self.start_delay_s = float(start_delay_s)
        self.pairing_delay_s = float(pairing_delay_s)
        self.elbow_error = elbow_error
        self.imu_noise = bool(imu_noise)
        self.write_limit = int(write_limit)
        self.clock = clock
        self.version = version
        self.start_t = None if start_t is None else float(start_t)
        self.sensors: dict[int, SimSensor] = {}
        roles = [(s, "biceps") for s in biceps] + [(s, "triceps") for s in triceps]
        for slot, role in roles:
            self._add(SimSensor(int(slot), role, "O", 40, ()))
        if wrist_imu is not None:
            self._add(_imu_sensor(int(wrist_imu), imu_mode))
        if counter_slot is not None:
            self._add(SimSensor(int(counter_slot), "counter", "O", 0, ("g", "g", "g")))
        for slot in extra_paired:
            self._add(SimSensor(int(slot), "idle", "O", 40, ()))
        for slot in inactive:
            if int(slot) not in self.sensors:
                raise ValueError(f"inactive slot {slot}: not a paired sensor")
            self.sensors[int(slot)].active = False
        self.counter_slot = counter_slot
        self.wrist_imu = wrist_imu
        self.upsample = bool(upsample)
        self.aux_spf = int(aux_samples_per_frame)
        self.backwards_compatibility = True
        self.byteorder = "<"
        self.frame_s = FRAME_S
        rng_seed = [int(hashed_uniform(self.seed, _S_IMU + 99, 0) * 2**32)]
        self._rng = np.random.default_rng(rng_seed)
        bias = hashed_uniform(self.seed, _S_IMU + 50, np.arange(3))
        self._gyro_bias_dps = (bias - 0.5) * 1.0  # ±0.5 °/s
        # state
        self.ports: dict[str, int] = {}
        self._servers: list[asyncio.Server] = []
        self._conns: set[_Conn] = set()
        self._data: dict[str, set[_Conn]] = {"emg": set(), "aux": set()}
        # The master connection; a stale or foreign one (master_taken) is an object no
        # client is.
        self._master: object | None = object() if master_taken else None
        self._starter: _Conn | None = None
        self._streaming = False
        self._wake = asyncio.Event()
        self._task: asyncio.Task[None] | None = None
        self._aux_tasks: set[asyncio.Task[None]] = set()
        self._handlers: set[asyncio.Task[Any]] = set()
        self._next_frame: int | None = None
        self._stall: tuple[float, float, bool] = (math.inf, -math.inf, True)
        self._disconnect: asyncio.Future[None] | None = None
        self._cache: dict[str, tuple[Any, int, np.ndarray]] = {}
        self.frames_sent = 0
        self.first_frames: list[int] = []  # the first frame of every START
        self.commands: list[str] = []  # every command received, in order

    def _add(self, sensor: SimSensor) -> None:
        if not 1 <= sensor.slot <= N_SLOTS:
            raise ValueError(f"slot {sensor.slot}: must be within 1..{N_SLOTS}")
        if sensor.slot in self.sensors:
            raise ValueError(f"slot {sensor.slot} is given two roles "
                             f"({self.sensors[sensor.slot].role}, {sensor.role})")
        self.sensors[sensor.slot] = sensor

    # -- rates -------------------------------------------------------------------------------

    @property
    def emg_spf(self) -> int:
        return 27 if self.upsample else 26

    @property
    def emg_rate_hz(self) -> float:
        """EMG samples per second of person time (2000 or 1925.926)."""
        return self.emg_spf / self.frame_s

    @property
    def aux_rate_hz(self) -> float:
        return self.aux_spf / self.frame_s

    @property
    def frame_wall_s(self) -> float:
        return self.frame_s / self.time_scale

    # -- content (pure in the frame number) ---------------------------------------------------

    def _cached(self, which: str, k: int, make: Callable[[int, int], np.ndarray],
                spf: int) -> np.ndarray:
        # The person model costs ~0.1 ms per call whatever its size, so frames are computed
        # BATCH at a time (identical values: it is a pure function of time). With a person
        # watching the robot (elbow_error) each frame is computed when it is sent.
        batch = 1 if self.elbow_error is not None else self.BATCH
        key = (which, self.upsample, self.aux_spf, self.port_set)
        c = self._cache.get(which)
        if c is None or c[0] != key or not c[1] <= k < c[1] + batch:
            c = (key, k, make(k, batch))
            self._cache[which] = c
        i = (k - c[1]) * spf
        return c[2][i:i + spf]

    BATCH = 16

    def emg_samples(self, k: int) -> np.ndarray:
        """EMG frame ``k``: (samples per frame, 16) float32 volts."""
        return self._cached("emg", k, self._emg_frames, self.emg_spf)

    def aux_samples(self, k: int) -> np.ndarray:
        """AUX frame ``k``: (samples per frame, 16 × floats per slot) float32."""
        return self._cached("aux", k, self._aux_frames, self.aux_spf)

    def _emg_frames(self, k: int, count: int) -> np.ndarray:
        n = self.emg_spf * count
        idx = np.arange(k * self.emg_spf, k * self.emg_spf + n)
        pt = idx / self.emg_rate_hz
        out = np.zeros((n, N_SLOTS))
        muscles = [(s.slot, s.role) for s in self.sensors.values()
                   if s.role in ("biceps", "triceps") and s.active]
        if muscles:
            err = self.elbow_error(float(pt[-1])) if self.elbow_error is not None else None
            out[:, [s - 1 for s, _ in muscles]] = self.person.raw_emg(pt, muscles, err)
        for s in self.sensors.values():
            if not s.active:
                continue
            if s.role in ("imu", "idle"):
                out[:, s.slot - 1] = IDLE_NOISE_V * hashed_normal(
                    self.seed, _S_IDLE + s.slot, idx)
            elif s.role == "counter":
                out[:, s.slot - 1] = idx
        return out.astype(np.float32)

    def _aux_frames(self, k: int, count: int) -> np.ndarray:
        n = self.aux_spf * count
        idx = np.arange(k * self.aux_spf, k * self.aux_spf + n)
        out = np.zeros((n, N_SLOTS * self.aux_floats))
        imu = self.sensors.get(self.wrist_imu) if self.wrist_imu is not None else None
        if imu is not None and imu.active:
            sig = forearm_imu(self.person, idx / self.aux_rate_hz)
            o = (imu.slot - 1) * self.aux_floats
            if self.port_set == "legacy":
                out[:, o:o + 3] = sig["acc"] + self._noise(idx, 0, 0.003)
            elif imu.aux_units == _Q_UNITS:
                out[:, o:o + 4] = sig["quat"]
            else:
                out[:, o:o + 3] = sig["acc"] + self._noise(idx, 0, 0.003)
                # rates are per wall second: a faster-than-real-time stream turns faster
                out[:, o + 3:o + 6] = (np.degrees(sig["gyro"]) * self.time_scale
                                       + self._gyro_bias_dps + self._noise(idx, 3, 0.2))
                out[:, o + 6:o + 9] = sig["mag"] + self._noise(idx, 6, 0.3)
        if self.counter_slot is not None:
            out[:, (self.counter_slot - 1) * self.aux_floats] = idx
        return out.astype(np.float32)

    def _noise(self, idx: np.ndarray, stream: int, sigma: float) -> np.ndarray:
        if not self.imu_noise:
            return np.zeros((idx.size, 3))
        key = idx[:, None] * 3 + np.arange(3)[None, :]
        return sigma * hashed_normal(self.seed, _S_IMU + stream, key)

    def frame_bytes(self, k: int) -> tuple[bytes, bytes]:
        dt = np.dtype(self.byteorder + "f4")
        return (self.emg_samples(k).astype(dt).tobytes(),
                self.aux_samples(k).astype(dt).tobytes())

    # -- lifecycle ---------------------------------------------------------------------------

    async def start(self) -> dict[str, int]:
        """Listen on the three ports; returns ``{"command", "emg", "aux"}`` port numbers."""
        if self._servers:
            return dict(self.ports)
        if self.start_t is None:
            self.start_t = self.clock()
        handlers = (("command", self._serve_command), ("emg", self._serve_data("emg")),
                    ("aux", self._serve_data("aux")))
        try:
            for (name, handler), port in zip(handlers, self._ports_req, strict=True):
                srv = await asyncio.start_server(handler, self.host, port)
                self._servers.append(srv)
                self.ports[name] = srv.sockets[0].getsockname()[1]
        except BaseException:
            await self.stop()
            raise
        self._task = asyncio.create_task(self._stream_loop(), name="trigno-sim-stream")
        log.info("Trigno simulator on %s: %s", self.host, self.ports)
        return dict(self.ports)

    async def stop(self) -> None:
        """Stop streaming, close every connection and the listening sockets."""
        self._streaming = False
        for srv in self._servers:
            srv.close()
        for c in list(self._conns):
            c.abort()
        self._conns.clear()
        for tasks in (list(self._aux_tasks), [self._task] if self._task else []):
            for t in tasks:
                t.cancel()
                with contextlib.suppress(asyncio.CancelledError, Exception):
                    await t
        self._task = None
        if self._handlers:  # they see the aborts and finish; do not leave them to the loop
            await asyncio.wait(list(self._handlers), timeout=1.0)
        for srv in self._servers:
            with contextlib.suppress(Exception):
                await asyncio.wait_for(srv.wait_closed(), 1.0)
        self._servers.clear()

    async def __aenter__(self) -> TrignoSimulator:
        await self.start()
        return self

    async def __aexit__(self, *exc: object) -> None:
        await self.stop()

    @property
    def streaming(self) -> bool:
        return self._streaming

    # -- the person --------------------------------------------------------------------------

    def person_time(self) -> float:
        """The person's time now (0 before :meth:`start`)."""
        if self.start_t is None:
            return 0.0
        return (self.clock() - self.start_t) * self.time_scale

    def hear(self, text: str) -> str | None:
        """The person hears a cue line now (``[cue rest|biceps|triceps|relax] ...``); returns
        the task it asks for, or None if the text holds no cue."""
        task = self.person.hear(text, self.person_time())
        if task is not None:
            self._cache.clear()  # frames computed ahead no longer hold
        return task

    # -- injection ---------------------------------------------------------------------------

    async def disconnect(self, mid_frame: bool = True) -> None:
        """Vanish: at the next frame (when streaming and ``mid_frame``), write part of it to
        every data connection and abort every connection. The ports keep listening."""
        if self._streaming and mid_frame and any(self._data.values()):
            fut = asyncio.get_running_loop().create_future()
            self._disconnect = fut
            self._wake.set()
            await fut
        else:
            self._abort_all()

    def _abort_all(self) -> None:
        self._streaming = False
        for c in list(self._conns):
            c.abort()
        self._conns.clear()
        for s in self._data.values():
            s.clear()
        self._master = self._starter = None

    def stall(self, seconds: float, *, drop: bool = True) -> None:
        """No frames for ``seconds`` of wall time while started; with ``drop`` they are lost
        (the stream resumes on the grid), otherwise they arrive in a burst afterwards."""
        now = self.clock()
        self._stall = (now, now + float(seconds), bool(drop))

    # -- command port ------------------------------------------------------------------------

    async def _serve_command(self, reader: asyncio.StreamReader,
                             writer: asyncio.StreamWriter) -> None:
        self._track()
        conn = _Conn("command", writer)
        self._conns.add(conn)
        if self._master is None:
            self._master = conn
        decoder = PacketDecoder()
        quit_ = False
        try:
            writer.write(encode_reply(f"{BANNER_PREFIX} {self.version}"))
            while not quit_:
                data = await reader.read(4096)
                if not data:
                    break
                for packet in decoder.feed(data):
                    for cmd in packet:
                        self.commands.append(cmd)
                        writer.write(encode_reply(self._reply(cmd, conn)))
                        if cmd == "QUIT":
                            quit_ = True
                            break
                    if quit_:
                        break
                await writer.drain()
        except (ConnectionError, OSError, ValueError):
            pass
        finally:
            self._conns.discard(conn)
            if self._master is conn:
                self._master = None
            if self._starter is conn:  # the controlling client left: stop streaming
                self._set_streaming(False)
            if quit_:
                writer.close()  # graceful: BYE is still delivered
            else:
                conn.abort()

    def _reply(self, cmd: str, conn: _Conn) -> str:
        m = re.fullmatch(r"SENSOR (\d+) (.+)", cmd)
        if m:
            return self._sensor_reply(int(m.group(1)), m.group(2), conn)
        onoff = re.fullmatch(r"(BACKWARDS COMPATIBILITY|UPSAMPLE|TRIGGER START|TRIGGER STOP)"
                             r" (ON|OFF)", cmd)
        if onoff:
            what, on = onoff.group(1), onoff.group(2) == "ON"
            if what in ("UPSAMPLE", "BACKWARDS COMPATIBILITY") and self._streaming:
                return "CANNOT COMPLETE"
            if what == "UPSAMPLE":
                self.upsample = on
            elif what == "BACKWARDS COMPATIBILITY":
                self.backwards_compatibility = on
            return "OK"
        if cmd in ("ENDIAN LITTLE", "ENDIAN BIG"):
            if self._streaming:
                return "CANNOT COMPLETE"
            self.byteorder = "<" if cmd.endswith("LITTLE") else ">"
            return "OK"
        if cmd in ("MASTER", "MASTER?"):
            if self.master_query == "invalid":
                return "INVALID COMMAND"
            if cmd == "MASTER":
                if (self.master_claim == "refused" and self._master is not None
                        and self._master is not conn):
                    return "CANNOT COMPLETE"
                self._master = conn
                return "NEW MASTER"
            return "YES" if self._master is conn else "NO"
        if (cmd in ("START", "STOP") and self.master_query == "yes"
                and self._master is not conn and self.non_master_start != "ok"):
            return "CANNOT COMPLETE" if self.non_master_start == "refuse" else "OK"
        fixed = {
            "VERSION?": self.version,
            "BACKWARDS COMPATIBILITY?": "YES" if self.backwards_compatibility else "NO",
            "UPSAMPLING?": "UPSAMPLING ON" if self.upsample else "UPSAMPLING OFF",
            "ENDIANNESS?": "LITTLE" if self.byteorder == "<" else "BIG",
            "FRAME INTERVAL?": _num(self.frame_wall_s),
            "MAX SAMPLES EMG?": str(self.emg_spf),
            "MAX SAMPLES AUX?": str(self.aux_spf),
            "BASE FIRMWARE?": "Firmware: SIM-1.0\n",  # real bases add a stray LF here
            "BASE SERIAL?": "BID: SIM-0001\n",
            "TRIGGER?": "START OFF STOP OFF",
        }
        if cmd in fixed:
            return fixed[cmd]
        if cmd == "START":
            self._starter = conn
            self._set_streaming(True)
            return "OK"
        if cmd == "STOP":
            self._set_streaming(False)
            return "OK"
        if cmd == "QUIT":
            return "BYE"
        return "INVALID COMMAND"

    def _sensor_reply(self, slot: int, rest: str, conn: _Conn) -> str:
        if not 1 <= slot <= N_SLOTS:
            return "INVALID COMMAND"
        s = self.sensors.get(slot)
        if rest == "PAIRED?":
            if self.paired_query == "invalid":
                return "INVALID COMMAND"
            return "YES" if s is not None else "NO"
        if rest == "ACTIVE?":
            if self.active_query == "invalid":
                return "INVALID COMMAND"
            if s is None:
                return {"no": "NO", "garbage": GARBAGE,
                        "invalid": "INVALID COMMAND"}[self.unpaired_active]
            return "YES" if s.active else "NO"
        if rest == "PAIR":
            task = asyncio.create_task(self._complete_pairing(slot, conn))
            self._aux_tasks.add(task)
            task.add_done_callback(self._aux_tasks.discard)
            return f"SENSOR {slot} PAIRING INITIATED"
        if s is None:
            return "CANNOT COMPLETE"
        if not s.active:  # trignoclient: an inactive sensor answers with garbage
            return GARBAGE if self.inactive_replies == "garbage" else "CANNOT COMPLETE"
        m = re.fullmatch(r"SETMODE (\d+)", rest)
        if m:
            if self._streaming:
                return "CANNOT COMPLETE"
            mode = int(m.group(1))
            if s.role == "imu":
                self.sensors[slot] = _imu_sensor(
                    slot, "orientation" if mode in ORIENTATION_MODES else "im")
            self.sensors[slot].mode = mode
            return f"SENSOR {slot} SET TO MODE {mode}"
        simple = {
            "TYPE?": s.type, "MODE?": str(s.mode), "SERIAL?": f"SP-W02C-{1000 + slot}",
            "FIRMWARE?": "3.6.0", "CHANNELCOUNT?": str(s.channel_count),
            "EMGCHANNELCOUNT?": "1", "AUXCHANNELCOUNT?": str(len(s.aux_units)),
            "STARTINDEX?": str(slot), "RANGE?": "LOW", "BANDWIDTH?": "NARROW",
        }
        if rest in simple:
            return simple[rest]
        m = re.fullmatch(r"CHANNEL (\d+) (RATE|SAMPLES|UNITS|GAIN)\?", rest)
        if m:
            ch, what = int(m.group(1)), m.group(2)
            if not 1 <= ch <= s.channel_count:
                return "INVALID COMMAND"
            if ch == 1:
                return {"RATE": _num(self.emg_rate_hz * self.time_scale),
                        "SAMPLES": str(self.emg_spf), "UNITS": "V", "GAIN": "300"}[what]
            return {"RATE": _num(self.aux_rate_hz * self.time_scale),
                    "SAMPLES": str(self.aux_spf), "UNITS": s.aux_units[ch - 2],
                    "GAIN": "1"}[what]
        return "INVALID COMMAND"

    async def _complete_pairing(self, slot: int, conn: _Conn) -> None:
        await asyncio.sleep(self.pairing_delay_s)
        if slot not in self.sensors:
            self.sensors[slot] = SimSensor(slot, "idle", "O", 40, ())
        if conn in self._conns:
            conn.writer.write(encode_reply(f"SENSOR {slot} PAIRING COMPLETE"))

    # -- data ports --------------------------------------------------------------------------

    def _serve_data(self, port: str) -> Callable[[asyncio.StreamReader, asyncio.StreamWriter],
                                                 Any]:
        async def serve(reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
            self._track()
            conn = _Conn(port, writer)
            self._conns.add(conn)
            self._data[port].add(conn)
            try:
                while await reader.read(4096):
                    pass  # clients send nothing; reading notices the close
            except (ConnectionError, OSError):
                pass
            finally:
                self._data[port].discard(conn)
                self._conns.discard(conn)
                conn.abort()

        return serve

    def _track(self) -> None:
        task = asyncio.current_task()
        if task is not None:
            self._handlers.add(task)
            task.add_done_callback(self._handlers.discard)

    def _set_streaming(self, on: bool) -> None:
        if on and not self._streaming:
            assert self.start_t is not None
            begin = self.clock() + self.start_delay_s / self.time_scale
            self._next_frame = max(0, math.ceil((begin - self.start_t) / self.frame_wall_s))
            self.first_frames.append(self._next_frame)
            self._streaming = True
            self._wake.set()
        elif not on and self._streaming:
            self._streaming = False
            for conns in self._data.values():
                for c in conns:  # nothing stays half-sent after STOP
                    if c.holdback:
                        c.writer.write(c.holdback)
                        c.holdback = b""

    def _due(self, k: int) -> float:
        assert self.start_t is not None
        return self.start_t + (k + 1) * self.frame_wall_s

    async def _stream_loop(self) -> None:
        while True:
            if not self._streaming:
                if self._disconnect is not None:
                    self._finish_disconnect(None)
                self._wake.clear()
                await self._wake.wait()
                continue
            k = self._next_frame
            assert k is not None
            due = self._due(k)
            now = self.clock()
            if now < due and self._disconnect is None:
                self._wake.clear()
                with contextlib.suppress(TimeoutError):
                    await asyncio.wait_for(self._wake.wait(), due - now)
                continue  # re-check: a sleep may wake early, or we were woken
            a, b, drop = self._stall
            if a <= due < b:
                if drop:
                    self._next_frame = k + 1
                    continue
                self._wake.clear()
                with contextlib.suppress(TimeoutError):
                    await asyncio.wait_for(self._wake.wait(), max(b - now, 0.0))
                if self.clock() < b:
                    continue
            emg, aux = self.frame_bytes(k)
            if self._disconnect is not None:
                self._finish_disconnect((emg, aux))
                continue
            self._next_frame = k + 1
            for port, data in (("emg", emg), ("aux", aux)):
                for c in list(self._data[port]):
                    await self._send(c, data)
            self.frames_sent += 1

    def _finish_disconnect(self, frame: tuple[bytes, bytes] | None) -> None:
        if frame is not None:
            for port, data in zip(("emg", "aux"), frame, strict=True):
                for c in self._data[port]:
                    c.writer.write(c.holdback + data[:len(data) // 2 + 1])  # mid-sample
        self._abort_all()
        fut, self._disconnect = self._disconnect, None
        if fut is not None and not fut.done():
            fut.set_result(None)

    async def _send(self, c: _Conn, data: bytes) -> None:
        if c.writer.transport.get_write_buffer_size() > self.write_limit:
            log.warning("Trigno simulator: a %s client is not reading: dropped", c.kind)
            self._data[c.kind].discard(c)
            c.abort()
            return
        buf = c.holdback + data
        c.holdback = b""
        if not self.split_writes:
            c.writer.write(buf)
            return
        if len(buf) > 1 and self._rng.random() < self.holdback_p:
            keep = int(self._rng.integers(1, len(buf)))
            buf, c.holdback = buf[:keep], buf[keep:]
        cuts = np.sort(self._rng.integers(1, max(len(buf), 2), size=int(self._rng.integers(0,
                                                                                      4))))
        start = 0
        for cut in [*cuts.tolist(), len(buf)]:
            if cut > start:
                c.writer.write(buf[start:cut])
                start = cut
                await asyncio.sleep(0)  # let the client read this piece on its own


def _num(x: float) -> str:
    return f"{x:.15g}"


# ---------------------------------------------------------------------------------------------
# command line (`bento-lfd simulate emg`)


def _slots(text: str) -> list[int]:
    try:
        return [int(v) for v in text.split(",") if v.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected slot numbers like 1,2, got {text!r}") \
            from None


def _parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="bento-lfd simulate emg",
                                 description="Serve a simulated Delsys Trigno base station "
                                             "(SDK TCP protocol) driven by the virtual person.")
    ap.add_argument("--host", default="127.0.0.1")
    ap.add_argument("--command-port", type=int, default=0, help="0: ephemeral")
    ap.add_argument("--emg-port", type=int, default=0, help="0: ephemeral")
    ap.add_argument("--aux-port", type=int, default=0, help="0: ephemeral")
    ap.add_argument("--port-set", choices=("im", "legacy"), default="im",
                    help="AUX layout: im = 9 floats per slot, legacy = 3 (accelerometer)")
    ap.add_argument("--seed", type=int, default=0, help="virtual person seed")
    ap.add_argument("--biceps", type=_slots, default=[1, 2])
    ap.add_argument("--triceps", type=_slots, default=[3, 4])
    ap.add_argument("--wrist-imu", type=int, default=5, help="0: none")
    ap.add_argument("--imu-mode", choices=("im", "orientation"), default="im")
    ap.add_argument("--counter-slot", type=int, default=None,
                    help="test mode: this slot carries the sample index")
    ap.add_argument("--no-upsample", action="store_true", help="1925.926 Hz instead of 2000")
    ap.add_argument("--no-split", action="store_true", help="write whole frames")
    ap.add_argument("--time-scale", type=float, default=1.0)
    ap.add_argument("--start-delay", type=float, default=0.0,
                    help="seconds from START to the first frame")
    ap.add_argument("--follow-cues", action="store_true",
                    help="the person follows the cue lines read from stdin (pipe in "
                    "`bento-lfd calibrate emg --timed`)")
    ap.add_argument("--inactive", type=_slots, default=[],
                    help="paired sensors that are switched off (ACTIVE? NO, zeros)")
    ap.add_argument("--master-taken", action="store_true",
                    help="another client holds master until someone sends MASTER")
    for key, values in _CHOICES.items():
        ap.add_argument("--" + key.replace("_", "-"), choices=values,
                        default=values[0], help="undocumented behaviour to model")
    return ap


def _follow_cues(sim: TrignoSimulator, loop: asyncio.AbstractEventLoop) -> None:
    """Read cue lines from stdin in a thread (a blocking read must not hold up the loop)."""
    import threading

    def read() -> None:
        for line in sys.stdin:
            loop.call_soon_threadsafe(sim.hear, line)

    threading.Thread(target=read, name="trigno-sim-cues", daemon=True).start()


def main(argv: Sequence[str] | None = None) -> int:
    """Serve until SIGINT/SIGTERM; prints the ports first (one line, flushed)."""
    args = _parser().parse_args(argv)
    try:
        sim = TrignoSimulator(
            seed=args.seed, host=args.host, command_port=args.command_port,
            emg_port=args.emg_port, aux_port=args.aux_port, port_set=args.port_set,
            biceps=args.biceps, triceps=args.triceps,
            wrist_imu=args.wrist_imu or None, imu_mode=args.imu_mode,
            counter_slot=args.counter_slot, upsample=not args.no_upsample,
            split_writes=not args.no_split, time_scale=args.time_scale,
            start_delay_s=args.start_delay, inactive=args.inactive,
            master_taken=args.master_taken,
            **{key: getattr(args, key) for key in _CHOICES})
    except ValueError as exc:
        print(f"bento-lfd simulate emg: {exc}", file=sys.stderr)
        return 2

    async def serve() -> None:
        stop = asyncio.Event()
        loop = asyncio.get_running_loop()
        for sig in (signal.SIGINT, signal.SIGTERM):
            loop.add_signal_handler(sig, stop.set)
        try:
            ports = await sim.start()
        except OSError as exc:
            print(f"bento-lfd simulate emg: cannot listen: {exc}", file=sys.stderr)
            raise SystemExit(1) from None
        if args.follow_cues:
            _follow_cues(sim, loop)
        print(f"trigno simulator on {args.host}: command {ports['command']} emg "
              f"{ports['emg']} aux {ports['aux']} (EMG {sim.emg_rate_hz:.3f} Hz, seed "
              f"{args.seed}); Ctrl-C to stop", flush=True)
        try:
            await stop.wait()
        finally:
            await sim.stop()

    asyncio.run(serve())
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
