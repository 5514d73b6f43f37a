"""Training-wrist roll (pronation/supination) from a forearm IMU, in pure numpy.

The training arm wears an IMU on the forearm near the wrist. Its roll about the forearm's
long axis is the pronation/supination angle that becomes the robot's wrist-rotation target
(paper §II: ``2π − roll``). Two estimators, chosen by what the sensor streams:

* :class:`QuaternionRoll` — the sensor streams its own orientation quaternion (Avanti
  orientation modes). The roll is the **twist** of the rotation since the neutral pose about
  the forearm axis ``u`` (a sensor-frame axis): with ``q_rel = q_neutral⁻¹ ⊗ q`` split as
  ``q_rel = swing ⊗ twist`` (swing about an axis ⟂ u, applied last), the twist angle is
  ``2·atan2(v·u, w)`` of ``q_rel = (w, v)``. Elbow flexion and shoulder movement are swings
  and do not leak into the roll.
* :class:`ComplementaryRoll` — the sensor streams raw accelerometer and gyroscope (Trigno IM,
  Avanti IMU modes). The gyroscope's rate about ``u`` (``ω·u``, exactly the twist rate of the
  body-frame rotation) is integrated, and pulled towards the accelerometer's roll
  (the angle of gravity's component ⟂ u, measured from its direction at the neutral pose)
  with time constant ``time_constant_s``. The pull is weighted down to zero as the forearm
  nears vertical (gravity along ``u`` says nothing about roll) and when ``|a|`` is far from
  1 g (the arm is accelerating). With only an accelerometer it is the smoothed tilt roll;
  with only a gyroscope it integrates (and drifts) from zero.

Both outputs are radians, supination positive for a right-handed rotation about ``u``, zero
at the neutral pose and **continuous** (unwrapped: a full turn reads 2π, not 0). Inputs are SI
(gyroscope rad/s, accelerometer any consistent unit — m/s² unless ``gravity`` says otherwise;
only its direction and its magnitude relative to ``gravity`` are used). Quaternions are
scalar-first ``(w, x, y, z)``. Every estimator keeps its state between calls, so the result
does not depend on how a stream is cut into blocks.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

__all__ = [
    "STANDARD_GRAVITY",
    "ComplementaryRoll",
    "QuaternionRoll",
    "Unwrapper",
    "accelerometer_roll",
    "estimator_for",
    "quat_conjugate",
    "quat_from_axis_angle",
    "quat_multiply",
    "twist_angle",
    "wrap_angle",
]

STANDARD_GRAVITY = 9.80665  # m/s²
_TWO_PI = 2.0 * math.pi


def wrap_angle(a: np.ndarray | float) -> np.ndarray:
    """Angles wrapped into [−π, π)."""
    return (np.asarray(a, dtype=np.float64) + math.pi) % _TWO_PI - math.pi


def _rows(x: np.ndarray | list[list[float]] | None, n: int) -> list[list[float]] | None:
    if x is None or isinstance(x, list):
        return x
    return np.asarray(x, dtype=np.float64).reshape(n, 3).tolist()


def _wrap(a: float) -> float:
    return (a + math.pi) % _TWO_PI - math.pi


def _unit(v: Sequence[float] | np.ndarray, what: str) -> np.ndarray:
    a = np.asarray(v, dtype=np.float64)
    if a.shape != (3,) or not np.isfinite(a).all():
        raise ValueError(f"{what}: must be 3 finite numbers, got {v!r}")
    n = float(np.linalg.norm(a))
    if n < 1e-9:
        raise ValueError(f"{what}: must not be the zero vector")
    return a / n


def _quat_array(q: Sequence[float] | np.ndarray) -> np.ndarray:
    a = np.asarray(q, dtype=np.float64)
    if a.shape[-1:] != (4,):
        raise ValueError(f"quaternions must have 4 components (w, x, y, z), got shape {a.shape}")
    return a


def quat_multiply(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton product ``a ⊗ b`` of (…, 4) scalar-first quaternions (broadcasting)."""
    a = _quat_array(a)
    b = _quat_array(b)
    aw, ax, ay, az = np.moveaxis(a, -1, 0)
    bw, bx, by, bz = np.moveaxis(b, -1, 0)
    return np.stack([
        aw * bw - ax * bx - ay * by - az * bz,
        aw * bx + ax * bw + ay * bz - az * by,
        aw * by - ax * bz + ay * bw + az * bx,
        aw * bz + ax * by - ay * bx + az * bw,
    ], axis=-1)


