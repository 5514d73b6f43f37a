"""The one-line progress bar on stderr of `bento-lfd train` and `bento-lfd demo`.

Drawn only on a terminal: piped or captured stderr (and `--json` runs, which pass
`enabled=False`) get no carriage returns.
"""

from __future__ import annotations

import sys
import time

WIDTH = 30  # characters of the bar itself


class ProgressBar:
    """`bar(done, total)` redraws `LABEL [####      ]  42.0%` in place, with the seconds
    since the bar was made when `timed`; the line ends once done reaches total."""

    def __init__(self, label: str, enabled: bool = True, *, timed: bool = True) -> None:
        self.label = label
        self.enabled = enabled and sys.stderr.isatty()
        self.timed = timed
        self.t0 = time.perf_counter()

    def __call__(self, done: float, total: float) -> None:
        if not self.enabled:
            return
        frac = min(1.0, done / total) if total else 1.0
        line = f"\r{self.label} [{'#' * int(frac * WIDTH):<{WIDTH}}] {frac * 100:5.1f}%"
        if self.timed:
            line += f" {time.perf_counter() - self.t0:6.1f} s"
        sys.stderr.write(line + ("\n" if frac >= 1.0 else ""))
        sys.stderr.flush()
