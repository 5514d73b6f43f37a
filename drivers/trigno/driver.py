"""Delsys Trigno EMG/IMU over the Trigno Control Utility's SDK TCP server.

Wire protocol (see ``reference/trigno-and-cyberglove.md`` Part A)
================================================================

* **Command port** (default 50040): ASCII. On connect the server sends a banner,
  ``Delsys Trigno System Digital Protocol Version x.y.z`` ended by CR LF CR LF. A command is
  sent as ``CMD\\r\\n\\r\\n`` (each command ends with CR LF, a packet ends with one more CR LF);
  each reply is text ended by CR LF CR LF (some base queries carry an extra LF, which is
  tolerated). Some messages arrive unprompted (``... PAIRING COMPLETE`` after ``PAIR``), so a
  reader task routes every message: unsolicited ones to :attr:`TrignoCommandChannel.events`,
  the rest to the oldest outstanding command. Rejections contain ``INVALID`` or
  ``CANNOT COMPLETE``.
* **Data ports**: a plain stream of IEEE float32 (little-endian unless ``ENDIANNESS?`` says
  BIG), no header, no timestamps, sample-major. EMG: 16 floats per sample (one per sensor
  slot). AUX: 9 floats per slot per sample (144) on the IM/Avanti port set (EMG 50043, AUX
  50044), 3 per slot (48, accelerometer only) on the legacy set (50041/50042). The base sends
  a frame every ``FRAME INTERVAL`` (13.5 ms) holding ``MAX SAMPLES EMG``/``AUX`` samples, but
  TCP may cut it anywhere: :class:`SampleAssembler` keeps the remainder, so only whole samples
  come out and no channel ever shifts.

At connect the driver queries rather than assumes. First ``MASTER?``: only the master
connection may START (trignoclient); a connection that is not master (another client, or a
stale connection of ours after a lost link) claims it with ``MASTER`` and checks again, and a
claim that fails is an error. Then every slot's ``PAIRED?`` and, for paired slots,
``ACTIVE?`` (asked before anything else of a sensor: an inactive one answers later queries
with garbage). A slot the daemon uses (``slots``: biceps, triceps; ``wrist_imu``) that is not
paired and active is an error naming the slot and its role (kind ``sensor``). A server that
answers ``MASTER?``, ``ACTIVE?`` or ``PAIRED?`` with ``INVALID COMMAND`` does not offer that
check: one log line, and the driver goes on (without ``PAIRED?``, ``ACTIVE?`` YES marks the
paired slots). Then, for paired active slots, ``TYPE?``, ``MODE?``,
``EMGCHANNELCOUNT?``/``AUXCHANNELCOUNT?``; the wrist IMU's AUX channel ``UNITS?`` (which
tell a quaternion ``Q`` from ``g``, ``°/s`` and ``µT``); ``SENSOR n CHANNEL 1 RATE?``;
``FRAME INTERVAL?``, ``MAX SAMPLES EMG?``/``AUX?``, and the optional ``BACKWARDS
COMPATIBILITY?``, ``UPSAMPLING?``, ``ENDIANNESS?``. Then ``START``; ``STOP`` and ``QUIT`` at
:meth:`TrignoEmg.close`.

Time
----
The stream carries no time. Each data port keeps a running sample counter; sample ``k`` of
a connection is at ``anchor + k / rate``, where the anchor is the lower envelope of
``arrival − k_last / rate`` over the chunks received (the least-delayed chunk is the best
estimate of when samples are taken), allowed to creep up by ``clock_leak`` s/s so a base
clock that runs fast is followed too (:class:`SampleClock`). So block times never lie in the
future and follow the counter, not the network jitter. ``EmgBlock.first_index`` continues
across reconnections on the old anchor, so the samples missed while disconnected show up as
a gap.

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
import contextlib
import logging
import math
import re
import socket
import time
from collections import deque
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np

from drivers.base import (
    DeviceDisconnected,
    DeviceError,
    DeviceMismatch,
    DeviceProtocolError,
    DeviceStale,
    DeviceTimeout,
    EmgBlock,
)

__all__ = [
    "AUX_FLOATS_IM",
    "AUX_FLOATS_LEGACY",
    "BANNER_PREFIX",
    "IM_PORTS",
    "LEGACY_PORTS",
    "N_SLOTS",
    "ImuLayout",
    "MessageDecoder",
    "PacketDecoder",
    "ReplyRouter",
    "SampleAssembler",
    "SampleClock",
    "SensorInfo",
    "TrignoCommandChannel",
    "TrignoCommandError",
    "TrignoEmg",
    "TrignoInfo",
    "encode_command",
    "encode_reply",
    "imu_layout_from_units",
    "is_rejection",
    "is_unsolicited",
    "parse_banner",
    "probe",
]

log = logging.getLogger(__name__)

BANNER_PREFIX = "Delsys Trigno System Digital Protocol Version"
N_SLOTS = 16
AUX_FLOATS_IM = 9  # per slot on the IM/Avanti AUX port: acc xyz, gyro xyz, mag xyz
AUX_FLOATS_LEGACY = 3  # per slot on the legacy ACC port: acc xyz
IM_PORTS = (50040, 50043, 50044)  # command, EMG, AUX
LEGACY_PORTS = (50040, 50041, 50042)
STANDARD_GRAVITY = 9.80665
_DEG = math.pi / 180.0

#: Avanti modes that stream an on-sensor quaternion (third-party enums; the units query is
#: preferred, this is the fallback when ``UNITS?`` is refused).
ORIENTATION_MODES = frozenset({39, 66, 67, 134, 169, 170})

SENSOR_TYPES = {"O": "Avanti", "K": "analog input adapter", "A": "legacy Trigno",
                "D": "standard (UNCONFIRMED)"}

PortSet = Literal["im", "legacy"]

# =============================================================================================
# sans-I/O codec: command framing


class NotMaster(DeviceMismatch):
    """This connection is not the SDK server's master, and cannot become it."""

    kind = "not_master"


