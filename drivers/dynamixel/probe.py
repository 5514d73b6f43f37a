"""`probe`: what answers on a Dynamixel bus, servo by servo (for `bento-lfd probe`)."""

from __future__ import annotations

from collections.abc import Iterable
from typing import Any

from .bus import BusTimeout, DynamixelBus, ReadRefused
from .dialect import dialect_for
from .models import MODEL_NAMES

__all__ = ["probe"]


async def probe(port: str, baud: int = 1_000_000, protocol: int = 1,
                ids: Iterable[int] = range(1, 6), **bus_options: Any) -> list[dict[str, Any]]:
    """Ask each id on a bus what it is; one dict per id (`answered` False if silent).

    Keys: id, answered, model, model_name, firmware, return_delay_us, position_ticks,
    position_rad (direction +1), temperature_c, voltage_v, errors (names of the conditions
    set), and torque_limit (1.0) or hardware_error_status (2.0). Raises
    `DeviceDisconnected` if the port cannot be opened.
    """
    bus = DynamixelBus(port, baud, protocol, **bus_options)
    dialect = dialect_for(protocol)
    units = dialect.units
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
            try:
                facts = await dialect.probe_servo(bus, servo_id, ping)
            except BusTimeout:
                entry["errors"] = ["stopped answering"]
                continue
            except ReadRefused as exc:
                entry["errors"] = [str(exc).removeprefix(f"{exc.device}: ")]
                continue
            entry.update(facts.registers)
            entry.update(model=facts.model, model_name=MODEL_NAMES.get(facts.model, "unknown"),
                         firmware=facts.firmware, return_delay_us=2 * facts.return_delay_raw,
                         position_ticks=facts.ticks, position_rad=units.ticks_to_rad(facts.ticks),
                         temperature_c=float(facts.temperature),
                         voltage_v=units.volts(facts.volts_raw), errors=facts.errors)
    finally:
        await bus.close()
    return out
