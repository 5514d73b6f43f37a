"""Bento Arm driver: five Dynamixel MX servos on one bus, Protocol 1.0 or 2.0.

`BentoArm` implements `drivers.base.ArmDriver` on a `DynamixelBus`. Joint angles are
radians and velocities rad/s at the interface; every device-unit conversion is in `Units`.

Joints
------
A `Joint` is name, servo id, limits (rad), velocity limit (rad/s) and direction. Angles are
ticks x 2*pi/4096 for direction +1 (the brachIOplexus convention: 2048 = pi); for a servo
mounted reversed (direction -1) the angle is (4096 - ticks) x 2*pi/4096 and positive joint
velocity turns the servo clockwise. The limits the driver enforces are the configured ones
intersected with the servo's own (CW/CCW Angle Limit on 1.0, Min/Max Position Limit on
2.0), read at `connect()`.

Per tick
--------
`read()` is ONE transaction for all joints: on 1.0 a Bulk Read of addresses 34-43 (Torque
Limit, Present Position/Speed/Load/Voltage/Temperature; a plain Read when only one servo
is asked, since a Bulk Read "cannot be used to read a single module"); on 2.0 a Sync Read
of a 16-byte Indirect Data block that `connect()` maps onto Torque Enable, Hardware Error
Status, Bus Watchdog, Present Load/Current, Velocity, Position, Input Voltage and
Temperature (Hardware Error Status and Bus Watchdog lie outside any contiguous block with
the present values). Indirect Address takes RAM addresses only (64-661: "EEPROM address
can't be assigned", e-manual), so the block holds no identity byte. A servo that reset
(brown-out) has its Indirect Addresses back at their power-on values and reads 0 through
them, with its torque off: a block whose input voltage is implausible, or whose torque
went off while it should be on, is checked against the servo's Indirect Addresses (one
Read) and the servo is mapped again if they differ; that tick its joint reads NaN. The
mapping is written only if it differs from what the servo holds; a servo that refuses it
(torque on, should your firmware lock Indirect Address like EEPROM: UNCONFIRMED) gets a
`config` fault that says so: switch its torque off once and connect again.
`command()` is ONE Sync Write.

At connect, 2.0 reads only ranges with no undefined address in them (0-13, 44-55, 64,
68-70): the documents do not say what a read across a gap gives. A servo that answers a
configuration read with an error and no data gets a `config` fault naming the error and is
never commanded; `connect()` raises `DeviceMismatch` if no servo is usable.

Velocity commands: a bounded look-ahead
---------------------------------------
The servos stay in joint (1.0) / position (2.0, Operating Mode 3) mode. Velocity v sets the
goal to present position + v x `lookahead_s` (default 0.12 s, a few ticks; at least one
tick), clamped to the limits, and the speed (1.0 Moving Speed, 0.114 rpm/unit; 2.0 Profile
Velocity, 0.229 rpm/unit) to |v|. Re-set every tick, the goal is never reached while
commands arrive, so motion is continuous; when they stop (the process is killed, crashes or
stalls) each joint stops by itself within |v| x `lookahead_s` of travel. (brachIOplexus sets
the goal to the joint limit instead; a dead controller then lets every moving joint run on
to its limit, since a 1.0 servo has no watchdog.) A stop sets the goal to the present
position. **Speed 0 means full speed on both protocols, so this driver never writes it**: a
|v| that rounds to 0 units is a stop, and a stop carries the joint's speed bound (a slow
speed while the joint is outside its limits, so it creeps back in). Commands are clamped
again here: NaN/inf -> 0, |v| <= min(joint.max_velocity, max_velocity), no goal past a
limit, no motion past a limit.

Protocol 2.0 adds the Bus Watchdog (register 98, 20 ms units, `watchdog_s`): with torque on,
a servo that hears no instruction for that long stops by itself and refuses new goals. The
driver arms it at torque-on; a tripped watchdog is reported as a `bus_watchdog` fault and
cleared (0 written, then re-armed) by the next command that stops that joint. 0 would
switch the watchdog off, so the driver refuses a `watchdog_s` that rounds to 0 units.

Torque on cannot jump: read the present positions, sync-write goal = present position with
a slow speed (`torque_on_speed`, like brachIOplexus's 5 units), then enable torque servo by
servo. `hold()` re-reads and stops every joint where it is.

Faults
------
`ArmReading.faults` holds one `DeviceFault` per servo and condition (source "arm.<joint>"),
every tick while it lasts (`active=True`) and once more with `active=False` when it is gone:

==================== ========================================================================
kind                 from
==================== ========================================================================
overload             1.0 error bit 0x20, or Torque Limit reading 0 (the alarm shutdown has
                     latched: brachIOplexus's overload signature) with no other cause in
                     sight; 2.0 Hardware Error bit 0x20
overheating          error bit 0x04 / Hardware Error bit 0x04, temperature >= 80 degC, or
                     a 1.0 shutdown latched while the servo was overheating
temperature_warning  temperature >= 65 degC (a warning: see `WARNING_KINDS`)
input_voltage        error bit 0x01 / Hardware Error bit 0x01
motor_encoder,       2.0 Hardware Error bits 0x08, 0x10
electrical_shock
angle_limit          1.0 error bit 0x02: the servo refused a goal outside its limits
bus_watchdog         2.0 Bus Watchdog reads -1: commands stopped arriving, the servo stopped
torque_off           2.0: torque found off while it should be on (the servo reset: brown-out)
timeout              the servo did not answer this tick's read (its position reads NaN)
disconnected         the port vanished; reported inactive after a successful reconnect
mode, config         at connect: not in joint/position mode (never commanded), or settings
                     the driver cannot use (Status Return Level 0, limits that do not overlap)
==================== ========================================================================

The port vanishing raises `DeviceDisconnected`; a read that no servo answers
raises `DeviceTimeout`. `connect()` again (with backoff: the daemon's job)
reopens the port and reconfigures the servos.

Clearing a latched servo fault
------------------------------
Support the arm first: clearing may leave a joint limp.

* Protocol 1.0 (MX): the alarm shutdown (Torque Limit = 0, LED blinking) persists until a
  non-zero Torque Limit is written. Remove the cause (let an overheated servo cool to
  40-50 degC, unload an overloaded joint), then call `clear_faults()`, which writes Torque
  Limit = Max Torque (address 14); a cause still present trips it again at once. The manual
  way (brachIOplexus guide): torque off, unplug the USB adapter, power-cycle the servos,
  reconnect, torque on.
* Protocol 2.0 (MX(2.0)): a Hardware Error clears Torque Enable and only a Reboot
  (instruction 0x08) or a power cycle restores it. Remove the cause, then `clear_faults()`
  reboots each faulted servo, waits `reboot_wait_s`, restores the indirect mapping and, if
  torque was on, turns it on again without a jump. A tripped Bus Watchdog is cleared by
  writing 0 to register 98 (also done by `clear_faults()`).

`probe(port, baud, protocol, ids)` reports what answers on a bus (for `bento-lfd probe`).
"""

