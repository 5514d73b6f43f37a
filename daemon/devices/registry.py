"""Every device driver the configuration can name, in one table.

A driver is one `DriverEntry`: the config section it serves (`arm`, `emg`, `glove`) and its
name there (the section's `driver` key), how to build it from the configuration, how to probe
the hardware, the wire-level simulator `bento-lfd simulate SECTION` serves for it, and the
driver's own rules for its keys. `build_devices`, `bento-lfd probe`, `bento-lfd simulate` and
config validation read this table; nothing else branches on driver names.

An entry names its functions as `"module:function"` (the syntax of Python entry points) and
they are imported when first called: the registry itself imports nothing of the daemon, the
configuration can ask it for driver names and rules without importing any driver, and a daemon
configured for hardware imports no simulator code (tests/daemon/devices/test_registry.py
checks `sys.modules`). The built-in drivers' functions are in `daemon/devices/builders.py`. A
new driver is a new package under `drivers/` plus one `register(DriverEntry(...))` (here, or
from a plugin or a test, which may pass the functions themselves).
"""

from __future__ import annotations

import importlib
from collections.abc import Awaitable, Callable
from dataclasses import dataclass
from typing import Any

from drivers.base import ArmDriver, EmgDriver, GloveDriver

# A `daemon.config.Config`; the registry reads only `cfg.<section>.driver` and hands `cfg` on
# (typed loosely so the configuration, which asks the registry, is not imported by it).
Config = Any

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
            in_process_devices = resolve("daemon.devices.simulated:in_process_devices")
            self._fakes = in_process_devices(self.cfg, self.seed)
        return self._fakes


Build = Callable[[BuildContext], Any]
Probe = Callable[[Config], Awaitable[dict[str, Any]]]
Simulate = Callable[[Config, SimulateRequest], int]
Check = Callable[[Config], None]
Ref = str | Callable[..., Any]  # "module:function", or the function itself


def resolve(ref: Ref) -> Callable[..., Any]:
    """The function `ref` names ("package.module:function"), imported now."""
    if callable(ref):
        return ref
    module, _, name = ref.partition(":")
    return getattr(importlib.import_module(module), name)


@dataclass(frozen=True)
class DriverEntry:
    """One driver. `check` raises `ValueError("KEY: problem")` for a bad value of the
    driver's own keys; `probe` is None for an in-process simulated device."""

    section: str
    name: str
    summary: str
    build: Ref      # Build
    simulate: Ref   # Simulate
    probe: Ref | None = None  # Probe
    check: Ref | None = None  # Check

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
            resolve(e.check)(cfg)


def build(section: str, cfg: Config, seed: int = 0) -> Any:
    """The one configured device of `section`."""
    return resolve(configured(cfg)[section].build)(BuildContext(cfg, seed))


def build_devices(cfg: Config, seed: int = 0) -> Devices:
    """The configured devices; "sim" gives in-process simulated devices (fed by one virtual
    person of `seed`)."""
    ctx = BuildContext(cfg, seed)
    built = {s: resolve(e.build)(ctx) for s, e in configured(cfg).items()}
    return Devices(**built)


async def probe_report(cfg: Config) -> dict[str, dict[str, Any]]:
    """What answers on each configured device; a probe reports, it does not crash."""
    report: dict[str, dict[str, Any]] = {}
    for section, e in configured(cfg).items():
        if e.probe is None:
            report[section] = {"driver": e.name, "note": "simulated in process"}
            continue
        try:
            report[section] = {"driver": e.name, **await resolve(e.probe)(cfg)}
        except Exception as exc:
            report[section] = {"driver": e.name, "error": str(exc)}
    return report


def simulate(section: str, cfg: Config, request: SimulateRequest) -> int:
    """Serve the configured `section` driver's wire-level simulator until SIGINT/SIGTERM."""
    return resolve(configured(cfg)[section].simulate)(cfg, request)



# -- the built-in drivers ---------------------------------------------------------------------


def _builtin(section: str, name: str, summary: str, build: str, simulate: str,
             probe: str | None, check: str) -> DriverEntry:
    """An entry whose functions are in daemon/devices/builders.py."""
    def ref(fn: str | None) -> str | None:
        return None if fn is None else f"daemon.devices.builders:{fn}"

    return DriverEntry(section, name, summary, ref(build), ref(simulate), ref(probe), ref(check))


for _entry in (
    #        section  name          summary
    #        build            simulate               probe               check
    _builtin("arm", "sim", "the Bento Arm simulated in process",
             "fake_arm", "simulate_servo_bus", None, "check_dynamixel"),
    _builtin("arm", "dynamixel", "the Bento Arm's Dynamixel MX servos (Protocol 1.0/2.0)",
             "dynamixel_arm", "simulate_servo_bus", "probe_dynamixel", "check_dynamixel"),
    _builtin("arm", "canopen", "CiA 402 drives on a CANopen bus",
             "canopen_arm", "simulate_can_drives", "probe_canopen", "check_canopen"),
    _builtin("emg", "sim", "Trigno EMG and IMU simulated in process",
             "fake_emg", "simulate_trigno", None, "check_trigno"),
    _builtin("emg", "trigno", "Delsys Trigno base station (SDK over TCP)",
             "trigno", "simulate_trigno", "probe_trigno", "check_trigno"),
    _builtin("glove", "sim", "CyberGlove simulated in process",
             "fake_glove", "simulate_glove", None, "check_cyberglove"),
    _builtin("glove", "cyberglove", "CyberGlove II/III (serial)",
             "cyberglove", "simulate_glove", "probe_cyberglove", "check_cyberglove"),
):
    register(_entry)
del _entry

__all__ = ["SECTIONS", "BuildContext", "DeviceConfigError", "Devices", "DriverEntry",
           "SimulateRequest", "build", "build_devices", "check", "configured", "entry",
           "names", "probe_report", "register", "resolve", "simulate", "unregister"]
