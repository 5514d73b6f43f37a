"""The daemon's status socket: newline-delimited JSON over a Unix-domain stream socket.

Protocol (one request object per line, one reply object per line, in order):

    {"cmd": "status"}                     -> {"ok": true, ...the daemon's status dict...}
    {"cmd": "mode", "mode": "deploy"}     -> whatever the "mode" handler replies
    {"cmd": "clear_faults"}               -> whatever the "clear_faults" handler replies

Every reply carries ``"ok": true|false``; failures carry ``"error"``. Unknown commands,
malformed JSON (including numbers too long to convert and nesting too deep to parse),
non-object requests and failing handlers get an error reply, the log one line, and the
connection stays usable; a line over 64 KiB gets an error reply and the connection is closed
(the rest of the line cannot be told apart from the next request). Blank lines are ignored.

Connections are bounded: `max_clients` ordinary connections, each closed after `idle_s`
without a request, and `control_slots` more that only ever serve one control command
(``mode``, ``clear_faults``) each, so a fault can be cleared even while leaking or idle
clients hold every ordinary slot.

A live stream (served when the server is given a `live` snapshot callable):

    {"cmd": "subscribe", "hz": 20}        -> {"ok": true, "subscribed": true, "hz": 20.0, ...}
                                             then one snapshot per line, pushed at that rate:
                                             {"seq": N, "dropped": D, ...live snapshot...}

`hz` is 1..50 (default 20) and is rounded to the 10 ms push grid (the reply gives the rate
served). From then on the connection carries only frames; the client ends it by closing it.
`seq` counts this subscriber's frames, `dropped` the frames it lost so far. One snapshot is
built per push for every subscriber due, on the loop, and written without waiting: a
subscriber that leaves more than 64 KiB unread loses frames (nothing is buffered beyond that,
and nothing waits for it), and one that has taken no frame for `idle_s` is disconnected. At
most `max_subscribers` streams at once (each also holds an ordinary slot); more are refused
with an error reply and the connection stays usable.

The socket is local only (no network listener) and created with mode 0660, so access is
granted by group membership (the systemd unit runs the daemon as group ``bento-lfd``).
Each client is served by its own task with bounded waits, so a slow or dead client cannot
block others or the control loop; handlers run on the event loop and must not block.

The client, used by ``bento-lfd status``, is `daemon.app.status_client`;
`daemon.app.status_view` renders a status dict for a person.
"""

from __future__ import annotations

import asyncio
import contextlib
import errno
import fcntl
import json
import logging
import math
import os
import socket
import stat
from collections.abc import Awaitable, Callable, Mapping
from pathlib import Path
from types import TracebackType
from typing import Any

from daemon.core.live import DEFAULT_SUBSCRIBE_HZ, SUBSCRIBE_HZ, LiveStreams, grid_rate
from daemon.core.logs import RateLimit

log = logging.getLogger(__name__)

MAX_LINE = 64 * 1024
"""Longest accepted request line in bytes (excluding the newline)."""

SOCKET_MODE = 0o660
SUN_PATH_MAX = 107
"""Longest socket path in bytes: sockaddr_un.sun_path is 108 bytes including the NUL."""
_CLOSE_GRACE_S = 0.5  # close() waits this long for busy clients (shutdown has a 1 s budget)

Handler = Callable[[dict[str, Any]], Awaitable[dict[str, Any]]]

#: Commands a reserved (control) slot serves.
CONTROL_COMMANDS = frozenset({"mode", "clear_faults"})
_CONTROL_READ_S = 2.0  # a reserved slot waits this long for its one request


class StatusServerError(RuntimeError):
    """The status server cannot start (another daemon answers, bad path, permissions)."""


def resolve_socket_path(name: str | Path, state_dir: str | Path,
                        env: Mapping[str, str] | None = None,
                        runtime_dir: str | Path = "/run/bento-lfd") -> Path:
    """Where the status socket lives, the same answer for the daemon and for the client.

    An absolute `name` is used as is. Otherwise it is placed in systemd's
    ``$RUNTIME_DIRECTORY`` (set for the daemon by ``RuntimeDirectory=``), else in
    `runtime_dir` if that directory exists (how ``bento-lfd status`` run from a shell finds
    the service's socket), else in `state_dir` (a developer's foreground run).
    """
    p = Path(name)
    if p.is_absolute():
        return p
    env = os.environ if env is None else env
    runtime = env.get("RUNTIME_DIRECTORY", "").split(":")[0]  # several dirs: colon-separated
    if runtime:
        return Path(runtime) / p
    if Path(runtime_dir).is_dir():
        return Path(runtime_dir) / p
    return Path(state_dir) / p