def quat_conjugate(q: np.ndarray) -> np.ndarray:
    """``q*`` (the inverse of a unit quaternion)."""
    q = _quat_array(q)
    return q * np.array([1.0, -1.0, -1.0, -1.0])


def quat_from_axis_angle(axis: Sequence[float], angle: np.ndarray | float) -> np.ndarray:
    """Unit quaternions (…, 4) of rotations by ``angle`` [rad] about ``axis``."""
    u = _unit(axis, "axis")
    h = 0.5 * np.asarray(angle, dtype=np.float64)
    return np.concatenate([np.cos(h)[..., None], np.sin(h)[..., None] * u], axis=-1)


def twist_angle(q: np.ndarray, axis: Sequence[float]) -> np.ndarray:
    """The twist angle [rad, in [−π, π)] of quaternions ``q`` (…, 4) about ``axis``.

    ``q = swing ⊗ twist`` with the twist about ``axis`` and the swing about an axis ⟂ it.
    ``q`` and ``−q`` give the same angle. Undefined (returns ±π or 0) only when the swing is
    a half turn, where no twist can be told apart.
    """
    q = _quat_array(q)
    u = _unit(axis, "axis")
    p = q[..., 1:] @ u
    return wrap_angle(2.0 * np.arctan2(p, q[..., 0]))


def accelerometer_roll(acc: np.ndarray, axis: Sequence[float],
                       reference: Sequence[float]) -> tuple[np.ndarray, np.ndarray]:
    """Roll from the accelerometer alone: ``(roll [rad, −π..π), tilt weight sin∠(a, u))``.

    ``reference`` is the direction (sensor frame) of the measured specific force at the
    neutral pose; only its component ⟂ ``axis`` matters. A rotation of the sensor by +θ about
    ``axis`` turns the gravity seen in the sensor frame by −θ, so the roll is minus the angle
    from the reference to the measured gravity's component ⟂ ``axis``. The second output is
    ``|a⊥| / |a|`` (0 with gravity along the forearm, where the roll is undefined).
    """
    u = _unit(axis, "axis")
    e1 = _reference_basis(u, reference)
    e2 = np.cross(e1, u)
    a = np.asarray(acc, dtype=np.float64)
    c = a @ e1
    s = a @ e2
    norm = np.linalg.norm(a, axis=-1)
    with np.errstate(invalid="ignore", divide="ignore"):
        weight = np.where(norm > 0, np.hypot(c, s) / np.where(norm > 0, norm, 1.0), 0.0)
    return np.arctan2(s, c), weight


def _reference_basis(u: np.ndarray, reference: Sequence[float]) -> np.ndarray:
    r = np.asarray(reference, dtype=np.float64)
    if r.shape != (3,) or not np.isfinite(r).all():
        raise ValueError(f"reference: must be 3 finite numbers, got {reference!r}")
    perp = r - (r @ u) * u
    n = float(np.linalg.norm(perp))
    if n < 1e-6 * max(float(np.linalg.norm(r)), 1e-300):
        raise ValueError("reference: must not be parallel to the forearm axis")
    return perp / n


class Unwrapper:
    """Makes a stream of wrapped angles continuous, carrying the last value across calls.

    Non-finite inputs pass through as NaN and do not move the reference.
    """

    def __init__(self) -> None:
        self.last: float | None = None

    def __call__(self, wrapped: np.ndarray) -> np.ndarray:
        a = np.asarray(wrapped, dtype=np.float64).copy()
        ok = np.isfinite(a)
        if not ok.any():
            return a
        vals = a[ok]
        if self.last is None:
            out = np.unwrap(vals)
        else:
            out = np.unwrap(np.concatenate(([self.last], vals)))[1:]
        a[ok] = out
        self.last = float(out[-1])
        return a

    def reset(self) -> None:
        self.last = None


