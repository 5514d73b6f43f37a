"""The virtual person: purity in (seed, time), curl schedule, EMG and training-arm pose."""

from __future__ import annotations

import ast
import dataclasses
import math
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from drivers.sim import person as person_mod
from drivers.sim.person import (
    GLOVE_18,
    GLOVE_22,
    PersonParams,
    VirtualPerson,
    hashed_normal,
    hashed_uniform,
)
from policy.emg import EmgNormalisation, EmgPipeline

RATE = 2000.0
SENSORS = [(1, "biceps"), (2, "biceps"), (3, "triceps"), (4, "triceps")]
INDEX_MIDDLE = [GLOVE_18.index(n) for n in ("index_mcp", "index_pip", "middle_mcp",
                                             "middle_pip")]


@pytest.fixture(scope="module")
def person() -> VirtualPerson:
    return VirtualPerson(7)


@pytest.fixture(scope="module")
def ticks() -> np.ndarray:
    return np.arange(0.0, 240.0, 0.02)


def _everything(p: VirtualPerson, t: np.ndarray) -> list[np.ndarray]:
    c = p.curl(t)
    return [c.cycle, c.phase, c.flexion, c.flexion_rate, p.intended_elbow(t),
            p.wrist_pitch(t), p.wrist_roll(t), p.wrist_yaw(t), p.glove(t, 18), p.glove(t, 22),
            *p.activation(t), p.raw_emg(t, SENSORS)]


# ---- purity -------------------------------------------------------------------------------


def test_no_imports_of_daemon_or_policy() -> None:
    modules = sorted(Path(person_mod.__file__).parent.glob("*.py"))
    assert len(modules) > 1  # the package's modules, not only its __init__
    for module in modules:
        tree = ast.parse(module.read_text())
        for node in ast.walk(tree):
            names = []
            if isinstance(node, ast.Import):
                names = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom):
                names = [node.module or ""]
            for n in names:
                assert n.split(".")[0] not in {"daemon", "policy"}, (module.name, n)


def test_same_values_in_any_order_and_chunking() -> None:
    t = np.arange(0.0, 30.0, 1.0 / RATE)[::7]
    whole = _everything(VirtualPerson(3), t)
    fresh = VirtualPerson(3)
    rng = np.random.default_rng(0)
    perm = rng.permutation(t.size)
    shuffled = _everything(fresh, t[perm])
    for a, b in zip(whole, shuffled, strict=True):
        assert np.array_equal(a[perm], b)
    cuts = np.sort(rng.choice(t.size, 12, replace=False))
    pieces = [_everything(VirtualPerson(3), chunk) for chunk in np.split(t, cuts)]
    for k, a in enumerate(whole):
        assert np.array_equal(a, np.concatenate([p[k] for p in pieces]))


def test_schedule_extension_does_not_change_the_past() -> None:
    t = np.linspace(0.0, 100.0, 1001)
    late_first = VirtualPerson(11)
    late_first.curl(np.array([20000.0]))  # forces a much longer cached schedule
    assert np.array_equal(late_first.curl(t).flexion, VirtualPerson(11).curl(t).flexion)


@settings(max_examples=30, deadline=None)
@given(seed=st.integers(-(2**63), 2**64 - 1),
       times=st.lists(st.floats(-5.0, 2000.0, allow_nan=False), min_size=1, max_size=40),
       split=st.integers(0, 40))
def test_pure_function_property(seed: int, times: list[float], split: int) -> None:
    t = np.array(times)
    a = VirtualPerson(seed)
    b = VirtualPerson(seed)
    split = min(split, t.size)
    for whole, *parts in zip(_everything(a, t), _everything(b, t[:split]),
                             _everything(b, t[split:]), strict=True):
        assert np.array_equal(whole, np.concatenate(parts))
        assert np.all(np.isfinite(whole))


