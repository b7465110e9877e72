"""Checks of plan paths along their whole length (pbd.plan.verify) and what the planner makes
of them: every edge on its C-surface and out of the supports, the goal from the demonstrations."""

from __future__ import annotations

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from pbd.plan.verify import check_path, check_paths, densify, densify_at, true_surface

_COORD = st.floats(-1.0, 1.0, allow_nan=False, allow_infinity=False)


@settings(max_examples=60, deadline=None)
@given(path=arrays(float, st.tuples(st.integers(1, 12), st.just(4)), elements=_COORD),
       spacing=st.floats(1e-4, 0.2), repeat=st.integers(0, 3))
def test_densify_puts_no_gap_wider_than_the_spacing_and_keeps_every_point_in_order(task, path, spacing, repeat):
    if repeat:  # zero-length edges too
        path = np.repeat(path, repeat + 1, axis=0)
    out, where = densify_at(path, task, spacing)
    assert len(out) >= len(path)
    if len(out) > 1:
        assert task.distance(out[1:], out[:-1]).max() <= spacing + 1e-15  # round-off of the interpolation
    np.testing.assert_array_equal(out[0], path[0])
    np.testing.assert_array_equal(out[-1], path[-1])
    # every original point, exactly, in order, at its own place along the polyline
    at = np.flatnonzero(np.isclose(where, np.round(where)) & (np.abs(where - np.round(where)) < 1e-12))
    kept = at[np.r_[True, np.diff(np.round(where[at])) > 0]]
    assert len(kept) == len(path)
    np.testing.assert_array_equal(out[kept], path)
    assert np.all(np.diff(where) >= 0)
    np.testing.assert_array_equal(densify(path, task, spacing), out)


@settings(max_examples=30, deadline=None)
@given(paths=st.lists(arrays(float, st.tuples(st.integers(1, 8), st.just(4)),
                             elements=st.floats(-0.05, 0.05, allow_nan=False)), min_size=1, max_size=5),
       state=st.sampled_from(["free", "body.v0/bottom.e4", "body.v0/bottom.e4+head.v2/top.e2"]))
def test_paths_checked_together_are_checked_as_each_alone_bit_for_bit(task, paths, state):
    """One penetration evaluation over several paths' points gives each path's own check:
    depth, where, distance off its surface, points (paths near the default's seat, mm to
    cm off it)."""
    seat = np.array([0.555, 0.213, 0.0, 0.006])
    paths = [seat + p for p in paths]
    surfaces = [true_surface(task, state), None] * len(paths)
    together = check_paths(paths, task, task, surfaces[:len(paths)])
    alone = [check_path(p, task, task, s) for p, s in zip(paths, surfaces)]
    for a, b in zip(together, alone):
        assert a.depth == b.depth and a.depth_at == b.depth_at and a.off == b.off and a.off_at == b.off_at
        assert a.points == b.points and a.depth >= 0.0


def test_densify_of_a_straight_edge_spaces_its_points_evenly(task):
    a, b = np.array([0.5, 0.3, 0.0, 0.0]), np.array([0.51025, 0.3, 0.0, 0.0])  # 10.25 mm apart
    out = densify(np.vstack([a, b]), task, 5e-4)
    assert len(out) == 22  # 21 gaps of 0.488 mm
    np.testing.assert_allclose(task.distance(out[1:], out[:-1]), 10.25e-3 / 21, rtol=1e-9)


def test_a_chord_between_two_points_on_a_curved_surface_is_judged_off_it_and_inside(task):
    """Two configurations with the head's vertex 2 on the top support's face, 0.6 rad apart
    (body base over the bottom rebate): both are on the surface and free, the straight edge
    between them is neither."""
    surf = true_surface(task, "head.v2/top.e0")
    ends = np.array([[0.555, 0.0, 0.3, 0.02], [0.555, 0.0, 0.9, 0.02]])
    face = task.support("top").polygon.vertices[0, 1]
    ends[:, 1] = face - task.to_task(ends, "head", task.head.polygon.vertices[2:3])[:, 0, 1]
    at_vertices = check_path(ends, task, task, surf, spacing=1e9)
    assert at_vertices.off < 1e-9 and at_vertices.depth < 1e-6
    along = check_path(ends, task, task, surf)
    assert along.off > 5e-3 and along.depth > 5e-3
    assert 0 < along.off_at < 1
