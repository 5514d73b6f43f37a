"""The single safety gate between every producer of velocity commands and the arm driver.

Pure numpy, no asyncio, no I/O: `SafetyGate.gate` takes the commanded joint velocities,
the measured positions and the watchdog inputs, and returns commands that are safe to
send, with a reason flag per joint. Its rules hold for any input (NaN, infinities, huge
values, NaN positions, negative or NaN ages):

1. a non-finite command becomes 0 (NONFINITE);
2. every command is clamped to +-vmax (VELOCITY_CLAMP);
3. optional rate limit: |out - previous out| <= max_accel * tick_s (RATE);
4. joint limits: no command drives past a limit within the coming tick,
   ``min(0, (lo - pos)/tick_s) <= v <= max(0, (hi - pos)/tick_s)`` (LIMIT); a joint
   outside its limits may only move back inside; a non-finite position stops that joint
   (POSITION_UNKNOWN);
5. watchdogs: stale EMG stops the elbow when it is EMG-driven (STALE_EMG); stale arm
   feedback stops every joint (STALE_ARM); a latched fault stops every joint (FAULT).

Rules 4 and 5 (and the NONFINITE zero) are applied after the rate limit, so a stop or a
limit is never delayed by it. An age is stale when it is above its threshold, not
finite, or more negative than minus the threshold. A slightly negative age is benign (the
caller read its clock just before a sample arrived); a timestamp further in the future
than the threshold cannot come from the same monotonic clock, and a watchdog fed by it
must fail safe rather than count it fresh forever.

`FaultLatch` collects device faults; its `faulted` property feeds the gate's `faulted`.
"""

from __future__ import annotations

import enum
import logging
import math
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

log = logging.getLogger(__name__)

ELBOW = "elbow"


class Reason(enum.IntFlag):
    """Why the gate changed a joint's command (several may apply)."""

    NONE = 0
    NONFINITE = enum.auto()         # the command was NaN or infinite -> 0
    VELOCITY_CLAMP = enum.auto()    # |command| > vmax -> +-vmax
    LIMIT = enum.auto()             # would pass a position limit within the tick -> reduced
    RATE = enum.auto()              # changed faster than max_accel allows -> limited
    STALE_EMG = enum.auto()         # EMG stale: EMG-driven elbow -> 0
    STALE_ARM = enum.auto()         # arm feedback stale -> every joint 0
    FAULT = enum.auto()             # a latched device fault -> every joint 0
    POSITION_UNKNOWN = enum.auto()  # the joint's position is not finite -> 0


#: Reasons that force a joint to exactly zero.
STOP_REASONS = (Reason.NONFINITE | Reason.STALE_EMG | Reason.STALE_ARM | Reason.FAULT
                | Reason.POSITION_UNKNOWN)


def _flat_or_none(value: Any) -> np.ndarray | None:
    """`value` as a flat float64 copy; None for a scalar."""
    return np.array(value, dtype=np.float64).reshape(-1) if np.ndim(value) else None


def _vector(name: str, value: Any, n: int | None = None) -> np.ndarray:
    a = _flat_or_none(value)
    if a is None or (n is not None and a.shape != (n,)):
        raise ValueError(f"GateLimits.{name}: must be a vector of {n} numbers, got {value!r}")
    if not np.all(np.isfinite(a)):
        raise ValueError(f"GateLimits.{name}: every element must be finite, got {value!r}")
    a.setflags(write=False)
    return a


def _positive_scalar(name: str, value: Any) -> float:
    v = float(value)
    if not (math.isfinite(v) and v > 0):
        raise ValueError(f"GateLimits.{name}: must be a finite number > 0, got {value!r}")
    return v


