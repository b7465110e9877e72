"""The roadmap's clearance test from uncertain boundary surfaces (pbd.plan.roadmap._clear_phi)
asks for the distance to keep only at the points still in question, with the same verdicts."""

from __future__ import annotations

import numpy as np

from pbd.plan.roadmap import _clear_phi


def test_the_clearance_verdicts_are_those_of_every_point_and_only_the_open_points_are_measured():
    rng = np.random.default_rng(4)
    q = rng.uniform(-0.1, 0.1, size=(400, 4))  # [m, m, rad, m]
    phi = rng.uniform(-3e-3, 3e-3, size=(400, 3))  # [m] three boundary inequalities
    asked = []

    def need(at):  # [m] 1-2 mm to keep, growing with y: a row-wise distance as a position SD is
        asked.append(len(at))
        return 1e-3 + 5e-3 * np.abs(at[:, 0])

    clearance = {0: need, 2: need}
    where = rng.uniform(size=400) < 0.3
    everywhere = _clear_phi(clearance, phi, q)
    assert asked[0] == 400 and asked[1] < 400  # the second inequality is asked of the first's passes
    asked.clear()
    masked = _clear_phi(clearance, phi, q, where)
    assert np.array_equal(masked, where & everywhere)
    assert asked[0] == where.sum() and sum(asked) < where.sum() * 2  # the second asks fewer
    assert not masked[~where].any()
    assert 0 < masked.sum() < where.sum()  # some points are closer than 1 mm, some are not
