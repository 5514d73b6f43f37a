"""The Trigno probe (`bento-lfd probe`): what the base says, and the rates it really streams."""

from __future__ import annotations

from typing import Any

from .driver import TrignoEmg
from .protocol import IM_PORTS, PortSet

__all__ = ["probe"]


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
        out["measured"] = {
            **measured, "seconds": float(seconds),
            **drv.connection_samples(),
            "first_block_samples": int(first.emg.shape[0]),
        }
        return out
    finally:
        await drv.close()
