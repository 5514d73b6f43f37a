"""`bento-lfd status` for a person: every field with its unit, no raw JSON, odd values
tolerated; and `status --watch` under a real pseudo-terminal."""

from __future__ import annotations

import math
import os
import pty
import re
import select
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import pytest

from daemon.app.status_view import format_reply, format_status

BIN = shutil.which("bento-lfd") or str(Path(sys.executable).with_name("bento-lfd"))

# What a running daemon answers (taken from one in learn mode, trimmed to two joints).
STATUS: dict[str, Any] = {
    "ok": True, "mode": "learn", "uptime_s": 3725.0, "pid": 2170,
    "version": "0.1.0 (git d2293ff4fe37)", "mode_switch": None,
    "joints": {
        "elbow": {"position": 3.629, "command": -0.7025, "limit": [2.737, 3.942]},
        "hand": {"position": 4.295, "command": 0.0, "limit": [2.958, 4.295]},
    },
    "emg": {"biceps": 0.070, "triceps": 0.4537, "diff": -0.3837, "age_ms": 10.2,
            "channels": {"1": {"role": "biceps", "raw_v": 2.21e-05, "rest_v": 3e-06,
                               "mvc_v": 0.0003, "level": 0.0736},
                         "3": {"role": "triceps", "raw_v": 0.000136, "rest_v": 3e-06,
                               "mvc_v": 0.0003, "level": 0.4549}}},
    "ticks": {"name": "tick", "period_ms": 40.0, "ticks": 76, "skipped": 2, "overruns": 1,
              "early": 0, "late": 3, "late_threshold_ms": 5.0,
              "lateness_ms": {"p50": 0.0002, "p99": 0.355, "max": 440.0},
              "compute_ms": {"p50": 0.41, "p99": 0.65, "max": 6.9},
              "histogram": {"edges_ms": [0.0, 0.05, 0.1, 0.2, 0.5, 1.0, 2.0, 5.0, 10.0,
                                         20.0, 50.0],
                            "lateness": [74, 0, 0, 1, 1, 0, 0, 0, 0, 0, 2],
                            "compute": [0, 0, 0, 0, 0, 1, 54, 21, 0, 0, 0]},
              "emg_to_command": {"count": 75, "p50_ms": 8.9, "p99_ms": 16.3, "max_ms": 16.4}},
    "faults": [{"source": "arm.hand", "kind": "overload", "message": "servo 5 overload",
                "latched": True}],
    "faulted": True,
    "warnings": {"arm.hand temperature_warning": "servo 5 at 66 degC"},
    "devices": {"arm": {"connected": True, "last_error": "", "reconnects": 0,
                        "missed_reads": 3},
                "glove": {"connected": False, "last_error": "port vanished",
                          "reconnects": 4, "missed_reads": 0}},
    "learning": {"updates": 74, "weights": "/var/lib/bento-lfd/weights.npz",
                 "checkpoint": {"path": "/var/lib/bento-lfd/weights.npz", "updates": 63,
                                "error": None, "age_s": 12.4}},
    "recording": {"directory": "/var/lib/bento-lfd/recordings/20261217T101500Z",
                  "streams": {"tick": {"rows_appended": 76, "rows_written": 74,
                                       "rows_dropped": 0, "rows_buffered": 2,
                                       "max_buffered_rows": 250, "bytes": 29249, "chunks": 6,
                                       "last_flush_age_s": 0.08}},
                  "events": {"rows_appended": 5, "rows_dropped": 0, "last_flush_age_s": 0.08},
                  "write_errors": 0, "last_error": None, "writer_alive": True,
                  "closed": False},
}


def no_json(text: str) -> None:
    assert "{" not in text and "}" not in text and '"' not in text, text
    assert not re.search(r"\[\s*[-\d.]+\s*,", text), text  # no [1.5, 2.0] lists


