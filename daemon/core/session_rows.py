"""The session's demonstration as it grows: what the background learner replays.

The tick loop adds one row per tick, cheaply (a slot in a preallocated chunk; chunks are never
copied or grown, so a long session costs the tick nothing more). A row holds the tick index,
``emg_diff``, ``elbow``, ``elbow_vel`` and each learned joint's target: the demonstration
table's columns. Only the person's demonstrations count: rows of record and learn mode; a
deploy tick, or the tick of a switch (which holds every joint), is kept as a row of NaN, which
splits the runs around it.

:func:`demonstration` turns the rows into the demonstration `train` would read from the
session's recording: every run of complete rows whose index steps by one and that lasts at
least ``training.min_episode_s`` is an episode (`daemon.recording.export.episode_runs`, the
rule `export` and `train` use), and the episodes are concatenated with ``t`` on the tick grid.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from daemon.recording.export import episode_runs
from policy.demonstration import Demonstration

INDEX, EMG_DIFF, ELBOW, ELBOW_VEL = range(4)
TARGETS = 4  # the first target column; one per learned joint
_CHUNK = 4096  # rows per chunk: 164 s at the 40 ms tick


class SessionRows:
    """Tick rows in chunks of `_CHUNK`; `take_new()` hands out the rows not yet taken."""

    def __init__(self, joints: Sequence[str]) -> None:
        self.joints = tuple(joints)
        self.width = TARGETS + len(self.joints)
        self._chunks: list[np.ndarray] = []
        self._n = 0
        self._taken = 0

    def __len__(self) -> int:
        return self._n

    def add(self, index: int, demonstrating: bool, emg_diff: float, elbow: float,
            elbow_vel: float, targets: np.ndarray) -> None:
        """(the tick loop) One tick's row; not `demonstrating` stores NaN (a break)."""
        k = self._n % _CHUNK
        if k == 0:
            self._chunks.append(np.empty((_CHUNK, self.width)))
        row = self._chunks[-1][k]
        row[INDEX] = index
        if demonstrating:
            row[EMG_DIFF] = emg_diff
            row[ELBOW] = elbow
            row[ELBOW_VEL] = elbow_vel
            row[TARGETS:] = targets
        else:
            row[EMG_DIFF:] = np.nan
        self._n += 1

    def rows(self, start: int = 0) -> np.ndarray:
        """A copy of rows `start` onwards, (n, width)."""
        if start >= self._n:
            return np.empty((0, self.width))
        parts = []
        for c, chunk in enumerate(self._chunks):
            lo, hi = c * _CHUNK, min((c + 1) * _CHUNK, self._n)
            if hi > start:
                parts.append(chunk[max(start - lo, 0):hi - lo])
        return np.concatenate(parts).copy()

    def take_new(self) -> np.ndarray:
        """The rows added since the last call."""
        out = self.rows(self._taken)
        self._taken = self._n
        return out

    def rewind(self) -> None:
        """Hand out every row again from the start (a new background learner)."""
        self._taken = 0


def demonstration(rows: np.ndarray, joints: Sequence[str], tick_s: float,
                  min_episode_s: float) -> Demonstration | None:
    """The episodes of `rows` concatenated, or None while no run is an episode yet."""
    if len(rows) < 2:
        return None
    good = np.isfinite(rows).all(axis=1)
    runs = episode_runs(good, rows[:, INDEX].astype(np.int64), tick_s, min_episode_s)
    if not runs:
        return None
    kept = rows[np.concatenate([np.arange(a, b) for a, b in runs])]
    return Demonstration(
        np.arange(len(kept)) * tick_s, kept[:, EMG_DIFF].copy(), kept[:, ELBOW].copy(),
        kept[:, ELBOW_VEL].copy(),
        {j: kept[:, TARGETS + k].copy() for k, j in enumerate(joints)}, {},
        source="the session's demonstration")
