"""The in-process fakes: arm physics, fault injection, EMG and glove schedules and content.

Most checks run on a fake clock whose sleep may wake early (as real loops do); the one
real-clock check asserts the computed frame times and the never-early invariant, never a
wall-clock threshold.
"""

from __future__ import annotations

import asyncio
import math
import time

import numpy as np
import pytest

from daemon.config import Config
from daemon.devices.simulated import person_for
from drivers.base import (
    ArmDriver,
    DeviceError,
    DeviceFault,
    DeviceProtocolError,
    EmgDriver,
    GloveDriver,
)
from drivers.sim.fakes import (
    GLOVE_RAW_GAIN,
    GLOVE_RAW_OFFSET,
    FakeArm,
    FakeEmg,
    FakeGlove,
    fakes_from_config,
)
from drivers.sim.person import GLOVE_18, GLOVE_22, VirtualPerson

SLOTS = {1: "biceps", 2: "biceps", 3: "triceps", 4: "triceps"}
PITCH = GLOVE_18.index("wrist_pitch")


class FakeTime:
    """A clock and a sleep that advances it, waking `early_s` too soon on long sleeps."""

    def __init__(self, t0: float = 100.0, early_s: float = 0.0) -> None:
        self.t = t0
        self.early_s = early_s
        self.sleeps = 0

    def clock(self) -> float:
        return self.t

    async def sleep(self, delay: float) -> None:
        self.sleeps += 1
        if delay <= 0:
            self.t += 1e-6
        else:
            self.t += delay - self.early_s if delay > 2 * self.early_s else delay
        await asyncio.sleep(0)

    def advance(self, dt: float) -> None:
        self.t += dt


def make_arm(ft: FakeTime, **kw) -> FakeArm:
    kw.setdefault("latency_s", 0.0)
    return FakeArm(("elbow", "wrist_flex"), [2.0, 1.0], [4.0, 5.0], [2.0, 1.5],
                   start=[3.0, 3.0], clock=ft.clock, sleep=ft.sleep, **kw)


@pytest.fixture
def person() -> VirtualPerson:
    return VirtualPerson(7)


def test_fakes_implement_the_interfaces(person: VirtualPerson) -> None:
    ft = FakeTime()
    assert isinstance(make_arm(ft), ArmDriver)
    assert isinstance(FakeEmg(person, SLOTS), EmgDriver)
    assert isinstance(FakeGlove(person), GloveDriver)


# -- arm ------------------------------------------------------------------------------------


async def test_arm_integrates_commands_continuously() -> None:
    ft = FakeTime()
    arm = make_arm(ft)
    await arm.connect()
    await arm.command(np.array([0.5, -1.0]))
    ft.advance(0.4)
    r = await arm.read()
    np.testing.assert_allclose(r.positions, [3.2, 2.6])
    np.testing.assert_allclose(r.velocities, [0.5, -1.0])
    assert r.t == ft.t
    ft.advance(0.2)  # the property integrates too, without a transaction
    np.testing.assert_allclose(arm.positions, [3.3, 2.4])
    assert arm.commands[-1][1].tolist() == [0.5, -1.0]
    assert arm.connect_count == 1


async def test_arm_clamps_to_vmax_and_limits() -> None:
    ft = FakeTime()
    arm = make_arm(ft)
    await arm.connect()
    await arm.command(np.array([10.0, -10.0]))
    ft.advance(0.1)
    r = await arm.read()
    np.testing.assert_allclose(r.velocities, [2.0, -1.5])  # clamped to vmax
    np.testing.assert_allclose(r.positions, [3.2, 2.85])
    ft.advance(10.0)
    r = await arm.read()
    np.testing.assert_allclose(r.positions, [4.0, 1.0])  # pinned at the limits
    np.testing.assert_allclose(r.velocities, [0.0, 0.0])
    assert r.loads is not None and (r.loads > 0.5).all()  # pushing against the stops
    np.testing.assert_allclose(arm.max_abs_command, [10.0, 10.0])  # raw, before clamping
    await arm.command(np.array([-1.0, 0.0]))  # away from the limit moves at once
    ft.advance(0.5)
    np.testing.assert_allclose(arm.positions, [3.5, 1.0])


async def test_arm_non_finite_command_is_zero_but_observed() -> None:
    ft = FakeTime()
    arm = make_arm(ft)
    await arm.connect()
    await arm.command(np.array([math.nan, math.inf]))
    ft.advance(1.0)
    np.testing.assert_allclose(arm.positions, [3.0, 3.0])
    assert np.isnan(arm.max_abs_command[0])  # a gate that lets NaN through fails `<=` checks
    with pytest.raises(ValueError):
        await arm.command(np.zeros(3))


