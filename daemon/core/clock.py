"""Drift-free fixed-rate scheduling on absolute deadlines.

`TickScheduler` puts tick *k* on the grid ``start + k * period`` — each deadline is
computed from the start time by one multiplication, never by adding up periods or
by sleeping a relative period, so rounding never accumulates into drift.

Guarantees:

* **Never early.** The loop's sleep is only a hint: asyncio's timers may fire within
  one clock resolution of the deadline and uvloop (libuv) keeps millisecond time and can
  wake ~0.6 ms early. After every sleep the clock is read again; a wake-up more than
  ``spin_s`` early sleeps again for the remainder, and the last ``spin_s`` is covered
  by a busy wait that yields to nothing, so no other callback on the loop can delay the tick
  (at most ``spin_s`` of CPU per tick; with an injected test clock, a ``sleep(0)`` spin).
* **Explicit missed-tick policy: skip and resynchronise.** When the clock is already
  past one or more whole further deadlines, those ticks are skipped (counted in
  `skipped`) and the tick runs at once for the latest deadline that has passed, so the
  grid is kept: later ticks land on ``start + k * period`` exactly as before.
* **A stall shows.** Lateness is the time from a tick's deadline to the moment it really
  ran; a skipped tick never ran, so it counts as late by the time from its deadline to the
  moment the loop got back (a 440 ms stall reports a 440 ms maximum, not the few
  milliseconds of the tick that finally ran).
* **The loop always breathes.** A tick whose deadline has already passed still yields to
  the event loop once before it runs, so signals (SIGTERM) and the status socket are served
  however long the ticks take.
* **Measured.** Lateness (woke - deadline) and compute time (`done()` - woke) go into
  preallocated numpy ring buffers and fixed log-spaced histograms; no per-tick
  allocation grows. Percentiles are computed only when `stats()` is called.
"""

from __future__ import annotations

import asyncio
import bisect
import logging
import math
import time
from collections.abc import Awaitable, Callable
from dataclasses import dataclass
from typing import Any, NamedTuple

import numpy as np

log = logging.getLogger(__name__)

#: Ticks at least this late are counted as `late` (the daemon's timing target).
LATE_MS = 5.0

#: Lower edges of the histogram bins, in ms; bin i is [EDGES[i], EDGES[i+1]), the last is
#: [50 ms, inf). Fixed so histograms from different runs and machines compare directly.
HIST_EDGES_MS: tuple[float, ...] = (0.0, 0.05, 0.1, 0.2, 0.5, 1.0, 2.0, 5.0, 10.0, 20.0, 50.0)

# The last stretch before a deadline is covered by sleep(0) steps: below ~1 ms a timer
# cannot be trusted (libuv has millisecond resolution and can fire ~1 ms early).
DEFAULT_SPIN_S = 0.002  # busy-wait window before a deadline: covers callbacks up to ~2 ms

# At most one "ticks skipped" warning per this many seconds (an overloaded machine would
# otherwise flood the journal at tick rate).
_SKIP_LOG_INTERVAL_S = 5.0


class TickInfo(NamedTuple):
    """One tick as `TickScheduler.wait` returns it."""

    index: int          # grid index k: deadline == start + k * period (skipped ticks advance it)
    deadline: float     # s, on the scheduler's clock
    woke: float         # s, the clock reading that confirmed the deadline had passed
    lateness_s: float   # woke - deadline, always >= 0
    skipped_now: int    # deadlines skipped just before this tick


def ring_tail(ring: np.ndarray, written: int, n: int | None = None) -> np.ndarray:
    """The last min(n, written) values written round `ring` (all it holds for n None), in no
    particular order: what a percentile needs, without copying the whole ring."""
    size = ring.size
    m = min(size if n is None else n, written, size)
    end = written % size
    if m <= end:
        return ring[end - m:end]
    return np.concatenate((ring[:end], ring[size - (m - end):]))


def _percentiles_ms(values: np.ndarray) -> tuple[float, float]:
    if values.size == 0:
        return math.nan, math.nan
    p50, p99 = np.percentile(values, [50.0, 99.0])
    return float(p50) * 1e3, float(p99) * 1e3


