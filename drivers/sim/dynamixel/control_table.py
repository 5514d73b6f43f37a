"""The simulated servos' control tables and models (declarative; rule 5 of `servo`).

`REGISTERS_1` (MX, Protocol 1.0) and `REGISTERS_2` (MX(2.0)) name every item the simulator
keeps: (address, size, access, signed), access "R" read-only, "E" EEPROM (2.0: locked while
torque is on), "W" RAM read/write. Sources: EM mx-28.md, mx-28-2.md, mx-64-2.md,
mx-106-2.md; SDK control_table *.model (see `servo` for the tags). `BYTES_*` give, per
address, the item it belongs to (None: undefined), for the access rules. `MODELS` holds
each model's numbers, no-load speed and stall current; `BENTO_MODELS` and
`BENTO_ANGLE_LIMITS` the Bento Arm's servos as brachIOplexus configures them.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from dataclasses import dataclass

__all__ = [
    "BENTO_ANGLE_LIMITS",
    "BENTO_MODELS",
    "BYTES_1",
    "BYTES_2",
    "BYTES_2_MX28",
    "CURRENT_A_PER_UNIT",
    "GOALS_2",
    "INDIRECT_ADDRESS_2",
    "INDIRECT_ADDRESS_ITEMS",
    "INDIRECT_DATA_2",
    "INDIRECT_DATA_SLOT",
    "INDIRECT_RANGE_2",
    "MODELS",
    "NOT_ON_MX28_2",
    "N_INDIRECT",
    "REGISTERS_1",
    "REGISTERS_2",
    "RPM_PER_UNIT_1",
    "RPM_PER_UNIT_2",
    "TABLE_SIZE",
    "TICKS_PER_REV",
    "ModelSpec",
    "byte_map",
    "indirect_at",
]

TICKS_PER_REV = 4096
RPM_PER_UNIT_1 = 0.114  # 1.0 Moving Speed / Present Speed
RPM_PER_UNIT_2 = 0.229  # 2.0 Profile Velocity / Goal Velocity / Present Velocity
CURRENT_A_PER_UNIT = 0.00336  # MX-64/106(2.0) Present Current


@dataclass(frozen=True)
class ModelSpec:
    """One MX model: its model numbers, no-load speed and stall current."""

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
N_INDIRECT = 56
INDIRECT_ADDRESS_2 = 168
INDIRECT_DATA_2 = 224


def indirect_at(n: int) -> tuple[int, int]:
    """(Indirect Address, Indirect Data) addresses of slot n (0-based)."""
    if n < 28:
        return 168 + 2 * n, 224 + n
    return 578 + 2 * (n - 28), 634 + (n - 28)


for _n in range(N_INDIRECT):
    _addr, _data = indirect_at(_n)
    REGISTERS_2[f"indirect_address_{_n + 1}"] = (_addr, 2, "W", False)
    REGISTERS_2[f"indirect_data_{_n + 1}"] = (_data, 1, "W", False)
INDIRECT_DATA_SLOT = {indirect_at(n)[1]: n for n in range(N_INDIRECT)}
INDIRECT_ADDRESS_ITEMS = {indirect_at(n)[0] for n in range(N_INDIRECT)}
#: What an Indirect Address may hold (rule 6): the RAM area.
INDIRECT_RANGE_2 = (64, 661)
#: Items MX-28(2.0) does not have (rule 5).
NOT_ON_MX28_2 = ("current_limit", "goal_current")
GOALS_2 = ("goal_pwm", "goal_current", "goal_velocity", "goal_position")
TABLE_SIZE = {1: 256, 2: 662}  # 2.0: up to Indirect Data 56 (661)


def byte_map(regs: Mapping[str, tuple[int, int, str, bool]], size: int,
              leave_out: Iterable[str] = ()) -> list[tuple[str, int, int] | None]:
    """Per address: (access, start address of the item, item size), None if undefined."""
    table: list[tuple[str, int, int] | None] = [None] * size
    for name, (address, length, access, _) in regs.items():
        if name in leave_out:
            continue
        for a in range(address, address + length):
            table[a] = (access, address, length)
    return table


BYTES_1 = byte_map(REGISTERS_1, TABLE_SIZE[1])
BYTES_2 = byte_map(REGISTERS_2, TABLE_SIZE[2])
BYTES_2_MX28 = byte_map(REGISTERS_2, TABLE_SIZE[2], NOT_ON_MX28_2)
