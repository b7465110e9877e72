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


def test_the_search_matrix_with_a_start_and_goal_added_is_the_matrix_of_all_edges_made_at_once(task):
    from scipy.sparse import coo_matrix

    from pbd.plan.csurface import CSurface
    from pbd.plan.roadmap import Roadmap, _quantised

    rng = np.random.default_rng(6)
    n = 300
    nodes = rng.uniform(-0.05, 0.05, size=(n, 4))
    pairs = np.unique(np.sort(rng.integers(0, n, size=(2000, 2)), axis=1), axis=0)
    pairs = pairs[pairs[:, 0] != pairs[:, 1]]
    d = task.distance(nodes[pairs[:, 0]], nodes[pairs[:, 1]])  # [m]
    graph = coo_matrix((np.r_[d, d], (np.r_[pairs[:, 0], pairs[:, 1]], np.r_[pairs[:, 1], pairs[:, 0]])),
                       shape=(n, n))
    rm = Roadmap(task, CSurface(task, (), ()), nodes, np.zeros(n, dtype=int), graph, [], {()}, 0.01)
    si, gi = np.unique(rng.integers(0, n, 9)), np.unique(rng.integers(0, n, 7))
    sc, gc = rng.uniform(1e-4, 1e-2, len(si)), rng.uniform(1e-4, 1e-2, len(gi))
    rows = np.r_[np.full(len(si), n), si, np.full(len(gi), n + 1), gi]
    cols = np.r_[si, np.full(len(si), n), gi, np.full(len(gi), n + 1)]
    vals = np.r_[sc, sc, gc, gc]
    at_once = coo_matrix((_quantised(np.r_[graph.data, vals]), (np.r_[graph.row, rows], np.r_[graph.col, cols])),
                         shape=(n + 2, n + 2)).tocsr()
    added = rm.search_graph() + coo_matrix((_quantised(vals), (rows, cols)), shape=(n + 2, n + 2)).tocsr()
    assert np.array_equal(added.indptr, at_once.indptr) and np.array_equal(added.indices, at_once.indices)
    assert added.data.tobytes() == at_once.data.tobytes()
    assert rm.search_graph() is rm.search_graph()  # made once per graph
    rm.graph = coo_matrix(([1e-3, 1e-3], ([0, 1], [1, 0])), shape=(n, n))
    assert rm.search_graph().nnz == 2  # and again for a new graph