def test_scalar_and_shaped_times(person: VirtualPerson) -> None:
    assert person.wrist_pitch(3.0).shape == ()
    assert person.raw_emg(np.zeros((2, 3)), SENSORS).shape == (2, 3, 4)
    assert person.glove(np.zeros(5), 22).shape == (5, 22)
    with pytest.raises(ValueError):
        person.curl(np.array([math.nan]))
    with pytest.raises(ValueError):
        person.glove(0.0, 20)
    with pytest.raises(ValueError, match="beyond"):
        person.wrist_roll(1e12)


def test_seeds_differ_but_look_alike(ticks: np.ndarray) -> None:
    a, b = VirtualPerson(1), VirtualPerson(2)
    qa, qb = a.curl(ticks).flexion, b.curl(ticks).flexion
    assert not np.allclose(qa, qb)
    assert abs(qa.mean() - qb.mean()) < 0.1
    assert abs(qa.std() - qb.std()) < 0.1


def test_hash_rng_is_uniform_and_normal() -> None:
    u = hashed_uniform(5, 1, np.arange(200_000))
    assert u.min() >= 0.0 and u.max() < 1.0
    assert abs(u.mean() - 0.5) < 0.005
    z = hashed_normal(5, 1, np.arange(200_000))
    assert abs(z.mean()) < 0.01 and abs(z.std() - 1.0) < 0.01
    assert abs(np.corrcoef(z[:-1], z[1:])[0, 1]) < 0.01
    assert not np.array_equal(hashed_uniform(5, 2, np.arange(10)), u[:10])
    assert not np.array_equal(hashed_uniform(6, 1, np.arange(10)), u[:10])


# ---- curl -----------------------------------------------------------------------------------


def test_curl_schedule(person: VirtualPerson, ticks: np.ndarray) -> None:
    c = person.curl(ticks)
    assert c.flexion.min() == 0.0 and 0.8 <= c.flexion.max() <= 1.0
    assert np.all((c.phase >= 0) & (c.phase < 1))
    assert np.all(c.cycle[ticks < person.params.lead_in_s] == -1)
    starts = person.schedule.covering(240.0).start
    durations = np.diff(starts[starts < 240.0])
    assert durations.min() >= 3.0 - 1e-9
    assert durations.max() > 6.0  # some cycles carry a pause
    assert np.mean(durations > 6.0) < 0.6
    # q̇ is the derivative of q
    t = np.arange(0.0, 60.0, 1e-3)
    c = person.curl(t)
    np.testing.assert_allclose(np.gradient(c.flexion, t)[1:-1], c.flexion_rate[1:-1],
                               atol=0.02)
    still = np.abs(c.flexion_rate) < 1e-12
    assert 0.05 < still.mean() < 0.6  # holds and pauses happen, but it is mostly moving


def test_intended_elbow_uses_the_given_range(person: VirtualPerson, ticks: np.ndarray) -> None:
    p = person.params
    e = person.intended_elbow(ticks)
    assert e.min() == pytest.approx(p.elbow_extended)
    assert p.elbow_extended < e.max() <= p.elbow_flexed
    v = person.intended_elbow_velocity(ticks)
    assert v.max() > 0.8 and v.min() < -0.8


def test_params_are_validated() -> None:
    with pytest.raises(ValueError, match="period"):
        PersonParams(period=(6.0, 3.0))
    with pytest.raises(ValueError, match="finite"):
        PersonParams(feedback_gain=math.nan)
    with pytest.raises(ValueError, match="rest"):
        PersonParams(rise_fraction=(0.4, 0.48), top_fraction=(0.05, 0.1))


# ---- EMG ------------------------------------------------------------------------------------