class QuaternionRoll:
    """Roll as the twist of the sensor's orientation since the neutral pose (see module doc).

    ``axis`` is the forearm's long axis in the sensor frame; ``neutral`` the orientation
    quaternion (w, x, y, z) at the neutral pose (default identity: the sensor's orientation
    frame is the neutral pose). Rows whose norm is far from 1 (zeros from an idle slot, a
    wrong AUX layout) give NaN.
    """

    def __init__(self, axis: Sequence[float] = (1.0, 0.0, 0.0),
                 neutral: Sequence[float] = (1.0, 0.0, 0.0, 0.0),
                 norm_tolerance: float = 0.2) -> None:
        self.axis = _unit(axis, "axis")
        self.norm_tolerance = float(norm_tolerance)
        self._unwrap = Unwrapper()
        self.neutral = np.array([1.0, 0.0, 0.0, 0.0])
        self.set_neutral(neutral)

    def set_neutral(self, q: Sequence[float]) -> None:
        """Make orientation ``q`` the zero of the roll (the unwrapping restarts)."""
        a = np.asarray(q, dtype=np.float64)
        n = float(np.linalg.norm(a)) if a.shape == (4,) and np.isfinite(a).all() else 0.0
        if abs(n - 1.0) > self.norm_tolerance:
            raise ValueError(f"neutral: must be a unit quaternion (w, x, y, z), got {q!r}")
        self.neutral = a / n
        self._neutral_inv = quat_conjugate(self.neutral)
        self._unwrap.reset()

    def update(self, q: np.ndarray) -> np.ndarray:
        """Roll [rad] for each of the (N, 4) quaternions, continuous with earlier calls."""
        q = np.atleast_2d(_quat_array(q))
        norm = np.linalg.norm(q, axis=-1)
        ok = np.isfinite(norm) & (np.abs(norm - 1.0) <= self.norm_tolerance)
        qn = np.where(ok[:, None], q / np.where(ok, norm, 1.0)[:, None], np.nan)
        rel = quat_multiply(self._neutral_inv, qn)
        return self._unwrap(twist_angle(rel, self.axis))

    @property
    def roll(self) -> float | None:
        """The latest roll [rad] (None before the first valid sample)."""
        return self._unwrap.last

    def reset(self) -> None:
        self._unwrap.reset()


