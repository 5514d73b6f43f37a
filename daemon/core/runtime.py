"""`bento-lfd run`: one asyncio process, structured with a TaskGroup.

Tasks: EMG ingest, glove ingest, the arm's connection supervisor, the 40 ms learning tick
(arm read -> controller -> safety gate -> arm command -> recording), the 75 ms action hold,
the status server, the watchdog (systemd heartbeat, stall detection) and, with --duration, a
timer. Device tasks never end the process: a failure latches a fault (motion stops) and the
device is reconnected with backoff. A bug in the control path stops motion and ends the run
with exit code 1, so that systemd restarts the service.

Shutdown (SIGTERM, SIGINT, --duration, or a fatal error): command zero, hold or torque off as
configured, record that final stop, flush the recording, save online-learned weights
atomically, exit.

Nothing reads a file on the event loop once the ticks run: a mode switch's weights file and a
reload's configuration are read and validated in a detached thread (`daemon.core.offload`) while
the joints hold, then applied at a tick boundary; online-learned weights are checkpointed the
same way.
"""

from __future__ import annotations

import asyncio
import contextlib
import datetime as dt
import logging
import math
import os
import signal
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from daemon import version_string
from daemon.config import Config, ConfigError, load, to_mapping
from daemon.config.reload import reload_config
from daemon.core import learners
from daemon.core.clock import TickScheduler
from daemon.core.controller import MODE_NAMES, Controller, Inputs, Mode
from daemon.core.events import EventLog
from daemon.core.inputs import target_map
from daemon.core.mode_switch import ModeRequests, SwitchRefused, reply
from daemon.core.offload import OffloadTimeout, run_detached
from daemon.core.realtime import apply_realtime, freeze_gc, shorten_gil_switch
from daemon.core.safety import FaultLatch, GateLimits, SafetyGate
from daemon.core.status_server import StatusServer, StatusServerError, resolve_socket_path
from daemon.core.systemd import Notifier, WatchdogGate
from daemon.devices.registry import Devices
from drivers.base import ArmReading, DeviceError
from policy.emg import EmgNormalisation, EmgPipeline
from policy.emg import warm_up as emg_warm_up
from policy.training import warm_up as learner_warm_up
from policy.weights import WeightsError

log = logging.getLogger("bento_lfd.runtime")

BACKOFF_S = (0.1, 0.2, 0.5, 1.0, 2.0, 5.0)
#: Reading a weights or configuration file that takes longer is given up (slow or blocked
#: storage); the mode or configuration stays as it was.
FILE_TIMEOUT_S = 3.0
MODE_CODE = {Mode(name): k for k, name in enumerate(MODE_NAMES)}


class LatencyRing:
    """Recent EMG-sample-to-command latencies, preallocated (no per-tick growth)."""

    def __init__(self, size: int = 65536) -> None:
        self._v = np.zeros(size)
        self._n = 0

    def add(self, seconds: float) -> None:
        if math.isfinite(seconds):
            self._v[self._n % self._v.size] = seconds
            self._n += 1

    def as_dict(self) -> dict[str, Any]:
        v = self._v[: min(self._n, self._v.size)]
        if not v.size:
            return {"count": 0}
        p50, p99 = np.percentile(v, [50, 99]) * 1e3
        return {"count": self._n, "p50_ms": float(p50), "p99_ms": float(p99),
                "max_ms": float(v.max() * 1e3)}


class StartupError(Exception):
    """The daemon cannot start as configured (exit 2): the message says why."""


@dataclass
class RunOptions:
    mode: Mode = Mode.DEPLOY
    duration_s: float | None = None
    record_dir: Path | None = None
    weights: Path | None = None
    config_path: Path | None = None
    seed: int = 0


@dataclass
class _DeviceHealth:
    connected: bool = False
    last_error: str = ""
    reconnects: int = 0
    missed_reads: int = 0  # arm reads no joint answered in time (each stopped every joint)


@dataclass
class RunSummary:
    exit_code: int
    mode: str
    ticks: dict[str, Any]
    faults: list[dict[str, Any]]
    max_abs_command: dict[str, float]
    learning_updates: int
    weights_saved: str | None
    recording: str | None
    duration_s: float
    errors: list[str] = field(default_factory=list)

    def as_dict(self) -> dict[str, Any]:
        t = self.ticks
        return {"exit_code": self.exit_code, "mode": self.mode, "duration_s": self.duration_s,
                "ticks": t.get("ticks", 0),
                "lateness_ms": t.get("lateness_ms", {}), "overruns": t.get("overruns", 0),
                "skipped": t.get("skipped", 0), "early": t.get("early", 0),
                "late": t.get("late", 0), "late_threshold_ms": t.get("late_threshold_ms"),
                "compute_ms": t.get("compute_ms", {}),
                "emg_to_command_ms": t.get("emg_to_command", {}),
                "control_ms": t.get("control", {}),
                "histogram": t.get("histogram", {}),
                "arm_missed_reads": t.get("arm_missed_reads", 0),
                "faults": self.faults, "max_abs_command": self.max_abs_command,
                "learning_updates": self.learning_updates,
                "weights_saved": self.weights_saved, "recording": self.recording,
                "errors": self.errors}


def state_dir(cfg: Config) -> Path:
    if cfg.daemon.state_dir:
        return Path(cfg.daemon.state_dir)
    env = os.environ.get("STATE_DIRECTORY")
    if env:
        return Path(env.split(":")[0])
    return Path("bento-lfd-state")