@dataclass(frozen=True, eq=False)
class GateLimits:
    """What the gate enforces; validated on construction (arrays become read-only copies)."""

    joints: tuple[str, ...]          # gate order: commands/positions arrays use it
    lo: np.ndarray                   # lower position limits, rad
    hi: np.ndarray                   # upper position limits, rad
    vmax: np.ndarray                 # velocity bound per joint, rad/s, > 0
    tick_s: float                    # how long a command is in force, s
    emg_stale_s: float
    arm_stale_s: float
    max_accel: np.ndarray | None = None  # rate limit, rad/s^2; None = off
    elbow_index: int | None = field(init=False, default=None)

    def __post_init__(self) -> None:
        joints = tuple(str(j) for j in self.joints)
        if not joints or len(set(joints)) != len(joints):
            raise ValueError(f"GateLimits.joints: must be distinct names, got {self.joints!r}")
        n = len(joints)
        lo = _vector("lo", self.lo, n)
        hi = _vector("hi", self.hi, n)
        if not np.all(lo < hi):
            raise ValueError(f"GateLimits: every lo must be < hi (lo={lo}, hi={hi})")
        vmax = _vector("vmax", self.vmax, n)
        if not np.all(vmax > 0):
            raise ValueError(f"GateLimits.vmax: every element must be > 0, got {vmax}")
        accel = None
        if self.max_accel is not None:
            accel = _vector("max_accel", np.broadcast_to(self.max_accel, (n,)), n)
            if not np.all(accel > 0):
                raise ValueError(f"GateLimits.max_accel: every element must be > 0, got {accel}")
        s = object.__setattr__
        s(self, "joints", joints)
        s(self, "lo", lo)
        s(self, "hi", hi)
        s(self, "vmax", vmax)
        s(self, "max_accel", accel)
        for name in ("tick_s", "emg_stale_s", "arm_stale_s"):
            s(self, name, _positive_scalar(name, getattr(self, name)))
        s(self, "elbow_index", joints.index(ELBOW) if ELBOW in joints else None)

    @classmethod
    def from_config(cls, cfg: Any, *, max_accel: Any = None) -> GateLimits:
        """Limits from a `daemon.config.Config`, joints in `[arm.joints]` order.

        vmax is min([safety] max_velocity, the joint's max_velocity). The configuration has
        no acceleration key yet: pass `max_accel` (rad/s^2, scalar or per joint) to enable
        the rate limit.
        """
        joints = tuple(cfg.arm.joints.names())
        limits = [cfg.joint_limits(j) for j in joints]
        return cls(
            joints=joints,
            lo=np.array([lo for lo, _ in limits], dtype=np.float64),
            hi=np.array([hi for _, hi in limits], dtype=np.float64),
            vmax=np.array([cfg.velocity_bound(j) for j in joints], dtype=np.float64),
            tick_s=cfg.daemon.tick_s,
            emg_stale_s=cfg.safety.emg_stale_s,
            arm_stale_s=cfg.safety.arm_stale_s,
            max_accel=max_accel,
        )


@dataclass(frozen=True, eq=False)
class GateResult:
    """A gated command. `out` is read-only: nothing may change it between gate and driver."""

    out: np.ndarray                  # (N,) float64, finite, safe to send
    reasons: tuple[Reason, ...]      # per joint, in gate order
    any_stop: bool                   # some joint was forced to 0 by a STOP_REASONS reason

    def reason(self, joint_index: int) -> Reason:
        return self.reasons[joint_index]

    def summary(self, joints: tuple[str, ...]) -> dict[str, str]:
        """{joint: "LIMIT|RATE"} for the joints the gate changed (for logs and status)."""
        return {j: _reason_text(r) for j, r in zip(joints, self.reasons, strict=True) if r}


def _reason_text(r: Reason) -> str:
    return "|".join(m.name for m in Reason if m and m in r and m.name)


def _fresh(age: Any, limit: float) -> bool:
    try:
        a = float(age)
    except (TypeError, ValueError):
        return False
    return -limit <= a <= limit  # False for NaN, +-inf and timestamps from the future


def _require_joint_shape(what: str, a: np.ndarray | None, value: Any,
                         joints: tuple[str, ...]) -> None:
    n = len(joints)
    if a is None or a.shape != (n,):
        raise ValueError(f"SafetyGate: {what} must have shape ({n},) for joints "
                         f"{joints}, got {np.shape(value)}")


def _stop_if_stale_or_faulted(v: np.ndarray, flags: np.ndarray, lim: GateLimits,
                              arm_age_s: float, emg_age_s: float, faulted: bool,
                              elbow_from_emg: bool) -> None:
    """Rule 5, in place: stale EMG stops an EMG-driven elbow; stale arm feedback or a
    latched fault stops every joint."""
    if elbow_from_emg and lim.elbow_index is not None and not _fresh(emg_age_s,
                                                                     lim.emg_stale_s):
        v[lim.elbow_index] = 0.0
        flags[lim.elbow_index] |= Reason.STALE_EMG
    if not _fresh(arm_age_s, lim.arm_stale_s):
        v[:] = 0.0
        flags |= Reason.STALE_ARM
    if bool(faulted):
        v[:] = 0.0
        flags |= Reason.FAULT


