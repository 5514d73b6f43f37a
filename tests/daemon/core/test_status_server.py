"""The status socket: protocol, robustness, socket-file handling, client and rendering."""

from __future__ import annotations

import asyncio
import json
import math
import os
import socket
import stat
from collections.abc import AsyncIterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from daemon.app.status_client import StatusUnavailable, query
from daemon.core.status_server import (
    MAX_LINE,
    StatusServer,
    StatusServerError,
    resolve_socket_path,
)

STATUS: dict[str, Any] = {
    "mode": "deploy",
    "uptime_s": 3725.0,
    "joints": {
        "elbow": {"position": 3.1, "command": 0.5, "limit": [2.737, 3.942]},
        "hand": {"position": 3.5, "command": -0.25, "limit": [2.958, 4.295]},
    },
    "emg": {"biceps": 0.21, "triceps": 0.04, "diff": 0.17, "age_ms": 12.0},
    "ticks": {"count": 1234, "lateness_ms": {"p50": 0.8, "p99": 1.5, "max": 2.0},
              "overruns": 1, "skipped": 0},
    "faults": [{"source": "arm", "kind": "overload", "message": "servo 3", "latched": True}],
    "recording": {"directory": "/var/lib/bento-lfd/rec-1", "rows": 10},
}


class Daemon:
    """A stand-in for the daemon's side: status and two command handlers."""

    def __init__(self) -> None:
        self.mode = "record"
        self.cleared = 0
        self.requests: list[dict[str, Any]] = []

    def get_status(self) -> dict[str, Any]:
        return {**STATUS, "mode": self.mode}

    async def set_mode(self, request: dict[str, Any]) -> dict[str, Any]:
        self.requests.append(request)
        if request.get("mode") not in ("record", "learn", "deploy"):
            return {"ok": False, "error": f"bad mode {request.get('mode')!r}"}
        self.mode = request["mode"]
        return {"mode": self.mode}

    async def clear_faults(self, request: dict[str, Any]) -> dict[str, Any]:
        self.cleared += 1
        return {"cleared": 1}

    async def explode(self, request: dict[str, Any]) -> dict[str, Any]:
        raise RuntimeError("boom")

    async def hang(self, request: dict[str, Any]) -> dict[str, Any]:
        await asyncio.sleep(3600)
        return {}

    async def not_a_dict(self, request: dict[str, Any]) -> dict[str, Any]:
        return [1, 2]  # type: ignore[return-value]


@pytest.fixture
def sock_path(tmp_path: Path) -> Path:
    return tmp_path / "status.sock"


@pytest.fixture
def daemon() -> Daemon:
    return Daemon()


@pytest.fixture
async def server(sock_path: Path, daemon: Daemon) -> AsyncIterator[StatusServer]:
    srv = StatusServer(sock_path, daemon.get_status, {
        "mode": daemon.set_mode, "clear_faults": daemon.clear_faults,
        "explode": daemon.explode, "hang": daemon.hang, "not_a_dict": daemon.not_a_dict,
    }, handler_timeout_s=0.2)
    async with srv:
        yield srv


async def _conversation(path: Path, lines: list[bytes]) -> list[dict[str, Any]]:
    """Send raw lines on one connection; return the replies read until EOF."""
    reader, writer = await asyncio.open_unix_connection(path)
    writer.write(b"".join(lines))
    await writer.drain()
    writer.write_eof()
    replies = []
    async with asyncio.timeout(5):
        while line := await reader.readline():
            replies.append(json.loads(line))
    writer.close()
    await writer.wait_closed()
    return replies


async def test_status_round_trip(server: StatusServer, sock_path: Path) -> None:
    reply = await query(sock_path, {"cmd": "status"})
    assert reply["ok"] is True
    assert reply["mode"] == "record"
    assert reply["joints"] == STATUS["joints"]
    assert reply["ticks"]["lateness_ms"]["p99"] == 1.5