def _normalisation(cfg: Config, n_channels: int) -> EmgNormalisation:
    e = cfg.emg
    if e.calibration:
        from policy.emg_calibration import CalibrationError, load_calibration

        try:
            return load_calibration(e.calibration, n_channels=n_channels,
                                    tau=e.tau).normalisation
        except CalibrationError as exc:
            raise StartupError(f"emg.calibration: {exc}") from None
    if e.driver == "trigno" and not e.uncalibrated:
        # A real person's levels differ by sensor, muscle and day (tens of µV to ~1 mV): one
        # guessed rest/mvc pair can leave the elbow still, or make it jump.
        raise StartupError(
            "emg.calibration: no EMG calibration for the Trigno; record one with `bento-lfd "
            "calibrate emg --out FILE.json` and set [emg] calibration = \"FILE.json\" (or set "
            f"[emg] uncalibrated = true to use emg.rest = {e.rest:g} V and emg.mvc = "
            f"{e.mvc:g} V on every channel)")
    return EmgNormalisation.uniform(n_channels, e.rest, e.mvc)


def _read_for_reload(path: Path | None, running: Config
                     ) -> tuple[Config, list[tuple[str, str]]]:
    """(thread) The file's configuration as it may apply to the running one, and what of it
    is refused."""
    return reload_config(running, load(path))


