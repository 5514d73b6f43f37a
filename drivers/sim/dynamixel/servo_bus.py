"""Wire-level simulator of the Bento Arm's servo bus on a pseudo-terminal.

`ServoBusSimulator` behaves like the five Dynamixel MX servos of a Bento Arm (IDs 1-5:
shoulder MX-64, elbow MX-106, wrist rotation, wrist flexion and hand MX-28) on one
half-duplex bus, speaking Protocol 1.0 (MX firmware 1.0, as the Bento Arm ships) or
Protocol 2.0 (MX(2.0) firmware). Any client that opens the pty like a serial port talks
to it: this package's driver, the ROBOTIS SDK, Dynamixel Wizard through a pty bridge.

Documented rules it enforces
----------------------------
Sources: EM = ROBOTIS e-manual (github.com/ROBOTIS-GIT/emanual), page or include file;
SDK = ROBOTIS DynamixelSDK; BX = BLINCdev/brachIOplexus. Details: reference/dynamixel.md.

==== ========================================================== ===============================
 #   rule                                                        source
==== ========================================================== ===============================
 1   1.0/2.0 framing, checksum / CRC-16 + byte stuffing; Status   EM protocol1.md, protocol2.md;
     Return Level decides which instructions are answered (Ping   SDK protocol*_packet_handler
     always); broadcast writes, Sync Write, Action get no reply
 2   1.0 Bulk Read: each servo answers after the one listed       EM protocol1.md "Bulk Read"
     before it; a repeated id counts once; "this cannot be used
     to read a single module" (what a servo does then: switch)
 3   2.0 Sync/Bulk Read: one status packet per id, list order     EM protocol2.md
 4   2.0 error numbers: Access Error (7) for a write to a         EM protocol2.md "Status Packet"
     read-only or undefined address, a read of an undefined one,  (Error); EM mx-28-2.md
     an EEPROM write (address < 64) while Torque Enable = 1;      (control table, EEPROM caution)
     Data Length (5) for a partial item write; Data Range (4)
     for a value outside an item's range
 5   2.0 control table: addresses and sizes of MX(2.0); MX-28     EM mx-28-2.md, mx-64-2.md,
     has no Current Limit (38) or Goal Current (102); Indirect    mx-106-2.md; SDK control_table
     Address 1-28 / Data 1-28 at 168 / 224, 29-56 at 578 / 634    *.model
 6   2.0 Indirect Address takes RAM addresses only, 64..661       EM control_table_indirect_data
     ("EEPROM address can't be assigned"): another value is a     .md
     Data Range Error (4) and the write is not applied; Indirect
     Data inherits size, range and access of its target
 7   2.0 RAM at power-on / Reboot: Torque Enable 0, Bus Watchdog  EM mx-28-2.md (Initial Value
     0, Indirect Address n = its own Indirect Data (224 + n - 1;  column of the control table)
     slots 29-56: 634 + n - 29), Indirect Data 0
 8   2.0 Bus Watchdog (98): 0 off and clears a trip, 1..127 =     EM control_table_buswatchdog
     units of 20 ms, watched only with torque on, any            .md
     instruction packet counts; on a trip the servo stops, the
     register reads -1 and a Goal PWM/Current/Velocity/Position
     write is a Data Range Error (4) until 0 is written
 9   2.0 Hardware Error (Shutdown bits) clears Torque Enable;     EM control_table_shutdown.md
     only Reboot or a power cycle restores it; Alert bit 0x80     (mx2)
 10  1.0 goal outside CW/CCW Angle Limit: Angle Limit bit 0x02;   EM mx-28.md (goal position,
     1.0 shutdown: Torque Limit (34) = 0 until a non-zero write   torque limit, alarm shutdown);
     after the cause is gone                                     BX mainForm (overload check)
 11  Moving Speed / Profile Velocity 0 means maximum speed        EM mx-28.md moving speed;
     (1.0) / an infinite profile (2.0)                           EM profile_velocity (mx2)
==== ========================================================== ===============================

Where the documents are silent: a switch per plausible behaviour
----------------------------------------------------------------
================================ =================================================================
`undefined_read` (2.0)           a Read whose range crosses an undefined address:
                                 "access_error" (rule 4 read literally; default), "zeros"
                                 (the data with 0 in the gaps) or "silent" (no reply)
`indirect_locked_with_torque`    False (default): Indirect Address is writable with torque on
(2.0)                            like any RAM item; True: refused with Access Error, as EEPROM
`single_bulk_read` (1.0)         a Bulk Read listing one servo: "silent" (default), "answer"
                                 (a normal status packet) or "instruction_error"
================================ =================================================================

Further assumptions: Torque Enable stays 1 during a 1.0 shutdown (the output is 0 because
Torque Limit is 0); the Angle Limit bit persists until an in-range goal is written; a
broadcast ping gets no reply on 1.0; Fast Sync/Bulk Read get no reply (MX(2.0) is not in
their support list); a Bus Watchdog value outside 0..127 is a Data Range Error; a 2.0 goal
outside Min/Max Position Limit (EM goal_position_2 gives the range, not the error) is a Data
Limit Error (6) and not applied; an Indirect Data slot left at its power-on address reads
its own byte (0).

What is simulated
-----------------
* The control-table subset a controller uses (`REGISTERS_1`, `REGISTERS_2`) with the rules
  above; 2.0 indirect addressing (56 slots).
* Ping, Read, Write, Reg Write/Action, Sync Write, Bulk Read (1.0 and 2.0), Sync Read,
  Bulk Write, Reboot (2.0), Factory Reset. In a group read each servo answers after the
  one listed before it: a servo that stays silent silences the rest of the list.
* Timing: each reply leaves after the request has crossed the wire, the Return Delay Time
  of the servo (register 5 / 9, 2 us per unit), and the replies before it, at the
  configured baud rate (`emulate_wire=False` answers as fast as possible). A pty has no
  baud rate, so this is what makes measured bus times comparable with real ones.
* Motion at `physics_hz` (default 250 Hz) and before every instruction: in joint /
  position mode each servo moves toward its goal (clamped to its limits) at the commanded
  speed (1.0 Moving Speed x 0.114 rpm, 2.0 Profile Velocity x 0.229 rpm), capped at the
  model's no-load speed. 2.0 velocity mode runs at Goal Velocity. Torque off, or a
  shutdown, leaves the joint where it is. `instruction_log()` gives every instruction with
  the servos' exact positions when it arrived (how far a joint ran after the last command).
* Present position/speed/load/voltage/temperature, the Moving flag, the realtime tick.
* Faults: overheating (`set_temperature` at or above the Temperature Limit), overload
  (`inject_overload`), input voltage (`set_voltage`), latched as rules 9 and 10 say.
  Injected bus faults: a servo that stops replying (`set_mute`), garbage bytes before the
  next reply (`inject_garbage`), replies with a broken checksum (`corrupt_next_replies`),
  reads refused with an error (`refuse_reads`), a brown-out (`power_cycle`), and an
  unplugged adapter (`unplug` closes the pty; `replug` opens a new one, and the `link`
  path follows it).

Running it
----------
`start()` opens the pty, serves it from a background thread and returns the path to open
(the `link` symlink if one was given, else the pty's /dev/pts/N); `stop()` ends it.
`await serve()` runs the same simulator as a task on the running event loop instead.
`main(argv)` is `bento-lfd simulate arm`: prints the path and serves until SIGINT/SIGTERM.
Inspection (`position`, `register`, `instructions`, `counters`) and injection methods are
thread-safe.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import logging
import math
import os
import queue
import selectors
import threading
import time
import tty
from collections import deque
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

from drivers.dynamixel import protocol1 as p1
from drivers.dynamixel import protocol2 as p2
from drivers.dynamixel.errors import BadChecksum, Garbage, Protocol1Error, Protocol2ErrorCode
from drivers.sim.serving import point_link, stop_on_signals

__all__ = [
    "BENTO_ANGLE_LIMITS",
    "BENTO_MODELS",
    "MODELS",
    "REGISTERS_1",
    "REGISTERS_2",
    "ModelSpec",
    "ServoBusSimulator",
    "SimServo",
    "main",
]

log = logging.getLogger("bento_lfd.drivers.sim.servo_bus")

TICKS_PER_REV = 4096
RPM_PER_UNIT_1 = 0.114  # 1.0 Moving Speed / Present Speed
RPM_PER_UNIT_2 = 0.229  # 2.0 Profile Velocity / Goal Velocity / Present Velocity
CURRENT_A_PER_UNIT = 0.00336  # MX-64/106(2.0) Present Current


@dataclass(frozen=True)
class ModelSpec:
    name: str
    number_1: int  # model number with Protocol 1.0 firmware
    number_2: int  # ... with MX(2.0) firmware
    no_load_rpm: float  # at 12 V
    stall_current_a: float | None  # MX-64/106 report current on 2.0; MX-28 reports load


MODELS = {
    "MX-28": ModelSpec("MX-28", 29, 30, 55.0, None),
    "MX-64": ModelSpec("MX-64", 310, 311, 63.0, 4.1),
    "MX-106": ModelSpec("MX-106", 320, 321, 45.0, 5.2),
}
#: Bento Arm servo models by ID (inferred from the bill of materials).
BENTO_MODELS = {1: "MX-64", 2: "MX-106", 3: "MX-28", 4: "MX-28", 5: "MX-28"}
#: brachIOplexus joint limits in position ticks, used as the servos' own angle limits.
BENTO_ANGLE_LIMITS = {1: (1028, 3073), 2: (1784, 2570), 3: (1028, 3073), 4: (790, 3328),
                      5: (1928, 2800)}

# name: (address, size, access, signed). Access "R" read-only, "E" EEPROM (2.0: locked
# while torque is on), "W" RAM read/write.
REGISTERS_1: dict[str, tuple[int, int, str, bool]] = {
    "model_number": (0, 2, "R", False), "firmware_version": (2, 1, "R", False),
    "id": (3, 1, "E", False), "baud_rate": (4, 1, "E", False),
    "return_delay_time": (5, 1, "E", False), "cw_angle_limit": (6, 2, "E", False),
    "ccw_angle_limit": (8, 2, "E", False), "drive_mode": (10, 1, "E", False),
    "temperature_limit": (11, 1, "E", False), "min_voltage_limit": (12, 1, "E", False),
    "max_voltage_limit": (13, 1, "E", False), "max_torque": (14, 2, "E", False),
    "status_return_level": (16, 1, "E", False), "alarm_led": (17, 1, "E", False),
    "shutdown": (18, 1, "E", False), "multi_turn_offset": (20, 2, "E", False),
    "resolution_divider": (22, 1, "E", False), "torque_enable": (24, 1, "W", False),
    "led": (25, 1, "W", False), "d_gain": (26, 1, "W", False), "i_gain": (27, 1, "W", False),
    "p_gain": (28, 1, "W", False), "goal_position": (30, 2, "W", False),
    "moving_speed": (32, 2, "W", False), "torque_limit": (34, 2, "W", False),
    "present_position": (36, 2, "R", False), "present_speed": (38, 2, "R", False),
    "present_load": (40, 2, "R", False), "present_voltage": (42, 1, "R", False),
    "present_temperature": (43, 1, "R", False), "registered": (44, 1, "R", False),
    "moving": (46, 1, "R", False), "lock": (47, 1, "W", False), "punch": (48, 2, "W", False),
    "realtime_tick": (50, 2, "R", False), "goal_acceleration": (73, 1, "W", False),
}
REGISTERS_2: dict[str, tuple[int, int, str, bool]] = {
    "model_number": (0, 2, "R", False), "model_information": (2, 4, "R", False),
    "firmware_version": (6, 1, "R", False), "id": (7, 1, "E", False),
    "baud_rate": (8, 1, "E", False), "return_delay_time": (9, 1, "E", False),
    "drive_mode": (10, 1, "E", False), "operating_mode": (11, 1, "E", False),
    "secondary_id": (12, 1, "E", False), "protocol_type": (13, 1, "E", False),
    "homing_offset": (20, 4, "E", True), "moving_threshold": (24, 4, "E", False),
    "temperature_limit": (31, 1, "E", False), "max_voltage_limit": (32, 2, "E", False),
    "min_voltage_limit": (34, 2, "E", False), "pwm_limit": (36, 2, "E", False),
    "current_limit": (38, 2, "E", False), "acceleration_limit": (40, 4, "E", False),
    "velocity_limit": (44, 4, "E", False), "max_position_limit": (48, 4, "E", False),
    "min_position_limit": (52, 4, "E", False), "shutdown": (63, 1, "E", False),
    "torque_enable": (64, 1, "W", False), "led": (65, 1, "W", False),
    "status_return_level": (68, 1, "W", False), "registered_instruction": (69, 1, "R", False),
    "hardware_error_status": (70, 1, "R", False), "velocity_i_gain": (76, 2, "W", False),
    "velocity_p_gain": (78, 2, "W", False), "position_d_gain": (80, 2, "W", False),
    "position_i_gain": (82, 2, "W", False), "position_p_gain": (84, 2, "W", False),
    "feedforward_2nd_gain": (88, 2, "W", False), "feedforward_1st_gain": (90, 2, "W", False),
    "bus_watchdog": (98, 1, "W", True), "goal_pwm": (100, 2, "W", True),
    "goal_current": (102, 2, "W", True), "goal_velocity": (104, 4, "W", True),
    "profile_acceleration": (108, 4, "W", False), "profile_velocity": (112, 4, "W", False),
    "goal_position": (116, 4, "W", True), "realtime_tick": (120, 2, "R", False),
    "moving": (122, 1, "R", False), "moving_status": (123, 1, "R", False),
    "present_pwm": (124, 2, "R", True), "present_load": (126, 2, "R", True),
    "present_velocity": (128, 4, "R", True), "present_position": (132, 4, "R", True),
    "velocity_trajectory": (136, 4, "R", True), "position_trajectory": (140, 4, "R", True),
    "present_input_voltage": (144, 2, "R", False), "present_temperature": (146, 1, "R", False),
}
# Indirect Address / Data slots (rule 5): 1-28 at 168 / 224, 29-56 at 578 / 634.
_N_INDIRECT = 56
INDIRECT_ADDRESS_2 = 168
INDIRECT_DATA_2 = 224


def _indirect_at(n: int) -> tuple[int, int]:
    """(Indirect Address, Indirect Data) addresses of slot n (0-based)."""
    if n < 28:
        return 168 + 2 * n, 224 + n
    return 578 + 2 * (n - 28), 634 + (n - 28)


for _n in range(_N_INDIRECT):
    _addr, _data = _indirect_at(_n)
    REGISTERS_2[f"indirect_address_{_n + 1}"] = (_addr, 2, "W", False)
    REGISTERS_2[f"indirect_data_{_n + 1}"] = (_data, 1, "W", False)
_INDIRECT_DATA_SLOT = {_indirect_at(n)[1]: n for n in range(_N_INDIRECT)}
_INDIRECT_ADDRESS_ITEMS = {_indirect_at(n)[0] for n in range(_N_INDIRECT)}
#: What an Indirect Address may hold (rule 6): the RAM area.
INDIRECT_RANGE_2 = (64, 661)
#: Items MX-28(2.0) does not have (rule 5).
_NOT_ON_MX28_2 = ("current_limit", "goal_current")
_GOALS_2 = ("goal_pwm", "goal_current", "goal_velocity", "goal_position")
# Fault condition bits; the 1.0 error byte, 1.0 Shutdown, 2.0 Shutdown and 2.0 Hardware
# Error Status share them.
_VOLTAGE, _OVERHEAT, _OVERLOAD = 0x01, 0x04, 0x20
_TABLE_SIZE = {1: 256, 2: 662}  # 2.0: up to Indirect Data 56 (661)

UNDEFINED_READS = ("access_error", "zeros", "silent")
SINGLE_BULK_READS = ("silent", "answer", "instruction_error")


def _byte_map(regs: Mapping[str, tuple[int, int, str, bool]], size: int,
              leave_out: Iterable[str] = ()) -> list[tuple[str, int, int] | None]:
    """Per address: (access, start address of the item, item size), None if undefined."""
    table: list[tuple[str, int, int] | None] = [None] * size
    for name, (address, length, access, _) in regs.items():
        if name in leave_out:
            continue
        for a in range(address, address + length):
            table[a] = (access, address, length)
    return table


_BYTES_1 = _byte_map(REGISTERS_1, _TABLE_SIZE[1])
_BYTES_2 = _byte_map(REGISTERS_2, _TABLE_SIZE[2])
_BYTES_2_MX28 = _byte_map(REGISTERS_2, _TABLE_SIZE[2], _NOT_ON_MX28_2)


class SimServo:
    """One simulated MX servo: control table, motion and faults.

    Not thread-safe by itself: `ServoBusSimulator` serialises every access. `read` and
    `write` return the protocol's error value (1.0: error bits; 2.0: error number).
    """

    def __init__(self, protocol: int, servo_id: int, model: ModelSpec, limits: tuple[int, int],
                 *, position: float, temperature_c: float, voltage_v: float,
                 return_delay_raw: int, now: float, undefined_read: str = "access_error",
                 indirect_locked_with_torque: bool = False) -> None:
        self.protocol = protocol
        self.id = servo_id
        self.model = model
        self.regs = REGISTERS_1 if protocol == 1 else REGISTERS_2
        if protocol == 1:
            self._bytes = _BYTES_1
        else:
            self._bytes = _BYTES_2 if model.stall_current_a else _BYTES_2_MX28
        self.undefined_read = undefined_read
        self.indirect_locked_with_torque = indirect_locked_with_torque
        self.table = bytearray(_TABLE_SIZE[protocol])
        self.pos = float(position)  # ticks, the truth the registers are made from
        self.vel = 0.0  # ticks/s
        self.temperature_c = float(temperature_c)
        self.voltage_v = float(voltage_v)
        self.load_offset = 0.0  # fraction of max torque, e.g. gravity
        self.overload = False  # injected overload cause
        self.muted = False
        self.read_error: int | None = None  # injected: every Read answered with this error
        self.angle_limit_error = False  # 1.0: last goal was outside the angle limits
        self.rebooting_until = -math.inf
        self.registered: tuple[int, bytes] | None = None
        self._t = now
        self._t0 = now
        self._limits = limits
        self._return_delay_raw = return_delay_raw
        self._factory_defaults()

    # -- registers ---------------------------------------------------------------------------

    def get(self, name: str) -> int:
        address, size, _, signed = self.regs[name]
        return int.from_bytes(self.table[address:address + size], "little", signed=signed)

    def put(self, name: str, value: int) -> None:
        """Set a register with no checks (the simulator's own updates, test setup)."""
        address, size, _, signed = self.regs[name]
        if signed:
            value = max(-(1 << (8 * size - 1)), min((1 << (8 * size - 1)) - 1, int(value)))
        else:
            value = max(0, min((1 << (8 * size)) - 1, int(value)))
        self.table[address:address + size] = int(value).to_bytes(size, "little", signed=signed)

    def _factory_defaults(self) -> None:
        self.table[:] = bytes(len(self.table))
        lo, hi = self._limits
        if self.protocol == 1:
            for name, value in (("model_number", self.model.number_1), ("firmware_version", 36),
                                ("id", self.id), ("baud_rate", 1),
                                ("return_delay_time", self._return_delay_raw),
                                ("cw_angle_limit", lo), ("ccw_angle_limit", hi),
                                ("temperature_limit", 80), ("min_voltage_limit", 60),
                                ("max_voltage_limit", 160), ("max_torque", 1023),
                                ("status_return_level", 2), ("alarm_led", 36),
                                ("shutdown", 36), ("resolution_divider", 1), ("p_gain", 32),
                                ("punch", 0)):
                self.put(name, value)
        else:
            for name, value in (("model_number", self.model.number_2), ("firmware_version", 45),
                                ("id", self.id), ("baud_rate", 3),
                                ("return_delay_time", self._return_delay_raw),
                                ("operating_mode", 3), ("secondary_id", 255),
                                ("protocol_type", 2), ("moving_threshold", 10),
                                ("temperature_limit", 80), ("max_voltage_limit", 160),
                                ("min_voltage_limit", 95), ("pwm_limit", 885),
                                ("current_limit", 2047 if self.model.stall_current_a else 0),
                                ("acceleration_limit", 32767),
                                ("velocity_limit", round(self.model.no_load_rpm / RPM_PER_UNIT_2)),
                                ("max_position_limit", hi), ("min_position_limit", lo),
                                ("shutdown", 52), ("status_return_level", 2),
                                ("velocity_i_gain", 1920), ("velocity_p_gain", 100),
                                ("position_p_gain", 850)):
                self.put(name, value)
        self._reset_ram()

    def _reset_ram(self) -> None:
        """RAM after power-on or reboot: torque off, goal = present position."""
        if self.protocol == 1:
            self.put("torque_enable", 0)
            self.put("torque_limit", self.get("max_torque"))
            self.put("goal_position", round(self.pos))
            self.put("moving_speed", 0)
        else:
            for name in ("torque_enable", "hardware_error_status", "bus_watchdog",
                         "profile_velocity", "profile_acceleration", "goal_velocity", "led"):
                self.put(name, 0)
            self.put("status_return_level", 2)
            self.put("goal_position", round(self.pos))
            for n in range(_N_INDIRECT):  # rule 7: each slot back to its own data byte, 0
                data = _indirect_at(n)[1]
                self.put(f"indirect_address_{n + 1}", data)
                self.table[data] = 0
        self.angle_limit_error = False
        self.registered = None
        self.vel = 0.0
        self._refresh(self._t)

    @property
    def return_delay_s(self) -> float:
        return 2e-6 * self.get("return_delay_time")

    @property
    def status_return_level(self) -> int:
        return self.get("status_return_level")

    def listening(self, now: float) -> bool:
        return now >= self.rebooting_until

    # -- faults ------------------------------------------------------------------------------

    def conditions(self) -> int:
        """Fault conditions present now (1.0 error-bit layout)."""
        bits = 0
        volts10 = round(10 * self.voltage_v)
        if not self.get("min_voltage_limit") <= volts10 <= self.get("max_voltage_limit"):
            bits |= _VOLTAGE
        if self.temperature_c >= self.get("temperature_limit"):
            bits |= _OVERHEAT
        if self.overload:
            bits |= _OVERLOAD
        return bits

    def _apply_shutdown(self) -> None:
        tripped = self.conditions() & self.get("shutdown")
        if not tripped:
            return
        if self.protocol == 1:
            self.put("torque_limit", 0)
        else:
            self.put("hardware_error_status", self.get("hardware_error_status") | tripped)
            self.put("torque_enable", 0)

    def status_error(self, instruction_error: int = 0) -> int:
        """The error byte of a status packet from this servo."""
        if self.protocol == 1:
            bits = self.conditions() | instruction_error
            if self.angle_limit_error:
                bits |= int(Protocol1Error.ANGLE_LIMIT)
            return bits
        alert = 0x80 if self.get("hardware_error_status") else 0
        return alert | instruction_error

    # -- motion ------------------------------------------------------------------------------

    def _max_ticks_per_s(self) -> float:
        return self.model.no_load_rpm * TICKS_PER_REV / 60.0

    def _drives(self) -> bool:
        if not self.get("torque_enable"):
            return False
        return not (self.protocol == 1 and self.get("torque_limit") == 0)

    def _target(self) -> tuple[float | None, float]:
        """(goal ticks or None for a velocity command, speed in ticks/s; signed if None)."""
        vmax = self._max_ticks_per_s()
        if self.protocol == 1:
            cw, ccw = self.get("cw_angle_limit"), self.get("ccw_angle_limit")
            raw = self.get("moving_speed")
            if cw == 0 and ccw == 0:  # wheel mode: bit 10 = CW
                units = raw & 0x3FF
                rate = min(units * RPM_PER_UNIT_1 * TICKS_PER_REV / 60.0, vmax)
                return None, -rate if raw & 0x400 else rate
            units = raw & 0x3FF
            rate = units * RPM_PER_UNIT_1 * TICKS_PER_REV / 60.0 if units else vmax
            goal = min(max(self.get("goal_position"), cw), ccw)
            return float(goal), min(rate, vmax)
        limit = self.get("velocity_limit") * RPM_PER_UNIT_2 * TICKS_PER_REV / 60.0
        vmax = min(vmax, limit) if limit > 0 else vmax
        if self.get("operating_mode") == 1:  # velocity mode
            gv = self.get("goal_velocity") * RPM_PER_UNIT_2 * TICKS_PER_REV / 60.0
            return None, max(-vmax, min(vmax, gv))
        pv = self.get("profile_velocity")
        rate = pv * RPM_PER_UNIT_2 * TICKS_PER_REV / 60.0 if pv else vmax
        lo, hi = self.get("min_position_limit"), self.get("max_position_limit")
        goal = min(max(self.get("goal_position"), lo), hi)
        return float(goal), min(rate, vmax)

    def advance(self, now: float, last_instruction: float) -> None:
        """Integrate motion up to `now`; check faults and the bus watchdog."""
        dt = now - self._t
        if dt < 0:
            return
        self._t = now
        if self.rebooting_until > -math.inf and now >= self.rebooting_until:
            self.rebooting_until = -math.inf
            self._reset_ram()  # a fault cause still present trips again just below
        self._apply_shutdown()
        if self.protocol == 2:
            wd = self.get("bus_watchdog")
            if wd > 0 and self.get("torque_enable") and now - last_instruction > 0.020 * wd:
                self.put("bus_watchdog", -1)
                self.put("goal_position", round(self.pos))
                self.put("goal_velocity", 0)
        if self._drives() and dt > 0:
            goal, rate = self._target()
            if goal is None:
                self.pos += rate * dt
                self.vel = rate
            else:
                err = goal - self.pos
                step = min(abs(err), rate * dt)
                self.pos += math.copysign(step, err)
                self.vel = math.copysign(step / dt, err) if step > 0 else 0.0
        else:
            self.vel = 0.0
        self._refresh(now)

    def _load_fraction(self) -> float:
        motion = 0.15 * self.vel / self._max_ticks_per_s()
        return max(-1.0, min(1.0, self.load_offset + motion))

    def _refresh(self, now: float) -> None:
        """Present-value registers from the physical state."""
        rpm = self.vel * 60.0 / TICKS_PER_REV
        load = self._load_fraction()
        tick_ms = int(1000 * (now - self._t0)) % 32768
        if self.protocol == 1:
            self.put("present_position", min(4095, max(0, round(self.pos))))
            units = min(1023, round(abs(rpm) / RPM_PER_UNIT_1))
            self.put("present_speed", units | (0x400 if rpm < 0 and units else 0))
            mag = min(1023, round(abs(load) * 1000))
            self.put("present_load", mag | (0x400 if load < 0 and mag else 0))
            self.put("present_voltage", round(10 * self.voltage_v))
            self.put("present_temperature", round(self.temperature_c))
            self.put("moving", int(self.vel != 0.0))
            self.put("realtime_tick", tick_ms)
            self.put("registered", int(self.registered is not None))
        else:
            self.put("present_position", round(self.pos))
            self.put("present_velocity", round(rpm / RPM_PER_UNIT_2))
            if self.model.stall_current_a:
                self.put("present_load", round(load * self.model.stall_current_a
                                               / CURRENT_A_PER_UNIT))
            else:
                self.put("present_load", round(load * 1000))
            self.put("present_input_voltage", round(10 * self.voltage_v))
            self.put("present_temperature", round(self.temperature_c))
            self.put("moving", int(self.vel != 0.0))
            self.put("realtime_tick", tick_ms)
            self.put("velocity_trajectory", self.get("present_velocity"))
            self.put("position_trajectory", self.get("present_position"))
            self.put("registered_instruction", int(self.registered is not None))

    # -- access ------------------------------------------------------------------------------

    def _resolve(self, address: int) -> int:
        """Address a byte really refers to (2.0 indirect data goes through its address)."""
        if self.protocol == 2:
            n = _INDIRECT_DATA_SLOT.get(address)
            if n is not None:
                return self.get(f"indirect_address_{n + 1}")
        return address

    def defined(self, address: int, length: int) -> bool:
        """Whether every address in the range is an item of this servo's control table."""
        end = address + length
        return address >= 0 and end <= len(self.table) and all(
            self._bytes[a] is not None for a in range(address, end))

    def read(self, address: int, length: int) -> tuple[int, bytes] | None:
        """(error, data) for a Read of `length` bytes at `address`; None: no reply."""
        end = address + length
        size = len(self.table)
        if self.read_error is not None:
            return self.read_error, b""
        if self.protocol == 1:
            if end > size:
                return int(Protocol1Error.RANGE), b""
            return 0, bytes(self.table[address:end])
        if end > size or length < 1:
            return int(Protocol2ErrorCode.ACCESS), b""
        gaps = [a for a in range(address, end) if self._bytes[a] is None]
        if gaps and self.undefined_read == "access_error":  # rule 4, read literally
            return int(Protocol2ErrorCode.ACCESS), b""
        if gaps and self.undefined_read == "silent":
            return None
        out = bytearray()
        for a in range(address, end):
            target = self._resolve(a)
            defined = self._bytes[a] is not None and 0 <= target < size
            out.append(self.table[target] if defined else 0)
        return 0, bytes(out)

    def write(self, address: int, data: bytes) -> int:
        """Apply a Write; the error value for its status packet (0 if it worked)."""
        if self.protocol == 1:
            return self._write_1(address, data)
        return self._write_2(address, data)

    def _write_1(self, address: int, data: bytes) -> int:
        end = address + len(data)
        if end > len(self.table) or any(self._bytes[a] is None or self._bytes[a][0] == "R"
                                    for a in range(address, end)):
            return int(Protocol1Error.RANGE)
        self.table[address:end] = data
        error = 0
        goal_at = self.regs["goal_position"][0]
        if address <= goal_at + 1 and end > goal_at:
            cw, ccw = self.get("cw_angle_limit"), self.get("ccw_angle_limit")
            wheel = cw == 0 and ccw == 0
            self.angle_limit_error = not wheel and not cw <= self.get("goal_position") <= ccw
            if self.angle_limit_error:
                error |= int(Protocol1Error.ANGLE_LIMIT)
        limit_at = self.regs["torque_limit"][0]
        if address <= limit_at + 1 and end > limit_at and self.get("torque_limit") > 0:
            self._apply_shutdown()  # a cause still present keeps the output off
        return error

    def _write_2(self, address: int, data: bytes) -> int:
        end = address + len(data)
        size = len(self.table)
        if end > size or not data:
            return int(Protocol2ErrorCode.ACCESS)
        if any(self._bytes[a] is None for a in range(address, end)):
            return int(Protocol2ErrorCode.ACCESS)  # rule 4: undefined address
        targets = [self._resolve(a) for a in range(address, end)]
        infos = [self._bytes[t] if 0 <= t < size else None for t in targets]
        if any(info is None or info[0] == "R" for info in infos):
            return int(Protocol2ErrorCode.ACCESS)
        torque_on = bool(self.get("torque_enable"))
        if torque_on and any(info[0] == "E" for info in infos if info):
            return int(Protocol2ErrorCode.ACCESS)
        direct = targets == list(range(address, end))
        if direct:
            first, last = infos[0], infos[-1]
            assert first is not None and last is not None
            if first[1] != address or last[1] + last[2] != end:
                return int(Protocol2ErrorCode.DATA_LENGTH)
        touched = {info[1] for info in infos if info}
        indirect = touched & _INDIRECT_ADDRESS_ITEMS
        if indirect and torque_on and self.indirect_locked_with_torque:
            return int(Protocol2ErrorCode.ACCESS)  # the switch: locked like EEPROM
        goals = {self.regs[g][0] for g in _GOALS_2}
        if self.get("bus_watchdog") == -1 and touched & goals:
            return int(Protocol2ErrorCode.DATA_RANGE)  # rule 8: goals read-only after a trip
        old = bytes(self.table)
        for t, b in zip(targets, data, strict=True):
            self.table[t] = b
        lo, hi = INDIRECT_RANGE_2
        for item in sorted(indirect):  # rule 6: RAM addresses only
            value = int.from_bytes(self.table[item:item + 2], "little")
            if not lo <= value <= hi:
                self.table[:] = old
                return int(Protocol2ErrorCode.DATA_RANGE)
        if self.regs["bus_watchdog"][0] in touched and not 0 <= self.get("bus_watchdog") <= 127:
            self.table[:] = old
            return int(Protocol2ErrorCode.DATA_RANGE)
        goal_at = self.regs["goal_position"][0]
        if goal_at in touched and self.get("operating_mode") == 3:
            lo, hi = self.get("min_position_limit"), self.get("max_position_limit")
            if not lo <= self.get("goal_position") <= hi:
                self.table[:] = old
                return int(Protocol2ErrorCode.DATA_LIMIT)
        te_at = self.regs["torque_enable"][0]
        if te_at in touched and self.get("torque_enable") and self.get("hardware_error_status"):
            self.table[:] = old  # no torque until a reboot clears the hardware error
            return int(Protocol2ErrorCode.RESULT_FAIL)
        if self.regs["operating_mode"][0] in touched:
            for name in ("profile_velocity", "profile_acceleration", "goal_velocity"):
                self.put(name, 0)
        return 0

    def reboot(self, now: float, duration_s: float) -> None:
        self.rebooting_until = now + duration_s
        self.put("torque_enable", 0)
        self.vel = 0.0


@dataclass
class _Counters:
    instructions: int = 0
    replies: int = 0
    rx_bytes: int = 0
    tx_bytes: int = 0
    rx_garbage_bytes: int = 0
    rx_bad_checksums: int = 0
    dropped_tx_bytes: int = 0


class ServoBusSimulator:
    """The Bento Arm's servo bus on a pty; see the module docstring.

    `ids`, `models` (id -> "MX-28"/"MX-64"/"MX-106") and `angle_limits` (id -> (lo, hi)
    ticks) default to the Bento Arm. `positions` are start positions in ticks (default: the
    middle of each joint's range). `return_delay_us` sets every servo's Return Delay Time
    register (rounded to 2 us units; the factory default is 500 us). `undefined_read`,
    `indirect_locked_with_torque` and `single_bulk_read` choose among the behaviours the
    documents leave open (see the module docstring).
    """

    def __init__(
        self,
        protocol: int = 1,
        *,
        baud: int = 1_000_000,
        ids: Sequence[int] = (1, 2, 3, 4, 5),
        models: Mapping[int, str] | None = None,
        angle_limits: Mapping[int, tuple[int, int]] | None = None,
        positions: Mapping[int, float] | None = None,
        return_delay_us: float = 500.0,
        temperature_c: float = 35.0,
        voltage_v: float = 12.0,
        physics_hz: float = 250.0,
        emulate_wire: bool = True,
        reboot_s: float = 0.05,
        link: str | os.PathLike[str] | None = None,
        history: int = 100_000,
        undefined_read: str = "access_error",
        indirect_locked_with_torque: bool = False,
        single_bulk_read: str = "silent",
    ) -> None:
        if protocol not in (1, 2):
            raise ValueError(f"protocol must be 1 or 2, got {protocol!r}")
        if physics_hz < 200:
            raise ValueError("physics_hz must be >= 200")
        if undefined_read not in UNDEFINED_READS:
            raise ValueError(f"undefined_read must be one of {UNDEFINED_READS}")
        if single_bulk_read not in SINGLE_BULK_READS:
            raise ValueError(f"single_bulk_read must be one of {SINGLE_BULK_READS}")
        self.single_bulk_read = single_bulk_read
        self.protocol = protocol
        self.baud = int(baud)
        self.emulate_wire = emulate_wire
        self.physics_period = 1.0 / physics_hz
        self.reboot_s = float(reboot_s)
        self.link = os.fspath(link) if link is not None else None
        self._codec: Any = p1 if protocol == 1 else p2
        models = dict(models or {i: BENTO_MODELS.get(i, "MX-28") for i in ids})
        limits = dict(angle_limits or {i: BENTO_ANGLE_LIMITS.get(i, (0, 4095)) for i in ids})
        rd_raw = max(0, min(254, round(return_delay_us / 2.0)))
        now = time.monotonic()
        self.servos: dict[int, SimServo] = {}
        for i in ids:
            lo, hi = limits[i]
            start = (positions or {}).get(i, (lo + hi) // 2)
            self.servos[i] = SimServo(protocol, i, MODELS[models[i]], (lo, hi), position=start,
                                      temperature_c=temperature_c, voltage_v=voltage_v,
                                      return_delay_raw=rd_raw, now=now,
                                      undefined_read=undefined_read,
                                      indirect_locked_with_torque=indirect_locked_with_torque)
        self.counters = _Counters()
        # (arrival time, instruction, each servo's exact position then [ticks], in id order)
        self._log: deque[tuple[float, Any, tuple[float, ...]]] = deque(maxlen=history)
        self._lock = threading.RLock()
        self._parser: Any = self._codec.InstructionParser()
        self._outbox: list[tuple[float, bytes]] = []  # (due time, bytes), sorted by time
        self._bus_free_at = 0.0
        self._last_instruction = now
        self._garbage: bytes = b""
        self._corrupt = 0
        self._master: int | None = None
        self._slave: int | None = None
        self._pty_path: str | None = None
        self._thread: threading.Thread | None = None
        self._wake_r: int | None = None
        self._wake_w: int | None = None
        self._commands: queue.SimpleQueue[tuple[str, threading.Event, list[Any]]] = (
            queue.SimpleQueue())
        self._running = False
        self._generation = 0  # pty openings; runners re-register when it changes
        self._loop: asyncio.AbstractEventLoop | None = None
        self._async_wake: asyncio.Event | None = None

    # -- pty ---------------------------------------------------------------------------------

    @property
    def path(self) -> str | None:
        """What a client opens: the link if one was given, else the pty slave's path
        (None while unplugged or stopped)."""
        if self._pty_path is None:
            return None
        return self.link or self._pty_path

    @property
    def pty_path(self) -> str | None:
        return self._pty_path

    @property
    def plugged(self) -> bool:
        return self._master is not None

    def _open_pty(self) -> str:
        master, slave = os.openpty()
        tty.setraw(slave)  # no echo, no line discipline: bytes pass as they are
        os.set_blocking(master, False)
        self._master, self._slave = master, slave
        self._generation += 1
        # Holding the slave open keeps the master readable-without-EIO while no client is
        # connected; the client's bytes still all arrive here.
        self._pty_path = os.ttyname(slave)
        self._parser = self._codec.InstructionParser()
        self._outbox.clear()
        if self.link:
            point_link(self.link, self._pty_path)
        log.info("servo bus simulator (protocol %d.0) on %s", self.protocol, self.path)
        return self.path or self._pty_path

    def _close_pty(self) -> None:
        if self._loop is not None and self._master is not None:
            with contextlib.suppress(Exception):  # asyncio runner: stop watching it first
                self._loop.remove_reader(self._master)
        for fd in (self._master, self._slave):
            if fd is not None:
                with contextlib.suppress(OSError):
                    os.close(fd)
        self._master = self._slave = None
        self._pty_path = None
        self._outbox.clear()
        if self.link:
            with contextlib.suppress(FileNotFoundError):
                os.unlink(self.link)

    # -- thread runner -----------------------------------------------------------------------

    def start(self) -> str:
        """Open the pty and serve it from a background thread; the path to open."""
        if self._running:
            raise RuntimeError("simulator already running")
        with self._lock:
            path = self._open_pty()
        self._wake_r, self._wake_w = os.pipe()
        os.set_blocking(self._wake_r, False)
        self._running = True
        self._thread = threading.Thread(target=self._run_thread, name="servo-bus-sim",
                                        daemon=True)
        self._thread.start()
        return path

    def stop(self) -> None:
        """Stop serving and close the pty. Idempotent."""
        if self._thread is None and self._loop is not None:
            self._running = False  # the serve() task closes the pty as it ends
            self._poke()
            return
        if self._thread is not None:
            self._running = False
            self._poke()
            self._thread.join(timeout=5.0)
            self._thread = None
            for fd in (self._wake_r, self._wake_w):
                if fd is not None:
                    with contextlib.suppress(OSError):
                        os.close(fd)
            self._wake_r = self._wake_w = None
        self._running = False
        with self._lock:
            self._close_pty()

    def __enter__(self) -> ServoBusSimulator:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def _poke(self) -> None:
        if self._wake_w is not None:
            with contextlib.suppress(OSError):
                os.write(self._wake_w, b"x")
        if self._loop is not None and self._async_wake is not None:
            self._loop.call_soon_threadsafe(self._async_wake.set)

    def _run_thread(self) -> None:
        # select() takes a microsecond timeout; epoll/poll round up to whole milliseconds,
        # which would swamp a 0.5 ms return delay.
        sel = selectors.SelectSelector()
        assert self._wake_r is not None
        sel.register(self._wake_r, selectors.EVENT_READ)
        registered: int | None = None
        generation = -1
        next_step = time.monotonic()
        try:
            while self._running:
                self._run_commands()
                if generation != self._generation or registered != self._master:
                    if registered is not None:
                        sel.unregister(registered)
                    registered, generation = self._master, self._generation
                    if registered is not None:
                        sel.register(registered, selectors.EVENT_READ)
                now = time.monotonic()
                due = self._outbox[0][0] if self._outbox else math.inf
                timeout = max(0.0, min(next_step, due) - now)
                for key, _ in sel.select(timeout):
                    if key.fd == self._wake_r:
                        with contextlib.suppress(OSError):
                            os.read(self._wake_r, 512)
                    elif key.fd == self._master:
                        self._read_master()
                now = time.monotonic()
                self._send_due(now)
                if now >= next_step:
                    with self._lock:
                        self._physics(now)
                    next_step += self.physics_period
                    if next_step < now:  # fell behind: resynchronise, do not burst
                        next_step = now + self.physics_period
        except Exception:  # keep a crash visible; a dead simulator looks like an unplug
            log.exception("servo bus simulator thread failed")
        finally:
            sel.close()

    def _run_commands(self) -> None:
        while True:
            try:
                name, done, result = self._commands.get_nowait()
            except queue.Empty:
                return
            try:
                with self._lock:
                    result.append(self._unplug() if name == "unplug" else self._replug())
            finally:
                done.set()

    def _in_runner(self, name: str) -> Any:
        """Run a pty command in the serving thread (or inline when not threaded)."""
        thread = self._thread
        if thread is None or threading.current_thread() is thread or not thread.is_alive():
            with self._lock:
                return self._unplug() if name == "unplug" else self._replug()
        done = threading.Event()
        result: list[Any] = []
        self._commands.put((name, done, result))
        self._poke()
        if not done.wait(5.0):
            raise RuntimeError(f"simulator did not {name}")
        return result[0] if result else None

    # -- asyncio runner ----------------------------------------------------------------------

    async def serve(self) -> None:
        """Serve on the running event loop until cancelled or `stop()`; opens the pty if
        needed (its path is `self.path` once this task has started)."""
        loop = asyncio.get_running_loop()
        self._loop = loop
        self._async_wake = asyncio.Event()
        self._running = True
        with self._lock:
            if self._master is None:
                self._open_pty()
        watched: int | None = None
        generation = -1
        next_step = time.monotonic()
        try:
            while self._running:
                if generation != self._generation or watched != self._master:
                    # _close_pty already stopped watching a closed master
                    watched, generation = self._master, self._generation
                    if watched is not None:
                        loop.add_reader(watched, self._on_async_readable)
                now = time.monotonic()
                self._send_due(now)
                if now >= next_step:
                    with self._lock:
                        self._physics(now)
                    next_step = max(next_step + self.physics_period, now)
                due = self._outbox[0][0] if self._outbox else math.inf
                wait = max(0.0, min(next_step, due) - time.monotonic())
                self._async_wake.clear()
                with contextlib.suppress(TimeoutError):
                    await asyncio.wait_for(self._async_wake.wait(), wait)
        finally:
            self._running = False
            with self._lock:
                self._close_pty()
            self._loop = None
            self._async_wake = None

    def _on_async_readable(self) -> None:
        self._read_master()
        if self._async_wake is not None:
            self._async_wake.set()

    # -- bytes in, bytes out -----------------------------------------------------------------

    def _read_master(self) -> None:
        master = self._master
        if master is None:
            return
        try:
            data = os.read(master, 4096)
        except (BlockingIOError, InterruptedError):
            return
        except OSError:
            return  # no client at the moment (we hold the slave, so this is rare)
        if data:
            with self._lock:
                self.feed(data, time.monotonic())

    def feed(self, data: bytes, now: float) -> None:
        """Bytes from the client (sans-I/O entry point; the runners call it)."""
        with self._lock:
            self.counters.rx_bytes += len(data)
            for event in self._parser.feed(data):
                if isinstance(event, Garbage):
                    self.counters.rx_garbage_bytes += event.size
                elif isinstance(event, BadChecksum):
                    self.counters.rx_bad_checksums += 1
                else:
                    self._instruction(event, now)

    def _send_due(self, now: float) -> None:
        with self._lock:
            while self._outbox and self._outbox[0][0] <= now:
                _, data = self._outbox.pop(0)
                self._write_master(data)

    def _write_master(self, data: bytes) -> None:
        if self._master is None:
            return
        try:
            n = os.write(self._master, data)
        except OSError:
            n = 0
        self.counters.tx_bytes += n
        self.counters.dropped_tx_bytes += len(data) - n

    def _occupy_bus(self, now: float, request_size: int) -> float:
        """The request crosses the (half-duplex) wire after whatever is on it; when it ends.
        Unanswered packets (sync writes) hold up the next replies too."""
        t = max(now, self._bus_free_at)
        if self.emulate_wire:
            t += request_size * 10 / self.baud
        self._bus_free_at = t
        return t

    def _queue_replies(self, t: float, replies: Sequence[tuple[SimServo, bytes]]) -> None:
        """Schedule status packets from `t` (the end of the request) as a bus carries them:
        each servo's return delay and its packet, one after the other."""
        for servo, packet in replies:
            if self._corrupt > 0:
                self._corrupt -= 1
                packet = packet[:-1] + bytes(((packet[-1] ^ 0x5A) & 0xFF,))
            if self._garbage:
                packet, self._garbage = self._garbage + packet, b""
            if self.emulate_wire:
                t += servo.return_delay_s + len(packet) * 10 / self.baud
            self._outbox.append((t, packet))
            self.counters.replies += 1
        self._bus_free_at = t
        self._outbox.sort(key=lambda item: item[0])
        if self._outbox and self._outbox[0][0] <= time.monotonic():
            self._send_due(time.monotonic())
        self._poke_runner()

    def _poke_runner(self) -> None:
        thread = self._thread
        if thread is not None and threading.current_thread() is not thread:
            self._poke()

    # -- instructions ------------------------------------------------------------------------

    def _physics(self, now: float) -> None:
        for servo in self.servos.values():
            servo.advance(now, self._last_instruction)

    def _status(self, servo: SimServo, error: int = 0, params: bytes = b"") -> bytes:
        return self._codec.encode_status(servo.id, servo.status_error(error), params)

    def _replying(self, servo_id: int, now: float, level: int) -> SimServo | None:
        """The servo that answers an instruction needing Status Return Level >= `level`."""
        servo = self.servos.get(servo_id)
        if servo is None or servo.muted or not servo.listening(now):
            return None
        if level > 0 and servo.status_return_level < level:
            return None
        return servo

    def _instruction(self, inst: Any, now: float) -> None:
        self.counters.instructions += 1
        self._physics(now)  # reads see the state of now; writes act from now
        self._log.append((now, inst, tuple(s.pos for s in self.servos.values())))
        self._last_instruction = now
        size = len(inst.encode())
        codec = self._codec
        kind = type(inst).__name__
        listening = {i: s for i, s in self.servos.items() if s.listening(now)}
        replies: list[tuple[SimServo, bytes]] = []

        def reply(servo_id: int, level: int, error: int = 0, params: bytes = b"") -> None:
            servo = self._replying(servo_id, now, level)
            if servo is not None:
                replies.append((servo, self._status(servo, error, params)))

        if kind == "Ping":
            if inst.id == codec.BROADCAST_ID:
                if self.protocol == 2:
                    for i in sorted(listening):
                        s = listening[i]
                        reply(i, 0, 0, self._ping_params(s))
            elif inst.id in listening:
                reply(inst.id, 0, 0, self._ping_params(listening[inst.id]))
        elif kind == "Read":
            if inst.id in listening:
                result = listening[inst.id].read(inst.address, inst.length)
                if result is not None:
                    reply(inst.id, 1, *result)
        elif kind in ("Write", "RegWrite"):
            targets = list(listening) if inst.id == codec.BROADCAST_ID else (
                [inst.id] if inst.id in listening else [])
            for i in targets:
                if kind == "Write":
                    error = listening[i].write(inst.address, inst.data)
                else:
                    listening[i].registered = (inst.address, inst.data)
                    error = 0
                if inst.id != codec.BROADCAST_ID:
                    reply(i, 2, error)
        elif kind == "Action":
            for i, s in listening.items():
                if s.registered is not None and inst.id in (i, codec.BROADCAST_ID):
                    address, data = s.registered
                    s.registered = None
                    s.write(address, data)
            if inst.id in listening:
                reply(inst.id, 2)
        elif kind == "SyncWrite":
            for item in inst.items:
                if item.id in listening:
                    listening[item.id].write(inst.address, item.data)
        elif kind == "BulkWrite":
            for item in inst.items:
                if item.id in listening:
                    listening[item.id].write(item.address, item.data)
        elif kind in ("BulkRead", "SyncRead"):
            if kind == "BulkRead":
                items = [(it.id, it.address, it.length) for it in inst.items]
            else:
                items = [(i, inst.address, inst.length) for i in inst.ids]
            firsts: dict[int, tuple[int, int]] = {}
            for servo_id, address, length in items:
                firsts.setdefault(servo_id, (address, length))  # a repeated id counts once
            single = kind == "BulkRead" and self.protocol == 1 and len(firsts) == 1
            if single and self.single_bulk_read != "answer":  # rule 2 and its switch
                if self.single_bulk_read == "instruction_error":
                    (servo_id,) = firsts
                    reply(servo_id, 1, int(Protocol1Error.INSTRUCTION))
                firsts = {}
            for servo_id, (address, length) in firsts.items():
                servo = self._replying(servo_id, now, 1)
                if servo is None:
                    break  # the next servo waits for this one's reply forever
                result = servo.read(address, length)
                if result is None:
                    break  # silent: and so is everyone after it
                replies.append((servo, self._status(servo, *result)))
        elif kind == "Reboot":
            if inst.id in listening:
                reply(inst.id, 0)
                listening[inst.id].reboot(now, self.reboot_s)
        elif kind == "FactoryReset":
            if inst.id in listening:
                reply(inst.id, 2)
                listening[inst.id]._factory_defaults()
        elif kind == "Clear":
            if inst.id in listening:
                reply(inst.id, 2)
        elif kind == "RawInstruction" and inst.id in listening:
            error = (int(Protocol1Error.INSTRUCTION) if self.protocol == 1
                     else int(Protocol2ErrorCode.INSTRUCTION))
            reply(inst.id, 0, error)
        # FastSyncRead and anything else: no reply (MX(2.0) does not list them).
        t = self._occupy_bus(now, size)
        if replies:
            self._queue_replies(t, replies)

    def _ping_params(self, servo: SimServo) -> bytes:
        if self.protocol == 1:
            return b""
        return servo.get("model_number").to_bytes(2, "little") + bytes(
            (servo.get("firmware_version"),))

    # -- inspection --------------------------------------------------------------------------

    def _servo(self, servo_id: int) -> SimServo:
        try:
            return self.servos[servo_id]
        except KeyError:
            raise KeyError(f"no simulated servo with id {servo_id}") from None

    def position(self, servo_id: int) -> float:
        """Exact position of a servo now, in ticks."""
        with self._lock:
            self._physics(time.monotonic())
            return self._servo(servo_id).pos

    def positions(self) -> dict[int, float]:
        with self._lock:
            self._physics(time.monotonic())
            return {i: s.pos for i, s in self.servos.items()}

    def register(self, servo_id: int, name: str) -> int:
        with self._lock:
            self._physics(time.monotonic())
            return self._servo(servo_id).get(name)

    def instructions(self, kind: str | Iterable[str] | None = None) -> list[Any]:
        """Decoded instructions received so far (oldest first), optionally by class name
        ("SyncWrite", "BulkRead", ...). `inst.encode()` gives the exact bytes."""
        kinds = {kind} if isinstance(kind, str) else (set(kind) if kind is not None else None)
        with self._lock:
            return [inst for _, inst, _ in self._log
                    if kinds is None or type(inst).__name__ in kinds]

    def instruction_log(self, kind: str | Iterable[str] | None = None
                        ) -> list[tuple[float, Any, dict[int, float]]]:
        """Like `instructions`, each as (monotonic arrival time, instruction, {servo id:
        exact position in ticks when it arrived})."""
        kinds = {kind} if isinstance(kind, str) else (set(kind) if kind is not None else None)
        with self._lock:
            ids = list(self.servos)
            return [(t, inst, dict(zip(ids, positions, strict=True)))
                    for t, inst, positions in self._log
                    if kinds is None or type(inst).__name__ in kinds]

    def goal_writes(self) -> list[tuple[float, dict[int, tuple[int, int]], dict[int, float]]]:
        """Every Sync Write of goal and speed together (1.0: Goal Position + Moving Speed at
        30; 2.0: Profile Velocity + Goal Position at 112), as (arrival time, {servo id: (goal
        ticks, speed units)}, {servo id: exact position in ticks when it arrived})."""
        address, length = (30, 4) if self.protocol == 1 else (112, 8)
        out = []
        for t, inst, positions in self.instruction_log("SyncWrite"):
            if (inst.address, inst.length) != (address, length):
                continue
            if self.protocol == 1:
                items = {it.id: (p1.unpack_value(it.data[0:2]), p1.unpack_value(it.data[2:4]))
                         for it in inst.items}
            else:
                items = {it.id: (p2.unpack_value(it.data[4:8], signed=True),
                                 p2.unpack_value(it.data[0:4])) for it in inst.items}
            out.append((t, items, positions))
        return out

    def clear_log(self) -> None:
        with self._lock:
            self._log.clear()

    # -- injection ---------------------------------------------------------------------------

    def set_position(self, servo_id: int, ticks: float) -> None:
        """Move a servo by hand (e.g. a joint pushed while torque is off)."""
        with self._lock:
            s = self._servo(servo_id)
            s.pos = float(ticks)
            s._refresh(time.monotonic())

    def set_register(self, servo_id: int, name: str, value: int) -> None:
        """Set a register directly, bypassing access rules (test setup)."""
        with self._lock:
            self._servo(servo_id).put(name, value)

    def set_temperature(self, servo_id: int, celsius: float) -> None:
        with self._lock:
            self._servo(servo_id).temperature_c = float(celsius)
            self._physics(time.monotonic())

    def set_voltage(self, servo_id: int, volts: float) -> None:
        with self._lock:
            self._servo(servo_id).voltage_v = float(volts)
            self._physics(time.monotonic())

    def set_load(self, servo_id: int, fraction: float) -> None:
        """Static load on a joint (fraction of maximum torque, + = CCW)."""
        with self._lock:
            self._servo(servo_id).load_offset = float(fraction)

    def inject_overload(self, servo_id: int, active: bool = True) -> None:
        """Start (or remove) an overload cause on a servo; the shutdown it trips stays
        latched after removal until the client clears it (1.0 Torque Limit, 2.0 Reboot)."""
        with self._lock:
            self._servo(servo_id).overload = active
            self._physics(time.monotonic())

    def power_cycle(self, servo_id: int) -> None:
        """A brown-out of one servo: deaf for `reboot_s`, then RAM at power-on values
        (torque off; on 2.0 the indirect addresses reset and latched errors clear)."""
        with self._lock:
            self._servo(servo_id).reboot(time.monotonic(), self.reboot_s)

    def set_mute(self, servo_id: int, muted: bool = True) -> None:
        """A servo that hears and obeys but never replies (broken TX, wrong Return Level)."""
        with self._lock:
            self._servo(servo_id).muted = muted

    def refuse_reads(self, servo_id: int, error: int | None = 7) -> None:
        """A servo that answers every Read (and group read) with this error byte and no
        data (e.g. another model or firmware); None ends it."""
        with self._lock:
            self._servo(servo_id).read_error = error

    def inject_garbage(self, data: bytes) -> None:
        """Bytes sent just before the next status packet (line noise, another master)."""
        with self._lock:
            self._garbage += bytes(data)

    def corrupt_next_replies(self, n: int = 1) -> None:
        """Break the checksum / CRC of the next `n` status packets."""
        with self._lock:
            self._corrupt += int(n)

    def unplug(self) -> None:
        """Pull the USB adapter: close the pty (clients see their port vanish)."""
        self._in_runner("unplug")

    def replug(self) -> str:
        """Plug back in: a new pty (the `link` path follows it); the path to open."""
        return self._in_runner("replug")

    def _unplug(self) -> None:
        self._close_pty()

    def _replug(self) -> str:
        if self._master is not None:
            return self.path or ""
        return self._open_pty()


def main(argv: Sequence[str] | None = None) -> int:
    """`bento-lfd simulate arm`: serve a simulated Bento Arm bus until SIGINT/SIGTERM."""
    ap = argparse.ArgumentParser(prog="bento-lfd simulate arm",
                                 description="Simulated Bento Arm servo bus on a pty.")
    ap.add_argument("--protocol", type=int, choices=(1, 2), default=1)
    ap.add_argument("--baud", type=int, default=1_000_000,
                    help="baud rate used to time replies (a pty itself has none)")
    ap.add_argument("--link", help="also make the pty reachable at this path (a symlink), "
                    "e.g. the [arm] port of the configuration")
    ap.add_argument("--return-delay-us", type=float, default=500.0,
                    help="Return Delay Time of every servo (factory default 500)")
    ap.add_argument("--no-wire-time", action="store_true",
                    help="reply as fast as possible instead of at the baud rate")
    args = ap.parse_args(argv)
    sim = ServoBusSimulator(args.protocol, baud=args.baud, link=args.link,
                            return_delay_us=args.return_delay_us,
                            emulate_wire=not args.no_wire_time)
    with stop_on_signals() as stop:
        path = sim.start()
        try:
            print(path, flush=True)
            while not stop.wait(0.5):
                pass
        finally:
            sim.stop()
    return 0

if __name__ == "__main__":
    raise SystemExit(main())