async def test_arm_hold_stops_and_torque_off_is_limp() -> None:
    ft = FakeTime()
    arm = make_arm(ft)
    await arm.connect()
    await arm.command(np.array([1.0, 1.0]))
    ft.advance(0.25)
    await arm.hold()
    held = arm.positions
    ft.advance(1.0)
    np.testing.assert_allclose(arm.positions, held)
    np.testing.assert_allclose(held, [3.25, 3.25])
    assert arm.hold_count == 1 and arm.torque_on

    await arm.torque(False)
    assert not arm.torque_on
    await arm.command(np.array([1.0, -1.0]))
    ft.advance(1.0)
    r = await arm.read()
    np.testing.assert_allclose(r.positions, held)
    assert r.loads is not None and (r.loads == 0).all()
    assert len(arm.commands) == 2  # received and recorded, but moved nothing

    await arm.torque(True)
    ft.advance(1.0)
    np.testing.assert_allclose(arm.positions, held)  # no jump to the old command
    await arm.command(np.array([-1.0, 0.0]))
    ft.advance(0.25)
    np.testing.assert_allclose(arm.positions, [3.0, 3.25])
    assert [c for _, c in arm.calls][:3] == ["connect", "command", "hold"]


async def test_arm_latency_uses_the_injected_sleep() -> None:
    ft = FakeTime()
    arm = make_arm(ft, latency_s=0.002)
    await arm.connect()
    t0 = ft.t
    r = await arm.read()
    assert r.t == pytest.approx(t0 + 0.002)


async def test_arm_injected_failures_raise_and_recover() -> None:
    ft = FakeTime()
    arm = make_arm(ft)
    with pytest.raises(DeviceError) as e:
        await arm.read()
    assert e.value.kind == "disconnected"  # not connected yet
    await arm.connect()
    arm.fail_next(2, kind="timeout", delay_s=0.05)
    t0 = ft.t
    for _ in range(2):
        with pytest.raises(DeviceError) as e:
            await arm.command(np.array([1.0, 0.0]))
        assert e.value.kind == "timeout" and e.value.device == "arm"
    assert ft.t >= t0 + 0.1  # each timeout took its time
    assert len(arm.commands) == 0  # failed commands were not applied
    await arm.read()
    arm.fail_next(1, kind="protocol")  # a checksum error
    with pytest.raises(DeviceProtocolError) as e:
        await arm.read()
    assert e.value.kind == "protocol"


async def test_arm_vanish_and_restore() -> None:
    ft = FakeTime()
    arm = make_arm(ft)
    await arm.connect()
    await arm.command(np.array([0.5, 0.0]))
    arm.vanish()
    for call in (arm.read(), arm.command(np.zeros(2)), arm.hold(), arm.torque(False),
                 arm.connect()):
        with pytest.raises(DeviceError) as e:
            await call
        assert e.value.kind == "disconnected"
    await arm.close()  # closing never raises
    ft.advance(1.0)
    np.testing.assert_allclose(arm.positions, [3.5, 3.0])  # servos keep their last command
    arm.restore()
    with pytest.raises(DeviceError):
        await arm.read()  # the client must reconnect
    await arm.connect()
    r = await arm.read()
    np.testing.assert_allclose(r.positions, [3.5, 3.0])
    assert arm.connect_count == 2


async def test_arm_with_a_horizon_stops_by_itself_when_commands_stop() -> None:
    # The Bento driver's bounded look-ahead: a command carries the joint only `horizon_s`.
    ft = FakeTime()
    arm = make_arm(ft, horizon_s=0.12)
    await arm.connect()
    await arm.command(np.array([0.5, -1.0]))
    ft.advance(0.1)
    np.testing.assert_allclose(arm.positions, [3.05, 2.9])  # moving within the horizon
    ft.advance(1.0)  # no further command: a dead or stalled controller
    np.testing.assert_allclose(arm.positions, [3.06, 2.88])  # stopped 0.12 s after it
    np.testing.assert_allclose(arm.velocities, [0.0, 0.0])
    r = await arm.read()
    np.testing.assert_allclose(r.positions, [3.06, 2.88])
    np.testing.assert_allclose(r.velocities, [0.0, 0.0])
    await arm.command(np.array([0.5, 0.0]))  # commands that keep coming keep it moving
    for _ in range(10):
        ft.advance(0.04)
        await arm.command(np.array([0.5, 0.0]))
    np.testing.assert_allclose(arm.positions, [3.26, 2.88])


