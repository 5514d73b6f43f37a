"""The daemon's learners on disk: read for a mode, checkpointed while learning, saved at the end.

Nothing here touches a file on the event loop once the ticks run: a mode switch reads its
weights, and every save writes them, in a detached thread (`daemon.core.offload`), given up
after `offload.FILE_TIMEOUT_S`. A save writes a snapshot of the online learners, taken by the
tick loop just after a tick (`serve_snapshot`), and replaces the file atomically
(`daemon.core.learners.save`), so that a crash, SIGKILL or a power cut leaves the previous
checkpoint whole.

The previous file is kept beside it (``weights.prev.npz`` for ``weights.npz``): the first write
of a run, and every explicit ``save``, first copies the file it replaces there, so that
``rollback`` (`swap_previous`) can bring it back; rolling back twice undoes the rollback.
"""

from __future__ import annotations

import asyncio
import logging
import os
from collections.abc import Callable
from pathlib import Path
from typing import Any

from daemon.core import learners, offload
from daemon.core.controller import Controller, Mode
from daemon.core.events import EventLog
from daemon.core.mode_switch import SwitchRefused
from daemon.core.offload import OffloadTimeout, run_detached
from daemon.core.startup import StartupError
from daemon.core.supervision import wait_stop
from policy.files import write_atomic
from policy.weights import WeightsError

log = logging.getLogger("bento_lfd.runtime")