async def test_mode_and_clear_faults_reach_handlers(server: StatusServer, sock_path: Path,
                                                    daemon: Daemon) -> None:
    reply = await query(sock_path, {"cmd": "mode", "mode": "deploy"})
    assert reply == {"ok": True, "mode": "deploy"}
    assert daemon.requests == [{"cmd": "mode", "mode": "deploy"}]
    assert (await query(sock_path, {"cmd": "status"}))["mode"] == "deploy"
    # The handler's own "ok": false is kept.
    bad = await query(sock_path, {"cmd": "mode", "mode": "fly"})
    assert bad["ok"] is False and "fly" in bad["error"]
    assert await query(sock_path, {"cmd": "clear_faults"}) == {"ok": True, "cleared": 1}
    assert daemon.cleared == 1


async def test_malformed_input_keeps_the_connection(server: StatusServer,
                                                    sock_path: Path) -> None:
    replies = await _conversation(sock_path, [
        b"not json\n",
        b"\n",                        # blank lines are ignored, not answered
        b"[1, 2]\n",
        b'{"nocmd": 1}\n',
        b'{"cmd": 5}\n',
        b'{"cmd": "launch"}\n',
        b"\xff\xfe\n",
        b'{"cmd": "status"}\n',      # still usable after all of that
    ])
    assert len(replies) == 7
    assert all(r["ok"] is False and r["error"] for r in replies[:6])
    assert "malformed JSON" in replies[0]["error"]
    assert "unknown cmd 'launch'" in replies[4]["error"]
    assert "clear_faults" in replies[4]["error"]  # lists what is known
    assert replies[6]["ok"] is True and replies[6]["mode"] == "record"


async def test_replies_in_order_on_one_connection(server: StatusServer,
                                                  sock_path: Path) -> None:
    replies = await _conversation(sock_path, [
        b'{"cmd": "mode", "mode": "learn"}\n', b'{"cmd": "status"}\n',
        b'{"cmd": "clear_faults"}\n',
    ])
    assert [r.get("mode") for r in replies] == ["learn", "learn", None]
    assert replies[2] == {"ok": True, "cleared": 1}


async def test_oversize_line_is_refused_and_closed(server: StatusServer,
                                                   sock_path: Path) -> None:
    big = b'{"cmd": "status", "pad": "' + b"x" * (MAX_LINE + 10) + b'"}\n'
    replies = await _conversation(sock_path, [big, b'{"cmd": "status"}\n'])
    assert len(replies) == 1  # the connection is closed after the error
    assert replies[0]["ok"] is False and "longer than" in replies[0]["error"]
    # The server itself carries on.
    assert (await query(sock_path, {"cmd": "status"}))["ok"] is True


async def test_line_at_the_limit_is_accepted(server: StatusServer, sock_path: Path) -> None:
    head, tail = b'{"cmd": "status", "pad": "', b'"}'
    line = head + b"x" * (MAX_LINE - len(head) - len(tail)) + tail
    assert len(line) == MAX_LINE
    replies = await _conversation(sock_path, [line + b"\n"])
    assert replies[0]["ok"] is True


async def test_unterminated_oversize_stream(server: StatusServer, sock_path: Path) -> None:
    reader, writer = await asyncio.open_unix_connection(sock_path)
    writer.write(b"y" * (3 * MAX_LINE))  # never a newline
    await writer.drain()
    async with asyncio.timeout(5):
        reply = json.loads(await reader.readline())
        assert reply["ok"] is False
        assert await reader.read() == b""  # closed by the server
    writer.close()


async def test_many_concurrent_clients(server: StatusServer, sock_path: Path) -> None:
    # An idle client that connects and never speaks must not hold anyone up.
    _, idle = await asyncio.open_unix_connection(sock_path)
    replies = await asyncio.gather(*(query(sock_path, {"cmd": "status"}) for _ in range(40)))
    assert all(r["ok"] and r["mode"] == "record" for r in replies)
    idle.close()