async def test_arm_stall_hangs_reads_only_by_default() -> None:
    ft = FakeTime(early_s=0.0005)
    arm = make_arm(ft)
    await arm.connect()
    arm.stall(0.3)
    t0 = ft.t
    await arm.command(np.array([1.0, 0.0]))  # commands still go through
    assert ft.t < t0 + 0.01
    r = await arm.read()
    assert r.t >= t0 + 0.3  # never early, even with a sleep that wakes early
    arm.stall(0.2, all_calls=True)
    t1 = ft.t
    await arm.hold()
    assert ft.t >= t1 + 0.2


async def test_arm_vanish_wakes_a_stalled_read() -> None:
    arm = FakeArm(("a",), 0.0, 1.0, 1.0, latency_s=0.0)  # real clock
    await arm.connect()
    arm.stall(30.0)
    task = asyncio.create_task(arm.read())
    await asyncio.sleep(0.01)
    arm.vanish()
    with pytest.raises(DeviceError) as e:
        await asyncio.wait_for(task, 2.0)
    assert e.value.kind == "disconnected"


async def test_arm_faults_are_reported_until_cleared() -> None:
    ft = FakeTime()
    arm = make_arm(ft)
    await arm.connect()
    hot = DeviceFault("arm.wrist_flex", "overheating", "72 degC")
    arm.add_fault(hot)
    arm.add_fault(DeviceFault("arm.elbow", "overload", "load 110 %"))
    r = await arm.read()
    assert {(f.source, f.kind, f.active) for f in r.faults} == {
        ("arm.wrist_flex", "overheating", True), ("arm.elbow", "overload", True)}
    arm.add_fault(DeviceFault("arm.wrist_flex", "overheating", "cooled", active=False))
    r = await arm.read()
    assert len(r.faults) == 2 and not next(f for f in r.faults if f.kind == "overheating").active
    arm.clear_fault("arm.wrist_flex", "overheating")
    arm.clear_fault("arm.elbow", "overload")
    arm.clear_fault("arm.elbow", "overload")  # clearing twice is harmless
    assert (await arm.read()).faults == ()
    arm.temperatures[1] = 80.0
    r = await arm.read()
    assert r.temperatures is not None and r.temperatures[1] == 80.0


async def test_arm_sensor_noise_is_seeded() -> None:
    async def readings(seed: int) -> np.ndarray:
        ft = FakeTime()
        arm = make_arm(ft, position_noise=0.01, seed=seed)
        await arm.connect()
        return np.stack([(await arm.read()).positions for _ in range(5)])

    a, b, c = await readings(1), await readings(1), await readings(2)
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, c)
    assert np.abs(a - 3.0).max() < 0.1


# -- EMG ------------------------------------------------------------------------------------


def expected_t(emg: FakeEmg, k: int) -> float:
    assert emg.start_t is not None
    return emg.start_t + ((k + 1) * emg.samples_per_frame - 1) / emg.rate_hz


async def test_emg_frames_on_an_absolute_schedule_fake_clock(person: VirtualPerson) -> None:
    ft = FakeTime(t0=50.0, early_s=0.0007)  # a sleep that wakes early must not matter
    emg = FakeEmg(person, SLOTS, clock=ft.clock, sleep=ft.sleep, start_t=50.0)
    await emg.connect()
    for k in range(1000):
        b = await emg.read()
        assert b.first_index == k * 27
        assert b.t == expected_t(emg, k)
        assert ft.t >= 50.0 + (k + 1) * 0.0135  # delivered no earlier than its frame is due
        assert b.emg.shape == (27, 16) and b.rate_hz == 2000.0
    # 1000 frames later the grid has not drifted: still k * 13.5 ms from the anchor
    assert b.t == pytest.approx(50.0 + 1000 * 0.0135 - 1 / 2000.0, abs=1e-9)


async def test_emg_frames_on_an_absolute_schedule_real_clock(person: VirtualPerson) -> None:
    emg = FakeEmg(person, SLOTS)
    await emg.connect()
    first = None
    for _ in range(100):
        b = await emg.read()
        now = time.monotonic()
        assert now >= b.t  # never before its last sample
        if first is None:
            first = b.first_index // emg.samples_per_frame
        k = b.first_index // emg.samples_per_frame
        assert b.first_index == k * emg.samples_per_frame
        assert k == first + emg.delivered - 1  # gap-free
        assert b.t == expected_t(emg, k)  # on the grid: no drift however late we woke


