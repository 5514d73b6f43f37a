"""EMG calibration: the per-channel normalisation file and the guided procedure that makes it.

``bento-lfd calibrate emg`` records the user at rest, then at maximum voluntary contraction
(MVC) of each muscle, and writes the levels :class:`~policy.emg.EmgNormalisation` maps to 0
and 1. The daemon loads the file (``emg.calibration``) and refuses a damaged one.

File format (version 1)
=======================

A UTF-8 JSON object with exactly these keys::

    {
      "format": "bento-lfd-emg-calibration",
      "version": 1,
      "channels": 16,                 # number of EMG columns (sensor slots 1..channels)
      "rest": [0.0102, ...],          # per slot: mean |EMG| at rest [V], >= 0
      "mvc":  [0.8731, ...],          # per slot: smoothed |EMG| at MVC [V], > rest
      "tau": 0.037,                   # smoothing factor the MVC levels were measured with
      "when": "2025-03-01T10:15:00Z", # ISO 8601 time of the calibration
      "how": {"method": "...", ...}   # how it was made (free-form JSON object)
    }

``rest`` is the mean rectified EMG over the rest recording (the smoother's steady state);
``mvc`` the ``percentile`` (default 95th) of the smoothed rectified EMG over the contraction
of the muscle the slot is on (so one spike does not set it). Slots on no muscle are filled
from the same recordings (rest as above, MVC from all contractions) so the file stays valid,
and are listed in ``how["unassigned"]``; the pipeline never reads them.

Loading checks every key and value and the caller's expectations (channel count, tau); every
failure is an :class:`EmgCalibrationError` whose message starts with the file name and names
the key or slot.

The procedure (:func:`calibrate`) is a coroutine that awaits only the EMG source's ``read()``
and the caller's ``prompt()``: no event loop of its own, no sockets. Each instruction starts
with a ``[cue NAME]`` tag (``rest``, the muscle's name, and ``relax`` when it is over), so a
program can follow the printed cues as a person follows spoken ones (the simulated person
does: ``drivers/sim/person/``).
"""

from __future__ import annotations

import datetime as _dt
import json
import math
import os
import time
from collections.abc import Awaitable, Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

import numpy as np

from policy.emg import DEFAULT_TAU, EmgNormalisation
from policy.files import write_atomic

__all__ = [
    "FORMAT",
    "VERSION",
    "EmgCalibration",
    "EmgCalibrationError",
    "calibrate",
    "calibration_document",
    "load_calibration",
    "normalisation_from_recordings",
    "parse_calibration",
    "save_calibration",
]

FORMAT = "bento-lfd-emg-calibration"
VERSION = 1
_KEYS = ("format", "version", "channels", "rest", "mvc", "tau", "when", "how")


class EmgCalibrationError(ValueError):
    """A calibration file or procedure failed; the message names the file and the problem."""


@dataclass(frozen=True)
class EmgCalibration:
    normalisation: EmgNormalisation
    tau: float
    when: str
    how: dict[str, Any] = field(default_factory=dict)

    @property
    def channels(self) -> int:
        return self.normalisation.n_channels


# -- the file -------------------------------------------------------------------------------


def calibration_document(normalisation: EmgNormalisation, *, tau: float,
                         how: Mapping[str, Any] | None = None,
                         when: str | None = None) -> dict[str, Any]:
    """The JSON object of a calibration file (see the module docstring)."""
    if when is None:
        when = _dt.datetime.now(_dt.UTC).replace(microsecond=0).isoformat().replace(
            "+00:00", "Z")
    doc = {"format": FORMAT, "version": VERSION, "channels": normalisation.n_channels,
           "rest": [float(v) for v in normalisation.rest],
           "mvc": [float(v) for v in normalisation.mvc],
           "tau": float(tau), "when": when, "how": dict(how or {})}
    parse_calibration(doc, "<new calibration>")  # never write what could not be read back
    return doc