async def test_client_limit(sock_path: Path, daemon: Daemon) -> None:
    async with StatusServer(sock_path, daemon.get_status, {}, max_clients=2):
        held = [await asyncio.open_unix_connection(sock_path) for _ in range(2)]
        await asyncio.sleep(0.05)  # let the server register them
        refused = await query(sock_path, {"cmd": "status"})
        assert refused["ok"] is False and "too many clients" in refused["error"]
        for _, w in held:
            w.close()
        await asyncio.sleep(0.05)
        assert (await query(sock_path, {"cmd": "status"}))["ok"] is True


async def test_slow_handler_does_not_block_others(server: StatusServer,
                                                  sock_path: Path) -> None:
    slow = asyncio.create_task(query(sock_path, {"cmd": "hang"}, timeout=5))
    await asyncio.sleep(0.01)
    assert (await query(sock_path, {"cmd": "status"}))["ok"] is True
    reply = await slow  # the handler timeout (0.2 s here) answers it
    assert reply["ok"] is False and "timed out" in reply["error"]


async def test_client_that_stops_reading_is_dropped(sock_path: Path) -> None:
    big = {"mode": "deploy", "blob": "z" * 1_000_000}
    async with StatusServer(sock_path, lambda: big, {}, write_timeout_s=0.2) as srv:
        _reader, writer = await asyncio.open_unix_connection(sock_path)
        writer.write(b'{"cmd": "status"}\n' * 50)  # ~50 MB of replies, never read
        await writer.drain()
        await asyncio.sleep(0.05)
        assert (await query(sock_path, {"cmd": "status"}))["ok"] is True  # others unaffected
        async with asyncio.timeout(5):
            while srv._clients:  # the stalled client is aborted after write_timeout_s
                await asyncio.sleep(0.02)
        writer.close()


def test_works_on_uvloop(sock_path: Path) -> None:
    uvloop = pytest.importorskip("uvloop")

    async def scenario() -> None:
        async with StatusServer(sock_path, lambda: {"mode": "deploy"}, {}):
            replies = await asyncio.gather(*(query(sock_path, {"cmd": "status"})
                                             for _ in range(10)))
            assert all(r == {"ok": True, "mode": "deploy"} for r in replies)
            _, idle = await asyncio.open_unix_connection(sock_path)
        assert not sock_path.exists()
        idle.close()

    uvloop.run(scenario())


async def test_socket_mode_is_0660(server: StatusServer, sock_path: Path) -> None:
    st = os.stat(sock_path)
    assert stat.S_ISSOCK(st.st_mode)
    assert stat.S_IMODE(st.st_mode) == 0o660


async def test_socket_mode_ignores_a_permissive_umask(sock_path: Path, daemon: Daemon) -> None:
    old = os.umask(0)
    try:
        async with StatusServer(sock_path, daemon.get_status, {}):
            assert stat.S_IMODE(os.stat(sock_path).st_mode) == 0o660
    finally:
        os.umask(old)


async def test_close_removes_socket_and_disconnects_clients(sock_path: Path,
                                                            daemon: Daemon) -> None:
    srv = StatusServer(sock_path, daemon.get_status, {})
    await srv.start()
    assert srv.serving
    reader, writer = await asyncio.open_unix_connection(sock_path)
    await srv.close()
    assert not sock_path.exists()
    assert not srv.serving
    async with asyncio.timeout(2):
        assert await reader.read() == b""
    writer.close()
    with pytest.raises(StatusUnavailable):
        await query(sock_path, {"cmd": "status"})


async def test_close_while_a_handler_runs(sock_path: Path, daemon: Daemon) -> None:
    srv = StatusServer(sock_path, daemon.get_status, {"hang": daemon.hang},
                       handler_timeout_s=60)
    await srv.start()
    pending = asyncio.create_task(query(sock_path, {"cmd": "hang"}, timeout=5))
    await asyncio.sleep(0.05)
    async with asyncio.timeout(2):
        await srv.close()
        with pytest.raises(StatusUnavailable, match="without a reply"):
            await pending


