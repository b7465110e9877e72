"""The edges' far ends (pbd.task.planar.next_vertices) are numpy's roll by one vertex."""

from __future__ import annotations

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from pbd.task.planar import next_vertices


@settings(max_examples=30, deadline=None)
@given(n=st.integers(1, 12), lead=st.lists(st.integers(1, 4), max_size=2), seed=st.integers(0, 2**31))
def test_the_far_end_of_each_edge_is_the_next_vertex_round_the_polygon(n, lead, seed):
    v = np.random.default_rng(seed).uniform(-0.3, 0.3, size=(*lead, n, 2))  # [m]
    got = next_vertices(v)
    assert got.tobytes() == np.roll(v, -1, axis=-2).tobytes() and got.shape == v.shape
    assert np.array_equal(got[..., -1, :], v[..., 0, :])  # the last edge closes the polygon
