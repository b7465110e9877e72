"""The roadmap's named steps (pbd.plan.roadmap): boundary inequalities, join distance,
likely-free samples, graph edges and the shortest path, each checked against what it
stands for in C-space [m, rad; lengths in the task's C-space metric, m]."""

from __future__ import annotations

from dataclasses import fields

import numpy as np
import pytest

from pbd.plan.csurface import CSurface
from pbd.plan.roadmap import (Boundary, RoadmapSettings, _boundary_inequalities, _join_distance,
                              build_roadmap)
from pbd.task.contacts import parse_formation

RMSE = {"body.v0/bottom.e5": 1e-4}  # [m]


def _surface(task, formation: str) -> CSurface:
    """The C-surface of a formation with the task's nominal parameters."""
    contacts = tuple(sorted(parse_formation(formation, task)))
    return CSurface(task, contacts, tuple(c.truth_params(task) for c in contacts))


def _onto(surf: CSurface, q: np.ndarray) -> np.ndarray:
    """q (N, 4) projected onto surf, every point reached."""
    x, ok = surf.project(q)
    assert ok.all()
    return x


@pytest.fixture(scope="module")
def detour(task):
    """The seat floor's C-surface (body vertex 0 on it, tilted 0.3 rad), one demonstration
    going out 4 mm towards the rebate wall and back 7 mm past its start, and a boundary
    (vertex 0 in the corner against the wall) demonstrated at the detour's far end, tilted
    by up to 0.05 rad either way."""
    from pbd.sim.features import task_features

    surf = _surface(task, "body.v0/bottom.e4")
    y = task_features(task).q_assembled[0] + np.r_[np.linspace(0, -4e-3, 40), np.linspace(-4e-3, 3e-3, 70)]
    q = _onto(surf, np.outer(y, [1, 0, 0, 0]) + [0.0, 0.25, 0.3, 0.0])
    tilt = np.linspace(-0.05, 0.05, 20)
    corner = _surface(task, "body.v0/bottom.e4+body.v0/bottom.e5")
    boundary = Boundary("corner", corner, [_onto(corner, q[38] + np.outer(tilt, [0, 0, 1, 0]) + [-3e-3, 0, 0, 0])])
    rm = build_roadmap(task, surf, [q], [boundary], RMSE, rng=np.random.default_rng(0))
    return surf, q, boundary, rm


def test_every_likely_free_point_lies_on_the_surface_inside_its_bounded_region_and_the_task_limits(task, detour):
    surf, _, _, rm = detour
    free = rm.nodes[rm.kind == 1]
    assert len(free) > 10
    assert np.abs(surf.phi(free)).max() < 1e-9  # on S [m]
    assert rm.valid(free).all() and task.within_limits(free).all()
    # every boundary inequality cleared by at least its eps [m], on a side the demonstration showed
    ((_, _, eps),) = rm.extra
    phi = rm.inside(free)[1][:, 0]
    assert np.all(np.abs(phi) >= eps)
    assert not rm.bands and set(map(tuple, np.sign(phi)[:, None].astype(int))) <= rm.patterns


def test_every_graph_edge_weighs_the_c_space_distance_between_its_nodes_and_links_stay_within_mcd_l(task, detour):
    _, q, _, rm = detour
    g = rm.graph.tocoo()
    assert (abs(rm.graph - rm.graph.T)).max() == 0.0  # undirected
    d = task.distance(rm.nodes[g.row], rm.nodes[g.col])
    np.testing.assert_array_equal(g.data, np.maximum(d, 1e-12))
    link = (rm.kind[g.row] == 1) | (rm.kind[g.col] == 1)
    assert link.any() and np.all(g.data[link] <= rm.mcd_l + 1e-15)
    # the demonstration's successive points are all joined
    dense = rm.graph.tocsr()
    n = len(q)
    assert all(dense[i, i + 1] > 0 for i in range(n - 1))
    assert g.nnz == 2 * rm.info["n_edges"]


def test_the_shortest_path_is_as_long_as_its_graph_edges_and_no_longer_than_the_demonstration(task, detour):
    _, q, _, rm = detour
    path = rm.shortest(q[0], q[-1])
    assert path is not None
    np.testing.assert_array_equal(path[0], q[0])
    np.testing.assert_array_equal(path[-1], q[-1])
    dist, idx = rm.tree.query(path[1:-1] * task.metric_weights)
    assert np.all(dist == 0.0)  # every via point is a node of the roadmap
    dense = rm.graph.tocsr()
    weights = [dense[i, j] for i, j in zip(idx[:-1], idx[1:])]
    assert all(w > 0 for w in weights)  # consecutive nodes are joined by an edge
    legs = task.distance(path[[0, -2]], path[[1, -1]])  # start and goal to the graph [m]
    length = task.path_length(path)
    assert abs(length - (sum(weights) + legs.sum())) < 1e-12
    chord = float(task.distance(q[:1], q[-1:])[0])
    assert chord - 1e-12 <= length <= task.path_length(q) + 1e-12


def test_the_roadmap_keeps_its_settings_and_its_results_apart(task, detour):
    surf, q, boundary, _ = detour
    cfg = RoadmapSettings(line_checks=7, samples=200)
    rm = build_roadmap(task, surf, [q], [boundary], RMSE, cfg, np.random.default_rng(0))
    assert rm.settings is cfg
    # mcd_d is both: the setting may be None (the paper's rule), the result is the distance used [m]
    assert {f.name for f in fields(RoadmapSettings)} & set(rm.info) == {"mcd_d"}
    assert cfg.mcd_d is None and 0.0 < rm.info["mcd_d"] < 0.01
    assert rm.info["n_free"] > 0 and rm.graph is not None and rm.graph.shape == (len(rm.nodes),) * 2


def test_boundary_inequalities_are_the_boundaries_primitives_not_on_the_surface_once_each(task, detour):
    surf, _, boundary, _ = detour
    corner_too = Boundary("corner again", boundary.surface, boundary.clean)
    extra = _boundary_inequalities(surf, [boundary, corner_too], RMSE, 3.0)
    assert [c.label for c, _, _ in extra] == ["body.v0/bottom.e5"]
    assert extra[0][2] == pytest.approx(3.0 * 1e-4)  # eps [m]
    ((_, _, eps),) = _boundary_inequalities(surf, [boundary], {}, 2.0)
    assert eps == pytest.approx(2.0 * 5e-4)  # no RMSE known: 0.5 mm
    assert _boundary_inequalities(surf, [], RMSE, 3.0) == []


def test_the_join_distance_is_the_largest_step_but_never_beyond_ten_typical_steps(task):
    steps = np.zeros((50, 4))
    steps[:, 0] = np.linspace(0.0, 0.049, 50)  # 1 mm apart in y [m]
    assert _join_distance(task, [steps], None) == pytest.approx(1e-3, rel=1e-9)
    glitch = steps.copy()
    glitch[25:, 0] += 0.1  # one step of 101 mm
    assert _join_distance(task, [glitch], None) == pytest.approx(1e-2, rel=1e-9)
    assert _join_distance(task, [glitch], 2e-3) == 2e-3  # a setting wins
    assert _join_distance(task, [steps[:1]], None) == 0.0  # no step at all