async def test_stale_socket_file_is_replaced(sock_path: Path, daemon: Daemon) -> None:
    # A socket file left behind by a daemon that died: bound, never listening now.
    dead = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    dead.bind(str(sock_path))
    dead.close()
    assert sock_path.exists()
    async with StatusServer(sock_path, daemon.get_status, {}):
        assert (await query(sock_path, {"cmd": "status"}))["ok"] is True


async def test_second_server_on_a_live_socket_is_refused(server: StatusServer,
                                                         sock_path: Path,
                                                         daemon: Daemon) -> None:
    second = StatusServer(sock_path, daemon.get_status, {})
    with pytest.raises(StatusServerError, match="another bento-lfd daemon"):
        await second.start()
    # The first one is untouched.
    assert (await query(sock_path, {"cmd": "status"}))["ok"] is True
    await second.close()  # harmless on a server that never started
    assert sock_path.exists()


async def test_live_listener_of_another_process_is_not_replaced(sock_path: Path,
                                                                daemon: Daemon) -> None:
    # Something that does not take our lock but answers on the path (e.g. an older daemon).
    other = await asyncio.start_unix_server(lambda r, w: w.close(), path=str(sock_path))
    try:
        with pytest.raises(StatusServerError, match="another daemon is answering"):
            await StatusServer(sock_path, daemon.get_status, {}).start()
        assert sock_path.exists()
    finally:
        other.close()
        await other.wait_closed()


async def test_a_regular_file_is_never_replaced(sock_path: Path, daemon: Daemon) -> None:
    sock_path.write_text("precious")
    with pytest.raises(StatusServerError, match="not a socket"):
        await StatusServer(sock_path, daemon.get_status, {}).start()
    assert sock_path.read_text() == "precious"


async def test_restart_after_close(sock_path: Path, daemon: Daemon) -> None:
    for _ in range(2):
        async with StatusServer(sock_path, daemon.get_status, {}):
            assert (await query(sock_path, {"cmd": "status"}))["ok"] is True


async def test_path_too_long(tmp_path: Path, daemon: Daemon) -> None:
    long = tmp_path / ("x" * 120) / "status.sock"
    with pytest.raises(StatusServerError, match="longer than"):
        await StatusServer(long, daemon.get_status, {}).start()


async def test_query_missing_socket(sock_path: Path) -> None:
    with pytest.raises(StatusUnavailable) as info:
        await query(sock_path, {"cmd": "status"})
    message = str(info.value)
    assert str(sock_path) in message and "does not exist" in message


async def test_query_stale_socket(sock_path: Path) -> None:
    dead = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    dead.bind(str(sock_path))
    dead.close()
    with pytest.raises(StatusUnavailable, match="nothing is listening") as info:
        await query(sock_path, {"cmd": "status"})
    assert str(sock_path) in str(info.value)


