"""Wire-level simulator of CiA 402 servo drives on a CAN bus (python-can).

`CanDriveSimulator` serves one simulated drive per node id from a background thread that
owns its own `can.Bus`. Any CANopen master on the same bus talks to it: this package's
driver, python-canopen, a CAN monitor. Every frame is built and parsed with
`drivers.canopen.protocol` and the drive logic comes from `drivers.canopen.cia402`.

The simulator models what the documents say a drive does, not what the driver wants.

Documented rules it enforces
----------------------------
=============================================  ==========================================
rule                                           source
=============================================  ==========================================
PRE-OPERATIONAL serves SDO, SYNC, EMCY, NMT,   CiA 301 NMT state machine (as quoted by
no PDOs; STOPPED only NMT (and heartbeat)      CODESYS CANopenSlaveStack CANOPEN_STATE,
                                               CANopenNode 301/CO_NMT_Heartbeat.h)
heartbeat consumer (0x1016): monitoring of a   CiA 301 heartbeat protocol; CANopenNode
producer starts with its first heartbeat (not  301/CO_HBconsumer.h (monitoring from the
the boot-up message), runs in PRE-OPERATIONAL  first heartbeat, not boot-up; processed
and OPERATIONAL only; a missed one is a        only while pre-operational or
heartbeat event, EMCY 0x8130                   operational)
0x1029:01 on a communication error (heartbeat  CiA 301; Nanotec PD4-E manual "1029h Error
event): 0 pre-operational (only from           Behavior" (preset 00h); esd CAN-CBX-REL4
operational), 1 no change, 2 stopped;          manual 7.9.21 (heartbeat/lifeguard error
power-on value 0                               and bus off; default 0)
0x1029 is a communication object: reset        CiA 301 (0x1000-0x1FFF communication
communication restores it; 0x6007 is not       area; 0x6000- is the application's)
0x6007 abort connection option code: 0 no      CiA 402 / IEC 61800-7-201 6007h; values as
action, 1 fault signal, 2 disable voltage,     in the Elmo object dictionary
3 quick stop; <0 manufacturer-specific;        (RCPRG-ros-pkg/velmwheel, elmo
default manufacturer-specific                  common_entries.hpp) and a FAULHABER MC5005
                                               XDC (allowed 0-3, default 1)
quick stop (0x605A = 2): ramp at 0x6085, then  CiA 402 605Ah; Beckhoff AX8000 object
SWITCH ON DISABLED; 6 stays in QUICK STOP      605A (default 2; 6 = stay in quick stop
ACTIVE                                         active)
EMCY 00xxh = error reset / no error            CiA 301 emergency error codes;
                                               python-canopen canopen/emcy.py
                                               (`code & 0xFF00 == 0`)
=============================================  ==========================================

Where the documents are silent, `Quirks` (per drive, `DriveSpec.quirks`) has a value for
each plausible behaviour, and the tests run the driver against every one; its defaults are
the CiA power-on values where there are any, and otherwise the choice that leaves a joint
moving (so a test that forgets to configure the drive fails): 0x6007 = 0 no action; a
running drive that leaves OPERATIONAL keeps its last target velocity (it only stops reading
RPDOs); the heartbeat event itself triggers 0x6007.

Buses
-----
* `interface="virtual"` (python-can's in-process bus; the channel name is the bus): only
  reaches buses opened in the same process, so tests and the in-process demo use it.
* `interface="udp_multicast"` (channel = a multicast group, e.g. 239.74.163.2): reaches
  other processes; it needs `msgpack`, and it delivers a sender's own frames back to it,
  so the simulator drops the echoes of what it sent (`echo_filter`).
* `interface="socketcan"` on a vcan or a real CAN interface.
* `interface="serial"` with a pyserial URL (e.g. ``socket://127.0.0.1:PORT``): a point-to-
  point link to one other process (the tests' killed-controller test relays one).

What is simulated
-----------------
* NMT: boot-up message (0x700+node, [00]) at start, after reset node / reset
  communication and after `power_cycle`, then PRE-OPERATIONAL; start, stop,
  enter pre-operational and both resets, to one node or all (node 0). SDO is served in
  PRE-OPERATIONAL and OPERATIONAL, PDOs and EMCY only where CiA 301 allows them; in
  STOPPED a node only hears NMT and sends heartbeats.
* An object dictionary (`OBJECTS`) with access rules and the CiA 301 aborts: object does
  not exist, subindex does not exist, read-only, wrong length (when the size is
  indicated), invalid / too high / too low values, PDO mapping of an object that cannot
  be mapped or that overflows 64 bits, mapping changes while the PDO is valid
  (0x08000022) or while its entry count is not 0 (0x06010000), a malformed SDO request
  (0x05040001). Expedited transfers only: every object here fits in 4 bytes.
* PDOs as configured through SDO: COB-IDs (bit 31 = not valid), transmission types
  (TPDO: 1-240 every Nth SYNC, 0 on SYNC when the data changed, 0xFE/0xFF on change with
  inhibit time and event timer; RPDO: 0-240 acted on at the next SYNC, 0xFE/0xFF at
  once) and mappings packed from the mapped objects. Boot defaults deliberately differ
  from `cia402.pdo_configuration` (TPDO1 = statusword only, sent on change; RPDO1 =
  controlword only), so a controller must configure them, and a power cycle or reset
  node brings them back. An RPDO shorter than its mapping is dropped with EMCY 0x8210.
* The CiA 402 power state machine (`cia402.apply_controlword`), halt (controlword bit 8),
  profile velocity mode (0x6060 must be 3 for motion; 0x6061 mirrors it). In OPERATION
  ENABLED the velocity ramps toward 0x60FF at 0x6083 (speeding up) / 0x6084 (slowing
  down), capped at 0x607F (at most the spec's max_velocity); the position integrates
  (exactly, piecewise at constant acceleration) and stops dead at the software limits
  0x607D, with statusword bit 11 set while the target pushes against a limit. Quick stop
  ramps down at 0x6085, then per `Quirks.quick_stop_option`. Leaving OPERATION ENABLED any
  other way stops the motor at once (disable voltage included: a real motor coasts).
* Heartbeat producer (0x1017 ms) and consumer (0x1016 sub 1-2 = producer node << 16 |
  time ms). A heartbeat event happens at the exact instant the consumer time runs out
  (not at the next physics tick): EMCY 0x8130, the 0x1029:01 NMT reaction and the 0x6007
  reaction (`Quirks.abort_trigger`), all logged in `events()` with the position. Its
  return sends the error-reset EMCY. Heartbeats of the simulated drives reach each other.
* Faults: `inject_fault` sends EMCY (error register bits by error class, logged in
  0x1003) and goes FAULT REACTION ACTIVE (motor stopped) then FAULT; a fault reset
  (rising edge of controlword bit 7) returns to SWITCH ON DISABLED and sends the
  error-reset EMCY (`Quirks.emcy_reset_code`), unless the cause is persistent (until
  `clear_cause`). `silence_heartbeat`, `set_mute` (neither sends nor hears: a cut cable),
  `power_cycle` (off for `boot_s`, then boot defaults and a boot-up message; the position
  is kept, a persistent cause faults again).
* Garbage (malformed frames, extended / remote / error frames) is counted, never fatal.

Not simulated: segmented and block SDO, LSS, TIME, node guarding (RTR), SYNC producer,
store/restore parameters (0x1010/0x1011), modes other than profile velocity, 0x605E (an
injected fault stops the motor at once), following error, current, torque and gravity.

`main(argv)` is `bento-lfd simulate arm` for a CANopen arm: it prints where it serves and
serves until SIGINT/SIGTERM. Inspection and injection methods are thread-safe.
"""

from __future__ import annotations

import argparse
import contextlib
import logging
import math
import struct
import sys
import threading
import time
from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass, fields, replace
from typing import Any, NamedTuple

import can

from drivers.canopen import cia402 as c4
from drivers.canopen import protocol as co
from drivers.canopen.cia402 import DriveState
from drivers.canopen.protocol import Frame, NmtCommand, NmtState
from drivers.sim.serving import stop_on_signals

__all__ = [
    "ABORT_TRIGGERS",
    "DEFAULT_CHANNELS",
    "LOSS_OBJECT_ACCESS",
    "OBJECTS",
    "CanDriveSimulator",
    "DriveSpec",
    "Quirks",
    "SimCounters",
    "SimEvent",
    "default_spec",
    "main",
]

log = logging.getLogger("bento_lfd.drivers.sim.can_drives")

#: A bus name per interface when none is given (udp_multicast: python-can's IPv4 group).
DEFAULT_CHANNELS = {"virtual": "bento-can", "socketcan": "vcan0",
                    "udp_multicast": "239.74.163.2"}

