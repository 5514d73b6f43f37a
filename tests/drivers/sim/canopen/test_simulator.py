"""The drive simulator's bus side: start and stop, frames between drives, garbage,
echo filtering, counters and logs."""

from __future__ import annotations

import random
import time
from collections.abc import Callable

import can
from canopen_sim_client import Client, Rig, boot_ups, is_emcy, new_channel, wait_until

from drivers.canopen import cia402 as c4
from drivers.canopen import protocol as co
from drivers.canopen.cia402 import DriveState
from drivers.canopen.protocol import NmtState
from drivers.sim.canopen.simulator import CanDriveSimulator
from drivers.sim.canopen.spec import DriveSpec


def test_start_stop_idempotent_and_context_manager() -> None:
    channel = new_channel()
    client = Client(channel)
    try:
        with CanDriveSimulator([DriveSpec(3)], channel=channel) as sim:
            sim.start()  # no second thread, no second boot-up
            assert boot_ups(client.drain(0.05)) == [3]
            assert sim.running
        assert not sim.running
        sim.stop()
        sim.start()  # restarting powers the drives on again
        assert boot_ups(client.drain(0.05)) == [3]
        sim.stop()
    finally:
        client.close()

def test_drives_hear_each_others_heartbeats(make_rig: Callable[..., Rig]) -> None:
    sim, client = make_rig(DriveSpec(1), DriveSpec(2))
    client.write(1, c4.PRODUCER_HEARTBEAT, 0, 20, 2)
    client.write(2, c4.CONSUMER_HEARTBEAT, 1, (1 << 16) | 100, 4)
    client.write(2, c4.ABORT_CONNECTION_OPTION, 0, 1, 2)
    client.configure(2)
    client.enable(2)
    time.sleep(0.15)
    assert sim.drive_state(2) is DriveState.OPERATION_ENABLED
    sim.silence_heartbeat(1)
    client.expect(is_emcy(2, 0x8130))
    wait_until(lambda: sim.drive_state(2) is DriveState.FAULT)

# -- robustness -----------------------------------------------------------------------------


def test_garbage_does_not_crash_it(make_rig: Callable[..., Rig]) -> None:
    sim, client = make_rig()
    rng = random.Random(402)
    for _ in range(400):
        kind = rng.random()
        data = bytes(rng.randrange(256) for _ in range(rng.randrange(9)))
        if kind < 0.1:
            msg = can.Message(arbitration_id=rng.randrange(1 << 29), data=data,
                              is_extended_id=True)
        elif kind < 0.15:
            msg = can.Message(arbitration_id=0x701, is_remote_frame=True, dlc=1,
                              is_extended_id=False)
        elif kind < 0.2:
            msg = can.Message(is_error_frame=True)
        else:
            cob = rng.choice([0x000, 0x080, 0x081, 0x181, 0x201, 0x581, 0x601, 0x701,
                              0x7E5, rng.randrange(0x800)])
            msg = can.Message(arbitration_id=cob, data=data, is_extended_id=False)
        client.bus.send(msg)
    client.drain(0.2)
    wait_until(lambda: sim.counters.frames_in >= 400)
    assert sim.counters.malformed > 0
    assert sim.counters.foreign > 0
    assert client.read(1, c4.DEVICE_TYPE) == 0x00020192  # still serving
    assert sim.running
    assert len(sim.received()) >= 300


def test_echo_filter_drops_own_frames() -> None:
    """udp_multicast hands a sender its own frames back; emulate it on a virtual bus."""
    channel = new_channel()
    client = Client(channel)
    sim = CanDriveSimulator([DriveSpec(1)], channel=channel, echo_filter=True,
                            receive_own_messages=True)
    try:
        sim.start()
        assert client.read(1, c4.DEVICE_TYPE) == 0x00020192
        client.write(1, c4.PRODUCER_HEARTBEAT, 0, 20, 2)
        client.drain(0.1)
        assert sim.counters.echoes >= 3  # boot-up, replies, heartbeats
        assert all(f.cob_id in (0x601,) for _, f in sim.received())
    finally:
        sim.stop()
        client.close()


def test_counters_and_logs(make_rig: Callable[..., Rig]) -> None:
    sim, client = make_rig()
    client.read(1, c4.STATUSWORD)
    snap = sim.counters_snapshot()
    assert snap.frames_in >= 1 and snap.frames_out >= 2  # boot-up and the reply
    t, frame = sim.received()[-1]
    assert frame == co.sdo_upload(1, c4.STATUSWORD, 0)
    assert abs(t - time.monotonic()) < 5
    assert sim.sent()[0][1] == co.heartbeat(1, NmtState.BOOTUP)
