"""Every device driver the configuration can name, in one table.

A driver is one `DriverEntry`: the config section it serves (`arm`, `emg`, `glove`) and its
name there (the section's `driver` key), how to build it from the configuration, how to probe
the hardware, the wire-level simulator `bento-lfd simulate SECTION` serves for it, and the
driver's own rules for its keys. `build_devices`, `bento-lfd probe`, `bento-lfd simulate` and
config validation read this table; nothing else branches on driver names.

Entries import their driver lazily, so a daemon configured for hardware imports no simulator
code (tests/daemon/devices/test_registry.py checks `sys.modules`). A new driver is a new
package under `drivers/` plus one `register(DriverEntry(...))` here (or from a plugin or a
test).
"""

from __future__ import annotations

import functools
from collections.abc import Awaitable, Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

from drivers.base import ArmDriver, EmgDriver, GloveDriver

if TYPE_CHECKING:
    from daemon.config import Config

SECTIONS = ("arm", "emg", "glove")


class DeviceConfigError(ValueError):
    """A device the configuration names cannot be built (the message names the key)."""


@dataclass(frozen=True)
class SimulateRequest:
    """What `bento-lfd simulate SECTION` passes a simulator: the virtual person's seed and
    an optional stable symlink for a pty."""

    seed: int = 0
    link: str | None = None


@dataclass
class Devices:
    arm: ArmDriver
    emg: EmgDriver
    glove: GloveDriver


class BuildContext:
    """What an entry's `build` gets: the configuration, the simulated person's seed and (for
    the in-process simulated drivers, which share one person) the simulated trio, made once."""

    def __init__(self, cfg: Config, seed: int = 0) -> None:
        self.cfg = cfg
        self.seed = seed
        self._fakes: tuple[Any, Any, Any] | None = None

    def fakes(self) -> tuple[Any, Any, Any]:
        if self._fakes is None:
            from daemon.devices.simulated import in_process_devices

            self._fakes = in_process_devices(self.cfg, self.seed)
        return self._fakes


Build = Callable[[BuildContext], Any]
Probe = Callable[["Config"], Awaitable[dict[str, Any]]]
Simulate = Callable[["Config", SimulateRequest], int]
Check = Callable[["Config"], None]


@dataclass(frozen=True)
class DriverEntry:
    """One driver. `check` raises `ValueError("KEY: problem")` for a bad value of the
    driver's own keys; `probe` is None for an in-process simulated device."""

    section: str
    name: str
    summary: str
    build: Build
    simulate: Simulate
    probe: Probe | None = None
    check: Check | None = None

    @property
    def simulated(self) -> bool:
        return self.probe is None


_REGISTRY: dict[tuple[str, str], DriverEntry] = {}


def register(entry: DriverEntry, *, replace: bool = False) -> DriverEntry:
    """Add a driver; refuses a second entry under the same section and name unless
    `replace`."""
    if entry.section not in SECTIONS:
        raise ValueError(f"driver {entry.name!r}: section must be one of {SECTIONS}, "
                         f"got {entry.section!r}")
    key = (entry.section, entry.name)
    if key in _REGISTRY and not replace:
        raise ValueError(f"{entry.section}.driver = {entry.name!r} is registered already")
    _REGISTRY[key] = entry
    return entry


def unregister(section: str, name: str) -> None:
    _REGISTRY.pop((section, name), None)


def names(section: str) -> tuple[str, ...]:
    """The driver names `[section] driver` may take, in registration order."""
    return tuple(n for s, n in _REGISTRY if s == section)


def entry(section: str, name: str) -> DriverEntry:
    try:
        return _REGISTRY[(section, name)]
    except KeyError:
        raise DeviceConfigError(f"{section}.driver: no driver {name!r} (known: "
                                f"{', '.join(names(section))})") from None


def configured(cfg: Config) -> dict[str, DriverEntry]:
    """The entry each section of `cfg` names."""
    return {s: entry(s, getattr(cfg, s).driver) for s in SECTIONS}


def check(cfg: Config) -> None:
    """The configured drivers' own rules (config validation calls this)."""
    for e in configured(cfg).values():
        if e.check is not None:
            e.check(cfg)