def test_activation_follows_intended_velocity(person: VirtualPerson, ticks: np.ndarray) -> None:
    act = person.activation(ticks)
    v = person.intended_elbow_velocity(ticks)
    assert np.all((act.biceps >= 0) & (act.biceps <= 1))
    assert np.all((act.triceps >= 0) & (act.triceps <= 1))
    flex, ext = v > 0.3, v < -0.3
    assert np.all(act.biceps[flex] > act.triceps[flex])
    assert np.all(act.triceps[ext] > act.biceps[ext])
    # co-contraction: the antagonist is never silent
    assert act.triceps[flex].min() >= person.params.cocontraction
    np.testing.assert_allclose(act.biceps - act.triceps,
                               np.clip(v / person.params.velocity_scale, -1, 1), atol=1e-12)


def test_feedback_raises_the_agonist(person: VirtualPerson) -> None:
    t = np.linspace(20.0, 30.0, 200)
    open_loop = person.activation(t)
    behind = person.activation(t, elbow_error=0.2)  # robot below the intended: flex more
    ahead = person.activation(t, elbow_error=-0.2)
    def diff(a: object) -> np.ndarray:
        return a.biceps - a.triceps

    assert np.all(diff(behind) >= diff(open_loop)) and np.any(diff(behind) > diff(open_loop))
    assert np.all(diff(ahead) <= diff(open_loop))
    flexing = person.drive(t) >= 0  # co-contraction aside, the agonist itself grows
    assert np.all(behind.biceps[flexing] > open_loop.biceps[flexing])
    assert np.array_equal(person.activation(t, elbow_error=0.0).biceps, open_loop.biceps)
    per_sample = person.drive(t, elbow_error=np.full(t.size, 0.1))
    assert np.array_equal(per_sample, person.drive(t, elbow_error=0.1))


def test_raw_emg_is_zero_mean_noise_with_sensor_gains(person: VirtualPerson) -> None:
    t = np.arange(0.0, 60.0, 1.0 / RATE)
    raw = person.raw_emg(t, SENSORS)
    assert np.all(np.abs(raw.mean(axis=0)) < 3e-6)
    # same slot, same signal, whatever the sensor list
    alone = person.raw_emg(t[:1000], [(3, "triceps")])
    assert np.array_equal(alone[:, 0], raw[:1000, 2])
    # a biceps sensor is louder while flexing
    v = person.intended_elbow_velocity(t)
    assert np.abs(raw[v > 0.5, 0]).mean() > 3 * np.abs(raw[v < -0.5, 0]).mean()
    gains = [person.sensor_gain(s) for s, _ in SENSORS]
    assert len(set(gains)) == 4 and all(0.85 <= g <= 1.15 for g in gains)
    # between curls: the co-contraction tone, tens of µV at most
    rest = person.raw_emg(np.arange(-2.0, -1.0, 1.0 / RATE), SENSORS)
    assert 5e-6 < np.abs(rest).mean() < 3e-5
    with pytest.raises(ValueError, match="muscle"):
        person.raw_emg(t[:3], [(1, "deltoid")])


def test_emg_difference_spans_about_08_after_the_pipeline() -> None:
    p = VirtualPerson(4, dataclasses.replace(PersonParams(), period=(3.0, 3.0),
                                             amplitude=(1.0, 1.0)))
    t = np.arange(0.0, 60.0, 1.0 / RATE)
    pipe = EmgPipeline(4, [0, 1], [2, 3],
                       EmgNormalisation.uniform(4, 0.0, p.params.mvc_volts), 0.037)
    diff = pipe.process(p.raw_emg(t, SENSORS))
    assert 0.65 < np.percentile(diff, 99.5) < 0.95
    assert -0.95 < np.percentile(diff, 0.5) < -0.65
    # and it tracks the drive (the smoothing only adds ripple and ~14 ms of lag)
    assert np.corrcoef(diff, p.drive(t))[0, 1] > 0.95