def save_calibration(path: str | os.PathLike[str], normalisation: EmgNormalisation, *,
                     tau: float, how: Mapping[str, Any] | None = None,
                     when: str | None = None) -> None:
    """Write the calibration atomically (temporary file in the same directory, fsync,
    rename), so a reader sees the old file or the new one, never half of one."""
    p = Path(path)
    text = json.dumps(calibration_document(normalisation, tau=tau, how=how, when=when),
                      indent=2, allow_nan=False) + "\n"
    write_atomic(p, text)


def load_calibration(path: str | os.PathLike[str], *, n_channels: int | None = None,
                     tau: float | None = None) -> EmgCalibration:
    """Read and validate a calibration file; with ``n_channels``/``tau`` also check that it
    fits the pipeline it is for."""
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise EmgCalibrationError(f"{p}: no such file (make one with `bento-lfd calibrate "
                               f"emg`)") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise EmgCalibrationError(f"{p}: cannot read: {exc}") from None
    try:
        doc = json.loads(text)
    except json.JSONDecodeError as exc:
        raise EmgCalibrationError(f"{p}: not valid JSON (line {exc.lineno}, column "
                               f"{exc.colno}: {exc.msg})") from None
    cal = parse_calibration(doc, str(p))
    if n_channels is not None and cal.channels != n_channels:
        raise EmgCalibrationError(f"{p}: calibrated for {cal.channels} channels, the EMG source "
                               f"has {n_channels}")
    if tau is not None and not math.isclose(cal.tau, tau, rel_tol=1e-9, abs_tol=1e-12):
        raise EmgCalibrationError(f"{p}: calibrated with tau {cal.tau:g} but emg.tau is "
                               f"{tau:g}; the MVC levels depend on tau: recalibrate")
    return cal


def _is_number(v: Any) -> bool:
    return isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v)


def parse_calibration(doc: Any, source: str = "<document>") -> EmgCalibration:
    """Validate a decoded calibration document (every error names ``source`` and the key)."""

    def bad(msg: str) -> EmgCalibrationError:
        return EmgCalibrationError(f"{source}: {msg}")

    if not isinstance(doc, dict):
        raise bad(f"expected a JSON object, got {type(doc).__name__}")
    if doc.get("format") != FORMAT:
        raise bad(f"format: expected {FORMAT!r}, got {doc.get('format')!r} (not an EMG "
                  f"calibration file)")
    version = doc.get("version")
    if not isinstance(version, int) or isinstance(version, bool):
        raise bad(f"version: expected an integer, got {version!r}")
    if version > VERSION:
        raise bad(f"version {version} was written by a newer bento-lfd (this one reads "
                  f"version {VERSION})")
    if version != VERSION:
        raise bad(f"version: unsupported version {version}")
    for key in doc:
        if key not in _KEYS:
            raise bad(f"unknown key {key!r}")
    for key in _KEYS:
        if key not in doc:
            raise bad(f"missing key {key!r}")
    channels = doc["channels"]
    if not isinstance(channels, int) or isinstance(channels, bool) or channels < 1:
        raise bad(f"channels: expected an integer >= 1, got {channels!r}")
    levels = {}
    for key in ("rest", "mvc"):
        v = doc[key]
        if not isinstance(v, list) or len(v) != channels:
            raise bad(f"{key}: expected a list of {channels} numbers, got "
                      f"{len(v) if isinstance(v, list) else type(v).__name__}")
        for k, x in enumerate(v):
            if not _is_number(x):
                raise bad(f"{key}: slot {k + 1}: expected a finite number, got {x!r}")
        levels[key] = np.array(v, dtype=np.float64)
    for k in range(channels):
        r, m = levels["rest"][k], levels["mvc"][k]
        if r < 0:
            raise bad(f"rest: slot {k + 1}: {r!r} V is negative")
        if not m > r:
            raise bad(f"mvc: slot {k + 1}: {m!r} V must exceed the rest level {r!r} V")
    tau = doc["tau"]
    if not _is_number(tau) or not 0.0 < tau <= 1.0:
        raise bad(f"tau: expected a number in (0, 1], got {tau!r}")
    when = doc["when"]
    if not isinstance(when, str):
        raise bad(f"when: expected an ISO 8601 time string, got {when!r}")
    try:
        _dt.datetime.fromisoformat(when.replace("Z", "+00:00"))
    except ValueError:
        raise bad(f"when: {when!r} is not an ISO 8601 time") from None
    how = doc["how"]
    if not isinstance(how, dict):
        raise bad(f"how: expected a JSON object, got {type(how).__name__}")
    return EmgCalibration(EmgNormalisation(levels["rest"], levels["mvc"]), float(tau), when,
                          how)


