"""CANopen (CiA 301) codec: byte-exact vectors, round trips, garbage."""

from __future__ import annotations

import pytest
from hypothesis import given
from hypothesis import strategies as st

from drivers.canopen import protocol as co
from drivers.canopen.protocol import (
    Emergency,
    Frame,
    Heartbeat,
    NmtCommand,
    NmtRequest,
    NmtState,
    Pdo,
    ProtocolError,
    SdoAbort,
    SdoReply,
    SdoRequest,
    Sync,
)

H = bytes.fromhex
nodes = st.integers(1, 127)
indices = st.integers(0, 0xFFFF)
subs = st.integers(0, 0xFF)


# -- Frame ------------------------------------------------------------------------------------


def test_frame_validates_identifier_and_length() -> None:
    assert Frame(0x7FF, bytes(8)).data == bytes(8)
    assert Frame(0x123, bytearray(b"\x01")).data == b"\x01"  # normalised to bytes
    for bad in (-1, 0x800):
        with pytest.raises(ValueError, match="11-bit"):
            Frame(bad, b"")
    with pytest.raises(ValueError, match="at most 8"):
        Frame(0x100, bytes(9))
    with pytest.raises(ValueError):
        Frame(0x100, "text")  # type: ignore[arg-type]
    assert str(Frame(0x605, H("4041600000000000"))) == "605 [8] 40 41 60 00 00 00 00 00"


def test_constants() -> None:
    assert (co.NMT, co.SYNC, co.EMCY, co.SDO_TX, co.SDO_RX, co.HEARTBEAT) == (
        0x000, 0x080, 0x080, 0x580, 0x600, 0x700)
    assert co.TPDO == (0x180, 0x280, 0x380, 0x480)
    assert co.RPDO == (0x200, 0x300, 0x400, 0x500)
    assert [int(c) for c in NmtCommand] == [0x01, 0x02, 0x80, 0x81, 0x82]
    assert [int(s) for s in NmtState] == [0x00, 0x04, 0x05, 0x7F]


# -- encoders: byte-exact ---------------------------------------------------------------------


def test_nmt_vectors() -> None:
    assert co.nmt(NmtCommand.START, 5) == Frame(0x000, H("0105"))
    assert co.nmt(NmtCommand.STOP) == Frame(0x000, H("0200"))
    assert co.nmt(NmtCommand.ENTER_PRE_OPERATIONAL, 127) == Frame(0x000, H("807F"))
    assert co.nmt(NmtCommand.RESET_NODE, 1) == Frame(0x000, H("8101"))
    assert co.nmt(NmtCommand.RESET_COMMUNICATION, 0) == Frame(0x000, H("8200"))
    assert co.nmt(0x01, 3) == Frame(0x000, H("0103"))  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="NMT command"):
        co.nmt(0x03, 1)  # type: ignore[arg-type]
    with pytest.raises(ValueError):
        co.nmt(NmtCommand.START, 128)


def test_sync_and_heartbeat_vectors() -> None:
    assert co.sync() == Frame(0x080, b"")
    assert co.sync(1) == Frame(0x080, H("01"))
    assert co.sync(240) == Frame(0x080, H("F0"))
    for bad in (0, 241):
        with pytest.raises(ValueError):
            co.sync(bad)
    assert co.heartbeat(5, NmtState.OPERATIONAL) == Frame(0x705, H("05"))
    assert co.heartbeat(1, NmtState.BOOTUP) == Frame(0x701, H("00"))
    assert co.heartbeat(127, NmtState.PRE_OPERATIONAL) == Frame(0x77F, H("7F"))
    assert co.heartbeat(2, NmtState.STOPPED) == Frame(0x702, H("04"))
    for bad_node in (0, 128):
        with pytest.raises(ValueError, match="node id"):
            co.heartbeat(bad_node, NmtState.OPERATIONAL)


def test_sdo_download_vectors() -> None:
    # 4 bytes of 0x60FF:00 (target velocity) = 1000: 23 FF 60 00 E8 03 00 00
    assert co.sdo_download(5, 0x60FF, 0, 1000, 4) == Frame(0x605, H("23FF6000E8030000"))
    assert co.sdo_download(5, 0x60FF, 0, -2, 4) == Frame(0x605, H("23FF6000FEFFFFFF"))
    assert co.sdo_download(1, 0x6040, 0, 0x000F, 2) == Frame(0x601, H("2B4060000F000000"))
    assert co.sdo_download(1, 0x6060, 0, 3, 1) == Frame(0x601, H("2F60600003000000"))
    assert co.sdo_download(1, 0x6060, 0, -1, 1) == Frame(0x601, H("2F606000FF000000"))
    assert co.sdo_download(2, 0x1234, 0x56, 0xABCDEF, 3) == Frame(0x602, H("27341256EFCDAB00"))
    assert co.sdo_download(1, 0x1017, 0, 0xFFFF, 2).data[4:6] == H("FFFF")
    for value, size in ((256, 1), (-129, 1), (1 << 32, 4), (-(1 << 31) - 1, 4), (1, 5)):
        with pytest.raises(ValueError):
            co.sdo_download(1, 0x6040, 0, value, size)
    with pytest.raises(ValueError, match="index"):
        co.sdo_download(1, 0x10000, 0, 1, 1)
    with pytest.raises(ValueError, match="subindex"):
        co.sdo_download(1, 0x1000, 256, 1, 1)