def test_emg_has_the_amplitudes_of_surface_emg() -> None:
    """Volts at the skin as a Trigno sends them: a few µV fully relaxed, tens of µV of tone
    between curls, a few tenths of a mV in a maximal contraction; never the range limit."""
    p = VirtualPerson(3)
    t = np.arange(0.0, 120.0, 1.0 / RATE)
    raw = p.raw_emg(t, SENSORS)
    assert np.abs(raw).max() < 5.5e-3  # inside the Trigno's 11 mV (+-5.5 mV) input range
    flexing = p.intended_elbow_velocity(t) > 0.8
    strong = np.abs(raw[flexing, 0]).mean()
    assert 5e-5 < strong < 1e-3  # the 0.05-1 mV of a strong contraction
    p.hear("[cue rest] Relax both arms completely", 130.0)
    relaxed = np.abs(p.raw_emg(np.arange(132.0, 134.0, 1.0 / RATE), SENSORS)).mean()
    assert 1e-6 < relaxed < 6e-6
    p.hear("[cue biceps] Contract your biceps as hard as you can", 134.0)
    mvc = np.abs(p.raw_emg(np.arange(136.0, 138.0, 1.0 / RATE), SENSORS)).mean(axis=0)
    assert np.all((mvc[:2] > 1e-4) & (mvc[:2] < 1e-3)) and np.all(mvc[2:] < 0.2 * mvc[:2])


def test_the_person_follows_cues_after_a_reaction_time() -> None:
    p = VirtualPerson(5)
    t = np.arange(10.0, 40.0, 0.005)
    before = p.activation(t)
    assert p.hear("Connecting to the base station ...", 10.0) is None  # no cue: ignored
    assert p.cues == ()
    assert p.hear("[cue rest] Relax both arms completely and keep still", 12.0) == "rest"
    assert p.hear("[cue biceps] Contract your biceps as hard as you can", 18.0) == "biceps"
    assert p.hear("[cue triceps] Contract your triceps as hard as you can", 24.0) == "triceps"
    assert p.hear("[cue relax] Calibration done: relax", 30.0) == "curl"
    starts = [c[0] for c in p.cues]
    assert [c[1] for c in p.cues] == ["rest", "biceps", "triceps", "curl"]
    lo, hi = p.params.reaction_s
    assert all(lo <= s - h <= hi for s, h in zip(starts, (12.0, 18.0, 24.0, 30.0),
                                                   strict=True))
    act = p.instructed(t, p.activation(t))
    np.testing.assert_array_equal(act.biceps[t < starts[0]], before.biceps[t < starts[0]])
    done = starts[0] + p.params.task_ramp_s
    resting = (t >= done) & (t < starts[1])
    assert np.all(act.biceps[resting] == 0.0) and np.all(act.triceps[resting] == 0.0)
    bi = (t >= starts[1] + p.params.task_ramp_s) & (t < starts[2])
    e_lo, e_hi = p.params.mvc_effort
    assert np.all((act.biceps[bi] >= e_lo) & (act.biceps[bi] <= e_hi))
    assert np.all(act.triceps[bi] <= p.params.mvc_antagonist[1])
    tri = (t >= starts[2] + p.params.task_ramp_s) & (t < starts[3])
    assert np.all(act.triceps[tri] >= e_lo) and np.all(act.biceps[tri] < 0.2)
    back = t >= starts[3] + p.params.task_ramp_s
    np.testing.assert_allclose(act.biceps[back], before.biceps[back])
    assert np.abs(np.diff(act.biceps)).max() < 0.05  # no jump: the ramp spreads each change
    # the EMG follows, and stays a pure function of (seed, t, cues) in any chunking
    emg = p.raw_emg(t, SENSORS)
    parts = np.concatenate([p.raw_emg(c, SENSORS) for c in np.array_split(t, 7)])
    np.testing.assert_array_equal(emg, parts)
    twin = VirtualPerson(5)
    for heard, (_, task) in zip((12.0, 18.0, 24.0, 30.0), p.cues, strict=True):
        twin.instruct(task, heard)
    np.testing.assert_array_equal(twin.raw_emg(t, SENSORS), emg)


