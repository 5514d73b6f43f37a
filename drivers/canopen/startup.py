"""The start-up sequence of `CanArm.connect` on a `CanopenLink`: `DriveStartup`.

Start-up
--------
1. NMT *reset communication* to each configured node, then wait for every boot-up message:
   a node that does not boot within `boot_timeout_s` is an error naming it.
2. Per node, SDO writes (each confirmed, an abort names the object and the reason):
   device type must be a CiA 402 drive (0x1000), modes of operation = profile velocity
   (0x6060 = 3, checked in 0x6061), profile acceleration/deceleration and quick-stop
   deceleration, software position limits (0x607D) from the joint limits, target velocity
   0 (first, so that a drive a dead controller left running is stopped as early as
   possible), the PDO layout of `cia402.pdo_configuration` (RPDO1 controlword + target
   velocity, acted on at once; TPDO1 statusword + position and TPDO2 velocity on every
   SYNC), its heartbeat period (0x1017) and a heartbeat consumer (0x1016) on this
   controller, read back.
3. What the drive does when that heartbeat stops (the controller died or hung): 0x1029:01
   (error behaviour on a communication error) = 2, NMT STOPPED, and 0x6007 (abort connection
   option code) = 3 quick stop or 2 disable voltage (`loss_reaction`), each written and
   read back. CiA 301's usual 0x1029 default only sends the drive to PRE-OPERATIONAL, where
   it stops reading RPDOs and may keep its last target velocity, and 0x6007's default is
   the manufacturer's, so neither is left to chance. STOPPED rather than PRE-OPERATIONAL:
   it is an abort-connection event in itself on drives that react only to NMT changes, and
   a stopped node obeys nothing but NMT, so a stalled controller that comes back cannot
   drive it with stale PDOs or SDOs. A drive that refuses either (an SDO abort, or a value
   that does not read back) stops the connect with a `DeviceMismatch` naming
   the node and the object, unless `accept_no_loss_reaction` (a bench only): then it is
   logged as a warning and shown in `drive_states()`.
4. NMT *start*; every node must report OPERATIONAL in its heartbeat.
"""

from __future__ import annotations

import asyncio
from collections.abc import Sequence
from typing import Any

from drivers.base import DeviceError, DeviceMismatch, DeviceTimeout
from drivers.canopen import cia402, protocol
from drivers.canopen.joint import CanJoint, DriveNode
from drivers.canopen.link import DEVICE, CanopenLink, log
from drivers.canopen.protocol import NmtCommand, NmtState

__all__ = ["LOSS_NMT", "LOSS_REACTIONS", "DriveStartup", "ModeMismatch"]

#: 0x6007 (abort connection option code) for each `loss_reaction`.
LOSS_REACTIONS: dict[str, cia402.AbortConnection] = {
    "quick_stop": cia402.AbortConnection.QUICK_STOP,
    "disable_voltage": cia402.AbortConnection.DISABLE_VOLTAGE,
}
#: 0x1029:01 (error behaviour, communication error): NMT STOPPED on a heartbeat event.
LOSS_NMT = cia402.ErrorBehaviour.STOPPED
_LOSS_HINT = (": without it a drive may keep moving when this controller dies "
              "(arm.accept_no_loss_reaction = true connects anyway, for a bench only)")


class ModeMismatch(DeviceMismatch):
    """A drive is not in the mode of operation this driver set (profile velocity)."""

    kind = "mode"