class SensorMismatch(DeviceMismatch):
    """A slot the configuration uses holds no paired, active sensor."""

    kind = "sensor"


class TrignoCommandError(DeviceProtocolError):
    """The base station refused a command (a reply containing INVALID / CANNOT COMPLETE)."""

    def __init__(self, device: str, command: str, reply: str) -> None:
        super().__init__(device, f"{command!r} refused: {reply!r}")
        self.command = command
        self.reply = reply


def _check_command(text: str) -> str:
    if not text or any(c in text for c in "\r\n") or not text.isascii():
        raise ValueError(f"a Trigno command is one line of ASCII, got {text!r}")
    return text


def encode_command(*commands: str) -> bytes:
    """One packet: each command ended by CR LF, then one more CR LF (``CMD\\r\\n\\r\\n``)."""
    if not commands:
        raise ValueError("at least one command is required")
    return "".join(_check_command(c) + "\r\n" for c in commands).encode("ascii") + b"\r\n"


def encode_reply(text: str) -> bytes:
    """A server message: text ended by CR LF CR LF (latin-1, so ``°`` survives)."""
    return text.encode("latin-1") + b"\r\n\r\n"


# A message ends with CR LF CR LF; base queries may slip an extra LF in between.
_MESSAGE_END = re.compile(rb"\r\n\n?\r\n")


class MessageDecoder:
    """Client side: bytes from the command port → whole messages (banner, replies, events).

    Messages are decoded as latin-1 (``UNITS?`` may hold a degree sign) and stripped of
    surrounding whitespace; empty messages (padding) are dropped.
    """

    def __init__(self, max_bytes: int = 65536) -> None:
        self._buf = bytearray()
        self.max_bytes = int(max_bytes)

    def feed(self, data: bytes) -> list[str]:
        self._buf += data
        out: list[str] = []
        pos = 0
        while True:
            m = _MESSAGE_END.search(self._buf, pos)
            if m is None:
                break
            text = bytes(self._buf[pos:m.start()]).decode("latin-1").strip()
            if text:
                out.append(text)
            pos = m.end()
        if pos:
            del self._buf[:pos]
        if len(self._buf) > self.max_bytes:
            raise ValueError(f"no message end (CR LF CR LF) in {len(self._buf)} bytes")
        return out


class PacketDecoder:
    """Server side: bytes → packets (lists of command lines); a blank line ends a packet.

    Lines end with CR LF (a bare LF is accepted too); surrounding whitespace is stripped.
    """

    def __init__(self, max_bytes: int = 65536) -> None:
        self._buf = bytearray()
        self._lines: list[str] = []
        self.max_bytes = int(max_bytes)

    def feed(self, data: bytes) -> list[list[str]]:
        self._buf += data
        packets: list[list[str]] = []
        while True:
            i = self._buf.find(b"\n")
            if i < 0:
                break
            line = bytes(self._buf[:i]).decode("latin-1").strip()
            del self._buf[:i + 1]
            if line:
                self._lines.append(line)
            elif self._lines:
                packets.append(self._lines)
                self._lines = []
        if len(self._buf) > self.max_bytes:
            raise ValueError(f"command line longer than {self.max_bytes} bytes")
        return packets


def is_rejection(reply: str) -> bool:
    """The base refused the command (``INVALID COMMAND``, ``CANNOT COMPLETE``, …)."""
    r = reply.upper()
    return "INVALID" in r or "CANNOT COMPLETE" in r


def is_unsolicited(message: str) -> bool:
    """A message the server sends on its own: the late ``... PAIRING COMPLETE`` line."""
    m = message.upper()
    return "COMPLETE" in m and "CANNOT" not in m


def parse_banner(text: str) -> str | None:
    """The protocol version in a banner (``'3.6.0'``), or None if it is not a Trigno banner."""
    if not text.startswith(BANNER_PREFIX):
        return None
    return text[len(BANNER_PREFIX):].strip() or ""


