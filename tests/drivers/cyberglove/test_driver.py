"""CyberGlove driver and calibration, against the wire-level simulator through a real pty."""

from __future__ import annotations

import asyncio
import itertools
import json
import math
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

from drivers.base import DeviceError, GloveDriver
from drivers.cyberglove import protocol as P
from drivers.cyberglove.calibration import (
    DEFAULT_POSES,
    FORMAT,
    Calibration,
    CalibrationError,
    CalibrationPose,
    calibrate,
    default_calibration,
    load_calibration,
)
from drivers.cyberglove.driver import BUZZ_PATTERNS, CyberGlove, probe
from drivers.sim.cyberglove.glove import GloveSimulator
from drivers.sim.person import VirtualPerson
from policy.targets import TargetMap

BENTO = {"wrist_flex": (1.212, 5.105), "wrist_rot": (1.577, 4.714), "hand": (2.958, 4.295)}
PITCH, FINGERS = 16, [4, 5, 6, 7]  # 18-sensor wrist pitch; index/middle MCP and PIP


@pytest.fixture
def sim(tmp_path: Path) -> Iterator[GloveSimulator]:
    s = GloveSimulator(seed=3, link=tmp_path / "glove")
    s.start()
    yield s
    s.stop()


def glove_on(path: str, **kw) -> CyberGlove:
    """A driver with timeouts that a loaded CI machine cannot trip by accident."""
    kw.setdefault("stale_periods", 100.0)
    kw.setdefault("reply_timeout_s", 3.0)
    return CyberGlove(path, **kw)


async def read_n(glove: CyberGlove, n: int) -> list:
    return [await glove.read() for _ in range(n)]


async def read_until_error(glove: CyberGlove, limit: int = 100_000) -> DeviceError:
    for _ in range(limit):
        try:
            await glove.read()
        except DeviceError as exc:
            return exc
    raise AssertionError("no DeviceError")


async def test_streams_calibrated_records(sim: GloveSimulator) -> None:
    glove = glove_on(sim.path, timestamps=True, status_byte=True)
    assert isinstance(glove, GloveDriver)
    await glove.connect()
    try:
        recs = await read_n(glove, 50)
    finally:
        await glove.close()
    cal = default_calibration(18)
    for r in recs:
        assert r.angles.shape == (18,) and r.raw.dtype == np.uint8
        np.testing.assert_allclose(r.angles, cal.apply(r.raw))
        assert r.status == 1
    ticks = np.array([r.ticks for r in recs])
    assert np.all(np.diff(ticks) == 1152)  # 100 Hz: w1·w2 = 1152 ticks per record
    assert all(b.t >= a.t for a, b in itertools.pairwise(recs))
    assert glove.info["sensors"] == 18 and glove.info["hand"] == "right"
    assert glove.info["status"] == 3 and glove.info["cybertouch"]
    assert glove.info["period_words"] == [1152, 1]
    assert glove.stats.lost == glove.stats.gaps == glove.stats.garbage_bytes == 0


async def test_connect_stops_a_running_stream_and_drains(tmp_path: Path) -> None:
    # a glove left streaming by an earlier session, its records piled up in the port
    with GloveSimulator(seed=1, streaming=True, link=tmp_path / "g") as sim:
        time.sleep(0.2)
        glove = glove_on(sim.path, timestamps=True)
        await glove.connect()
        try:
            recs = await read_n(glove, 10)
        finally:
            await glove.close()
        cmds = list(sim.commands)
        assert cmds[0] == P.StopStream()
        assert P.StartStream() in cmds and cmds.index(P.Query("G")) < cmds.index(
            P.StartStream())
        # only records of the new stream (timestamps on) were delivered, in step
        assert all(r.ticks is not None for r in recs)
        assert np.all(np.diff([r.ticks for r in recs]) == 1152)