def _check_path_length(path: Path) -> None:
    if len(os.fsencode(path)) > SUN_PATH_MAX:
        raise StatusServerError(
            f"status socket path {str(path)!r} is longer than the {SUN_PATH_MAX} bytes a Unix "
            "socket address can hold; configure a shorter [daemon] status_socket")


def _jsonable(obj: Any) -> Any:
    """A JSON-safe copy: numpy scalars/arrays to Python, non-finite floats to null."""
    if isinstance(obj, Mapping):
        return {str(k): _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple | set | frozenset):
        return [_jsonable(v) for v in obj]
    if isinstance(obj, bool | int | str) or obj is None:
        return obj
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, os.PathLike):
        return os.fspath(obj)
    if hasattr(obj, "tolist"):  # numpy arrays and scalars, without importing numpy here
        return _jsonable(obj.tolist())
    return str(obj)


def _encode(reply: Mapping[str, Any]) -> bytes:
    return json.dumps(_jsonable(reply), allow_nan=False, separators=(",", ":")).encode() + b"\n"


def _error(message: str) -> dict[str, Any]:
    return {"ok": False, "error": message}


class StatusServer:
    """Serves `get_status()` and command `handlers` on a Unix-domain socket at `path`.

    `get_status` is called on the event loop for every ``status`` request and must be cheap.
    `handlers` maps a command name to ``async def handler(request) -> reply``; the server
    adds ``"ok": true`` unless the handler set ``ok``. A handler for ``status`` overrides the
    built-in one.
    """

    def __init__(self, path: str | Path, get_status: Callable[[], dict[str, Any]],
                 handlers: Mapping[str, Handler], *, max_clients: int = 64,
                 control_slots: int = 4, idle_s: float = 30.0,
                 handler_timeout_s: float = 5.0, write_timeout_s: float = 2.0,
                 live: Callable[[], Mapping[str, Any]] | None = None,
                 max_subscribers: int = 32) -> None:
        self.path = Path(path)
        self._get_status = get_status
        self._handlers = dict(handlers)
        self._streams = (LiveStreams(live, _encode, limit=max_subscribers, idle_s=idle_s)
                         if live is not None else None)
        self.max_clients = max_clients
        self.control_slots = control_slots
        self.idle_s = idle_s
        self._ordinary = 0
        self._control = 0
        self._malformed_log = RateLimit(1.0)
        self.handler_timeout_s = handler_timeout_s
        self.write_timeout_s = write_timeout_s
        self._listener: socket.socket | None = None
        self._acceptor: asyncio.Task[None] | None = None
        # Each client task with its accepted socket, until a transport takes the socket over
        # (then None: closing the fd under a live transport would confuse the selector).
        self._clients: dict[asyncio.Task[None], socket.socket | None] = {}
        self._inode: tuple[int, int] | None = None
        self._lock_fd: int | None = None

    @property
    def serving(self) -> bool:
        return self._acceptor is not None and not self._acceptor.done()

    async def start(self) -> None:
        """Bind and listen; raise `StatusServerError` if another daemon answers on `path`."""
        if self._listener is not None:
            raise StatusServerError(f"status server on {self.path} already started")
        _check_path_length(self.path)
        self._take_lock()
        try:
            await self._remove_stale()
            sock = self._bind()
        except BaseException:
            self._release_lock()
            raise
        self._listener = sock
        # An accept loop of our own rather than asyncio.start_unix_server: Python 3.11's
        # server neither tracks nor closes connections accepted while it shuts down, so
        # close() could leave a client hanging; here every accepted socket is registered
        # at once and closed by close().
        self._acceptor = asyncio.create_task(self._accept_loop(sock),
                                             name=f"status-accept {self.path}")
        log.info("status socket listening on %s", self.path)

    async def _accept_loop(self, sock: socket.socket) -> None:
        loop = asyncio.get_running_loop()
        while True:
            try:
                conn, _ = await loop.sock_accept(sock)
            except OSError as e:  # EMFILE and friends: back off instead of spinning
                log.warning("status socket accept failed: %s", e)
                await asyncio.sleep(0.1)
                continue
            task = asyncio.create_task(self._serve_client(conn), name="status-client")
            self._clients[task] = conn
            task.add_done_callback(self._client_done)

    def _client_done(self, task: asyncio.Task[None]) -> None:
        conn = self._clients.pop(task, None)
        if conn is not None:
            conn.close()  # a task that failed, or was cancelled, before it made a transport

    def _take_lock(self) -> None:
        # An exclusive lock beside the socket closes the race between two daemons that both
        # find a stale socket and both replace it. The lock file is left in place on purpose:
        # unlinking a lock file lets a third process lock a fresh inode.
        lock_path = self.path.with_name(self.path.name + ".lock")
        try:
            fd = os.open(lock_path, os.O_RDWR | os.O_CREAT | os.O_CLOEXEC, SOCKET_MODE)
        except OSError as e:
            raise StatusServerError(
                f"cannot create status socket lock {lock_path}: {e.strerror}") from e
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError as e:
            os.close(fd)
            if e.errno in (errno.EWOULDBLOCK, errno.EAGAIN):
                raise StatusServerError(
                    f"another bento-lfd daemon holds {lock_path}; refusing to start a second "
                    f"one on status socket {self.path}") from e
            raise StatusServerError(f"cannot lock {lock_path}: {e.strerror}") from e
        self._lock_fd = fd

    def _release_lock(self) -> None:
        if self._lock_fd is not None:
            os.close(self._lock_fd)  # closing the descriptor releases the flock
            self._lock_fd = None

    async def _remove_stale(self) -> None:
        try:
            st = os.lstat(self.path)
        except FileNotFoundError:
            return
        except OSError as e:
            raise StatusServerError(f"cannot inspect status socket {self.path}: {e.strerror}"
                                    ) from e
        if not stat.S_ISSOCK(st.st_mode):
            raise StatusServerError(
                f"{self.path} exists and is not a socket; refusing to replace it")
        try:
            _, writer = await asyncio.wait_for(
                asyncio.open_unix_connection(self.path), timeout=1.0)
        except (ConnectionRefusedError, FileNotFoundError):
            pass  # nothing listens: a socket left behind by a daemon that died
        except TimeoutError as e:
            # A full backlog or a wedged listener still means somebody holds the socket.
            raise StatusServerError(
                f"status socket {self.path} is held by a process that does not answer; "
                "refusing to replace it") from e
        except OSError as e:
            raise StatusServerError(
                f"cannot probe existing status socket {self.path}: {e.strerror}") from e
        else:
            writer.close()
            with contextlib.suppress(OSError):
                await writer.wait_closed()
            raise StatusServerError(
                f"another daemon is answering on status socket {self.path}; "
                "refusing to start a second one (stop it first)")
        log.warning("removing stale status socket %s", self.path)
        with contextlib.suppress(FileNotFoundError):
            os.unlink(self.path)

    def _bind(self) -> socket.socket:
        sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM | socket.SOCK_CLOEXEC)
        try:
            sock.setblocking(False)
            sock.bind(os.fspath(self.path))
            # Nobody can connect before listen(), so the mode is set before the first
            # client. chmod, not umask: the umask is process-wide and other threads may be
            # creating files meanwhile.
            os.chmod(self.path, SOCKET_MODE)
            st = os.stat(self.path)
            self._inode = (st.st_dev, st.st_ino)
            sock.listen(min(self.max_clients + self.control_slots, socket.SOMAXCONN))
        except OSError as e:
            sock.close()
            self._unlink_own()
            raise StatusServerError(f"cannot create status socket {self.path}: {e.strerror}"
                                    ) from e
        return sock

    def _unlink_own(self) -> None:
        """Remove the socket file only if it is still the one this server created."""
        if self._inode is None:
            return
        try:
            st = os.stat(self.path)
            if (st.st_dev, st.st_ino) == self._inode:
                os.unlink(self.path)
        except FileNotFoundError:
            pass
        except OSError as e:
            log.warning("could not remove status socket %s: %s", self.path, e.strerror)
        self._inode = None

    async def close(self) -> None:
        """Stop listening, disconnect every client and remove the socket file."""
        acceptor, self._acceptor = self._acceptor, None
        if acceptor is not None:
            acceptor.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await acceptor
        if self._streams is not None:
            await self._streams.close()
        listener, self._listener = self._listener, None
        if listener is not None:
            listener.close()
        tasks = list(self._clients)
        for task in tasks:
            task.cancel()
        if tasks:
            await asyncio.wait(tasks, timeout=_CLOSE_GRACE_S)
        for conn in self._clients.values():  # only if a task ignored its cancellation
            if conn is not None:
                conn.close()
        self._unlink_own()
        self._release_lock()

    async def __aenter__(self) -> StatusServer:
        await self.start()
        return self

    async def __aexit__(self, exc_type: type[BaseException] | None,
                        exc: BaseException | None, tb: TracebackType | None) -> None:
        await self.close()

    # -- serving ---------------------------------------------------------------------------

    async def _serve_client(self, conn: socket.socket) -> None:
        writer: asyncio.StreamWriter | None = None
        clean = False
        try:
            reader, writer = await asyncio.open_unix_connection(sock=conn, limit=MAX_LINE)
            task = asyncio.current_task()
            if task in self._clients:
                self._clients[task] = None  # the transport owns and closes the socket now
            if self._ordinary < self.max_clients:
                self._ordinary += 1
                try:
                    await self._conversation(reader, writer)
                finally:
                    self._ordinary -= 1
            elif self._control < self.control_slots:
                self._control += 1
                try:
                    await self._control_request(reader, writer)
                finally:
                    self._control -= 1
            else:
                # Read the request first (briefly), so the client gets the reply rather than
                # a reset connection.
                with contextlib.suppress(TimeoutError, ValueError):
                    await asyncio.wait_for(reader.readline(), _CONTROL_READ_S / 2)
                await self._send(writer, _error(
                    f"too many clients (limit {self.max_clients} + {self.control_slots} "
                    "for control commands)"))
            clean = True
        except (ConnectionError, TimeoutError):
            pass  # the client went away or stopped reading: drop it quietly
        except Exception:  # the server must outlive any bug in one conversation
            log.exception("status client failed")
        finally:
            if writer is None:
                conn.close()
            elif clean:
                writer.close()  # flushes the last reply, then closes...
                # ...unless the client never reads it: then drop it after write_timeout_s
                # (abort on a transport that has closed meanwhile does nothing).
                asyncio.get_running_loop().call_later(self.write_timeout_s,
                                                      writer.transport.abort)
            else:
                writer.transport.abort()  # a client that stopped reading gets no flush

    async def _conversation(self, reader: asyncio.StreamReader,
                            writer: asyncio.StreamWriter) -> None:
        while True:
            try:
                line = await asyncio.wait_for(reader.readline(), self.idle_s)
            except TimeoutError:
                await self._send(writer, _error(f"closed: no request for {self.idle_s:g} s"))
                return
            except ValueError:  # StreamReader's limit: the line is longer than MAX_LINE
                await self._send(writer, _error(f"request line longer than {MAX_LINE} bytes"))
                return
            if not line:
                return  # EOF
            if not line.strip():
                continue
            if _peek_cmd(line) == "subscribe":
                refusal = await self._subscribe(line, reader, writer)
                if refusal is None:
                    return  # the stream has ended
                await self._send(writer, refusal)
                continue
            await self._send(writer, await self._reply(line))

    async def _control_request(self, reader: asyncio.StreamReader,
                               writer: asyncio.StreamWriter) -> None:
        """A reserved slot: one control command, then the connection closes."""
        try:
            line = await asyncio.wait_for(reader.readline(), _CONTROL_READ_S)
        except (TimeoutError, ValueError):
            line = b""
        cmd = _peek_cmd(line)
        if cmd in CONTROL_COMMANDS:
            await self._send(writer, await self._reply(line))
        else:
            await self._send(writer, _error(
                f"too many clients (limit {self.max_clients}); only "
                f"{', '.join(sorted(CONTROL_COMMANDS))} are served now"))

    async def _send(self, writer: asyncio.StreamWriter, reply: Mapping[str, Any]) -> None:
        try:
            data = _encode(reply)
        except (TypeError, ValueError, RecursionError) as e:
            log.exception("status reply could not be encoded")
            data = _encode(_error(f"reply could not be encoded as JSON: {e}"))
        writer.write(data)
        # A client that does not read its replies is dropped rather than buffered forever.
        await asyncio.wait_for(writer.drain(), self.write_timeout_s)

    async def _reply(self, line: bytes) -> dict[str, Any]:
        try:
            request = json.loads(line)
        except (ValueError, RecursionError) as e:
            # JSONDecodeError and UnicodeDecodeError are ValueErrors, as is an integer too
            # long to convert (sys.get_int_max_str_digits); RecursionError: nesting too deep.
            why = "nested too deeply" if isinstance(e, RecursionError) else str(e)[:200]
            ok, held = self._malformed_log.allow()
            if ok:  # a client sending garbage all the time gets one line a second
                log.warning("status socket: malformed request (%s)%s", why,
                            f"; {held} more since the last line" if held else "")
            return _error(f"malformed JSON: {why}")
        if not isinstance(request, dict):
            return _error("a request must be a JSON object like {\"cmd\": \"status\"}")
        cmd = request.get("cmd")
        if not isinstance(cmd, str):
            return _error("a request needs a string \"cmd\"")
        handler = self._handlers.get(cmd)
        if handler is None and cmd == "status":
            return self._status_reply()
        if handler is None:
            known = sorted({"status", *self._handlers, *(["subscribe"] if self._streams else [])})
            return _error(f"unknown cmd {cmd!r}; known: {', '.join(known)}")
        try:
            reply = await asyncio.wait_for(handler(request), self.handler_timeout_s)
        except TimeoutError:
            log.error("status command %r did not finish within %.1f s", cmd,
                      self.handler_timeout_s)
            return _error(f"{cmd} timed out after {self.handler_timeout_s:g} s")
        except Exception as e:
            log.exception("status command %r failed", cmd)
            return _error(f"{cmd} failed: {type(e).__name__}: {e}")
        if not isinstance(reply, Mapping):
            log.error("status command %r returned %s, not a dict", cmd, type(reply).__name__)
            return _error(f"{cmd} returned no reply object")
        out = dict(reply)
        out.setdefault("ok", True)
        return out

    def _status_reply(self) -> dict[str, Any]:
        try:
            status = self._get_status()
        except Exception as e:
            log.exception("get_status failed")
            return _error(f"status failed: {type(e).__name__}: {e}")
        if not isinstance(status, Mapping):
            return _error("status is not an object")
        out = dict(status)
        out.setdefault("ok", True)
        return out

    # -- live streams ----------------------------------------------------------------------

    def subscription_stats(self) -> dict[str, int]:
        """Live streams now, and frames built, sent and dropped over the whole run."""
        return self._streams.stats() if self._streams is not None else {}

    async def _subscribe(self, line: bytes, reader: asyncio.StreamReader,
                         writer: asyncio.StreamWriter) -> dict[str, Any] | None:
        """Serve a stream until the client closes it; or the refusal to reply."""
        streams = self._streams
        if streams is None:
            return _error("subscribe is not served here")
        hz = json.loads(line).get("hz", DEFAULT_SUBSCRIBE_HZ)  # _peek_cmd has parsed it
        lo, hi = SUBSCRIBE_HZ
        if isinstance(hz, bool) or not isinstance(hz, int | float) or not lo <= hz <= hi:
            return _error(f"subscribe: hz must be a number within {lo:g}..{hi:g}, "
                          f"got {hz!r}")
        if len(streams) >= streams.limit:
            return _error(f"too many subscribers (limit {streams.limit})")
        every, served = grid_rate(hz)
        await self._send(writer, {"ok": True, "subscribed": True, "hz": served,
                                  "max_hz": hi})
        sub = streams.add(writer.transport, every)  # type: ignore[arg-type]
        try:
            # The client sends nothing more: read (and discard) only to see it close.
            while await reader.read(4096):
                pass
        finally:
            streams.remove(sub)
        return None


def _peek_cmd(line: bytes) -> str | None:
    try:
        request = json.loads(line)
    except (ValueError, RecursionError):
        return None
    cmd = request.get("cmd") if isinstance(request, dict) else None
    return cmd if isinstance(cmd, str) else None