class ReplyRouter:
    """Matches messages to outstanding commands, oldest first; unsolicited ones to nobody.

    ``expect(command)`` returns a token; ``receive(message)`` returns the token whose reply
    it is, or None for an unsolicited message (a pairing event, the banner, anything that
    arrives with no command outstanding).
    """

    def __init__(self) -> None:
        self._pending: deque[tuple[int, str]] = deque()
        self._next = 0

    def expect(self, command: str) -> int:
        self._next += 1
        self._pending.append((self._next, command))
        return self._next

    def receive(self, message: str) -> int | None:
        if not self._pending or is_unsolicited(message):
            return None
        return self._pending.popleft()[0]

    def clear(self) -> list[int]:
        tokens = [t for t, _ in self._pending]
        self._pending.clear()
        return tokens

    @property
    def outstanding(self) -> tuple[str, ...]:
        return tuple(c for _, c in self._pending)


def _maybe_yes_no(reply: str) -> bool | None:
    """YES/NO as a bool, anything else (garbage, a refusal) as None."""
    try:
        return _yes_no(reply)
    except ValueError:
        return None


def _yes_no(reply: str) -> bool:
    r = reply.strip().upper()
    if r in ("YES", "ON", "TRUE") or r.endswith(" ON"):
        return True
    if r in ("NO", "OFF", "FALSE") or r.endswith(" OFF"):
        return False
    raise ValueError(f"expected YES/NO, got {reply!r}")


_NUMBER = re.compile(r"[-+]?(?:\d+\.?\d*|\.\d+)(?:[eE][-+]?\d+)?")


def _number(reply: str) -> float:
    m = _NUMBER.search(reply)
    if m is None:
        raise ValueError(f"expected a number, got {reply!r}")
    v = float(m.group())
    if not math.isfinite(v):
        raise ValueError(f"expected a finite number, got {reply!r}")
    return v


# =============================================================================================
# sans-I/O codec: data ports


class SampleAssembler:
    """Bytes from a data port → whole samples, keeping any partial sample for the next feed.

    ``n_floats`` per sample (16 EMG, 144 or 48 AUX); ``byteorder`` ``"<"`` or ``">"``.
    :meth:`feed` returns a new native-endian (n, n_floats) array of ``dtype`` (float32 or
    float64; n may be 0).
    """

    def __init__(self, n_floats: int, byteorder: str = "<",
                 dtype: type[np.floating[Any]] = np.float32) -> None:
        if n_floats < 1 or byteorder not in "<>":
            raise ValueError("n_floats must be >= 1 and byteorder '<' or '>'")
        self.n_floats = int(n_floats)
        self.sample_bytes = 4 * self.n_floats
        self._dtype = np.dtype(byteorder + "f4")
        self._out = np.dtype(dtype)
        self._buf = bytearray()

    @property
    def pending(self) -> int:
        """Bytes of an incomplete sample held back."""
        return len(self._buf)

    def feed(self, data: bytes) -> np.ndarray:
        # One conversion per chunk, straight from the wire bytes to the output dtype: this
        # runs ~150 times a second and numpy's per-call cost dominates the arithmetic.
        if not self._buf and len(data) % self.sample_bytes == 0:
            src: bytes | bytearray = data  # whole samples only: no copy into the buffer
            n = len(data) // self.sample_bytes
        else:
            self._buf += data
            src = self._buf
            n = len(self._buf) // self.sample_bytes
        if n == 0:
            return np.empty((0, self.n_floats), dtype=self._out)
        out = np.frombuffer(src, dtype=self._dtype, count=n * self.n_floats).astype(
            self._out).reshape(n, self.n_floats)  # astype copies: native, writable
        if src is self._buf:
            del self._buf[:n * self.sample_bytes]
        return out

    def reset(self) -> None:
        self._buf.clear()


class SampleClock:
    """A port's sample counter anchored to the host's monotonic clock (see module doc).

    ``stamp(count, arrival)``: ``count`` samples have arrived in total, the latest chunk at
    ``arrival``; returns the time of sample ``count − 1``, which is never after ``arrival``.
    """

    def __init__(self, rate_hz: float, clock_leak: float = 1e-4) -> None:
        if not (math.isfinite(rate_hz) and rate_hz > 0):
            raise ValueError(f"rate_hz must be > 0, got {rate_hz!r}")
        self.rate_hz = float(rate_hz)
        self.clock_leak = float(clock_leak)
        self.anchor: float | None = None  # time of sample 0
        self._last_arrival = -math.inf

    def stamp(self, count: int, arrival: float) -> float:
        if count < 1:
            raise ValueError("count must be >= 1")
        k_last = (count - 1) / self.rate_hz
        offset = arrival - k_last
        if self.anchor is None:
            self.anchor = offset
        else:
            crept = self.anchor + self.clock_leak * max(arrival - self._last_arrival, 0.0)
            self.anchor = min(crept, offset)
        self._last_arrival = arrival
        return min(self.anchor + k_last, arrival)  # min: rounding must not stamp the future

    def time_of(self, index: int | np.ndarray) -> float | np.ndarray:
        assert self.anchor is not None, "no sample yet"
        return self.anchor + np.asarray(index) / self.rate_hz


# =============================================================================================
# what the base reports


@dataclass(frozen=True)
class ImuLayout:
    """Where a sensor's IMU signals sit in its AUX block (offsets; None: not streamed)."""

    quaternion: int | None = None
    acc: int | None = None
    gyro: int | None = None
    mag: int | None = None

    @property
    def kind(self) -> str:
        if self.quaternion is not None:
            return "quaternion"
        if self.acc is not None or self.gyro is not None:
            return "imu"
        return "none"