def test_every_field_is_shown_for_a_person() -> None:
    text = format_status(STATUS)
    no_json(text)
    lines = text.splitlines()
    assert lines[0].startswith("mode: learn") and "uptime: 1:02:05" in lines[0]
    assert "bento-lfd 0.1.0 (git d2293ff4fe37)" in lines[0] and "pid 2170" in lines[0]
    assert "faults: 1 - motion stopped until cleared" in text
    assert "[latched] arm.hand overload: servo 5 overload" in text
    assert "arm.hand temperature_warning: servo 5 at 66 degC" in text
    assert re.search(r"elbow\s+3\.629 rad\s+-0\.703 rad/s\s+2\.737 \.\. 3\.942 rad", text)
    assert "difference -0.384" in text and "last sample 10 ms ago" in text
    assert re.search(r"1\s+biceps\s+22\.1 µV\s+3 µV\s+300 µV\s+0\.07", text)
    assert "lateness p50 0.00 ms / p99 0.35 ms / max 440.00 ms" in text
    assert "3 ticks at least 5 ms late" in text and "skipped 2, overruns 1, early 0" in text
    assert "EMG sample to command p50 8.9 ms / p99 16.3 ms / max 16.4 ms" in text
    assert ">= 50 ms: 2" in text and "0-0.05 ms: 74" in text
    assert re.search(r"glove\s+not connected\s+reconnects 4\s+last error: port vanished", text)
    assert "missed reads 3" in text
    assert "learning: 74 updates" in text and "last checkpoint 12.4 s ago (63 updates)" in text
    assert re.search(r"tick\s+76\s+0\s+2\s+29.2 kB", text)
    assert "write errors 0" in text


def test_unknown_keys_are_shown_without_json() -> None:
    text = format_status({"mode": "deploy", "gizmo": {"a": 1, "b": [2, 3]},
                          "joints": {"elbow": {"position": 3.0, "torque": {"n": 1.5}}}})
    no_json(text)
    assert "gizmo: a 1, b 2, 3" in text and "elbow: torque n 1.5" in text


@pytest.mark.parametrize("status", [
    {},
    {"mode": "record"},
    {"joints": {}, "faults": [], "recording": None},
    {"joints": {"elbow": {}}, "emg": {}, "ticks": {}, "devices": {}, "learning": {}},
    {"joints": {"elbow": {"position": None, "command": "x", "limit": [1]}},
     "emg": {"biceps": math.nan, "channels": {"1": 5}}, "ticks": {"lateness_ms": {"p99": None},
                                                                "count": 3.0,
                                                                "histogram": {"edges_ms": 1}},
     "faults": ["weird", {"latched": False}], "recording": {"directory": ""},
     "uptime_s": "soon", "learning": {"checkpoint": "x"}, "devices": {"arm": 3}},
    {"joints": [1, 2], "emg": 3, "ticks": "t", "faults": "f", "recording": "r",
     "devices": [1], "learning": 2, "warnings": 4},
    {"ok": False, "error": "nope"},
    [1, 2],
])
def test_odd_or_missing_values_never_break_it(status: Any) -> None:
    text = format_status(status)
    assert isinstance(text, str) and text.startswith("mode: ")


def test_empty_sections() -> None:
    text = format_status({"mode": "learn", "faults": [], "recording": {}})
    assert "faults: none" in text and "recording: off" in text


def _read_pty(fd: int, until: float) -> bytes:
    out = b""
    while time.monotonic() < until:
        ready, _, _ = select.select([fd], [], [], 0.1)
        if ready:
            try:
                chunk = os.read(fd, 65536)
            except OSError:  # EIO: the other side has closed
                break
            if not chunk:
                break
            out += chunk
    return out


