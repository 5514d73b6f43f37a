"""The console script: contract subcommands, exit codes, clear errors and never a traceback."""

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from daemon_kit import run_on_pty

from daemon.app.cli import main

BIN = shutil.which("bento-lfd") or str(Path(sys.executable).with_name("bento-lfd"))


def run(*args: str, cwd: Path | None = None) -> subprocess.CompletedProcess:
    return subprocess.run([BIN, *args], capture_output=True, text=True, cwd=cwd, timeout=300)


@pytest.fixture(scope="module")
def files(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    d = tmp_path_factory.mktemp("cli")
    train_csv, test_csv, weights = d / "train.csv", d / "test.csv", d / "w.npz"
    assert main(["simulate", "demonstration", "--out", str(train_csv), "--seconds", "60",
                 "--seed", "1"]) == 0
    assert main(["simulate", "demonstration", "--out", str(test_csv), "--seconds", "30",
                 "--seed", "2"]) == 0
    assert main(["train", str(train_csv), "--out", str(weights), "--minutes", "4",
                 "--json"]) == 0
    return {"dir": d, "train": train_csv, "test": test_csv, "weights": weights}


def test_train_json_contract(files: dict, capsys: pytest.CaptureFixture) -> None:
    out = files["dir"] / "w2.npz"
    assert main(["train", str(files["train"]), "--out", str(out), "--minutes", "2",
                 "--seed", "5", "--json"]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert {"ticks", "seconds", "realtime_factor", "curve"} <= doc.keys()
    assert doc["ticks"] == 3000 and doc["seconds"] == pytest.approx(120.0)
    assert doc["realtime_factor"] > 0
    assert set(doc["curve"][0]["mae"]) == {"wrist_flex", "wrist_rot", "hand"}
    assert out.exists()


def test_evaluate_json_contract_and_plot(files: dict, capsys: pytest.CaptureFixture) -> None:
    png = files["dir"] / "traj.png"
    capsys.readouterr()
    assert main(["evaluate", str(files["test"]), "--weights", str(files["weights"]),
                 "--json", "--plot", str(png)]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert set(doc) == {"wrist_flex", "wrist_rot", "hand"}
    for v in doc.values():
        assert set(v) == {"acrl_mae", "acrl_greedy_mae", "reactive_mae"}
        assert all(np.isfinite(x) and x >= 0 for x in v.values())
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_console_script_train_has_no_progress_bar_when_piped(files: dict) -> None:
    r = run("train", str(files["train"]), "--out", str(files["dir"] / "w3.npz"),
            "--minutes", "1")
    assert r.returncode == 0, r.stderr
    assert "\r" not in r.stderr and "real time" in r.stdout


def test_usage_errors_exit_2(capsys: pytest.CaptureFixture) -> None:
    assert main([]) == 2
    assert main(["train"]) == 2
    assert main(["frobnicate"]) == 2


def _bad_csv(files: dict, name: str, edit) -> Path:  # type: ignore[no-untyped-def]
    lines = files["train"].read_text().splitlines()
    lines = edit(lines)
    p = files["dir"] / name
    p.write_text("\n".join(lines) + "\n")
    return p


def _cell(lines: list[str], row: int, col: str, value: str) -> list[str]:
    header = lines[0].split(",")
    cells = lines[row].split(",")
    cells[header.index(col)] = value
    lines[row] = ",".join(cells)
    return lines


@pytest.mark.parametrize("name, edit, expect", [
    ("missing.csv", lambda ls: [",".join(c for c in ln.split(",")[:2] + ln.split(",")[3:])
                               for ln in ls], "column 'elbow'"),
    ("nan.csv", lambda ls: _cell(ls, 5, "emg_diff", "nan"), "line 6"),
    ("time.csv", lambda ls: _cell(ls, 9, "t", "0.0"), "line 10"),
    ("limit.csv", lambda ls: _cell(ls, 20, "target_hand", "9.0"), "target_hand"),
])
def test_bad_demonstration_is_a_clear_error(files: dict, name: str, edit, expect: str) -> None:
    bad = _bad_csv(files, name, edit)
    r = run("train", str(bad), "--out", str(files["dir"] / "never.npz"), "--minutes", "1")
    assert r.returncode == 2
    assert expect in r.stderr and name in r.stderr
    assert "Traceback" not in r.stderr
    assert not (files["dir"] / "never.npz").exists()


def test_corrupt_weights_are_a_clear_error(files: dict) -> None:
    data = bytearray(files["weights"].read_bytes())
    data[len(data) // 2] ^= 0xFF
    bad = files["dir"] / "corrupt.npz"
    bad.write_bytes(bytes(data))
    r = run("evaluate", str(files["test"]), "--weights", str(bad))
    assert r.returncode == 2 and "corrupt.npz" in r.stderr and "Traceback" not in r.stderr
    trunc = files["dir"] / "trunc.npz"
    trunc.write_bytes(files["weights"].read_bytes()[:1000])
    r = run("evaluate", str(files["test"]), "--weights", str(trunc))
    assert r.returncode == 2 and "trunc.npz" in r.stderr and "Traceback" not in r.stderr


def test_weights_for_another_tile_coder_are_refused(files: dict) -> None:
    cfg = files["dir"] / "t32.toml"
    cfg.write_text("[policy]\ntilings = 32\n")
    r = run("evaluate", str(files["test"]), "--weights", str(files["weights"]), "--config",
            str(cfg))
    assert r.returncode == 2
    assert "tiles.tilings" in r.stderr and "25" in r.stderr and "32" in r.stderr


def test_bad_config_exits_2_naming_the_key(files: dict) -> None:
    cfg = files["dir"] / "bad.toml"
    cfg.write_text("[safety]\nmax_velocity = -1\n")
    r = run("train", str(files["train"]), "--out", str(files["dir"] / "x.npz"), "--config",
            str(cfg))
    assert r.returncode == 2
    assert "safety.max_velocity" in r.stderr and "bad.toml" in r.stderr
    assert "Traceback" not in r.stderr


def test_progress_bar_on_a_terminal(files: dict) -> None:
    code, text = run_on_pty([BIN, "train", str(files["train"]), "--out",
                             str(files["dir"] / "tty.npz"), "--minutes", "3"])
    assert code == 0, text
    assert "training [" in text and "100.0%" in text and "\r" in text


# ---- demonstration checks: ranges and number syntax (exit 2, naming file, line, column) ------

@pytest.mark.parametrize("name, edit, expect", [
    ("elbow.csv", lambda ls: _cell(ls, 12, "elbow", "1e308"),
     ["column 'elbow', line 13", "1e+308", "[2.737, 3.942]"]),
    ("elbow_vel.csv", lambda ls: _cell(ls, 30, "elbow_vel", "-1e308"),
     ["column 'elbow_vel', line 31", "-1e+308 rad/s", "±3 rad/s"]),
    ("measured.csv", lambda ls: _cell(ls, 8, "hand", "40.0"),
     ["column 'hand', line 9", "measured angle 40.0", "[2.958, 4.295]"]),
    ("underscore.csv", lambda ls: _cell(ls, 7, "emg_diff", "0_1"),
     ["column 'emg_diff', line 8", "not a number: '0_1'"]),
    ("nbsp.csv", lambda ls: _cell(ls, 7, "elbow", "\u00a03.3"),
     ["column 'elbow', line 8", "not a number"]),
])
def test_out_of_range_or_odd_cells_are_clear_errors(files: dict, name: str, edit,
                                                    expect: list[str]) -> None:
    bad = _bad_csv(files, name, edit)
    r = run("train", str(bad), "--out", str(files["dir"] / "never.npz"), "--minutes", "1")
    assert r.returncode == 2, r.stderr
    assert name in r.stderr and "Traceback" not in r.stderr
    for e in expect:
        assert e in r.stderr, r.stderr
    assert not (files["dir"] / "never.npz").exists()


# ---- a recording without its manifest -------------------------------------------------------

def _recording(files: dict, name: str) -> Path:
    """A recording whose tick stream holds the training demonstration."""
    from daemon.recording.writer import Recorder
    from policy.demonstration import read_csv

    demo = read_csv(files["train"])
    fields = [("t", "<f8"), ("emg_diff", "<f8"), ("elbow", "<f8"), ("elbow_vel", "<f8")]
    cols = {"t": demo.t + 5.0, "emg_diff": demo.emg_diff, "elbow": demo.elbow,
            "elbow_vel": demo.elbow_vel}
    for j in demo.joints:
        fields += [(f"target_{j}", "<f8"), (f"pos_{j}", "<f8")]
        cols[f"target_{j}"], cols[f"pos_{j}"] = demo.targets[j], demo.measured[j]
    d = files["dir"] / name
    with Recorder(d, {"config": {}}) as rec:
        rec.stream("tick", fields, 25).append(cols)
    return d


def test_export_and_train_read_a_recording_whose_manifest_is_lost(files: dict) -> None:
    d = _recording(files, "rec-lost")
    ref = files["dir"] / "ref.csv"
    r = run("export", str(d), "--out", str(ref))
    assert r.returncode == 0, r.stderr
    (d / "manifest.json").unlink()
    out = files["dir"] / "lost.csv"
    r = run("export", str(d), "--out", str(out))
    assert r.returncode == 0, r.stderr
    assert out.read_bytes() == ref.read_bytes()
    assert "WARNING" in r.stderr and "manifest.json: manifest missing" in r.stderr
    assert "stream files' own headers instead (tick.bin)" in r.stderr
    (d / "manifest.json").write_text('{"format": "bento-lfd-recording", "format_')  # truncated
    r = run("train", str(d), "--out", str(files["dir"] / "lost.npz"), "--minutes", "0.5")
    assert r.returncode == 0, r.stderr
    assert "manifest is not valid JSON" in r.stderr and "Traceback" not in r.stderr


# ---- a closed stdout: quiet, exit 141 (as a Unix tool killed by SIGPIPE) ---------------------

def _run_into_closed_pipe(*args: str) -> subprocess.CompletedProcess:
    """Run with stdout a pipe whose reader has already gone (what `| head` leaves)."""
    r, w = os.pipe()
    os.close(r)
    try:
        return subprocess.run([BIN, *args], stdout=w, stderr=subprocess.PIPE, text=True,
                              timeout=300)
    finally:
        os.close(w)


@pytest.mark.parametrize("command", ["evaluate", "evaluate-json", "probe", "simulate",
                                     "export"])
def test_a_closed_stdout_exits_quietly(files: dict, command: str) -> None:
    args = {
        "evaluate": ["evaluate", str(files["test"]), "--weights", str(files["weights"])],
        "evaluate-json": ["evaluate", str(files["test"]), "--weights", str(files["weights"]),
                          "--json"],
        "probe": ["probe", "--json"],
        "simulate": ["simulate", "demonstration", "--out", str(files["dir"] / "s.csv"),
                     "--seconds", "2"],
        "export": ["export", str(_recording(files, f"rec-{command}")), "--out",
                   str(files["dir"] / "e.csv")],
    }[command]
    r = _run_into_closed_pipe(*args)
    assert r.returncode == 141, r.stderr
    for noise in ("BrokenPipe", "internal error", "Exception ignored", "Traceback"):
        assert noise not in r.stderr, r.stderr


def test_a_broken_pipe_elsewhere_is_still_an_internal_error(
        monkeypatch: pytest.MonkeyPatch, capfd: pytest.CaptureFixture[str]) -> None:
    from daemon.app.commands import probe

    def broken(args: object) -> int:
        raise BrokenPipeError(32, "Broken pipe")  # e.g. a device socket, not stdout

    monkeypatch.setattr(probe, "run", broken)
    assert main(["probe"]) == 1
    assert "internal error: BrokenPipeError" in capfd.readouterr().err


# ---- the parser: one module per command ------------------------------------------------------

def test_each_command_is_its_own_module_in_help_order() -> None:
    import argparse

    from daemon.app import cli

    names = ["demo", "run", "train", "evaluate", "compare", "export", "probe", "simulate",
             "calibrate", "status", "dashboard"]
    assert [m.__name__.rsplit(".", 1)[1] for m in cli.COMMANDS] == names
    parser = cli.build_parser()
    sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    assert list(sub.choices) == names
    minimal = {"train": ["d.csv", "--out", "w.npz"], "evaluate": ["d.csv", "--weights", "w"],
               "export": ["rec", "--out", "e.csv"], "simulate": ["arm"],
               "calibrate": ["emg"],
               "compare": ["a.toml", "--demo", "d.csv", "--test", "t.csv"]}
    for module, name in zip(cli.COMMANDS, names, strict=True):
        args = parser.parse_args([name, *minimal.get(name, [])])
        assert args.func is module.run, name