_INVALID = 0x80000000  # PDO COB-ID bit 31: PDO not valid
_FRAME_29BIT = 0x20000000
_FAULT_REACTION_S = 0.01  # FAULT REACTION ACTIVE is visible this long before FAULT
_ECHO_WINDOW_S = 1.0
_LOG_SIZE = 10_000
_HISTORY = 8  # entries in 0x1003
VENDOR_ID = 0x00000000  # unassigned: this is a simulator
PRODUCT_CODE = 0x00000402
REVISION = 0x00010000

# Abort codes used here (meanings in protocol.ABORT_CODES).
_A_COMMAND = 0x05040001
_A_UNSUPPORTED = 0x06010000
_A_READ_ONLY = 0x06010002
_A_NO_OBJECT = 0x06020000
_A_NOT_MAPPABLE = 0x06040041
_A_MAP_TOO_LONG = 0x06040042
_A_INCOMPATIBLE = 0x06040043
_A_LENGTH = 0x06070010
_A_NO_SUBINDEX = 0x06090011
_A_VALUE = 0x06090030
_A_TOO_HIGH = 0x06090031
_A_TOO_LOW = 0x06090032
_A_MAX_BELOW_MIN = 0x06090036
_A_DEVICE_STATE = 0x08000022
_A_NO_DATA = 0x08000024


class _Abort(Exception):
    def __init__(self, code: int) -> None:
        super().__init__(co.abort_message(code))
        self.code = code


class _Obj(NamedTuple):
    size: int  # bytes
    signed: bool
    writable: bool
    mappable: str  # "" no, "t" into TPDOs, "rt" into RPDOs and TPDOs


def _object_table() -> dict[tuple[int, int], _Obj]:
    table: dict[tuple[int, int], _Obj] = {}

    def add(index: int, sub: int, size: int, signed: bool = False, writable: bool = False,
            mappable: str = "") -> None:
        table[(index, sub)] = _Obj(size, signed, writable, mappable)

    add(c4.DEVICE_TYPE, 0, 4)
    add(c4.ERROR_REGISTER, 0, 1)
    add(c4.PRE_DEFINED_ERROR_FIELD, 0, 1, writable=True)  # write 0 to clear
    for sub in range(1, _HISTORY + 1):
        add(c4.PRE_DEFINED_ERROR_FIELD, sub, 4)
    add(c4.CONSUMER_HEARTBEAT, 0, 1)
    add(c4.CONSUMER_HEARTBEAT, 1, 4, writable=True)
    add(c4.CONSUMER_HEARTBEAT, 2, 4, writable=True)
    add(c4.PRODUCER_HEARTBEAT, 0, 2, writable=True)
    for sub in range(5):
        add(c4.IDENTITY, sub, 1 if sub == 0 else 4)
    add(c4.ERROR_BEHAVIOUR, 0, 1)
    add(c4.ERROR_BEHAVIOUR, 1, 1, writable=True)
    add(c4.ABORT_CONNECTION_OPTION, 0, 2, signed=True, writable=True)
    for n in range(4):
        add(c4.RPDO_COMM + n, 0, 1)
        add(c4.RPDO_COMM + n, 1, 4, writable=True)
        add(c4.RPDO_COMM + n, 2, 1, writable=True)
        add(c4.TPDO_COMM + n, 0, 1)
        add(c4.TPDO_COMM + n, 1, 4, writable=True)
        add(c4.TPDO_COMM + n, 2, 1, writable=True)
        add(c4.TPDO_COMM + n, 3, 2, writable=True)  # inhibit time, 100 us
        add(c4.TPDO_COMM + n, 5, 2, writable=True)  # event timer, ms
        for base in (c4.RPDO_MAP, c4.TPDO_MAP):
            add(base + n, 0, 1, writable=True)
            for sub in range(1, 9):
                add(base + n, sub, 4, writable=True)
    add(c4.CONTROLWORD, 0, 2, writable=True, mappable="rt")
    add(c4.STATUSWORD, 0, 2, mappable="t")
    add(c4.MODES_OF_OPERATION, 0, 1, signed=True, writable=True, mappable="rt")
    add(c4.MODES_DISPLAY, 0, 1, signed=True, mappable="t")
    add(c4.POSITION_ACTUAL, 0, 4, signed=True, mappable="t")
    add(c4.VELOCITY_ACTUAL, 0, 4, signed=True, mappable="t")
    add(c4.SOFTWARE_POSITION_LIMIT, 0, 1)
    add(c4.SOFTWARE_POSITION_LIMIT, 1, 4, signed=True, writable=True)
    add(c4.SOFTWARE_POSITION_LIMIT, 2, 4, signed=True, writable=True)
    add(c4.MAX_PROFILE_VELOCITY, 0, 4, writable=True)
    add(c4.PROFILE_ACCELERATION, 0, 4, writable=True)
    add(c4.PROFILE_DECELERATION, 0, 4, writable=True)
    add(c4.QUICK_STOP_DECELERATION, 0, 4, writable=True)
    add(c4.TARGET_VELOCITY, 0, 4, signed=True, writable=True, mappable="rt")
    add(c4.SUPPORTED_DRIVE_MODES, 0, 4)
    return table


#: (index, subindex) -> size, signedness, access, PDO mappability of every object served.
OBJECTS = _object_table()
_INDICES = frozenset(index for index, _ in OBJECTS)


#: How a drive answers SDO access to 0x1029:01 / 0x6007 (`Quirks`): "rw" as CiA defines
#: it; "missing" 0x06020000 object does not exist; "no_subindex" 0x06090011; "read_only"
#: 0x06010002 on a write; "ignores_write" acknowledges a write and keeps its value.
LOSS_OBJECT_ACCESS = ("rw", "missing", "no_subindex", "read_only", "ignores_write")
#: Which events run the 0x6007 reaction (`Quirks.abort_trigger`): "heartbeat" the heartbeat
#: event itself; "heartbeat_and_stopped" that, entering NMT STOPPED and reset communication;
#: "leave_operational" only a change out of NMT OPERATIONAL (by 0x1029 or a command).
ABORT_TRIGGERS = ("heartbeat", "heartbeat_and_stopped", "leave_operational")


@dataclass(frozen=True)
class Quirks:
    """What a drive does where CiA 301 / CiA 402 leave it to the manufacturer or say
    nothing (module docstring). Each field's values are every plausible behaviour."""

    #: 0x1029:01 at power-on and after reset communication (CiA 301: 0, pre-operational).
    error_behaviour_default: int = 0
    #: 0x6007 at power-on (manufacturer-specific: 0 no action here, 1 on a FAULHABER MC5005).
    abort_connection_default: int = 0
    #: SDO access to 0x1029:01 and to 0x6007 (`LOSS_OBJECT_ACCESS`).
    error_behaviour_access: str = "rw"
    abort_connection_access: str = "rw"
    #: The 0x6007 values the drive supports; another write is aborted 0x06090030.
    abort_connection_values: tuple[int, ...] = (0, 1, 2, 3)
    #: What runs the 0x6007 reaction (`ABORT_TRIGGERS`).
    abort_trigger: str = "heartbeat"
    #: 0x6007 = 3 done as "quick_stop" (QUICK STOP ACTIVE, then per quick_stop_option) or
    #: as "fault" (FAULT REACTION ACTIVE ramping at 0x6085, then FAULT).
    abort_quick_stop_as: str = "quick_stop"
    #: 0x605A: 2 ends a quick stop in SWITCH ON DISABLED, 6 stays in QUICK STOP ACTIVE.
    quick_stop_option: int = 2
    #: A running drive that leaves OPERATIONAL with no 0x6007 reaction: "keeps_velocity"
    #: (it only stops reading RPDOs) or "quick_stop".
    leaving_operational: str = "keeps_velocity"
    #: The EMCY code of an error reset (CiA 301: any 00xxh).
    emcy_reset_code: int = 0x0000

    def __post_init__(self) -> None:
        for name in ("error_behaviour_access", "abort_connection_access"):
            if getattr(self, name) not in LOSS_OBJECT_ACCESS:
                raise ValueError(f"{name} must be one of {LOSS_OBJECT_ACCESS}")
        if self.abort_trigger not in ABORT_TRIGGERS:
            raise ValueError(f"abort_trigger must be one of {ABORT_TRIGGERS}")
        if self.abort_quick_stop_as not in ("quick_stop", "fault"):
            raise ValueError("abort_quick_stop_as must be quick_stop or fault")
        if self.quick_stop_option not in (2, 6):
            raise ValueError("quick_stop_option must be 2 or 6")
        if self.leaving_operational not in ("keeps_velocity", "quick_stop"):
            raise ValueError("leaving_operational must be keeps_velocity or quick_stop")
        if not 0 <= self.emcy_reset_code <= 0x00FF:
            raise ValueError("emcy_reset_code must be 0x0000-0x00FF")
        if not 0 <= self.error_behaviour_default <= 0xFF:
            raise ValueError("error_behaviour_default must be a u8")
        if not -0x8000 <= self.abort_connection_default <= 0x7FFF:
            raise ValueError("abort_connection_default must be an i16")