async def test_emg_stream_begins_at_connect_on_the_person_grid(person: VirtualPerson) -> None:
    ft = FakeTime(t0=10.0)
    emg = FakeEmg(person, SLOTS, clock=ft.clock, sleep=ft.sleep, start_t=9.0)
    await emg.connect()
    b = await emg.read()
    # the first whole frame starting at/after connect: 1.0 s / 13.5 ms -> frame 75
    assert b.first_index == 75 * 27
    assert emg.person_time(b.t) == pytest.approx((76 * 27 - 1) / 2000.0)


async def test_emg_content_is_the_persons_raw_emg(person: VirtualPerson) -> None:
    emg = FakeEmg(person, SLOTS, realtime=False, start_t=0.0, clock=lambda: 0.0,
                  roll_slot=5)
    await emg.connect()
    for _ in range(3):
        b = await emg.read()
    idx = np.arange(b.first_index, b.first_index + 27)
    sensors = sorted(SLOTS.items())
    np.testing.assert_array_equal(b.emg[:, :4], person.raw_emg(idx / 2000.0, sensors))
    idle = b.emg[:, 4:]
    assert 0 < np.abs(idle).max() < 1e-3  # small noise on the unpaired slots
    assert b.roll == float(person.wrist_roll(idx[-1] / 2000.0)) and b.roll_t == b.t


async def test_emg_biceps_louder_during_flexion_and_roll_follows(
        person: VirtualPerson) -> None:
    emg = FakeEmg(person, SLOTS, realtime=False, start_t=0.0, clock=lambda: 0.0,
                  roll_slot=5)
    await emg.connect()
    bi, tri, rate, rolls, roll_ref = [], [], [], [], []
    for _ in range(round(15.0 / 0.0135)):
        b = await emg.read()
        pt = emg.person_time(b.t)
        bi.append(np.abs(b.emg[:, 0:2]).mean())
        tri.append(np.abs(b.emg[:, 2:4]).mean())
        rate.append(float(person.curl(pt).flexion_rate))
        rolls.append(b.roll)
        roll_ref.append(float(person.wrist_roll(pt)))
    bi_a, tri_a, rate_a = np.array(bi), np.array(tri), np.array(rate)
    flexing, extending = rate_a > 0.3, rate_a < -0.3
    assert flexing.sum() > 50 and extending.sum() > 50
    assert bi_a[flexing].mean() > 3 * tri_a[flexing].mean()
    assert tri_a[extending].mean() > 3 * bi_a[extending].mean()
    np.testing.assert_array_equal(rolls, roll_ref)
    assert max(rolls) - min(rolls) > 1.0  # the roll sweeps with the curl


async def test_emg_closed_loop_feedback(person: VirtualPerson) -> None:
    """A person who sees the robot elbow lag behind pushes harder on the biceps."""
    async def biceps(err: float | None) -> float:
        emg = FakeEmg(person, SLOTS, realtime=False, start_t=0.0, clock=lambda: 0.0,
                      elbow_error=None if err is None else (lambda pt: err))
        await emg.connect()
        return float(np.mean([np.abs((await emg.read()).emg[:, :2]).mean()
                              for _ in range(20)]))

    assert await biceps(0.3) > 5 * await biceps(None)


async def test_emg_rate_1925(person: VirtualPerson) -> None:
    emg = FakeEmg(person, SLOTS, rate_hz=1925.93, realtime=False, start_t=0.0,
                  clock=lambda: 0.0)
    assert emg.samples_per_frame == 26 and emg.rate_hz == 26 / 0.0135
    await emg.connect()
    blocks = [await emg.read() for _ in range(10)]
    assert [b.first_index for b in blocks] == [26 * k for k in range(10)]
    assert all(b.emg.shape == (26, 16) for b in blocks)
    with pytest.raises(ValueError):
        FakeEmg(person, SLOTS, rate_hz=1000.0)  # 13.5 samples per frame
    with pytest.raises(ValueError):
        FakeEmg(person, {17: "biceps"})
    with pytest.raises(ValueError):
        FakeEmg(person, {1: "deltoid"})