async def test_queries_a_22_sensor_left_glove_without_touch(tmp_path: Path) -> None:
    with GloveSimulator(seed=2, n_sensors=22, right_handed=False, cybertouch=False,
                        link=tmp_path / "g") as sim:
        glove = glove_on(sim.path, n_sensors=22)
        await glove.connect()
        try:
            rec = await glove.read()
            assert rec.angles.shape == (22,) and glove.n_sensors == 22
            assert glove.info["hand"] == "left" and not glove.cybertouch
            assert glove.buzz("record_start") is None  # no CyberTouch: ignored
        finally:
            await glove.close()
        auto = glove_on(sim.path, n_sensors=None)
        await auto.connect()
        assert auto.n_sensors == 22 and auto.calibration.n_sensors == 22
        await auto.close()


async def test_sensor_count_mismatch_names_the_setting(tmp_path: Path) -> None:
    with GloveSimulator(n_sensors=18, link=tmp_path / "g") as sim:
        glove = glove_on(sim.path, n_sensors=22)
        with pytest.raises(DeviceError, match=r"glove\.sensors = 22") as exc:
            await glove.connect()
        assert exc.value.kind == "error"


async def test_rate_is_configured(sim: GloveSimulator) -> None:
    glove = glove_on(sim.path, rate_hz=45.0, timestamps=True)
    await glove.connect()
    try:
        recs = await read_n(glove, 3)
        assert sim.period_words == (2560, 1)
        assert np.all(np.diff([r.ticks for r in recs]) == 2560)
        assert glove.stale_s == pytest.approx(100 / 45)
    finally:
        await glove.close()


async def test_stale_stream_raises_stale(sim: GloveSimulator) -> None:
    glove = CyberGlove(sim.path, stale_periods=5)
    await glove.connect()
    try:
        await read_n(glove, 3)
        sim.stall(2.0)
        exc = await read_until_error(glove)
        assert exc.kind == "stale" and "no record" in str(exc)
    finally:
        await glove.close()


async def test_unplug_then_reconnect(sim: GloveSimulator) -> None:
    glove = glove_on(sim.path)
    await glove.connect()
    await read_n(glove, 3)
    sim.unplug()
    exc = await read_until_error(glove)
    assert exc.kind == "disconnected"
    with pytest.raises(DeviceError) as again:
        await glove.read()  # stays failed until connect()
    assert again.value.kind == "disconnected"
    with pytest.raises(DeviceError) as absent:
        await glove.connect()  # the port is gone
    assert absent.value.kind == "disconnected" and "cannot open" in str(absent.value)
    sim.replug()
    await glove.connect()
    try:
        assert len(await read_n(glove, 5)) == 5 and glove.connected
    finally:
        await glove.close()
    assert not glove.connected


async def test_glove_off_its_interface_is_unplugged(sim: GloveSimulator) -> None:
    glove = glove_on(sim.path)
    await glove.connect()
    await read_n(glove, 2)
    sim.detach_glove()
    exc = await read_until_error(glove)
    assert exc.kind == "unplugged"
    with pytest.raises(DeviceError) as at_connect:
        await glove.connect()
    assert at_connect.value.kind == "unplugged" and "status 1" in str(at_connect.value)
    sim.attach_glove()
    await glove.connect()
    await read_n(glove, 2)
    await glove.close()


