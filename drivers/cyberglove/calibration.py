"""CyberGlove calibration: per-sensor linear raw → radians, its JSON file, and the guided fit.

Each sensor ``i`` maps its raw byte (1..254) to a joint angle by ::

    angle_i = gain_i · raw_i + offset_i            [rad]; gain in rad per count

(the usual CyberGlove calibration, reference §B.5; gains of about ±0.4–0.7°/count, negative
for sensors that bend the other way). Angles follow the sign conventions of the virtual person
(``drivers/sim/person/virtual_person.py``): flexion > 0, wrist pitch > 0 is flexion,
abduction > 0 spreads.

File format (JSON)
------------------
::

    {
      "format": "bento-lfd.cyberglove-calibration",
      "version": 1,
      "hand": "right",                          # optional: "right", "left" or null
      "note": "free text",                      # optional
      "sensors": [                              # 18 or 22 entries, in record order
        {"name": "thumb_roll", "gain": -0.0065, "offset": 1.3},
        ...
      ]
    }

``sensors`` lists every sensor of an 18- or 22-sensor glove in CyberGlove record order with
its name (``protocol.SENSORS_18`` / ``SENSORS_22``), so a file written for the other glove
size, or with sensors swapped, is refused. A 22-sensor file also serves an 18-sensor glove
(its sensors are picked by name); an 18-sensor file cannot serve a 22-sensor glove. Gains must
be finite, non-zero and at most 1 rad/count; offsets finite. Unknown keys are errors. Every
problem raises :class:`GloveCalibrationError` naming the file and the problem.
:meth:`Calibration.to_json` gives a file's content; whoever writes it (``bento-lfd calibrate
glove`` writes it atomically) checks it with :func:`check_saved`.

The shipped default (``default_calibration.json`` beside this module, 22 sensors) is a
plausible generic glove, not anyone's hand: it spans each joint's range of motion within the
254 counts, and the glove simulator makes its raw bytes through its inverse.

Guided calibration
------------------
:func:`calibrate` asks the wearer for a series of poses (:data:`DEFAULT_POSES`: a neutral flat
hand, a fist, wrist flexed and extended, radial and ulnar deviation, spread fingers, thumb
across the palm), records each for ``hold_s`` after a short settle, refuses a pose held
unsteadily, and fits each sensor's gain and offset by least squares over the poses that give
it a nominal angle. A sensor seen in one pose only keeps its base gain and gets its offset from
that pose; a sensor seen in no pose keeps the base calibration.
"""

from __future__ import annotations

import dataclasses
import importlib.resources
import json
import math
import os
import time
from collections.abc import Awaitable, Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol

import numpy as np

from .protocol import SENSORS_18, SENSORS_22, sensor_names

__all__ = [
    "DEFAULT_POSES",
    "FORMAT",
    "MAX_GAIN",
    "Calibration",
    "CalibrationPose",
    "GloveCalibrationError",
    "calibrate",
    "check_saved",
    "default_calibration",
    "load_calibration",
]

FORMAT = "bento-lfd.cyberglove-calibration"
VERSION = 1
MAX_GAIN = 1.0  # rad per count: far beyond any real sensor, catches a degree/radian mix-up
DEFAULT_FILE = "default_calibration.json"
_KEYS = {"format", "version", "hand", "note", "sensors"}
_SENSOR_KEYS = {"name", "gain", "offset"}


class GloveCalibrationError(ValueError):
    """A calibration file or fit is unusable; the message names the file and the problem."""


def _ro(a: np.ndarray) -> np.ndarray:
    a = np.array(a, dtype=np.float64)
    a.setflags(write=False)
    return a


