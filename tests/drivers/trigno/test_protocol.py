"""Trigno SDK client, the sans-I/O command codec: packet framing, message decoding, banner
and reply classification, routing of replies past unsolicited messages."""

from __future__ import annotations

import pytest
from hypothesis import given
from hypothesis import strategies as st

from drivers.trigno.protocol import (
    BANNER_PREFIX,
    MessageDecoder,
    PacketDecoder,
    ReplyRouter,
    encode_command,
    encode_reply,
    is_rejection,
    is_unsolicited,
    parse_banner,
)

BANNER = b"Delsys Trigno System Digital Protocol Version 3.6.0\r\n\r\n"


# -- command framing --------------------------------------------------------------------------


def test_command_packets_are_byte_exact() -> None:
    assert encode_command("START") == b"START\r\n\r\n"
    assert encode_command("SENSOR 1 PAIRED?") == b"SENSOR 1 PAIRED?\r\n\r\n"
    assert encode_command("TRIGGER START OFF", "TRIGGER STOP OFF", "UPSAMPLE OFF") == \
        b"TRIGGER START OFF\r\nTRIGGER STOP OFF\r\nUPSAMPLE OFF\r\n\r\n"
    assert encode_reply("OK") == b"OK\r\n\r\n"
    assert encode_reply("\xb0/s") == b"\xb0/s\r\n\r\n"
    for bad in ("", "A\r\nB", "A\nB", "UNITS \xb0"):
        with pytest.raises(ValueError):
            encode_command(bad)


def test_banner_and_replies_split_anywhere() -> None:
    stream = BANNER + b"YES\r\n\r\n" + b"\xb0/s\r\n\r\n" + b"Firmware: 1.2\n\r\n\r\n" \
        + b"BID: 77\r\n\n\r\n" + b"\r\n\r\n" + b"OK\r\n\r\n"
    want = [f"{BANNER_PREFIX} 3.6.0", "YES", "°/s", "Firmware: 1.2", "BID: 77", "OK"]
    assert MessageDecoder().feed(stream) == want
    dec = MessageDecoder()
    got = [m for i in range(len(stream)) for m in dec.feed(stream[i:i + 1])]
    assert got == want


def test_message_decoder_refuses_endless_garbage() -> None:
    dec = MessageDecoder(max_bytes=100)
    with pytest.raises(ValueError, match="no message end"):
        dec.feed(b"x" * 101)


@given(st.binary(max_size=300))
def test_decoders_never_crash_on_garbage(data: bytes) -> None:
    MessageDecoder().feed(data)
    PacketDecoder().feed(data)


def test_server_side_packets() -> None:
    dec = PacketDecoder()
    assert dec.feed(b"START\r\n") == []
    assert dec.feed(b"\r\n") == [["START"]]
    assert dec.feed(b"\r\n\r\nA\r\nB\r\n\r\nC\n\n") == [["A", "B"], ["C"]]


def test_banner_and_reply_classification() -> None:
    assert parse_banner(f"{BANNER_PREFIX} 3.6.0") == "3.6.0"
    assert parse_banner("Hello") is None
    assert is_rejection("INVALID COMMAND") and is_rejection("CANNOT COMPLETE")
    assert not is_rejection("OK")
    assert is_unsolicited("SENSOR 3 PAIRING COMPLETE")
    assert not is_unsolicited("CANNOT COMPLETE") and not is_unsolicited("YES")


def test_router_skips_unsolicited_messages() -> None:
    r = ReplyRouter()
    assert r.receive("banner") is None  # nothing outstanding
    a, b = r.expect("SENSOR 3 PAIR"), r.expect("SENSOR 1 PAIRED?")
    assert r.receive("SENSOR 3 PAIRING INITIATED") == a
    assert r.receive("SENSOR 3 PAIRING COMPLETE") is None  # not the PAIRED? reply
    assert r.outstanding == ("SENSOR 1 PAIRED?",)
    assert r.receive("CANNOT COMPLETE") == b  # a refusal is a reply
    assert r.receive("YES") is None