def build(section: str, cfg: Config, seed: int = 0) -> Any:
    """The one configured device of `section`."""
    return configured(cfg)[section].build(BuildContext(cfg, seed))


def build_devices(cfg: Config, seed: int = 0) -> Devices:
    """The configured devices; "sim" gives in-process simulated devices (fed by one virtual
    person of `seed`)."""
    ctx = BuildContext(cfg, seed)
    built = {s: e.build(ctx) for s, e in configured(cfg).items()}
    return Devices(**built)


async def probe_report(cfg: Config) -> dict[str, dict[str, Any]]:
    """What answers on each configured device; a probe reports, it does not crash."""
    report: dict[str, dict[str, Any]] = {}
    for section, e in configured(cfg).items():
        if e.probe is None:
            report[section] = {"driver": e.name, "note": "simulated in process"}
            continue
        try:
            report[section] = {"driver": e.name, **await e.probe(cfg)}
        except Exception as exc:
            report[section] = {"driver": e.name, "error": str(exc)}
    return report


def simulate(section: str, cfg: Config, request: SimulateRequest) -> int:
    """Serve the configured `section` driver's wire-level simulator until SIGINT/SIGTERM."""
    return configured(cfg)[section].simulate(cfg, request)


# -- the built-in drivers ---------------------------------------------------------------------
# Each builder, probe and simulator imports its driver when called, never at import time.


def _fake(index: int, ctx: BuildContext) -> Any:
    return ctx.fakes()[index]


def _dynamixel_arm(ctx: BuildContext) -> Any:
    from drivers.dynamixel.arm import BentoArm

    cfg = ctx.cfg
    a = cfg.arm
    return BentoArm.from_config(a, max_velocity=cfg.safety.max_velocity, retries=a.retries,
                                margin_s=a.timeout_margin_s, watchdog_s=a.watchdog_s,
                                lookahead_s=a.lookahead_s,
                                temperature_warning_c=a.temperature_warning_c,
                                temperature_error_c=a.temperature_error_c)


async def _probe_dynamixel(cfg: Config) -> dict[str, Any]:
    from drivers.dynamixel.arm import probe

    a = cfg.arm
    ids = [a.joints.get(n).id for n in a.joints.names()]
    try:
        servos = await probe(a.port, a.baud, a.protocol, ids)
    except Exception as exc:
        servos = [{"error": str(exc)}]
    return {"port": a.port, "baud": a.baud, "protocol": a.protocol, "servos": servos}


def _simulate_servo_bus(cfg: Config, request: SimulateRequest) -> int:
    from drivers.sim.dynamixel import servo_bus

    argv = ["--protocol", str(cfg.arm.protocol), "--baud", str(cfg.arm.baud)]
    if request.link:
        argv += ["--link", request.link]
    return servo_bus.main(argv)


def _canopen_arm(ctx: BuildContext) -> Any:
    from drivers.canopen.driver import CanArm

    try:
        return CanArm.from_config(ctx.cfg.arm, max_velocity=ctx.cfg.safety.max_velocity)
    except ValueError as exc:
        raise DeviceConfigError(f"arm: {exc}") from None


async def _probe_canopen(cfg: Config) -> dict[str, Any]:
    from drivers.canopen.driver import probe

    a = cfg.arm
    nodes = [a.joints.get(n).id for n in a.joints.names()]
    try:
        report = await probe(a.can_interface, a.can_channel, nodes,
                             bitrate=a.can_bitrate if a.can_interface != "socketcan" else None,
                             sdo_timeout_s=a.sdo_timeout_s)
    except Exception as exc:
        return {"channel": a.can_channel, "error": str(exc)}
    for node, name in zip(report.get("nodes", []), a.joints.names(), strict=False):
        node["joint"] = name
    return report


def _simulate_can_drives(cfg: Config, request: SimulateRequest) -> int:
    from daemon.devices.simulated import serve_can_drives

    return serve_can_drives(cfg)