# -- the procedure --------------------------------------------------------------------------


class _EmgSource(Protocol):
    """What calibrate() needs of an EMG driver: ``read()`` returning blocks with ``t`` (time
    of the last sample), ``rate_hz`` and ``emg`` (n, C) volts."""

    n_channels: int

    async def read(self) -> Any: ...


def _check_muscles(muscles: Mapping[str, Sequence[int]], n_channels: int) -> dict[str, list[int]]:
    out: dict[str, list[int]] = {}
    seen: dict[int, str] = {}
    if not muscles:
        raise EmgCalibrationError("calibrate: name at least one muscle and its sensor slots")
    for name, slots in muscles.items():
        if not isinstance(name, str) or not name:
            raise EmgCalibrationError(f"calibrate: muscle name {name!r} is not a name")
        s = [int(v) for v in slots]
        if not s:
            raise EmgCalibrationError(f"calibrate: {name}: no sensor slot given")
        for v in s:
            if not 1 <= v <= n_channels:
                raise EmgCalibrationError(f"calibrate: {name}: slot {v} is outside "
                                       f"1..{n_channels}")
            if v in seen:
                raise EmgCalibrationError(f"calibrate: slot {v} is listed for both "
                                       f"{seen[v]} and {name}")
            seen[v] = name
        out[name] = s
    return out


def normalisation_from_recordings(rest: np.ndarray, contractions: Mapping[str, np.ndarray],
                                  muscles: Mapping[str, Sequence[int]], *,
                                  tau: float = DEFAULT_TAU, percentile: float = 95.0,
                                  min_ratio: float = 1.5) -> tuple[EmgNormalisation, list[int]]:
    """Per-slot levels from a rest recording and one contraction recording per muscle
    (raw (n, C) volts each). Returns the normalisation and the slots on no muscle.

    A muscle's slots take their MVC from that muscle's recording; a slot whose contraction
    is not at least ``min_ratio`` × its rest level is an error naming the muscle and slot
    (a loose electrode, the wrong muscle, no effort).
    """
    rest = np.asarray(rest, dtype=np.float64)
    n_ch = rest.shape[1]
    spec = _check_muscles(muscles, n_ch)
    missing = set(spec) - set(contractions)
    if missing:
        raise EmgCalibrationError(f"calibrate: no contraction recording for {sorted(missing)}")
    rest_level = np.empty(n_ch)
    mvc_level = np.empty(n_ch)
    assigned = {s - 1: m for m, slots in spec.items() for s in slots}
    for c in range(n_ch):
        records = [contractions[assigned[c]]] if c in assigned else list(contractions.values())
        best = None
        for rec in records:
            try:
                norm = EmgNormalisation.from_recordings(rest[:, [c]], np.asarray(rec)[:, [c]],
                                                        tau, percentile)
            except ValueError:
                r = float(np.mean(np.abs(np.nan_to_num(rest[:, c]))))
                lvl = (r, r)
            else:
                lvl = (float(norm.rest[0]), float(norm.mvc[0]))
            if best is None or lvl[1] > best[1]:
                best = lvl
        assert best is not None
        r, m = best
        if c in assigned:
            if not m > r * min_ratio or m <= 0:
                raise EmgCalibrationError(
                    f"calibrate: {assigned[c]} (slot {c + 1}): the contraction level "
                    f"{m:.3g} V is not {min_ratio:g}x the rest level {r:.3g} V; check the "
                    f"electrode and contract harder, then calibrate again")
        elif not m > r:
            m = r + 1.0  # placeholder span: unused slot (often an unpaired 0.0 stream)
        rest_level[c], mvc_level[c] = r, m
    unassigned = [c + 1 for c in range(n_ch) if c not in assigned]
    return EmgNormalisation(rest_level, mvc_level), unassigned