class SimEvent(NamedTuple):
    """Something a drive did by itself: `kind` "state" (power state, detail = the new
    state), "nmt", "heartbeat_lost" (`ref_t`/`ref_position`: when the producer was last
    heard, and where the drive was then), "heartbeat_back", "abort_connection",
    "standstill" (a quick stop or fault-reaction ramp reached velocity 0). Times are the
    simulator's monotonic clock, positions counts (not rounded)."""

    t: float
    node: int
    kind: str
    position: float
    detail: str
    ref_t: float | None = None
    ref_position: float | None = None


@dataclass
class DriveSpec:
    """One simulated drive. Positions in encoder counts, velocities in counts/s."""

    node: int
    position: int = 0
    min_position: int = -100_000  # software limits, 0x607D sub 1 / sub 2
    max_position: int = 100_000
    max_velocity: int = 50_000  # hard cap; 0x607F may lower it
    acceleration: int = 100_000  # counts/s², boot value of 0x6083 and 0x6084
    quirks: Quirks = Quirks()

    def __post_init__(self) -> None:
        if not 1 <= self.node <= co.MAX_NODE:
            raise ValueError(f"node id {self.node} is outside 1..127")
        if not self.min_position <= self.position <= self.max_position:
            raise ValueError(f"node {self.node}: position {self.position} is outside its "
                             f"limits {self.min_position}..{self.max_position}")
        for name in ("min_position", "max_position", "position"):
            if not -(1 << 31) <= getattr(self, name) < (1 << 31):
                raise ValueError(f"node {self.node}: {name} does not fit an int32")
        if not 0 < self.max_velocity < (1 << 31):
            raise ValueError(f"node {self.node}: max_velocity must be positive")
        if not 0 < self.acceleration < (1 << 32):
            raise ValueError(f"node {self.node}: acceleration must be positive")


def default_spec(node: int) -> DriveSpec:
    """The spec `--nodes` uses: centred at 0, ±100,000 counts, 50,000 counts/s."""
    return DriveSpec(node)


@dataclass
class SimCounters:
    frames_in: int = 0  # frames taken off the bus (echoes included)
    frames_out: int = 0  # frames put on the bus
    malformed: int = 0  # frames that broke the protocol (ProtocolError)
    foreign: int = 0  # extended, remote, error or FD frames: not CANopen here
    echoes: int = 0  # own frames handed back by the bus and dropped
    nmt_commands: int = 0
    syncs: int = 0
    sdo_requests: int = 0
    sdo_aborts: int = 0  # aborts sent
    rpdos: int = 0  # RPDOs acted on
    rpdo_errors: int = 0  # RPDOs dropped (too short)
    tpdos: int = 0
    emcys: int = 0
    heartbeats: int = 0  # heartbeats and boot-up messages sent
    muted: int = 0  # frames a muted or powered-off node did not send
    send_errors: int = 0
    recv_errors: int = 0


def _defaults(spec: DriveSpec) -> dict[tuple[int, int], int]:
    node = spec.node
    od: dict[tuple[int, int], int] = {key: 0 for key in OBJECTS}
    od[(c4.DEVICE_TYPE, 0)] = c4.DEVICE_TYPE_SERVO
    od[(c4.CONSUMER_HEARTBEAT, 0)] = 2
    od[(c4.IDENTITY, 0)] = 4
    od[(c4.IDENTITY, 1)] = VENDOR_ID
    od[(c4.IDENTITY, 2)] = PRODUCT_CODE
    od[(c4.IDENTITY, 3)] = REVISION
    od[(c4.IDENTITY, 4)] = 0x5100_0000 + node
    for n in range(4):
        od[(c4.RPDO_COMM + n, 0)] = 2
        od[(c4.RPDO_COMM + n, 1)] = (co.RPDO[n] + node) | (0 if n == 0 else _INVALID)
        od[(c4.RPDO_COMM + n, 2)] = 0xFF
        od[(c4.TPDO_COMM + n, 0)] = 5
        od[(c4.TPDO_COMM + n, 1)] = (co.TPDO[n] + node) | (0 if n == 0 else _INVALID)
        od[(c4.TPDO_COMM + n, 2)] = 0xFF
    # Boot mappings unlike the controller's layout, so that it must write its own.
    maps = {
        c4.RPDO_MAP: [c4.mapping_entry(c4.CONTROLWORD, 0, 16)],
        c4.RPDO_MAP + 1: [c4.mapping_entry(c4.CONTROLWORD, 0, 16),
                          c4.mapping_entry(c4.MODES_OF_OPERATION, 0, 8)],
        c4.TPDO_MAP: [c4.mapping_entry(c4.STATUSWORD, 0, 16)],
        c4.TPDO_MAP + 1: [c4.mapping_entry(c4.STATUSWORD, 0, 16),
                          c4.mapping_entry(c4.MODES_DISPLAY, 0, 8)],
    }
    for index, entries in maps.items():
        od[(index, 0)] = len(entries)
        for i, entry in enumerate(entries):
            od[(index, i + 1)] = entry
    od[(c4.SOFTWARE_POSITION_LIMIT, 0)] = 2
    od[(c4.SOFTWARE_POSITION_LIMIT, 1)] = spec.min_position
    od[(c4.SOFTWARE_POSITION_LIMIT, 2)] = spec.max_position
    od[(c4.MAX_PROFILE_VELOCITY, 0)] = spec.max_velocity
    od[(c4.PROFILE_ACCELERATION, 0)] = spec.acceleration
    od[(c4.PROFILE_DECELERATION, 0)] = spec.acceleration
    od[(c4.QUICK_STOP_DECELERATION, 0)] = min(2 * spec.acceleration, 0xFFFFFFFF)
    od[(c4.SUPPORTED_DRIVE_MODES, 0)] = 1 << (c4.PROFILE_VELOCITY_MODE - 1)
    od[(c4.ERROR_BEHAVIOUR, 0)] = 1
    od[(c4.ERROR_BEHAVIOUR, 1)] = spec.quirks.error_behaviour_default
    od[(c4.ABORT_CONNECTION_OPTION, 0)] = spec.quirks.abort_connection_default
    return od


def _register_bits(code: int) -> int:
    """Error register (0x1001) bits for an error code: bit 0 generic always, then the
    class: 1 current, 2 voltage, 3 temperature, 4 communication, 5 profile, 7 vendor."""
    bits = 0x01
    if code & 0xFF00 == 0xFF00:
        bits |= 0x80
    elif code & 0xF000 == 0x2000:
        bits |= 0x02
    elif code & 0xF000 == 0x3000:
        bits |= 0x04
    elif code & 0xF000 == 0x4000:
        bits |= 0x08
    elif code & 0xFF00 in (0x8100, 0x8200):
        bits |= 0x10
    elif code & 0xF000 == 0x8000:
        bits |= 0x20
    return bits


def _clamp32(value: float) -> int:
    return max(-(1 << 31), min((1 << 31) - 1, round(value)))


def _approach(value: float, target: float, step: float) -> float:
    if value < target:
        return min(value + step, target)
    return max(value - step, target)


