"""The simulated drive's object dictionary over SDO: values, access rules and aborts."""

from __future__ import annotations

from collections.abc import Callable

import pytest
from canopen_sim_client import Rig

from drivers.canopen import cia402 as c4
from drivers.canopen import protocol as co
from drivers.canopen.cia402 import DriveState
from drivers.canopen.protocol import Frame, NmtCommand
from drivers.sim.canopen.spec import LOSS_OBJECT_ACCESS, DriveSpec, Quirks

# -- SDO --------------------------------------------------------------------------------------


def test_sdo_read_write(make_rig: Callable[..., Rig]) -> None:
    sim, client = make_rig(DriveSpec(4, position=-1234, min_position=-5000, max_position=6000))
    assert client.read(4, c4.DEVICE_TYPE) == 0x00020192
    assert client.read(4, c4.ERROR_REGISTER) == 0
    assert client.read(4, 0x1018, 0) == 4
    assert client.read(4, c4.POSITION_ACTUAL, signed=True) == -1234
    assert client.read(4, c4.SOFTWARE_POSITION_LIMIT, 1, signed=True) == -5000
    assert client.read(4, c4.SOFTWARE_POSITION_LIMIT, 2, signed=True) == 6000
    client.write(4, c4.TARGET_VELOCITY, 0, -300, 4)
    assert client.read(4, c4.TARGET_VELOCITY, signed=True) == -300
    client.write(4, c4.PROFILE_DECELERATION, 0, 7777, 4)
    assert sim.od_value(4, c4.PROFILE_DECELERATION, 0) == 7777
    client.write(4, c4.MODES_OF_OPERATION, 0, 3, 1)
    assert client.read(4, c4.MODES_DISPLAY) == 3
    # Expedited without the size indicated is accepted (the low bytes count).
    reply = client.sdo(Frame(0x604, bytes.fromhex("2217100064000000")))
    assert isinstance(reply, co.SdoReply)
    assert client.read(4, c4.PRODUCER_HEARTBEAT) == 100
    with pytest.raises(KeyError):
        sim.od_value(4, 0x2000, 0)
    assert sim.counters.sdo_requests >= 12


@pytest.mark.parametrize(("request_frame", "code"), [
    (co.sdo_upload(1, 0x2000, 0), 0x06020000),  # no such object
    (co.sdo_upload(1, c4.CONTROLWORD, 5), 0x06090011),  # no such subindex
    (co.sdo_download(1, c4.STATUSWORD, 0, 0, 2), 0x06010002),  # read-only
    (co.sdo_download(1, c4.DEVICE_TYPE, 0, 0, 4), 0x06010002),
    (co.sdo_download(1, c4.CONTROLWORD, 0, 6, 4), 0x06070010),  # 4 bytes to a u16
    (co.sdo_download(1, c4.TARGET_VELOCITY, 0, 6, 2), 0x06070010),
    (co.sdo_download(1, c4.MODES_OF_OPERATION, 0, 1, 1), 0x06090030),  # profile position
    (co.sdo_download(1, c4.MODES_OF_OPERATION, 0, -1, 1), 0x06090030),
    (co.sdo_download(1, c4.PROFILE_ACCELERATION, 0, 0, 4), 0x06090032),
    (co.sdo_download(1, 0x607F, 0, 10**9, 4), 0x06090031),  # above the drive's cap
    (co.sdo_download(1, c4.SOFTWARE_POSITION_LIMIT, 1, 2 * 10**6, 4), 0x06090036),
    (co.sdo_download(1, c4.CONSUMER_HEARTBEAT, 1, 0x01050064, 4), 0x06090030),  # reserved
    (co.sdo_upload(1, 0x1003, 1), 0x08000024),  # empty error history
    (co.sdo_download(1, 0x1003, 0, 2, 1), 0x06090030),
    # Mapping changes while the PDO is valid (TPDO1 and RPDO1 are at boot).
    (co.sdo_download(1, c4.TPDO_MAP, 0, 0, 1), 0x08000022),
    (co.sdo_download(1, c4.RPDO_MAP, 1, 0x60FF0020, 4), 0x08000022),
    # A valid PDO's identifier cannot change; 29-bit identifiers are refused.
    (co.sdo_download(1, c4.TPDO_COMM, 1, 0x190, 4), 0x06090030),
    (co.sdo_download(1, c4.TPDO_COMM + 1, 1, 0xA0000281, 4), 0x06090030),
    (co.sdo_download(1, c4.TPDO_COMM, 2, 250, 1), 0x06090030),  # reserved type
    (Frame(0x601, bytes.fromhex("2140600002000000")), 0x05040001),  # segmented download
    (Frame(0x601, bytes.fromhex("E040600000000000")), 0x05040001),  # reserved specifier
])
def test_sdo_aborts(make_rig: Callable[..., Rig], request_frame: Frame, code: int) -> None:
    sim, client = make_rig()
    assert client.abort_code(request_frame) == code
    assert sim.counters.sdo_aborts == 1


