"""CiA 402 motor drives on a CAN bus as the prosthesis's arm: `CanArm`.

`CanArm` implements `drivers.base.ArmDriver` for joints that are CANopen servo drives
(CiA 301 communication, CiA 402 drive profile) instead of Dynamixel servos. It speaks the
small subset it needs directly on python-can: the frames come from the sans-I/O codecs in
`drivers.canopen.protocol` and `drivers.canopen.cia402`, and this module only moves them
between the codec and the bus and keeps track of what each drive said.

Units
-----
Joint angles are radians and velocities rad/s at the interface; `CanJoint` is the one place
that converts: ``angle = zero_rad + direction * counts / counts_per_rad``, and velocities
use the same factor per second (the drive's velocity unit must be position counts per
second: set its factor group so if it is not).

Start-up (`connect`)
--------------------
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

Per tick
--------
`read()` sends the controller's own heartbeat and one SYNC, then waits (`pdo_timeout_s`)
for every node's TPDO1 and TPDO2 of that SYNC. `command()` sends one RPDO1 per node. A
node that misses the SYNC reads NaN this tick (the gate stops its joint); no node at all
raises `DeviceTimeout`.

Torque
------
`torque(True)` writes target velocity 0 and walks each drive's state machine to OPERATION
ENABLED (shutdown, switch on, enable operation), so it holds where it is: no jump. A drive
in FAULT is left there (its fault is reported; `clear_faults()` resets it). `torque(False)`
sends *disable operation*. A stop is velocity 0, which a velocity-mode drive holds.

Faults
------
`ArmReading.faults` carries, per joint (source "arm.<joint>"), every tick while it lasts
and once more inactive when it is gone:

=============== =======================================================================
kind            from
=============== =======================================================================
heartbeat       no heartbeat from the node for `heartbeat_timeout_s`
nmt_state       the node's heartbeat shows a state other than OPERATIONAL
EMCY kinds      an emergency message (`cia402.emcy_kind`: overcurrent, input_voltage,
                overheating, motor_encoder, following_error, ...) until the node sends
                an error-reset EMCY (any code 00xxh, as CiA 301 and python-canopen read it)
drive_fault     statusword shows FAULT (or FAULT REACTION) with no EMCY naming a cause
disabled        the drive left OPERATION ENABLED by itself (quick stop, a lost supply);
                the driver then sends *quick stop* instead of *enable operation*, so it
                never re-enables without `clear_faults()` or `torque(True)`
drive_warning   statusword warning bit (a warning: motion continues)
timeout         no PDO reply to this tick's SYNC (position NaN)
=============== =======================================================================

A node's boot-up message while configured (it reset: its PDO layout is gone) raises
`DeviceReset`; the daemon latches it and connects again. `clear_faults()`
sends a fault reset (a rising edge of controlword bit 7) to drives in FAULT, NMT start to
nodes that left OPERATIONAL, and re-enables the drives that should be enabled.

Asyncio
-------
python-can's `Notifier` delivers frames on the event loop: through `loop.add_reader` on
buses with a file descriptor (socketcan), or from its reader thread by
`call_soon_threadsafe` (the virtual bus). Sends never block (``timeout=0``); a full
transmit queue or a downed interface is a `DeviceError`.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import math
import time
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from typing import Any

import can
import numpy as np

from drivers.base import (
    ArmReading,
    DeviceDisconnected,
    DeviceError,
    DeviceFault,
    DeviceFaulted,
    DeviceMismatch,
    DeviceReset,
    DeviceTimeout,
    LoopLock,
    fault_changes,
)
from drivers.canopen import cia402, protocol
from drivers.canopen.cia402 import DriveState
from drivers.canopen.protocol import Frame, NmtCommand, NmtState

log = logging.getLogger(__name__)

WARNING_KINDS = frozenset({"drive_warning"})
_DEVICE = "arm"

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


class SdoRefused(DeviceMismatch):
    """A drive answered an SDO request with an abort (`code`)."""

    def __init__(self, message: str, code: int) -> None:
        super().__init__(_DEVICE, message)
        self.code = code


@dataclass(frozen=True)
class CanJoint:
    """One joint on one drive; every device-unit conversion of this driver."""

    name: str
    node: int
    min_rad: float
    max_rad: float
    max_velocity: float
    direction: int = 1
    counts_per_rad: float = 4096.0 / (2.0 * math.pi)
    zero_rad: float = 0.0

    def __post_init__(self) -> None:
        if not 1 <= self.node <= protocol.MAX_NODE:
            raise ValueError(f"joint {self.name}: node id must be 1..127, got {self.node}")
        if self.direction not in (1, -1):
            raise ValueError(f"joint {self.name}: direction must be +1 or -1")
        if not (math.isfinite(self.counts_per_rad) and self.counts_per_rad > 0):
            raise ValueError(f"joint {self.name}: counts_per_rad must be > 0")
        if not self.min_rad < self.max_rad:
            raise ValueError(f"joint {self.name}: min_rad must be < max_rad")

    def angle(self, counts: int) -> float:
        return self.zero_rad + self.direction * counts / self.counts_per_rad

    def counts(self, angle: float) -> int:
        return round((angle - self.zero_rad) * self.counts_per_rad * self.direction)

    def rad_s(self, counts_s: int) -> float:
        return self.direction * counts_s / self.counts_per_rad

    def counts_s(self, rad_s: float) -> int:
        return round(rad_s * self.counts_per_rad * self.direction)

    def limit_counts(self) -> tuple[int, int]:
        a, b = self.counts(self.min_rad), self.counts(self.max_rad)
        return min(a, b), max(a, b)


@dataclass
class _Node:
    """What the driver knows of one drive."""

    joint: CanJoint
    statusword: int | None = None
    position: int | None = None
    velocity: int | None = None
    gen1: int = -1                  # the SYNC generation of the last TPDO1 / TPDO2
    gen2: int = -1
    heartbeat_t: float = -math.inf
    nmt: NmtState | None = None
    booted: bool = False            # boot-up message seen (since the last reset we sent)
    configured: bool = False
    reset_seen: bool = False        # booted while configured: its PDO layout is gone
    emcy: dict[str, str] = field(default_factory=dict)
    reported: dict[str, str] = field(default_factory=dict)
    controlword: int = int(cia402.Command.SHUTDOWN)
    enabled_wanted: bool = False
    angle: float = math.nan         # this tick's angle (NaN when it missed the SYNC)
    loss_reaction: str = ""         # what 0x1029/0x6007 were set to at connect, or why not

    @property
    def label(self) -> str:
        return f"{self.joint.name} (node {self.joint.node})"

    @property
    def source(self) -> str:
        return f"arm.{self.joint.name}"

    def state(self) -> DriveState | None:
        if self.statusword is None:
            return None
        try:
            return cia402.decode_state(self.statusword)
        except protocol.ProtocolError:
            return None


class CanArm:
    """CiA 402 velocity-mode drives on one CAN bus (implements `drivers.base.ArmDriver`)."""

    def __init__(self, joints: Sequence[CanJoint], *, interface: str = "socketcan",
                 channel: str = "can0", bitrate: int | None = None, max_velocity: float = 2.0,
                 controller_node_id: int = 127, heartbeat_period_s: float = 0.02,
                 heartbeat_timeout_s: float = 0.1, drive_watchdog_s: float = 0.2,
                 pdo_timeout_s: float = 0.01, sdo_timeout_s: float = 0.1, retries: int = 1,
                 acceleration: float = 20.0, quick_stop_deceleration: float = 40.0,
                 loss_reaction: str = "quick_stop", accept_no_loss_reaction: bool = False,
                 boot_timeout_s: float = 1.0, clock: Callable[[], float] = time.monotonic,
                 bus_factory: Callable[[], can.BusABC] | None = None) -> None:
        if not joints:
            raise ValueError("CanArm needs at least one joint")
        if loss_reaction not in LOSS_REACTIONS:
            raise ValueError(f"loss_reaction must be one of {', '.join(LOSS_REACTIONS)}, "
                             f"got {loss_reaction!r}")
        nodes = [j.node for j in joints]
        if len(set(nodes)) != len(nodes):
            raise ValueError(f"node ids must be distinct, got {nodes}")
        if controller_node_id in nodes or not 1 <= controller_node_id <= protocol.MAX_NODE:
            raise ValueError(f"controller node id {controller_node_id} must be 1..127 and "
                             f"not a drive's")
        self.joints = tuple(j.name for j in joints)
        self.can_joints = tuple(joints)
        self._nodes = [_Node(j) for j in joints]
        self._by_id = {n.joint.node: n for n in self._nodes}
        self.interface = interface
        self.channel = channel
        self.bitrate = bitrate
        self.max_velocity = float(max_velocity)
        self.controller_node_id = controller_node_id
        self.heartbeat_period_s = heartbeat_period_s
        self.heartbeat_timeout_s = heartbeat_timeout_s
        self.drive_watchdog_s = drive_watchdog_s
        self.pdo_timeout_s = pdo_timeout_s
        self.sdo_timeout_s = sdo_timeout_s
        self.retries = retries
        self.acceleration = acceleration
        self.quick_stop_deceleration = quick_stop_deceleration
        self.loss_reaction = loss_reaction
        self.accept_no_loss_reaction = bool(accept_no_loss_reaction)
        self.boot_timeout_s = boot_timeout_s
        self._clock = clock
        self._bus_factory = bus_factory
        self._bus: can.BusABC | None = None
        self._notifier: can.Notifier | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._connected = False
        self._torque_on = False
        self._gen = 0
        self._pdo_waiter: asyncio.Future[None] | None = None
        self._sdo_waiters: dict[int, tuple[int, int, asyncio.Future[Any]]] = {}
        self._changed: asyncio.Event | None = None
        self._loop_lock = LoopLock()
        self.counters = {"frames_in": 0, "frames_out": 0, "malformed": 0, "sdo_retries": 0,
                         "sdo_aborts": 0, "pdo_misses": 0, "emcy": 0}

    @classmethod
    def from_config(cls, arm: Any, **options: Any) -> CanArm:
        """From an `[arm]` configuration object (duck-typed: the `can_*` keys,
        `joints.names()`, `joints.get(name)` with `id`, limits, `max_velocity`,
        `direction`, `counts_per_rad`, `zero_rad`; `loss_reaction` and
        `accept_no_loss_reaction` default to quick stop, not accepted)."""
        joints = []
        for name in arm.joints.names():
            j = arm.joints.get(name)
            joints.append(CanJoint(name, j.id, j.min_rad, j.max_rad, j.max_velocity,
                                   j.direction, j.counts_per_rad, j.zero_rad))
        bitrate = arm.can_bitrate if arm.can_interface != "socketcan" else None
        return cls(joints, interface=arm.can_interface, channel=arm.can_channel,
                   bitrate=bitrate, controller_node_id=arm.controller_node_id,
                   heartbeat_period_s=arm.heartbeat_period_s,
                   heartbeat_timeout_s=arm.heartbeat_timeout_s,
                   drive_watchdog_s=arm.drive_watchdog_s, pdo_timeout_s=arm.pdo_timeout_s,
                   sdo_timeout_s=arm.sdo_timeout_s, retries=arm.retries,
                   acceleration=arm.acceleration,
                   quick_stop_deceleration=arm.quick_stop_deceleration,
                   loss_reaction=getattr(arm, "loss_reaction", "quick_stop"),
                   accept_no_loss_reaction=getattr(arm, "accept_no_loss_reaction", False),
                   **options)

    @property
    def _lock(self) -> asyncio.Lock:
        """Serialises the driver's operations; one per event loop."""
        return self._loop_lock()

    # -- state -------------------------------------------------------------------------------

    @property
    def connected(self) -> bool:
        return self._connected

    @property
    def torque_on(self) -> bool:
        return self._torque_on

    def drive_states(self) -> list[dict[str, Any]]:
        """What the driver knows of each drive (for status displays and probe)."""
        out = []
        for n in self._nodes:
            state = n.state()
            out.append({"joint": n.joint.name, "node": n.joint.node,
                        "nmt": n.nmt.name.lower() if n.nmt is not None else None,
                        "state": state.value if state is not None else None,
                        "statusword": n.statusword, "position_counts": n.position,
                        "loss_reaction": n.loss_reaction, "faults": sorted(n.reported)})
        return out

    # -- bus ---------------------------------------------------------------------------------

    def _open_bus(self) -> can.BusABC:
        if self._bus_factory is not None:
            return self._bus_factory()
        kwargs: dict[str, Any] = {"interface": self.interface, "channel": self.channel}
        if self.bitrate is not None:
            kwargs["bitrate"] = self.bitrate
        return can.Bus(**kwargs)

    def _send(self, frame: Frame) -> None:
        bus = self._bus
        if bus is None:
            raise DeviceDisconnected(_DEVICE, "the CAN bus is not open")
        msg = can.Message(arbitration_id=frame.cob_id, data=frame.data, is_extended_id=False)
        try:
            bus.send(msg, timeout=0)  # never block the loop: a full queue is an error
        except can.CanError as exc:
            raise DeviceDisconnected(_DEVICE, f"CAN send on {self.channel} failed: {exc}") from exc
        self.counters["frames_out"] += 1

    def _on_message(self, msg: can.Message) -> None:
        # Runs on the event loop (python-can's Notifier with loop=...).
        if msg.is_error_frame or msg.is_remote_frame or msg.is_extended_id:
            return
        self.counters["frames_in"] += 1
        try:
            parsed = protocol.parse(Frame(msg.arbitration_id, bytes(msg.data)))
        except (protocol.ProtocolError, ValueError) as exc:
            self.counters["malformed"] += 1
            log.debug("CAN: ignored a malformed frame %03X %s: %s", msg.arbitration_id,
                      bytes(msg.data).hex(), exc)
            return
        node = self._by_id.get(getattr(parsed, "node", -1))
        if node is None:
            return
        if isinstance(parsed, protocol.Pdo) and parsed.direction == "tx":
            self._on_tpdo(node, parsed)
        elif isinstance(parsed, protocol.Heartbeat):
            node.heartbeat_t = self._clock()
            node.nmt = parsed.state
            if parsed.state is NmtState.BOOTUP:
                node.booted = True
                if node.configured:
                    node.reset_seen = True
                    log.warning("arm.%s: boot-up message: the drive reset", node.joint.name)
        elif isinstance(parsed, protocol.Emergency):
            self._on_emcy(node, parsed)
        elif isinstance(parsed, protocol.SdoReply | protocol.SdoAbort):
            if isinstance(parsed, protocol.SdoAbort) and not parsed.from_server:
                return
            wait = self._sdo_waiters.get(node.joint.node)
            if wait is not None and (wait[0], wait[1]) == (parsed.index, parsed.subindex) \
                    and not wait[2].done():
                wait[2].set_result(parsed)
        if self._changed is not None:
            self._changed.set()

    def _on_tpdo(self, node: _Node, pdo: protocol.Pdo) -> None:
        try:
            if pdo.n == 1:
                node.statusword, node.position = cia402.unpack_tpdo1(pdo.data)
                node.gen1 = self._gen
            elif pdo.n == 2:
                node.velocity = cia402.unpack_tpdo2(pdo.data)
                node.gen2 = self._gen
            else:
                return
        except protocol.ProtocolError as exc:
            self.counters["malformed"] += 1
            log.debug("arm.%s: ignored TPDO%d: %s", node.joint.name, pdo.n, exc)
            return
        waiter = self._pdo_waiter
        if waiter is not None and not waiter.done() and all(
                n.gen1 == self._gen and n.gen2 == self._gen for n in self._nodes):
            waiter.set_result(None)

    def _on_emcy(self, node: _Node, e: protocol.Emergency) -> None:
        self.counters["emcy"] += 1
        kind, message = cia402.emcy_kind(e.error_code)
        if kind == "error_reset":
            if node.emcy:
                log.info("arm.%s: error reset (EMCY 0x%04X)", node.joint.name, e.error_code)
            node.emcy.clear()
            return
        text = f"{node.label}: {message} (error register 0x{e.error_register:02X})"
        if kind not in node.emcy:
            log.warning("arm.%s: %s", node.joint.name, text)
        node.emcy[kind] = text

    async def _wait_until(self, done: Callable[[], bool], timeout: float) -> bool:
        """Wait (frame by frame) until `done()` or `timeout` s; whether it became true."""
        assert self._changed is not None
        deadline = self._clock() + timeout
        while not done():
            remaining = deadline - self._clock()
            if remaining <= 0:
                return False
            self._changed.clear()
            with contextlib.suppress(TimeoutError):
                await asyncio.wait_for(self._changed.wait(), remaining)
        return True

    # -- SDO ---------------------------------------------------------------------------------

    @staticmethod
    def _object(index: int, sub: int, name: str | None) -> str:
        where = f"0x{index:04X}" if name and sub == 0 else f"0x{index:04X}:{sub:02X}"
        return f"object {where} ({name})" if name else where

    async def _sdo(self, node: _Node, frame: Frame, index: int, sub: int,
                   what: str, name: str | None = None) -> protocol.SdoReply:
        loop = asyncio.get_running_loop()
        for attempt in range(self.retries + 1):
            fut: asyncio.Future[Any] = loop.create_future()
            self._sdo_waiters[node.joint.node] = (index, sub, fut)
            try:
                self._send(frame)
                reply = await asyncio.wait_for(fut, self.sdo_timeout_s)
            except TimeoutError:
                if attempt < self.retries:
                    self.counters["sdo_retries"] += 1
                continue
            finally:
                self._sdo_waiters.pop(node.joint.node, None)
            if isinstance(reply, protocol.SdoAbort):
                self.counters["sdo_aborts"] += 1
                obj = self._object(index, sub, name)
                raise SdoRefused(f"{node.label}: {what} {obj} refused: SDO abort "
                                 f"{protocol.abort_message(reply.code)}", reply.code)
            return reply
        raise DeviceTimeout(_DEVICE, f"{node.label}: no SDO reply to {what} "
                          f"{self._object(index, sub, name)} within "
                          f"{self.sdo_timeout_s * 1e3:.0f} ms")

    async def _write(self, node: _Node, index: int, sub: int, value: int, size: int,
                     name: str | None = None) -> None:
        frame = protocol.sdo_download(node.joint.node, index, sub, value, size)
        reply = await self._sdo(node, frame, index, sub, "write", name)
        if reply.kind != "download_ack":
            raise DeviceMismatch(_DEVICE, f"{node.label}: write {self._object(index, sub, name)} "
                              f"got an upload reply")

    async def _read_object(self, node: _Node, index: int, sub: int,
                           signed: bool = False, name: str | None = None) -> int:
        reply = await self._sdo(node, protocol.sdo_upload(node.joint.node, index, sub),
                                index, sub, "read", name)
        if reply.kind != "upload":
            raise DeviceMismatch(_DEVICE, f"{node.label}: read {self._object(index, sub, name)} "
                              f"got a download acknowledgement")
        return protocol.int_from(reply.data, signed)

    async def _write_read_back(self, node: _Node, index: int, sub: int, value: int,
                               size: int, name: str, meaning: str, *,
                               signed: bool = False) -> str | None:
        """Write an object and read it back: None when it holds `value`, else what is wrong
        (an SDO abort, or the value it reads back). No reply at all stays an error."""
        try:
            await self._write(node, index, sub, value, size, name)
            back = await self._read_object(node, index, sub, signed, name)
        except SdoRefused as exc:
            return str(exc).removeprefix(f"{_DEVICE}: ")
        if back != value:
            return (f"{node.label}: {self._object(index, sub, name)} reads back {back} after "
                    f"the write of {value} ({meaning})")
        return None

    # -- connect / close ---------------------------------------------------------------------

    async def connect(self) -> None:
        async with self._lock:
            await self._shutdown_bus()
            self._loop = asyncio.get_running_loop()
            self._changed = asyncio.Event()
            try:
                self._bus = await asyncio.to_thread(self._open_bus)
            except (can.CanError, OSError, ValueError) as exc:
                raise DeviceDisconnected(_DEVICE, f"cannot open CAN {self.interface} channel "
                                  f"{self.channel!r}: {exc}") from exc
            self._notifier = can.Notifier(self._bus, [self._on_message], timeout=0.05,
                                          loop=self._loop)
            try:
                await self._start_nodes()
                self._connected = True
                self._torque_on = False
                await self._read()
            except BaseException:
                await self._shutdown_bus()  # not connected: nothing half-open is left
                raise

    async def _start_nodes(self) -> None:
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
            raise DeviceTimeout(_DEVICE, f"no boot-up message from {missing} within "
                              f"{self.boot_timeout_s:g} s of NMT reset communication (is it "
                              f"powered, on {self.channel}, with that node id?)")
        # Every node to the end (no cancelling the others at the first error), then one
        # error naming every node that failed: the daemon shows it as the arm's fault.
        results = await asyncio.gather(*(self._configure(n) for n in self._nodes),
                                       return_exceptions=True)
        errors = [r for r in results if isinstance(r, BaseException)]
        for e in errors:
            if not isinstance(e, DeviceError):
                raise e
        if errors:
            texts = [str(e).removeprefix(f"{_DEVICE}: ") for e in errors]
            hint = any(t.endswith(_LOSS_HINT) for t in texts)
            text = "; ".join(t.removesuffix(_LOSS_HINT) for t in texts)
            raise type(errors[0])(_DEVICE, text + (_LOSS_HINT if hint else ""))
        for n in self._nodes:
            self._send(protocol.nmt(NmtCommand.START, n.joint.node))
        self._send_heartbeat()
        if not await self._wait_until(
                lambda: all(n.nmt is NmtState.OPERATIONAL for n in self._nodes),
                max(self.boot_timeout_s, 3 * self.heartbeat_period_s)):
            late = ", ".join(f"{n.label} ({n.nmt.name.lower() if n.nmt else 'silent'})"
                             for n in self._nodes if n.nmt is not NmtState.OPERATIONAL)
            raise DeviceTimeout(_DEVICE, f"not operational after NMT start: {late}")
        for n in self._nodes:
            n.configured = True
        log.info("arm: %d CANopen drive(s) operational on %s %s", len(self._nodes),
                 self.interface, self.channel)

    async def _configure(self, n: _Node) -> None:
        j = n.joint
        device_type = await self._read_object(n, cia402.DEVICE_TYPE, 0)
        if device_type & 0xFFFF != 402:
            raise DeviceMismatch(_DEVICE, f"{n.label}: device type 0x{device_type:08X} is not a "
                              f"CiA 402 drive")
        await self._write(n, cia402.TARGET_VELOCITY, 0, 0, 4)
        await self._write(n, cia402.MODES_OF_OPERATION, 0, cia402.PROFILE_VELOCITY_MODE, 1)
        mode = await self._read_object(n, cia402.MODES_DISPLAY, 0, signed=True)
        if mode != cia402.PROFILE_VELOCITY_MODE:
            raise ModeMismatch(_DEVICE, f"{n.label}: modes of operation display reads {mode}, "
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
            raise DeviceMismatch(_DEVICE, problem)
        await self._configure_loss_reaction(n)

    async def _configure_loss_reaction(self, n: _Node) -> None:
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
        raise DeviceMismatch(_DEVICE, text + _LOSS_HINT)

    async def close(self) -> None:
        async with self._lock:
            if self._bus is not None and self._connected and not self._torque_on:
                # Drives already disabled: stop their CANopen communication too.
                with contextlib.suppress(DeviceError):
                    for n in self._nodes:
                        self._send(protocol.nmt(NmtCommand.STOP, n.joint.node))
            self._connected = False
            await self._shutdown_bus()

    async def _shutdown_bus(self) -> None:
        notifier, bus = self._notifier, self._bus
        self._notifier = self._bus = None
        self._connected = False
        if notifier is not None:
            await asyncio.to_thread(notifier.stop, 0.5)
        if bus is not None:
            with contextlib.suppress(Exception):
                await asyncio.to_thread(bus.shutdown)

    def _check(self) -> None:
        if not self._connected or self._bus is None:
            raise DeviceDisconnected(_DEVICE, "not connected")

    # -- per tick ----------------------------------------------------------------------------

    def _send_heartbeat(self) -> None:
        self._send(protocol.heartbeat(self.controller_node_id, NmtState.OPERATIONAL))

    async def read(self) -> ArmReading:
        async with self._lock:
            self._check()
            return await self._read(publish=True)

    async def _read(self, *, publish: bool = False) -> ArmReading:
        """One SYNC and its PDOs. Only `read()` publishes fault events (a change seen by an
        internal read is reported by the next tick's read, not swallowed)."""
        if any(n.reset_seen for n in self._nodes):
            reset = ", ".join(n.label for n in self._nodes if n.reset_seen)
            self._connected = False
            raise DeviceReset(_DEVICE, f"{reset} reset (boot-up message): its configuration "
                              f"is gone; connecting again")
        self._send_heartbeat()
        self._gen += 1
        gen = self._gen
        waiter: asyncio.Future[None] = asyncio.get_running_loop().create_future()
        self._pdo_waiter = waiter
        self._send(protocol.sync())
        try:
            await asyncio.wait_for(waiter, self.pdo_timeout_s)
        except TimeoutError:
            pass
        finally:
            self._pdo_waiter = None
        t = self._clock()
        positions = np.full(len(self._nodes), math.nan)
        velocities = np.full(len(self._nodes), math.nan)
        fresh = 0
        for k, n in enumerate(self._nodes):
            if n.gen1 == gen and n.gen2 == gen and n.position is not None \
                    and n.velocity is not None:
                positions[k] = n.joint.angle(n.position)
                velocities[k] = n.joint.rad_s(n.velocity)
                fresh += 1
            else:
                self.counters["pdo_misses"] += 1
            n.angle = float(positions[k])
        if fresh == 0:
            raise DeviceTimeout(_DEVICE, f"no drive answered the SYNC within "
                              f"{self.pdo_timeout_s * 1e3:.0f} ms")
        return ArmReading(t, positions, velocities, self._fault_events(t) if publish else ())

    def _conditions(self, n: _Node, now: float) -> dict[str, str]:
        found: dict[str, str] = dict(n.emcy)
        age = now - n.heartbeat_t
        if age > self.heartbeat_timeout_s:
            found["heartbeat"] = (f"{n.label}: no heartbeat for "
                                  + (f"{age * 1e3:.0f} ms" if math.isfinite(age) else "ever")
                                  + f" (timeout {self.heartbeat_timeout_s * 1e3:.0f} ms)")
        elif n.nmt is not None and n.nmt is not NmtState.OPERATIONAL:
            found["nmt_state"] = (f"{n.label}: NMT state {n.nmt.name.lower()}, not "
                                  f"operational")
        if math.isnan(n.angle):
            found["timeout"] = f"{n.label}: no PDO reply to this tick's SYNC"
            # What was last seen is not gone because the node went quiet.
            for kind, msg in n.reported.items():
                if kind != "timeout":
                    found.setdefault(kind, msg)
            return found
        state = n.state()
        if state in (DriveState.FAULT, DriveState.FAULT_REACTION_ACTIVE) and not n.emcy:
            found["drive_fault"] = (f"{n.label}: drive in {state.value} (statusword "
                                    f"0x{n.statusword:04X}); clear_faults() resets it")
        if n.enabled_wanted and state is not DriveState.OPERATION_ENABLED:
            # Never re-enable by itself: quick stop keeps it stopped whatever it does next.
            n.controlword = int(cia402.Command.QUICK_STOP)
            if state not in (DriveState.FAULT, DriveState.FAULT_REACTION_ACTIVE):
                found["disabled"] = (f"{n.label}: drive left operation enabled "
                                     f"({state.value if state else 'unknown state'})")
        if n.statusword is not None and n.statusword & cia402.STATUS_BITS["warning"]:
            found["drive_warning"] = f"{n.label}: the drive reports a warning (statusword bit 7)"
        return found

    def _fault_events(self, now: float) -> tuple[DeviceFault, ...]:
        events = []
        for n in self._nodes:
            cur = self._conditions(n, now)
            # A missed PDO is counted, not logged: the daemon latches lasting silence.
            events += fault_changes(n.source, cur, n.reported, WARNING_KINDS, log,
                                    quiet=("timeout",))
            n.reported = cur
        return tuple(events)

    def _velocity_counts(self, n: _Node, v: float) -> int:
        """The driver's own clamp: finite, bounded, no motion past a limit or while the
        position is unknown or the drive is not enabled."""
        j = n.joint
        if not math.isfinite(v) or math.isnan(n.angle):
            return 0
        if n.controlword != int(cia402.Command.ENABLE_OPERATION):
            return 0
        bound = min(j.max_velocity, self.max_velocity)
        v = max(-bound, min(bound, v))
        count = 1.0 / j.counts_per_rad  # a limit is reached to within one count
        if (v > 0 and n.angle >= j.max_rad - count) or (v < 0 and n.angle <= j.min_rad + count):
            return 0
        return j.counts_s(v)

    async def command(self, velocities: np.ndarray) -> None:
        async with self._lock:
            self._check()
            v = np.asarray(velocities, dtype=np.float64)
            if v.shape != (len(self._nodes),):
                raise ValueError(f"expected {len(self._nodes)} velocities, got shape {v.shape}")
            for k, n in enumerate(self._nodes):
                data = cia402.pack_rpdo1(n.controlword, self._velocity_counts(n, float(v[k])))
                self._send(protocol.rpdo(n.joint.node, 1, data))

    async def hold(self) -> None:
        """Velocity 0 to every drive (a velocity-mode drive holds it with torque)."""
        async with self._lock:
            self._check()
            for n in self._nodes:
                self._send(protocol.rpdo(n.joint.node, 1, cia402.pack_rpdo1(n.controlword, 0)))

    # -- torque and faults -------------------------------------------------------------------

    async def torque(self, on: bool) -> None:
        async with self._lock:
            self._check()
            try:
                if on:
                    async with asyncio.TaskGroup() as tg:
                        for n in self._nodes:
                            tg.create_task(self._enable(n))
                else:
                    for n in self._nodes:
                        n.enabled_wanted = False
                        n.controlword = int(cia402.Command.DISABLE_OPERATION)
                        await self._write(n, cia402.CONTROLWORD, 0, n.controlword, 2)
            except* DeviceError as group:
                raise group.exceptions[0] from None
            self._torque_on = on
            await self._read()

    async def _enable(self, n: _Node, *, reset_fault: bool = False) -> bool:
        """Walk the drive to OPERATION ENABLED at velocity 0; whether it got there (a drive
        in FAULT stays unless `reset_fault`)."""
        await self._write(n, cia402.TARGET_VELOCITY, 0, 0, 4)
        last = n.controlword
        for _ in range(8):
            sw = await self._read_object(n, cia402.STATUSWORD, 0)
            n.statusword = sw
            try:
                state = cia402.decode_state(sw)
            except protocol.ProtocolError as exc:
                raise DeviceMismatch(_DEVICE, f"{n.label}: {exc}") from None
            if state is DriveState.OPERATION_ENABLED:
                n.controlword = int(cia402.Command.ENABLE_OPERATION)
                n.enabled_wanted = True
                return True
            if state is DriveState.FAULT and not reset_fault:
                n.enabled_wanted = True  # reported as a fault until cleared
                n.controlword = int(cia402.Command.QUICK_STOP)
                return False
            word = cia402.step_toward_enabled(state)
            if word is None:
                await asyncio.sleep(0.01)  # it changes state by itself (fault reaction)
                continue
            if word & cia402.CONTROLWORD_FAULT_RESET and last & cia402.CONTROLWORD_FAULT_RESET:
                await self._write(n, cia402.CONTROLWORD, 0, 0, 2)  # the reset needs an edge
            await self._write(n, cia402.CONTROLWORD, 0, word, 2)
            last = word
            await asyncio.sleep(0)
        state = n.state()
        raise DeviceFaulted(_DEVICE, f"{n.label}: could not enable operation (still "
                          f"{state.value if state else 'unknown'})")

    async def clear_faults(self, joints: Iterable[str] | None = None) -> list[str]:
        """Fault reset and re-enable (see the module docstring); the joints acted on."""
        wanted = set(self.joints if joints is None else joints)
        async with self._lock:
            self._check()
            acted: list[str] = []
            for n in self._nodes:
                if n.joint.name not in wanted or not n.reported.keys() - WARNING_KINDS:
                    continue
                if n.nmt is not None and n.nmt is not NmtState.OPERATIONAL:
                    self._send(protocol.nmt(NmtCommand.START, n.joint.node))
                if n.enabled_wanted or self._torque_on:
                    try:
                        await self._enable(n, reset_fault=True)
                    except DeviceError as exc:
                        log.error("%s: %s", n.source, exc)
                        continue
                acted.append(n.joint.name)
            await self._read()
            return acted


async def probe(interface: str, channel: str, nodes: Sequence[int], *,
                bitrate: int | None = None, listen_s: float = 0.5,
                sdo_timeout_s: float = 0.1) -> dict[str, Any]:
    """Which nodes answer, without resetting or commanding them: each node's device type,
    identity, statusword (SDO reads) and the NMT state of its heartbeat (listened for
    `listen_s`)."""
    joints = [CanJoint(f"node{n}", n, 0.0, 1.0, 1.0) for n in nodes]
    spare = next(i for i in range(127, 0, -1) if i not in nodes)
    arm = CanArm(joints, interface=interface, channel=channel, bitrate=bitrate,
                 controller_node_id=spare, sdo_timeout_s=sdo_timeout_s, retries=0)
    arm._loop = asyncio.get_running_loop()
    arm._changed = asyncio.Event()
    try:
        arm._bus = await asyncio.to_thread(arm._open_bus)
    except (can.CanError, OSError, ValueError) as exc:
        return {"interface": interface, "channel": channel, "error": str(exc), "nodes": []}
    arm._notifier = can.Notifier(arm._bus, [arm._on_message], timeout=0.05, loop=arm._loop)
    report: list[dict[str, Any]] = []
    try:
        for n in arm._nodes:
            entry: dict[str, Any] = {"node": n.joint.node}
            try:
                dt = await arm._read_object(n, cia402.DEVICE_TYPE, 0)
                entry["device_type"] = f"0x{dt:08X}"
                entry["cia402"] = dt & 0xFFFF == 402
                entry["statusword"] = await arm._read_object(n, cia402.STATUSWORD, 0)
                entry["state"] = cia402.decode_state(entry["statusword"]).value
                with contextlib.suppress(DeviceError):
                    entry["heartbeat_ms"] = await arm._read_object(
                        n, cia402.PRODUCER_HEARTBEAT, 0)
                for sub, key in ((1, "vendor_id"), (2, "product_code"), (3, "revision")):
                    with contextlib.suppress(DeviceError):
                        entry[key] = await arm._read_object(n, cia402.IDENTITY, sub)
            except (DeviceError, protocol.ProtocolError) as exc:
                entry["error"] = str(exc)
            report.append(entry)
        await asyncio.sleep(listen_s)
        for n, entry in zip(arm._nodes, report, strict=True):
            # None: no heartbeat heard (a drive's producer is often off until configured)
            entry["nmt"] = n.nmt.name.lower() if n.nmt is not None else None
            entry["answers"] = "error" not in entry or n.nmt is not None
    finally:
        await arm._shutdown_bus()
    return {"interface": interface, "channel": channel, "nodes": report}