class SafetyGate:
    """Applies `GateLimits` to every command; keeps the previous output for the rate limit."""

    def __init__(self, limits: GateLimits) -> None:
        if not isinstance(limits, GateLimits):
            raise TypeError(f"SafetyGate needs GateLimits, got {type(limits).__name__}")
        # The arm is assumed at rest at start-up and after reset(): the rate limit ramps
        # from zero.
        self._prev = np.zeros(len(limits.joints), dtype=np.float64)
        self.limits = limits

    @property
    def limits(self) -> GateLimits:
        return self._limits

    @limits.setter
    def limits(self, limits: GateLimits) -> None:
        """Swap the limits (configuration reload); takes effect from the next gate() call.

        The previous output is kept for the rate limit when the joints are unchanged, and
        reset to rest when they differ.
        """
        if not isinstance(limits, GateLimits):
            raise TypeError(f"SafetyGate needs GateLimits, got {type(limits).__name__}")
        old = getattr(self, "_limits", None)
        with np.errstate(all="ignore"):  # tiny limits may underflow; harmless
            dv = None if limits.max_accel is None else limits.max_accel * limits.tick_s
            mid = 0.5 * (limits.lo + limits.hi)  # stand-in for unknown positions
        if old is not None and old.joints != limits.joints:
            self._prev = np.zeros(len(limits.joints), dtype=np.float64)
        self._limits, self._dv, self._mid = limits, dv, mid

    @property
    def previous(self) -> np.ndarray:
        """The last output (zeros before the first command or after reset())."""
        return self._prev.copy()

    def reset(self) -> None:
        """Forget the previous output (rate limit ramps from rest again)."""
        self._prev[:] = 0.0

    def gate(self, commands: Any, positions: Any, *, arm_age_s: float, emg_age_s: float,
             faulted: bool, elbow_from_emg: bool = True) -> GateResult:
        """Return commands that are safe to send; see the module docstring for the rules.

        commands, positions: (N,) in `limits.joints` order (rad/s, rad). A wrong shape or a
        non-numeric value is a programming error (ValueError/TypeError), never a motion.
        """
        lim = self._limits
        cmd, pos = _flat_or_none(commands), _flat_or_none(positions)
        _require_joint_shape("commands", cmd, commands, lim.joints)
        _require_joint_shape("positions", pos, positions, lim.joints)
        flags = np.zeros(len(lim.joints), dtype=np.int64)

        # 1. NaN/inf -> 0.
        nonfinite = ~np.isfinite(cmd)
        v = np.where(nonfinite, 0.0, cmd)
        flags[nonfinite] |= Reason.NONFINITE

        # 2. Velocity bound.
        clamped = np.clip(v, -lim.vmax, lim.vmax)
        flags[clamped != v] |= Reason.VELOCITY_CLAMP
        v = clamped

        # 3. Rate limit, before the limits and stops so those always win over it.
        if self._dv is not None:
            limited = np.clip(v, self._prev - self._dv, self._prev + self._dv)
            flags[limited != v] |= Reason.RATE
            v = limited
        v[nonfinite] = 0.0  # a broken producer stops now, not after a ramp

        # 4. Position limits: the distance to each limit bounds the velocity for one tick.
        unknown = ~np.isfinite(pos)
        p = np.where(unknown, self._mid, pos)
        with np.errstate(all="ignore"):  # huge |pos| -> +-inf bounds; underflow: both fine
            up = np.maximum(0.0, (lim.hi - p) / lim.tick_s)
            down = np.minimum(0.0, (lim.lo - p) / lim.tick_s)
        bounded = np.clip(v, down, up)
        flags[bounded != v] |= Reason.LIMIT
        v = bounded
        v[unknown] = 0.0
        flags[unknown] |= Reason.POSITION_UNKNOWN

        # 5. Watchdogs and faults.
        _stop_if_stale_or_faulted(v, flags, lim, arm_age_s, emg_age_s, faulted, elbow_from_emg)

        v += 0.0  # -0.0 -> 0.0, so a stop is a plain zero everywhere
        self._prev[:] = v
        v.setflags(write=False)
        any_stop = bool(np.any(flags & int(STOP_REASONS)))
        return GateResult(out=v, reasons=tuple(Reason(int(f)) for f in flags),
                          any_stop=any_stop)