IMU_9DOF = ImuLayout(acc=0, gyro=3, mag=6)


def _unit_kind(units: str) -> str:
    u = units.strip()
    if u.upper() == "Q":
        return "quaternion"
    if u.lower() == "g":
        return "acc"
    if "/s" in u.lower() or "dps" in u.lower():
        return "gyro"
    if u.endswith("T") or "tesla" in u.lower():
        return "mag"
    return "other"


def imu_layout_from_units(units: Sequence[str]) -> ImuLayout:
    """The layout of an AUX block from its channels' ``UNITS?`` replies, in order.

    Groups are found where they start: 4 ``Q`` channels are the quaternion, 3 ``g`` the
    accelerometer, 3 ``°/s`` the gyroscope and 3 ``µT`` the magnetometer.
    """
    kinds = [_unit_kind(u) for u in units]
    found: dict[str, int] = {}
    size = {"quaternion": 4, "acc": 3, "gyro": 3, "mag": 3}
    i = 0
    while i < len(kinds):
        k = kinds[i]
        n = size.get(k, 1)
        if k in size and k not in found and kinds[i:i + n] == [k] * n:
            found[k] = i
            i += n
        else:
            i += 1
    return ImuLayout(found.get("quaternion"), found.get("acc"), found.get("gyro"),
                     found.get("mag"))


@dataclass(frozen=True)
class SensorInfo:
    slot: int  # 1-based
    type: str  # one letter, e.g. "O" (Avanti)
    mode: int | None
    emg_channels: int | None = None
    aux_channels: int | None = None
    aux_units: tuple[str, ...] = ()
    active: bool | None = None  # ACTIVE? (None: the server does not offer it)

    @property
    def type_name(self) -> str:
        return SENSOR_TYPES.get(self.type, "unknown")


@dataclass(frozen=True)
class TrignoInfo:
    """What the base station reported at connect."""

    banner: str
    version: str | None
    sensors: tuple[SensorInfo, ...]  # paired sensors only
    frame_interval_s: float | None
    emg_samples_per_frame: int | None
    aux_samples_per_frame: int | None
    emg_rate_hz: float  # port sample rate used for timing
    aux_rate_hz: float | None
    emg_channel_rate_hz: float | None  # SENSOR n CHANNEL 1 RATE? of the first paired sensor
    byteorder: str = "<"
    backwards_compatibility: bool | None = None
    upsampling: bool | None = None
    imu: ImuLayout | None = None
    master: bool | None = None  # MASTER? (None: the server does not offer it)
    inactive: tuple[int, ...] = ()  # paired slots whose sensor is not active
    extra: dict[str, Any] = field(default_factory=dict)

    def sensor(self, slot: int) -> SensorInfo | None:
        return next((s for s in self.sensors if s.slot == slot), None)

    def as_dict(self) -> dict[str, Any]:
        return {
            "banner": self.banner, "version": self.version,
            "master": self.master,
            "sensors": [{"slot": s.slot, "type": s.type, "type_name": s.type_name,
                         "mode": s.mode, "emg_channels": s.emg_channels,
                         "aux_channels": s.aux_channels, "aux_units": list(s.aux_units),
                         "active": s.active}
                        for s in self.sensors],
            "inactive": list(self.inactive),
            "frame_interval_s": self.frame_interval_s,
            "emg_samples_per_frame": self.emg_samples_per_frame,
            "aux_samples_per_frame": self.aux_samples_per_frame,
            "emg_rate_hz": self.emg_rate_hz, "aux_rate_hz": self.aux_rate_hz,
            "emg_channel_rate_hz": self.emg_channel_rate_hz,
            "endianness": "BIG" if self.byteorder == ">" else "LITTLE",
            "backwards_compatibility": self.backwards_compatibility,
            "upsampling": self.upsampling,
        }


# =============================================================================================
# transport: the command channel