from __future__ import annotations

import asyncio
import logging
import math
import time
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from drivers.base import (
    ArmReading,
    DeviceDisconnected,
    DeviceError,
    DeviceFault,
    DeviceMismatch,
    DeviceRefused,
    DeviceTimeout,
    LoopLock,
    fault_changes,
)
from drivers.dynamixel.bus import BusTimeout, DynamixelBus, ReadRefused
from drivers.dynamixel.errors import HardwareErrorStatus, Protocol1Error, describe_status_error
from drivers.dynamixel.protocol1 import pack_value, unpack_value

__all__ = [
    "BENTO_JOINTS",
    "JOINT_NAMES",
    "MODEL_NAMES",
    "WARNING_KINDS",
    "BentoArm",
    "Joint",
    "Units",
    "probe",
    "watchdog_units",
]

log = logging.getLogger("bento_lfd.drivers.bento")

TICKS_PER_REV = 4096
RAD_PER_TICK = 2.0 * math.pi / TICKS_PER_REV
RAD_S_PER_RPM = 2.0 * math.pi / 60.0

JOINT_NAMES = ("shoulder", "elbow", "wrist_rot", "wrist_flex", "hand")
#: Fault kinds that warn but do not mean the servo is failing now.
WARNING_KINDS = frozenset({"temperature_warning"})

MODEL_NAMES = {29: "MX-28", 310: "MX-64", 320: "MX-106",
               30: "MX-28(2.0)", 311: "MX-64(2.0)", 321: "MX-106(2.0)"}
# MX-64/106 with 2.0 firmware report current, not load: stall current at 12 V [A].
_STALL_CURRENT_A = {311: 4.1, 321: 5.2}

# -- control-table addresses --------------------------------------------------------------
# Protocol 1.0 (MX)
_P1_CONFIG = (0, 25)  # model .. torque enable, read once at connect
_P1_TORQUE_ENABLE = 24
_P1_GOAL = 30  # goal position (2) + moving speed (2)
_P1_TORQUE_LIMIT = 34
_P1_BLOCK = (34, 10)  # torque limit, present position/speed/load, voltage, temperature
# Protocol 2.0 (MX(2.0))
# Read at connect, each a range with no undefined address in it (a read across one may be
# refused with Access Error: e-manual, Protocol 2.0, Status Packet): model .. protocol type,
# velocity limit + max/min position limit, torque enable, status return level .. hardware
# error status.
_P2_CONFIG_READS = ((0, 14), (44, 12), (64, 1), (68, 3))
_P2_DRIVE_MODE, _P2_OPERATING_MODE = 10, 11
_P2_TORQUE_ENABLE = 64
_P2_BUS_WATCHDOG = 98
_P2_PROFILE_VELOCITY = 112  # profile velocity (4) + goal position (4)
_P2_INDIRECT_ADDRESS = 168
_P2_INDIRECT_DATA = 224
_TIME_BASED_PROFILE = 0x04  # Drive Mode bit 2: Profile Velocity would be in ms
_POSITION_MODE = 3
_ACCESS_ERROR = 7
#: What an Indirect Address may name: the RAM area (e-manual, Indirect Address: "EEPROM
#: address can't be assigned to Indirect Address").
P2_INDIRECT_RANGE = (64, 661)
# What the indirect block holds: (name, address, size); bytes in this order from 224.
_P2_LAYOUT = (("torque_enable", 64, 1), ("hardware_error", 70, 1), ("bus_watchdog", 98, 1),
              ("load", 126, 2), ("velocity", 128, 4), ("position", 132, 4),
              ("voltage", 144, 2), ("temperature", 146, 1))
_P2_SIGNED = frozenset({"load", "velocity", "position", "bus_watchdog"})
_P2_BLOCK_LEN = sum(size for _, _, size in _P2_LAYOUT)
_P2_INDIRECT_MAP = b"".join(
    pack_value(address + k, 2) for _, address, size in _P2_LAYOUT for k in range(size))
assert all(P2_INDIRECT_RANGE[0] <= a and a + n - 1 <= P2_INDIRECT_RANGE[1]
           for _, a, n in _P2_LAYOUT)
# A servo that answers is powered: Present Input Voltage outside this (0.1 V units) means
# the block is not what the mapping says (after a reboot every Indirect Data reads 0).
_P2_PLAUSIBLE_VOLTS10 = (30, 250)
#: The Bus Watchdog counts 20 ms units; 0 switches it off, 127 is the most.
WATCHDOG_UNIT_S = 0.020
WATCHDOG_MAX_UNITS = 127
#: The longest look-ahead a velocity command may carry.
MAX_LOOKAHEAD_S = 0.5


def watchdog_units(seconds: float) -> int:
    """Bus Watchdog register value for `seconds` (nearest 20 ms unit; the configuration
    validates with this same rounding)."""
    return round(seconds / WATCHDOG_UNIT_S)

_HW_KINDS = ((HardwareErrorStatus.INPUT_VOLTAGE, "input_voltage"),
             (HardwareErrorStatus.OVERHEATING, "overheating"),
             (HardwareErrorStatus.MOTOR_ENCODER, "motor_encoder"),
             (HardwareErrorStatus.ELECTRICAL_SHOCK, "electrical_shock"),
             (HardwareErrorStatus.OVERLOAD, "overload"))
_P1_KINDS = ((Protocol1Error.INPUT_VOLTAGE, "input_voltage"),
             (Protocol1Error.OVERHEATING, "overheating"),
             (Protocol1Error.OVERLOAD, "overload"),
             (Protocol1Error.ANGLE_LIMIT, "angle_limit"))
_P1_SHUTDOWN_CAUSES = ((Protocol1Error.OVERHEATING, "overheating"),
                       (Protocol1Error.OVERLOAD, "overload"),
                       (Protocol1Error.INPUT_VOLTAGE, "input_voltage"))


