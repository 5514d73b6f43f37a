"""CyberGlove driver and probe, against the wire-level simulator through a real pty."""

from __future__ import annotations

import asyncio
import itertools
import json
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

from drivers.base import DeviceError, GloveDriver
from drivers.cyberglove.calibration import default_calibration
from drivers.cyberglove.commands import Query, StartStream, StopStream
from drivers.cyberglove.driver import CyberGlove
from drivers.cyberglove.feedback import BUZZ_PATTERNS
from drivers.cyberglove.probe import probe
from drivers.cyberglove.protocol import TIMESTAMP_HZ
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
        assert cmds[0] == StopStream()
        assert StartStream() in cmds and cmds.index(Query("G")) < cmds.index(
            StartStream())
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
    pt = np.array([r.ticks for r in recs]) / TIMESTAMP_HZ  # the glove's sample times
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