def test_sdo_upload_ack_abort_vectors() -> None:
    assert co.sdo_upload(5, 0x6041, 0) == Frame(0x605, H("4041600000000000"))
    assert co.sdo_upload_reply(5, 0x6064, 0, -1, 4) == Frame(0x585, H("43646000FFFFFFFF"))
    assert co.sdo_upload_reply(5, 0x6041, 0, 0x0237, 2) == Frame(0x585, H("4B41600037020000"))
    assert co.sdo_upload_reply(5, 0x6061, 0, 3, 1) == Frame(0x585, H("4F61600003000000"))
    assert co.sdo_upload_reply(5, 0x1018, 1, 0x123456, 3) == Frame(0x585, H("4718100156341200"))
    assert co.sdo_download_ack(5, 0x6040, 0) == Frame(0x585, H("6040600000000000"))
    assert co.sdo_abort(5, 0x1234, 2, 0x06020000) == Frame(0x585, H("8034120200000206"))
    assert co.sdo_abort(5, 0x6060, 0, 0x05040000, server=False) == Frame(
        0x605, H("8060600000000405"))
    with pytest.raises(ValueError):
        co.sdo_abort(5, 0, 0, 1 << 32)


def test_emcy_and_pdo_vectors() -> None:
    assert co.emcy(5, 0x2310, 0x03) == Frame(0x085, H("1023030000000000"))
    assert co.emcy(1, 0x8130, 0x11, H("0102030405")) == Frame(0x081, H("3081110102030405"))
    assert co.emcy(1, 0x0000, 0x00) == Frame(0x081, bytes(8))
    with pytest.raises(ValueError, match="5 bytes"):
        co.emcy(1, 0, 0, b"\x00")
    with pytest.raises(ValueError):
        co.emcy(1, 0x10000, 0)
    assert co.tpdo(5, 1, H("3702")) == Frame(0x185, H("3702"))
    assert co.tpdo(5, 4, b"") == Frame(0x485, b"")
    assert co.rpdo(5, 1, H("0F00E8030000")) == Frame(0x205, H("0F00E8030000"))
    assert co.rpdo(127, 3, b"\x01") == Frame(0x47F, b"\x01")
    for bad in (0, 5):
        with pytest.raises(ValueError, match="PDO number"):
            co.tpdo(1, bad, b"")
    with pytest.raises(ValueError):
        co.rpdo(1, 1, bytes(9))


# -- parse: every message type ----------------------------------------------------------------


def test_parse_vectors() -> None:
    p = co.parse
    assert p(Frame(0x000, H("0105"))) == NmtRequest(NmtCommand.START, 5)
    assert p(Frame(0x000, H("8100"))) == NmtRequest(NmtCommand.RESET_NODE, 0)
    assert p(Frame(0x080, b"")) == Sync(None)
    assert p(Frame(0x080, H("07"))) == Sync(7)
    assert p(Frame(0x085, H("1023030102030405"))) == Emergency(5, 0x2310, 3, H("0102030405"))
    assert p(Frame(0x705, H("05"))) == Heartbeat(5, NmtState.OPERATIONAL)
    assert p(Frame(0x701, H("00"))) == Heartbeat(1, NmtState.BOOTUP)
    assert p(Frame(0x605, H("23FF6000E8030000"))) == SdoRequest(
        5, "download", 0x60FF, 0, H("E8030000"))
    assert p(Frame(0x601, H("2B4060000F000000"))) == SdoRequest(
        1, "download", 0x6040, 0, H("0F00"))
    assert p(Frame(0x601, H("2F60600003000000"))) == SdoRequest(
        1, "download", 0x6060, 0, H("03"))
    # Expedited without the size: the value is all 4 bytes.
    assert p(Frame(0x601, H("2260600003000000"))) == SdoRequest(
        1, "download", 0x6060, 0, H("03000000"))
    assert p(Frame(0x605, H("4041600000000000"))) == SdoRequest(5, "upload", 0x6041, 0, b"")
    assert p(Frame(0x585, H("4B41600037020000"))) == SdoReply(5, "upload", 0x6041, 0, H("3702"))
    assert p(Frame(0x585, H("4F61600003000000"))) == SdoReply(5, "upload", 0x6061, 0, H("03"))
    assert p(Frame(0x585, H("43646000FFFFFFFF"))) == SdoReply(
        5, "upload", 0x6064, 0, H("FFFFFFFF"))
    assert p(Frame(0x585, H("4264600001020304"))) == SdoReply(
        5, "upload", 0x6064, 0, H("01020304"))
    assert p(Frame(0x585, H("6040600000000000"))) == SdoReply(
        5, "download_ack", 0x6040, 0, b"")
    assert p(Frame(0x585, H("8034120200000206"))) == SdoAbort(5, 0x1234, 2, 0x06020000, True)
    assert p(Frame(0x605, H("8060600000000405"))) == SdoAbort(5, 0x6060, 0, 0x05040000, False)
    assert p(Frame(0x185, H("3702"))) == Pdo(5, "tx", 1, H("3702"))
    assert p(Frame(0x4FF, b"")) == Pdo(127, "tx", 4, b"")
    assert p(Frame(0x205, H("0F00E8030000"))) == Pdo(5, "rx", 1, H("0F00E8030000"))
    assert p(Frame(0x501, H("01"))) == Pdo(1, "rx", 4, H("01"))