def _trigno(ctx: BuildContext) -> Any:
    from drivers.trigno.driver import TrignoEmg
    from policy.roll import estimator_for

    e = ctx.cfg.emg
    roll = functools.partial(estimator_for, axis=tuple(e.forearm_axis),
                             time_constant_s=e.roll_time_constant_s)
    # Every slot the daemon uses must hold a paired, active sensor (checked at connect).
    slots = {**dict.fromkeys(e.biceps, "emg.biceps"), **dict.fromkeys(e.triceps, "emg.triceps"),
             e.wrist_imu: "emg.wrist_imu"}
    return TrignoEmg(e.host, e.command_port, e.emg_port, e.aux_port, port_set=e.port_set,
                     wrist_imu=e.wrist_imu, slots=slots, roll_factory=roll,
                     stale_timeout_s=e.stale_timeout_s)


async def _probe_trigno(cfg: Config) -> dict[str, Any]:
    from drivers.trigno.driver import probe

    e = cfg.emg
    try:
        return {"host": e.host, **await probe(e.host, e.command_port, e.emg_port, e.aux_port,
                                              port_set=e.port_set)}
    except Exception as exc:
        return {"host": e.host, "error": str(exc)}


def _simulate_trigno(cfg: Config, request: SimulateRequest) -> int:
    from drivers.sim.trigno import server

    e = cfg.emg
    argv = ["--seed", str(request.seed), "--host", e.host,
            "--command-port", str(e.command_port), "--emg-port", str(e.emg_port),
            "--aux-port", str(e.aux_port), "--port-set", e.port_set,
            "--wrist-imu", str(e.wrist_imu),
            "--biceps", ",".join(map(str, e.biceps)),
            "--triceps", ",".join(map(str, e.triceps))]
    return server.main(argv)


def _cyberglove(ctx: BuildContext) -> Any:
    from drivers.cyberglove.calibration import CalibrationError
    from drivers.cyberglove.driver import CyberGlove

    cfg = ctx.cfg
    g = cfg.glove
    try:
        return CyberGlove(g.port, g.baud, n_sensors=g.sensors, rate_hz=g.rate_hz,
                          calibration=g.calibration,
                          target_stale_s=cfg.safety.target_stale_s)  # bounds a buzz's pause
    except CalibrationError as exc:
        raise DeviceConfigError(f"glove.calibration: {exc}") from None


async def _probe_cyberglove(cfg: Config) -> dict[str, Any]:
    from drivers.cyberglove.driver import probe

    try:
        return {"port": cfg.glove.port, **await probe(cfg.glove.port, cfg.glove.baud)}
    except Exception as exc:
        return {"port": cfg.glove.port, "error": str(exc)}


def _simulate_glove(cfg: Config, request: SimulateRequest) -> int:
    from daemon.devices.simulated import person_for
    from drivers.sim.cyberglove import glove

    argv = ["--sensors", str(cfg.glove.sensors), "--rate", str(cfg.glove.rate_hz),
            "--seed", str(request.seed)]
    if request.link:
        argv += ["--link", request.link]
    return glove.main(argv, person=person_for(cfg, request.seed))


for _entry in (
    DriverEntry("arm", "sim", "the Bento Arm simulated in process",
                functools.partial(_fake, 0), _simulate_servo_bus),
    DriverEntry("arm", "dynamixel", "the Bento Arm's Dynamixel MX servos (Protocol 1.0/2.0)",
                _dynamixel_arm, _simulate_servo_bus, _probe_dynamixel),
    DriverEntry("arm", "canopen", "CiA 402 drives on a CANopen bus",
                _canopen_arm, _simulate_can_drives, _probe_canopen),
    DriverEntry("emg", "sim", "Trigno EMG and IMU simulated in process",
                functools.partial(_fake, 1), _simulate_trigno),
    DriverEntry("emg", "trigno", "Delsys Trigno base station (SDK over TCP)",
                _trigno, _simulate_trigno, _probe_trigno),
    DriverEntry("glove", "sim", "CyberGlove simulated in process",
                functools.partial(_fake, 2), _simulate_glove),
    DriverEntry("glove", "cyberglove", "CyberGlove II/III (serial)",
                _cyberglove, _simulate_glove, _probe_cyberglove),
):
    register(_entry)
del _entry

__all__ = ["SECTIONS", "BuildContext", "DeviceConfigError", "Devices", "DriverEntry",
           "SimulateRequest", "build", "build_devices", "check", "configured", "entry",
           "names", "probe_report", "register", "simulate", "unregister"]
