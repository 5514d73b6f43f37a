"""File and configuration I/O off the event loop, in threads that can never hold it up.

The control loop must never wait on storage: a weights file on a slow card, a configuration
on a hung network mount or a named pipe can block a read for seconds. `run_detached` runs
the call in a daemon thread of its own and gives up waiting after `timeout_s`. Unlike
`asyncio.to_thread`, whose executor threads the loop joins at shutdown, a call stuck in the
kernel can neither delay SIGTERM's shutdown nor keep the process alive: it is abandoned, and
its result, should it ever come, is dropped.
"""

from __future__ import annotations

import asyncio
import contextlib
import threading
from collections.abc import Callable
from typing import TypeVar

T = TypeVar("T")

#: Reading or writing a weights or configuration file that takes longer is given up (slow or
#: blocked storage); the mode, configuration or weights stay as they were. Callers read it
#: at call time (`offload.FILE_TIMEOUT_S`), so that a test may shorten it.
FILE_TIMEOUT_S = 3.0


class OffloadTimeout(TimeoutError):
    """The call did not finish in time; it may still be running, and is abandoned."""


async def run_detached(fn: Callable[..., T], *args: object, timeout_s: float,
                       name: str = "bento-lfd-io") -> T:
    """`fn(*args)` in a new daemon thread; its result, or its exception, re-raised here."""
    loop = asyncio.get_running_loop()
    fut: asyncio.Future[T] = loop.create_future()

    def settle(ok: bool, value: object) -> None:
        if fut.done():  # abandoned after a timeout, or the waiter was cancelled
            return
        if ok:
            fut.set_result(value)  # type: ignore[arg-type]
        else:
            fut.set_exception(value)  # type: ignore[arg-type]

    def work() -> None:
        try:
            result: object = fn(*args)
            ok = True
        except BaseException as exc:  # handed to the awaiting task, which decides
            result, ok = exc, False
        # A closed loop (RuntimeError) means nobody waits for this any more.
        with contextlib.suppress(RuntimeError):
            loop.call_soon_threadsafe(settle, ok, result)

    threading.Thread(target=work, name=name, daemon=True).start()
    try:
        return await asyncio.wait_for(asyncio.shield(fut), timeout_s)
    except TimeoutError:
        fut.cancel()
        raise OffloadTimeout(f"did not finish within {timeout_s:g} s") from None
    except asyncio.CancelledError:
        fut.cancel()
        raise