@pytest.mark.parametrize("cob_id", [0x001, 0x07F, 0x100, 0x17F, 0x180, 0x200, 0x580, 0x600,
                                    0x680, 0x6FF, 0x700, 0x780, 0x7E4, 0x7E5, 0x7FF])
def test_parse_outside_the_connection_set_is_none(cob_id: int) -> None:
    assert co.parse(Frame(cob_id, bytes(8))) is None


@pytest.mark.parametrize(("frame", "match"), [
    (Frame(0x000, H("01")), "2 data bytes"),
    (Frame(0x000, H("0305")), "unknown NMT command"),
    (Frame(0x000, H("0180")), "node 128"),
    (Frame(0x080, H("0102")), "1 data bytes"),
    (Frame(0x080, H("00")), "SYNC counter"),
    (Frame(0x080, H("F1")), "SYNC counter"),
    (Frame(0x085, bytes(7)), "8 data bytes"),
    (Frame(0x705, b""), "1 data bytes"),
    (Frame(0x705, H("01")), "unknown NMT state"),
    (Frame(0x705, H("85")), "unknown NMT state"),  # node-guarding toggle bit
    (Frame(0x605, bytes(7)), "8 data bytes"),
    (Frame(0x585, bytes(4)), "8 data bytes"),
    (Frame(0x605, H("2140600008000000")), "segmented"),  # download, size in data
    (Frame(0x605, H("0040600000000000")), "segmented"),  # download segment
    (Frame(0x605, H("6040600000000000")), "segmented"),  # upload segment request
    (Frame(0x605, H("C040600000000000")), "block"),
    (Frame(0x605, H("E040600000000000")), "reserved"),
    (Frame(0x605, H("4140600000000000")), "reserved"),
    (Frame(0x605, H("3340600000000000")), "reserved"),
    (Frame(0x585, H("4141600004000000")), "segmented"),  # upload reply, size in data
    (Frame(0x585, H("0041600000000000")), "segmented"),
    (Frame(0x585, H("2041600000000000")), "segmented"),
    (Frame(0x585, H("A041600000000000")), "block"),
    (Frame(0x585, H("E041600000000000")), "reserved"),
    (Frame(0x585, H("6140600000000000")), "reserved"),
    (Frame(0x585, H("5341600000000000")), "reserved"),
])
def test_parse_malformed(frame: Frame, match: str) -> None:
    with pytest.raises(ProtocolError, match=match):
        co.parse(frame)


# -- round trips ------------------------------------------------------------------------------


@given(st.sampled_from(NmtCommand), st.integers(0, 127))
def test_nmt_round_trip(command: NmtCommand, node: int) -> None:
    assert co.parse(co.nmt(command, node)) == NmtRequest(command, node)


@given(st.none() | st.integers(1, 240))
def test_sync_round_trip(counter: int | None) -> None:
    assert co.parse(co.sync(counter)) == Sync(counter)


@given(nodes, st.sampled_from(NmtState))
def test_heartbeat_round_trip(node: int, state: NmtState) -> None:
    assert co.parse(co.heartbeat(node, state)) == Heartbeat(node, state)


def _sized_values() -> st.SearchStrategy[tuple[int, int, bool]]:
    """(value, size, signed) pairs covering both signednesses at every size."""
    def for_size(size: int) -> st.SearchStrategy[tuple[int, int, bool]]:
        bits = 8 * size
        return st.one_of(
            st.tuples(st.integers(-(1 << (bits - 1)), (1 << (bits - 1)) - 1), st.just(size),
                      st.just(True)),
            st.tuples(st.integers(0, (1 << bits) - 1), st.just(size), st.just(False)))
    return st.sampled_from([1, 2, 3, 4]).flatmap(for_size)