def test_instructions_are_checked() -> None:
    p = VirtualPerson(1)
    with pytest.raises(ValueError, match="task"):
        p.instruct("dance", 1.0)
    p.instruct("rest", 5.0)
    with pytest.raises(ValueError, match="time order"):
        p.instruct("biceps", 4.0)
    with pytest.raises(ValueError, match="mvc_effort"):
        PersonParams(mvc_effort=(0.9, 1.2))


# ---- pose -----------------------------------------------------------------------------------


def _best_lag(x: np.ndarray, y: np.ndarray, dt: float, max_lag: float) -> float:
    """The delay of y behind x that correlates best."""
    lags = np.arange(int(max_lag / dt) + 1)
    corr = [np.corrcoef(x[: x.size - k], y[k:])[0, 1] for k in lags]
    return float(lags[int(np.argmax(corr))] * dt)


def test_pose_follows_the_curl_with_a_lag(person: VirtualPerson) -> None:
    t = np.arange(0.0, 240.0, 0.01)
    q = person.curl(t).flexion
    pose = person.pose(t)
    fingers = pose.glove[:, INDEX_MIDDLE].mean(axis=1)
    for signal in (pose.wrist_pitch, pose.wrist_roll, fingers):
        assert np.corrcoef(q, signal)[0, 1] > 0.9  # flex, supinate, close with the elbow
        assert 0.08 <= _best_lag(q, signal, 0.01, 0.5) <= 0.3


def test_pose_ranges_map_inside_bento_limits(person: VirtualPerson) -> None:
    t = np.arange(0.0, 600.0, 0.04)
    pose = person.pose(t)
    wrist_flex = math.pi + pose.wrist_pitch
    wrist_rot = 2 * math.pi - (math.pi + pose.wrist_roll)
    hand = 3.0 + 1.2 * np.clip(pose.glove[:, INDEX_MIDDLE].mean(axis=1) / 1.4, 0, 1)
    for v, (lo, hi) in ((wrist_flex, (1.212, 5.105)), (wrist_rot, (1.577, 4.714)),
                        (hand, (2.958, 4.295))):
        assert lo < v.min() and v.max() < hi
    for v in (wrist_flex, wrist_rot):
        sweep = np.percentile(v, 99) - np.percentile(v, 1)
        assert 1.2 < sweep < 1.9  # about ±0.6–0.9 rad around π
        assert abs(np.median(v) - math.pi) < 0.6
    assert np.percentile(hand, 1) < 3.2 and np.percentile(hand, 99) > 4.0


def test_tremor_is_8_to_12_hz(person: VirtualPerson) -> None:
    t = np.arange(0.0, 120.0, 0.005)
    for signal in (person.wrist_pitch(t), person.wrist_roll(t), person.wrist_yaw(t)):
        spectrum = np.abs(np.fft.rfft(signal - signal.mean()))
        f = np.fft.rfftfreq(t.size, 0.005)
        band = f > 3.0
        peak = f[band][np.argmax(spectrum[band])]
        assert 8.0 <= peak <= 13.0


def test_glove_layouts(person: VirtualPerson) -> None:
    t = np.arange(0.0, 30.0, 0.01)
    g18, g22 = person.glove(t, 18), person.glove(t, 22)
    assert np.array_equal(g18[:, GLOVE_18.index("wrist_pitch")], person.wrist_pitch(t))
    assert np.array_equal(g22[:, GLOVE_22.index("wrist_pitch")], person.wrist_pitch(t))
    for name in GLOVE_18:
        assert np.array_equal(g18[:, GLOVE_18.index(name)], g22[:, GLOVE_22.index(name)])
    np.testing.assert_array_equal(person.finger_flexion(t), g18[:, INDEX_MIDDLE].mean(axis=1))
    assert np.all(np.isfinite(g22))
