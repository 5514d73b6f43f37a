"""Tile coder: active-feature count, range, uniqueness, locality and determinism."""

import itertools
import json
import subprocess
import sys

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from policy.tiles import TileCoder, displacements, encode_reference

CODER = TileCoder()
unit = st.floats(0.0, 1.0, allow_nan=False)
state = st.lists(unit, min_size=4, max_size=4)


def test_paper_configuration() -> None:
    assert CODER.n_active == 51
    assert CODER.n_features_unhashed == 108_801
    assert CODER.baseline_index == 2047


def test_every_dimension_gets_all_offsets() -> None:
    assert displacements(25, 4) == (1, 3, 7, 9)
    assert CODER.offsets_per_dimension() == [25, 25, 25, 25]
    # The pitfall the displacements avoid: 5 shares a factor with 25.
    assert len({(t * 5) % 25 for t in range(25)}) == 5
    assert TileCoder(tilings=32).offsets_per_dimension() == [32] * 4


@settings(max_examples=200, deadline=None)
@given(state)
def test_active_indices_count_range_unique(x: list[float]) -> None:
    idx = CODER.encode(x)
    assert idx.shape == (51,)
    assert idx.min() >= 0 and idx.max() < 2048
    assert len(np.unique(idx)) == 51
    assert idx[-1] == CODER.baseline_index
    assert CODER.baseline_index not in idx[:-1]


@settings(max_examples=100, deadline=None)
@given(state)
def test_kernel_matches_pure_python_reference(x: list[float]) -> None:
    assert np.array_equal(CODER.encode(x), encode_reference(CODER, x))


def test_inputs_outside_unit_range_are_clipped_and_nan_is_safe() -> None:
    assert np.array_equal(CODER.encode([-3, 0.5, 7, 0.5]), CODER.encode([0, 0.5, 1, 0.5]))
    idx = CODER.encode([np.nan, np.inf, -np.inf, 0.5])
    assert len(np.unique(idx)) == 51 and idx.max() < 2048


def test_nearby_states_share_most_features_distant_few() -> None:
    rng = np.random.default_rng(1)
    near, far = [], []
    for _ in range(300):
        x = rng.uniform(0.1, 0.9, 4)
        y = np.clip(x + rng.normal(0, 0.002, 4), 0, 1)
        z = rng.uniform(0, 1, 4)
        while np.abs(z - x).min() < 0.3:
            z = rng.uniform(0, 1, 4)
        a = set(CODER.encode(x).tolist())
        near.append(len(a & set(CODER.encode(y).tolist())))
        far.append(len(a & set(CODER.encode(z).tolist())))
    assert np.mean(near) > 45
    assert np.mean(far) < 5  # the baseline plus the odd hash collision


def test_generalisation_falls_with_distance() -> None:
    x = np.full(4, 0.5)
    base = set(CODER.encode(x).tolist())
    shared = []
    for d in (0.0, 0.01, 0.03, 0.06, 0.12, 0.25):
        y = x.copy()
        y[3] += d
        shared.append(len(base & set(CODER.encode(y).tolist())))
    assert shared[0] == 51
    assert all(a >= b for a, b in itertools.pairwise(shared))
    assert shared[-1] <= 3


def test_same_indices_in_a_separate_process() -> None:
    states = np.random.default_rng(7).random((20, 4))
    code = (
        "import json, sys, numpy as np\n"
        "from policy.tiles import TileCoder\n"
        "xs = np.array(json.loads(sys.stdin.read()))\n"
        "print(json.dumps(TileCoder().encode(xs).tolist()))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], input=json.dumps(states.tolist()),
                         capture_output=True, text=True, check=True, timeout=120)
    assert json.loads(out.stdout) == CODER.encode(states).tolist()


def test_hash_seed_changes_the_layout() -> None:
    x = [0.2, 0.4, 0.6, 0.8]
    other = TileCoder(hash_seed=1).encode(x)
    assert not np.array_equal(other, CODER.encode(x))


def test_describe_names_everything_a_weights_file_must_match() -> None:
    d = CODER.describe()
    for key in ("tilings", "resolutions", "memory", "hash", "hash_seed", "displacements"):
        assert key in d


@pytest.mark.parametrize("kwargs", [{"tilings": 0}, {"resolutions": ()}, {"resolutions": (0,)},
                                    {"memory": 10}, {"hash_seed": -1}])
def test_invalid_parameters(kwargs: dict) -> None:
    with pytest.raises(ValueError):
        TileCoder(**kwargs)


def test_batch_encoding_equals_single() -> None:
    xs = np.random.default_rng(3).random((50, 4))
    batch = CODER.encode(xs)
    for i in range(50):
        assert np.array_equal(batch[i], CODER.encode(xs[i]))