@dataclass(frozen=True)
class Joint:
    """One joint: servo id, limits [rad], velocity limit [rad/s], mounting direction."""

    name: str
    id: int
    min_rad: float
    max_rad: float
    max_velocity: float = 2.0
    direction: int = 1

    def __post_init__(self) -> None:
        if self.direction not in (1, -1):
            raise ValueError(f"{self.name}: direction must be +1 or -1")
        if not self.min_rad < self.max_rad:
            raise ValueError(f"{self.name}: min_rad must be below max_rad")
        if not self.max_velocity > 0:
            raise ValueError(f"{self.name}: max_velocity must be > 0")


def _bento_joint(name: str, servo_id: int, lo: int, hi: int) -> Joint:
    return Joint(name, servo_id, lo * RAD_PER_TICK, hi * RAD_PER_TICK)


#: The Bento Arm as brachIOplexus configures it (position limits in ticks x 2*pi/4096).
BENTO_JOINTS = (_bento_joint("shoulder", 1, 1028, 3073), _bento_joint("elbow", 2, 1784, 2570),
                _bento_joint("wrist_rot", 3, 1028, 3073),
                _bento_joint("wrist_flex", 4, 790, 3328), _bento_joint("hand", 5, 1928, 2800))


# -- units: the one place where device units become SI --------------------------------------


def _signed_11bit(raw: int) -> int:
    """1.0 Present Speed / Load: bits 0-9 magnitude, bit 10 set = clockwise (negative)."""
    return -(raw & 0x3FF) if raw & 0x400 else raw & 0x3FF


@dataclass(frozen=True)
class Units:
    """Device units <-> SI for one protocol (MX servos).

    Position: 4096 ticks per revolution. Speed: 1.0 Moving/Present Speed 0.114 rpm/unit
    (bit 10 of Present Speed = clockwise); 2.0 Profile/Present Velocity 0.229 rpm/unit
    (signed). Load: 0.1 % of maximum torque (1.0: bit 10 = clockwise; 2.0 MX-28: signed);
    MX-64/106(2.0) report current (3.36 mA/unit), taken as a fraction of stall current.
    Voltage 0.1 V/unit, temperature 1 degC/unit. "CCW" (increasing ticks) is positive.
    """

    protocol: int

    @property
    def rpm_per_unit(self) -> float:
        return 0.114 if self.protocol == 1 else 0.229

    @property
    def rad_s_per_unit(self) -> float:
        return self.rpm_per_unit * RAD_S_PER_RPM

    @staticmethod
    def ticks_to_rad(ticks: float, direction: int = 1) -> float:
        return (ticks if direction > 0 else TICKS_PER_REV - ticks) * RAD_PER_TICK

    @staticmethod
    def rad_to_ticks(rad: float, direction: int = 1) -> float:
        ticks = rad / RAD_PER_TICK
        return ticks if direction > 0 else TICKS_PER_REV - ticks

    def speed_units(self, rad_s: float) -> float:
        """|rad/s| in speed units, unrounded."""
        return abs(rad_s) / self.rad_s_per_unit

    def present_speed_rad_s(self, raw: int, direction: int = 1) -> float:
        units = raw if self.protocol == 2 else _signed_11bit(raw)
        return direction * units * self.rad_s_per_unit

    def load_fraction(self, raw: int, direction: int = 1, model: int | None = None) -> float:
        if self.protocol == 1:
            return direction * _signed_11bit(raw) / 1000.0
        stall = _STALL_CURRENT_A.get(model or 0)
        if stall is not None:
            return direction * raw * 0.00336 / stall
        return direction * raw / 1000.0

    @staticmethod
    def volts(raw: int) -> float:
        return raw / 10.0

    @staticmethod
    def celsius(raw: int) -> float:
        return float(raw)


# -- per-servo state ------------------------------------------------------------------------


@dataclass
class _Servo:
    joint: Joint
    configured: bool = False
    usable: bool = False  # configured and in a mode the driver may command
    model: int | None = None
    firmware: int | None = None
    return_delay_s: float | None = None
    status_return_level: int = 2
    lo: int = 0  # effective limits in ticks
    hi: int = TICKS_PER_REV - 1
    max_torque: int = 1023  # 1.0 Max Torque (14), restored by clear_faults
    max_units: int = 1023  # speed-unit ceiling
    ticks: int | None = None  # last present position read
    position: float = math.nan
    velocity: float = math.nan
    load: float = math.nan
    voltage: float = math.nan
    temperature: float = math.nan
    torque_limit: int | None = None  # 1.0
    shutdown_cause: str | None = None  # 1.0: what was present when Torque Limit fell to 0
    torque_enabled: bool | None = None  # 2.0
    hardware_error: int = 0  # 2.0
    watchdog: int = 0  # 2.0 Bus Watchdog register (signed)
    refused: bool = False  # refused a configuration read: not retried until connect()
    error: int = 0  # last status error byte
    missed: int = 0  # consecutive reads without a reply
    fresh: bool = False  # answered the last read
    static_faults: dict[str, str] = field(default_factory=dict)  # found at connect
    link_faults: dict[str, str] = field(default_factory=dict)  # disconnected / timeout
    reported: dict[str, str] = field(default_factory=dict)  # active at the last reading

    @property
    def source(self) -> str:
        return f"arm.{self.joint.name}"

    @property
    def label(self) -> str:
        return f"{self.joint.name} (id {self.joint.id})"