class TrignoCommandChannel:
    """The command connection: banner, serialized commands, a reader task routing replies.

    Unsolicited messages go to :attr:`events` (an ``asyncio.Queue[str]``). A lost connection
    or a command timeout (after which replies could no longer be matched) fails the channel:
    every later command raises, and ``on_failure`` is called once.
    """

    def __init__(self, host: str, port: int, *, name: str = "trigno",
                 connect_timeout_s: float = 3.0, command_timeout_s: float = 5.0,
                 on_failure: Callable[[DeviceError], None] | None = None) -> None:
        self.host, self.port, self.name = host, int(port), name
        self.connect_timeout_s = float(connect_timeout_s)
        self.command_timeout_s = float(command_timeout_s)
        self.on_failure = on_failure
        self.banner: str | None = None
        self.events: asyncio.Queue[str] = asyncio.Queue()
        self.failure: DeviceError | None = None
        self._router = ReplyRouter()
        self._futures: dict[int, asyncio.Future[str]] = {}
        self._decoder = MessageDecoder()
        self._lock = asyncio.Lock()
        self._banner_seen: asyncio.Future[str] | None = None
        self._reader: asyncio.StreamReader | None = None
        self._writer: asyncio.StreamWriter | None = None
        self._task: asyncio.Task[None] | None = None

    async def open(self) -> str:
        """Connect and read the banner; returns it."""
        loop = asyncio.get_running_loop()
        self._reader, self._writer = await _open(self.host, self.port,
                                                 self.connect_timeout_s, self.name, "command")
        self._banner_seen = loop.create_future()
        self._task = asyncio.create_task(self._read_loop(), name=f"{self.name}-command")
        try:
            banner = await asyncio.wait_for(asyncio.shield(self._banner_seen),
                                            self.connect_timeout_s)
        except TimeoutError:
            raise self._fail(DeviceTimeout(self.name, f"no banner from {self.host}:{self.port} "
                                         f"within {self.connect_timeout_s:g} s")) from None
        self.banner = banner
        return banner

    def _fail(self, exc: DeviceError) -> DeviceError:
        if self.failure is None:
            self.failure = exc
            for token in self._router.clear():
                fut = self._futures.pop(token, None)
                if fut is not None and not fut.done():
                    fut.set_exception(exc)
            if self._banner_seen is not None and not self._banner_seen.done():
                self._banner_seen.set_exception(exc)
                self._banner_seen.exception()  # retrieved: no "never retrieved" warning
            if self.on_failure is not None:
                self.on_failure(exc)
        return self.failure

    async def _read_loop(self) -> None:
        assert self._reader is not None
        try:
            while True:
                data = await self._reader.read(4096)
                if not data:
                    self._fail(DeviceDisconnected(self.name, "command connection closed by the "
                                           "server"))
                    return
                for msg in self._decoder.feed(data):
                    self._route(msg)
        except ValueError as exc:
            self._fail(DeviceProtocolError(self.name, f"command port: {exc}"))
        except OSError as exc:
            self._fail(DeviceDisconnected(self.name, f"command connection lost: {exc}"))

    def _route(self, msg: str) -> None:
        if self._banner_seen is not None and not self._banner_seen.done():
            self._banner_seen.set_result(msg)  # the first message is the banner
            return
        token = self._router.receive(msg)
        if token is None:
            log.info("%s: unsolicited message %r", self.name, msg)
            self.events.put_nowait(msg)
            return
        fut = self._futures.pop(token, None)
        if fut is not None and not fut.done():
            fut.set_result(msg)

    async def command(self, text: str, timeout_s: float | None = None, *,
                      check: bool = True) -> str:
        """Send one command and return its reply; raise :class:`TrignoCommandError` if the
        base refuses it (unless ``check`` is false), DeviceError on timeout or loss."""
        packet = encode_command(text)
        timeout = self.command_timeout_s if timeout_s is None else float(timeout_s)
        async with self._lock:
            if self.failure is not None:
                raise self.failure
            if self._writer is None:
                raise DeviceDisconnected(self.name, "command channel not open")
            token = self._router.expect(text)
            fut: asyncio.Future[str] = asyncio.get_running_loop().create_future()
            self._futures[token] = fut
            try:
                self._writer.write(packet)
                await self._writer.drain()
                reply = await asyncio.wait_for(fut, timeout)
            except TimeoutError:
                # A late reply would be taken for the next command's: the channel is done.
                raise self._fail(DeviceTimeout(self.name, f"no reply to {text!r} within "
                                             f"{timeout:g} s")) from None
            except OSError as exc:
                lost = DeviceDisconnected(self.name, f"command connection lost: {exc}")
                raise self._fail(lost) from None
        log.debug("%s: %s -> %r", self.name, text, reply)
        if check and is_rejection(reply):
            raise TrignoCommandError(self.name, text, reply)
        return reply

    async def optional(self, text: str) -> str | None:
        """A query some servers may refuse: its reply, or None if refused."""
        reply = await self.command(text, check=False)
        return None if is_rejection(reply) else reply

    async def close(self) -> None:
        if self._task is not None:
            self._task.cancel()
            with contextlib.suppress(asyncio.CancelledError, Exception):
                await self._task
            self._task = None
        if self._writer is not None:
            _abort(self._writer)
            self._writer = None
        self._fail(DeviceDisconnected(self.name, "command channel closed"))


async def _open(host: str, port: int, timeout_s: float, name: str,
                what: str) -> tuple[asyncio.StreamReader, asyncio.StreamWriter]:
    try:
        return await asyncio.wait_for(asyncio.open_connection(host, port), timeout_s)
    except TimeoutError:
        raise DeviceTimeout(name, f"connecting to the {what} port {host}:{port} timed out "
                          f"({timeout_s:g} s)") from None
    except OSError as exc:
        raise DeviceDisconnected(name, f"cannot connect to the {what} port {host}:{port}: "
                                 f"{exc}") from None


def _abort(writer: asyncio.StreamWriter) -> None:
    with contextlib.suppress(Exception):
        writer.transport.abort()


