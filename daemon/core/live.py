"""The live view of the running daemon: compact snapshots, and their streams to subscribers.

`LiveSnapshot` builds what the status socket's ``subscribe`` pushes (the dashboard draws it):
per frame, everything that changes at tick rate, in SI units (rad, rad/s, V, s; times as
milliseconds where the key says ``_ms``), NaN as null, values rounded to what a person can
see. It reads the daemon through `LiveObserved`, as `telemetry.status_snapshot` does through
`Observed`, and is cheap enough to run 50 times a second on the loop (about 0.1 ms): no
percentile over a whole run, no I/O. The slow or large parts of the status (run-long
percentiles, learning curves, the recording) stay in the ``status`` reply.

`LiveStreams` fans one snapshot per push out to every subscriber due: pushes land on one
10 ms grid (a subscriber at 20 Hz takes every 5th step), a snapshot is built once per step
for all, and each subscriber's bytes are written without waiting. A subscriber that leaves
more than `SUBSCRIBER_BUFFER` bytes unread loses frames instead of being buffered for; one
that has taken no frame for `idle_s` is disconnected. The protocol is in
`daemon.core.status_server`.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
import math
from collections.abc import Callable, Mapping
from typing import Any, Protocol

import numpy as np

from daemon.config import Config
from daemon.core.clock import LATE_MS
from daemon.core.logs import RateLimit

log = logging.getLogger(__name__)

#: The rates a subscription may ask for (Hz), and the rate when it names none.
SUBSCRIBE_HZ = (1.0, 50.0)
DEFAULT_SUBSCRIBE_HZ = 20.0
GRID_S = 0.010
"""Pushes land on this grid, so that subscribers at any rates share each snapshot."""
SUBSCRIBER_BUFFER = 64 * 1024
"""Bytes a subscriber may leave unread before its frames are dropped."""
WINDOW_S = 10.0
"""The live timing figures are over the ticks of the last this many seconds."""


class LiveObserved(Protocol):
    """What the live snapshot reads of the running `Daemon`."""

    cfg: Config
    names: tuple[str, ...]
    setup: Any            # daemon.core.learners.LearnerSetup (.joints: the learned joints)
    controller: Any       # daemon.core.controller.Controller
    reading: Any          # the last ArmReading, or None
    last_output: Any      # the last TickOutput, or None
    last_command: Any     # (N,) rad/s, what went to the arm
    inputs: Any           # daemon.core.inputs.Inputs
    pipeline: Any         # policy.emg.EmgPipeline
    tick_sched: Any       # daemon.core.clock.TickScheduler
    latency: Any          # daemon.core.telemetry.LatencyRing (EMG sample -> command)
    latch: Any            # daemon.core.safety.FaultLatch
    faults: Any           # daemon.core.device_faults.DeviceFaults
    health: dict[str, Any]
    mode_switch_state: str
    started_at: float
    t0: float
    clock: Any            # () -> float


def _r(x: Any, digits: int) -> float | None:
    """`x` rounded for display; None for NaN, infinity or no value."""
    if x is None:
        return None
    v = float(x)
    return round(v, digits) if v - v == 0.0 else None  # False for NaN and infinities


def _window_ms(values: np.ndarray, last: float) -> dict[str, float | None]:
    """Last, median, 99th percentile (nearest rank) and max of `values` (s), in ms."""
    if values.size == 0:
        return {"last": None, "p50": None, "p99": None, "max": None}
    v = np.sort(values) * 1e3
    n = v.size
    return {"last": _r(last * 1e3, 3), "p50": _r(v[(n - 1) // 2], 3),
            "p99": _r(v[min(n - 1, math.ceil(0.99 * n) - 1)], 3), "max": _r(v[-1], 3)}


class LiveSnapshot:
    """``snapshot()`` -> the live frame of daemon `d`; what depends only on the configuration
    is worked out once per configuration (a reload replaces ``d.cfg``)."""

    def __init__(self, d: LiveObserved) -> None:
        self.d = d
        self._cfg: Config | None = None

    def _configure(self, cfg: Config) -> None:
        d = self.d
        self._cfg = cfg
        self._limits = [cfg.joint_limits(j) for j in d.names]
        self._vmax = [cfg.velocity_bound(j) for j in d.names]
        self._learned = {j: k for k, j in enumerate(d.setup.joints)}
        self._elbow = d.names.index("elbow")
        self._slots = [(role, slot) for role, slots in (("biceps", cfg.emg.biceps),
                                                        ("triceps", cfg.emg.triceps))
                       for slot in slots]
        self._window = max(1, round(WINDOW_S / cfg.daemon.tick_s))
        # What the values are judged against (the page colours them so).
        self._thresholds = {"temp_warning_c": cfg.arm.temperature_warning_c,
                            "temp_error_c": cfg.arm.temperature_error_c,
                            "emg_stale_ms": cfg.safety.emg_stale_s * 1e3,
                            "late_ms": LATE_MS}

    def __call__(self) -> dict[str, Any]:
        d = self.d
        if d.cfg is not self._cfg:
            self._configure(d.cfg)
        now = d.clock()
        c = d.controller
        return {
            "t": _r(now - d.t0, 3), "uptime_s": _r(now - d.started_at, 1),
            "mode": str(c.mode), "mode_switch": d.mode_switch_state or None,
            "faulted": d.latch.faulted, "faults": self._faults(),
            "warnings": dict(d.faults.warnings),
            "emg": self._emg(now), "joints": self._joints(),
            "learning": {"updates": c.updates, "online": bool(c.learning)},
            "timing": self._timing(), "thresholds": self._thresholds,
            "devices": {k: {"connected": h.connected, "reconnects": h.reconnects,
                            "missed_reads": h.missed_reads, "last_error": h.last_error or None}
                        for k, h in d.health.items()},
        }

    def _faults(self) -> list[dict[str, Any]]:
        return [{k: f[k] for k in ("source", "kind", "message", "latched", "active", "count")}
                for f in self.d.latch.faults if f["latched"] or f["active"]]

    def _emg(self, now: float) -> dict[str, Any]:
        d, cfg = self.d, self._cfg
        assert cfg is not None
        p, i, out = d.pipeline, d.inputs, d.last_output
        # Python floats first: indexing numpy arrays one element at a time costs more.
        raw, levels = p.state.tolist(), p.levels.tolist()
        rest, mvc = p.normalisation.rest.tolist(), p.normalisation.mvc.tolist()
        channels = [{"slot": slot, "role": role, "raw_v": _r(raw[slot - 1], 9),
                     "rest_v": _r(rest[slot - 1], 9), "mvc_v": _r(mvc[slot - 1], 9),
                     "level": _r(levels[slot - 1], 4)} for role, slot in self._slots]
        return {"channels": channels, "biceps": _r(i.biceps, 4), "triceps": _r(i.triceps, 4),
                "diff": _r(i.emg_diff, 4), "deadband": cfg.elbow.deadband,
                "gain": cfg.elbow.gain,
                "age_ms": _r((now - i.emg_t) * 1e3, 1),
                # The proportional command from the EMG, and what the gate let through.
                "elbow_cmd": _r(out.commands_in[self._elbow], 4) if out else None,
                "elbow_out": _r(out.gate.out[self._elbow], 4) if out else None}

    def _joints(self) -> dict[str, dict[str, Any]]:
        d = self.d
        r, out = d.reading, d.last_output
        n = len(d.names)
        none = [None] * n

        def floats(a: Any) -> list[Any]:
            return none if a is None else np.asarray(a, dtype=float).tolist()

        pos = floats(r.positions if r is not None else None)
        temps = floats(r.temperatures if r is not None else None)
        loads = floats(r.loads if r is not None else None)
        cmd_in = floats(out.commands_in if out is not None else None)
        targets = out.targets.tolist() if out is not None else None
        cmd = floats(d.last_command)
        reasons = out.gate.summary(d.names) if out is not None else {}
        joints = {}
        for k, j in enumerate(d.names):
            lo, hi = self._limits[k]
            t = self._learned.get(j)
            joints[j] = {
                "pos": _r(pos[k], 4),
                "target": _r(targets[t], 4) if targets is not None and t is not None else None,
                "cmd": _r(cmd[k], 4), "cmd_in": _r(cmd_in[k], 4),
                "lo": lo, "hi": hi, "vmax": self._vmax[k], "learned": t is not None,
                "temp_c": _r(temps[k], 1), "load": _r(loads[k], 3),
                "gate": reasons.get(j, ""),
            }
        return joints

    def _timing(self) -> dict[str, Any]:
        # TickScheduler.stats() and LatencyRing.as_dict() take percentiles over their whole
        # 65536-entry rings (~4 ms together once full): too slow for every frame. The live
        # figures are over the last WINDOW_S only, read from those rings directly.
        s, n = self.d.tick_sched, self._window
        tick, last_tick = s.recent_lateness(n)
        e2c, last_e2c = self.d.latency.recent(n)
        c = s.counters()
        return {"tick_ms": _r(c["period_s"] * 1e3, 3), "window_s": WINDOW_S,
                "ticks": c["ticks"], "overruns": c["overruns"], "skipped": c["skipped"],
                "late": c["late"], "run_max_ms": _r(c["lateness_max_ms"], 3),
                "lateness_ms": _window_ms(tick, last_tick),
                "emg_to_command_ms": _window_ms(e2c, last_e2c)}


class _Subscriber:
    """One live stream: its transport, its share of the push grid and its counters."""

    __slots__ = ("dropped", "every", "last_taken", "sent", "transport")

    def __init__(self, transport: asyncio.WriteTransport, every: int, now: float) -> None:
        self.transport = transport
        self.every = every          # pushed on the grid steps that are multiples of this
        self.sent = 0
        self.dropped = 0
        self.last_taken = now       # when a frame last went into its buffer


def grid_rate(hz: float) -> tuple[int, float]:
    """A requested rate as (grid steps per frame, the rate served)."""
    every = max(1, round(1.0 / (hz * GRID_S)))
    return every, 1.0 / (every * GRID_S)


class LiveStreams:
    """The subscribers of one server and the task that pushes to them."""

    def __init__(self, snapshot: Callable[[], Mapping[str, Any]],
                 encode: Callable[[Mapping[str, Any]], bytes], *, limit: int,
                 idle_s: float) -> None:
        self._snapshot = snapshot
        self._encode = encode      # the careful encoder (numpy values, NaN) as a fallback
        self.limit = limit
        self.idle_s = idle_s
        self._subs: set[_Subscriber] = set()
        self._pusher: asyncio.Task[None] | None = None
        self._log = RateLimit(1.0)
        self.built = self.sent = self.dropped = self.stalled = 0

    def __len__(self) -> int:
        return len(self._subs)

    def stats(self) -> dict[str, int]:
        """Streams now, and frames built, sent and dropped over the whole run."""
        return {"subscribers": len(self._subs), "max_subscribers": self.limit,
                "frames_built": self.built, "frames_sent": self.sent,
                "frames_dropped": self.dropped, "stalled_closed": self.stalled}

    def add(self, transport: asyncio.WriteTransport, every: int) -> _Subscriber:
        sub = _Subscriber(transport, every, asyncio.get_running_loop().time())
        self._subs.add(sub)
        if self._pusher is not None:
            self._pusher.cancel()  # start again on a grid the new subscriber is due on now
        self._pusher = asyncio.create_task(self._push_loop(), name="status-push")
        return sub

    def remove(self, sub: _Subscriber) -> None:
        self._subs.discard(sub)

    async def close(self) -> None:
        pusher, self._pusher = self._pusher, None
        if pusher is not None:
            pusher.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await pusher

    async def _push_loop(self) -> None:
        """One grid step after another, sleeping to the next at which a subscriber is due;
        after a stall it resumes at the present step (no burst of late frames)."""
        loop = asyncio.get_running_loop()
        t0 = loop.time()
        k = -1
        while self._subs:
            now = loop.time()
            k = max(k + 1, int((now - t0) / GRID_S))
            k = min(-(-k // s.every) * s.every for s in self._subs)
            await asyncio.sleep(max(0.0, t0 + k * GRID_S - now))
            due = [s for s in self._subs if k % s.every == 0]
            if due:
                self.push(due, loop.time())

    def _frame_body(self) -> bytes | None:
        """The snapshot as JSON without its closing brace's newline; None if it failed."""
        try:
            snapshot = self._snapshot()
            try:
                return json_dumps(snapshot)
            except (TypeError, ValueError):  # numpy values or NaN: the careful encoder
                return self._encode(snapshot).rstrip(b"\n")
        except Exception as e:  # a bug in the snapshot must not end the streams
            ok, held = self._log.allow()
            if ok:
                log.error("live snapshot failed: %s: %s%s", type(e).__name__, e,
                          f" ({held} more since the last line)" if held else "")
            return None

    def push(self, due: list[_Subscriber], now: float) -> None:
        """Build one snapshot and hand it to every subscriber in `due`; never waits."""
        body = self._frame_body()
        if body is None:
            return
        self.built += 1
        rest = b"," + body[1:] if len(body) > 2 else b"}"
        for s in due:
            t = s.transport
            if t.is_closing():
                continue
            if t.get_write_buffer_size() > SUBSCRIBER_BUFFER:
                s.dropped += 1
                self.dropped += 1
                if now - s.last_taken > self.idle_s:
                    log.warning("status socket: a subscriber took no frame for %.0f s; "
                                "disconnected", now - s.last_taken)
                    self.stalled += 1
                    t.abort()
                continue
            s.sent += 1
            t.write(b'{"seq":%d,"dropped":%d%s\n' % (s.sent, s.dropped, rest))
            self.sent += 1
            s.last_taken = now


def json_dumps(obj: Any) -> bytes:
    """Compact JSON, refusing NaN (the live snapshot holds None instead)."""
    return json.dumps(obj, allow_nan=False, separators=(",", ":")).encode()