@dataclass(frozen=True, eq=False)
class Calibration:
    """Per-sensor linear calibration, ``angle = gain · raw + offset`` (rad)."""

    names: tuple[str, ...]
    gain: np.ndarray
    offset: np.ndarray
    hand: str | None = None
    note: str = ""
    source: str = "<memory>"

    def __post_init__(self) -> None:
        names = tuple(self.names)
        gain, offset = _ro(self.gain), _ro(self.offset)
        where = self.source
        if names not in (SENSORS_18, SENSORS_22):
            raise GloveCalibrationError(f"{where}: sensors must be the 18 or 22 CyberGlove sensors "
                                        f"in record order, got {list(names)}")
        if gain.shape != (len(names),) or offset.shape != (len(names),):
            raise GloveCalibrationError(f"{where}: need {len(names)} gains and offsets, got "
                                        f"{gain.shape} and {offset.shape}")
        for i, name in enumerate(names):
            _check_pair(where, i, name, gain[i], offset[i])
        if self.hand not in (None, "right", "left"):
            raise GloveCalibrationError(f"{where}: hand must be \"right\", \"left\" or null, "
                                        f"got {self.hand!r}")
        object.__setattr__(self, "names", names)
        object.__setattr__(self, "gain", gain)
        object.__setattr__(self, "offset", offset)

    @property
    def n_sensors(self) -> int:
        return len(self.names)

    def apply(self, raw: np.ndarray | Sequence[int]) -> np.ndarray:
        """Angles [rad] of raw bytes, shape (..., n_sensors)."""
        return self.gain * np.asarray(raw, dtype=np.float64) + self.offset

    def inverse(self, angles: np.ndarray) -> np.ndarray:
        """The raw bytes (uint8, 1..254) that come closest to ``angles`` (..., n_sensors)."""
        raw = np.rint((np.asarray(angles, dtype=np.float64) - self.offset) / self.gain)
        return np.clip(raw, 1, 254).astype(np.uint8)

    def span(self) -> tuple[np.ndarray, np.ndarray]:
        """(lowest, highest) angle each sensor can report (raw 1..254)."""
        a, b = self.apply(np.ones(self.n_sensors)), self.apply(np.full(self.n_sensors, 254))
        return np.minimum(a, b), np.maximum(a, b)

    def accuracy(self, sensors: Sequence[int] | None = None) -> float:
        """Worst quantisation error [rad] (half a count) over ``sensors`` (default all)."""
        g = np.abs(self.gain if sensors is None else self.gain[list(sensors)])
        return float(g.max() / 2.0)

    def for_sensors(self, n_sensors: int) -> Calibration:
        """This calibration for a glove of ``n_sensors`` (a 22-sensor one serves 18)."""
        if n_sensors == self.n_sensors:
            return self
        want = sensor_names(n_sensors)
        if not set(want) <= set(self.names):
            raise GloveCalibrationError(f"{self.source}: calibrates {self.n_sensors} sensors, the "
                                        f"glove sends {n_sensors}")
        idx = [self.names.index(n) for n in want]
        return Calibration(want, self.gain[idx], self.offset[idx], self.hand, self.note,
                           self.source)

    def to_dict(self) -> dict[str, Any]:
        return {
            "format": FORMAT, "version": VERSION, "hand": self.hand, "note": self.note,
            "sensors": [{"name": n, "gain": float(g), "offset": float(o)}
                        for n, g, o in zip(self.names, self.gain, self.offset, strict=True)],
        }

    def to_json(self) -> str:
        """The calibration file's content (see the module docstring); check the written file
        with :func:`check_saved`."""
        return json.dumps(self.to_dict(), indent=2) + "\n"


def _check_pair(where: str, i: int, name: str, gain: float, offset: float) -> None:
    if not math.isfinite(gain):
        raise GloveCalibrationError(f"{where}: sensor {i} ({name}): gain must be finite, "
                                    f"got {gain}")
    if not math.isfinite(offset):
        raise GloveCalibrationError(f"{where}: sensor {i} ({name}): offset must be finite, "
                                    f"got {offset}")
    if gain == 0:
        raise GloveCalibrationError(f"{where}: sensor {i} ({name}): gain is 0 (every raw value "
                                    f"would give one angle)")
    if abs(gain) > MAX_GAIN:
        raise GloveCalibrationError(f"{where}: sensor {i} ({name}): |gain| {abs(gain):g} rad/count "
                                    f"exceeds {MAX_GAIN:g} (degrees instead of radians?)")


def _number(where: str, v: Any) -> float:
    if isinstance(v, bool) or not isinstance(v, int | float):
        raise GloveCalibrationError(f"{where}: must be a number, got {v!r}")
    return float(v)