def _json_num(x: float) -> float | None:
    # JSON has no NaN: "no data yet" becomes null.
    return None if not math.isfinite(x) else round(x, 6)


@dataclass(frozen=True)
class TickStats:
    """A snapshot of a scheduler's timing.

    p50/p99 are over the most recent `history` ticks (the ring buffer); max and the
    histograms cover the whole run. Times are in milliseconds; NaN means no data yet.
    """

    name: str
    period_s: float
    ticks: int
    skipped: int
    overruns: int
    early: int
    late: int  # ticks (run or skipped) at least LATE_MS late
    lateness_p50_ms: float
    lateness_p99_ms: float
    lateness_max_ms: float
    compute_p50_ms: float
    compute_p99_ms: float
    compute_max_ms: float
    hist_edges_ms: tuple[float, ...]
    lateness_hist: tuple[int, ...]
    compute_hist: tuple[int, ...]

    def as_dict(self) -> dict[str, Any]:
        """JSON-ready (no NaN or infinity: missing values are None)."""
        return {
            "name": self.name,
            "period_ms": _json_num(self.period_s * 1e3),
            "ticks": self.ticks,
            "skipped": self.skipped,
            "overruns": self.overruns,
            "early": self.early,
            "late": self.late,
            "late_threshold_ms": LATE_MS,
            "lateness_ms": {"p50": _json_num(self.lateness_p50_ms),
                            "p99": _json_num(self.lateness_p99_ms),
                            "max": _json_num(self.lateness_max_ms)},
            "compute_ms": {"p50": _json_num(self.compute_p50_ms),
                           "p99": _json_num(self.compute_p99_ms),
                           "max": _json_num(self.compute_max_ms)},
            # counts[i] is the number of ticks in [edges_ms[i], edges_ms[i+1]); the last
            # bin is open-ended.
            "histogram": {"edges_ms": list(self.hist_edges_ms),
                          "lateness": list(self.lateness_hist),
                          "compute": list(self.compute_hist)},
        }