async def test_query_silent_daemon_times_out(sock_path: Path) -> None:
    writers: list[asyncio.StreamWriter] = []

    async def mute(reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        writers.append(writer)
        await reader.read()

    srv = await asyncio.start_unix_server(mute, path=str(sock_path))
    try:
        with pytest.raises(StatusUnavailable, match="no reply within") as info:
            await query(sock_path, {"cmd": "status"}, timeout=0.1)
        assert str(sock_path) in str(info.value)
    finally:
        srv.close()
        for w in writers:
            w.close()
        await srv.wait_closed()


async def test_handler_raising_keeps_server_running(server: StatusServer,
                                                    sock_path: Path) -> None:
    reply = await query(sock_path, {"cmd": "explode"})
    assert reply["ok"] is False
    assert "boom" in reply["error"] and "explode" in reply["error"]
    wrong = await query(sock_path, {"cmd": "not_a_dict"})
    assert wrong["ok"] is False
    assert server.serving
    assert (await query(sock_path, {"cmd": "status"}))["ok"] is True


async def test_get_status_raising_and_odd_values(sock_path: Path) -> None:
    calls = {"n": 0}

    def get_status() -> dict[str, Any]:
        calls["n"] += 1
        if calls["n"] == 1:
            raise KeyError("joints")
        return {"mode": "deploy", "nan": math.nan, "arr": np.arange(3),
                "f32": np.float32(0.5), "path": Path("/x"), "tuple": (1, 2)}

    async with StatusServer(sock_path, get_status, {}):
        first = await query(sock_path, {"cmd": "status"})
        assert first["ok"] is False and "KeyError" in first["error"]
        second = await query(sock_path, {"cmd": "status"})
    assert second == {"ok": True, "mode": "deploy", "nan": None, "arr": [0, 1, 2],
                      "f32": 0.5, "path": "/x", "tuple": [1, 2]}


def test_resolve_socket_path(tmp_path: Path) -> None:
    absent = tmp_path / "no-run"
    assert resolve_socket_path("/a/b.sock", "/state", {}) == Path("/a/b.sock")
    assert resolve_socket_path("s.sock", "/state", {"RUNTIME_DIRECTORY": "/run/x:/run/y"},
                               runtime_dir=absent) == Path("/run/x/s.sock")
    assert resolve_socket_path("s.sock", "/state", {}, runtime_dir=absent) == \
        Path("/state/s.sock")
    assert resolve_socket_path("s.sock", "/state", {}, runtime_dir=tmp_path) == \
        tmp_path / "s.sock"


async def test_control_commands_get_through_while_idle_clients_hold_every_slot(
        sock_path: Path, daemon: Daemon) -> None:
    handlers = {"mode": daemon.set_mode, "clear_faults": daemon.clear_faults}
    async with StatusServer(sock_path, daemon.get_status, handlers, max_clients=8,
                            control_slots=2):
        held = [await asyncio.open_unix_connection(sock_path) for _ in range(8)]
        await asyncio.sleep(0.05)  # let the server register them
        assert await query(sock_path, {"cmd": "clear_faults"}) == {"ok": True, "cleared": 1}
        assert (await query(sock_path, {"cmd": "mode", "mode": "learn"}))["mode"] == "learn"
        refused = await query(sock_path, {"cmd": "status"})
        assert refused["ok"] is False and "too many clients" in refused["error"]
        assert "clear_faults" in refused["error"]  # says what still works
        for _, w in held:
            w.close()


async def test_idle_clients_are_closed(sock_path: Path, daemon: Daemon) -> None:
    async with StatusServer(sock_path, daemon.get_status, {}, idle_s=0.3):
        reader, writer = await asyncio.open_unix_connection(sock_path)
        writer.write(b'{"cmd": "status"}\n')
        assert json.loads(await reader.readline())["ok"] is True
        async with asyncio.timeout(5):
            last = json.loads(await reader.readline())
            assert await reader.readline() == b""  # and then closed
        assert last["ok"] is False and "no request for 0.3 s" in last["error"]
        writer.close()


@pytest.mark.parametrize("line", [
    b'{"cmd": "status", "n": ' + b"7" * 5000 + b"}\n",  # over Python's int-conversion limit
    b"[" * 30000 + b"]" * 30000 + b"\n",                # nested past the parser's recursion
    b'{"cmd": "status", "x": ' + b"[" * 30000 + b"]" * 30000 + b"}\n",
], ids=["huge-integer", "deep-array", "deep-value"])
async def test_hostile_json_gets_an_error_reply_and_one_log_line(
        server: StatusServer, sock_path: Path, line: bytes,
        caplog: pytest.LogCaptureFixture) -> None:
    with caplog.at_level("WARNING", logger="daemon.core.status_server"):
        replies = await _conversation(sock_path, [line, b'{"cmd": "status"}\n'])
    assert replies[0]["ok"] is False and "malformed JSON" in replies[0]["error"]
    assert replies[1]["ok"] is True  # the connection stays usable
    records = [r for r in caplog.records if r.name == "daemon.core.status_server"]
    assert len(records) == 1 and records[0].exc_info is None
