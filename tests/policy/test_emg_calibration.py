"""EMG calibration file (round trip, every validation error names the file and the key) and
the guided rest / maximum-contraction procedure against a scripted EMG source."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from drivers.base import EmgBlock
from policy.emg import EmgNormalisation
from policy.emg_calibration import (
    FORMAT,
    EmgCalibrationError,
    calibrate,
    calibration_document,
    load_calibration,
    normalisation_from_recordings,
    save_calibration,
)

MUSCLES = {"biceps": [1, 2], "triceps": [3, 4]}


def norm16() -> EmgNormalisation:
    rest = np.linspace(0.005, 0.02, 16)
    return EmgNormalisation(rest, rest + np.linspace(0.5, 1.2, 16))


def test_round_trip_and_documented_keys(tmp_path: Path) -> None:
    p = tmp_path / "emg.json"
    save_calibration(p, norm16(), tau=0.037, how={"method": "test", "seconds": 5},
                     when="2025-03-01T10:15:00Z")
    doc = json.loads(p.read_text())
    assert list(doc) == ["format", "version", "channels", "rest", "mvc", "tau", "when", "how"]
    assert doc["format"] == FORMAT and doc["version"] == 1 and doc["channels"] == 16
    cal = load_calibration(p, n_channels=16, tau=0.037)
    assert cal.normalisation == norm16()
    assert (cal.tau, cal.when, cal.how) == (0.037, "2025-03-01T10:15:00Z",
                                            {"method": "test", "seconds": 5})
    assert [f.name for f in tmp_path.iterdir()] == ["emg.json"]  # no temporary left behind
    doc = calibration_document(norm16(), tau=0.05)
    assert doc["when"].endswith("Z")


def write(tmp_path: Path, **changes) -> Path:
    doc = calibration_document(norm16(), tau=0.037, when="2025-03-01T10:15:00Z")
    for k, v in changes.items():
        if v is KeyError:
            del doc[k]
        else:
            doc[k] = v
    p = tmp_path / "bad.json"
    p.write_text(json.dumps(doc))
    return p


@pytest.mark.parametrize(("changes", "message"), [
    ({"format": "bento-lfd-weights"}, "format"),
    ({"version": 2}, "newer bento-lfd"),
    ({"version": "1"}, "version"),
    ({"extra": 1}, "unknown key 'extra'"),
    ({"tau": KeyError}, "missing key 'tau'"),
    ({"channels": 0}, "channels"),
    ({"rest": [0.01] * 15}, "rest: expected a list of 16"),
    ({"mvc": [1.0] * 15 + ["x"]}, "mvc: slot 16"),
    ({"rest": [0.01] * 15 + [True]}, "rest: slot 16"),
    ({"rest": [-0.01] + [0.01] * 15}, "rest: slot 1"),
    ({"mvc": [0.001] * 16}, "mvc: slot 1"),
    ({"tau": 0.0}, "tau"),
    ({"when": "yesterday"}, "when"),
    ({"how": "by hand"}, "how"),
])
def test_invalid_files_name_the_file_and_the_problem(tmp_path: Path, changes, message) -> None:
    p = write(tmp_path, **changes)
    with pytest.raises(EmgCalibrationError) as e:
        load_calibration(p)
    assert str(e.value).startswith(str(p))
    assert message in str(e.value)


def test_unreadable_files_and_expectations(tmp_path: Path) -> None:
    missing = tmp_path / "nope.json"
    with pytest.raises(EmgCalibrationError, match="no such file"):
        load_calibration(missing)
    p = tmp_path / "broken.json"
    p.write_text('{"format": ')
    with pytest.raises(EmgCalibrationError, match=r"not valid JSON \(line 1"):
        load_calibration(p)
    p.write_text("[1, 2]")
    with pytest.raises(EmgCalibrationError, match="JSON object"):
        load_calibration(p)
    p.write_text('{"format": "bento-lfd-emg-calibration", "version": 1, "rest": NaN}')
    with pytest.raises(EmgCalibrationError):
        load_calibration(p)
    good = write(tmp_path)
    with pytest.raises(EmgCalibrationError, match="source has 8"):
        load_calibration(good, n_channels=8)
    with pytest.raises(EmgCalibrationError, match="recalibrate"):
        load_calibration(good, tau=0.05)


# -- the procedure ----------------------------------------------------------------------------


class ScriptedSource:
    """An EMG source whose user does what the last prompt said (rest or contract a muscle)
    after a reaction time; blocks of 27 samples at 2 kHz on a fake clock."""

    def __init__(self, loose: int | None = None, backlog_v: float = 0.0) -> None:
        self.n_channels = 16
        self.rate = 2000.0
        self.t = 100.0
        self.index = 0
        self.doing = "rest"
        self.since = 0.0
        self.loose = loose
        self.backlog_v = backlog_v
        self.rng = np.random.default_rng(0)
        self.prompts: list[str] = []

    def clock(self) -> float:
        return self.t

    async def prompt(self, text: str) -> None:
        self.prompts.append(text)
        self.doing = next((m for m in MUSCLES if m in text), "rest")
        self.since = self.t
        self.t += 2.0  # the user reads, gets ready; the driver buffers meanwhile
        self.pending_backlog = True

    async def read(self) -> EmgBlock:
        n = 27
        sigma = np.full(16, 0.01)
        reacting = self.t - self.since < 2.2  # still settling just after the prompt
        if self.doing != "rest" and not reacting:
            for s in MUSCLES[self.doing]:
                if s != self.loose:
                    sigma[s - 1] = 0.8
        if getattr(self, "pending_backlog", False) and self.backlog_v:
            self.pending_backlog = False
            # stale samples from before the prompt returned: must be skipped
            t_last = self.since + 1.0
            return EmgBlock(t=t_last, rate_hz=self.rate,
                            emg=np.full((n, 16), self.backlog_v), first_index=0)
        emg = self.rng.normal(0.0, 1.0, (n, 16)) * sigma
        self.t += n / self.rate
        self.index += n
        return EmgBlock(t=self.t, rate_hz=self.rate, emg=emg, first_index=self.index - n)


async def test_guided_calibration_measures_rest_and_each_muscle() -> None:
    src = ScriptedSource(backlog_v=1000.0)
    report: dict = {}
    norm = await calibrate(src, MUSCLES, 2.0, src.prompt, clock=src.clock, report=report)
    assert len(src.prompts) == 3
    assert "Relax" in src.prompts[0] and "biceps" in src.prompts[1] \
        and "triceps" in src.prompts[2]
    mean_abs = math.sqrt(2 / math.pi)
    np.testing.assert_allclose(norm.rest, 0.01 * mean_abs, rtol=0.1)
    for s in (1, 2, 3, 4):
        assert 0.8 * mean_abs * 0.9 < norm.mvc[s - 1] < 0.8 * mean_abs * 1.5
    assert np.all(norm.mvc < 1.0)  # the 1000 V backlog before the prompt was skipped
    assert report["unassigned"] == list(range(5, 17))
    assert report["muscles"] == MUSCLES and report["seconds"] == 2.0
    assert report["samples"] == 4000


async def test_every_instruction_carries_a_cue_tag() -> None:
    """A program (the simulated person, a script) can follow the printed cues."""
    src = ScriptedSource()
    said: list[str] = []
    await calibrate(src, MUSCLES, 1.0, src.prompt, clock=src.clock, announce=said.append)
    assert [p.split("]")[0] for p in src.prompts] == ["[cue rest", "[cue biceps",
                                                      "[cue triceps"]
    assert said == ["[cue relax] Recorded: relax."]


class PersonSource:
    """The virtual person's raw EMG at 2 kHz on a fake clock; the person hears the prompts."""

    def __init__(self, seed: int) -> None:
        from drivers.sim.person import VirtualPerson

        self.person = VirtualPerson(seed)
        self.n_channels = 16
        self.t = 20.0  # person time, mid-curls
        self.sensors = [(1, "biceps"), (2, "biceps"), (3, "triceps"), (4, "triceps")]

    def clock(self) -> float:
        return self.t

    async def prompt(self, text: str) -> None:
        self.person.hear(text, self.t)
        self.t += 2.0  # timed: the recording starts a while after the cue

    async def read(self) -> EmgBlock:
        n = 27
        ts = self.t + np.arange(1, n + 1) / 2000.0
        emg = np.zeros((n, 16))
        emg[:, :4] = self.person.raw_emg(ts, self.sensors)
        self.t = float(ts[-1])
        return EmgBlock(t=self.t, rate_hz=2000.0, emg=emg, first_index=0)