class _DataPort(asyncio.Protocol):
    """A data connection as plain callbacks (no reader task: at ~150 chunks/s per port the
    stream machinery would cost more than the data). Bytes that arrive before the session is
    configured are kept (bounded) and fed once it is."""

    MAX_EARLY = 1 << 20

    def __init__(self, name: str, on_failure: Callable[[DeviceError], None]) -> None:
        self.name = name
        self.on_failure = on_failure
        self.consume: Callable[[bytes], None] | None = None
        self.transport: Any = None  # asyncio's or uvloop's TCP transport
        self._early = bytearray()

    def connection_made(self, transport: asyncio.BaseTransport) -> None:
        self.transport = transport

    def wake_at_least(self, nbytes: int) -> None:
        """Ask the kernel to report the socket readable only once ``nbytes`` are buffered
        (EOF and errors still wake at once): one wake per frame, not per TCP segment."""
        sock = self.transport.get_extra_info("socket") if self.transport else None
        if sock is not None and nbytes > 1 and hasattr(socket, "SO_RCVLOWAT"):
            with contextlib.suppress(OSError):
                sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVLOWAT, int(nbytes))

    def configure(self, consume: Callable[[bytes], None]) -> None:
        self.consume = consume
        if self._early:
            data, self._early = bytes(self._early), bytearray()
            self.data_received(data)

    def data_received(self, data: bytes) -> None:
        if self.consume is None:
            self._early += data
            if len(self._early) > self.MAX_EARLY:
                self.fail(f"{len(self._early)} bytes arrived before START")
            return
        try:
            self.consume(data)
        except Exception as exc:  # a bug must not vanish into the loop's handler
            self.fail(f"{type(exc).__name__}: {exc}", DeviceProtocolError)

    def eof_received(self) -> bool:
        self.fail("data connection closed by the server")
        return False

    def connection_lost(self, exc: Exception | None) -> None:
        if exc is not None:
            self.fail(f"data connection lost: {exc}")
        else:
            self.fail("data connection closed")

    def fail(self, message: str, error: type[DeviceError] = DeviceDisconnected) -> None:
        self.on_failure(error(self.name, message))
        if self.transport is not None:
            self.transport.abort()


async def _open_data(host: str, port: int, timeout_s: float, name: str, what: str,
                     on_failure: Callable[[DeviceError], None]) -> _DataPort:
    loop = asyncio.get_running_loop()
    try:
        _, proto = await asyncio.wait_for(
            loop.create_connection(lambda: _DataPort(f"{name}", on_failure), host, port),
            timeout_s)
    except TimeoutError:
        raise DeviceTimeout(name, f"connecting to the {what} port {host}:{port} timed out "
                          f"({timeout_s:g} s)") from None
    except OSError as exc:
        raise DeviceDisconnected(name, f"cannot connect to the {what} port {host}:{port}: "
                                 f"{exc}") from None
    return proto


# =============================================================================================
# transport: the EMG driver