class WeightsStore:
    """The weights file at `path` for `controller`'s learners."""

    def __init__(self, path: Path, setup: learners.LearnerSetup, controller: Controller,
                 events: EventLog, clock: Callable[[], float], stop: asyncio.Event,
                 tick_s: float) -> None:
        self.path = path
        self.setup = setup
        self.controller = controller
        self.saved: str | None = None  # where the final save wrote, once it has
        #: Set by a save that waits for the tick loop's snapshot (`serve_snapshot`).
        self.snapshot_wanted: asyncio.Future[Any] | None = None
        self._events = events
        self._clock = clock
        self._stop = stop
        self._tick_s = tick_s
        self._checkpoint: dict[str, Any] = {"path": None, "at": None, "updates": 0,
                                            "error": None}
        self._kept_previous = False  # this run has copied the file it first replaced

    @property
    def previous_path(self) -> Path:
        return self.path.with_name(f"{self.path.stem}.prev{self.path.suffix}")

    def _keep_previous(self) -> None:
        """(detached) Copy the weights file to `previous_path`, atomically, if there is one."""
        if self.path.exists():
            write_atomic(self.previous_path, self.path.read_bytes())

    def _write(self, bank: Any, training: dict[str, Any], keep_previous: bool) -> None:
        """(detached) The write itself, keeping the previous file when asked or first."""
        if keep_previous or not self._kept_previous:
            self._keep_previous()
            self._kept_previous = True
        learners.save(self.path, self.setup, bank, training)

    def swap_previous(self) -> Any:
        """(detached) Rollback: the previous file, validated, becomes the weights file and the
        one it replaces becomes the previous; its learners. StartupError says why not."""
        prev = self.previous_path
        if not prev.exists():
            raise StartupError(f"{prev}: no previous weights file to roll back to")
        try:
            bank, _ = learners.load(prev, self.setup)
        except WeightsError as exc:
            raise StartupError(f"rollback refused: {exc}") from None
        if self.path.exists():
            swap = self.path.with_name(f".{self.path.name}.swap")
            os.replace(self.path, swap)
            os.replace(prev, self.path)
            os.replace(swap, prev)
        else:
            os.replace(prev, self.path)
        self._kept_previous = True
        return bank

    # -- reading -----------------------------------------------------------------------------

    def read_bank(self, mode: Mode) -> Any:
        """The learners `mode` starts with (file I/O: runs before the ticks, or detached)."""
        if self.path.exists():
            try:
                bank, _ = learners.load(self.path, self.setup)
            except WeightsError as exc:
                raise StartupError(str(exc)) from None
            log.info("learners loaded from %s", self.path)
            return bank
        if mode is Mode.LEARN:
            log.info("learning from scratch (no weights at %s)", self.path)
            return self.setup.new_bank()
        raise StartupError(f"{self.path}: no weights file for deploy mode "
                           "(train one with `bento-lfd train` or give --weights)")

    async def read_for_switch(self, mode: Mode) -> Any:
        """`read_bank` off the loop, for a mode switch; `SwitchRefused` says why not."""
        try:
            return await run_detached(self.read_bank, mode, timeout_s=offload.FILE_TIMEOUT_S,
                                      name="bento-lfd-weights")
        except StartupError as exc:
            raise SwitchRefused(str(exc)) from None
        except OffloadTimeout:
            raise SwitchRefused(f"{self.path}: not read within "
                                f"{offload.FILE_TIMEOUT_S:g} s (slow or blocked storage); "
                                f"the mode stays {self.controller.mode}") from None
        except (OSError, ValueError) as exc:
            raise SwitchRefused(f"{self.path}: {exc}") from None

    # -- saving ------------------------------------------------------------------------------

    def _snapshot(self) -> Any:
        """A copy of the online learners (learning goes on in the original)."""
        bank = self.setup.new_bank()
        bank.load_arrays(self.controller.bank.arrays(self.setup.params))
        return bank

    def serve_snapshot(self) -> None:
        """(the tick loop, just after a tick) The snapshot a save waits for."""
        fut, self.snapshot_wanted = self.snapshot_wanted, None
        if fut is not None and not fut.done():
            fut.set_result(self._snapshot())

    async def _snapshot_after_a_tick(self) -> Any:
        """The snapshot, taken by the tick loop just after a tick, the furthest from the next
        deadline (it costs up to a millisecond); directly once the ticks have stopped."""
        if self._stop.is_set():
            return self._snapshot()
        fut: asyncio.Future[Any] = asyncio.get_running_loop().create_future()
        self.snapshot_wanted = fut
        try:
            return await asyncio.wait_for(asyncio.shield(fut), 5 * self._tick_s)
        except TimeoutError:  # the ticks ended meanwhile
            self.snapshot_wanted = None
            return self._snapshot()

    async def snapshot(self) -> Any:
        """A copy of the learners in use, taken just after a tick."""
        return await self._snapshot_after_a_tick()

    async def save(self, keep_previous: bool = False,
                   training: dict[str, Any] | None = None) -> str | None:
        """A snapshot of the learners in use, written atomically off the loop (keeping the
        previous file, see the module docstring); the error text, or None once written."""
        c = self.controller
        if c.bank is None:
            return "no learners"
        bank = await self._snapshot_after_a_tick()
        training = {"online": True, "updates": c.updates, "mode": str(c.mode),
                    **(training or {})}
        try:
            await run_detached(self._write, bank, training, keep_previous,
                               timeout_s=offload.FILE_TIMEOUT_S, name="bento-lfd-checkpoint")
        except (OSError, ValueError, OffloadTimeout) as exc:
            log.error("%s: weights not saved: %s", self.path, exc)
            self._checkpoint["error"] = str(exc)
            return str(exc) or type(exc).__name__
        self._checkpoint.update(path=str(self.path), at=self._clock(),
                                updates=c.updates, error=None)
        return None

    async def checkpoint_loop(self, every_s: float) -> None:
        """Online learning survives SIGKILL, a crash or a power cut, up to `every_s`."""
        while not self._stop.is_set():
            await wait_stop(self._stop, every_s)
            if self._stop.is_set():
                return  # shutdown saves the final weights
            if (self.controller.updates > self._checkpoint["updates"]
                    and await self.save() is None):
                self._events("checkpoint", path=str(self.path),
                             updates=self.controller.updates)

    async def save_at_shutdown(self, learned: dict[str, Any] | None = None) -> str | None:
        """The final save, if anything was learned (online updates, or `learned`: what the
        session's background learner or training made); the error text, or None."""
        c = self.controller
        if not ((c.updates > 0 or learned is not None) and c.bank is not None):
            return None
        error = await self.save(training=learned)
        if error is None:
            self.saved = str(self.path)
            log.info("learned weights saved to %s", self.path)
        return error

    def checkpoint_status(self, now: float) -> dict[str, Any] | None:
        ck = self._checkpoint
        if ck["at"] is None and ck["error"] is None:
            return None
        return {"path": ck["path"], "updates": ck["updates"], "error": ck["error"],
                "age_s": None if ck["at"] is None else now - ck["at"]}