class BentoArm:
    """The Bento Arm on a Dynamixel bus; see the module docstring.

    Driver options beyond the bus (`port`, `baud`, `protocol`) and `joints` (default
    `BENTO_JOINTS`): `max_velocity` bounds every joint in addition to its own limit;
    `torque_on_speed` [rad/s] is the slow speed used at torque-on and for joints outside
    their limits; `lookahead_s` how far ahead a velocity command puts the goal (a joint
    stops by itself within it when commands stop); `watchdog_s` the 2.0 Bus Watchdog,
    1-127 units of 20 ms (None leaves it off: for bench tests that pause; 0 is refused,
    since on the servo 0 means "off"); the temperature thresholds; `reboot_wait_s` after a
    2.0 Reboot. `bus_options` go to `DynamixelBus` (`retries`, `margin_s`,
    `latency_timer_s`, `low_latency`, `exclusive`).
    """

    def __init__(
        self,
        port: str,
        baud: int = 1_000_000,
        protocol: int = 1,
        joints: Sequence[Joint] = BENTO_JOINTS,
        *,
        max_velocity: float = 2.0,
        torque_on_speed: float = 0.06,
        lookahead_s: float = 0.12,
        watchdog_s: float | None = 0.1,
        temperature_warning_c: float = 65.0,
        temperature_error_c: float = 80.0,
        reboot_wait_s: float = 0.5,
        name: str = "arm",
        **bus_options: Any,
    ) -> None:
        joints = tuple(joints)
        if not joints:
            raise ValueError("need at least one joint")
        if len({j.name for j in joints}) != len(joints) or len({j.id for j in joints}) != len(
                joints):
            raise ValueError("joint names and ids must be distinct")
        if watchdog_s is not None and not (
                math.isfinite(watchdog_s)
                and 1 <= watchdog_units(watchdog_s) <= WATCHDOG_MAX_UNITS):
            raise ValueError(f"watchdog_s must round to 1..{WATCHDOG_MAX_UNITS} units of 20 ms "
                             f"(0.02-2.54 s; 0 would switch the Bus Watchdog off), got "
                             f"{watchdog_s!r}")
        if not (math.isfinite(lookahead_s) and 0 < lookahead_s <= MAX_LOOKAHEAD_S):
            raise ValueError(f"lookahead_s must be within (0, {MAX_LOOKAHEAD_S}] s, got "
                             f"{lookahead_s!r}")
        if not (max_velocity > 0 and torque_on_speed > 0):
            raise ValueError("max_velocity and torque_on_speed must be > 0")
        self.name = name
        self.protocol = protocol
        self.units = Units(protocol)
        self.joints = tuple(j.name for j in joints)
        self.bus = DynamixelBus(port, baud, protocol, name=name, **bus_options)
        self.max_velocity = float(max_velocity)
        self.torque_on_speed = float(torque_on_speed)
        self.lookahead_s = float(lookahead_s)
        self.watchdog_s = None if watchdog_s is None else float(watchdog_s)
        self.temperature_warning_c = float(temperature_warning_c)
        self.temperature_error_c = float(temperature_error_c)
        self.reboot_wait_s = float(reboot_wait_s)
        self._servos = [_Servo(j) for j in joints]
        self._bound = np.array([min(j.max_velocity, self.max_velocity) for j in joints])
        self._connected = False
        self._torque_on = False
        self._loop_lock = LoopLock()
        self.reads = 0
        self.commands = 0
        self.instruction_errors = 0  # status packets flagging a bad instruction

    @classmethod
    def from_config(cls, arm: Any, **options: Any) -> BentoArm:
        """From an `[arm]` configuration object (duck-typed: `port`, `baud`, `protocol`,
        `joints.names()`, `joints.get(name)` with `id`, `min_rad`, `max_rad`,
        `max_velocity`, `direction`)."""
        joints = []
        for name in arm.joints.names():
            j = arm.joints.get(name)
            joints.append(Joint(name, j.id, j.min_rad, j.max_rad, j.max_velocity, j.direction))
        return cls(arm.port, arm.baud, arm.protocol, joints, **options)

    @property
    def _lock(self) -> asyncio.Lock:
        """Serialises the driver's multi-transaction operations; one per event loop."""
        return self._loop_lock()

    # -- state -------------------------------------------------------------------------------

    @property
    def connected(self) -> bool:
        return self._connected and self.bus.is_open

    @property
    def torque_on(self) -> bool:
        return self._torque_on

    def servo_states(self) -> list[dict[str, Any]]:
        """What the driver knows of each servo (for status displays)."""
        out = []
        for s in self._servos:
            out.append({
                "joint": s.joint.name, "id": s.joint.id, "answering": s.fresh,
                "model": MODEL_NAMES.get(s.model or -1, s.model), "firmware": s.firmware,
                "position_rad": s.position, "velocity_rad_s": s.velocity, "load": s.load,
                "voltage_v": s.voltage, "temperature_c": s.temperature,
                "limits_ticks": (s.lo, s.hi), "faults": sorted(s.reported),
            })
        return out

    def faults(self) -> tuple[DeviceFault, ...]:
        """Faults active as of the last reading."""
        return tuple(DeviceFault(s.source, kind, msg, True, kind in WARNING_KINDS)
                     for s in self._servos for kind, msg in s.reported.items())

    # -- connection --------------------------------------------------------------------------

    async def connect(self) -> None:
        """Open the port, read each servo's configuration, prepare it, read positions."""
        async with self._lock:
            self._connected = False
            await self.bus.open()
            try:
                answered = 0
                refusals = []
                for s in self._servos:
                    s.refused = False
                    try:
                        await self._configure(s)
                        answered += 1
                    except BusTimeout:
                        s.configured = s.usable = False
                        s.link_faults["timeout"] = f"{s.label}: no reply at connect"
                    except ReadRefused as exc:
                        answered += 1
                        refusals.append(self._refused(s, exc))
                if not answered:
                    raise DeviceTimeout(self.name, f"no servo answers on {self.bus.port} "
                                      f"(protocol {self.protocol}.0, {self.bus.baud} bit/s)")
                if not any(s.configured for s in self._servos):
                    raise DeviceMismatch(self.name, f"no servo could be configured: "
                                      f"{'; '.join(refusals)}")
                for s in self._servos:
                    s.link_faults.pop("disconnected", None)
                self._connected = True
                await self._read()
            except BaseException:
                self._connected = False
                await self.bus.close()
                raise
            log.info("%s: connected, %d of %d servos answer", self.name, answered,
                     len(self._servos))

    async def close(self) -> None:
        async with self._lock:
            self._connected = False
            self._torque_on = False
            await self.bus.close()

    def _check(self) -> None:
        if not self.connected:
            raise DeviceDisconnected(self.name, "not connected")

    def _lost(self, exc: DeviceError) -> None:
        """The bus failed: remember it per servo, so each joint reports it."""
        if exc.kind == "disconnected":
            self._connected = False
            self._torque_on = False  # unknown until torque(True) after reconnecting
            for s in self._servos:
                msg = f"{s.label}: {exc}"
                s.link_faults["disconnected"] = msg
                # The DeviceError told the caller; the first reading after a reconnect
                # reports it inactive.
                s.reported["disconnected"] = msg
                s.fresh = False

    def _refused(self, s: _Servo, exc: ReadRefused) -> str:
        """A servo refused to read its configuration: never commanded until connect()."""
        s.configured = s.usable = False
        s.refused = True
        detail = str(exc).removeprefix(f"{exc.device}: ")
        msg = (f"{s.label}: {detail}; is it an MX servo with Protocol {self.protocol}.0 "
               f"firmware?")
        s.static_faults["config"] = msg
        return msg

    async def _configure(self, s: _Servo) -> None:
        """Read a servo's configuration and prepare it; raises BusTimeout if it is silent,
        ReadRefused if it answers a configuration read with an error."""
        bus, j = self.bus, s.joint
        s.static_faults.clear()
        s.configured = s.usable = False
        lo = round(min(self.units.rad_to_ticks(j.min_rad, j.direction),
                       self.units.rad_to_ticks(j.max_rad, j.direction)))
        hi = round(max(self.units.rad_to_ticks(j.min_rad, j.direction),
                       self.units.rad_to_ticks(j.max_rad, j.direction)))
        if self.protocol == 1:
            p = (await bus.read(j.id, *_P1_CONFIG)).params
            s.model, s.firmware = unpack_value(p[0:2]), p[2]
            s.return_delay_s = 2e-6 * p[5]
            cw, ccw = unpack_value(p[6:8]), unpack_value(p[8:10])
            s.max_torque = unpack_value(p[14:16]) or 1023
            s.status_return_level = p[16]
            s.max_units = 1023
            if cw == ccw == 0:
                s.static_faults["mode"] = f"{s.label}: wheel mode (CW = CCW = 0); not commanded"
            elif cw == ccw == 4095:
                s.static_faults["mode"] = f"{s.label}: multi-turn mode; not commanded"
            servo_lo, servo_hi = cw, ccw
        else:
            table: dict[int, int] = {}
            for address, length in _P2_CONFIG_READS:
                data = (await bus.read(j.id, address, length)).params
                table.update(zip(range(address, address + length), data, strict=True))

            def value(address: int, size: int) -> int:
                return unpack_value(bytes(table[address + k] for k in range(size)))

            s.model, s.firmware = value(0, 2), table[6]
            s.return_delay_s = 2e-6 * table[9]
            drive_mode, mode = table[_P2_DRIVE_MODE], table[_P2_OPERATING_MODE]
            velocity_limit = value(44, 4)
            servo_hi, servo_lo = value(48, 4), value(52, 4)
            torque_enabled = bool(table[_P2_TORQUE_ENABLE])
            s.torque_enabled = torque_enabled
            s.status_return_level = table[68]
            s.hardware_error = table[70]
            s.max_units = velocity_limit if 0 < velocity_limit <= 1023 else 1023
            if mode != _POSITION_MODE or drive_mode & _TIME_BASED_PROFILE:
                if torque_enabled:
                    s.static_faults["mode"] = (
                        f"{s.label}: operating mode {mode}, drive mode {drive_mode} with torque "
                        f"on; needs position mode (3) and a velocity-based profile")
                else:
                    log.warning("%s: setting position mode (was %d), velocity-based profile",
                                s.label, mode)
                    await self._write(s, _P2_OPERATING_MODE, bytes((_POSITION_MODE,)))
                    await self._write(s, _P2_DRIVE_MODE,
                                      bytes((drive_mode & ~_TIME_BASED_PROFILE,)))
            if not await self._mapped(s):
                reply = await self._write(s, _P2_INDIRECT_ADDRESS, _P2_INDIRECT_MAP)
                if reply is not None and reply.error & 0x7F:
                    why = describe_status_error(2, reply.error)
                    if torque_enabled and reply.error & 0x7F == _ACCESS_ERROR:
                        why += ("; this firmware locks Indirect Address while torque is on: "
                                "switch the servo's torque off (or power-cycle it), then "
                                "connect again")
                    s.static_faults["config"] = (f"{s.label}: refused the indirect "
                                                 f"mapping: {why}")
                elif not await self._mapped(s):  # no reply (Status Return Level < 2)
                    s.static_faults["config"] = (f"{s.label}: the indirect mapping did "
                                                 f"not take")
        bus.set_return_delay(j.id, s.return_delay_s)
        if s.status_return_level == 0:
            s.static_faults["config"] = f"{s.label}: Status Return Level 0 (reads unanswered)"
        s.lo, s.hi = max(lo, servo_lo), min(hi, servo_hi)
        if s.lo > s.hi and "mode" not in s.static_faults:
            s.static_faults["config"] = (f"{s.label}: joint limits {lo}..{hi} and servo limits "
                                         f"{servo_lo}..{servo_hi} ticks do not overlap")
        s.configured = True
        s.usable = not s.static_faults
        model = MODEL_NAMES.get(s.model, f"model {s.model}")
        log.info("%s: %s firmware %s, return delay %.0f us, limits %d..%d ticks", s.label,
                 model, s.firmware, 1e6 * s.return_delay_s, s.lo, s.hi)

    async def _mapped(self, s: _Servo) -> bool:
        """2.0: whether the servo's Indirect Addresses hold this driver's block."""
        held = await self.bus.read(s.joint.id, _P2_INDIRECT_ADDRESS, len(_P2_INDIRECT_MAP))
        return bytes(held.params) == _P2_INDIRECT_MAP

    async def _write(self, s: _Servo, address: int, data: bytes) -> Any:
        """Write to one servo, waiting for the reply only if it will send one."""
        return await self.bus.write(s.joint.id, address, data,
                                    reply=s.status_return_level >= 2)

    # -- reading -----------------------------------------------------------------------------

    async def read(self) -> ArmReading:
        """One group read of every joint (see the module docstring)."""
        async with self._lock:
            return await self._read(publish=True)

    async def _read(self, *, publish: bool = False) -> ArmReading:
        """Read every joint. Only a reading handed to the caller (`publish`) reports
        fault transitions, so none is lost in the driver's own reads."""
        self._check()
        # Servos that missed recently go last: in a group read a silent servo silences
        # the ones listed after it.
        order = sorted(self._servos, key=lambda s: s.missed > 0)
        block = _P1_BLOCK if self.protocol == 1 else (_P2_INDIRECT_DATA, _P2_BLOCK_LEN)
        try:
            result = await self.bus.group_read([(s.joint.id, *block) for s in order])
        except DeviceError as exc:
            self._lost(exc)
            raise
        t = time.monotonic()
        self.reads += 1
        reconfigure: list[_Servo] = []
        suspect: list[tuple[_Servo, Any, dict[str, int]]] = []
        refusals: list[str] = []
        for s in self._servos:
            packet = result.replies.get(s.joint.id)
            if packet is None:
                self._unknown(s, "timeout", f"{s.label}: no reply ({s.missed + 1} reads in "
                                            f"a row)")
                continue
            s.error = packet.error
            if len(packet.params) != block[1]:  # answered with an error and no data
                refusals.append(f"{s.label}: refused the read: "
                                f"{describe_status_error(self.protocol, packet.error)}")
                self._unknown(s, "refused", refusals[-1])
                continue
            s.link_faults.pop("timeout", None)
            s.link_faults.pop("refused", None)
            if not s.configured:
                # Its limits (and, on 2.0, what its block holds) are unknown: configure
                # it first; read from the next tick on.
                self._unknown(s)
                if not s.refused:
                    reconfigure.append(s)
                continue
            if self.protocol == 1:
                self._decode_1(s, packet)
                continue
            values = self._values_2(packet.params)
            if self._suspect(s, values):
                suspect.append((s, packet, values))
            else:
                self._apply_2(s, packet, values)
        try:
            for s, packet, values in suspect:
                try:
                    intact = await self._mapped(s)
                except (BusTimeout, ReadRefused) as exc:
                    self._unknown(s, exc.kind,
                                  f"{s.label}: {str(exc).removeprefix(exc.device + ': ')}")
                    continue
                if intact:
                    self._apply_2(s, packet, values)
                else:
                    log.warning("%s: its indirect mapping is gone (the servo reset); "
                                "mapping it again", s.label)
                    self._unknown(s)
                    reconfigure.append(s)
            for s in reconfigure:
                try:
                    await self._configure(s)
                except BusTimeout:
                    s.link_faults["timeout"] = f"{s.label}: no reply while reconfiguring"
                except ReadRefused as exc:
                    self._refused(s, exc)
        except DeviceError as exc:
            self._lost(exc)
            raise
        if not any(s.fresh for s in self._servos) and not reconfigure:
            if refusals:
                raise DeviceRefused(self.name, f"no servo gave its reading: "
                                  f"{'; '.join(refusals)}")
            raise DeviceTimeout(self.name, f"no servo answered on {self.bus.port}")
        return ArmReading(
            t=t,
            positions=np.array([s.position for s in self._servos]),
            velocities=np.array([s.velocity for s in self._servos]),
            faults=self._fault_events() if publish else (),
            temperatures=np.array([s.temperature for s in self._servos]),
            loads=np.array([s.load for s in self._servos]),
        )

    def _unknown(self, s: _Servo, kind: str | None = None, message: str = "") -> None:
        """No usable reading of this servo this time: its joint holds where last seen."""
        s.missed += 1
        s.fresh = False
        s.position = s.velocity = s.load = math.nan
        if kind is not None:
            s.link_faults[kind] = message

    def _decode_1(self, s: _Servo, packet: Any) -> None:
        u, d, p = self.units, s.joint.direction, packet.params
        if packet.error & (Protocol1Error.RANGE | Protocol1Error.CHECKSUM
                           | Protocol1Error.INSTRUCTION):
            self.instruction_errors += 1
        s.torque_limit = unpack_value(p[0:2])
        s.ticks = unpack_value(p[2:4])
        s.velocity = u.present_speed_rad_s(unpack_value(p[4:6]), d)
        s.load = u.load_fraction(unpack_value(p[6:8]), d)
        s.voltage, s.temperature = u.volts(p[8]), u.celsius(p[9])
        s.position = u.ticks_to_rad(s.ticks, d)
        s.missed = 0
        s.fresh = True

    @staticmethod
    def _values_2(p: bytes) -> dict[str, int]:
        values, offset = {}, 0
        for name, _, size in _P2_LAYOUT:
            values[name] = unpack_value(p[offset:offset + size], signed=name in _P2_SIGNED)
            offset += size
        return values

    def _suspect(self, s: _Servo, values: Mapping[str, int]) -> bool:
        """Whether a 2.0 block may not be what the mapping says: a reset servo's Indirect
        Addresses are back at their power-on values, its Indirect Data read 0 and its
        torque is off. Such a block is checked against the servo's Indirect Addresses."""
        lo, hi = _P2_PLAUSIBLE_VOLTS10
        if not lo <= values["voltage"] <= hi:
            return True
        return bool(self._torque_on and s.torque_enabled and not values["torque_enable"])

    def _apply_2(self, s: _Servo, packet: Any, values: Mapping[str, int]) -> None:
        u, d = self.units, s.joint.direction
        if packet.error & 0x7F:
            self.instruction_errors += 1
        s.torque_enabled = bool(values["torque_enable"])
        s.hardware_error = values["hardware_error"]
        s.watchdog = values["bus_watchdog"]
        s.ticks = values["position"]
        s.velocity = u.present_speed_rad_s(values["velocity"], d)
        s.load = u.load_fraction(values["load"], d, s.model)
        s.voltage, s.temperature = u.volts(values["voltage"]), u.celsius(values["temperature"])
        s.position = u.ticks_to_rad(s.ticks, d)
        s.missed = 0
        s.fresh = True

    def _conditions(self, s: _Servo) -> dict[str, str]:
        """Fault kinds active on a servo now, with messages."""
        found = dict(s.static_faults)
        found.update(s.link_faults)
        if not s.fresh:
            # Conditions last seen are not gone because the servo went quiet.
            for kind, msg in s.reported.items():
                if kind not in ("timeout", "disconnected"):
                    found.setdefault(kind, msg)
            return found
        if self.protocol == 1:
            for bit, kind in _P1_KINDS:
                if s.error & bit:
                    found[kind] = f"{s.label}: status error bit 0x{int(bit):02x} ({kind})"
            if s.torque_limit == 0:
                if s.shutdown_cause is None:
                    s.shutdown_cause = next(
                        (kind for bit, kind in _P1_SHUTDOWN_CAUSES if s.error & bit),
                        "overheating" if s.temperature >= self.temperature_error_c
                        else "overload")
                found.setdefault(s.shutdown_cause, (
                    f"{s.label}: Torque Limit reads 0: alarm shutdown latched "
                    f"({s.shutdown_cause}); remove the cause, then clear_faults()"))
            else:
                s.shutdown_cause = None
        else:
            for bit, kind in _HW_KINDS:
                if s.hardware_error & bit:
                    found[kind] = (f"{s.label}: hardware error 0x{s.hardware_error:02x} "
                                   f"({kind}); torque is off until a reboot")
            if s.error & 0x80 and not s.hardware_error:
                found["hardware_error"] = f"{s.label}: alert bit set"
            if self._torque_on and s.usable and not s.torque_enabled and not s.hardware_error:
                found["torque_off"] = (f"{s.label}: torque is off (the servo reset or was "
                                       f"switched off); torque(True) or clear_faults()")
            if s.watchdog == -1:
                found["bus_watchdog"] = (f"{s.label}: bus watchdog tripped (no command for "
                                         f"{self._watchdog_units() * WATCHDOG_UNIT_S:.2f} "
                                         f"s); the servo stopped")
        if s.temperature >= self.temperature_error_c:
            found["overheating"] = (f"{s.label}: temperature {s.temperature:.0f} degC >= "
                                    f"{self.temperature_error_c:.0f} degC")
        elif s.temperature >= self.temperature_warning_c and "overheating" not in found:
            found["temperature_warning"] = (f"{s.label}: temperature {s.temperature:.0f} degC "
                                            f">= {self.temperature_warning_c:.0f} degC")
        return found

    def _fault_events(self) -> tuple[DeviceFault, ...]:
        events = []
        for s in self._servos:
            now = self._conditions(s)
            events += fault_changes(s.source, now, s.reported, WARNING_KINDS, log)
            s.reported = now
        return tuple(events)

    # -- commanding --------------------------------------------------------------------------

    def _speed(self, s: _Servo, rad_s: float) -> int:
        """Speed units for |rad_s|, rounded, capped; 0 stays 0 (the caller stops)."""
        return min(round(self.units.speed_units(rad_s)), s.max_units)

    def _stop_speed(self, s: _Servo, slow: bool) -> int:
        index = self._servos.index(s)
        rad_s = self.torque_on_speed if slow else float(self._bound[index])
        # Never 0: that is full speed.
        return max(1, self._speed(s, rad_s))

    def _stop(self, s: _Servo, *, slow: bool = False) -> tuple[int, int]:
        """Goal at the present position (clamped into the limits), a non-zero speed."""
        assert s.ticks is not None
        outside = not s.lo <= s.ticks <= s.hi
        goal = min(max(s.ticks, s.lo), s.hi)
        return goal, self._stop_speed(s, slow or outside or s.missed > 0)

    def _lookahead_ticks(self, servo_v: float) -> int:
        """How far ahead of the present position a goal for `servo_v` [rad/s] lies: where
        the joint would be `lookahead_s` from now (at least one tick)."""
        return max(1, round(abs(servo_v) * self.lookahead_s / RAD_PER_TICK))

    def _joint_command(self, s: _Servo, v: float) -> tuple[int, int]:
        """(goal ticks, speed units) for joint velocity `v` [rad/s], already bounded.

        The goal is a bounded look-ahead, present position + v x `lookahead_s` clamped to
        the limits, not the limit itself: re-set every tick it is never reached while
        commands arrive, and when they stop (the process died or stalled) the joint stops
        there by itself, within `lookahead_s` of travel."""
        if s.missed > 0 or s.ticks is None:
            return self._stop(s, slow=True)  # hold where it was last seen, gently
        servo_v = v * s.joint.direction  # + = increasing ticks (CCW)
        units = self._speed(s, servo_v)
        if units == 0:
            return self._stop(s)  # too slow to express: stop rather than write 0 (full speed)
        ahead = self._lookahead_ticks(servo_v)
        goal = min(max(s.ticks + (ahead if servo_v > 0 else -ahead), s.lo), s.hi)
        if (goal - s.ticks) * servo_v <= 0:
            return self._stop(s)  # at (or past) the limit in the direction of motion
        return goal, units

    def _commandable(self) -> list[_Servo]:
        return [s for s in self._servos if s.usable and s.ticks is not None]

    def _goal_items(self, commands: Mapping[int, tuple[int, int]]) -> tuple[int, int,
                                                                            dict[int, bytes]]:
        """(address, length, items) of the sync write carrying (goal, speed) per servo id."""
        for _, speed in commands.values():
            if speed < 1:  # the one rule that must never break
                raise AssertionError("a speed of 0 would mean full speed")
        if self.protocol == 1:
            return _P1_GOAL, 4, {i: pack_value(g, 2) + pack_value(v, 2)
                                 for i, (g, v) in commands.items()}
        return _P2_PROFILE_VELOCITY, 8, {i: pack_value(v, 4) + pack_value(g, 4, signed=True)
                                         for i, (g, v) in commands.items()}

    async def command(self, velocities: np.ndarray) -> None:
        """Joint velocities [rad/s] in joint order; one sync write (0 holds position)."""
        v = np.asarray(velocities, dtype=np.float64)
        if v.shape != (len(self._servos),):
            raise ValueError(f"expected {len(self._servos)} velocities for {self.joints}, "
                             f"got shape {v.shape}")
        v = np.where(np.isfinite(v), v, 0.0)
        v = np.clip(v, -self._bound, self._bound)
        async with self._lock:
            self._check()
            servos = self._commandable()
            commands = {s.joint.id: self._joint_command(s, float(v[self._servos.index(s)]))
                        for s in servos}
            stopped_watchdogs = [s for s in servos if self.protocol == 2 and s.watchdog == -1
                                 and v[self._servos.index(s)] == 0.0]
            try:
                if stopped_watchdogs:
                    await self._set_watchdog(stopped_watchdogs, 0)
                if commands:
                    await self.bus.sync_write(*self._goal_items(commands))
                    self.commands += 1
                if stopped_watchdogs:
                    await self._set_watchdog(stopped_watchdogs, self._watchdog_units())
                    for s in stopped_watchdogs:
                        s.watchdog = 0
            except DeviceError as exc:
                self._lost(exc)
                raise

    async def hold(self) -> None:
        """Stop every joint where it is now (a fresh read first), torque on."""
        async with self._lock:
            if not self._torque_on:
                await self._torque(True)
                return
            await self._read()
            servos = self._commandable()
            commands = {s.joint.id: self._stop(s) for s in servos}
            try:
                if commands:
                    await self.bus.sync_write(*self._goal_items(commands))
            except DeviceError as exc:
                self._lost(exc)
                raise

    def _watchdog_units(self) -> int:
        """The armed Bus Watchdog value; 0 (off) only when the driver was made without one."""
        return 0 if self.watchdog_s is None else watchdog_units(self.watchdog_s)

    async def _set_watchdog(self, servos: Iterable[_Servo], value: int) -> None:
        items = {s.joint.id: pack_value(value, 1, signed=True) for s in servos}
        if items and self.protocol == 2:
            await self.bus.sync_write(_P2_BUS_WATCHDOG, 1, items)

    async def torque(self, on: bool) -> None:
        """Torque on without a jump (goal = present position, slow speed, then enable),
        or off."""
        async with self._lock:
            await self._torque(on)

    async def _torque(self, on: bool, servos: Sequence[_Servo] | None = None) -> None:
        self._check()
        try:
            if on:
                await self._read()
                targets = [s for s in (servos or self._commandable())
                           if s.usable and s.ticks is not None]
                await self._set_watchdog(targets, 0)  # clear a trip; re-armed below
                commands = {s.joint.id: self._stop(s, slow=True) for s in targets}
                if commands:
                    await self.bus.sync_write(*self._goal_items(commands))
                await self._enable(targets, True)
                if self.watchdog_s is not None:
                    await self._set_watchdog(targets, self._watchdog_units())
                self._torque_on = True
            else:
                targets = [s for s in (servos or self._servos) if s.configured]
                await self._set_watchdog(targets, 0)  # a limp servo needs no watchdog
                await self._enable(targets, False)
                self._torque_on = False
        except DeviceError as exc:
            self._lost(exc)
            raise

    async def _enable(self, servos: Sequence[_Servo], on: bool) -> None:
        """Torque Enable servo by servo, each write confirmed (where the servo replies)."""
        address = _P1_TORQUE_ENABLE if self.protocol == 1 else _P2_TORQUE_ENABLE
        failed = []
        for s in servos:
            try:
                reply = await self._write(s, address, bytes((int(on),)))
            except BusTimeout:
                failed.append(s)
                s.link_faults["timeout"] = f"{s.label}: no reply to torque {'on' if on else 'off'}"
                continue
            if reply is not None and self.protocol == 2 and reply.error & 0x7F:
                log.warning("%s: torque %s refused (error %d)", s.label, "on" if on else "off",
                            reply.error & 0x7F)
        if servos and len(failed) == len(servos):
            raise DeviceTimeout(self.name, "no servo confirmed torque "
                              f"{'on' if on else 'off'}")

    # -- clearing faults ---------------------------------------------------------------------

    async def clear_faults(self, joints: Iterable[str] | None = None) -> list[str]:
        """Clear latched servo faults (see the module docstring); the joints acted on.

        1.0: writes Torque Limit = Max Torque where it reads 0. 2.0: reboots servos with a
        hardware error (their torque goes off), reconfigures them and, if torque was on,
        turns it on again without a jump; clears tripped bus watchdogs and turns torque
        back on (without a jump) where a servo reset itself.
        """
        wanted = set(self.joints if joints is None else joints)
        async with self._lock:
            self._check()
            acted: list[str] = []
            servos = [s for s in self._servos if s.joint.name in wanted and s.configured]
            try:
                if self.protocol == 1:
                    for s in servos:
                        if s.torque_limit == 0:
                            await self._write(s, _P1_TORQUE_LIMIT, pack_value(s.max_torque, 2))
                            acted.append(s.joint.name)
                else:
                    rebooted = [s for s in servos if s.hardware_error]
                    for s in rebooted:
                        log.warning("%s: rebooting to clear hardware error 0x%02x", s.label,
                                    s.hardware_error)
                        await self.bus.reboot(s.joint.id)
                        acted.append(s.joint.name)
                    if rebooted:
                        await asyncio.sleep(self.reboot_wait_s)
                        for s in rebooted:
                            await self._configure(s)
                    tripped = [s for s in servos if s not in rebooted and (
                        s.watchdog == -1 or (self._torque_on and s.torque_enabled is False))]
                    if tripped:
                        await self._set_watchdog(tripped, 0)
                        acted.extend(s.joint.name for s in tripped)
                    if self._torque_on and (rebooted or tripped):
                        await self._torque(True, rebooted + tripped)
                await self._read()
            except DeviceError as exc:
                self._lost(exc)
                raise
            return acted


