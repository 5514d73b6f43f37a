"""Trigno SDK client, the sans-I/O data codec: whole samples from any TCP split, and the
sample clock."""

from __future__ import annotations

import struct

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from drivers.trigno.data import SampleAssembler, SampleClock

# -- sample reassembly ------------------------------------------------------------------------


@settings(max_examples=60)
@given(st.integers(1, 40), st.sampled_from([16, 144, 48]), st.sampled_from(["<", ">"]),
       st.data())
def test_whole_samples_from_any_split(n: int, width: int, order: str, data) -> None:
    """However TCP cuts the stream, the samples come out whole and unshifted."""
    values = np.arange(n * width, dtype=np.float32).reshape(n, width) * np.float32(0.5) - 7
    raw = values.astype(order + "f4").tobytes()
    cuts = sorted(data.draw(st.lists(st.integers(0, len(raw)), max_size=12)))
    asm = SampleAssembler(width, order)
    out = [asm.feed(raw[a:b]) for a, b in zip([0, *cuts], [*cuts, len(raw)], strict=True)]
    got = np.concatenate(out)
    assert got.dtype == np.float32 and got.dtype.isnative
    np.testing.assert_array_equal(got, values)
    assert asm.pending == 0


def test_partial_sample_is_held_back() -> None:
    asm = SampleAssembler(16)
    one = struct.pack("<16f", *range(16))
    assert asm.feed(one[:37]).shape == (0, 16)
    assert asm.pending == 37
    np.testing.assert_array_equal(asm.feed(one[37:] + one[:5])[0], np.arange(16))
    assert asm.pending == 5


# -- sample clock -----------------------------------------------------------------------------


def test_sample_clock_follows_the_least_delayed_chunk_and_never_stamps_the_future() -> None:
    rate, spf = 2000.0, 27
    rng = np.random.default_rng(0)
    clk = SampleClock(rate)
    t0 = 100.0
    for k in range(1, 2000):
        count = k * spf
        true_last = t0 + (count - 1) / rate
        arrival = true_last + 0.0005 + rng.exponential(0.002)  # latency >= 0.5 ms
        t = clk.stamp(count, arrival)
        assert t <= arrival
        if k > 100:
            assert 0.0 <= t - true_last <= 0.0012
    assert clk.time_of(0) == pytest.approx(t0 + 0.0005, abs=0.0007)


def test_sample_clock_tracks_a_fast_base_clock() -> None:
    """A base whose crystal runs 50 ppm fast: samples arrive earlier than the nominal rate
    says, the anchor creeps up (leak 100 ppm) and the stamps stay close."""
    rate, spf = 2000.0, 27
    clk = SampleClock(rate, clock_leak=1e-4)
    worst = 0.0
    for k in range(1, 20000):  # ~4.5 min
        count = k * spf
        true_last = 5.0 + (count - 1) / (rate * (1 + 50e-6))
        arrival = true_last + 0.001
        worst = max(worst, abs(clk.stamp(count, arrival) - true_last))
    assert worst < 0.002