def from_dict(data: Any, source: str) -> Calibration:
    """Validate a parsed calibration document."""
    if not isinstance(data, dict):
        raise GloveCalibrationError(f"{source}: the top level must be a JSON object")
    unknown = sorted(set(data) - _KEYS)
    if unknown:
        raise GloveCalibrationError(f"{source}: unknown key(s) {unknown}; expected {sorted(_KEYS)}")
    if data.get("format") != FORMAT:
        raise GloveCalibrationError(f"{source}: \"format\" must be {FORMAT!r}, "
                                    f"got {data.get('format')!r}")
    if data.get("version") != VERSION:
        raise GloveCalibrationError(f"{source}: \"version\" must be {VERSION}, "
                                    f"got {data.get('version')!r}")
    note = data.get("note", "")
    if not isinstance(note, str):
        raise GloveCalibrationError(f"{source}: \"note\" must be a string")
    sensors = data.get("sensors")
    if not isinstance(sensors, list):
        raise GloveCalibrationError(f"{source}: \"sensors\" must be a list of 18 or 22 sensors")
    if len(sensors) not in (18, 22):
        raise GloveCalibrationError(f"{source}: \"sensors\" has {len(sensors)} entries; a "
                                    f"CyberGlove has 18 or 22 sensors")
    want = sensor_names(len(sensors))
    gains, offsets = [], []
    for i, s in enumerate(sensors):
        where = f"{source}: sensors[{i}]"
        if not isinstance(s, dict):
            raise GloveCalibrationError(f"{where}: must be an object with name, gain, offset")
        missing = sorted(_SENSOR_KEYS - set(s))
        extra = sorted(set(s) - _SENSOR_KEYS)
        if missing or extra:
            raise GloveCalibrationError(f"{where}: " + "; ".join(
                ([f"missing {missing}"] if missing else [])
                + ([f"unknown key(s) {extra}"] if extra else [])))
        if s["name"] != want[i]:
            raise GloveCalibrationError(f"{where}: name is {s['name']!r}, but sensor {i} of a "
                                        f"{len(sensors)}-sensor glove is {want[i]!r}")
        gains.append(_number(f"{where}.gain", s["gain"]))
        offsets.append(_number(f"{where}.offset", s["offset"]))
    return Calibration(want, np.array(gains), np.array(offsets), data.get("hand"), note,
                       source)


def default_calibration(n_sensors: int = 22) -> Calibration:
    """The shipped default calibration (package data), for ``n_sensors``."""
    ref = importlib.resources.files(__package__).joinpath(DEFAULT_FILE)
    source = f"{__package__}/{DEFAULT_FILE}"
    try:
        data = json.loads(ref.read_text(encoding="utf-8"))
    except (OSError, json.JSONDecodeError) as exc:  # a broken install
        raise GloveCalibrationError(f"{source}: cannot read the shipped default: {exc}") from exc
    return from_dict(data, source).for_sensors(n_sensors)


def load_calibration(path: str | os.PathLike[str] | None,
                     n_sensors: int) -> Calibration:
    """The calibration in ``path`` (None or "" → the shipped default) for ``n_sensors``."""
    if path is None or str(path) == "":
        return default_calibration(n_sensors)
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise GloveCalibrationError(f"{p}: glove calibration file not found") from None
    except IsADirectoryError:
        raise GloveCalibrationError(f"{p}: is a directory, not a calibration file") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise GloveCalibrationError(f"{p}: cannot read the calibration file: {exc}") from exc
    try:
        data = json.loads(text, parse_constant=_reject_constant)
    except json.JSONDecodeError as exc:
        raise GloveCalibrationError(f"{p}: not valid JSON: {exc.msg} at line {exc.lineno} "
                                    f"column {exc.colno}") from None
    except ValueError as exc:
        raise GloveCalibrationError(f"{p}: {exc}") from None
    return from_dict(data, str(p)).for_sensors(n_sensors)


def check_saved(path: str | os.PathLike[str], cal: Calibration) -> None:
    """Check that the file at ``path``, written from ``cal.to_json()``, loads back for
    ``cal``'s glove (GloveCalibrationError if not: a truncated or foreign file)."""
    load_calibration(path, cal.n_sensors)


