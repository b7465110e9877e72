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


# --- path level and the whole plan -------------------------------------------------------------


def _detour_demo(task):
    """Points on the seat-floor C-surface (body vertex 0 on the floor, tilted): out towards
    the rebate wall and back past the start, a detour of about 11 mm for 3 mm of progress."""
    from pbd.sim.features import task_features

    y0 = task_features(task).q_assembled[0]
    (contact,) = tuple(parse_formation("body.v0/bottom.e4", task))
    ys = np.r_[np.linspace(y0, y0 - 0.004, 40), np.linspace(y0 - 0.004, y0 + 0.003, 70)]
    q = np.column_stack([ys, np.full_like(ys, 0.25), np.full_like(ys, 0.3), np.zeros_like(ys)])
    surf = CSurface(task, (contact,), (contact.truth_params(task),))
    q, ok = surf.project(q)
    assert ok.all()
    return surf, q


def test_roadmap_shortens_a_detour(task):
    from pbd.plan.roadmap import Boundary, build_roadmap

    surf, q = _detour_demo(task)
    # boundary: v0 in the corner against the wall (its own C-surface), demonstrated at the detour's end
    corner = tuple(sorted(parse_formation("body.v0/bottom.e4+body.v0/bottom.e5", task)))
    bsurf = CSurface(task, corner, tuple(c.truth_params(task) for c in corner))
    near_wall = q[38] + np.column_stack([np.full(20, -0.003), np.zeros(20), np.linspace(-0.05, 0.05, 20),
                                         np.zeros(20)])
    bpts, ok = bsurf.project(near_wall)
    assert ok.all()
    rm = build_roadmap(task, surf, [q], [Boundary("corner", bsurf, [bpts])], {"body.v0/bottom.e5": 1e-4},
                       rng=np.random.default_rng(0))
    assert rm.info["n_free"] > 0
    path = rm.shortest(q[0], q[-1])
    assert path is not None
    assert task.path_length(path) < 0.8 * task.path_length(q)
    assert np.abs(surf.phi(path)).max() < 1e-9  # on the C-surface
    np.testing.assert_allclose(path[0], q[0]) and np.testing.assert_allclose(path[-1], q[-1])


def test_denoise_default_demonstrations(tmp_path, task):
    from pbd.cli import main
    from pbd.learn.model import read_model

    model = tmp_path / "model.json"
    assert main(["fit", str(default_demos_dir()), "--out", str(model)]) == 0
    assert main(["denoise", str(default_demos_dir()), "--model", str(model), "--out", str(tmp_path / "plan.json")]) == 0
    import json

    plan = json.loads((tmp_path / "plan.json").read_text())
    assert plan["format"] == "pbd-plan/1"
    goal = formation_label(assembled_formation(task))
    assert plan["sequence"][0] == "free" and plan["sequence"][-1] == goal
    m = read_model(model, task)
    for s in plan["segments"]:
        assert s["method"] in ("roadmap", "demonstrated")
        if s["method"] == "roadmap" and s["state"] != "free":
            cs = tuple(sorted(parse_formation(s["state"], task)))
            surf = CSurface(task, cs, tuple(m.surfaces[c.label].params for c in cs))
            assert np.abs(surf.phi(np.array(s["derived"]))).max() < 1e-4
    cmd = np.array(plan["command"])
    assert np.all(np.isfinite(cmd)) and cmd.shape[1] == 4
    report = (tmp_path / "plan.md").read_text()
    assert "| demo | # | state | method | noise removed? |" in report and "Kaiser & Dillmann" in report


def test_denoise_config_and_determinism(tmp_path, task):
    """The paper's parameters come from config; a bad key is refused; the same seed gives
    the same plan, another seed another roadmap."""
    from pathlib import Path

    from pbd.errors import ConfigError
    from pbd.learn.model import read_model, write_model
    from pbd.learn.pipeline import learn
    from pbd.plan.planner import denoise, settings_from_toml

    paper = Path(__file__).resolve().parent.parent / "config" / "denoise" / "paper.toml"
    cfg = settings_from_toml(paper)
    assert cfg.roadmap.md_factor == 3.0 and cfg.roadmap.eps_factor == 3.0 and cfg.roadmap.mcd_l_factor == 0.05
    bad = tmp_path / "bad.toml"
    bad.write_text("[denoise]\nmdfactor = 3\n")
    with pytest.raises(ConfigError, match="unknown key"):
        settings_from_toml(bad)
    demos = [read_demo(f, task) for f in sorted(default_demos_dir().glob("*.csv"))[:2]]
    res = learn(task, demos, "refined")
    model = read_model(write_model(res, tmp_path / "m.json"), task)
    a = denoise(task, model, demos, res.labels, cfg)
    b = denoise(task, model, demos, res.labels, cfg)
    np.testing.assert_array_equal(a.command, b.command)
    other = settings_from_toml(paper)
    from dataclasses import replace

    c = denoise(task, model, demos, res.labels, replace(other, seed=5))
    assert any(not np.array_equal(x.derived, y.derived) for x, y in zip(a.segments, c.segments)
               if x.method == "roadmap")