class TickScheduler:
    """Fixed-rate ticks on absolute deadlines; see the module docstring.

    Typical use::

        sched = TickScheduler(cfg.daemon.tick_s, name="learn")
        sched.start()
        while running:
            tick = await sched.wait()
            ...             # the tick's work
            sched.done()

    `clock` must be monotonic and is the clock the deadlines live on; `sleep` is the
    awaitable used to wait (``asyncio.sleep``; injectable with a fake clock in tests).
    Not thread-safe: one task drives one scheduler.
    """

    def __init__(self, period_s: float, *, name: str = "tick",
                 clock: Callable[[], float] = time.monotonic, history: int = 65536,
                 sleep: Callable[[float], Awaitable[Any]] | None = None,
                 spin_s: float = DEFAULT_SPIN_S) -> None:
        try:
            period = float(period_s)
        except (TypeError, ValueError):
            period = math.nan
        if not (math.isfinite(period) and period > 0):
            raise ValueError(f"TickScheduler {name!r}: period_s must be a finite number > 0, "
                             f"got {period_s!r}")
        if not (isinstance(history, int) and history >= 1):
            raise ValueError(f"TickScheduler {name!r}: history must be an integer >= 1, "
                             f"got {history!r}")
        if not (math.isfinite(spin_s) and spin_s >= 0):
            raise ValueError(f"TickScheduler {name!r}: spin_s must be >= 0, got {spin_s!r}")
        self.name = name
        self._period = period
        self._clock = clock
        self._sleep = sleep if sleep is not None else asyncio.sleep
        self._busy_spin = sleep is None and clock is time.monotonic
        self._spin_s = float(spin_s)
        self._history = history
        # Preallocated rings: steady-state ticks write into these and allocate nothing that
        # grows.
        self._lateness = np.zeros(history, dtype=np.float64)
        self._compute = np.zeros(history, dtype=np.float64)
        self._lateness_hist = np.zeros(len(HIST_EDGES_MS), dtype=np.int64)
        self._compute_hist = np.zeros(len(HIST_EDGES_MS), dtype=np.int64)
        self._lat_n = 0                # lateness samples: every tick run, every tick skipped
        self._late = 0
        self._start: float | None = None
        self._next = 0                 # grid index of the next deadline
        self._cur_index = -1
        self._cur_deadline = math.nan
        self._cur_woke = math.nan
        self._pending = False          # a tick has been returned and done() not yet called
        self._ticks = 0
        self._computes = 0
        self._skipped = 0
        self._overruns = 0
        self._early = 0
        self._lateness_max = math.nan
        self._compute_max = math.nan
        self._skips_unlogged = 0
        self._last_skip_log = -math.inf

    # -- grid ------------------------------------------------------------------------------

    @property
    def period_s(self) -> float:
        return self._period

    @property
    def started(self) -> bool:
        return self._start is not None

    @property
    def start_time(self) -> float | None:
        return self._start

    def deadline(self, index: int) -> float:
        """The absolute deadline of grid index `index` (start + index * period)."""
        if self._start is None:
            raise RuntimeError(f"TickScheduler {self.name!r} has not been started")
        return self._start + index * self._period

    @property
    def next_deadline(self) -> float | None:
        return None if self._start is None else self.deadline(self._next)

    def start(self, at: float | None = None) -> None:
        """Anchor the grid: the first deadline is `at` (on `clock`), or now.

        Calling it again re-anchors the grid; the statistics are kept.
        """
        if at is not None and not math.isfinite(at):
            raise ValueError(f"TickScheduler {self.name!r}: start time must be finite, got {at!r}")
        self._start = float(self._clock() if at is None else at)
        self._next = 0
        self._pending = False

    # -- ticking ---------------------------------------------------------------------------

    async def wait(self) -> TickInfo:
        """Sleep until the next deadline (never returning before it); see the module doc."""
        if self._start is None:
            self.start()
        start = self._start
        assert start is not None
        period = self._period
        clock = self._clock
        k = self._next
        deadline = start + k * period
        now = clock()
        if k > 0 and now >= deadline:
            # Already late (the previous tick overran, or the loop stalled): yield once
            # anyway, or a tick loop that never waits would starve signals and clients.
            # (asyncio's own sleep: this is about the loop, not about time. The first tick
            # is due the moment the grid starts: it runs at once.)
            await asyncio.sleep(0)
            now = clock()
        while now < deadline:
            remaining = deadline - now
            if remaining > self._spin_s:
                # Far out: sleep until about spin_s before the deadline (timers fire early
                # or late by up to a millisecond; the loop re-checks).
                await self._sleep(remaining - self._spin_s if self._busy_spin else remaining)
            elif self._busy_spin:
                # The last stretch: a busy wait that yields to nothing, so no other callback
                # on the loop can make the tick late (at most spin_s of CPU per tick).
                while clock() < deadline:
                    pass
            else:
                await self._sleep(0)  # an injected (test) clock advances on sleep
            now = clock()

        skipped_now = 0
        if now >= start + (k + 1) * period:
            # Missed one or more whole deadlines: resynchronise on the latest passed one.
            m = int((now - start) // period)
            # Guard float rounding so that deadline(m) <= now < deadline(m + 1).
            while m > k and start + m * period > now:
                m -= 1
            while start + (m + 1) * period <= now:
                m += 1
            skipped_now = m - k
            self._record_skipped(now - (start + np.arange(k, m) * period))
            k = m
            deadline = start + k * period
            self._skipped += skipped_now
            self._log_skip(skipped_now, now)

        lateness = now - deadline
        if lateness < 0:  # impossible by construction; counted so a regression shows
            self._early += 1
        self._record_lateness(lateness)
        self._ticks += 1
        self._next = k + 1
        self._cur_index = k
        self._cur_deadline = deadline
        self._cur_woke = now
        self._pending = True
        return TickInfo(k, deadline, now, lateness, skipped_now)

    def _record_lateness(self, lateness: float) -> None:
        self._lateness[self._lat_n % self._history] = lateness
        self._lat_n += 1
        lat_ms = lateness * 1e3
        self._lateness_hist[max(0, bisect.bisect_right(HIST_EDGES_MS, lat_ms) - 1)] += 1
        if lat_ms >= LATE_MS:
            self._late += 1
        if not lateness <= self._lateness_max:  # NaN-aware: the first tick sets it
            self._lateness_max = lateness

    def _record_skipped(self, lateness: np.ndarray) -> None:
        """Skipped ticks are late by the time from their deadlines to now (`lateness`,
        oldest first). Counted in full; at most a ring's worth enters the ring."""
        n = lateness.size
        if n == 0:
            return
        tail = lateness[-self._history:]
        idx = (self._lat_n + n - tail.size + np.arange(tail.size)) % self._history
        self._lateness[idx] = tail
        self._lat_n += n
        lat_ms = lateness * 1e3
        bins = np.clip(np.searchsorted(HIST_EDGES_MS, lat_ms, side="right") - 1, 0, None)
        np.add.at(self._lateness_hist, bins, 1)
        self._late += int(np.count_nonzero(lat_ms >= LATE_MS))
        top = float(lateness.max())
        if not top <= self._lateness_max:
            self._lateness_max = top

    def done(self) -> None:
        """Mark the end of this tick's work (compute time = now - woke).

        An overrun is counted when the work ended after the next deadline. A second call
        for the same tick, or a call before any tick, does nothing.
        """
        if not self._pending:
            return
        self._pending = False
        now = self._clock()
        compute = now - self._cur_woke
        i = self._computes % self._history
        self._compute[i] = compute
        self._compute_hist[max(0, bisect.bisect_right(HIST_EDGES_MS, compute * 1e3) - 1)] += 1
        if not compute <= self._compute_max:
            self._compute_max = compute
        self._computes += 1
        if now > self._cur_deadline + self._period:
            self._overruns += 1

    def _log_skip(self, n: int, now: float) -> None:
        self._skips_unlogged += n
        if now - self._last_skip_log >= _SKIP_LOG_INTERVAL_S:
            log.warning("%s: %d tick(s) of %.1f ms skipped (late); resynchronised to the grid "
                        "(%d skipped in total)", self.name, self._skips_unlogged,
                        self._period * 1e3, self._skipped)
            self._skips_unlogged = 0
            self._last_skip_log = now

    # -- reporting -------------------------------------------------------------------------

    def recent_lateness(self, n: int) -> tuple[np.ndarray, float]:
        """The last `n` ticks' lateness [s] (unordered) and the latest one (NaN before any)."""
        last = (self._lateness[(self._lat_n - 1) % self._history] if self._lat_n
                else math.nan)
        return ring_tail(self._lateness, self._lat_n, n), float(last)

    def counters(self) -> dict[str, Any]:
        """The cheap part of `stats()`: counts and the run's worst lateness [ms]."""
        return {"ticks": self._ticks, "overruns": self._overruns, "skipped": self._skipped,
                "late": self._late, "lateness_max_ms": self._lateness_max * 1e3,
                "period_s": self._period}

    def stats(self, recent: int | None = None) -> TickStats:
        """Counters, percentiles and histograms, computed now, on demand. The percentiles are
        over the ring (the last 65,536 ticks), or over the last `recent` ticks: a full ring
        costs milliseconds, too much for a status request on the loop."""
        lat = ring_tail(self._lateness, self._lat_n, recent)
        cmp = ring_tail(self._compute, self._computes, recent)
        l50, l99 = _percentiles_ms(lat)
        c50, c99 = _percentiles_ms(cmp)
        return TickStats(
            name=self.name,
            period_s=self._period,
            ticks=self._ticks,
            skipped=self._skipped,
            overruns=self._overruns,
            early=self._early,
            late=self._late,
            lateness_p50_ms=l50,
            lateness_p99_ms=l99,
            lateness_max_ms=self._lateness_max * 1e3,
            compute_p50_ms=c50,
            compute_p99_ms=c99,
            compute_max_ms=self._compute_max * 1e3,
            hist_edges_ms=HIST_EDGES_MS,
            lateness_hist=tuple(int(c) for c in self._lateness_hist),
            compute_hist=tuple(int(c) for c in self._compute_hist),
        )