def _reject_constant(name: str) -> float:
    raise ValueError(f"{name} is not a finite number (JSON has no NaN or Infinity)")


# -- guided calibration ------------------------------------------------------------------------


@dataclass(frozen=True)
class CalibrationPose:
    """A pose the wearer holds: what to tell them and the nominal angle [rad] of each sensor
    the pose defines (by name; the others are not used from this pose)."""

    name: str
    instruction: str
    angles: Mapping[str, float]


_FINGERS = ("index", "middle", "ring", "pinky")
_DEG = math.pi / 180.0

#: The default sequence (nominal angles of an average adult hand).
DEFAULT_POSES: tuple[CalibrationPose, ...] = (
    CalibrationPose("neutral", "Lay the hand flat, fingers straight and together, thumb "
                    "alongside the index finger, wrist straight.",
                    {n: 0.0 for n in SENSORS_22}),
    CalibrationPose("fist", "Make a firm fist with the thumb outside, wrist straight.",
                    {**{f"{f}_mcp": 90 * _DEG for f in _FINGERS},
                     **{f"{f}_pip": 100 * _DEG for f in _FINGERS},
                     **{f"{f}_dip": 60 * _DEG for f in _FINGERS},
                     "wrist_pitch": 0.0, "wrist_yaw": 0.0}),
    CalibrationPose("wrist_flexed", "Open hand; bend the wrist down (flexion) about 60°.",
                    {"wrist_pitch": 60 * _DEG}),
    CalibrationPose("wrist_extended", "Open hand; bend the wrist up (extension) about 60°.",
                    {"wrist_pitch": -60 * _DEG}),
    CalibrationPose("wrist_radial", "Wrist straight; tilt the hand toward the thumb side "
                    "about 20°.", {"wrist_yaw": 20 * _DEG}),
    CalibrationPose("wrist_ulnar", "Wrist straight; tilt the hand toward the little-finger "
                    "side about 30°.", {"wrist_yaw": -30 * _DEG}),
    CalibrationPose("spread", "Hand flat; spread the fingers and thumb as wide as they go.",
                    {"thumb_abduction": 50 * _DEG, "middle_index_abduction": 20 * _DEG,
                     "ring_middle_abduction": 15 * _DEG, "pinky_ring_abduction": 20 * _DEG}),
    CalibrationPose("thumb_across", "Touch the tip of the thumb to the base of the little "
                    "finger; cup the palm.",
                    {"thumb_roll": 70 * _DEG, "thumb_mcp": 40 * _DEG, "thumb_ip": 30 * _DEG,
                     "palm_arch": 30 * _DEG}),
)


class _RawSource(Protocol):
    n_sensors: int

    async def read(self) -> Any: ...


Prompt = Callable[[CalibrationPose], Awaitable[None]]


async def _hold(glove: _RawSource, hold_s: float, settle_s: float,
                clock: Callable[[], float]) -> np.ndarray:
    """Raw records (k, n) from ``settle_s`` after now for ``hold_s``."""
    t0 = clock() + settle_s
    rows: list[np.ndarray] = []
    while True:
        rec = await glove.read()
        if rec.t < t0:
            continue  # backlog from while the wearer was getting ready, and the settle
        if rec.t > t0 + hold_s and rows:
            return np.array(rows, dtype=np.float64)
        rows.append(np.asarray(rec.raw, dtype=np.float64))