# -- probe ----------------------------------------------------------------------------------


async def probe(port: str, baud: int = 1_000_000, protocol: int = 1,
                ids: Iterable[int] = range(1, 6), **bus_options: Any) -> list[dict[str, Any]]:
    """Ask each id on a bus what it is; one dict per id (`answered` False if silent).

    Keys: id, answered, model, model_name, firmware, return_delay_us, position_ticks,
    position_rad (direction +1), temperature_c, voltage_v, errors (names of the conditions
    set), and torque_limit (1.0) or hardware_error_status (2.0). Raises
    `DeviceDisconnected` if the port cannot be opened.
    """
    bus = DynamixelBus(port, baud, protocol, **bus_options)
    units = Units(protocol)
    await bus.open()
    out: list[dict[str, Any]] = []
    try:
        for servo_id in ids:
            entry: dict[str, Any] = {"id": servo_id, "answered": False}
            out.append(entry)
            try:
                ping = await bus.ping(servo_id)
            except BusTimeout:
                continue
            entry["answered"] = True
            errors: list[str] = []
            try:
                if protocol == 1:
                    head = (await bus.read(servo_id, 0, 6)).params  # 1.0 ping has no model
                    model, firmware, rd = unpack_value(head[0:2]), head[2], head[5]
                    state = await bus.read(servo_id, *_P1_BLOCK)
                    p = state.params
                    ticks, volts, temp = unpack_value(p[2:4]), p[8], p[9]
                    entry["torque_limit"] = unpack_value(p[0:2])
                    errors += [kind for bit, kind in _P1_KINDS if state.error & bit]
                    if entry["torque_limit"] == 0:
                        errors.append("shutdown (torque limit 0)")
                else:
                    model, firmware = unpack_value(ping.params[0:2]), ping.params[2]
                    rd = (await bus.read(servo_id, 9, 1)).params[0]
                    p = (await bus.read(servo_id, 132, 15)).params
                    ticks = unpack_value(p[0:4], signed=True)
                    volts, temp = unpack_value(p[12:14]), p[14]
                    hw = (await bus.read(servo_id, 70, 1)).params[0]
                    entry["hardware_error_status"] = hw
                    errors += [kind for bit, kind in _HW_KINDS if hw & bit]
            except BusTimeout:
                entry["errors"] = ["stopped answering"]
                continue
            except ReadRefused as exc:
                entry["errors"] = [str(exc).removeprefix(f"{exc.device}: ")]
                continue
            entry.update(model=model, model_name=MODEL_NAMES.get(model, "unknown"),
                         firmware=firmware, return_delay_us=2 * rd, position_ticks=ticks,
                         position_rad=units.ticks_to_rad(ticks), temperature_c=float(temp),
                         voltage_v=units.volts(volts), errors=errors)
    finally:
        await bus.close()
    return out