async def test_emg_realtime_false_is_fast_and_deterministic(person: VirtualPerson) -> None:
    async def never(delay: float) -> None:
        raise AssertionError("realtime=False must not wait")

    async def run() -> list[np.ndarray]:
        # A clock that never moves: any wait on it would hang, so none happens.
        emg = FakeEmg(person, SLOTS, realtime=False, roll_slot=5, clock=lambda: 1.0,
                      sleep=never)
        await emg.connect()
        blocks = [await emg.read() for _ in range(300)]  # 4 s of EMG
        assert blocks[-1].t == pytest.approx(1.0 + 300 * 0.0135 - 1 / 2000.0)
        return [b.emg for b in blocks]

    a, b = await run(), await run()
    for x, y in zip(a, b, strict=True):
        np.testing.assert_array_equal(x, y)


async def test_emg_stall_drops_frames_then_resumes(person: VirtualPerson) -> None:
    ft = FakeTime(t0=0.0)
    emg = FakeEmg(person, SLOTS, clock=ft.clock, sleep=ft.sleep, start_t=0.0)
    await emg.connect()
    b0 = await emg.read()
    emg.stall(0.2)
    b1 = await emg.read()
    assert ft.t >= b0.t + 0.2 and b1.t >= b0.t + 0.2  # nothing for 200 ms: stale EMG
    gap = (b1.first_index - b0.first_index) // 27 - 1
    assert gap == emg.dropped and gap >= 14  # the missing frames show in the counter
    b2 = await emg.read()
    assert b2.first_index == b1.first_index + 27


async def test_emg_stall_without_drop_delivers_a_backlog(person: VirtualPerson) -> None:
    ft = FakeTime(t0=0.0)
    emg = FakeEmg(person, SLOTS, clock=ft.clock, sleep=ft.sleep, start_t=0.0)
    await emg.connect()
    b0 = await emg.read()
    emg.stall(0.1, drop=False)
    blocks = [await emg.read() for _ in range(8)]
    assert ft.t >= b0.t + 0.1
    assert [b.first_index for b in blocks] == [b0.first_index + 27 * (k + 1) for k in range(8)]


async def test_emg_stall_virtual_time(person: VirtualPerson) -> None:
    emg = FakeEmg(person, SLOTS, realtime=False, start_t=0.0, clock=lambda: 0.0)
    await emg.connect()
    b0 = await emg.read()
    emg.stall(0.135)
    b1 = await emg.read()
    assert b1.first_index - b0.first_index == 11 * 27 and b1.t - b0.t > 0.135


async def test_emg_failures_vanish_and_reconnect(person: VirtualPerson) -> None:
    ft = FakeTime(t0=0.0)
    emg = FakeEmg(person, SLOTS, clock=ft.clock, sleep=ft.sleep, start_t=0.0)
    with pytest.raises(DeviceError):
        await emg.read()
    await emg.connect()
    b0 = await emg.read()
    emg.fail_next(1)
    with pytest.raises(DeviceError) as e:
        await emg.read()
    assert e.value.kind == "timeout" and e.value.device == "emg"
    b1 = await emg.read()
    assert b1.first_index == b0.first_index + 27  # a failed read consumed no frame
    emg.vanish()
    with pytest.raises(DeviceError) as e:
        await emg.read()
    assert e.value.kind == "disconnected"
    with pytest.raises(DeviceError):
        await emg.connect()
    ft.advance(0.5)
    emg.restore()
    await emg.connect()
    b2 = await emg.read()
    assert b2.t > b1.t + 0.5 and emg.dropped > 30  # resumed on the grid, gap visible
    assert (b2.first_index - b1.first_index) % 27 == 0
    assert emg.connect_count == 2


async def test_emg_vanish_wakes_a_pending_read(person: VirtualPerson) -> None:
    emg = FakeEmg(person, SLOTS)  # real clock
    await emg.connect()
    emg.stall(30.0)
    task = asyncio.create_task(emg.read())
    await asyncio.sleep(0.02)
    assert not task.done()
    emg.vanish()
    with pytest.raises(DeviceError) as e:
        await asyncio.wait_for(task, 2.0)
    assert e.value.kind == "disconnected"


# -- glove ----------------------------------------------------------------------------------