class _Session:
    """One connection's sockets, counters and failure state (a reconnect makes a new one)."""

    def __init__(self) -> None:
        self.channel: TrignoCommandChannel | None = None
        self.ports: list[_DataPort] = []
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
        self.roles = roles  # every slot that must hold a paired, active sensor
        if imu_layout not in ("auto", "quaternion", "imu", "acc", "gyro"):
            raise ValueError(f"imu_layout: unknown {imu_layout!r}")
        if quaternion_order not in ("wxyz", "xyzw"):
            raise ValueError(f"quaternion_order must be 'wxyz' or 'xyzw', got "
                             f"{quaternion_order!r}")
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
            emg_port = await _open_data(self.host, self.emg_port, self.connect_timeout_s,
                                        self.name, "EMG data", s.fail)
            s.ports.append(emg_port)
            aux_port = None
            if self.open_aux:
                aux_port = await _open_data(self.host, self.aux_port, self.connect_timeout_s,
                                            self.name, "AUX data", s.fail)
                s.ports.append(aux_port)
            master = await self._check_master(ch)
            for cmd in self.setup_commands:  # before the queries, so they see the result
                await ch.command(cmd)
            info = await self._query(ch, banner, version, master)
            self.info = info
            self._choose_roll(info)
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

    async def _check_master(self, ch: TrignoCommandChannel) -> bool | None:
        """MASTER? (trignoclient: only the master connection starts and stops the stream);
        claim it with MASTER if another connection holds it. None: not offered."""
        reply = await ch.command("MASTER?", check=False)
        if is_rejection(reply):
            log.info("%s: the server does not offer MASTER? (%r): master check skipped",
                     self.name, reply)
            return None
        master = _maybe_yes_no(reply)
        if master is None:
            log.warning("%s: MASTER? replied %r: master check skipped", self.name, reply)
            return None
        if master:
            return True
        # Another client, or our own connection from before a lost link, is the master.
        claim = await ch.command("MASTER", check=False)
        if _maybe_yes_no(await ch.command("MASTER?", check=False)):
            log.warning("%s: another connection was the master of the Trigno SDK server; "
                        "this one took over (MASTER: %r)", self.name, claim)
            return True
        raise NotMaster(self.name, f"this connection is not the master of the Trigno SDK "
                          f"server (MASTER? NO) and MASTER did not make it one ({claim!r}); "
                          f"only the master can START: close the other client of the "
                          f"Trigno Control Utility")

    async def _pairing(self, ch: TrignoCommandChannel
                       ) -> tuple[list[int], dict[int, bool | None]]:
        """The paired slots, and ACTIVE? of each where the server offers it (None: an
        answer that is neither YES nor NO)."""
        slots = range(1, N_SLOTS + 1)
        paired: list[int] | None = []
        for slot in slots:
            reply = await ch.command(f"SENSOR {slot} PAIRED?", check=False)
            if slot == 1 and is_rejection(reply):
                log.info("%s: the server does not offer PAIRED? (%r): ACTIVE? YES marks the "
                         "paired slots", self.name, reply)
                paired = None
                break
            yes = _maybe_yes_no(reply)
            if yes is None:
                raise DeviceProtocolError(self.name, f"SENSOR {slot} PAIRED? replied {reply!r}")
            if yes:
                paired.append(slot)
        active: dict[int, bool | None] = {}
        if paired is None:  # every slot's ACTIVE?: only YES shows a paired sensor
            replies = {slot: await ch.command(f"SENSOR {slot} ACTIVE?", check=False)
                       for slot in slots}
            if all(is_rejection(r) for r in replies.values()):
                raise DeviceProtocolError(self.name, "the server offers neither PAIRED? nor "
                                          "ACTIVE?: cannot tell which slots hold a sensor")
            paired = [slot for slot, r in replies.items() if _maybe_yes_no(r)]
            active = dict.fromkeys(paired, True)
            self._check_roles(paired, active, "ACTIVE? not YES")
            return paired, active
        offered = True
        for slot in paired:  # asked before anything else of a sensor (trignoclient)
            reply = await ch.command(f"SENSOR {slot} ACTIVE?", check=False)
            if is_rejection(reply):
                log.info("%s: the server does not offer ACTIVE? (%r): active check skipped",
                         self.name, reply)
                offered, active = False, {}
                break
            active[slot] = yes = _maybe_yes_no(reply)
            if yes is None:
                log.warning("%s: SENSOR %d ACTIVE? replied %r (taken as not active)",
                            self.name, slot, reply)
        self._check_roles(paired, active if offered else None, "PAIRED? NO")
        return paired, active

    def _check_roles(self, paired: list[int], active: dict[int, bool | None] | None,
                     unpaired_reply: str) -> None:
        """Every slot the caller uses must hold a paired, active sensor (``active`` None: the
        server does not say); the error names every slot that does not."""
        problems = []
        for slot, role in sorted(self.roles.items()):
            if slot not in paired:
                problems.append(f"slot {slot} ({role}): no paired sensor there "
                                f"(SENSOR {slot} {unpaired_reply})")
            elif active is not None and active.get(slot) is not True:
                said = "NO" if active.get(slot) is False else "no clear answer"
                problems.append(f"slot {slot} ({role}): its sensor is paired but not active "
                                f"(SENSOR {slot} ACTIVE? {said}): switched off, charging, flat "
                                f"or out of range")
        if problems:
            raise SensorMismatch(self.name, "; ".join(problems) + ". Pair and switch on the "
                              "sensors in the Trigno Control Utility, or correct the slots in "
                              "the configuration")

    async def _query(self, ch: TrignoCommandChannel, banner: str,
                     version: str | None, master: bool | None = None) -> TrignoInfo:
        all_paired, active = await self._pairing(ch)
        inactive = tuple(s for s in all_paired if s in active and active[s] is not True)
        for slot in inactive:  # its answers to further queries would be garbage
            log.info("%s: slot %d is paired but its sensor is not active (not used)",
                     self.name, slot)
        paired = [s for s in all_paired if s not in inactive]
        sensors = []
        for slot in paired:
            typ = (await ch.optional(f"SENSOR {slot} TYPE?") or "?").strip()
            mode = await _optional_int(ch, f"SENSOR {slot} MODE?")
            n_emg = await _optional_int(ch, f"SENSOR {slot} EMGCHANNELCOUNT?")
            n_aux = await _optional_int(ch, f"SENSOR {slot} AUXCHANNELCOUNT?")
            units: tuple[str, ...] = ()
            if slot == self.wrist_imu and n_aux:
                first = (n_emg or 0) + 1
                got = [await ch.optional(f"SENSOR {slot} CHANNEL {m} UNITS?")
                       for m in range(first, first + n_aux)]
                if all(u is not None for u in got):
                    units = tuple(u for u in got if u is not None)
            sensors.append(SensorInfo(slot, typ, mode, n_emg, n_aux, units,
                                      active.get(slot)))
        if not paired:
            log.warning("%s: no sensor is paired with the base station", self.name)

        frame = await _optional_float(ch, "FRAME INTERVAL?")
        spf_emg = await _optional_int(ch, "MAX SAMPLES EMG?")
        spf_aux = await _optional_int(ch, "MAX SAMPLES AUX?")
        ch_rate = None
        if paired:
            ch_rate = await _optional_float(ch, f"SENSOR {paired[0]} CHANNEL 1 RATE?")
        bc = await _optional_bool(ch, "BACKWARDS COMPATIBILITY?")
        up = await _optional_bool(ch, "UPSAMPLING?")
        endian = await ch.optional("ENDIANNESS?")
        byteorder = ">" if endian is not None and "BIG" in endian.upper() else "<"

        port_rate = spf_emg / frame if frame and spf_emg and frame > 0 else None
        emg_rate = port_rate or ch_rate
        if not emg_rate or emg_rate <= 0:
            raise DeviceProtocolError(self.name, "cannot determine the EMG sample rate (FRAME "
                              "INTERVAL?, MAX SAMPLES EMG? and CHANNEL RATE? all refused)")
        if port_rate and ch_rate and abs(port_rate - ch_rate) > 0.01 * port_rate:
            log.warning("%s: EMG port rate %.3f Hz (MAX SAMPLES EMG / FRAME INTERVAL) differs "
                        "from sensor %d's channel rate %.3f Hz; timing uses the port rate",
                        self.name, port_rate, paired[0], ch_rate)
        aux_rate = spf_aux / frame if frame and spf_aux and frame > 0 else None
        imu_sensor = next((x for x in sensors if x.slot == self.wrist_imu), None)
        if self.open_aux and aux_rate is None and imu_sensor is not None:
            n_emg = imu_sensor.emg_channels or 1
            aux_rate = await _optional_float(
                ch, f"SENSOR {imu_sensor.slot} CHANNEL {n_emg + 1} RATE?")
        if bc is False:
            log.warning("%s: backwards compatibility is OFF: sensors may use several slots "
                        "(STARTINDEX); this driver assumes one slot per sensor", self.name)
        return TrignoInfo(banner, version, tuple(sensors), frame, spf_emg, spf_aux, emg_rate,
                          aux_rate, ch_rate, byteorder, bc, up,
                          self._imu_layout_for(imu_sensor), master, inactive)

    def _imu_layout_for(self, sensor: SensorInfo | None) -> ImuLayout | None:
        if self.wrist_imu is None:
            return None
        if self.port_set == "legacy":
            return ImuLayout(acc=0)
        forced = {"quaternion": ImuLayout(quaternion=0), "imu": IMU_9DOF,
                  "acc": ImuLayout(acc=0), "gyro": ImuLayout(gyro=0)}
        if self.imu_layout in forced:
            return forced[self.imu_layout]
        if sensor is None:
            log.warning("%s: the wrist IMU (slot %d) is not paired: no roll", self.name,
                        self.wrist_imu)
            return None
        if sensor.aux_units:
            layout = imu_layout_from_units(sensor.aux_units)
            if layout.kind != "none":
                return layout
        if sensor.mode in ORIENTATION_MODES:
            return ImuLayout(quaternion=0)
        if sensor.aux_channels == 0:
            log.warning("%s: the wrist IMU (slot %d, mode %s) streams no AUX channels: no "
                        "roll", self.name, sensor.slot, sensor.mode)
            return None
        if sensor.mode is not None and 4 <= sensor.mode <= 7:  # EMG + gyroscope
            return ImuLayout(gyro=0)
        return IMU_9DOF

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