async def test_garbage_and_broken_records_are_skipped(sim: GloveSimulator) -> None:
    glove = glove_on(sim.path, timestamps=True)
    await glove.connect()
    try:
        await read_n(glove, 3)
        sim.inject_garbage(b"\x00noise S\x01\x02\xff?e")
        sim.corrupt_records(3)
        recs = await read_n(glove, 30)
        assert glove.stats.garbage_bytes > 0
        assert glove.stats.lost == 3  # exactly the three broken records, nothing more
        assert sim.corrupted_records == 3
        np.testing.assert_array_equal(recs[-1].raw, sim.expected_raw(recs[-1].ticks // 1152))
    finally:
        await glove.close()


async def test_buzz_patterns(sim: GloveSimulator) -> None:
    glove = glove_on(sim.path)
    await glove.connect()
    try:
        for name, steps in BUZZ_PATTERNS.items():
            sim.actuator_log.clear()
            task = glove.buzz(name)
            assert task is not None
            await task
            played = [amps for _, amps in sim.actuator_log]
            assert played == [tuple(a) for a, _ in steps] + [(0,) * 6], name
        # the start/stop patterns differ from the fault pattern, and the stream went on
        assert BUZZ_PATTERNS["fault"] != BUZZ_PATTERNS["record_start"]
        assert BUZZ_PATTERNS["record_stop"] != BUZZ_PATTERNS["record_start"]
        assert len(await read_n(glove, 5)) == 5
        with pytest.raises(ValueError, match="unknown buzz"):
            glove.buzz("nope")
        sim.actuator_log.clear()
        task = glove.buzz([((9, 9, 9, 9, 9, 9), 5.0)])
        assert task is not None
        while not sim.actuator_log:
            await asyncio.sleep(0.01)
        assert sim.actuator_log[-1][1] == (9,) * 6
    finally:
        await glove.close()  # cancels the buzz and switches the actuators off
    assert sim.actuator_log[-1][1] == (0,) * 6


async def test_probe_reports_the_glove(sim: GloveSimulator) -> None:
    info = await probe(sim.path, 115200, seconds=0.3)
    assert info["sensors"] == 18 and info["hand"] == "right" and info["status_ok"]
    assert info["cybertouch"] and info["period_words"] == [1152, 1]
    assert info["records"] > 0 and info["rate_hz_measured"] > 0
    json.dumps(info)  # plain data, for `bento-lfd probe --json`


async def test_probe_of_a_missing_port_fails_clearly(tmp_path: Path) -> None:
    with pytest.raises(DeviceError, match="cannot open") as exc:
        await probe(str(tmp_path / "nothing"), seconds=0.1)
    assert exc.value.kind == "disconnected"


async def test_short_stream_loses_no_record(tmp_path: Path) -> None:
    # the 10-minute 100 Hz soak, shortened: 30 glove-seconds (3000 records) at 10x speed;
    # every record of the schedule arrives, in order, with the person's values
    n = 3000
    with GloveSimulator(seed=5, time_scale=10.0, link=tmp_path / "g") as sim:
        glove = glove_on(sim.path, timestamps=True)
        await glove.connect()
        try:
            recs = await read_n(glove, n)
        finally:
            await glove.close()
        j = np.array([r.ticks for r in recs]) // 1152
        assert np.all(np.diff(j) == 1)  # the schedule: one record per period, none missing
        assert j[-1] - j[0] + 1 == n
        expected = sim.expected_raw(j)
        np.testing.assert_array_equal(np.array([r.raw for r in recs]), expected)
        assert glove.stats.lost == glove.stats.gaps == glove.stats.overruns == 0
        assert glove.stats.garbage_bytes == 0
        assert sim.stalled_records == sim.dropped_bytes == 0


async def test_targets_of_a_simulated_curl_follow_the_person(tmp_path: Path) -> None:
    person = VirtualPerson(11)
    with GloveSimulator(person, time_scale=10.0, link=tmp_path / "g") as sim:
        glove = glove_on(sim.path, timestamps=True)
        await glove.connect()
        try:
            recs = await read_n(glove, 1500)  # 15 s of glove time: a few curls
        finally:
            await glove.close()
    tm = TargetMap(limits=BENTO)
    pt = np.array([r.ticks for r in recs]) / P.TIMESTAMP_HZ  # the glove's sample times
    angles = np.array([r.angles for r in recs])
    truth = person.glove(pt, 18)
    roll = person.wrist_roll(pt)  # from the wrist IMU, the same for both
    got = tm.map(angles[:, PITCH], roll, angles[:, FINGERS])
    want = tm.map(truth[:, PITCH], roll, truth[:, FINGERS])
    cal = glove.calibration
    bound = {"wrist_flex": abs(tm.wrist_flex_gain) * cal.accuracy([PITCH]),
             "wrist_rot": 0.0,
             "hand": abs(tm.hand_closed_rad - tm.hand_open_rad) / tm.finger_closed_rad
             * cal.accuracy(FINGERS)}
    for j, b in bound.items():
        assert np.max(np.abs(got[j] - want[j])) <= b + 1e-9, j
    assert np.ptp(got["wrist_flex"]) > 1.0 and np.ptp(got["hand"]) > 0.7  # it is a curl


async def test_calibrate_recovers_the_gloves_response(tmp_path: Path) -> None:
    # the simulated glove's sensors respond with gains and offsets unlike the default;
    # the guided procedure, seeing only raw bytes of the poses, recovers them
    base = default_calibration(18)
    rng = np.random.default_rng(0)
    true = Calibration(base.names, base.gain * rng.uniform(1.0, 1.3, 18),
                       base.offset + rng.uniform(-0.05, 0.05, 18))
    for pose in DEFAULT_POSES:  # premise: no pose drives a sensor to the end of its range
        for name, angle in pose.angles.items():
            if name in base.names:
                i = base.names.index(name)
                assert 2 < (angle - true.offset[i]) / true.gain[i] < 253, (pose.name, name)
    with GloveSimulator(seed=0, calibration=true, link=tmp_path / "g") as sim:
        glove = glove_on(sim.path)
        await glove.connect()
        asked: list[str] = []

        async def prompt(pose: CalibrationPose) -> None:
            asked.append(pose.name)
            rest = np.full(18, 0.2)  # sensors the pose does not define sit anywhere
            sim.hold_pose([pose.angles.get(n, rest[i]) for i, n in enumerate(base.names)])

        try:
            cal = await calibrate(glove, DEFAULT_POSES, prompt, hold_s=0.12, settle_s=0.03)
        finally:
            await glove.close()
    assert asked == [p.name for p in DEFAULT_POSES]
    assert cal.names == base.names
    raw = np.arange(1, 255)[:, None]
    err = np.abs(cal.apply(raw) - true.apply(raw))
    assert err.max() < 0.02  # within a few counts of quantisation over the whole range
    path = cal.save(tmp_path / "fitted.json")
    np.testing.assert_allclose(load_calibration(path, 18).gain, cal.gain)


async def test_calibrate_refuses_an_unsteady_pose(tmp_path: Path) -> None:
    with GloveSimulator(seed=4, time_scale=20.0, link=tmp_path / "g") as sim:
        glove = glove_on(sim.path)
        await glove.connect()
        calls = 0

        async def prompt(pose: CalibrationPose) -> None:
            nonlocal calls
            calls += 1  # and the person keeps curling

        try:
            with pytest.raises(CalibrationError, match="not held still"):
                await calibrate(glove, DEFAULT_POSES[:2], prompt, hold_s=0.2, settle_s=0.0,
                                max_std_counts=0.5, retries=1)
        finally:
            await glove.close()
    assert calls == 2


# -- calibration files -------------------------------------------------------------------------


def write(tmp_path: Path, doc: object, name: str = "cal.json") -> Path:
    p = tmp_path / name
    p.write_text(doc if isinstance(doc, str) else json.dumps(doc))
    return p


def good_doc(n: int = 18) -> dict:
    return default_calibration(n).to_dict()


def test_default_calibration_ships_and_covers_both_gloves() -> None:
    c22, c18 = default_calibration(22), default_calibration(18)
    assert c22.names == P.SENSORS_22 and c18.names == P.SENSORS_18
    assert c18.gain[16] == c22.gain[20]  # wrist pitch, picked by name
    assert load_calibration("", 18).names == P.SENSORS_18
    assert load_calibration(None, 22).n_sensors == 22
    lo, hi = c22.span()
    g = VirtualPerson(0).glove(np.arange(0.0, 120.0, 0.05), 22)
    assert np.all(g >= lo) and np.all(g <= hi)  # the person never clips


def test_calibration_round_trip(tmp_path: Path) -> None:
    c = default_calibration(18)
    raw = np.array([[1] * 18, [128] * 18, [254] * 18], dtype=np.uint8)
    np.testing.assert_array_equal(c.inverse(c.apply(raw)), raw)
    back = load_calibration(c.save(tmp_path / "c.json"), 18)
    np.testing.assert_array_equal(back.gain, c.gain)
    np.testing.assert_array_equal(back.offset, c.offset)
    assert back.source == str(tmp_path / "c.json")


def test_missing_calibration_file(tmp_path: Path) -> None:
    p = tmp_path / "nope.json"
    with pytest.raises(CalibrationError, match=f"{p}: glove calibration file not found"):
        load_calibration(p, 18)
    with pytest.raises(CalibrationError, match="not found"):
        CyberGlove("/dev/null", calibration=p)  # refused when the driver is built


def mutate(doc: dict, fn) -> dict:
    fn(doc)
    return doc


@pytest.mark.parametrize("doc, match", [
    ("{not json", r"not valid JSON: .* line 1 column 2"),
    ("[]", "top level must be a JSON object"),
    ('{"format": "x"}', "\"format\" must be"),
    (lambda d: d.update(version=2), "\"version\" must be 1"),
    (lambda d: d.update(extra=1), r"unknown key\(s\) \['extra'\]"),
    (lambda d: d["sensors"].pop(), "has 17 entries; a CyberGlove has 18 or 22"),
    (lambda d: d.update(sensors="x"), "must be a list"),
    (lambda d: d["sensors"][3].update(name="thumb_roll"),
     r"sensors\[3\]: name is 'thumb_roll', but sensor 3 .* is 'thumb_abduction'"),
    (lambda d: d["sensors"][5].update(gain=0), r"sensor 5 \(index_pip\): gain is 0"),
    (lambda d: d["sensors"][5].update(gain=0.5 * 57.3), r"\|gain\| .* exceeds 1"),
    (lambda d: d["sensors"][2].update(offset="1"), r"sensors\[2\].offset: must be a number"),
    (lambda d: d["sensors"][2].pop("gain"), r"sensors\[2\]: missing \['gain'\]"),
    (lambda d: d["sensors"][2].update(colour=1), r"unknown key\(s\) \['colour'\]"),
    (lambda d: d.update(hand="both"), "hand must be"),
])
def test_invalid_calibration_files(tmp_path: Path, doc, match: str) -> None:
    content = doc if isinstance(doc, str) else mutate(good_doc(), doc)
    p = write(tmp_path, content)
    with pytest.raises(CalibrationError, match=match) as exc:
        load_calibration(p, 18)
    assert str(exc.value).startswith(str(p))


@pytest.mark.parametrize("literal", ["NaN", "Infinity", "1e999"])
def test_non_finite_calibration_values(tmp_path: Path, literal: str) -> None:
    text = json.dumps(good_doc()).replace('"offset": -0.3', f'"offset": {literal}', 1)
    assert literal in text
    with pytest.raises(CalibrationError, match="finite") as exc:
        load_calibration(write(tmp_path, text), 18)
    assert str(tmp_path) in str(exc.value)


def test_an_18_sensor_file_cannot_serve_a_22_sensor_glove(tmp_path: Path) -> None:
    p = write(tmp_path, good_doc(18))
    assert load_calibration(p, 18).n_sensors == 18
    with pytest.raises(CalibrationError, match="calibrates 18 sensors, the glove sends 22"):
        load_calibration(p, 22)
    assert load_calibration(write(tmp_path, good_doc(22), "c22.json"), 18).n_sensors == 18


def test_calibration_format_is_named() -> None:
    doc = good_doc()
    assert doc["format"] == FORMAT and doc["version"] == 1
    assert [s["name"] for s in doc["sensors"]] == list(P.SENSORS_18)
    assert all(math.isfinite(s["gain"]) and s["gain"] != 0 for s in doc["sensors"])