async def calibrate(glove: _RawSource, poses: Sequence[CalibrationPose], prompt: Prompt, *,
                    base: Calibration | None = None, hold_s: float = 2.0,
                    settle_s: float = 0.5, max_std_counts: float = 3.0, retries: int = 2,
                    min_span_counts: float = 5.0,
                    clock: Callable[[], float] | None = None) -> Calibration:
    """Guided calibration of a connected, streaming ``glove`` (its records' ``raw`` bytes).

    For each pose: ``await prompt(pose)`` (returns when the wearer holds it), ignore
    ``settle_s``, record ``hold_s``; a pose whose raw values wobble more than
    ``max_std_counts`` (standard deviation) on a sensor it defines is asked again (with a note
    in the instruction) up to ``retries`` times, then fails. Gains and offsets are fitted per
    sensor (see the module docstring); a sensor whose poses differ by less than
    ``min_span_counts`` fails (the glove does not sense that joint: badly worn or broken).
    ``base`` (default: the shipped default) supplies what the poses do not determine.
    """
    clock = clock or time.monotonic
    n = int(glove.n_sensors)
    names = sensor_names(n)
    base = (base or default_calibration(n)).for_sensors(n)
    if not poses:
        raise GloveCalibrationError("calibrate: no poses given")
    for pose in poses:
        unknown = sorted(set(pose.angles) - set(SENSORS_22))
        if unknown:
            raise GloveCalibrationError(f"calibrate: pose {pose.name!r} names unknown "
                                        f"sensor(s) {unknown}")
    points: list[list[tuple[float, float]]] = [[] for _ in names]
    for pose in poses:
        mean = await _held_still(glove, pose, prompt, names, hold_s, settle_s,
                                 max_std_counts, retries, clock)
        for i, s in enumerate(names):
            if s in pose.angles:
                points[i].append((float(mean[i]), float(pose.angles[s])))
    gain, offset, fitted = _fit(points, names, base, min_span_counts)
    note = (f"fitted by calibrate() from poses {[p.name for p in poses]}; gains fitted for "
            f"{len(fitted)} sensors, offsets only for the rest")
    try:
        return Calibration(names, gain, offset, base.hand, note, "<calibrate>")
    except GloveCalibrationError as exc:
        raise GloveCalibrationError(f"calibrate: the fit is unusable: {exc}") from None


async def _held_still(glove: _RawSource, pose: CalibrationPose, prompt: Prompt,
                      names: Sequence[str], hold_s: float, settle_s: float,
                      max_std_counts: float, retries: int,
                      clock: Callable[[], float]) -> np.ndarray:
    """The mean raw values of ``pose`` held still, asking again up to ``retries`` times."""
    n = len(names)
    used = [i for i, s in enumerate(names) if s in pose.angles]
    ask = pose
    for attempt in range(retries + 1):
        await prompt(ask)
        raw = await _hold(glove, hold_s, settle_s, clock)
        if raw.shape[1] != n:
            raise GloveCalibrationError(f"calibrate: records have {raw.shape[1]} sensors, "
                                        f"expected {n}")
        std = raw.std(axis=0)
        wobbly = [names[i] for i in used if std[i] > max_std_counts]
        if not wobbly:
            break
        if attempt == retries:
            raise GloveCalibrationError(f"calibrate: pose {pose.name!r} was not held still "
                                        f"(sensors {wobbly} moved more than {max_std_counts} "
                                        f"counts) after {retries + 1} tries")
        ask = dataclasses.replace(pose, instruction=pose.instruction + " Hold it still: "
                                  f"{', '.join(wobbly)} moved.")
    return raw.mean(axis=0)


def _fit(points: Sequence[Sequence[tuple[float, float]]], names: Sequence[str],
         base: Calibration, min_span_counts: float) -> tuple[np.ndarray, np.ndarray, list[str]]:
    """Per sensor, (mean raw, nominal angle) points → gain and offset, by least squares where
    two poses differ; an offset alone (keeping ``base``'s gain) from one pose. Also the
    names of the sensors whose gain was fitted."""
    gain = base.gain.copy()
    offset = base.offset.copy()
    fitted = []
    for i, pts in enumerate(points):
        if not pts:
            continue
        r = np.array([p[0] for p in pts])
        a = np.array([p[1] for p in pts])
        if len(pts) >= 2 and np.ptp(a) > 0:
            if np.ptp(r) < min_span_counts:
                raise GloveCalibrationError(f"calibrate: sensor {i} ({names[i]}) changed only "
                                            f"{np.ptp(r):.1f} counts across the poses; is the "
                                            f"glove on properly?")
            g, o = np.polyfit(r, a, 1)
            gain[i], offset[i] = g, o
            fitted.append(names[i])
        else:
            offset[i] = float(np.mean(a - gain[i] * r))
    return gain, offset, fitted
