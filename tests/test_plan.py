"""Task-level graph, C-surface projection and the denoising baselines."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from pbd.cli import default_demos_dir
from pbd.io.demo import read_demo
from pbd.learn.datasets import Segment, segments_of
from pbd.plan.baselines import (drop_ineffective, kaiser_dillmann, most_consistent, remove_loops, resample,
                                straight_line)
from pbd.plan.csurface import CSurface
from pbd.plan.taskgraph import NoSequenceError, best_sequence, transition_graph
from pbd.task.contacts import assembled_formation, formation_label, parse_formation


def _segs(demo, states):
    out, k = [], 0
    for s in states:
        out.append(Segment(demo, s, k, k + 10))
        k += 10
    return out


def test_best_sequence_prefers_cheap_then_frequent():
    segs = (_segs("a", ["free", "x", "goal"]) + _segs("b", ["free", "y", "goal"]) + _segs("c", ["free", "y", "goal"])
            + _segs("d", ["free", "w", "z", "goal"]))
    g = transition_graph(segs)
    assert g.nodes["y"]["visits"] == 2 and g.edges["free", "y"]["count"] == 2
    cost = {"free": 0, "x": 1.0, "y": 1.0, "w": 0.6, "z": 0.6, "goal": 0.5}
    assert best_sequence(g, "goal", cost.get) == ["free", "y", "goal"]  # tie: y is demonstrated more
    cost["x"] = 0.5
    assert best_sequence(g, "goal", cost.get) == ["free", "x", "goal"]
    with pytest.raises(NoSequenceError):
        best_sequence(g, "nowhere", cost.get)


def test_transition_graph_of_the_default_demos(task):
    demos = [read_demo(f, task) for f in sorted(default_demos_dir().glob("*.csv"))]
    segs = [s for d in demos for s in segments_of(d.name, d.label)]
    g = transition_graph(segs)
    goal = formation_label(assembled_formation(task))
    assert g.nodes["free"]["visits"] >= 6 and g.nodes[goal]["visits"] == 6
    seq = best_sequence(g, goal, lambda s: 1.0)
    assert seq[0] == "free" and seq[-1] == goal


@settings(max_examples=30, deadline=None)
@given(seed=st.integers(0, 10_000), which=st.sampled_from(["body.v0/bottom.e4", "body.v0/bottom.e4+head.v2/top.e0",
                                                           "body.v0/bottom.e4+body.v1/bottom.e4+head.v2/top.e2+head.v3/top.e2"]))
def test_projection_lands_on_the_surface_and_is_closest(task, seed, which):
    """Projected points satisfy every constraint, and no other point of the surface near them
    is closer to the original (first-order optimality: the offset is normal to the surface)."""
    rng = np.random.default_rng(seed)
    cs = tuple(sorted(parse_formation(which, task)))
    surf = CSurface(task, cs, tuple(c.truth_params(task) for c in cs))
    q = np.column_stack([rng.uniform(0.54, 0.57, 20), rng.uniform(0.212, 0.22, 20), rng.uniform(-0.3, 0.3, 20),
                         rng.uniform(0.003, 0.02, 20)])
    x, ok = surf.project(q)
    assert ok.all()
    assert np.abs(surf.phi(x)).max() < 1e-9
    # the metric-weighted offset lies in the span of the constraint gradients
    w2 = task.metric_weights ** 2
    for xi, qi, ji in zip(x, q, surf.jacobian(x)):
        off = w2 * (qi - xi)
        coef, *_ = np.linalg.lstsq(ji.T, off, rcond=None)
        assert np.linalg.norm(ji.T @ coef - off) <= 1e-8 + 1e-6 * np.linalg.norm(off)


def test_baselines(task):
    t = np.linspace(0, 1, 200)[:, None]
    a, b = np.array([0.5, 0.25, 0.1, 0.0]), np.array([0.56, 0.22, 0.0, 0.0])
    line = a + t * (b - a)
    # a loop in the middle: go out and come back
    loop = np.r_[line[:100], line[100] + np.linspace(0, 1, 40)[:, None] * np.array([0, 0.02, 0, 0]),
                 line[100] + np.linspace(1, 0, 40)[:, None] * np.array([0, 0.02, 0, 0]), line[100:]]
    cut = remove_loops(loop, task, radius=5e-4)
    assert task.path_length(cut) < task.path_length(loop) - 0.03
    np.testing.assert_allclose(cut[-1], loop[-1])
    # hesitation: many tiny moves are dropped
    hes = np.r_[line[:50], line[50] + np.random.default_rng(0).normal(scale=1e-5, size=(100, 4)), line[50:]]
    assert len(drop_ineffective(hes, task, 1e-3)) < 0.5 * len(hes)
    kd = kaiser_dillmann(loop, task, 1e-3, 5e-4)
    assert task.path_length(kd) <= task.path_length(loop)
    sl = straight_line(a, b, task)
    assert task.path_length(sl) == pytest.approx(float(task.distance(a, b)))
    r = resample(loop, task, 30)
    assert len(r) == 30 and np.allclose(r[0], loop[0]) and np.allclose(r[-1], loop[-1])
    assert most_consistent([line, line + 0.001, loop], task) in (0, 1)