async def _record(source: _EmgSource, seconds: float, not_before: float) -> np.ndarray:
    """Samples taken at or after ``not_before`` until ``seconds`` worth have arrived (the
    backlog buffered while the user read the prompt is skipped)."""
    parts: list[np.ndarray] = []
    have = 0
    need: int | None = None
    while need is None or have < need:
        b = await source.read()
        n = b.emg.shape[0]
        if n == 0:
            continue
        rate = float(b.rate_hz)
        if need is None:
            need = max(1, math.ceil(seconds * rate))
        times = b.t - (n - 1 - np.arange(n)) / rate
        keep = np.asarray(b.emg)[times >= not_before]
        if keep.shape[0]:
            parts.append(keep[: need - have])
            have += parts[-1].shape[0]
    return np.concatenate(parts)


async def calibrate(emg_driver: _EmgSource, muscles: Mapping[str, Sequence[int]],
                    seconds: float, prompt: Callable[[str], Awaitable[None]], *,
                    tau: float = DEFAULT_TAU, percentile: float = 95.0,
                    settle_s: float = 0.5, min_ratio: float = 1.5,
                    clock: Callable[[], float] = time.monotonic,
                    report: dict[str, Any] | None = None,
                    announce: Callable[[str], None] | None = None) -> EmgNormalisation:
    """The guided calibration: rest, then a maximum contraction of each muscle in turn.

    ``muscles`` maps a muscle name to its sensor slots (1-based), e.g. ``{"biceps": [1, 2],
    "triceps": [3, 4]}``. Before each recording ``prompt(text)`` is awaited (it shows the
    instruction and returns when the user is ready); recording starts ``settle_s`` later and
    lasts ``seconds``. ``announce(text)``, if given, is told what needs no answer (the final
    ``[cue relax]``). The driver must be connected. If ``report`` is a dict it is filled with
    the details for the file's ``how``. Raises :class:`EmgCalibrationError` if a muscle's
    contraction does not stand out from rest; device errors propagate.
    """
    if not (math.isfinite(seconds) and seconds > 0):
        raise EmgCalibrationError(f"calibrate: seconds must be > 0, got {seconds!r}")
    spec = _check_muscles(muscles, int(emg_driver.n_channels))
    await prompt(f"[cue rest] Relax both arms completely and keep still for {seconds:g} s "
                 f"(rest).")
    rest = await _record(emg_driver, seconds, clock() + settle_s)
    contractions: dict[str, np.ndarray] = {}
    for name, slots in spec.items():
        await prompt(f"[cue {name}] Contract your {name} as hard as you can and hold it for "
                     f"{seconds:g} s (maximum voluntary contraction; sensor slot(s) "
                     f"{', '.join(map(str, slots))}).")
        contractions[name] = await _record(emg_driver, seconds, clock() + settle_s)
    if announce is not None:
        announce("[cue relax] Recorded: relax.")
    norm, unassigned = normalisation_from_recordings(rest, contractions, spec, tau=tau,
                                                     percentile=percentile,
                                                     min_ratio=min_ratio)
    if report is not None:
        report.update({
            "method": "rest, then maximum voluntary contraction of each muscle",
            "seconds": float(seconds), "settle_s": float(settle_s),
            "percentile": float(percentile), "min_ratio": float(min_ratio),
            "muscles": {m: list(s) for m, s in spec.items()},
            "unassigned": unassigned, "samples": int(rest.shape[0]),
        })
    return norm
