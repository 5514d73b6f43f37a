"""Operator mode requests, each answered definitively.

Requests come over the status socket, possibly many at once (two clinicians, a script).
One switch runs at a time; a request that arrives meanwhile waits, and a later one replaces
it. Every request gets one of:

``applied``     the daemon now runs in the requested mode;
``superseded``  a later request replaced it before it started (not applied);
``busy``        it could not start in time, or the daemon is stopping (not applied);
``refused``     the switch itself failed (no weights file, a file that does not validate):
                the mode is unchanged.

No reply is sent for a request that may still be applied afterwards: a request that has not
finished `reply_within_s` after it arrived is withdrawn (a waiting one), or cancelled (a
running one, before the tick applies it), and answered ``busy``.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
from collections.abc import Awaitable, Callable
from dataclasses import dataclass, field
from typing import Any

log = logging.getLogger(__name__)

Switch = Callable[[Any], Awaitable[dict[str, Any]]]


class SwitchRefused(Exception):
    """The switch cannot be made; the message says why, for the operator."""


@dataclass
class _Request:
    mode: Any
    fut: asyncio.Future[dict[str, Any]]
    task: asyncio.Task[None] | None = field(default=None)


def reply(result: str, mode: Any, **extra: Any) -> dict[str, Any]:
    return {"ok": result == "applied", "result": result, "mode": str(mode), **extra}


class ModeRequests:
    """Arbitrates mode requests for `switch(mode)`, which must apply the mode (at a tick
    boundary) and return the ``applied`` reply, or raise `SwitchRefused`. `withdraw()` is
    called when a running switch is given up: it returns False if the switch has already
    been applied (it then stands and is answered ``applied``), True if it never will be."""

    def __init__(self, switch: Switch, current: Callable[[], Any],
                 withdraw: Callable[[], bool], reply_within_s: float = 4.5) -> None:
        self._switch = switch
        self._current = current
        self._withdraw = withdraw
        self.reply_within_s = reply_within_s
        self._running: _Request | None = None
        self._waiting: _Request | None = None
        self.closed = False

    @property
    def in_progress(self) -> bool:
        return self._running is not None

    async def request(self, mode: Any) -> dict[str, Any]:
        if self.closed:
            return reply("busy", self._current(), requested=str(mode),
                         error="the daemon is stopping")
        req = _Request(mode, asyncio.get_running_loop().create_future())
        if self._running is None:
            self._start(req)
        else:
            if self._waiting is not None:
                self._waiting.fut.set_result(reply(
                    "superseded", self._current(), requested=str(self._waiting.mode),
                    by=str(mode), error=f"superseded by a later request for {mode}"))
            self._waiting = req
        try:
            return await asyncio.wait_for(asyncio.shield(req.fut), self.reply_within_s)
        except TimeoutError:
            return await self._give_up(req)

    async def _give_up(self, req: _Request) -> dict[str, Any]:
        if req.fut.done():  # settled in the same instant
            return req.fut.result()
        if self._waiting is req:
            self._waiting = None
            why = "another switch was still in progress"
        else:
            if not self._withdraw():
                return await req.fut  # the tick has just applied it: its reply follows
            assert req.task is not None
            req.task.cancel()
            why = "the switch did not finish in time"
        busy = reply("busy", self._current(), requested=str(req.mode),
                     error=f"not applied: {why} after {self.reply_within_s:g} s")
        req.fut.set_result(busy)
        return busy

    def _start(self, req: _Request) -> None:
        self._running = req
        req.task = asyncio.create_task(self._run(req), name=f"mode {req.mode}")

    async def _run(self, req: _Request) -> None:
        try:
            result = await self._switch(req.mode)
        except SwitchRefused as exc:
            result = reply("refused", self._current(), requested=str(req.mode),
                           error=str(exc))
        except asyncio.CancelledError:
            result = None  # given up: _give_up has answered
        finally:
            self._running = None
            nxt, self._waiting = self._waiting, None
            if nxt is not None:
                if self.closed:
                    nxt.fut.set_result(reply("busy", self._current(), requested=str(nxt.mode),
                                             error="the daemon is stopping"))
                else:
                    self._start(nxt)
        if result is not None and not req.fut.done():
            req.fut.set_result(result)

    async def close(self) -> None:
        """Stop accepting; answer what waits; let a running switch finish or cancel it."""
        self.closed = True
        if self._waiting is not None and not self._waiting.fut.done():
            self._waiting.fut.set_result(reply("busy", self._current(),
                                               requested=str(self._waiting.mode),
                                               error="the daemon is stopping"))
            self._waiting = None
        running = self._running
        if running is not None and running.task is not None:
            running.task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await running.task
            if not running.fut.done():
                running.fut.set_result(reply("busy", self._current(),
                                             requested=str(running.mode),
                                             error="the daemon is stopping"))