def test_status_watch_redraws_on_a_terminal(tmp_path: Path) -> None:
    state = tmp_path / "state"
    cfg = tmp_path / "c.toml"
    cfg.write_text(f'[daemon]\nstate_dir = "{state}"\n')
    env = {k: v for k, v in os.environ.items() if k not in ("RUNTIME_DIRECTORY",
                                                            "NOTIFY_SOCKET")}
    daemon = subprocess.Popen([BIN, "run", "--config", str(cfg), "--mode", "record"],
                              env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    try:
        end = time.monotonic() + 60
        while not (state / "status.sock").exists() and time.monotonic() < end:
            time.sleep(0.05)
        pid, fd = pty.fork()
        if pid == 0:  # the child: `bento-lfd status --watch` on the pty
            os.execvpe(BIN, [BIN, "status", "--watch", "--config", str(cfg)], env)
        try:
            out = _read_pty(fd, time.monotonic() + 4.0)
            os.kill(pid, signal.SIGINT)  # Ctrl-C ends the watch
            out += _read_pty(fd, time.monotonic() + 5.0)
            _, code = os.waitpid(pid, 0)
        finally:
            os.close(fd)
    finally:
        daemon.terminate()
        daemon.wait(30)
    text = out.decode("utf-8", "replace")
    frames = text.count("\x1b[H")  # each refresh homes the cursor and redraws
    assert frames >= 2, text
    assert "mode: record" in text and "joints:" in text and "timing:" in text
    no_json(text.replace("\x1b[H", "").replace("\x1b[2J", "").replace("\x1b[J", ""))
    assert os.waitstatus_to_exitcode(code) == 0
    assert "Traceback" not in text


def test_status_watch_needs_a_terminal(tmp_path: Path) -> None:
    r = subprocess.run([BIN, "status", "--watch"], capture_output=True, text=True, timeout=30)
    assert r.returncode == 2 and "terminal" in r.stderr


@pytest.mark.parametrize("cmd,reply,want", [
    ("mode", {"ok": True, "result": "applied", "mode": "deploy", "previous": "learn"},
     "mode deploy (applied; was learn)"),
    ("mode", {"ok": False, "result": "superseded", "mode": "record", "by": "learn",
              "error": "superseded by a later request for learn"},
     "mode record (superseded): superseded by a later request for learn"),
    ("mode", {"ok": False, "error": "mode must be one of record, learn, deploy"},
     "mode: refused: mode must be one of record, learn, deploy"),
    ("clear_faults", {"ok": True, "cleared": [{"source": "arm.hand", "kind": "overload"}],
                      "faulted": False}, "cleared: arm.hand overload"),
    ("clear_faults", {"ok": True, "cleared": [], "faulted": True},
     "cleared: nothing (no fault had gone)\nstill latched: the cause is still there"),
])
def test_mode_and_clear_replies_read_as_sentences(cmd: str, reply: dict, want: str) -> None:
    text = format_reply(cmd, reply)
    no_json(text)
    assert text.startswith(want)


SESSION = {
    "learner": "replay", "act": "teleoperate", "session_rows": 4500,
    "replay": {"state": "replaying", "version": 83, "demo_s": 170.0, "experience_min": 9550.2,
               "error_window_s": 120.0,
               "joints": {"wrist_flex": {"experience_min": 9550.2, "error": 0.0581,
                                         "version": 83},
                          "hand": {"experience_min": 9550.2, "error": None, "version": 83}},
               "curve": [{"t": 12.0, "version": 1, "experience_min": 3.0,
                          "error": {"wrist_flex": 0.2}}],
               "process": {"running": True, "pid": 4242, "starts": 1, "last_exit": None}},
    "train": {"state": "running", "id": 2, "progress": 0.37, "minutes": 45.0, "curve": [],
              "error": None},
    "policy": {"in_use": {"source": "replay", "version": 83, "path": "/s/policy-83.npz",
                          "at": 170.0, "experience_min": 9550.2, "errors": None},
               "newest": None},
    "previous_weights": "/var/lib/bento-lfd/weights.prev.npz",
}


def test_the_session_reads_as_sentences() -> None:
    text = format_status({**STATUS, "learning": {**STATUS["learning"], **SESSION}})
    no_json(text)
    assert "learner: replay (learn mode acts: teleoperate)" in text
    assert "background replay: replaying, demonstration 2:50, replayed 9550 min, policy v83" \
        in text
    assert re.search(r"wrist_flex\s+0\.058 rad", text) and re.search(r"hand\s+-", text)
    assert "training run 2: running, 37 %" in text
    assert "policy in use: replay v83, 9550 min of experience; newest learned: none yet" in text
    assert "previous weights kept at /var/lib/bento-lfd/weights.prev.npz" in text


@pytest.mark.parametrize(("cmd", "reply", "want"), [
    ("train", {"ok": True, "result": "started", "id": 3, "minutes": 45.0, "seed": 0},
     "training run 3 started: 45 min of experience, seed 0"),
    ("save", {"ok": True, "path": "/w.npz", "previous": "/w.prev.npz",
              "policy": {"source": "replay", "version": 9, "experience_min": 120.0}},
     "saved replay v9, 120 min of experience to /w.npz; previous kept at /w.prev.npz"),
    ("rollback", {"ok": True, "result": "applied", "mode": "deploy", "path": "/w.npz"},
     "rolled back: /w.npz is in use again (mode deploy, applied)"),
    ("rollback", {"ok": False, "error": "/w.prev.npz: no previous weights file to roll back to"},
     "rollback: refused: /w.prev.npz: no previous weights file to roll back to"),
    ("evaluate", {"ok": True, "seconds": 60.0, "rows": 1501,
                  "policy": {"source": "file", "path": "/w.npz"},
                  "joints": {"hand": {"acrl_mae": 0.031, "acrl_greedy_mae": 0.022,
                                      "reactive_mae": 0.02}}},
     "evaluated file (/w.npz) on the last 1:00 of the demonstration (1501 rows)"),
])
def test_session_replies_read_as_sentences(cmd: str, reply: dict, want: str) -> None:
    text = format_reply(cmd, reply)
    no_json(text)
    assert want in text
