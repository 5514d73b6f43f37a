"""The client side of the daemon's status socket: what ``bento-lfd status`` talks to it with.

`query` sends one request object and returns the daemon's reply object; `StatusUnavailable`
says, naming the socket's path, why no daemon answered. The protocol and the server are in
`daemon.core.status_server`.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import os
from pathlib import Path
from typing import Any

from daemon.core.status_server import SUN_PATH_MAX

_REPLY_LIMIT = 16 * 1024 * 1024  # the client accepts large status replies


class StatusUnavailable(Exception):
    """No daemon answered on the status socket (the message names the path and why)."""


async def query(path: str | Path, request: dict[str, Any],
                timeout: float = 2.0) -> dict[str, Any]:
    """Send one request to the daemon at `path` and return its reply object.

    Raises `StatusUnavailable` (the message names the path) when no daemon answers in
    `timeout` seconds. A reply with ``"ok": false`` is returned, not raised.
    """
    path = Path(path)
    where = f"bento-lfd status socket {path}"
    if len(os.fsencode(path)) > SUN_PATH_MAX:
        raise StatusUnavailable(f"{where}: path too long for a Unix socket")
    line = await _exchange(path, request, timeout, where)
    if not line:
        raise StatusUnavailable(f"{where}: the daemon closed the connection without a reply")
    try:
        reply = json.loads(line)
    except (UnicodeDecodeError, json.JSONDecodeError) as e:
        raise StatusUnavailable(f"{where}: reply is not JSON ({e})") from e
    if not isinstance(reply, dict):
        raise StatusUnavailable(f"{where}: reply is not a JSON object")
    return reply


async def _exchange(path: Path, request: dict[str, Any], timeout: float, where: str) -> bytes:
    """The reply line to `request` (b"" if the daemon closed without one)."""
    writer: asyncio.StreamWriter | None = None
    try:
        async with asyncio.timeout(timeout):
            reader, writer = await asyncio.open_unix_connection(path, limit=_REPLY_LIMIT)
            writer.write(json.dumps(request).encode() + b"\n")
            await writer.drain()
            return await reader.readline()
    except FileNotFoundError as e:
        raise StatusUnavailable(f"{where} does not exist: is the daemon running?") from e
    except ConnectionRefusedError as e:
        raise StatusUnavailable(
            f"nothing is listening on {where} (the daemon is not running; stale socket)"
        ) from e
    except PermissionError as e:
        raise StatusUnavailable(
            f"permission denied on {where} (is this user in group bento-lfd?)") from e
    except TimeoutError as e:
        raise StatusUnavailable(f"{where}: no reply within {timeout:g} s") from e
    except ValueError as e:  # the reply is longer than the client's limit
        raise StatusUnavailable(f"{where}: reply too long ({e})") from e
    except OSError as e:
        raise StatusUnavailable(f"{where}: {e.strerror or e}") from e
    finally:
        if writer is not None:
            writer.close()
            with contextlib.suppress(Exception):
                await writer.wait_closed()