# -- faults ----------------------------------------------------------------------------------


@dataclass
class _Fault:
    source: str
    kind: str
    message: str
    active: bool | Callable[[], bool]
    first_t: float
    last_t: float
    count: int = 1
    latched: bool = True

    def still_active(self) -> bool:
        if callable(self.active):
            try:
                return bool(self.active())
            except Exception:  # a broken check must not clear a fault
                log.exception("fault %s/%s: the condition check failed; keeping it latched",
                              self.source, self.kind)
                return True
        return bool(self.active)


class FaultLatch:
    """Latched device faults: motion stays stopped until every fault is cleared.

    A fault is keyed by (source, kind), e.g. ("arm", "overheat"). `raise_fault` latches
    it; `active` says whether the condition is still present — a flag (update it with
    another `raise_fault` or with `condition_cleared`) or a callable that answers when
    `clear()` asks. `clear()` (an operator's or the controller's decision) unlatches only
    the faults whose condition has gone; a device that is still faulty stays latched.
    Thread-safe: drivers may report from their own threads.
    """

    def __init__(self, clock: Callable[[], float] = time.monotonic) -> None:
        self._clock = clock
        self._faults: dict[tuple[str, str], _Fault] = {}
        self._lock = threading.Lock()

    def raise_fault(self, source: str, kind: str, message: str, *,
                    active: bool | Callable[[], bool] = True) -> None:
        """Latch (or re-latch) a fault; repeated reports only bump `count` and `last_t`."""
        now = self._clock()
        key = (str(source), str(kind))
        with self._lock:
            f = self._faults.get(key)
            if f is None:
                self._faults[key] = _Fault(key[0], key[1], message, active, now, now)
                newly = True
            else:
                newly = not f.latched
                f.message = message
                f.active = active
                f.last_t = now
                f.count += 1
                f.latched = True
        if newly:  # log the transition, not every repeat at tick rate
            log.warning("fault latched: %s %s: %s (motion stopped until cleared)",
                        key[0], key[1], message)

    def condition_cleared(self, source: str, kind: str) -> None:
        """The device reports the condition gone; the fault stays latched until `clear()`."""
        with self._lock:
            f = self._faults.get((source, kind))
            if f is not None:
                f.active = False

    def clear(self) -> list[tuple[str, str]]:
        """Unlatch every fault whose condition has gone; return the (source, kind) cleared."""
        with self._lock:
            latched = [(key, f, f.count) for key, f in self._faults.items() if f.latched]
        # Condition callables run outside the lock (they may query a driver, or this latch).
        gone = [(key, f, count) for key, f, count in latched if not f.still_active()]
        cleared: list[tuple[str, str]] = []
        with self._lock:
            for key, f, count in gone:
                if f.count == count and f.latched:  # not re-raised while we were checking
                    f.latched = False
                    cleared.append(key)
        for source, kind in cleared:
            log.info("fault cleared: %s %s", source, kind)
        kept = [f"{k[0]} {k[1]}" for k, _f, _c in latched if k not in cleared]
        if kept:
            log.warning("fault(s) still present, not cleared: %s", ", ".join(kept))
        return cleared

    @property
    def faulted(self) -> bool:
        with self._lock:
            return any(f.latched for f in self._faults.values())

    @property
    def faults(self) -> list[dict[str, Any]]:
        """Every fault seen (latched or cleared), JSON-ready, in the order first raised."""
        with self._lock:
            rows = [{"source": f.source, "kind": f.kind, "message": f.message,
                     "latched": f.latched, "count": f.count, "first_t": f.first_t,
                     "last_t": f.last_t} for f in self._faults.values()]
            items = list(self._faults.values())
        for row, f in zip(rows, items, strict=True):
            row["active"] = f.still_active()  # outside the lock, like clear()
        return rows
