"""The one progress bar of `train` and `demo`: drawn in place on a terminal, never elsewhere."""

from __future__ import annotations

import io
import re
import sys

import pytest

from daemon.app.progress import ProgressBar


class _Terminal(io.StringIO):
    def isatty(self) -> bool:
        return True


def _terminal(monkeypatch: pytest.MonkeyPatch) -> io.StringIO:
    # Set in the test itself: pytest puts its own capture back on sys.stderr after fixtures.
    term = _Terminal()
    monkeypatch.setattr(sys, "stderr", term)
    return term


def test_timed_bar_as_train_draws_it(monkeypatch: pytest.MonkeyPatch) -> None:
    terminal = _terminal(monkeypatch)
    bar = ProgressBar("training", True)
    bar(1500, 3000)
    bar(3000, 3000)
    assert re.fullmatch(r"\rtraining \[#{15} {15}\]  50\.0% +\d+\.\d s"
                        r"\rtraining \[#{30}\] 100\.0% +\d+\.\d s\n", terminal.getvalue())


def test_untimed_bar_as_the_demo_draws_it(monkeypatch: pytest.MonkeyPatch) -> None:
    terminal = _terminal(monkeypatch)
    bar = ProgressBar("  recording", True, timed=False)
    bar(0.0, 8.0)
    bar(2.0, 8.0)
    bar(9.5, 8.0)  # a phase that overran its seconds: full, not longer
    assert terminal.getvalue() == ("\r  recording [                              ]   0.0%"
                                   "\r  recording [#######                       ]  25.0%"
                                   "\r  recording [##############################] 100.0%\n")


def test_no_total_is_done(monkeypatch: pytest.MonkeyPatch) -> None:
    terminal = _terminal(monkeypatch)
    ProgressBar("x", True, timed=False)(0, 0)
    assert terminal.getvalue() == f"\rx [{'#' * 30}] 100.0%\n"


def test_nothing_when_disabled_or_not_a_terminal(monkeypatch: pytest.MonkeyPatch) -> None:
    terminal = _terminal(monkeypatch)
    ProgressBar("training", False)(1, 2)  # --json
    assert terminal.getvalue() == ""
    piped = io.StringIO()
    monkeypatch.setattr(sys, "stderr", piped)
    ProgressBar("training", True)(1, 2)
    assert piped.getvalue() == ""
