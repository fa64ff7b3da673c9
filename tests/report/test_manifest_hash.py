"""A series' hash is the canonical JSON's hash of its columns, however it is built."""

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from studio.report.manifest import canonical_json, columns_hash, numeric_hash


def _reference(columns):
    return numeric_hash({k: np.asarray(v, float).ravel() for k, v in columns.items()})


def test_odd_values_and_dropped_keys_hash_as_the_canonical_form():
    cols = {"x_m": np.array([0.0, -0.0, np.nan, np.inf, -np.inf, 1e-300, -1.5e10, np.pi, 5e-324]),
            "wall_s": np.ones(3), "empty": np.array([]), 3: np.array([1.0, 2.5])}
    assert columns_hash(cols) == _reference(cols)
    # the timing column is not part of the result: changing it changes nothing
    assert columns_hash(dict(cols, wall_s=np.zeros(2))) == columns_hash(cols)
    assert '"wall_s"' not in canonical_json(cols)


@settings(max_examples=60, deadline=None)
@given(arrays(np.float64, st.integers(0, 50)), arrays(np.float64, st.integers(0, 50)))
def test_any_floats_hash_as_the_canonical_form(a, b):
    cols = {"t_s": a, "u_V": b}
    assert columns_hash(cols) == _reference(cols)
