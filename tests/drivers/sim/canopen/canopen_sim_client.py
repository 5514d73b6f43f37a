"""What the simulated-drive tests share: a minimal CANopen master (`Client`) on its own
python-can virtual bus, and small helpers (imported by the tests beside this file)."""

from __future__ import annotations

import itertools
import threading
import time
from collections.abc import Callable

import can

from drivers.canopen import cia402 as c4
from drivers.canopen import protocol as co
from drivers.canopen.protocol import Frame, NmtState
from drivers.sim.canopen.simulator import CanDriveSimulator

_ids = itertools.count()
TIMEOUT = 1.0


def new_channel() -> str:
    return f"bento-test-can-{next(_ids)}-{time.monotonic_ns()}"


def wait_until(cond: Callable[[], object], timeout: float = 2.0) -> None:
    deadline = time.monotonic() + timeout
    while not cond():
        if time.monotonic() > deadline:
            raise AssertionError("condition not met in time")
        time.sleep(0.005)


class Client:
    """A minimal CANopen master on its own bus connection."""

    def __init__(self, channel: str) -> None:
        self.bus = can.Bus(interface="virtual", channel=channel)
        self.backlog: list[Frame] = []  # frames passed over while waiting for a reply

    def send(self, frame: Frame) -> None:
        self.bus.send(can.Message(arbitration_id=frame.cob_id, data=frame.data,
                                  is_extended_id=False))

    def recv(self, timeout: float = TIMEOUT) -> Frame | None:
        if self.backlog:
            return self.backlog.pop(0)
        return self._recv_bus(timeout)

    def _recv_bus(self, timeout: float) -> Frame | None:
        msg = self.bus.recv(timeout)
        return None if msg is None else Frame(msg.arbitration_id, bytes(msg.data))

    def drain(self, seconds: float = 0.0) -> list[Frame]:
        out: list[Frame] = []
        deadline = time.monotonic() + seconds
        while (frame := self.recv(max(0.0, deadline - time.monotonic()))) is not None:
            out.append(frame)
        return out

    def expect(self, pred: Callable[[Frame], bool], timeout: float = TIMEOUT) -> Frame:
        deadline = time.monotonic() + timeout
        while True:
            frame = self.recv(max(0.0, deadline - time.monotonic()))
            if frame is None:
                raise AssertionError("expected frame did not arrive")
            if pred(frame):
                return frame

    def sdo(self, request: Frame, timeout: float = TIMEOUT) -> co.SdoReply | co.SdoAbort | None:
        self.send(request)
        node = request.cob_id - co.SDO_RX
        deadline = time.monotonic() + timeout
        while (frame := self._recv_bus(max(0.0, deadline - time.monotonic()))) is not None:
            if frame.cob_id == co.SDO_TX + node:
                msg = co.parse(frame)
                assert isinstance(msg, co.SdoReply | co.SdoAbort)
                return msg
            self.backlog.append(frame)
        return None

    def read(self, node: int, index: int, sub: int = 0, signed: bool = False) -> int:
        reply = self.sdo(co.sdo_upload(node, index, sub))
        assert isinstance(reply, co.SdoReply), reply
        return co.int_from(reply.data, signed)

    def write(self, node: int, index: int, sub: int, value: int, size: int) -> None:
        reply = self.sdo(co.sdo_download(node, index, sub, value, size))
        assert isinstance(reply, co.SdoReply) and reply.kind == "download_ack", (
            hex(index), sub, reply)

    def abort_code(self, request: Frame) -> int:
        reply = self.sdo(request)
        assert isinstance(reply, co.SdoAbort), reply
        return reply.code

    def configure(self, node: int) -> None:
        for index, sub, value, size in c4.pdo_configuration(node):
            self.write(node, index, sub, value, size)
        self.write(node, c4.MODES_OF_OPERATION, 0, c4.PROFILE_VELOCITY_MODE, 1)

    def enable(self, node: int) -> None:
        for cw in (c4.Command.SHUTDOWN, c4.Command.SWITCH_ON, c4.Command.ENABLE_OPERATION):
            self.write(node, c4.CONTROLWORD, 0, int(cw), 2)

    def close(self) -> None:
        self.bus.shutdown()


Rig = tuple[CanDriveSimulator, Client]


def boot_ups(frames: list[Frame]) -> list[int]:
    return [f.cob_id - co.HEARTBEAT for f in frames
            if co.HEARTBEAT < f.cob_id < 0x780 and f.data == b"\x00"]


def is_emcy(node: int, code: int) -> Callable[[Frame], bool]:
    return lambda f: f.cob_id == co.EMCY + node and f.data[:2] == code.to_bytes(2, "little")


def send_heartbeats(client: Client, node: int, stop: threading.Event, period: float = 0.02) -> None:
    while not stop.is_set():
        client.send(co.heartbeat(node, NmtState.OPERATIONAL))
        stop.wait(period)