async def _optional_int(ch: TrignoCommandChannel, text: str) -> int | None:
    v = await _optional_float(ch, text)
    return None if v is None else round(v)


async def _optional_float(ch: TrignoCommandChannel, text: str) -> float | None:
    reply = await ch.optional(text)
    if reply is None:
        return None
    try:
        return _number(reply)
    except ValueError:
        log.warning("%s: %s replied %r (ignored)", ch.name, text, reply)
        return None


async def _optional_bool(ch: TrignoCommandChannel, text: str) -> bool | None:
    reply = await ch.optional(text)
    if reply is None:
        return None
    try:
        return _yes_no(reply)
    except ValueError:
        return None


# =============================================================================================
# probe


async def probe(host: str = "127.0.0.1", command_port: int = IM_PORTS[0],
                emg_port: int | None = None, aux_port: int | None = None, *,
                port_set: PortSet = "im", seconds: float = 1.0,
                timeout_s: float = 5.0) -> dict[str, Any]:
    """Connect, report what the base says (banner, version, paired sensors with type and
    mode, frame and rates) and the EMG/AUX sample rates measured over ``seconds``."""
    drv = TrignoEmg(host, command_port, emg_port, aux_port, port_set=port_set,
                    open_aux=True, connect_timeout_s=timeout_s, command_timeout_s=timeout_s,
                    first_data_timeout_s=timeout_s, stale_timeout_s=timeout_s)
    await drv.connect()
    try:
        assert drv.info is not None
        out: dict[str, Any] = {"host": host,
                               "ports": {"command": drv.command_port, "emg": drv.emg_port,
                                         "aux": drv.aux_port},
                               **drv.info.as_dict()}
        first = await drv.read()
        t_end = drv.clock() + float(seconds)
        while drv.clock() < t_end:
            await drv.read()
        measured = drv.measured_rates()
        s = drv._session
        out["measured"] = {
            **measured, "seconds": float(seconds),
            "emg_samples": s.emg_count if s else 0,
            "aux_samples": s.aux_count if s else 0,
            "first_block_samples": int(first.emg.shape[0]),
        }
        return out
    finally:
        await drv.close()