class DriveStartup(CanopenLink):
    """A `CanopenLink` that brings its drives from reset to OPERATIONAL, configured (module
    docstring); `link` options go to `CanopenLink`."""

    def __init__(self, joints: Sequence[CanJoint], *, heartbeat_period_s: float = 0.02,
                 drive_watchdog_s: float = 0.2, acceleration: float = 20.0,
                 quick_stop_deceleration: float = 40.0, loss_reaction: str = "quick_stop",
                 accept_no_loss_reaction: bool = False, boot_timeout_s: float = 1.0,
                 **link: Any) -> None:
        # (An arm without joints is the link's error, and reported first.)
        if joints and loss_reaction not in LOSS_REACTIONS:
            raise ValueError(f"loss_reaction must be one of {', '.join(LOSS_REACTIONS)}, "
                             f"got {loss_reaction!r}")
        super().__init__(joints, **link)
        self.heartbeat_period_s = heartbeat_period_s
        self.drive_watchdog_s = drive_watchdog_s
        self.acceleration = acceleration
        self.quick_stop_deceleration = quick_stop_deceleration
        self.loss_reaction = loss_reaction
        self.accept_no_loss_reaction = bool(accept_no_loss_reaction)
        self.boot_timeout_s = boot_timeout_s

    async def _start_nodes(self) -> None:
        """Steps 1-4 of the module docstring."""
        await self._reset_nodes()
        await self._configure_nodes()
        for n in self._nodes:
            self._send(protocol.nmt(NmtCommand.START, n.joint.node))
        self._send_heartbeat()
        if not await self._wait_until(
                lambda: all(n.nmt is NmtState.OPERATIONAL for n in self._nodes),
                max(self.boot_timeout_s, 3 * self.heartbeat_period_s)):
            late = ", ".join(f"{n.label} ({n.nmt.name.lower() if n.nmt else 'silent'})"
                             for n in self._nodes if n.nmt is not NmtState.OPERATIONAL)
            raise DeviceTimeout(DEVICE, f"not operational after NMT start: {late}")
        for n in self._nodes:
            n.configured = True
        log.info("arm: %d CANopen drive(s) operational on %s %s", len(self._nodes),
                 self.interface, self.channel)

    async def _reset_nodes(self) -> None:
        """Forget what was known of each node, reset its communication, wait for its boot."""
        for n in self._nodes:
            n.booted = n.configured = n.reset_seen = False
            n.nmt = None
            n.statusword = n.position = n.velocity = None
            n.emcy.clear()
            n.controlword = int(cia402.Command.SHUTDOWN)
            n.enabled_wanted = False
            self._send(protocol.nmt(NmtCommand.RESET_COMMUNICATION, n.joint.node))
        if not await self._wait_until(lambda: all(n.booted for n in self._nodes),
                                      self.boot_timeout_s):
            missing = ", ".join(n.label for n in self._nodes if not n.booted)
            raise DeviceTimeout(DEVICE, f"no boot-up message from {missing} within "
                                f"{self.boot_timeout_s:g} s of NMT reset communication (is it "
                                f"powered, on {self.channel}, with that node id?)")

    async def _configure_nodes(self) -> None:
        # Every node to the end (no cancelling the others at the first error), then one
        # error naming every node that failed: the daemon shows it as the arm's fault.
        results = await asyncio.gather(*(self._configure(n) for n in self._nodes),
                                       return_exceptions=True)
        errors = [r for r in results if isinstance(r, BaseException)]
        for e in errors:
            if not isinstance(e, DeviceError):
                raise e
        if errors:
            texts = [str(e).removeprefix(f"{DEVICE}: ") for e in errors]
            hint = any(t.endswith(_LOSS_HINT) for t in texts)
            text = "; ".join(t.removesuffix(_LOSS_HINT) for t in texts)
            raise type(errors[0])(DEVICE, text + (_LOSS_HINT if hint else ""))

    async def _configure(self, n: DriveNode) -> None:
        """Step 2 of the module docstring, then step 3 (`_configure_loss_reaction`)."""
        j = n.joint
        device_type = await self._read_object(n, cia402.DEVICE_TYPE, 0)
        if device_type & 0xFFFF != 402:
            raise DeviceMismatch(DEVICE, f"{n.label}: device type 0x{device_type:08X} is not "
                                 f"a CiA 402 drive")
        await self._write(n, cia402.TARGET_VELOCITY, 0, 0, 4)
        await self._write(n, cia402.MODES_OF_OPERATION, 0, cia402.PROFILE_VELOCITY_MODE, 1)
        mode = await self._read_object(n, cia402.MODES_DISPLAY, 0, signed=True)
        if mode != cia402.PROFILE_VELOCITY_MODE:
            raise ModeMismatch(DEVICE, f"{n.label}: modes of operation display reads {mode}, "
                               f"not profile velocity (3)")
        accel = max(1, round(self.acceleration * j.counts_per_rad))
        qstop = max(1, round(self.quick_stop_deceleration * j.counts_per_rad))
        lo, hi = j.limit_counts()
        for index, sub, value in ((cia402.PROFILE_ACCELERATION, 0, accel),
                                  (cia402.PROFILE_DECELERATION, 0, accel),
                                  (cia402.QUICK_STOP_DECELERATION, 0, qstop),
                                  (cia402.SOFTWARE_POSITION_LIMIT, 1, lo),  # signed: LE
                                  (cia402.SOFTWARE_POSITION_LIMIT, 2, hi)):  # two's compl.
            await self._write(n, index, sub, value, 4)
        for index, sub, value, size in cia402.pdo_configuration(j.node):
            await self._write(n, index, sub, value, size)
        await self._write(n, cia402.PRODUCER_HEARTBEAT, 0,
                          max(1, round(self.heartbeat_period_s * 1e3)), 2)
        consumer = ((self.controller_node_id << 16)
                    | max(1, round(self.drive_watchdog_s * 1e3)))
        problem = await self._write_read_back(n, cia402.CONSUMER_HEARTBEAT, 1, consumer, 4,
                                              "consumer heartbeat time",
                                              f"watch node {self.controller_node_id}")
        if problem:  # without it the drive never notices that the controller is gone
            raise DeviceMismatch(DEVICE, problem)
        await self._configure_loss_reaction(n)

    async def _configure_loss_reaction(self, n: DriveNode) -> None:
        """0x1029:01 = STOPPED and 0x6007 = `loss_reaction`, each read back (module
        docstring, start-up step 3)."""
        code = LOSS_REACTIONS[self.loss_reaction]
        problems = [p for p in (
            await self._write_read_back(n, cia402.ERROR_BEHAVIOUR, 1, int(LOSS_NMT), 1,
                                        "error behaviour on a communication error",
                                        "NMT stopped"),
            await self._write_read_back(n, cia402.ABORT_CONNECTION_OPTION, 0, int(code), 2,
                                        "abort connection option code",
                                        self.loss_reaction.replace("_", " "), signed=True),
        ) if p]
        if not problems:
            n.loss_reaction = (f"{self.loss_reaction} (0x6007 = {int(code)}, 0x1029:01 = "
                               f"{int(LOSS_NMT)})")
            return
        text = "; ".join(problems)
        if self.accept_no_loss_reaction:
            n.loss_reaction = f"not configured: {text}"
            log.warning("%s (arm.accept_no_loss_reaction: connecting anyway; this drive may "
                        "keep moving when the controller dies)", text)
            return
        raise DeviceMismatch(DEVICE, text + _LOSS_HINT)
