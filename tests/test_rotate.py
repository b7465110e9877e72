"""Rotating points by components (pbd.task.geometry.rotate) is numpy's einsum bit for bit, the
signs of zeros included, for one or many rotations and shared or per-rotation points."""

from __future__ import annotations

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from pbd.task.geometry import rotate, rotation


@settings(max_examples=60, deadline=None)
@given(lead=st.lists(st.integers(1, 30), max_size=2), m=st.integers(1, 10), shared=st.booleans(),
       transpose=st.booleans(), seed=st.integers(0, 2**31))
def test_rotating_by_components_is_einsum_bit_for_bit(lead, m, shared, transpose, seed):
    rng = np.random.default_rng(seed)
    theta = rng.uniform(-np.pi, np.pi, size=tuple(lead))  # [rad]
    theta.flat[:1] = 0.0  # sin 0 = 0: products of zero, whose sign einsum sets
    r = rotation(theta)
    pts = rng.uniform(-0.2, 0.2, size=(m, 2) if shared else (*lead, m, 2))  # [m]
    pts[..., 0, :] = 0.0
    want = np.einsum("...ji,...mj->...mi" if transpose else "...ij,...mj->...mi", r, pts)
    got = rotate(r, pts, transpose)
    assert got.shape == want.shape and got.tobytes() == want.tobytes()
    assert np.allclose(np.linalg.norm(got, axis=-1), np.linalg.norm(np.broadcast_to(pts, got.shape), axis=-1))