class ComplementaryRoll:
    """Roll from gyroscope and accelerometer by a complementary filter (see module doc).

    ``axis`` is the forearm's long axis and ``reference`` the direction of the measured
    specific force (gravity, "up") at the neutral pose, both in the sensor frame.
    ``time_constant_s`` sets the crossover: below ~1/(2π τ) the accelerometer wins, above it
    the gyroscope. The accelerometer's weight falls linearly from 1 at ``full_tilt_rad``
    between gravity and the forearm axis to 0 at ``min_tilt_rad``, and from 1 at ``|a| = g``
    to 0 at ``|a| = (1 ± accel_tolerance) g``. A gap longer than ``max_gap_s`` between samples
    (a reconnection) re-seeds the roll from the accelerometer (nearest turn to the last roll).
    """

    def __init__(self, axis: Sequence[float] = (1.0, 0.0, 0.0),
                 reference: Sequence[float] = (0.0, 0.0, 1.0), *,
                 time_constant_s: float = 0.5, min_tilt_rad: float = math.radians(10.0),
                 full_tilt_rad: float = math.radians(25.0), accel_tolerance: float = 0.25,
                 gravity: float = STANDARD_GRAVITY, max_gap_s: float = 0.5) -> None:
        self.axis = _unit(axis, "axis")
        self._set_reference(reference)
        if not (math.isfinite(time_constant_s) and time_constant_s > 0):
            raise ValueError(f"time_constant_s must be > 0, got {time_constant_s!r}")
        if not 0.0 <= min_tilt_rad < full_tilt_rad <= math.pi / 2:
            raise ValueError("need 0 <= min_tilt_rad < full_tilt_rad <= π/2")
        if not (accel_tolerance > 0 and gravity > 0 and max_gap_s > 0):
            raise ValueError("accel_tolerance, gravity and max_gap_s must be > 0")
        self.time_constant_s = float(time_constant_s)
        self._sin_lo = math.sin(min_tilt_rad)
        self._sin_hi = math.sin(full_tilt_rad)
        self.accel_tolerance = float(accel_tolerance)
        self.gravity = float(gravity)
        self.max_gap_s = float(max_gap_s)
        self._roll: float | None = None
        self._t: float | None = None
        self._rate = 0.0

    def set_neutral(self, acc: Sequence[float]) -> None:
        """Make the current pose, with specific force ``acc`` (sensor frame), the zero."""
        self._set_reference(acc)
        self._roll = 0.0

    def _set_reference(self, reference: Sequence[float]) -> None:
        self.reference = _reference_basis(self.axis, reference)
        self._axis = tuple(self.axis.tolist())
        self._ref = tuple(self.reference.tolist())
        self._e2 = tuple(np.cross(self.reference, self.axis).tolist())

    def update(self, t: np.ndarray, gyro: np.ndarray | None = None,
               acc: np.ndarray | None = None) -> np.ndarray:
        """Roll [rad] at each of the N sample times ``t`` [s] (increasing), from gyroscope
        rates (N, 3) [rad/s] and/or specific force (N, 3); continuous with earlier calls."""
        # Scalar Python per sample: an IMU chunk is 1–4 samples, where numpy's per-call
        # overhead would cost far more than the arithmetic. Lists are taken as they are.
        tl = t if isinstance(t, list) else np.atleast_1d(np.asarray(t, np.float64)).tolist()
        n = len(tl)
        if gyro is None and acc is None:
            raise ValueError("need a gyroscope or an accelerometer (or both)")
        ux, uy, uz = self._axis
        ax, ay, az = self._ref
        bx, by, bz = self._e2
        gl = _rows(gyro, n)
        al = _rows(acc, n)
        lo, span = self._sin_lo, self._sin_hi - self._sin_lo
        g0, tol, tau, max_gap = self.gravity, self.accel_tolerance, self.time_constant_s, \
            self.max_gap_s
        out = np.empty(n)
        roll, t_prev, r_prev = self._roll, self._t, self._rate
        for i in range(n):
            ti = tl[i]
            ri = 0.0
            if gl is not None:
                gx, gy, gz = gl[i]
                ri = gx * ux + gy * uy + gz * uz
                if not math.isfinite(ri):
                    ri = 0.0
            w = 0.0
            r_acc = 0.0
            if al is not None:
                x, y, z = al[i]
                c = x * ax + y * ay + z * az
                sn = x * bx + y * by + z * bz
                norm = math.sqrt(x * x + y * y + z * z)
                if norm > 0.0 and math.isfinite(norm):
                    r_acc = math.atan2(sn, c)
                    w_tilt = min(max((math.hypot(c, sn) / norm - lo) / span, 0.0), 1.0)
                    w_mag = min(max(1.0 - abs(norm / g0 - 1.0) / tol, 0.0), 1.0)
                    w = w_tilt * w_mag
            gap = math.inf if t_prev is None else ti - t_prev
            if roll is None or gap > max_gap:
                if w > 0.0:
                    seed = r_acc
                    if roll is not None:  # same turn as before the gap
                        seed = roll + _wrap(seed - roll)
                    roll = seed
                elif roll is None:
                    roll = 0.0
            else:
                dt = max(gap, 0.0)
                roll = roll + 0.5 * (r_prev + ri) * dt  # trapezoid: exact for linear rates
                k = w * dt / (tau + dt)
                if k > 0.0:
                    roll = roll + k * _wrap(r_acc - roll)
            t_prev, r_prev = ti, ri
            out[i] = roll
        self._roll, self._t, self._rate = roll, t_prev, r_prev
        return out

    @property
    def roll(self) -> float | None:
        """The latest roll [rad] (None before the first sample)."""
        return self._roll

    def reset(self) -> None:
        self._roll = None
        self._t = None
        self._rate = 0.0


def estimator_for(kind: str, *, axis: Sequence[float] = (1.0, 0.0, 0.0),
                  neutral_quaternion: Sequence[float] = (1.0, 0.0, 0.0, 0.0),
                  neutral_gravity: Sequence[float] = (0.0, 0.0, 1.0),
                  time_constant_s: float = 0.5) -> QuaternionRoll | ComplementaryRoll:
    """The estimator for what a sensor streams: ``"quaternion"`` → :class:`QuaternionRoll`,
    ``"imu"`` (accelerometer and/or gyroscope) → :class:`ComplementaryRoll`.

    ``axis`` is the forearm's long axis in the sensor frame; ``neutral_quaternion`` the
    orientation at the neutral pose, ``neutral_gravity`` the accelerometer's direction there.
    """
    if kind == "quaternion":
        return QuaternionRoll(axis, neutral_quaternion)
    if kind == "imu":
        return ComplementaryRoll(axis, neutral_gravity, time_constant_s=time_constant_s)
    raise ValueError(f"kind must be 'quaternion' or 'imu', got {kind!r}")