@given(nodes, indices, subs, _sized_values())
def test_sdo_download_round_trip(node: int, index: int, sub: int,
                                 vs: tuple[int, int, bool]) -> None:
    value, size, signed = vs
    msg = co.parse(co.sdo_download(node, index, sub, value, size))
    assert isinstance(msg, SdoRequest)
    assert (msg.node, msg.kind, msg.index, msg.subindex, len(msg.data)) == (
        node, "download", index, sub, size)
    assert co.int_from(msg.data, signed) == value


@given(nodes, indices, subs, _sized_values())
def test_sdo_upload_reply_round_trip(node: int, index: int, sub: int,
                                     vs: tuple[int, int, bool]) -> None:
    value, size, signed = vs
    msg = co.parse(co.sdo_upload_reply(node, index, sub, value, size))
    assert isinstance(msg, SdoReply)
    assert (msg.node, msg.kind, msg.index, msg.subindex) == (node, "upload", index, sub)
    assert co.int_from(msg.data, signed) == value


@given(nodes, indices, subs)
def test_sdo_upload_and_ack_round_trip(node: int, index: int, sub: int) -> None:
    assert co.parse(co.sdo_upload(node, index, sub)) == SdoRequest(node, "upload", index, sub,
                                                                   b"")
    assert co.parse(co.sdo_download_ack(node, index, sub)) == SdoReply(
        node, "download_ack", index, sub, b"")


@given(nodes, indices, subs, st.integers(0, 0xFFFFFFFF), st.booleans())
def test_sdo_abort_round_trip(node: int, index: int, sub: int, code: int, server: bool) -> None:
    assert co.parse(co.sdo_abort(node, index, sub, code, server=server)) == SdoAbort(
        node, index, sub, code, server)


@given(nodes, st.integers(0, 0xFFFF), st.integers(0, 0xFF), st.binary(min_size=5, max_size=5))
def test_emcy_round_trip(node: int, code: int, register: int, vendor: bytes) -> None:
    assert co.parse(co.emcy(node, code, register, vendor)) == Emergency(node, code, register,
                                                                        vendor)


@given(nodes, st.integers(1, 4), st.binary(max_size=8), st.booleans())
def test_pdo_round_trip(node: int, n: int, data: bytes, tx: bool) -> None:
    frame = co.tpdo(node, n, data) if tx else co.rpdo(node, n, data)
    assert co.parse(frame) == Pdo(node, "tx" if tx else "rx", n, data)


@given(st.integers(-(1 << 31), (1 << 31) - 1))
def test_int_from_negative_int32(value: int) -> None:
    raw = co.sdo_download(1, 0x60FF, 0, value, 4).data[4:]
    assert co.int_from(raw, True) == value
    assert co.int_from(raw, False) == value & 0xFFFFFFFF
    assert co.int_from(b"", False) == 0


# -- garbage ----------------------------------------------------------------------------------


@given(st.integers(0, 0x7FF), st.binary(max_size=8))
def test_garbage_never_raises_anything_but_protocol_error(cob_id: int, data: bytes) -> None:
    try:
        msg = co.parse(Frame(cob_id, data))
    except ProtocolError as exc:
        assert str(exc)  # says what is wrong
        return
    assert msg is None or type(msg).__name__ in {
        "NmtRequest", "Sync", "Emergency", "Heartbeat", "SdoRequest", "SdoReply", "SdoAbort",
        "Pdo"}


@given(st.sampled_from([0x600, 0x580]), nodes, st.binary(min_size=8, max_size=8))
def test_sdo_garbage(base: int, node: int, data: bytes) -> None:
    try:
        msg = co.parse(Frame(base + node, data))
    except ProtocolError:
        return
    assert isinstance(msg, SdoRequest | SdoReply | SdoAbort)
    assert msg.node == node
    if not isinstance(msg, SdoAbort):
        assert len(msg.data) <= 4


# -- abort codes ------------------------------------------------------------------------------


def test_abort_codes() -> None:
    for code in (0x05040000, 0x06010000, 0x06010001, 0x06010002, 0x06020000, 0x06040041,
                 0x06040042, 0x06070010, 0x06090011, 0x06090030, 0x06090031, 0x06090032,
                 0x08000000, 0x08000020, 0x08000021, 0x08000022):
        assert code in co.ABORT_CODES
    assert co.abort_message(0x06020000) == (
        "0x06020000: object does not exist in the object dictionary")
    assert "timed out" in co.abort_message(0x05040000)
    assert "read-only" in co.abort_message(0x06010002)
    assert co.abort_message(0x12345678) == "0x12345678: unknown abort code"
