"""The stand-off from uncertain supports (pbd.plan.standoff): its bounds, and grown supports
against shapely's mitred buffer as an independent oracle."""

from __future__ import annotations

import numpy as np
import shapely
from hypothesis import given, settings
from hypothesis import strategies as st

from pbd.plan.standoff import grown_polygon, grown_supports, stand_off
from pbd.plan.verify import ON_SURFACE, PENETRATION


@given(st.floats(min_value=0.0, max_value=0.05), st.floats(min_value=0.5, max_value=5.0))
def test_a_stand_off_is_never_negative_nor_more_than_half_the_band_between_penetration_and_on_surface(se, sigmas):
    s = stand_off(se, sigmas)
    assert 0.0 <= s <= 0.5 * (ON_SURFACE - PENETRATION) + 1e-15
    # where the band allows, a true surface within sigmas SE is neither gone into nor left
    if sigmas * se <= 0.5 * (ON_SURFACE + PENETRATION):
        assert sigmas * se - s <= PENETRATION + 1e-12
        assert s + sigmas * se <= ON_SURFACE + 1e-12


def test_a_surface_known_to_a_sixth_of_the_allowed_penetration_is_not_stood_off():
    assert stand_off(PENETRATION / 6, 3.0) == 0.0
    assert stand_off(None, 3.0) == 0.0 and stand_off(float("inf"), 3.0) == 0.0


@given(st.floats(min_value=1e-5, max_value=2e-3))
@settings(max_examples=30, deadline=None)
def test_grown_supports_are_shapelys_mitred_buffer_of_the_same_polygons(task, by):
    for s in task.supports:
        grown = grown_polygon(s.polygon, by)
        oracle = shapely.Polygon(s.polygon.vertices).buffer(by, join_style="mitre", mitre_limit=1e3)
        mine = shapely.Polygon(grown.vertices)
        assert grown.n == s.polygon.n  # vertex order kept: contacts keep their labels
        assert mine.symmetric_difference(oracle).area <= 1e-9 * oracle.area
        # every edge line moved by ``by`` along its outward normal, its direction kept
        np.testing.assert_allclose(grown.normals, s.polygon.normals, atol=1e-9)
        np.testing.assert_allclose(grown.offsets - s.polygon.offsets, by, atol=1e-12)


def test_growing_the_supports_leaves_the_spindle_as_it_is(task):
    g = grown_supports(task, 5e-4)
    np.testing.assert_array_equal(g.body.polygon.vertices, task.body.polygon.vertices)
    np.testing.assert_array_equal(g.head.polygon.vertices, task.head.polygon.vertices)
    assert [s.name for s in g.supports] == [s.name for s in task.supports]