class Daemon:
    def __init__(self, cfg: Config, devices: Devices, options: RunOptions,
                 clock: Callable[[], float] = time.monotonic,
                 notifier: Notifier | None = None) -> None:
        self.cfg = cfg
        self.devices = devices
        self.options = options
        self.clock = clock
        self.notifier = notifier or Notifier()
        self.names = cfg.arm.joints.names()
        self.setup = learners.setup_from_config(cfg)
        self.latch = FaultLatch(clock)
        self.gate = SafetyGate(GateLimits.from_config(cfg))
        self.inputs = Inputs()
        n_ch = devices.emg.n_channels
        self.pipeline = EmgPipeline(n_ch, [s - 1 for s in cfg.emg.biceps],
                                    [s - 1 for s in cfg.emg.triceps],
                                    _normalisation(cfg, n_ch), cfg.emg.tau)
        self.controller = Controller(cfg, self.setup, self.gate, target_map(cfg),
                                     Mode.RECORD, None, options.seed)
        self.tick_sched = TickScheduler(cfg.daemon.tick_s, name="tick", clock=clock)
        self.latency = LatencyRing()       # EMG sample -> servo command
        self.control_time = LatencyRing()  # the controller's own compute per tick
        self.hold_sched = TickScheduler(cfg.daemon.action_hold_s, name="hold", clock=clock)
        self.watchdog = WatchdogGate(self.notifier, max_age_s=max(0.5, 5 * cfg.daemon.tick_s),
                                     clock=clock)
        self.health = {name: _DeviceHealth() for name in ("arm", "emg", "glove")}
        self.warnings: dict[str, str] = {}
        self.stop_event = asyncio.Event()
        self.exit_code = 0
        self.errors: list[str] = []
        self.weights_path = (options.weights or (Path(cfg.policy.weights) if cfg.policy.weights
                             else state_dir(cfg) / "weights.npz"))
        self.recorder: Any = None
        self.recording_dir: Path | None = None
        self._streams: dict[str, Any] = {}
        self._reading: ArmReading | None = None
        self._positions = np.full(len(self.names), math.nan)
        self._velocities = np.zeros(len(self.names))
        self._last_out = np.zeros(len(self.names))
        self._max_cmd = np.zeros(len(self.names))
        # A mode switch handed to the tick: (mode, learners loaded for it or None, reply).
        self._pending_mode: tuple[Mode, Any, asyncio.Future[dict[str, Any]]] | None = None
        self._switch_state = ""  # "loading", "pending" (for the tick), "applied"
        self._holding = False    # a switch is being prepared: every joint holds meanwhile
        self.modes = ModeRequests(self._switch_to, lambda: self.controller.mode,
                                  self._withdraw_switch)
        self._pending_cfg: tuple[Config, list[tuple[str, str]]] | None = None
        self._reload_task: asyncio.Task[None] | None = None
        self._reload_again = False
        self.events = EventLog(self._write_event, clock)
        self._checkpoint: dict[str, Any] = {"path": None, "at": None, "updates": 0,
                                            "error": None}
        self._last_index = -1
        self._snapshot_wanted: asyncio.Future[Any] | None = None
        self._version = version_string()
        self._arm_maintenance = False  # a servo reset owns the bus
        self._silent: dict[str, float] = {}  # servo -> when it first missed a reply
        self._ready_sent = False
        self._started = clock()
        self._t0 = clock()
        self._status_server: StatusServer | None = None
        self._weights_saved: str | None = None

    # -- start-up ----------------------------------------------------------------------------

    def _read_bank(self, mode: Mode) -> Any:
        """The learners `mode` starts with (file I/O: runs before the ticks, or detached)."""
        if self.weights_path.exists():
            try:
                bank, _ = learners.load(self.weights_path, self.setup)
            except WeightsError as exc:
                raise StartupError(str(exc)) from None
            log.info("learners loaded from %s", self.weights_path)
            return bank
        if mode is Mode.LEARN:
            log.info("learning from scratch (no weights at %s)", self.weights_path)
            return self.setup.new_bank()
        raise StartupError(f"{self.weights_path}: no weights file for deploy mode "
                           "(train one with `bento-lfd train` or give --weights)")

    def _load_bank_for(self, mode: Mode) -> None:
        if mode is not Mode.RECORD:
            self.controller.set_mode(mode, self._read_bank(mode))

    def _open_recording(self) -> None:
        directory = self.options.record_dir
        if directory is None and self.options.mode is Mode.RECORD:
            stamp = dt.datetime.now(dt.UTC).strftime("%Y%m%dT%H%M%SZ")
            directory = state_dir(self.cfg) / "recordings" / stamp
        if directory is None:
            return
        from daemon import version_info
        from daemon.recording.recorder import Recorder

        manifest = {"config": to_mapping(self.cfg), "versions": version_info(),
                    "started": dt.datetime.now(dt.UTC).isoformat(),
                    "mode": str(self.options.mode),
                    "devices": {k: type(v).__name__ for k, v in vars(self.devices).items()},
                    "joints": list(self.names), "learned_joints": list(self.setup.joints),
                    "clock": "t columns are monotonic seconds since the session started"}
        try:
            self.recorder = Recorder(directory, manifest, t0=self._t0)
        except (OSError, ValueError) as exc:
            raise StartupError(f"{directory}: cannot record there ({exc})") from None
        self.recording_dir = Path(directory)
        cols = [("t", "<f8"), ("index", "<i8"), ("lateness_s", "<f8"), ("mode", "<u1"),
                ("faulted", "<u1"), ("arm_age_s", "<f8"), ("emg_age_s", "<f8"),
                ("emg_diff", "<f8"), ("elbow", "<f8"), ("elbow_vel", "<f8")]
        for j in self.names:
            cols += [(f"pos_{j}", "<f8"), (f"vel_{j}", "<f8"), (f"cmd_in_{j}", "<f8"),
                     (f"cmd_out_{j}", "<f8"), (f"gate_{j}", "<u2")]
        for j in self.setup.joints:
            cols += [(f"target_{j}", "<f8"), (f"action_{j}", "<f8"), (f"mu_{j}", "<f8"),
                     (f"sigma_{j}", "<f8")]
        self._tick_cols = [c for c, _ in cols]
        self._tick_row = np.zeros(1, dtype=np.dtype(cols))
        rec = self.recorder
        self._streams["tick"] = rec.stream("tick", cols, rate_hint_hz=1 / self.cfg.daemon.tick_s)
        n_ch = self.devices.emg.n_channels
        self._streams["emg"] = rec.stream(
            "emg", [("t", "<f8"), ("index", "<i8")]
            + [(f"ch{k + 1}", "<f4") for k in range(n_ch)], rate_hint_hz=2000.0)
        self._streams["imu"] = rec.stream("imu", [("t", "<f8"), ("roll", "<f8")],
                                          rate_hint_hz=75.0)
        self._streams["glove"] = rec.stream(
            "glove", [("t", "<f8")] + [(f"s{k}", "<f4")
                                       for k in range(self.devices.glove.n_sensors)],
            rate_hint_hz=self.cfg.glove.rate_hz)
        log.info("recording to %s", directory)

    def _rel(self, t: float) -> float:
        return t - self._t0

    # -- device tasks ------------------------------------------------------------------------

    async def _supervise(self, name: str, connect: Callable[[], Any],
                         body: Callable[[], Any], close: Callable[[], Any],
                         latch: bool) -> None:
        """Run a device forever: connect, stream, and on failure fault + reconnect."""
        attempt = 0
        health = self.health[name]
        while not self.stop_event.is_set():
            try:
                await connect()
                health.connected = True
                attempt = 0
                await body()
            except asyncio.CancelledError:
                raise
            except Exception as exc:
                kind = getattr(exc, "kind", type(exc).__name__)
                msg = str(exc) or type(exc).__name__
                health.connected = False
                health.last_error = msg
                if latch:
                    self._raise_fault(name, str(kind), msg)
                else:
                    self.warnings[name] = msg
                    log.warning("%s: %s (reconnecting)", name, msg)
                self._event("device_error", device=name, error=str(kind), message=msg)
                with contextlib.suppress(Exception):
                    await close()
                delay = BACKOFF_S[min(attempt, len(BACKOFF_S) - 1)]
                attempt += 1
                health.reconnects += 1
                with contextlib.suppress(TimeoutError):
                    await asyncio.wait_for(self.stop_event.wait(), delay)

    async def _emg_body(self) -> None:
        emg = self.devices.emg
        first = True
        while not self.stop_event.is_set():
            block = await emg.read()
            if first:
                # Streaming again: the fault's condition has gone (it stays latched until
                # an operator clears it).
                for f in self.latch.faults:
                    if f["source"] == "emg":
                        self.latch.condition_cleared("emg", f["kind"])
                first = False
            diff = self.pipeline.process(block.emg)
            inp = self.inputs
            if diff.size:
                inp.emg_diff = float(diff[-1])
                inp.biceps, inp.triceps = self.pipeline.muscles
                inp.emg_t = block.t
            if block.roll is not None and math.isfinite(block.roll):
                inp.roll = float(block.roll)
                inp.roll_t = block.roll_t if block.roll_t is not None else block.t
            if self.recorder is not None:
                n = block.emg.shape[0]
                t = self._rel(block.t) - (np.arange(n)[::-1] / block.rate_hz)
                rows = {"t": t, "index": block.first_index + np.arange(n)}
                for k in range(block.emg.shape[1]):
                    rows[f"ch{k + 1}"] = block.emg[:, k]
                self._streams["emg"].append(rows)
                if block.roll is not None:
                    self._streams["imu"].append({"t": np.array([self._rel(inp.roll_t)]),
                                                 "roll": np.array([inp.roll])})

    async def _glove_body(self) -> None:
        glove = self.devices.glove
        fingers = list(self.cfg.targets.finger_sensors)
        pitch = self.controller.pitch_sensor
        announced = False
        while not self.stop_event.is_set():
            rec = await glove.read()
            if not announced and self.recorder is not None:
                self._buzz("record_start")  # the wearer feels that recording has begun
                announced = True
            self.warnings.pop("glove", None)
            a = rec.angles
            self.inputs.pitch = float(a[pitch]) if a.size > pitch else math.nan
            self.inputs.fingers = (float(np.mean(a[fingers])) if a.size > max(fingers)
                                   else math.nan)
            self.inputs.glove_t = rec.t
            if self.recorder is not None:
                row = {"t": np.array([self._rel(rec.t)])}
                for k in range(a.size):
                    row[f"s{k}"] = a[k:k + 1]
                self._streams["glove"].append(row)

    async def _arm_supervisor(self) -> None:
        """Connects the arm (and reconnects after a failure); the tick does the I/O."""
        attempt = 0
        health = self.health["arm"]
        arm = self.devices.arm
        while not self.stop_event.is_set():
            if not health.connected:
                try:
                    await arm.connect()
                    await arm.torque(True)  # goal = present position first: no jump
                    health.connected = True
                    attempt = 0
                    if any(f["source"] == "arm" and f["kind"] in ("disconnected", "timeout")
                           for f in self.latch.faults):
                        for kind in ("disconnected", "timeout"):
                            self.latch.condition_cleared("arm", kind)
                    log.info("arm connected")
                except asyncio.CancelledError:
                    raise
                except Exception as exc:
                    health.last_error = str(exc)
                    self._raise_fault("arm", str(getattr(exc, "kind", "error")),
                                           str(exc))
                    delay = BACKOFF_S[min(attempt, len(BACKOFF_S) - 1)]
                    attempt += 1
                    health.reconnects += 1
                    with contextlib.suppress(TimeoutError):
                        await asyncio.wait_for(self.stop_event.wait(), delay)
                    continue
            with contextlib.suppress(TimeoutError):
                await asyncio.wait_for(self.stop_event.wait(), 0.05)

    def _raise_fault(self, source: str, kind: str, message: str) -> None:
        was = self.latch.faulted
        self.latch.raise_fault(source, kind, message)
        if not was and self.latch.faulted:
            self._buzz("fault")

    def _buzz(self, pattern: str) -> None:
        """CyberTouch feedback to the wearer (recording start/stop, a fault), if fitted."""
        buzz = getattr(self.devices.glove, "buzz", None)
        if buzz is not None and self.health["glove"].connected:
            try:
                buzz(pattern)
            except Exception as exc:
                log.debug("glove: buzz %s failed: %s", pattern, exc)

    def _arm_missed(self, exc: BaseException) -> bool:
        """A failed arm read. A read that no joint answered in time stops every joint for
        this tick; silence lasting `safety.arm_stale_s` latches a fault and reconnects, as
        for one servo. Any other failure latches at once. True while only missed."""
        if isinstance(exc, TimeoutError) or getattr(exc, "kind", None) == "timeout":
            now = self.clock()
            first = self._silent.setdefault("arm", now)
            self.health["arm"].missed_reads += 1
            if now - first < self.cfg.safety.arm_stale_s:
                log.debug("arm: a read got no reply in time (%s); every joint stops this "
                          "tick", exc or "timeout")
                return True
            self._silent.pop("arm", None)
        self._arm_failed(exc)
        return False

    def _arm_failed(self, exc: BaseException) -> None:
        kind = "timeout" if isinstance(exc, TimeoutError) else getattr(exc, "kind", "error")
        msg = str(exc) or "no reply from the arm"
        self.health["arm"].connected = False
        self.health["arm"].last_error = msg
        self._raise_fault("arm", str(kind), msg)
        self._event("device_error", device="arm", error=str(kind), message=msg)

    # -- the tick ----------------------------------------------------------------------------

    async def _tick_loop(self) -> None:
        cfg = self.cfg
        arm = self.devices.arm
        io_timeout = 0.5 * cfg.daemon.tick_s
        sched = self.tick_sched
        sched.start()
        nan = np.full(len(self.names), math.nan)
        while not self.stop_event.is_set():
            info = await sched.wait()
            self._last_index = info.index
            if self._pending_cfg is not None:
                self._apply_reload()
            switched = self._holding
            if self._pending_mode is not None:
                self._apply_mode()
                switched = True
            arm_io = self.health["arm"].connected and not self._arm_maintenance
            missed = False
            if arm_io:
                try:
                    reading = await asyncio.wait_for(arm.read(), io_timeout)
                except (DeviceError, TimeoutError) as exc:
                    missed = self._arm_missed(exc)
                else:
                    self._silent.pop("arm", None)
                    self._take_reading(reading)
            now = self.clock()  # after the read, so that every age is >= 0
            r = self._reading
            arm_age = (now - r.t) if r is not None else math.inf
            # A missed read leaves every position unknown this tick: the gate stops them all.
            positions = r.positions if r is not None and not missed else nan
            velocities = r.velocities if r is not None else self._velocities
            # A mode switch's tick holds every joint: stop, switch, resume on the next tick.
            c0 = time.perf_counter()
            faulted = self.latch.faulted  # what the gate sees is what the recording says
            out = self.controller.tick(now, positions, velocities, arm_age, self.inputs,
                                       faulted, hold=switched)
            self.control_time.add(time.perf_counter() - c0)
            cmd = np.asarray(out.gate.out)
            if arm_io and self.health["arm"].connected:
                try:
                    await asyncio.wait_for(arm.command(cmd), io_timeout)
                except (DeviceError, TimeoutError) as exc:
                    self._arm_failed(exc)
                else:
                    # EMG sample -> servo command: the newest sample this command used.
                    self.latency.add(self.clock() - self.inputs.emg_t)
            self._last_out = cmd
            np.maximum(self._max_cmd, np.abs(cmd), out=self._max_cmd)
            if self.recorder is not None:
                self._record_tick(info, now, positions, velocities, arm_age, out, faulted)
            sched.done()
            if self._snapshot_wanted is not None:
                fut, self._snapshot_wanted = self._snapshot_wanted, None
                if not fut.done():
                    fut.set_result(self._snapshot())
            # systemd's watchdog is fed from the control loop itself, so a hung loop is
            # noticed and the service restarted.
            beat = self.clock()
            self.watchdog.beat(beat)
            self.watchdog.maybe_ping(beat)
            if not self._ready_sent and all(h.connected for h in self.health.values()):
                self._ready_sent = True
                self.notifier.ready(f"mode {self.controller.mode}")
                log.info("ready: devices answer, first tick done (mode %s)",
                         self.controller.mode)

    def _take_reading(self, reading: ArmReading) -> None:
        self._reading = reading
        seen = set()
        for f in reading.faults:
            if f.warning:  # shown and recorded; motion continues
                key = f"{f.source} {f.kind}"
                if f.active and key not in self.warnings:
                    log.warning("%s: %s", f.source, f.message)
                    self._event("warning", source=f.source, kind=f.kind, message=f.message)
                if f.active:
                    self.warnings[key] = f.message
                else:
                    self.warnings.pop(key, None)
                continue
            seen.add((f.source, f.kind))
            if f.kind == "timeout" and f.source != "arm":
                # One servo missing one reply: its position is unknown this tick, so the gate
                # stops that joint at once. Silence that lasts as long as stale feedback
                # (safety.arm_stale_s) latches a fault like any other.
                if f.active:
                    first = self._silent.setdefault(f.source, reading.t)
                    if reading.t - first < self.cfg.safety.arm_stale_s:
                        continue
                else:
                    self._silent.pop(f.source, None)
            if f.active:
                self._raise_fault(f.source, f.kind, f.message)
            else:
                self.latch.condition_cleared(f.source, f.kind)
        # Device faults no longer reported are gone from the device.
        for f in self.latch.faults:
            if f["source"].startswith("arm.") and (f["source"], f["kind"]) not in seen:
                self.latch.condition_cleared(f["source"], f["kind"])

    def _record_tick(self, info: Any, now: float, positions: np.ndarray,
                     velocities: np.ndarray, arm_age: float, out: Any, faulted: bool) -> None:
        row = self._tick_row
        c = self.controller
        row["t"] = self._rel(now)
        row["index"] = info.index
        row["lateness_s"] = info.lateness_s
        row["mode"] = MODE_CODE[c.mode]
        row["faulted"] = faulted
        row["arm_age_s"] = arm_age
        row["emg_age_s"] = out.emg_age_s
        row["emg_diff"] = self.inputs.emg_diff
        row["elbow"] = positions[c.elbow]
        row["elbow_vel"] = velocities[c.elbow]
        for k, j in enumerate(self.names):
            row[f"pos_{j}"] = positions[k]
            row[f"vel_{j}"] = velocities[k]
            row[f"cmd_in_{j}"] = out.commands_in[k]
            row[f"cmd_out_{j}"] = out.gate.out[k]
            row[f"gate_{j}"] = int(out.gate.reasons[k])
        for k, j in enumerate(self.setup.joints):
            row[f"target_{j}"] = out.targets[k]
            row[f"action_{j}"] = out.actions[k]
            row[f"mu_{j}"] = c.mu[k]
            row[f"sigma_{j}"] = c.sigma[k]
        self._streams["tick"].append(row.copy())

    async def _hold_loop(self) -> None:
        sched = self.hold_sched
        sched.start()
        while not self.stop_event.is_set():
            await sched.wait()
            self.controller.draw_actions()
            sched.done()

    # -- modes, faults, reload ---------------------------------------------------------------

    async def request_mode(self, mode: Mode) -> dict[str, Any]:
        """Stop, switch, resume; the reply says applied, superseded, busy or refused."""
        return await self.modes.request(mode)

    async def _switch_to(self, mode: Mode) -> dict[str, Any]:
        """Prepare off the loop while every joint holds, then hand the switch to the tick."""
        self._holding = True
        self._switch_state = "loading"
        try:
            bank = None
            if mode is not Mode.RECORD and self.controller.bank is None:
                try:
                    bank = await run_detached(self._read_bank, mode, timeout_s=FILE_TIMEOUT_S,
                                              name="bento-lfd-weights")
                except StartupError as exc:
                    raise SwitchRefused(str(exc)) from None
                except OffloadTimeout:
                    raise SwitchRefused(f"{self.weights_path}: not read within "
                                        f"{FILE_TIMEOUT_S:g} s (slow or blocked storage); "
                                        f"the mode stays {self.controller.mode}") from None
                except (OSError, ValueError) as exc:
                    raise SwitchRefused(f"{self.weights_path}: {exc}") from None
            fut: asyncio.Future[dict[str, Any]] = asyncio.get_running_loop().create_future()
            self._pending_mode = (mode, bank, fut)
            self._switch_state = "pending"
            return await fut
        finally:
            self._holding = False
            if self._switch_state != "applied":
                self._pending_mode = None
            self._switch_state = ""

    def _withdraw_switch(self) -> bool:
        if self._switch_state == "applied":
            return False
        self._pending_mode = None
        return True

    def _apply_mode(self) -> None:
        """At a tick boundary: the prepared switch, in memory only."""
        assert self._pending_mode is not None
        mode, bank, fut = self._pending_mode
        self._pending_mode = None
        old = self.controller.mode
        try:
            self.controller.set_mode(mode, bank)
        except ValueError as exc:
            fut.set_exception(SwitchRefused(str(exc)))
            return
        self._switch_state = "applied"
        self.gate.reset()
        self._event("mode", old=str(old), new=str(mode))
        log.info("mode %s -> %s", old, mode)
        self.notifier.status(f"mode {mode}")
        fut.set_result(reply("applied", mode, previous=str(old)))

    async def _handle_mode(self, request: dict[str, Any]) -> dict[str, Any]:
        try:
            mode = Mode(request.get("mode"))
        except (ValueError, TypeError):
            return {"ok": False, "result": "refused",
                    "error": "mode must be one of record, learn, deploy"}
        return await self.request_mode(mode)

    async def _handle_clear(self, request: dict[str, Any]) -> dict[str, Any]:
        arm = self.devices.arm
        servo_faults = [f for f in self.latch.faults
                        if f["latched"] and f["source"].startswith("arm.")]
        reset = getattr(arm, "clear_faults", None)
        if servo_faults and reset is not None and self.health["arm"].connected:
            # A servo's own alarm (e.g. a Dynamixel overload shutdown) persists until the
            # driver resets it; then let a fresh reading show whether the cause has gone.
            # The tick leaves the bus alone meanwhile (motion is stopped: faulted).
            self._arm_maintenance = True
            try:
                await asyncio.wait_for(reset(), 5.0)
            except (DeviceError, TimeoutError) as exc:
                log.error("arm: could not reset servo faults: %s", exc)
            finally:
                self._arm_maintenance = False
            await asyncio.sleep(3 * self.cfg.daemon.tick_s)
        cleared = self.latch.clear()
        if not self.latch.faulted:
            self.gate.reset()
        self._event("faults_cleared", cleared=[f"{s} {k}" for s, k in cleared])
        return {"cleared": [{"source": s, "kind": k} for s, k in cleared],
                "faulted": self.latch.faulted}

    def reload(self) -> None:
        """SIGHUP: read the file off the loop; apply what can change safely at a tick
        boundary, refuse the rest, keep running. A SIGHUP during a reload reads again."""
        if self._reload_task is not None and not self._reload_task.done():
            self._reload_again = True
            return
        self._reload_task = asyncio.get_running_loop().create_task(self._reload(),
                                                                   name="reload")

    async def _reload(self) -> None:
        self.notifier.reloading()
        try:
            again = True
            while again and not self.stop_event.is_set():
                self._reload_again = False
                await self._reload_once()
                again = self._reload_again
        finally:
            self.notifier.ready()

    async def _reload_once(self) -> None:
        path = self.options.config_path
        try:
            # Reading, validating and comparing with the running configuration are all
            # work for the thread (the running one is immutable; reloads never overlap).
            self._pending_cfg = await run_detached(_read_for_reload, path, self.cfg,
                                                   timeout_s=FILE_TIMEOUT_S,
                                                   name="bento-lfd-config")
            return
        except ConfigError as exc:
            why = str(exc)
        except OffloadTimeout:
            why = f"{path}: not read within {FILE_TIMEOUT_S:g} s (slow or blocked storage)"
        log.error("reload refused, configuration unchanged: %s", why)
        self._event("reload_refused", error=why)

    def _apply_reload(self) -> None:
        """At a tick boundary: the validated configuration, in memory only."""
        assert self._pending_cfg is not None
        cfg, refused = self._pending_cfg
        self._pending_cfg = None
        for key, why in refused:
            log.warning("reload: %s not applied (%s); the running value stays", key, why)
        changed = cfg != self.cfg
        if changed:
            self.cfg = cfg
            self.controller.cfg = cfg
            self.gate.limits = GateLimits.from_config(cfg)
            if hasattr(self.devices.glove, "target_stale_s"):
                # A CyberTouch buzz pauses the glove's stream within this bound.
                self.devices.glove.target_stale_s = cfg.safety.target_stale_s
            logging.getLogger("bento_lfd").setLevel(cfg.daemon.log_level.upper())
            log.info("reload applied")
        if changed or refused:
            self._event("reload", changed=changed,
                        refused=[{"key": k, "why": w} for k, w in refused])

    def _event(self, kind: str, **data: Any) -> None:
        self.events(kind, **data)

    def _write_event(self, kind: str, when: float, data: dict[str, Any]) -> None:
        if self.recorder is not None:
            self.recorder.event(kind, t=self._rel(when), **data)

    # -- status ------------------------------------------------------------------------------

    def status(self) -> dict[str, Any]:
        c = self.controller
        joints = {}
        for k, j in enumerate(self.names):
            joints[j] = {"position": float(self._reading.positions[k]) if self._reading
                         else None, "command": float(self._last_out[k]),
                         "limit": list(self.cfg.joint_limits(j))}
        now = self.clock()
        return {
            "mode": str(c.mode), "uptime_s": now - self._started, "pid": os.getpid(),
            "version": self._version,
            "joints": joints,
            "emg": {"biceps": self.inputs.biceps, "triceps": self.inputs.triceps,
                    "diff": self.inputs.emg_diff,
                    "age_ms": (now - self.inputs.emg_t) * 1e3
                    if math.isfinite(self.inputs.emg_t) else None,
                    "channels": self._emg_channels()},
            "ticks": {**self.tick_sched.stats().as_dict(),
                      "emg_to_command": self.latency.as_dict()},
            "faults": self.latch.faults, "faulted": self.latch.faulted,
            "warnings": dict(self.warnings),
            "devices": {k: {"connected": h.connected, "last_error": h.last_error,
                            "reconnects": h.reconnects, "missed_reads": h.missed_reads}
                        for k, h in self.health.items()},
            "learning": {"updates": c.updates, "weights": str(self.weights_path),
                         "checkpoint": self._checkpoint_status(now)},
            "mode_switch": self._switch_state or None,
            "recording": ({"directory": str(self.recording_dir), **self.recorder.stats()}
                          if self.recorder is not None else None),
        }

    def _emg_channels(self) -> dict[str, dict[str, Any]]:
        """Per used slot: smoothed |EMG| (V), its calibration and the normalised level, so
        that a wrong gain or a loose electrode shows."""
        p = self.pipeline
        raw, levels, norm = p.state, p.levels, p.normalisation
        out = {}
        for role, slots in (("biceps", self.cfg.emg.biceps), ("triceps", self.cfg.emg.triceps)):
            for slot in slots:
                k = slot - 1
                out[str(slot)] = {"role": role, "raw_v": float(raw[k]),
                                  "rest_v": float(norm.rest[k]), "mvc_v": float(norm.mvc[k]),
                                  "level": float(levels[k])}
        return out

    def _checkpoint_status(self, now: float) -> dict[str, Any] | None:
        ck = self._checkpoint
        if ck["at"] is None and ck["error"] is None:
            return None
        return {"path": ck["path"], "updates": ck["updates"], "error": ck["error"],
                "age_s": None if ck["at"] is None else now - ck["at"]}

    async def _watchdog_loop(self) -> None:
        last_status = -math.inf
        stalled = False
        while not self.stop_event.is_set():
            now = self.clock()
            beat = self.watchdog.last_beat
            if beat is not None and now - beat > 0.5 and not stalled:
                stalled = True
                log.error("control loop stalled for %.0f ms", (now - beat) * 1e3)
            elif beat is not None and now - beat <= 0.5:
                stalled = False
            if now - last_status > 5.0:
                last_status = now
                s = self.tick_sched.stats().as_dict()
                self.notifier.status(f"mode {self.controller.mode}, {s.get('ticks', 0)} ticks,"
                                     f" faulted={self.latch.faulted}")
            with contextlib.suppress(TimeoutError):
                await asyncio.wait_for(self.stop_event.wait(), 0.1)

    # -- run ---------------------------------------------------------------------------------

    def request_stop(self) -> None:
        self.stop_event.set()

    async def run(self) -> RunSummary:
        t_start = self.clock()
        loop = asyncio.get_running_loop()
        emg_warm_up()
        learner_warm_up()
        self._t0 = self.clock()  # the session clock: t columns and events count from here
        self._load_bank_for(self.options.mode)
        if self.options.mode is Mode.RECORD:
            self.controller.set_mode(Mode.RECORD)
        self._open_recording()
        sock = resolve_socket_path(self.cfg.daemon.status_socket, state_dir(self.cfg))
        sock.parent.mkdir(parents=True, exist_ok=True)
        self.status_path = sock
        self._status_server = StatusServer(sock, self.status,
                                           {"mode": self._handle_mode,
                                            "clear_faults": self._handle_clear})
        for msg in apply_realtime(self.cfg.daemon.realtime_priority,
                                  self.cfg.daemon.lock_memory):
            self.errors.append(msg)
        installed = []
        for sig, handler in ((signal.SIGTERM, self.request_stop),
                             (signal.SIGINT, self.request_stop), (signal.SIGHUP, self.reload)):
            with contextlib.suppress(NotImplementedError, RuntimeError, ValueError):
                loop.add_signal_handler(sig, handler)
                installed.append(sig)
        try:
            await self._status_server.start()
        except StatusServerError as exc:
            raise StartupError(str(exc)) from None
        switch_interval = shorten_gil_switch()
        try:
            freeze_gc()
            d = self.devices
            async with asyncio.TaskGroup() as tg:
                tick = tg.create_task(self._tick_loop(), name="tick")
                others = [
                    tg.create_task(self._supervise("emg", d.emg.connect, self._emg_body,
                                                   d.emg.close, latch=True), name="emg"),
                    tg.create_task(self._supervise("glove", d.glove.connect, self._glove_body,
                                                   d.glove.close, latch=False), name="glove"),
                    tg.create_task(self._arm_supervisor(), name="arm"),
                    tg.create_task(self._hold_loop(), name="hold"),
                    tg.create_task(self._watchdog_loop(), name="watchdog"),
                ]
                if self.options.duration_s is not None:
                    others.append(tg.create_task(self._timer(self.options.duration_s)))
                if self.cfg.policy.checkpoint_s > 0:
                    others.append(tg.create_task(
                        self._checkpoint_loop(self.cfg.policy.checkpoint_s), name="checkpoint"))
                await tick
                for t in others:
                    t.cancel()
        except* Exception as group:  # a bug in the control path: stop motion, exit 1
            for exc in group.exceptions:
                log.error("control loop failed: %s: %s", type(exc).__name__, exc,
                          exc_info=exc if log.isEnabledFor(logging.DEBUG) else None)
                self.errors.append(f"{type(exc).__name__}: {exc}")
            self.exit_code = 1
        finally:
            self.stop_event.set()
            await self._shutdown()
            sys.setswitchinterval(switch_interval)
            for sig in installed:
                loop.remove_signal_handler(sig)
        ticks = self.tick_sched.stats().as_dict()
        ticks["emg_to_command"] = self.latency.as_dict()
        ticks["control"] = self.control_time.as_dict()
        ticks["arm_missed_reads"] = self.health["arm"].missed_reads
        return RunSummary(self.exit_code, str(self.controller.mode), ticks, self.latch.faults,
                          {j: float(self._max_cmd[k]) for k, j in enumerate(self.names)},
                          self.controller.updates, self._weights_saved,
                          str(self.recording_dir) if self.recording_dir else None,
                          self.clock() - t_start, self.errors)

    def _snapshot(self) -> Any:
        """A copy of the online learners (learning goes on in the original)."""
        bank = self.setup.new_bank()
        bank.load_arrays(self.controller.bank.arrays(self.setup.params))
        return bank

    async def _snapshot_after_a_tick(self) -> Any:
        """The snapshot, taken by the tick loop just after a tick, the furthest from the next
        deadline (it costs up to a millisecond); directly once the ticks have stopped."""
        if self.stop_event.is_set():
            return self._snapshot()
        fut: asyncio.Future[Any] = asyncio.get_running_loop().create_future()
        self._snapshot_wanted = fut
        try:
            return await asyncio.wait_for(asyncio.shield(fut), 5 * self.cfg.daemon.tick_s)
        except TimeoutError:  # the ticks ended meanwhile
            self._snapshot_wanted = None
            return self._snapshot()

    async def _save_weights(self) -> str | None:
        """A snapshot of the online learners, written atomically off the loop; the error
        text, or None once written."""
        c = self.controller
        if c.bank is None:
            return "no learners"
        bank = await self._snapshot_after_a_tick()
        training = {"online": True, "updates": c.updates, "mode": str(c.mode)}
        try:
            await run_detached(learners.save, self.weights_path, self.setup, bank, training,
                               timeout_s=FILE_TIMEOUT_S, name="bento-lfd-checkpoint")
        except (OSError, ValueError, OffloadTimeout) as exc:
            log.error("%s: weights not saved: %s", self.weights_path, exc)
            self._checkpoint["error"] = str(exc)
            return str(exc) or type(exc).__name__
        self._checkpoint.update(path=str(self.weights_path), at=self.clock(),
                                updates=c.updates, error=None)
        return None

    async def _checkpoint_loop(self, every_s: float) -> None:
        """Online learning survives SIGKILL, a crash or a power cut, up to `every_s`."""
        while not self.stop_event.is_set():
            with contextlib.suppress(TimeoutError):
                await asyncio.wait_for(self.stop_event.wait(), every_s)
            if self.stop_event.is_set():
                return  # shutdown saves the final weights
            if (self.controller.updates > self._checkpoint["updates"]
                    and await self._save_weights() is None):
                self._event("checkpoint", path=str(self.weights_path),
                            updates=self.controller.updates)

    def _record_stop(self, stop: str) -> None:
        """The stop sent at shutdown, as the recording's last tick row: zero commands,
        and in events.jsonl what was sent and whether it succeeded."""
        row = self._tick_row
        row["t"] = self._rel(self.clock())
        row["index"] = self._last_index + 1
        row["lateness_s"] = math.nan
        row["faulted"] = self.latch.faulted
        for j in self.names:
            row[f"cmd_in_{j}"] = 0.0
            row[f"cmd_out_{j}"] = 0.0
        for j in self.setup.joints:
            row[f"action_{j}"] = 0.0
        self._streams["tick"].append(row.copy())

    async def _timer(self, seconds: float) -> None:
        with contextlib.suppress(TimeoutError):
            await asyncio.wait_for(self.stop_event.wait(), seconds)
        self.stop_event.set()

    async def _shutdown(self) -> None:
        """Stop motion first, then everything else; bounded so the whole takes < 1 s."""
        self.notifier.stopping()
        await self.modes.close()
        arm = self.devices.arm
        stop = "not connected: nothing sent (the servos stop by themselves)"
        if self.health["arm"].connected:
            try:
                await asyncio.wait_for(arm.hold(), 0.25)
                stop = "hold"
                if self.cfg.safety.on_stop == "torque_off":
                    await asyncio.wait_for(arm.torque(False), 0.25)
                    stop = "hold, torque off"
            except (DeviceError, TimeoutError) as exc:
                log.error("could not stop the arm cleanly: %s", exc)
                stop = f"failed: {exc or 'no reply in time'}"
        self._last_out = np.zeros(len(self.names))
        if self.recorder is not None:
            self._record_stop(stop)
            self._buzz("record_stop")
            await asyncio.sleep(0)  # let the buzz command go out before the port closes
        for dev in (self.devices.emg, self.devices.glove, arm):
            with contextlib.suppress(Exception):
                await asyncio.wait_for(dev.close(), 0.2)
        if self.controller.updates > 0 and self.controller.bank is not None:
            error = await self._save_weights()
            if error is None:
                self._weights_saved = str(self.weights_path)
                log.info("online-learned weights saved to %s", self.weights_path)
            else:
                self.errors.append(f"weights not saved: {error}")
        if self.recorder is not None:
            self._event("stop", exit_code=self.exit_code, arm=stop)
            self.events.flush()
            await asyncio.to_thread(self.recorder.close)
        if self._status_server is not None:
            await self._status_server.close()
        self.notifier.close()