class _Drive:
    """One simulated CiA 402 drive: object dictionary, NMT and power state, motion."""

    def __init__(self, spec: DriveSpec, sim: CanDriveSimulator, now: float) -> None:
        self.spec = spec
        self.quirks = spec.quirks
        self.node = spec.node
        self.sim = sim
        self.pos = float(spec.position)
        self._state = DriveState.NOT_READY_TO_SWITCH_ON
        self.nmt = NmtState.BOOTUP
        self.cause: int | None = None  # persistent fault cause
        self.silent = False
        self.muted = False
        self.power_off(now, 0.0)

    # -- life cycle --------------------------------------------------------------------------

    def power_off(self, now: float, off_s: float) -> None:
        """Everything back to power-on values; the boot completes at now + off_s."""
        self.od = _defaults(self.spec)
        self.state = DriveState.NOT_READY_TO_SWITCH_ON
        self.nmt = NmtState.BOOTUP
        self.fault_ramp = False  # FAULT REACTION ACTIVE ramps at 0x6085 (else stops at once)
        self.vel = 0.0
        self.target = 0.0
        self.pushing = False
        self.last_t = now
        self.error_register = 0
        self.history: list[int] = []
        self.fault_reaction_until: float | None = None
        self.boot_at: float | None = now + off_s
        self._reset_comm_state()

    def _reset_comm_state(self) -> None:
        self.hb_next: float | None = None
        self.hb_seen: dict[int, float] = {}  # producer -> last heard (monitoring started)
        self.hb_pos: dict[int, float] = {}  # producer -> where this drive was then
        self.hb_lost: set[int] = set()  # producers whose heartbeat event has happened
        self.sync_count = [0, 0, 0, 0]
        self.tpdo_last: list[bytes | None] = [None] * 4
        self.tpdo_last_t = [-math.inf] * 4
        self.rpdo_pending: list[bytes | None] = [None] * 4

    def reset_communication(self, now: float) -> None:
        self.advance(now)
        if self.quirks.abort_trigger == "heartbeat_and_stopped":
            self.abort_connection(now, "reset communication")
        defaults = _defaults(self.spec)
        for key in self.od:
            if 0x1000 <= key[0] <= 0x1FFF:
                self.od[key] = defaults[key]
        self.od[(c4.PRE_DEFINED_ERROR_FIELD, 0)] = len(self.history)
        self._reset_comm_state()
        self.set_nmt(NmtState.BOOTUP, now)
        self.boot(now)

    def boot(self, now: float) -> None:
        self.boot_at = None
        self.last_t = now
        self.sim._emit(self, co.heartbeat(self.node, NmtState.BOOTUP), now)
        self.nmt = NmtState.PRE_OPERATIONAL
        self.sim._event(self, now, "nmt", "boot-up, pre-operational")
        if self.state is DriveState.NOT_READY_TO_SWITCH_ON:
            self.state = DriveState.SWITCH_ON_DISABLED  # transition 1
        self._heartbeat_period_changed(now)
        if self.cause is not None:
            self.fault(self.cause, now)

    @property
    def listening(self) -> bool:
        return not self.muted and self.boot_at is None

    @property
    def state(self) -> DriveState:
        return self._state

    @state.setter
    def state(self, new: DriveState) -> None:
        if new is not self._state:
            self._state = new
            self.sim._event(self, self.last_t, "state", new.value)

    def set_nmt(self, new: NmtState, now: float) -> None:
        old = self.nmt
        if new is not old:
            self.advance(now)
        self.nmt = new
        if new is not old and new is not NmtState.BOOTUP:
            self.sim._event(self, now, "nmt", new.name.lower())
        if new in (NmtState.STOPPED, NmtState.BOOTUP):
            self.hb_seen.clear()  # the consumer stops; it starts again with a heartbeat
        trigger = self.quirks.abort_trigger
        if trigger == "heartbeat_and_stopped" and new is NmtState.STOPPED \
                and old is not NmtState.STOPPED:
            self.abort_connection(now, "NMT stopped")
        if old is NmtState.OPERATIONAL and new is not NmtState.OPERATIONAL:
            self.rpdo_pending = [None] * 4
            if trigger == "leave_operational":
                self.abort_connection(now, f"NMT {new.name.lower()}")
            elif (self.state is DriveState.OPERATION_ENABLED
                  and self.quirks.leaving_operational == "quick_stop"):
                self.state = DriveState.QUICK_STOP_ACTIVE
            # else: nothing tells it to stop; the last target velocity stays in force
        if new is NmtState.OPERATIONAL and old is not NmtState.OPERATIONAL:
            self.tpdo_last = [None] * 4  # event-driven TPDOs go out once on entry
            self.sync_count = [0, 0, 0, 0]

    # -- object dictionary -------------------------------------------------------------------

    def statusword(self) -> int:
        reached = (self.state is DriveState.OPERATION_ENABLED
                   and abs(self.vel - self.target) < 0.5)
        return c4.statusword_for(self.state, target_reached=reached,
                                 internal_limit=self.pushing)

    def _loss_object(self, index: int, sub: int, write: bool) -> bool:
        """The access quirks of 0x1029:01 and 0x6007; raises _Abort. False: ignore the
        write (acknowledged, value kept)."""
        if index == c4.ERROR_BEHAVIOUR:
            access = self.quirks.error_behaviour_access
            if access == "missing" or (access == "no_subindex" and sub == 1):
                raise _Abort(_A_NO_OBJECT if access == "missing" else _A_NO_SUBINDEX)
        elif index == c4.ABORT_CONNECTION_OPTION:
            access = self.quirks.abort_connection_access
            if access in ("missing", "no_subindex"):
                raise _Abort(_A_NO_OBJECT if access == "missing" else _A_NO_SUBINDEX)
        else:
            return True
        if write and access == "read_only":
            raise _Abort(_A_READ_ONLY)
        return not (write and access == "ignores_write")

    def read(self, index: int, sub: int) -> int:
        key = (index, sub)
        if key not in OBJECTS:
            raise _Abort(_A_NO_SUBINDEX if index in _INDICES else _A_NO_OBJECT)
        self._loss_object(index, sub, write=False)
        if index == c4.ERROR_BEHAVIOUR and sub == 0 \
                and self.quirks.error_behaviour_access == "no_subindex":
            return 0
        if index == c4.STATUSWORD:
            return self.statusword()
        if index == c4.POSITION_ACTUAL:
            return _clamp32(self.pos)
        if index == c4.VELOCITY_ACTUAL:
            return _clamp32(self.vel)
        if index == c4.MODES_DISPLAY:
            return self.od[(c4.MODES_OF_OPERATION, 0)]
        if index == c4.ERROR_REGISTER:
            return self.error_register
        if index == c4.PRE_DEFINED_ERROR_FIELD and sub > 0:
            if sub > len(self.history):
                raise _Abort(_A_NO_DATA)
            return self.history[sub - 1]
        return self.od[key]

    def write(self, index: int, sub: int, value: int, now: float) -> None:
        """An SDO or RPDO write, with the object's rules; raises _Abort."""
        key = (index, sub)
        obj = OBJECTS.get(key)
        if obj is None:
            raise _Abort(_A_NO_SUBINDEX if index in _INDICES else _A_NO_OBJECT)
        if not obj.writable:
            raise _Abort(_A_READ_ONLY)
        if not self._loss_object(index, sub, write=True):
            return
        if index == c4.CONTROLWORD:
            self._controlword(value, now)
            return
        if index == c4.ERROR_BEHAVIOUR and not (value <= 2 or value >= 0x80):
            raise _Abort(_A_VALUE)  # 3-0x7F are reserved (0x80-0xFF: manufacturer's)
        if index == c4.ABORT_CONNECTION_OPTION \
                and value not in self.quirks.abort_connection_values:
            raise _Abort(_A_VALUE)
        if index == c4.MODES_OF_OPERATION and value not in (0, c4.PROFILE_VELOCITY_MODE):
            raise _Abort(_A_VALUE)  # only profile velocity (or none) is simulated
        if index in (c4.PROFILE_ACCELERATION, c4.PROFILE_DECELERATION,
                     c4.QUICK_STOP_DECELERATION) and value == 0:
            raise _Abort(_A_TOO_LOW)
        if index == c4.MAX_PROFILE_VELOCITY:
            if value == 0:
                raise _Abort(_A_TOO_LOW)
            if value > self.spec.max_velocity:
                raise _Abort(_A_TOO_HIGH)
        if index == c4.SOFTWARE_POSITION_LIMIT:
            lo = value if sub == 1 else self.od[(index, 1)]
            hi = value if sub == 2 else self.od[(index, 2)]
            if lo > hi:
                raise _Abort(_A_MAX_BELOW_MIN)
        if index == c4.PRE_DEFINED_ERROR_FIELD:
            if value != 0:
                raise _Abort(_A_VALUE)
            self.history.clear()
        if index == c4.CONSUMER_HEARTBEAT:
            self._check_consumer(sub, value)
        if c4.RPDO_COMM <= index <= c4.RPDO_COMM + 3 or c4.TPDO_COMM <= index <= c4.TPDO_COMM + 3:
            self._check_comm(index, sub, value)
        if c4.RPDO_MAP <= index <= c4.RPDO_MAP + 3 or c4.TPDO_MAP <= index <= c4.TPDO_MAP + 3:
            self._check_mapping(index, sub, value)
        if index in (c4.TARGET_VELOCITY, c4.MODES_OF_OPERATION, c4.MAX_PROFILE_VELOCITY,
                     c4.PROFILE_ACCELERATION, c4.PROFILE_DECELERATION,
                     c4.QUICK_STOP_DECELERATION, c4.SOFTWARE_POSITION_LIMIT):
            self.advance(now)  # the old value acted until now
        self.od[key] = value
        if index == c4.PRODUCER_HEARTBEAT:
            self._heartbeat_period_changed(now)
        if index == c4.CONSUMER_HEARTBEAT:
            producer = (value >> 16) & 0xFF
            self.hb_seen.pop(producer, None)  # monitoring restarts
            self.hb_lost.discard(producer)
        if c4.TPDO_COMM <= index <= c4.TPDO_COMM + 3 and sub == 1 and not value & _INVALID:
            n = index - c4.TPDO_COMM
            self.tpdo_last[n], self.sync_count[n] = None, 0

    def _check_consumer(self, sub: int, value: int) -> None:
        producer, ms = (value >> 16) & 0xFF, value & 0xFFFF
        if value >> 24 or producer > co.MAX_NODE:
            raise _Abort(_A_VALUE)
        if producer and ms:
            for other in (1, 2):
                v = self.od[(c4.CONSUMER_HEARTBEAT, other)]
                if other != sub and (v >> 16) & 0xFF == producer and v & 0xFFFF:
                    raise _Abort(_A_INCOMPATIBLE)  # one entry per producer

    def _check_comm(self, index: int, sub: int, value: int) -> None:
        rx = index < c4.TPDO_COMM
        if sub == 1:
            if value & _FRAME_29BIT or value & 0x1FFFF800 or not value & 0x7FF:
                raise _Abort(_A_VALUE)  # 11-bit identifiers only, never 0
            current = self.od[(index, 1)]
            if (not current & _INVALID and not value & _INVALID
                    and current & 0x7FF != value & 0x7FF):
                raise _Abort(_A_VALUE)  # a valid PDO's identifier cannot change
        elif sub == 2 and not (value <= 240 or value in (0xFE, 0xFF)):
            raise _Abort(_A_VALUE)  # RTR-only (0xFC/0xFD) and reserved types
        elif sub in (3, 5) and rx:
            raise _Abort(_A_NO_SUBINDEX)

    def _mappable(self, entry: int, rx: bool) -> bool:
        obj = OBJECTS.get((entry >> 16, (entry >> 8) & 0xFF))
        return (obj is not None and ("r" if rx else "t") in obj.mappable
                and entry & 0xFF == 8 * obj.size)

    def _check_mapping(self, index: int, sub: int, value: int) -> None:
        rx = index < c4.TPDO_MAP
        comm = (c4.RPDO_COMM if rx else c4.TPDO_COMM) + (index & 0x3)
        if not self.od[(comm, 1)] & _INVALID:
            raise _Abort(_A_DEVICE_STATE)  # disable the PDO first
        if sub == 0:
            if value > 8:
                raise _Abort(_A_TOO_HIGH)
            entries = [self.od[(index, s)] for s in range(1, value + 1)]
            if not all(self._mappable(e, rx) for e in entries):
                raise _Abort(_A_NOT_MAPPABLE)
            if sum(e & 0xFF for e in entries) > 64:
                raise _Abort(_A_MAP_TOO_LONG)
        else:
            if self.od[(index, 0)] != 0:
                raise _Abort(_A_UNSUPPORTED)  # set the entry count to 0 first
            if value and not self._mappable(value, rx):
                raise _Abort(_A_NOT_MAPPABLE)

    def _heartbeat_period_changed(self, now: float) -> None:
        ms = self.od[(c4.PRODUCER_HEARTBEAT, 0)]
        self.hb_next = now + ms / 1000 if ms else None

    # -- PDOs --------------------------------------------------------------------------------

    def pdo_cob(self, comm_index: int) -> int | None:
        value = self.od[(comm_index, 1)]
        return None if value & _INVALID else value & 0x7FF

    def _mapping(self, map_index: int) -> list[tuple[int, int, int]]:
        count = self.od[(map_index, 0)]
        entries = [self.od[(map_index, s)] for s in range(1, count + 1)]
        return [(e >> 16, (e >> 8) & 0xFF, (e & 0xFF) // 8) for e in entries]

    def tpdo_data(self, n: int) -> bytes:
        out = bytearray()
        for index, sub, size in self._mapping(c4.TPDO_MAP + n):
            value = self.read(index, sub)
            out += (value & ((1 << (8 * size)) - 1)).to_bytes(size, "little")
        return bytes(out)

    def on_rpdo(self, n: int, data: bytes, now: float) -> None:
        if self.nmt is not NmtState.OPERATIONAL:
            return
        if self.od[(c4.RPDO_COMM + n, 2)] <= 240:
            self.rpdo_pending[n] = data  # synchronous: acted on at the next SYNC
        else:
            self.apply_rpdo(n, data, now)

    def apply_rpdo(self, n: int, data: bytes, now: float) -> None:
        mapping = self._mapping(c4.RPDO_MAP + n)
        if len(data) < sum(size for _, _, size in mapping):
            self.sim.counters.rpdo_errors += 1
            self.emergency(0x8210, now, latch=False)
            return
        self.sim.counters.rpdos += 1
        offset = 0
        for index, sub, size in mapping:
            value = co.int_from(data[offset:offset + size], OBJECTS[(index, sub)].signed)
            offset += size
            with contextlib.suppress(_Abort):  # an invalid mapped value is not applied
                self.write(index, sub, value, now)

    def send_tpdo(self, n: int, now: float) -> None:
        cob = self.pdo_cob(c4.TPDO_COMM + n)
        if cob is None:
            return
        data = self.tpdo_data(n)
        self.tpdo_last[n], self.tpdo_last_t[n] = data, now
        self.sim.counters.tpdos += 1
        self.sim._emit(self, Frame(cob, data), now)

    def on_sync(self, now: float) -> None:
        if self.nmt is not NmtState.OPERATIONAL:
            return
        self.advance(now)
        for n in range(4):
            pending = self.rpdo_pending[n]
            if pending is not None:
                self.rpdo_pending[n] = None
                self.apply_rpdo(n, pending, now)
        for n in range(4):
            if self.pdo_cob(c4.TPDO_COMM + n) is None:
                continue
            kind = self.od[(c4.TPDO_COMM + n, 2)]
            if 1 <= kind <= 240:
                self.sync_count[n] += 1
                if self.sync_count[n] >= kind:
                    self.sync_count[n] = 0
                    self.send_tpdo(n, now)
            elif kind == 0 and self.tpdo_data(n) != self.tpdo_last[n]:
                self.send_tpdo(n, now)

    def _event_tpdos(self, now: float) -> None:
        for n in range(4):
            if (self.pdo_cob(c4.TPDO_COMM + n) is None
                    or self.od[(c4.TPDO_COMM + n, 2)] < 0xFE):
                continue
            since = now - self.tpdo_last_t[n]
            inhibit = self.od[(c4.TPDO_COMM + n, 3)] * 1e-4
            timer = self.od[(c4.TPDO_COMM + n, 5)] * 1e-3
            changed = self.tpdo_data(n) != self.tpdo_last[n]
            if (changed and since >= inhibit) or (timer and since >= timer):
                self.send_tpdo(n, now)

    # -- power state machine and faults -------------------------------------------------------

    def _controlword(self, value: int, now: float) -> None:
        self.advance(now)
        previous = self.od[(c4.CONTROLWORD, 0)]
        self.od[(c4.CONTROLWORD, 0)] = value
        new = c4.apply_controlword(self.state, value, previous)
        if self.state is DriveState.FAULT and new is DriveState.SWITCH_ON_DISABLED:
            if self.cause is not None:
                return  # the cause is still there: the drive stays in FAULT
            self.error_register = 0
            self.state = new
            self.emergency(self.quirks.emcy_reset_code, now, latch=False)
            return
        if (self.state is DriveState.QUICK_STOP_ACTIVE and self.quirks.quick_stop_option == 6
                and c4.controlword_command(value) == "enable_operation"):
            new = DriveState.OPERATION_ENABLED  # transition 16 (option codes 5-8 only)
        self.set_state(new)

    def set_state(self, new: DriveState) -> None:
        if new is not self.state and not (self.state is DriveState.OPERATION_ENABLED
                                          and new is DriveState.QUICK_STOP_ACTIVE):
            self.vel = 0.0  # leaving OPERATION ENABLED other than by quick stop
        self.state = new

    def emergency(self, code: int, now: float, *, latch: bool = True) -> None:
        register = self.error_register | (_register_bits(code) if code & 0xFF00 else 0)
        if latch:
            self.error_register = register
            self.history.insert(0, code)
            del self.history[_HISTORY:]
            self.od[(c4.PRE_DEFINED_ERROR_FIELD, 0)] = len(self.history)
        if self.nmt in (NmtState.PRE_OPERATIONAL, NmtState.OPERATIONAL):
            self.sim.counters.emcys += 1
            self.sim._emit(self, co.emcy(self.node, code, register), now)

    def fault(self, code: int, now: float, *, ramp: bool = False) -> None:
        """EMCY `code` (0: none), then FAULT REACTION ACTIVE: the motor stops at once, or
        with `ramp` at the quick-stop deceleration; then FAULT."""
        self.advance(now)
        if code:
            self.emergency(code, now)
        if self.state not in (DriveState.FAULT, DriveState.FAULT_REACTION_ACTIVE):
            self.fault_ramp = ramp
            if not ramp:
                self.vel = 0.0
            self.state = DriveState.FAULT_REACTION_ACTIVE
            self.fault_reaction_until = now + _FAULT_REACTION_S

    def abort_connection(self, now: float, why: str) -> None:
        """The 0x6007 reaction (CiA 402 abort connection option code)."""
        code = self.od[(c4.ABORT_CONNECTION_OPTION, 0)]
        state = self.state
        self.sim._event(self, now, "abort_connection", f"{why}: 0x6007 = {code}")
        moving = state in (DriveState.OPERATION_ENABLED, DriveState.QUICK_STOP_ACTIVE)
        if code == c4.AbortConnection.FAULT:
            self.fault(0, now)
            self.error_register |= 0x11  # generic + communication
        elif code == c4.AbortConnection.DISABLE_VOLTAGE:
            if state in (DriveState.READY_TO_SWITCH_ON, DriveState.SWITCHED_ON,
                         DriveState.OPERATION_ENABLED, DriveState.QUICK_STOP_ACTIVE):
                self.set_state(DriveState.SWITCH_ON_DISABLED)  # power stage off
        elif code == c4.AbortConnection.QUICK_STOP:
            if moving and self.quirks.abort_quick_stop_as == "fault":
                self.fault(0, now, ramp=True)
                self.error_register |= 0x11
            elif state is DriveState.OPERATION_ENABLED:
                self.set_state(DriveState.QUICK_STOP_ACTIVE)  # transition 11
            elif state in (DriveState.READY_TO_SWITCH_ON, DriveState.SWITCHED_ON):
                self.set_state(DriveState.SWITCH_ON_DISABLED)  # transitions 7, 10
        # 0 (no action) and the manufacturer's negative codes: nothing

    # -- heartbeat consumer -------------------------------------------------------------------

    def _heartbeat_due(self) -> tuple[float, int] | None:
        """(when, producer) of the next heartbeat event, if any producer is monitored."""
        due: tuple[float, int] | None = None
        for sub in (1, 2):
            value = self.od[(c4.CONSUMER_HEARTBEAT, sub)]
            producer, ms = (value >> 16) & 0xFF, value & 0xFFFF
            seen = self.hb_seen.get(producer) if producer and ms else None
            if seen is not None and (due is None or seen + ms / 1000 < due[0]):
                due = (seen + ms / 1000, producer)
        return due

    def heard_heartbeat(self, producer: int, now: float) -> None:
        """A heartbeat (not a boot-up message) of `producer` reached this drive."""
        self.advance(now)  # an event that fell due before it happens first
        if self.nmt not in (NmtState.PRE_OPERATIONAL, NmtState.OPERATIONAL):
            return  # the consumer runs only in pre-operational and operational
        self.hb_seen[producer] = now
        self.hb_pos[producer] = self.pos
        if producer in self.hb_lost:
            self.hb_lost.discard(producer)
            self.sim._event(self, now, "heartbeat_back", f"node {producer}")
            if not self.hb_lost and self.state not in (DriveState.FAULT,
                                                       DriveState.FAULT_REACTION_ACTIVE):
                self.error_register = 0
                self.emergency(self.quirks.emcy_reset_code, now, latch=False)

    def _heartbeat_event(self, producer: int, t: float) -> None:
        """CiA 301 heartbeat event at `t`: EMCY 0x8130, then the reactions."""
        seen = self.hb_seen.pop(producer)
        self.hb_lost.add(producer)
        log.info("node %d: heartbeat of node %d missing for %.0f ms", self.node, producer,
                 1000 * (t - seen))
        self.sim._event(self, t, "heartbeat_lost", f"node {producer}", seen,
                        self.hb_pos.get(producer))
        self.emergency(0x8130, t)
        if self.quirks.abort_trigger in ("heartbeat", "heartbeat_and_stopped"):
            self.abort_connection(t, f"heartbeat of node {producer}")
        behaviour = self.od[(c4.ERROR_BEHAVIOUR, 1)]
        if behaviour == c4.ErrorBehaviour.PRE_OPERATIONAL and self.nmt is NmtState.OPERATIONAL:
            self.set_nmt(NmtState.PRE_OPERATIONAL, t)
        elif behaviour == c4.ErrorBehaviour.STOPPED:
            self.set_nmt(NmtState.STOPPED, t)

    # -- motion -------------------------------------------------------------------------------

    def advance(self, now: float) -> None:
        """Everything from the last update to `now`: motion, and each heartbeat event at
        the instant it falls due."""
        while (due := self._heartbeat_due()) is not None and due[0] < now:
            self._integrate(max(due[0], self.last_t))
            self._heartbeat_event(due[1], max(due[0], self.last_t))
        self._integrate(now)

    def _integrate(self, now: float) -> None:
        """Motion from the last update to `now`, exact for the piecewise-constant
        acceleration of the ramps."""
        dt = now - self.last_t
        if dt <= 0:
            return
        self.last_t = now
        od = self.od
        v0 = self.vel
        state = self.state
        target = 0.0
        rate = math.inf  # any other state: the motor is stopped
        if state is DriveState.OPERATION_ENABLED:
            halted = od[(c4.CONTROLWORD, 0)] & c4.CONTROLWORD_HALT
            if od[(c4.MODES_OF_OPERATION, 0)] == c4.PROFILE_VELOCITY_MODE and not halted:
                cap = min(od[(c4.MAX_PROFILE_VELOCITY, 0)], self.spec.max_velocity)
                target = float(max(-cap, min(cap, od[(c4.TARGET_VELOCITY, 0)])))
            speeding_up = target * v0 >= 0 and abs(target) > abs(v0)
            rate = od[(c4.PROFILE_ACCELERATION if speeding_up else c4.PROFILE_DECELERATION, 0)]
        elif state is DriveState.QUICK_STOP_ACTIVE or (
                state is DriveState.FAULT_REACTION_ACTIVE and self.fault_ramp):
            rate = od[(c4.QUICK_STOP_DECELERATION, 0)]
        if math.isinf(rate):
            v1, ramp_s = target, 0.0
        else:
            v1 = _approach(v0, target, rate * dt)
            ramp_s = abs(v1 - v0) / rate  # <= dt: then it cruises at v1
        self.target = target
        lo = od[(c4.SOFTWARE_POSITION_LIMIT, 1)]
        hi = od[(c4.SOFTWARE_POSITION_LIMIT, 2)]
        pos = self.pos + 0.5 * (v0 + v1) * ramp_s + v1 * (dt - ramp_s)
        if pos > hi and pos > self.pos:
            pos, v1 = max(self.pos, float(hi)), 0.0  # stops dead, never beyond
        elif pos < lo and pos < self.pos:
            pos, v1 = min(self.pos, float(lo)), 0.0
        self.pos, self.vel = pos, v1
        if v0 != 0.0 and v1 == 0.0 and state in (DriveState.QUICK_STOP_ACTIVE,
                                                 DriveState.FAULT_REACTION_ACTIVE):
            self.sim._event(self, now - (dt - ramp_s), "standstill", state.value)
        self.pushing = ((self.pos >= hi and target > 0) or (self.pos <= lo and target < 0))
        if state is DriveState.QUICK_STOP_ACTIVE and v1 == 0.0 \
                and self.quirks.quick_stop_option == 2:
            self.state = DriveState.SWITCH_ON_DISABLED  # quick stop option code 2
        if (state is DriveState.FAULT_REACTION_ACTIVE and v1 == 0.0
                and self.fault_reaction_until is not None and now >= self.fault_reaction_until):
            self.state = DriveState.FAULT  # transition 14
            self.fault_reaction_until = None
            self.fault_ramp = False

    def tick(self, now: float) -> None:
        """Periodic work: motion, state timers, heartbeat events, heartbeats, event-driven
        TPDOs. (A muted node hears nothing either, so a cut cable is a heartbeat event.)"""
        if self.boot_at is not None:
            if now >= self.boot_at:
                self.boot(now)
            return
        self.advance(now)
        if self.hb_next is not None and now >= self.hb_next:
            period = self.od[(c4.PRODUCER_HEARTBEAT, 0)] / 1000
            self.hb_next += period
            if self.hb_next <= now:
                self.hb_next = now + period  # fell behind: resynchronise
            if not self.silent:
                self.sim._emit(self, co.heartbeat(self.node, self.nmt), now)
        if self.nmt is NmtState.OPERATIONAL:
            self._event_tpdos(now)


class CanDriveSimulator:
    """CiA 402 drives on a python-can bus, served from a background thread.

    `bus_options` go to `can.Bus` (e.g. receive_own_messages). `echo_filter` drops frames
    equal to ones just sent (default: on for udp_multicast, which loops them back).
    `quirks`, when given, replaces every spec's `DriveSpec.quirks`."""

    def __init__(self, specs: Sequence[DriveSpec], *, interface: str = "virtual",
                 channel: str = "bento-can", physics_hz: float = 250.0,
                 bitrate: int | None = None, boot_s: float = 0.02,
                 echo_filter: bool | None = None, quirks: Quirks | None = None,
                 **bus_options: Any) -> None:
        nodes = [s.node for s in specs]
        if not nodes:
            raise ValueError("at least one drive is needed")
        if len(set(nodes)) != len(nodes):
            raise ValueError(f"duplicate node ids in {nodes}")
        if not physics_hz > 0:
            raise ValueError("physics_hz must be positive")
        self.interface = interface
        self.channel = channel
        self.bitrate = bitrate
        self.physics_hz = float(physics_hz)
        self.boot_s = float(boot_s)
        self.bus_options = bus_options
        self.echo_filter = (interface == "udp_multicast") if echo_filter is None else echo_filter
        self._specs = {s.node: replace(s) if quirks is None else replace(s, quirks=quirks)
                       for s in specs}
        self._lock = threading.RLock()
        self.counters = SimCounters()
        self._events: deque[SimEvent] = deque(maxlen=_LOG_SIZE)
        now = time.monotonic()
        self._drives = {s.node: _Drive(s, self, now) for s in self._specs.values()}
        self._outbox: list[Frame] = []
        self._echoes: deque[tuple[float, Frame]] = deque()
        self._received: deque[tuple[float, Frame]] = deque(maxlen=_LOG_SIZE)
        self._sent: deque[tuple[float, Frame]] = deque(maxlen=_LOG_SIZE)
        self._bus: can.BusABC | None = None
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()

    # -- running -----------------------------------------------------------------------------

    @property
    def nodes(self) -> list[int]:
        return sorted(self._drives)

    @property
    def running(self) -> bool:
        return self._thread is not None

    def start(self) -> None:
        """Open the bus, power every drive on (boot-up messages are on the bus when this
        returns) and serve from a background thread. Does nothing if running."""
        with self._lock:
            if self._thread is not None:
                return
            options = dict(self.bus_options)
            if self.bitrate is not None:
                options["bitrate"] = self.bitrate
            bus = can.Bus(interface=self.interface, channel=self.channel, **options)
            now = time.monotonic()
            for drive in self._drives.values():
                drive.power_off(now, 0.0)
                drive.boot(now)
            frames, self._outbox = self._outbox, []
        for frame in frames:
            self._transmit(bus, frame)
        self._bus = bus
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, args=(bus,),
                                        name="can-drive-sim", daemon=True)
        self._thread.start()
        log.info("simulated CiA 402 drives %s on %s channel %s", self.nodes, self.interface,
                 self.channel)

    def stop(self) -> None:
        """Stop serving, join the thread and shut the bus down. Does nothing if stopped."""
        thread, bus = self._thread, self._bus
        if thread is None:
            return
        self._stop.set()
        thread.join(timeout=5.0)
        self._thread = self._bus = None
        if bus is not None:
            bus.shutdown()

    def __enter__(self) -> CanDriveSimulator:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def _run(self, bus: can.BusABC) -> None:
        period = 1.0 / self.physics_hz
        next_tick = time.monotonic()
        while not self._stop.is_set():
            messages: list[can.Message] = []
            try:
                msg = bus.recv(max(0.0, next_tick - time.monotonic()))
                while msg is not None:
                    messages.append(msg)
                    if len(messages) >= 64:
                        break
                    msg = bus.recv(0.0)
            except (can.CanError, OSError, ValueError, struct.error) as exc:
                # (python-can's serial interface raises struct.error on a torn frame)
                with self._lock:
                    self.counters.recv_errors += 1
                log.warning("CAN receive failed: %s", exc)
                self._stop.wait(period)
            with self._lock:
                now = time.monotonic()
                for msg in messages:
                    try:
                        self._on_message(msg, now)
                    except Exception:  # a bug must not take the simulated bus down
                        log.exception("simulator failed on %s", msg)
                if now >= next_tick:
                    for drive in self._drives.values():
                        drive.tick(now)
                    next_tick += period
                    if next_tick < now:
                        next_tick = now + period
                frames, self._outbox = self._outbox, []
            for frame in frames:
                self._transmit(bus, frame)

    def _transmit(self, bus: can.BusABC, frame: Frame) -> None:
        msg = can.Message(arbitration_id=frame.cob_id, data=frame.data, is_extended_id=False)
        try:
            bus.send(msg, timeout=0.1)
        except (can.CanError, OSError, ValueError) as exc:
            with self._lock:
                self.counters.send_errors += 1
            log.warning("CAN send of %s failed: %s", frame, exc)
            return
        with self._lock:
            now = time.monotonic()
            self.counters.frames_out += 1
            self._sent.append((now, frame))
            if self.echo_filter:
                self._echoes.append((now, frame))

    def _emit(self, drive: _Drive | None, frame: Frame, now: float) -> None:
        """Queue a frame for the bus (the thread sends it), unless its node is muted."""
        if drive is not None and (drive.muted or drive.boot_at is not None):
            self.counters.muted += 1
            return
        self._outbox.append(frame)
        if co.HEARTBEAT < frame.cob_id <= co.HEARTBEAT + co.MAX_NODE:
            self.counters.heartbeats += 1
            for other in self._drives.values():  # drives hear each other's heartbeats
                if other is not drive and other.listening and frame.data != b"\x00":
                    other.heard_heartbeat(frame.cob_id - co.HEARTBEAT, now)

    def _event(self, drive: _Drive, t: float, kind: str, detail: str,
               ref_t: float | None = None, ref_position: float | None = None) -> None:
        self._events.append(SimEvent(t, drive.node, kind, drive.pos, detail, ref_t,
                                     ref_position))

    # -- frames in ---------------------------------------------------------------------------

    def _is_echo(self, frame: Frame, now: float) -> bool:
        echoes = self._echoes
        while echoes and now - echoes[0][0] > _ECHO_WINDOW_S:
            echoes.popleft()
        for i, (_, sent) in enumerate(echoes):
            if sent == frame:
                del echoes[i]
                return True
        return False

    def _on_message(self, msg: can.Message, now: float) -> None:
        counters = self.counters
        counters.frames_in += 1
        if (msg.is_error_frame or msg.is_remote_frame or msg.is_extended_id or msg.is_fd
                or len(msg.data) > 8):
            counters.foreign += 1
            return
        try:
            frame = Frame(msg.arbitration_id, bytes(msg.data))
        except ValueError:
            counters.foreign += 1
            return
        if self.echo_filter and self._is_echo(frame, now):
            counters.echoes += 1
            return
        self._received.append((now, frame))
        # Configured RPDO identifiers first: they may lie anywhere, not only in 0x200-0x57F.
        owners = [(d, n) for d in self._drives.values() if d.listening
                  for n in range(4) if d.pdo_cob(c4.RPDO_COMM + n) == frame.cob_id]
        for drive, n in owners:
            drive.on_rpdo(n, frame.data, now)
        if owners:
            return
        try:
            message = co.parse(frame)
        except co.ProtocolError as exc:
            counters.malformed += 1
            log.debug("malformed frame %s: %s", frame, exc)
            self._reject_sdo(frame, now)
            return
        if isinstance(message, co.NmtRequest):
            counters.nmt_commands += 1
            for drive in self._drives.values():
                if drive.listening and message.node in (0, drive.node):
                    self._nmt(drive, message.command, now)
        elif isinstance(message, co.Sync):
            counters.syncs += 1
            for drive in self._drives.values():
                if drive.listening:
                    drive.on_sync(now)
        elif isinstance(message, co.Heartbeat):
            for drive in self._drives.values():
                if (drive.listening and drive.node != message.node
                        and message.state is not NmtState.BOOTUP):
                    drive.heard_heartbeat(message.node, now)
        elif isinstance(message, co.SdoRequest):
            drive = self._drives.get(message.node)
            if drive is not None and drive.listening:
                self._sdo(drive, message, frame, now)
        # Anything else (EMCY, TPDOs, SDO replies of other nodes, client aborts of a
        # transfer that never started, unknown identifiers) needs no action.

    def _nmt(self, drive: _Drive, command: NmtCommand, now: float) -> None:
        if command is NmtCommand.START:
            drive.set_nmt(NmtState.OPERATIONAL, now)
        elif command is NmtCommand.STOP:
            drive.set_nmt(NmtState.STOPPED, now)
        elif command is NmtCommand.ENTER_PRE_OPERATIONAL:
            drive.set_nmt(NmtState.PRE_OPERATIONAL, now)
        elif command is NmtCommand.RESET_COMMUNICATION:
            drive.reset_communication(now)
        elif command is NmtCommand.RESET_NODE:
            drive.power_off(now, 0.0)
            drive.boot(now)

    def _sdo_ok(self, drive: _Drive) -> bool:
        return drive.nmt in (NmtState.PRE_OPERATIONAL, NmtState.OPERATIONAL)

    def _abort(self, drive: _Drive, index: int, sub: int, code: int, now: float) -> None:
        self.counters.sdo_aborts += 1
        self._emit(drive, co.sdo_abort(drive.node, index, sub, code), now)

    def _reject_sdo(self, frame: Frame, now: float) -> None:
        """A malformed request to one of our SDO servers gets an abort, not silence."""
        node = frame.cob_id - co.SDO_RX
        drive = self._drives.get(node) if 1 <= node <= co.MAX_NODE else None
        if drive is None or not drive.listening or not self._sdo_ok(drive):
            return
        d = frame.data
        index = d[1] | (d[2] << 8) if len(d) >= 3 else 0
        sub = d[3] if len(d) >= 4 else 0
        self._abort(drive, index, sub, _A_COMMAND, now)

    def _sdo(self, drive: _Drive, req: co.SdoRequest, frame: Frame, now: float) -> None:
        if not self._sdo_ok(drive):
            return  # STOPPED: no SDO
        self.counters.sdo_requests += 1
        index, sub = req.index, req.subindex
        try:
            obj = OBJECTS.get((index, sub))
            if obj is None:
                raise _Abort(_A_NO_SUBINDEX if index in _INDICES else _A_NO_OBJECT)
            if req.kind == "upload":
                drive.advance(now)
                value = drive.read(index, sub)
                reply = co.sdo_upload_reply(drive.node, index, sub,
                                            value & ((1 << (8 * obj.size)) - 1), obj.size)
            else:
                if not obj.writable:
                    raise _Abort(_A_READ_ONLY)
                size_indicated = bool(frame.data[0] & 0x01)
                if size_indicated and len(req.data) != obj.size:
                    raise _Abort(_A_LENGTH)
                value = co.int_from(req.data[:obj.size], obj.signed)
                drive.write(index, sub, value, now)
                reply = co.sdo_download_ack(drive.node, index, sub)
        except _Abort as exc:
            self._abort(drive, index, sub, exc.code, now)
            return
        self._emit(drive, reply, now)

    # -- inspection --------------------------------------------------------------------------

    def _drive(self, node: int) -> _Drive:
        try:
            return self._drives[node]
        except KeyError:
            raise KeyError(f"no simulated drive with node id {node}") from None

    def _now(self, node: int) -> _Drive:
        drive = self._drive(node)
        if drive.boot_at is None:
            drive.advance(time.monotonic())
        return drive

    def position(self, node: int) -> int:
        """Position actual (counts) now."""
        with self._lock:
            return _clamp32(self._now(node).pos)

    def velocity(self, node: int) -> float:
        """Velocity (counts/s) now."""
        with self._lock:
            return self._now(node).vel

    def drive_state(self, node: int) -> DriveState:
        with self._lock:
            return self._now(node).state

    def nmt_state(self, node: int) -> NmtState:
        with self._lock:
            return self._drive(node).nmt

    def statusword(self, node: int) -> int:
        with self._lock:
            return self._now(node).statusword()

    def od_value(self, node: int, index: int, sub: int) -> int:
        """An object's value as an SDO upload would read it (KeyError if it has none)."""
        with self._lock:
            try:
                return self._now(node).read(index, sub)
            except _Abort as exc:
                raise KeyError(f"node {node} 0x{index:04X}:{sub}: {exc}") from None

    def received(self) -> list[tuple[float, Frame]]:
        """Frames received from the bus (monotonic time, frame), oldest first; bounded."""
        with self._lock:
            return list(self._received)

    def sent(self) -> list[tuple[float, Frame]]:
        """Frames put on the bus (monotonic time, frame), oldest first; bounded."""
        with self._lock:
            return list(self._sent)

    def events(self, node: int | None = None) -> list[SimEvent]:
        """What the drives did by themselves (state and NMT changes, heartbeat events,
        abort-connection reactions), oldest first; bounded. Brings every drive up to now
        first, so an event that fell due is in it."""
        with self._lock:
            now = time.monotonic()
            for drive in self._drives.values():
                if drive.boot_at is None:
                    drive.advance(now)
            return [e for e in self._events if node is None or e.node == node]

    def counters_snapshot(self) -> SimCounters:
        with self._lock:
            return SimCounters(**{f.name: getattr(self.counters, f.name)
                                  for f in fields(SimCounters)})

    # -- injection ---------------------------------------------------------------------------

    def inject_fault(self, node: int, code: int = 0x2310, persistent: bool = False) -> None:
        """A drive fault: EMCY `code`, fault reaction, FAULT. Persistent: a fault reset
        does not clear it until `clear_cause`."""
        if not 0x0100 <= code <= 0xFFFF:
            raise ValueError(f"EMCY error code 0x{code:X} is not an error: 0x00xx is an "
                             f"error reset, 0x0100..0xFFFF are errors")
        with self._lock:
            drive = self._drive(node)
            if persistent:
                drive.cause = code
            if drive.boot_at is None:
                drive.fault(code, time.monotonic())

    def clear_cause(self, node: int) -> None:
        """Remove a persistent fault cause; the next fault reset then clears the fault."""
        with self._lock:
            self._drive(node).cause = None

    def silence_heartbeat(self, node: int, silent: bool = True) -> None:
        """Stop (or resume) only the heartbeat of a node."""
        with self._lock:
            self._drive(node).silent = silent

    def set_mute(self, node: int, mute: bool = True) -> None:
        """A cut cable: the node sends nothing and hears nothing (it keeps running)."""
        with self._lock:
            self._drive(node).muted = mute

    def power_cycle(self, node: int) -> None:
        """Power off and on: off for `boot_s`, then boot defaults, a boot-up message,
        PRE-OPERATIONAL and SWITCH ON DISABLED. The position is kept."""
        with self._lock:
            drive = self._drive(node)
            now = time.monotonic()
            if drive.boot_at is None:
                drive.advance(now)
            drive.power_off(now, self.boot_s)


def _node_spec(text: str) -> DriveSpec:
    parts = text.split(":")
    if not 4 <= len(parts) <= 6:
        raise argparse.ArgumentTypeError(
            f"{text!r}: expected ID:POSITION:MIN:MAX[:MAX_VELOCITY[:ACCELERATION]]")
    try:
        values = [int(p, 0) for p in parts]
        return DriveSpec(*values)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(f"{text!r}: {exc}") from None


def _node_list(text: str) -> list[int]:
    try:
        nodes = [int(p, 0) for p in text.split(",") if p.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r}: expected node ids like 1,2,3") from None
    if not nodes or not all(1 <= n <= co.MAX_NODE for n in nodes):
        raise argparse.ArgumentTypeError(f"{text!r}: node ids are 1..127")
    return nodes


def main(argv: Sequence[str] | None = None) -> int:
    """`bento-lfd simulate arm` for a CANopen arm: serve drives until SIGINT/SIGTERM."""
    ap = argparse.ArgumentParser(
        prog="bento-lfd simulate arm",
        description="Simulated CiA 402 servo drives (CANopen) on a python-can bus.")
    ap.add_argument("--interface", default="virtual",
                    help="python-can interface: virtual (this process only), "
                         "udp_multicast (other processes; needs msgpack), socketcan")
    ap.add_argument("--channel", help="bus name / multicast group / CAN interface "
                    f"(default per interface: {DEFAULT_CHANNELS})")
    ap.add_argument("--bitrate", type=int, help="CAN bit rate, for interfaces that set it")
    ap.add_argument("--node", action="append", type=_node_spec, default=[],
                    metavar="ID:POSITION:MIN:MAX", help="a drive (repeatable); counts, and "
                    "optionally :MAX_VELOCITY[:ACCELERATION] in counts/s and counts/s²")
    ap.add_argument("--nodes", type=_node_list, default=None,
                    help="comma-separated node ids served with the default spec "
                         "(default 1,2,3,4,5 when no --node is given)")
    ap.add_argument("--physics-hz", type=float, default=250.0)
    ap.add_argument("--duration", type=float, help="serve this many seconds, then exit")
    args = ap.parse_args(argv)
    specs: list[DriveSpec] = list(args.node)
    nodes = args.nodes if args.nodes is not None else ([] if specs else [1, 2, 3, 4, 5])
    specs += [default_spec(n) for n in nodes if n not in {s.node for s in specs}]
    ids = [s.node for s in specs]
    if len(set(ids)) != len(ids):
        ap.error(f"node ids given twice: {ids}")
    if not args.physics_hz > 0:
        ap.error("--physics-hz must be positive")
    channel = args.channel or DEFAULT_CHANNELS.get(args.interface, "bento-can")
    sim = CanDriveSimulator(specs, interface=args.interface, channel=channel,
                            physics_hz=args.physics_hz, bitrate=args.bitrate)
    with stop_on_signals() as stop:
        try:
            try:
                sim.start()
            except (can.CanError, OSError, ValueError, ImportError) as exc:
                print(f"bento-lfd simulate arm: cannot open {args.interface} channel "
                      f"{channel}: {exc}", file=sys.stderr)
                return 1
            print(f"serving CiA 402 drives {','.join(map(str, sim.nodes))} on "
                  f"{args.interface} channel {channel}", flush=True)
            if args.interface == "virtual":
                print("note: a virtual bus reaches this process only", file=sys.stderr)
            deadline = None if args.duration is None else time.monotonic() + args.duration
            while not stop.wait(0.1):
                if deadline is not None and time.monotonic() >= deadline:
                    break
        finally:
            sim.stop()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