def test_pdo_mapping_aborts(make_rig: Callable[..., Rig]) -> None:
    _, client = make_rig()
    tpdo2, tmap2 = c4.TPDO_COMM + 1, c4.TPDO_MAP + 1  # disabled at boot, 2 entries mapped
    # Entries can only change while the count is 0.
    assert client.abort_code(co.sdo_download(1, tmap2, 1, 0x60640020, 4)) == 0x06010000
    client.write(1, tmap2, 0, 0, 1)
    for entry, code in ((0x10000020, 0x06040041),  # device type: not mappable
                        (0x60640010, 0x06040041),  # wrong bit length
                        (0x20000008, 0x06040041)):  # no such object
        assert client.abort_code(co.sdo_download(1, tmap2, 1, entry, 4)) == code
    for sub in (1, 2, 3):
        client.write(1, tmap2, sub, 0x60640020, 4)
    assert client.abort_code(co.sdo_download(1, tmap2, 0, 3, 1)) == 0x06040042  # 96 bits
    assert client.abort_code(co.sdo_download(1, tmap2, 0, 9, 1)) == 0x06090031
    client.write(1, tmap2, 0, 2, 1)
    client.write(1, tpdo2, 1, 0x282, 4)  # (re)enable on another identifier
    assert client.read(1, tpdo2, 1) == 0x282
    # A read-only object cannot be mapped into an RPDO.
    rmap2 = c4.RPDO_MAP + 1
    client.write(1, rmap2, 0, 0, 1)
    assert client.abort_code(co.sdo_download(1, rmap2, 1, 0x60410010, 4)) == 0x06040041
    # Consumer heartbeat: one entry per producer.
    client.write(1, c4.CONSUMER_HEARTBEAT, 1, (0x7F << 16) | 500, 4)
    assert client.abort_code(co.sdo_download(1, c4.CONSUMER_HEARTBEAT, 2,
                                             (0x7F << 16) | 300, 4)) == 0x06040043

def test_boot_defaults_are_not_the_controller_layout(make_rig: Callable[..., Rig]) -> None:
    sim, client = make_rig()
    assert client.read(1, c4.TPDO_MAP, 0) == 1
    assert client.read(1, c4.TPDO_MAP, 1) == 0x60410010
    client.send(co.nmt(NmtCommand.START, 1))
    # TPDO1 is event-driven at boot: sent once on entering OPERATIONAL, statusword only.
    frame = client.expect(lambda f: f.cob_id == 0x181)
    assert len(frame.data) == 2
    assert c4.decode_state(co.int_from(frame.data, False)) is DriveState.SWITCH_ON_DISABLED
    client.drain(0.02)
    client.send(co.sync())
    assert [f for f in client.drain(0.1) if 0x180 < f.cob_id < 0x500] == []
    assert sim.counters.syncs == 1

# -- the loss-of-controller objects -----------------------------------------------------------


def test_loss_objects_defaults_and_resets(make_rig: Callable[..., Rig]) -> None:
    _, client = make_rig(quirks=Quirks(abort_connection_default=1))
    assert client.read(1, c4.ERROR_BEHAVIOUR, 0) == 1
    assert client.read(1, c4.ERROR_BEHAVIOUR, 1) == 0
    assert client.read(1, c4.ABORT_CONNECTION_OPTION, 0, signed=True) == 1
    client.write(1, c4.ERROR_BEHAVIOUR, 1, 2, 1)
    client.write(1, c4.ABORT_CONNECTION_OPTION, 0, 3, 2)
    # Reset communication restores the communication area (0x1029), not 0x6007.
    client.send(co.nmt(NmtCommand.RESET_COMMUNICATION, 1))
    client.expect(lambda f: f.cob_id == 0x701)
    assert client.read(1, c4.ERROR_BEHAVIOUR, 1) == 0
    assert client.read(1, c4.ABORT_CONNECTION_OPTION, 0, signed=True) == 3
    client.send(co.nmt(NmtCommand.RESET_NODE, 1))
    client.expect(lambda f: f.cob_id == 0x701)
    assert client.read(1, c4.ABORT_CONNECTION_OPTION, 0, signed=True) == 1
    # Values CiA does not define are refused.
    assert client.abort_code(co.sdo_download(1, c4.ERROR_BEHAVIOUR, 1, 3, 1)) == 0x06090030
    assert client.abort_code(co.sdo_download(1, c4.ABORT_CONNECTION_OPTION, 0, 4, 2)) \
        == 0x06090030
    assert client.abort_code(co.sdo_download(1, c4.ERROR_BEHAVIOUR, 0, 2, 1)) == 0x06010002
    client.write(1, c4.ERROR_BEHAVIOUR, 1, 0x80, 1)  # manufacturer-specific: accepted


@pytest.mark.parametrize("access", LOSS_OBJECT_ACCESS)
@pytest.mark.parametrize(("index", "sub", "field"), [
    (c4.ERROR_BEHAVIOUR, 1, "error_behaviour_access"),
    (c4.ABORT_CONNECTION_OPTION, 0, "abort_connection_access")])
def test_loss_object_access_quirks(make_rig: Callable[..., Rig], access: str, index: int,
                                   sub: int, field: str) -> None:
    _, client = make_rig(quirks=Quirks(**{field: access}))  # type: ignore[arg-type]
    write = co.sdo_download(1, index, sub, 2, 1 if index == c4.ERROR_BEHAVIOUR else 2)
    expected = {"missing": 0x06020000, "no_subindex": 0x06090011}.get(access)
    if expected is not None:
        assert client.abort_code(co.sdo_upload(1, index, sub)) == expected
        assert client.abort_code(write) == expected
        return
    before = client.read(1, index, sub)
    if access == "read_only":
        assert client.abort_code(write) == 0x06010002
    else:
        assert isinstance(client.sdo(write), co.SdoReply)
    assert client.read(1, index, sub) == (2 if access == "rw" else before)


def test_a_drive_may_support_only_some_abort_connection_codes(
        make_rig: Callable[..., Rig]) -> None:
    _, client = make_rig(quirks=Quirks(abort_connection_values=(0, 1)))
    client.write(1, c4.ABORT_CONNECTION_OPTION, 0, 1, 2)
    assert client.abort_code(co.sdo_download(1, c4.ABORT_CONNECTION_OPTION, 0, 3, 2)) \
        == 0x06090030
