"""`bento-lfd compare`: the table, its JSON, the plots, and that a row is what `train` +
`evaluate` give for the same seed."""

from __future__ import annotations

import contextlib
import io
import json
import math
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from daemon_kit import run_on_pty

from daemon.app.cli import main

MINUTES = "0.5"
DEFAULT_JOINTS = ["wrist_flex", "wrist_rot", "hand"]
BIN = shutil.which("bento-lfd") or str(Path(sys.executable).with_name("bento-lfd"))


@pytest.fixture(scope="module")
def files(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    d = tmp_path_factory.mktemp("compare")
    train_csv, test_csv = d / "train.csv", d / "test.csv"
    assert main(["simulate", "demonstration", "--out", str(train_csv), "--seconds", "60",
                 "--seed", "1"]) == 0
    assert main(["simulate", "demonstration", "--out", str(test_csv), "--seconds", "30",
                 "--seed", "2"]) == 0
    paper = d / "paper.toml"
    paper.write_text("# the embedded defaults: the paper's state and reward\n")
    normalised = d / "normalised.toml"
    normalised.write_text('[policy]\nupdate = "normalised"\n')
    hand = d / "hand_only.toml"
    hand.write_text('[policy]\njoints = ["hand"]\n')
    return {"dir": d, "train": train_csv, "test": test_csv, "paper": paper,
            "normalised": normalised, "hand": hand}


def _compare(files: dict, capsys: pytest.CaptureFixture, *configs: str,
             extra: tuple[str, ...] = ()) -> dict:
    capsys.readouterr()
    rc = main(["compare", *(str(files[c]) for c in configs), "--demo", str(files["train"]),
               "--test", str(files["test"]), "--seeds", "2", "--minutes", MINUTES, "--json",
               *extra])
    assert rc == 0, capsys.readouterr().err
    return json.loads(capsys.readouterr().out)


@pytest.fixture(scope="module")
def two_configs(files: dict) -> dict:
    """compare --json of the paper's and the normalised configuration (2 seeds, plots).
    A module-scoped fixture cannot take capsys: stdout is captured by hand."""
    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        rc = main(["compare", str(files["paper"]), str(files["normalised"]), "--demo",
                   str(files["train"]), "--test", str(files["test"]), "--seeds", "2",
                   "--minutes", MINUTES, "--json", "--plot", str(files["dir"] / "plots")])
    assert rc == 0
    return json.loads(out.getvalue())


def test_json_shape(two_configs: dict, files: dict) -> None:
    doc = two_configs
    assert doc["seeds"] == [0, 1]
    assert doc["demonstration"] == str(files["train"]) and doc["test"] == str(files["test"])
    assert [c["name"] for c in doc["configs"]] == ["paper", "normalised"]
    for c in doc["configs"]:
        assert c["config"].endswith(f"{c['name']}.toml")
        assert c["joints"] == DEFAULT_JOINTS and list(c["results"]) == DEFAULT_JOINTS
        assert c["seeds"] == [0, 1] and c["diverged_seeds"] == []
        assert c["minutes"] == pytest.approx(0.5)
        assert len(c["realtime_factor"]["runs"]) == 2 and c["realtime_factor"]["mean"] > 0
        for j in DEFAULT_JOINTS:
            r = c["results"][j]
            assert set(r) == {"greedy_mae", "lag_s", "lag_correlation", "jerk",
                              "reactive_mae", "target_jerk"}
            mae = r["greedy_mae"]
            assert len(mae["runs"]) == 2 and all(v >= 0 for v in mae["runs"])
            assert mae["mean"] == pytest.approx(np.mean(mae["runs"]))
            assert mae["sd"] == pytest.approx(np.std(mae["runs"], ddof=1))
            assert all(-2.0 <= v <= 2.0 for v in r["lag_s"]["runs"] if v is not None)
            assert r["jerk"]["mean"] >= 0 and r["target_jerk"] > 0


def test_the_configurations_differ(two_configs: dict) -> None:
    paper, normalised = two_configs["configs"]
    assert paper["results"]["hand"]["greedy_mae"]["runs"] != \
        normalised["results"]["hand"]["greedy_mae"]["runs"]
    # The reactive baseline and the target do not depend on the learner.
    for j in DEFAULT_JOINTS:
        assert paper["results"][j]["target_jerk"] == normalised["results"][j]["target_jerk"]
        assert paper["results"][j]["reactive_mae"]["runs"] == \
            normalised["results"][j]["reactive_mae"]["runs"]


@pytest.mark.parametrize(("config", "seed"), [("paper", 1), ("normalised", 0)])
def test_a_row_is_what_train_and_evaluate_give(files: dict, two_configs: dict,
                                               capsys: pytest.CaptureFixture, config: str,
                                               seed: int) -> None:
    weights = files["dir"] / f"{config}-{seed}.npz"
    assert main(["train", str(files["train"]), "--out", str(weights), "--config",
                 str(files[config]), "--minutes", MINUTES, "--seed", str(seed), "--json"]) == 0
    capsys.readouterr()
    assert main(["evaluate", str(files["test"]), "--weights", str(weights), "--config",
                 str(files[config]), "--json"]) == 0
    ev = json.loads(capsys.readouterr().out)
    row = next(c for c in two_configs["configs"] if c["name"] == config)
    for j in DEFAULT_JOINTS:
        # Bit for bit: the same replay, the same weights, the same evaluation.
        assert row["results"][j]["greedy_mae"]["runs"][seed] == ev[j]["acrl_greedy_mae"]
        assert row["results"][j]["reactive_mae"]["runs"][seed] == ev[j]["reactive_mae"]


def test_plots_one_png_per_joint(two_configs: dict, files: dict) -> None:
    pngs = sorted(Path(p).name for p in two_configs["plots"])
    assert pngs == sorted(f"compare_{j}.png" for j in DEFAULT_JOINTS)
    for name in pngs:
        data = (files["dir"] / "plots" / name).read_bytes()
        assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 10_000


def test_each_configuration_shows_its_own_joints(files: dict,
                                                 capsys: pytest.CaptureFixture) -> None:
    capsys.readouterr()
    assert main(["compare", str(files["paper"]), str(files["hand"]), "--demo",
                 str(files["train"]), "--test", str(files["test"]), "--seeds", "1",
                 "--seed-base", "3", "--minutes", MINUTES]) == 0
    out = capsys.readouterr().out
    lines = [ln for ln in out.splitlines() if ln.startswith("| ")]
    assert lines[0].startswith("| config | joint | greedy MAE (rad) | lag (s) | jerk")
    rows = [[c.strip() for c in ln.strip("|").split("|")] for ln in lines[1:]]
    assert [r[1] for r in rows] == [*DEFAULT_JOINTS, "hand"]
    assert [r[0] for r in rows] == ["paper", "", "", "hand_only"]
    assert rows[0][6].endswith("×") and rows[3][6].endswith("×")
    assert "seeds 3..3" in out
    for r in rows:
        assert " ± " in r[2] and " ± " in r[4]


def test_a_one_joint_configuration_plots_its_joint(files: dict,
                                                  capsys: pytest.CaptureFixture) -> None:
    doc = _compare(files, capsys, "hand", extra=("--plot", str(files["dir"] / "hand_plots")))
    (c,) = doc["configs"]
    assert c["joints"] == ["hand"]
    assert all(math.isfinite(v) for v in c["results"]["hand"]["greedy_mae"]["runs"])
    assert [Path(p).name for p in doc["plots"]] == ["compare_hand.png"]


def test_a_bad_configuration_exits_2_naming_file_and_key(files: dict,
                                                         capsys: pytest.CaptureFixture
                                                         ) -> None:
    bad = files["dir"] / "bad.toml"
    bad.write_text("[policy]\ngama = 0.9\n")
    capsys.readouterr()
    assert main(["compare", str(files["paper"]), str(bad), "--demo", str(files["train"]),
                 "--test", str(files["test"]), "--seeds", "1", "--minutes", MINUTES]) == 2
    captured = capsys.readouterr()
    assert str(bad) in captured.err and "policy.gama" in captured.err
    assert captured.out == ""  # refused before any training
    missing = files["dir"] / "missing.toml"
    assert main(["compare", str(missing), "--demo", str(files["train"]), "--test",
                 str(files["test"])]) == 2
    assert str(missing) in capsys.readouterr().err


@pytest.mark.parametrize(("extra", "expect"), [
    (("--seeds", "0"), "--seeds must be >= 1"),
    (("--seed-base", "-1"), "--seed must be >= 0"),
    (("--minutes", "0"), "--minutes must be > 0"),
])
def test_bad_options_exit_2(files: dict, capsys: pytest.CaptureFixture,
                            extra: tuple[str, ...], expect: str) -> None:
    capsys.readouterr()
    assert main(["compare", str(files["paper"]), "--demo", str(files["train"]), "--test",
                 str(files["test"]), *extra]) == 2
    assert expect in capsys.readouterr().err


def test_a_plot_path_that_is_a_file_exits_2(files: dict, capsys: pytest.CaptureFixture) -> None:
    capsys.readouterr()
    assert main(["compare", str(files["paper"]), "--demo", str(files["train"]), "--test",
                 str(files["test"]), "--plot", str(files["train"])]) == 2
    assert "not a directory" in capsys.readouterr().err


def test_a_missing_demonstration_exits_2_naming_it(files: dict,
                                                   capsys: pytest.CaptureFixture) -> None:
    gone = files["dir"] / "gone.csv"
    capsys.readouterr()
    assert main(["compare", str(files["paper"]), "--demo", str(files["train"]), "--test",
                 str(gone)]) == 2
    assert str(gone) in capsys.readouterr().err


def _recording(files: dict, seconds: float) -> Path:
    """A recording whose tick stream holds the first `seconds` of the training demonstration
    (appended in one go: the recorder must be allowed that much in flight)."""
    from daemon.recording.writer import Recorder
    from policy.demonstration import read_csv

    demo = read_csv(files["train"])
    n = round(seconds / 0.04) + 1
    fields = [("t", "<f8"), ("emg_diff", "<f8"), ("elbow", "<f8"), ("elbow_vel", "<f8")]
    cols = {"t": demo.t[:n] + 5.0, "emg_diff": demo.emg_diff[:n], "elbow": demo.elbow[:n],
            "elbow_vel": demo.elbow_vel[:n]}
    for j in demo.joints:
        fields += [(f"target_{j}", "<f8"), (f"pos_{j}", "<f8")]
        cols[f"target_{j}"], cols[f"pos_{j}"] = demo.targets[j][:n], demo.measured[j][:n]
    d = files["dir"] / "recording"
    with Recorder(d, {"config": {}}, max_buffer_s=seconds + 10.0) as rec:
        rec.stream("tick", fields, 25).append(cols)
    return d


def test_a_recording_trains_as_its_exported_csv_does(files: dict,
                                                     capsys: pytest.CaptureFixture) -> None:
    rec = _recording(files, 40.0)
    exported = files["dir"] / "recording.csv"
    assert main(["export", str(rec), "--out", str(exported)]) == 0
    runs = []
    for demo in (rec, exported):
        capsys.readouterr()
        assert main(["compare", str(files["paper"]), str(files["hand"]), "--demo", str(demo),
                     "--test", str(files["test"]), "--seeds", "2", "--minutes", MINUTES,
                     "--json"]) == 0
        doc = json.loads(capsys.readouterr().out)
        runs.append([c["results"][j]["greedy_mae"]["runs"] for c in doc["configs"]
                     for j in c["joints"]])
    assert runs[0] == runs[1]
    assert all(math.isfinite(v) for row in runs[0] for v in row)


def _args(files: dict) -> list[str]:
    return ["compare", str(files["paper"]), str(files["hand"]), "--demo", str(files["train"]),
            "--test", str(files["test"]), "--seeds", "2", "--minutes", MINUTES]


def test_no_progress_bar_when_piped(files: dict) -> None:
    r = subprocess.run([BIN, *_args(files)], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    assert "\r" not in r.stderr and "| paper | wrist_flex |" in r.stdout


def test_progress_bar_on_a_terminal(files: dict) -> None:
    code, text = run_on_pty([BIN, *_args(files)])
    assert code == 0, text
    assert "paper [" in text and "hand_only [" in text and "100.0%" in text and "\r" in text


def test_the_benchmark_settings_run(files: dict, capsys: pytest.CaptureFixture) -> None:
    """benchmarks/configs/*.toml are valid and compare runs them on a demonstration generated
    under the widest of them (the shoulder learns too): each shows its own joints."""
    configs = Path(__file__).resolve().parents[3] / "benchmarks" / "configs"
    names = ["paper", "joint_inputs", "velocity", "shoulder", "eight_inputs"]
    demos = []
    for seconds, seed in (("40", "5"), ("20", "6")):
        demos.append(files["dir"] / f"wide-{seed}.csv")
        assert main(["simulate", "demonstration", "--config", str(configs / "shoulder.toml"),
                     "--out", str(demos[-1]), "--seconds", seconds, "--seed", seed]) == 0
    capsys.readouterr()
    assert main(["compare", *(str(configs / f"{n}.toml") for n in names), "--demo",
                 str(demos[0]), "--test", str(demos[1]), "--seeds", "1", "--minutes", "0.2",
                 "--json"]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert [c["name"] for c in doc["configs"]] == names
    by_name = {c["name"]: c for c in doc["configs"]}
    assert by_name["shoulder"]["joints"] == ["shoulder", *DEFAULT_JOINTS]
    for c in doc["configs"]:
        for j in c["joints"]:
            assert math.isfinite(c["results"][j]["greedy_mae"]["mean"])
    # Other inputs, another reward: other learning, on the same targets.
    paper = by_name["paper"]["results"]["hand"]
    for other in ("joint_inputs", "velocity", "eight_inputs"):
        res = by_name[other]["results"]["hand"]
        assert res["greedy_mae"]["runs"] != paper["greedy_mae"]["runs"]
        assert res["target_jerk"] == paper["target_jerk"]