async def test_calibrating_the_virtual_person_finds_its_surface_emg_levels() -> None:
    """The procedure, the person following its cues: rest at the baseline noise (a few µV),
    MVC at the person's full-activation level (a few tenths of a mV) times each sensor's
    gain, so the normalised levels span 0..1 on every sensor alike."""
    src = PersonSource(3)
    norm = await calibrate(src, MUSCLES, 3.0, src.prompt, clock=src.clock)
    p = src.person.params
    for slot in (1, 2, 3, 4):
        g = src.person.sensor_gain(slot)
        assert 0.8 * g * p.baseline_volts < norm.rest[slot - 1] < 1.3 * g * p.baseline_volts
        assert (g * p.mvc_volts * p.mvc_effort[0] < norm.mvc[slot - 1]
                < 1.3 * g * p.mvc_volts), slot
    assert np.all(norm.mvc[:4] > 50 * norm.rest[:4])


async def test_a_loose_electrode_is_named() -> None:
    src = ScriptedSource(loose=3)
    with pytest.raises(EmgCalibrationError, match=r"triceps \(slot 3\)"):
        await calibrate(src, MUSCLES, 1.0, src.prompt, clock=src.clock)


async def test_muscle_specification_is_checked() -> None:
    src = ScriptedSource()
    with pytest.raises(EmgCalibrationError, match="both biceps and triceps"):
        await calibrate(src, {"biceps": [1, 2], "triceps": [2]}, 1.0, src.prompt)
    with pytest.raises(EmgCalibrationError, match=r"outside 1\.\.16"):
        await calibrate(src, {"biceps": [17]}, 1.0, src.prompt)
    with pytest.raises(EmgCalibrationError, match="seconds"):
        await calibrate(src, MUSCLES, 0.0, src.prompt)
    assert src.prompts == []  # nothing asked of the user before the checks


def test_levels_match_the_pipelines_definition() -> None:
    """One definition of the levels: the same as EmgNormalisation.from_recordings."""
    rng = np.random.default_rng(1)
    rest = rng.normal(0, 0.01, (4000, 4))
    bi = rng.normal(0, 1.0, (4000, 4)) * np.array([0.7, 0.6, 0.01, 0.01])
    tri = rng.normal(0, 1.0, (4000, 4)) * np.array([0.01, 0.01, 0.9, 0.5])
    norm, unassigned = normalisation_from_recordings(
        rest, {"biceps": bi, "triceps": tri}, {"biceps": [1, 2], "triceps": [3, 4]})
    ref_bi = EmgNormalisation.from_recordings(rest, bi)
    ref_tri = EmgNormalisation.from_recordings(rest, tri)
    np.testing.assert_allclose(norm.rest, ref_bi.rest)
    np.testing.assert_allclose(norm.mvc[:2], ref_bi.mvc[:2])
    np.testing.assert_allclose(norm.mvc[2:], ref_tri.mvc[2:])
    assert unassigned == []