async def test_glove_records_at_100_hz_following_the_person(person: VirtualPerson) -> None:
    ft = FakeTime(t0=20.0, early_s=0.0003)
    glove = FakeGlove(person, clock=ft.clock, sleep=ft.sleep, start_t=20.0)
    await glove.connect()
    recs = [await glove.read() for _ in range(600)]
    ts = np.array([r.t for r in recs])
    np.testing.assert_array_equal(ts, 20.0 + np.arange(600) / 100.0)
    assert ft.t >= ts[-1]
    pitch = np.array([r.angles[PITCH] for r in recs])
    np.testing.assert_array_equal(pitch, person.wrist_pitch(np.arange(600) / 100.0))
    assert pitch.max() - pitch.min() > 1.0  # the wrist flexes with the curl
    r = recs[-1]
    assert r.angles.shape == (18,) and r.raw.dtype == np.uint8 and r.raw.shape == (18,)
    assert (r.raw >= 1).all() and (r.raw <= 254).all()
    back = GLOVE_RAW_GAIN * r.raw.astype(float) + GLOVE_RAW_OFFSET
    np.testing.assert_allclose(back, r.angles, atol=GLOVE_RAW_GAIN / 2 + 1e-12)


async def test_glove_22_sensors_fast_mode_and_injection(person: VirtualPerson) -> None:
    glove = FakeGlove(person, n_sensors=22, realtime=False, start_t=0.0, clock=lambda: 0.0)
    await glove.connect()
    recs = [await glove.read() for _ in range(1000)]
    assert recs[-1].t == pytest.approx(9.99)
    assert recs[-1].angles.shape == (22,)
    np.testing.assert_array_equal(recs[500].angles, person.glove(5.0, 22))
    assert GLOVE_22.index("wrist_pitch") == 20
    glove.fail_next(1, kind="protocol")  # a garbled record
    with pytest.raises(DeviceProtocolError) as e:
        await glove.read()
    assert e.value.kind == "protocol"
    glove.stall(0.5)  # from the last record (9.99 s): the next one is 0.5 s later
    assert (await glove.read()).t == pytest.approx(10.49)
    glove.vanish()
    with pytest.raises(DeviceError):
        await glove.read()
    glove.restore()
    await glove.connect()
    assert (await glove.read()).t == pytest.approx(10.50)  # virtual time carries on
    with pytest.raises(ValueError):
        FakeGlove(person, n_sensors=20)


# -- from a configuration -------------------------------------------------------------------


async def test_fakes_from_config() -> None:
    cfg = Config()
    person = person_for(cfg, 3)
    ft = FakeTime(t0=5.0)
    arm, emg, glove = fakes_from_config(cfg, person, clock=ft.clock, sleep=ft.sleep,
                                        start={"hand": 3.1}, latency_s=0.0)
    assert arm.joints == cfg.arm.joints.names()
    for i, j in enumerate(arm.joints):
        lo, hi = cfg.joint_limits(j)
        assert (arm.lo[i], arm.hi[i], arm.vmax[i]) == (lo, hi, cfg.velocity_bound(j))
        expected = 3.1 if j == "hand" else 0.5 * (lo + hi)
        assert arm.positions[i] == pytest.approx(expected)
    assert emg.start_t == glove.start_t == 5.0 and emg.roll_slot == cfg.emg.wrist_imu
    assert glove.n_sensors == cfg.glove.sensors and glove.rate_hz == cfg.glove.rate_hz
    for dev in (arm, emg, glove):
        await dev.connect()

    # EMG and glove show the same movement at the same clock time.
    ft.advance(3.0)
    b = await emg.read()
    g = await glove.read()
    assert emg.person_time(b.t) == pytest.approx(b.t - 5.0)
    assert g.angles[PITCH] == float(person.wrist_pitch(g.t - 5.0))

    # The person watches the arm: intended − robot elbow feeds their drive.
    e = arm.index("elbow")
    lo, hi = cfg.joint_limits("elbow")
    assert emg.elbow_error is not None
    pt = 3.0
    assert emg.elbow_error(pt) == pytest.approx(
        float(person.intended_elbow(pt)) - arm.positions[e])
    biceps = [s - 1 for s in cfg.emg.biceps]
    triceps = [s - 1 for s in cfg.emg.triceps]

    async def effort(elbow: float) -> float:
        pos = arm.positions
        pos[e] = elbow
        arm.positions = pos
        blocks = [await emg.read() for _ in range(5)]
        return float(np.mean([np.abs(b.emg[:, biceps]).mean() - np.abs(b.emg[:, triceps]).mean()
                              for b in blocks]))

    # An elbow left fully extended draws biceps effort; fully flexed, triceps effort.
    v = 0.1 * person.params.mvc_volts  # a tenth of a full contraction (surface EMG volts)
    assert await effort(lo) > v > -v > await effort(hi)
    with pytest.raises(ValueError):
        fakes_from_config(cfg, person, start={"knee": 1.0})
