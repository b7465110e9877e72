"""Task-level graph, C-surface projection and the denoising baselines."""

from __future__ import annotations

import tempfile
from pathlib import Path

import numpy as np
import pytest
from conftest import quiet_learn
from hypothesis import given, settings
from hypothesis import strategies as st

from pbd.pipeline import default_demos_dir
from pbd.io.demo import read_demo
from pbd.learn.datasets import Segment, segments_of
from pbd.plan.baselines import (
    drop_ineffective,
    kaiser_dillmann,
    most_consistent,
    remove_loops,
    resample,
    straight_line,
)
from pbd.plan.csurface import CSurface
from pbd.plan.planner import PlannerSettings
from pbd.plan.standoff import stand_off
from pbd.plan.taskgraph import NoSequenceError, best_sequence, candidate_sequences, transition_graph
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


def test_transition_graph_passes_no_transition_through_a_refused_segment():
    segs = _segs("a", ["free", "x", "y", "goal"]) + _segs("b", ["free", "x", "goal"])
    g = transition_graph(segs, refused={segs[2]})  # a's visit of y: its label is contradicted
    assert "y" not in g
    assert g.edges["x", "goal"]["examples"] == [("b", 1, 2)]  # b's, not a bridge over a's y
    assert g.nodes["x"]["visits"] == 2 and g.edges["free", "x"]["examples"] == [("a", 0, 1), ("b", 0, 1)]
    assert best_sequence(g, "goal", lambda s: 1.0) == ["free", "x", "goal"]


def test_candidate_sequences_are_simple_demonstrated_paths_in_order_of_state_cost():
    segs = []
    for demo, states in (("a", ["free", "x", "goal"]), ("b", ["free", "y", "z", "goal"]),
                         ("c", ["free", "x", "y", "x", "goal"])):
        segs += [Segment(demo, st, 10 * i, 10 * i + 10) for i, st in enumerate(states)]
    g = transition_graph(segs)
    cost = {"x": 5.0, "y": 1.0, "z": 1.0, "goal": 1.0}.get
    found = candidate_sequences(g, "goal", cost, 10)
    assert found[0] == best_sequence(g, "goal", cost) == ["free", "y", "z", "goal"]
    assert sorted(map(tuple, found)) == sorted({("free", "y", "z", "goal"), ("free", "x", "goal"),
                                               ("free", "x", "y", "z", "goal"), ("free", "y", "x", "goal")})
    totals = [sum(cost(st) for st in q[1:]) for q in found]
    assert totals == sorted(totals)
    assert candidate_sequences(g, "goal", cost, 2) == found[:2]
    with pytest.raises(NoSequenceError):
        candidate_sequences(g, "nowhere", cost, 3)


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


@settings(max_examples=20, deadline=None)
@given(seed=st.integers(0, 10_000))
def test_a_point_the_head_contact_reaches_only_with_a_negative_compression_projects_with_the_head_sprung_out(task, seed):
    """As the spindle leaves a head contact the head springs out (delta = 0) while the spindle
    moves on: the closest point of the head contact's surface would need delta < 0. The
    projection holds delta at 0, lands on the surface and is the closest such point (scipy's
    constrained minimiser as the oracle)."""
    from scipy.optimize import minimize

    rng = np.random.default_rng(seed)
    c = parse_formation("head.v2/top.e0", task)
    (c,) = tuple(c)
    surf = CSurface(task, (c,), (c.truth_params(task),))
    on, ok = surf.project(np.array([[0.55, 0.25, 0.6, 0.005]]))
    assert ok.all()
    q = on[0].copy()
    q[3] = 0.0
    # lowered until the sprung-out head is 1-3 mm below the top: reachable only with delta < 0
    q[1] -= abs(surf.phi(q[None])[0, 0]) + rng.uniform(1e-3, 3e-3)
    assert surf.phi(q[None])[0, 0] > 0
    x, ok = surf.project(q[None])
    assert ok.all() and x[0, 3] == 0.0
    assert abs(surf.phi(x)[0, 0]) < 1e-9
    w = task.metric_weights[:3]
    best = minimize(lambda v: np.sum((w * (v - q[:3])) ** 2), x[0, :3], method="SLSQP",
                    constraints=[{"type": "eq", "fun": lambda v: surf.phi(np.r_[v, 0.0][None])[0]}],
                    options={"ftol": 1e-16, "maxiter": 200})
    assert best.success
    assert task.distance(x, q[None])[0] <= task.distance(np.r_[best.x, 0.0][None], q[None])[0] + 1e-7


@settings(max_examples=20, deadline=None)
@given(seed=st.integers(0, 10_000))
def test_projection_onto_nearly_redundant_fitted_surfaces_stays_local(task, seed):
    """Body flat on the floor and head flat on the ceiling constrain the tilt twice. Fitted
    equations are never exactly parallel: here each has its normal turned by up to 0.1 degree
    about where it was touched and its offset moved by up to 0.05 mm (within ``feasible``), as a regression leaves
    them. The projection must settle next to the point (not slide centimetres along the
    support to where the tilted equations happen to meet) and meet every equation to within
    their disagreement."""
    rng = np.random.default_rng(seed)
    cs = tuple(sorted(parse_formation("body.v0/bottom.e6+bottom.v6/body.e0+head.v3/top.e0+top.v1/head.e2", task)))
    exact = CSurface(task, cs, tuple(c.truth_params(task) for c in cs))
    start = np.column_stack([rng.uniform(0.53, 0.55, 10), np.full(10, 0.223), np.zeros(10), np.full(10, 0.025)])
    on, ok = exact.project(start)
    assert ok.all()
    ref = on[0]
    params = []
    for c in cs:
        p = dict(c.truth_params(task))
        t = rng.uniform(-1.75e-3, 1.75e-3)  # [rad]
        p["e"], p["f"] = np.cos(t) * p["e"] - np.sin(t) * p["f"], np.sin(t) * p["e"] + np.cos(t) * p["f"]
        one = CSurface(task, (c,), (p,))
        p["b"] += float(one.phi(ref[None])[0, 0]) + rng.uniform(-5e-5, 5e-5)  # turned about the touched place
        params.append(p)
    fitted = CSurface(task, cs, tuple(params))
    q = on + rng.normal(scale=[3e-4, 3e-4, 3e-3, 3e-4], size=on.shape)
    x, ok = fitted.project(q)
    assert ok.all()
    moved = np.abs(x - q).max(axis=0)
    # [m] no slide along the support: 0.43 m before, now 0.07 mm median and 2.1 mm the most over
    # 3000 seeds; across it, what the noise asks (1.3 mm the most)
    assert moved[0] < 5e-3 and moved[1] < 3e-3 and moved[3] < 3e-3, moved
    assert np.abs(fitted.phi(x)).max() <= 1e-4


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
    np.testing.assert_allclose(path[0], q[0])
    np.testing.assert_allclose(path[-1], q[-1])


def test_denoise_default_demonstrations(tmp_path, task):
    from command import main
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
            # on the fitted surfaces, stood off to their free side by what each one's
            # uncertainty asks, never further than the half millimetre stand_off allows
            want = np.array([stand_off(m.surfaces[c.label].position_se, PlannerSettings().clearance_sigmas)
                             for c in cs])
            assert np.all(want <= 0.5e-3 + 1e-12)
            assert np.abs(surf.phi(np.array(s["derived"])) - want).max() < 1e-4
    cmd = np.array(plan["command"])
    assert np.all(np.isfinite(cmd)) and cmd.shape[1] == 4
    # the command is the shortest from first contact of those chained that pass their own check
    compared = plan["sequences_compared"]
    assert compared and compared[0]["sequence"][0] == "free"
    passing = [c for c in compared if c["depth"] <= 5e-4]
    chosen = next(c for c in compared if c["sequence"] == plan["sequence"])
    assert chosen in passing and chosen["contact_length"] == min(c["contact_length"] for c in passing)
    report = (tmp_path / "plan.md").read_text()
    assert "| demo | # | state | method | noise removed? |" in report and "Kaiser & Dillmann" in report
    # ground truth: every contact segment with injected motion has its true shortest path, and
    # the derived path removed most of the teacher's excess over it (evaluation only)
    rows = [r.split("|")[1:-1] for r in report.splitlines() if r.startswith("| demo") and "| # |" not in r]
    excess = [float(r[-1].strip(" %")) for r in rows if r[-1].strip() != "-"]
    assert len(excess) >= 8 and np.median(excess) >= 90
    assert "excess over the true shortest path removed" in report
    # every baseline is judged by the same rule, in its own cell: "length (free, removed?)"
    assert all(c.strip().endswith(("Yes)", "No)", "No noise)")) for r in rows for c in r[10:13])


def test_denoise_config_and_determinism(tmp_path, task):
    """The paper's parameters come from config; a bad key is refused; the same seed gives
    the same plan, another seed another roadmap."""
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
    # another seed draws other likely-free points (the shortest way through them may still agree)
    drawn = [st for st, info in a.info["roadmaps"].items() if info is not None and info["n_free"] > 0]
    assert drawn and any(a.info["roadmaps"][st] != c.info["roadmaps"][st] for st in drawn)


# --- taking the tracker noise out, and keeping out of the supports --------------------------------


@settings(max_examples=20, deadline=None)
@given(seed=st.integers(0, 10_000), sigma=st.floats(1e-4, 2e-3))
def test_noise_level_of_white_noise_on_a_smooth_path(seed, sigma):
    from pbd.plan.smoothing import noise_level

    rng = np.random.default_rng(seed)
    t = np.linspace(0.0, 1.0, 600)
    y = 0.02 * np.sin(2 * np.pi * t) + rng.normal(0.0, sigma, len(t))
    # the estimate's own spread: 5.7 % standard deviation over 20000 seeds (mean 1.000 sigma);
    # six of them, so that the test fails on a biased estimator, not on an unlucky seed
    assert noise_level(y) == pytest.approx(sigma, rel=6 * 0.057)


def test_smooth_track_removes_noise_keeps_jumps_and_drops_outliers():
    """A slow path with tracker noise, one outlier and a jump in one coordinate (the head
    springing out): the smoothed path is near the truth on both sides of the jump and its
    length is the true length, not the noise's."""
    from pbd.plan.smoothing import smooth_track

    rng = np.random.default_rng(3)
    n = 300
    s = np.linspace(0.0, 1.0, n)
    true = np.column_stack([0.5 + 0.01 * s, 0.2 + 0.005 * np.sin(3 * s), 0.1 * s, np.where(s < 0.5, 0.025, 0.015)])
    meas = true + rng.normal(0.0, 5e-4, true.shape)
    meas[100] += np.array([0.03, -0.02, 0.0, 0.0])  # a tracker glitch
    sm = smooth_track(meas, keep_ends=False)
    err = np.abs(sm - true)
    assert err.max() < 1e-3 and np.median(err) < 2.5e-4
    jump = int(np.argmax(np.abs(np.diff(sm[:, 3]))))
    assert abs(jump - 149) <= 1 and sm[jump + 1, 3] < 0.0155 and sm[jump, 3] > 0.0245  # no ringing across it

    def length(x):
        return np.linalg.norm(np.diff(x, axis=0), axis=1).sum()

    assert length(sm[:, :2]) < 1.25 * length(true[:, :2]) < 0.5 * length(meas[:, :2])
    np.testing.assert_array_equal(smooth_track(meas)[[0, -1]], meas[[0, -1]])


def _labels_of(pl, demo: str) -> list[str]:
    """Per-sample labels of one demonstration, from a planner's segments."""
    out = [""] * len(pl.demos[demo].q)
    for seg in pl.segments:
        if seg.demo == demo:
            out[seg.start:seg.stop] = [seg.state] * len(seg)
    return out


@pytest.fixture(scope="module")
def default_planner(task):
    from pbd.learn.model import read_model, write_model
    from pbd.plan.planner import Planner

    demos = [read_demo(f, task) for f in sorted(default_demos_dir().glob("*.csv"))]
    res = quiet_learn(task, demos)
    with tempfile.TemporaryDirectory() as tmp:  # the model as pbd denoise reads it
        model = read_model(write_model(res, Path(tmp) / "m.json"), task)
    return Planner(task, model, demos, res.labels)


def test_push_out_of_a_touched_surface(task, default_planner):
    """Points pushed 1 mm into the rebate floor where the demonstrations touched it come back
    onto it; the same offset beyond the touched stretch of the floor, or at another
    orientation where the fit does not place the floor within 1 mm (three sigma, from the
    model's covariance; without one, a radian from where it was touched), is left alone."""
    from pbd.learn.evaluation import truth_task

    pl = default_planner
    floor, (lo, hi), _ = next(t for t in pl.touched_surfaces if t[0].contacts[0].label == "body.v1/bottom.e4")
    seg = max((s for s in pl.segments if floor.contacts[0] in parse_formation(s.state, task)),
              key=lambda s: s.stop - s.start)
    pts = pl.smoothed(seg)[5:-5]
    x, ok = CSurface(task, floor.contacts, floor.params).project(pts)
    inside = x[ok] - np.array([0.0, 1e-3, 0.0, 0.0])  # body vertex 1 a millimetre into the floor
    assert (floor.phi(inside)[:, 0] < -5e-4).all()
    out = pl.push_out("free", inside)  # in free space the floor is an obstacle
    u = floor.along(inside)[:, 0]
    within = (u >= lo) & (u <= hi)
    assert within.sum() >= 20 and (floor.phi(out[within])[:, 0] > -2e-4).all()
    np.testing.assert_array_equal(out[~within], inside[~within])  # beyond where it was touched
    truth = truth_task(task, pl.demos[seg.demo])
    from pbd.task.clearance import clearance

    assert clearance(truth, out[within]).max_depth.max() < 2e-4 < clearance(truth, inside[within]).max_depth.min()
    far = inside.copy()
    far[:, 2] += 1.0  # the same gap at a turn of a radian
    # the model's covariance says where the floor is known: a point moves only where three
    # sigma of its position are within 1 mm, and then onto it
    sd = pl.model.surfaces[floor.contacts[0].label].position_sd(far, task)
    moved = np.any(pl.push_out("free", far) != far, axis=1)
    assert not moved[3 * sd > 1e-3].any()
    assert (floor.phi(pl.push_out("free", far)[moved])[:, 0] > -2e-4).all()
    # without one (an old model file): only near where it was touched, not a radian away
    import copy

    from pbd.plan.planner import Planner

    old = copy.deepcopy(pl.model)
    for s in old.surfaces.values():
        s.cov = None
    demos = list(pl.demos.values())
    old_pl = Planner(task, old, demos, {d.name: _labels_of(pl, d.name) for d in demos})
    np.testing.assert_array_equal(old_pl.push_out("free", far), far)


def test_inconsistent_state_is_not_planned_on_its_surfaces(task, default_planner):
    """A state whose fitted surfaces meet far from where it was demonstrated is said so and
    follows its demonstrated path; a well-shown state is not. (The embedded default's one
    such state is a mislabelled visit, which is refused first; with refusals off it is
    planned and must be caught here.)"""
    from pbd.plan.planner import Planner, PlannerSettings

    pl = Planner(task, default_planner.model, list(default_planner.demos.values()),
                 {d: _labels_of(default_planner, d) for d in default_planner.demos},
                 PlannerSettings(label_contradiction=np.inf))
    assert not pl.refused
    ok, why = pl.consistent_state("body.v0/bottom.e4")
    assert ok and why == ""
    bad = [s for s in pl.graph.nodes if s != "free" and pl.usable_state(s)[0] and not pl.consistent_state(s)[0]]
    assert bad
    for s in bad:
        assert "from where it was demonstrated" in pl.consistent_state(s)[1]
        seg = pl.graph.nodes[s]["segments"][0]
        first, last = pl.ends(seg)
        path, method, reason = pl.plan_on(s, first, last, pl.smoothed(seg))
        assert method == "demonstrated" and "from where it was demonstrated" in reason
        assert pl.roadmap(s) is None


def test_roadmap_of_interior_chains_alone_crosses_between_demonstrations(task):
    """No boundary demonstrated: the roadmap is the demonstrations' chains joined where they
    meet, and a detour of one is cut short through another that went straight."""
    from pbd.plan.roadmap import build_roadmap

    surf, q = _detour_demo(task)
    straight = np.linspace(q[0], q[-1], 60)
    straight, ok = surf.project(straight)
    assert ok.all()
    rm = build_roadmap(task, surf, [q, straight], [], {}, rng=np.random.default_rng(0))
    assert rm.info["n_free"] == 0 and rm.info["n_chains"] == 2
    path = rm.shortest(q[0], q[-1])
    assert path is not None and task.path_length(path) < 0.6 * task.path_length(q)
    assert np.abs(surf.phi(path)).max() < 1e-9


def test_a_segment_whose_label_the_data_contradict_is_refused(task, default_planner):
    """A visit of the seat floor relabelled as the other base vertex on it (about 20 mm away
    at the entry tilt) is refused, named and left out of the task graph and of the plan; the
    segments the embedded default's refinement gets right are all kept, and any it refuses is
    wrong by ground truth (evaluation only)."""
    from pbd.plan.planner import Planner, denoise
    from pbd.plan.report import markdown

    pl = default_planner
    for seg in pl.refused:  # the embedded default: a refused label is a wrong one
        truth = np.asarray(pl.demos[seg.demo].true_state[seg.start:seg.stop])
        assert np.mean(truth != seg.state) > 0.5, seg
    demos = list(pl.demos.values())
    labels = {d.name: _labels_of(pl, d.name) for d in demos}
    inner = [s for d in demos for s in pl.segments[1:-1] if s.demo == d.name]
    victim = max((s for s in inner if s.state == "body.v0/bottom.e4" and s not in pl.refused), key=len)
    labels[victim.demo][victim.start:victim.stop] = ["body.v1/bottom.e4"] * len(victim)
    bad = Planner(task, pl.model, demos, labels)
    (wrong,) = [s for s in bad.refused if s.start == victim.start and s.demo == victim.demo]
    assert "body.v1/bottom.e4" in bad.refused[wrong] and "contradicts" in bad.refused[wrong]
    assert set(bad.refused) - {wrong} == set(pl.refused)  # nothing else changes its verdict
    assert wrong not in bad.graph.nodes["body.v1/bottom.e4"]["segments"]
    mine = [s for s in bad.segments if s.demo == victim.demo]
    i = mine.index(wrong)
    assert 0 < i < len(mine) - 1  # it has neighbours, and no transition leaves or enters it
    examples = [e for _, _, data in bad.graph.edges(data=True) for e in data["examples"] if e[0] == victim.demo]
    assert not any(e[1] in (i - 1, i) or e[2] in (i, i + 1) for e in examples)
    plan = denoise(task, pl.model, demos, labels)
    assert not any(s.demo == victim.demo and s.start == victim.start for s in plan.segments)
    (r,) = [r for r in plan.refused if r.start == victim.start and r.demo == victim.demo]
    assert r.state == "body.v1/bottom.e4" and r.index == [s for s in bad.segments if s.demo == victim.demo].index(wrong)
    report = markdown(task, plan, demos)
    assert "## Refused segments" in report and f"{victim.demo} #{r.index}" in report


def test_a_label_a_surface_not_usable_for_planning_refutes_is_refused_by_that_surfaces_own_uncertainty(
        task, default_planner):
    """With no surface usable for planning (min_points above every surface's count), the
    same relabelled visit (about 20 mm from the other base vertex's floor) is still refused:
    its fitted surface is known to a fraction of a millimetre there (three sigma of its position,
    from its covariance), far less than the 20 mm. The default's own segments keep their
    verdicts, and a contact without a covariance is not judged (before, an unusable surface
    judged nothing)."""
    from dataclasses import replace

    from pbd.plan.planner import Planner, PlannerSettings

    pl = default_planner
    demos = list(pl.demos.values())
    labels = {d.name: _labels_of(pl, d.name) for d in demos}
    inner = [s for d in demos for s in pl.segments[1:-1] if s.demo == d.name]
    victim = max((s for s in inner if s.state == "body.v0/bottom.e4" and s not in pl.refused), key=len)
    labels[victim.demo][victim.start:victim.stop] = ["body.v1/bottom.e4"] * len(victim)
    none_usable = PlannerSettings(min_points=10 ** 9)
    bad = Planner(task, pl.model, demos, labels, none_usable)
    (wrong,) = [s for s in bad.refused if s.start == victim.start and s.demo == victim.demo]
    why = bad.refused[wrong]
    assert "contact body.v1/bottom.e4" in why and "whose position is known to" in why and "contradicts" in why
    known = float(why.split("known to ")[1].split(" mm")[0])
    away = float(why.split("is ")[1].split(" mm")[0])
    assert 0 < known < 1.5 and away > 10  # millimetres
    assert set(bad.refused) - {wrong} == set(pl.refused)
    without_cov = replace(pl.model, surfaces={k: replace(v, cov=None) for k, v in pl.model.surfaces.items()})
    assert not Planner(task, without_cov, demos, labels, none_usable).refused


def test_a_demonstration_followed_on_a_state_with_one_unusable_contact_is_put_onto_its_usable_ones(
        task, default_planner):
    """The base on the seat floor and a rebate corner on the body (demo6 #2 and #4), with the
    corner's surface made unusable (no points): the state is not trusted, so its segments follow
    the demonstration, and every vertex of each, via points included, now lies on the floor's
    planning surface (to round-off) instead of where the smoothed recording put it (0.08-0.1 mm
    off, median, on this tracker; a drifting one's millimetres)."""
    from dataclasses import replace

    from pbd.plan.planner import Planner

    pl = default_planner
    state = "body.v0/bottom.e4+bottom.v6/body.e3"
    weak = replace(pl.model, surfaces={k: replace(v, n_points=0) if k == "bottom.v6/body.e3" else v
                                       for k, v in pl.model.surfaces.items()})
    demos = list(pl.demos.values())
    part = Planner(task, weak, demos, {d.name: _labels_of(pl, d.name) for d in demos})
    assert pl.trusted(state) and not part.trusted(state)
    floor = part.usable_part(state)
    assert [c.label for c in floor.contacts] == ["body.v0/bottom.e4"] and part.own_surface(state) is floor
    done = 0
    for demo, segs in part.by_demo.items():
        for i, seg in enumerate(segs):
            if seg.state != state:
                continue
            got = part.denoise_segment(demo, i)
            assert got.method == "demonstrated"
            assert np.abs(floor.phi(got.derived)).max() < 1e-12
            assert np.median(np.abs(floor.phi(part.smoothed(seg)))) > 5e-5
            done += 1
    assert done == 2


def test_a_label_given_early_loses_the_samples_that_lie_further_from_its_contact_than_the_data_allow(
        task, default_planner):
    """demo1's first visit of the cap face (head.v2/top.e0, with the base on the seat floor)
    labelled 40 samples early, while the head is still approaching: the segment's span starts
    at the first sample within 3 mm (label_contradiction) of the contact's fitted surface, so
    the samples before it, some more than 3 mm away, are neither planned on nor judged; its end
    stays where it was (before, the whole early stretch was the state's)."""
    from pbd.plan.csurface import CSurface
    from pbd.plan.planner import Planner
    from pbd.task.contacts import parse_contact

    pl = default_planner
    state = "body.v0/bottom.e4+head.v2/top.e0"
    seg = next(s for s in pl.by_demo["demo1"] if s.state == state)
    demos = list(pl.demos.values())
    labels = {d.name: _labels_of(pl, d.name) for d in demos}
    early = seg.start - 40
    labels["demo1"][early:seg.start] = [state] * 40
    moved = Planner(task, pl.model, demos, labels)
    got = next(s for s in moved.by_demo["demo1"] if s.state == state)
    assert (got.start, got.stop) == (early, seg.stop) and got not in moved.refused
    a, b = moved.span(got)
    assert early < a <= seg.start + 2 and b == pl.span(seg)[1]
    contact = parse_contact("head.v2/top.e0", task)
    face = CSurface(task, (contact,), (pl.model.surfaces[contact.label].params,))
    track = moved._track("demo1")
    assert np.abs(face.phi(track[a:b])[:, 0]).max() <= 3e-3
    assert np.abs(face.phi(track[a - 1:a])[0, 0]) > 3e-3


def test_without_ground_truth_the_report_judges_paths_against_the_fitted_holder_not_the_cad(task, default_planner):
    """A customer's recordings carry no ground truth, and their CAD may be mounted millimetres
    off: the report then judges every path against the holder fit the planner verified it
    against, names that geometry, and gives the command's planner check to the bit; the CAD
    as given (here moved 2 mm along y) changes none of it, only the nominal figure beside it
    in ``pbd denoise``'s summary."""
    from dataclasses import replace

    from pbd.plan.planner import denoise
    from pbd.plan.report import labelled_figures, markdown, rows, summary_lines
    from pbd.plan.verify import check_path
    from pbd.verify.holder import placed

    pl = default_planner
    labels = {name: _labels_of(pl, name) for name in pl.demos}
    blind = [replace(d, true_q=None, true_state=None, true_noise=None, truth_geometry=None)
             for d in pl.demos.values()]
    plan = denoise(task, pl.model, blind, labels)
    assert plan.geometry is not None
    fitted = pl.model.geometry(task)
    assert all(np.array_equal(a.polygon.vertices, b.polygon.vertices)
               for a, b in zip(plan.geometry.supports, fitted.supports))
    known = labelled_figures(task, blind, labels, fitted)
    table, judge = rows(task, plan, blind, known)
    assert judge == "fitted holder" and table == rows(task, plan, blind)[0]
    verified = plan.info["verified"].depth
    assert verified == check_path(plan.command, task, plan.geometry).depth <= 5e-4  # [m]
    report = markdown(task, plan, blind, known)
    assert f"fitted holder geometry): deepest penetration {verified * 1e3:.2f} mm (within" in report
    moved = placed(task, (2e-3, 0.0, 0.0))
    assert markdown(moved, plan, blind, known) == report
    nominal = [check_path(plan.command, t, t).depth for t in (task, moved)]
    assert nominal[1] > nominal[0] + 5e-4  # the CAD 2 mm off: the command goes that much further into it
    for t, depth in zip((task, moved), nominal):
        line = summary_lines(t, plan)[-1]
        assert line.endswith(f"of the fitted holder {verified * 1e3:.2f} mm, of the nominal geometry "
                             f"{depth * 1e3:.2f} mm (the CAD as given)")


def test_roadmap_of_one_chain_cuts_its_own_back_and_forth(task):
    """One demonstration, no boundary: where it comes back through itself the chain is joined
    to itself, so the detour out and back is cut (never below the chord, on the surface)."""
    from pbd.plan.roadmap import build_roadmap

    surf, q = _detour_demo(task)
    rm = build_roadmap(task, surf, [q], [], {}, rng=np.random.default_rng(0))
    assert rm.info["n_free"] == 0 and rm.info["n_chains"] == 1 and rm.info["n_joins"] > 0
    path = rm.shortest(q[0], q[-1])
    chord = float(task.distance(q[:1], q[-1:])[0])
    assert path is not None and chord - 1e-12 <= task.path_length(path) < 1.3 * chord < 0.5 * task.path_length(q)
    assert np.abs(surf.phi(path)).max() < 1e-9
    straight = rm.shortest(q[0], q[39])  # out to the far end: nothing to cut
    assert task.path_length(straight) > 0.95 * task.path_length(q[:40])
    # a chain that never comes back (slow, then fast, with the tracker's jitter) is not joined to itself
    rng = np.random.default_rng(0)
    ys = np.r_[np.linspace(q[0, 0], q[0, 0] + 0.002, 60), np.linspace(q[0, 0] + 0.002, q[0, 0] + 0.006, 20)]
    one_way = np.column_stack([ys + rng.normal(scale=2e-5, size=len(ys)), np.full_like(ys, 0.25),
                               np.full_like(ys, 0.3), np.zeros_like(ys)])
    one_way, ok = surf.project(one_way)
    assert ok.all()
    assert build_roadmap(task, surf, [one_way], [], {}, rng=np.random.default_rng(0)).info["n_joins"] == 0


def test_true_shortest_oracle(task, default_planner):
    """The evaluation oracle: along the seat floor, clear of the walls, the shortest path is
    the straight slide (the chord); on a demonstrated segment whose straight line goes into a
    support it finds a longer path, no longer than the teacher's own (noise-free) one."""
    from pbd.learn.evaluation import truth_task
    from pbd.plan.baselines import straight_line
    from pbd.plan.oracle import true_shortest
    from pbd.sim.features import task_features
    from pbd.task.clearance import clearance

    y0 = task_features(task).q_assembled[0]
    (contact,) = tuple(parse_formation("body.v0/bottom.e4", task))
    floor = CSurface(task, (contact,), (contact.truth_params(task),))
    # upright, the head compressed 10 mm: the body slides freely over most of the seat
    ends, ok = floor.project(np.array([[y0 - 0.002, 0.22, 0.0, 0.01], [y0 + 0.003, 0.22, 0.0, 0.01]]))
    assert ok.all() and clearance(task, np.linspace(ends[0], ends[1], 30)).max_depth.max() == 0.0
    chord = float(task.distance(ends[:1], ends[1:])[0])
    along = true_shortest(task, "body.v0/bottom.e4", ends[0], ends[1], np.linspace(ends[0], ends[1], 20),
                          np.random.default_rng(0))
    assert chord <= along < 1.05 * chord
    pl = default_planner
    checked = 0
    for seg in pl.planned:
        d = pl.demos[seg.demo]
        taught = d.true_q[seg.start:seg.stop]
        if seg.state == "free" or len(seg) < 30 or np.any(np.asarray(d.true_state[seg.start:seg.stop]) != seg.state):
            continue
        truth = truth_task(task, d)
        if clearance(truth, straight_line(taught[0], taught[-1], task)).max_depth.max() < 1e-3:
            continue
        length = true_shortest(truth, seg.state, taught[0], taught[-1], taught, np.random.default_rng(0))
        chord = float(task.distance(taught[:1], taught[-1:])[0])
        assert 1.001 * chord < length <= 1.02 * task.path_length(taught), seg
        # lazily checked edges find the path checking every edge first finds
        kw = dict(samples=400)
        assert true_shortest(truth, seg.state, taught[0], taught[-1], taught, np.random.default_rng(1), **kw) == \
            true_shortest(truth, seg.state, taught[0], taught[-1], taught, np.random.default_rng(1), lazy=False, **kw)
        checked += 1
        if checked == 3:
            break
    assert checked


@settings(max_examples=30, deadline=None)
@given(seed=st.integers(0, 10_000))
def test_max_penetration_is_the_clearance_depth(task, default_planner, seed):
    """The bounding-box short cut gives the exact clearance's deepest penetration, on random
    configurations about the holder (most inside a support) and on demonstrated ones (free,
    many touching)."""
    from pbd.sim.features import task_features
    from pbd.task.clearance import clearance, max_penetration

    rng = np.random.default_rng(seed)
    qa = task_features(task).q_assembled
    q = qa + rng.normal(size=(200, 4)) * [0.02, 0.02, 0.4, 0.005]
    shown = np.vstack([d.true_q for d in default_planner.demos.values()])
    q = np.vstack([q, shown[rng.integers(0, len(shown), 200)]])
    q[:, 3] = np.clip(q[:, 3], 0, task.head.delta_max)
    depth = max_penetration(task, q)
    np.testing.assert_array_equal(depth, clearance(task, q).max_depth)
    assert (depth > 0).any() and (depth == 0).any()


def test_path_lengths_that_agree_to_round_off_are_a_tie_and_no_edge_vanishes():
    """The roadmap compares path lengths at LENGTH_RESOLUTION: two ways along a seated surface
    whose lengths differ by round-off (1e-15 m) weigh the same, so another BLAS kernel cannot
    pick another way; a length below the resolution stays an edge (a zero is none to dijkstra)."""
    from pbd.plan.roadmap import LENGTH_RESOLUTION, _quantised

    a = np.array([0.0123456789012, 1e-13, 0.004])
    b = a + np.array([1e-15, -1e-15, 3e-16])
    np.testing.assert_array_equal(_quantised(a), _quantised(b))
    assert np.all(_quantised(a) >= LENGTH_RESOLUTION)
    assert np.all(np.abs(_quantised(a) - a) <= LENGTH_RESOLUTION)


# --- every edge verified, and the goal the demonstrations end in ---------------------------------


@pytest.fixture(scope="module")
def default_plan(task, default_planner):
    """The embedded default denoised with the module's model (its planner's labels)."""
    from pbd.plan.planner import denoise

    demos = list(default_planner.demos.values())
    labels = {d.name: _labels_of(default_planner, d.name) for d in demos}
    return denoise(task, default_planner.model, demos, labels)


def test_a_sequence_is_as_long_as_the_polyline_the_robot_follows_with_the_edges_where_its_parts_meet(
        task, default_plan):
    """The length sequences are compared by is that of the command from its first contact part
    on, as one polyline: the edges where one state's part ends and the next begins count (on
    the default, the head springing out into the top rebate, about 9 mm of compression)."""
    from pbd.plan.planner import first_contact

    first = first_contact(default_plan.sequence)
    parts = default_plan.info["parts"][first:]
    chosen = next(n for q, n, _ in default_plan.info["sequences_compared"] if list(q) == default_plan.sequence)
    assert chosen == pytest.approx(task.path_length(np.vstack(parts)), rel=1e-12)
    assert chosen > sum(task.path_length(p) for p in parts) + 5e-3


def test_the_derived_path_of_demo4_segment_2_lies_on_its_surface_and_out_of_the_supports_along_every_edge(
        task, default_planner, default_plan):
    """demo4 #2 (body vertex 0 on the bottom face, head vertex 2 on the top face) turns the
    spindle through 0.65 rad on a curved C-surface: its derived path keeps to the fitted surface
    within 0.1 mm and out of the true supports within 0.5 mm at every point of every edge (a
    straight chord there went 9.4 mm into the top support)."""
    from pbd.learn.evaluation import truth_task
    from pbd.plan.planner import _surface
    from pbd.plan.verify import check_path, true_surface

    (seg,) = [s for s in default_plan.segments if s.demo == "demo4" and s.index == 2]
    assert seg.state == "body.v0/bottom.e6+head.v2/top.e0"
    assert np.ptp(seg.derived[:, 2]) > 0.5  # it does turn
    truth = truth_task(task, default_planner.demos["demo4"])
    fitted = check_path(seg.derived, task, truth, _surface(task, default_planner.model, seg.state))
    assert fitted.off < 1e-4 and fitted.depth < 5e-4
    assert check_path(seg.derived, task, truth, true_surface(truth, seg.state)).off < 1.5e-3


def test_every_derived_path_and_the_command_stay_out_of_the_supports_along_their_whole_length(
        task, default_planner, default_plan):
    from pbd.learn.evaluation import truth_task
    from pbd.plan.verify import check_path

    truth = truth_task(task, default_planner.demos["demo1"])
    for s in default_plan.segments:
        assert check_path(s.derived, task, truth).depth <= 5e-4, (s.demo, s.index, s.reason)
        assert s.check is not None and s.check.spacing <= 5e-4
    assert check_path(default_plan.command, task, truth).depth <= 5e-4


def test_the_plan_file_holds_exactly_the_command_and_paths_that_were_verified(tmp_path, task, default_planner,
                                                                               default_plan):
    """Through write_plan and read_plan (what pbd retarget reads) the command is bit for bit
    the polyline the planner verified, and checking it again gives the same depth."""
    import json

    from pbd.plan.planner import read_plan, write_plan
    from pbd.plan.verify import check_path

    path = write_plan(default_plan, tmp_path / "plan.json")
    back = read_plan(path)
    np.testing.assert_array_equal(back["command"], default_plan.command)
    verified = default_plan.info["verified"]
    again = check_path(back["command"], task, default_planner.geometry)
    assert again.depth == verified.depth <= 5e-4
    assert back["command_verified"]["max_penetration"] == verified.depth
    assert back["goal"] == default_plan.sequence[-1] == formation_label(assembled_formation(task))
    raw = json.loads(path.read_text())
    for s, written in zip(default_plan.segments, raw["segments"]):
        np.testing.assert_array_equal(np.array(written["derived"]), s.derived)
        assert written["verified"]["max_penetration"] == check_path(s.derived, task, default_planner.geometry).depth


def _truncated(d, stop: int):
    """A demonstration cut after its first ``stop`` samples."""
    from dataclasses import replace

    def cut(x):
        return None if x is None else x[:stop]

    return replace(d, t=d.t[:stop], q=d.q[:stop], wrench={k: v[:stop] for k, v in d.wrench.items()},
                   label=cut(d.label), true_q=cut(d.true_q), true_state=cut(d.true_state),
                   true_noise=cut(d.true_noise), extra_columns={k: v[:stop] for k, v in d.extra_columns.items()})


def test_demonstrations_that_all_end_before_the_assembled_formation_plan_to_where_they_end(task, default_planner):
    """Cut each demonstration where it enters the task file's four-contact formation: the
    goal is the formation they now end in, not the task file's, and the plan says why; with
    demonstrations ending in different formations, the cheapest to reach of them."""
    from pbd.plan.planner import denoise

    assembled = formation_label(assembled_formation(task))
    demos, labels = [], {}
    for d in default_planner.demos.values():
        lab = _labels_of(default_planner, d.name)
        stop = lab.index(assembled)
        demos.append(_truncated(d, stop))
        labels[d.name] = lab[:stop]
    finals = {d.name: labels[d.name][-1] for d in demos}
    seated = "body.v0/bottom.e4+head.v2/top.e2"
    four = [d for d in demos if finals[d.name] == seated]
    assert len(four) >= 3
    plan = denoise(task, default_planner.model, four, {d.name: labels[d.name] for d in four})
    assert plan.sequence[0] == "free" and plan.sequence[-1] == plan.goal == seated
    assert "task file's assembled formation is not where any demonstration ends" in plan.goal_source
    assert plan.goal in plan.info["goal"]
    end = np.array([d.q[-1] for d in four])
    assert task.distance(end, plan.command[-1]).min() < 0.01  # where one of them ended, within 1 cm
    mixed = denoise(task, default_planner.model, demos, labels)
    assert mixed.sequence[-1] in set(finals.values()) and "cheapest" in mixed.goal_source


def _neighbour_contacts(segments, task) -> dict:
    """Each segment's neighbouring states' contacts, by (demo, index)."""
    out, by_demo = {}, {}
    for s in segments:
        by_demo.setdefault(s.demo, {})[s.index] = s.state
    for s in segments:
        around = [by_demo[s.demo].get(s.index + k) for k in (-1, 1)]
        out[(s.demo, s.index)] = frozenset().union(*(parse_formation(a, task) for a in around if a and a != "free"))
    return out


def test_a_boundary_surface_known_only_to_millimetres_is_kept_clear_of_or_the_demonstration_followed(
        task, default_planner):
    """The floor under body vertex 1 known only to 2 mm (one sigma of its offset): no roadmap
    path comes within three sigma (6 mm, less 0.1 mm) of it where it was touched, unless a
    neighbouring state makes that contact; a segment that cannot keep clear follows its
    demonstration and says so. With the fitted covariance alone some roadmap path does come
    that close (the rule is what keeps them clear)."""
    import copy

    from pbd.plan.planner import Planner
    from pbd.plan.verify import densify

    label = "body.v1/bottom.e4"
    vague = copy.deepcopy(default_planner.model)
    vague.surfaces[label].cov = np.diag([0.0, 0.0, 0.0, 2e-3 ** 2])
    demos = list(default_planner.demos.values())
    labels = {d.name: _labels_of(default_planner, d.name) for d in demos}
    floor = next(t for t in default_planner.touched_surfaces if t[0].contacts[0].label == label)
    one, (lo, hi) = floor[0], floor[1]

    def too_close(segments) -> list:
        exempt = _neighbour_contacts(segments, task)
        out = []
        for s in segments:
            own = parse_formation(s.state, task) if s.state != "free" else frozenset()
            if s.method != "roadmap" or one.contacts[0] in exempt[(s.demo, s.index)] | own:
                continue
            x = densify(s.derived, task)
            phi, u = one.phi(x)[:, 0], one.along(x)[:, 0]
            near = (u >= lo) & (u <= hi) & (phi > -3e-3)
            if near.any() and phi[near].min() < 6e-3 - 1e-4:
                out.append((s.demo, s.index, s.state, float(phi[near].min()), s.reason))
        return out

    planned = Planner(task, vague, demos, labels).denoise_all()
    assert too_close(planned) == []
    assert too_close(default_planner.denoise_all()) != []
    assert any(s.method == "demonstrated" and label in s.reason and "3 sigma" in s.reason for s in planned)


def test_the_plan_says_how_well_each_surface_it_moves_on_is_known_where_it_uses_it(task, default_plan):
    """Every contact of every state of the sequence has its 3-sigma position uncertainty over the
    command's stretch in it, from the model's covariance: positive, finite, and within the 2 mm
    that makes a surface usable, since the command planned on it; the plan file carries it."""
    from pbd.plan.planner import plan_dict
    from pbd.task.contacts import FREE, parse_formation

    unc = default_plan.info["uncertainty"]
    wanted = {c.label for st in default_plan.sequence if st != FREE for c in parse_formation(st, task)}
    assert set(unc) == wanted
    assert all(0 < v <= 2e-3 for v in unc.values())
    assert plan_dict(default_plan)["command_uncertainty"] == pytest.approx(unc, rel=0, abs=0)


@settings(max_examples=60, deadline=None)
@given(st.lists(st.tuples(st.sampled_from("abcdefg"), st.integers(1, 500)), min_size=0, max_size=30))
def test_the_states_are_taken_heaviest_first_each_once(jobs):
    """Every state of the jobs once, in order of its jobs' total weight (samples), heaviest
    first, ties by name."""
    from pbd.plan.planner import heaviest_first

    jobs = [("demo", i, Segment("demo", st_, 0, w)) for i, (st_, w) in enumerate(jobs)]
    order = heaviest_first(jobs, lambda job: len(job[2]))
    load = {}
    for j in jobs:
        load[j[2].state] = load.get(j[2].state, 0) + len(j[2])
    assert sorted(order) == sorted(load)
    assert all((-load[a], a) < (-load[b], b) for a, b in zip(order, order[1:]))


def _take_all(claims, n: int) -> list[int]:
    import time

    got = []
    while (k := claims.take()) < n:
        got.append(k)
        time.sleep(2e-4)  # [s] a little work per item, so that the two processes interleave
    return got


@pytest.mark.parametrize("shared", [True, False])
def test_claims_hand_every_index_to_exactly_one_of_a_process_and_its_forked_child(shared):
    """The states a planner and its forked child denoise are claimed from one counter in
    shared memory: 300 indices taken by both at once are each taken once, none lost (a counter
    of this process alone: all of them here, in order)."""
    from pbd.background import Background, Claims

    claims = Claims(shared=shared)
    with Background(_take_all, claims, 300, parallel=shared) as child:
        here = _take_all(claims, 300)
        there = child.result()
    assert sorted(here + there) == list(range(300))
    assert here == sorted(here) and there == sorted(there)
    if not shared:
        assert here == list(range(300)) and there == []


def test_segments_planned_on_two_processes_are_those_planned_on_one_bit_for_bit(task, default_planner, default_plan):
    """The default's segments denoised here alone are the plan's (planned with a forked child
    taking half the states): the same paths, methods, reasons and checks."""
    from pbd.plan.planner import Planner

    pl = default_planner
    alone = Planner(task, pl.model, list(pl.demos.values()), {d: _labels_of(pl, d) for d in pl.demos})
    serial = alone.denoise_all(parallel=False)
    assert len(serial) == len(default_plan.segments) > 40
    for s, p in zip(serial, default_plan.segments):
        assert (s.demo, s.index, s.state, s.method, s.reason, s.check) == (p.demo, p.index, p.state, p.method,
                                                                           p.reason, p.check)
        assert s.derived.tobytes() == p.derived.tobytes() and s.derived.shape == p.derived.shape


def test_a_segment_labelled_past_the_head_springing_is_cut_at_the_spring(task, default_planner):
    """On the default, refined labels run a few samples past the step where the head springs
    out (demo1, demo2, demo5: 3 samples). The planner takes such a segment up to the spring
    only: the samples across it are off the labelled contact's true surface by the spring's
    9 mm, and the derived path keeps to that surface (within 1.5 mm) to its end."""
    from pbd.learn.evaluation import truth_task
    from pbd.plan.smoothing import jumps
    from pbd.plan.verify import ON_SURFACE, true_surface

    pl = default_planner
    cut = []
    for demo, segs in pl.by_demo.items():
        spring = np.flatnonzero(jumps(pl.demos[demo].q)[:, 3]) + 1
        for i, seg in enumerate(segs):
            inside = spring[(spring > seg.start) & (spring < seg.stop)]
            if seg.state != "free" and seg not in pl.refused and len(inside) == 1 and seg.stop - inside[0] <= 5:
                cut.append((demo, i, seg, int(inside[0])))
    assert len(cut) >= 2
    for demo, i, seg, at in cut:
        assert pl.span(seg) == (seg.start, at)
        truth = truth_task(task, pl.demos[demo])
        surf = true_surface(truth, seg.state)
        assert np.abs(surf.phi(pl.demos[demo].true_q[at:seg.stop])).max() > 5e-3
        assert np.abs(surf.phi(pl.denoise_segment(demo, i).derived)).max() <= ON_SURFACE


def test_the_commands_compared_are_the_same_chained_two_at_a_time_as_one_after_another(task, default_planner,
                                                                                       default_plan):
    """The first candidate sequence after the best is chained in a forked child beside the
    best: every sequence the default compares gives the same command that way as chained
    here one after another (parts, length and check, bit for bit), and the lengths the plan
    compared."""
    from pbd.plan.planner import chained_options

    compared = default_plan.info["sequences_compared"]
    seqs = [list(c[0]) for c in compared]
    assert len(seqs) >= 2

    def nothing(state):  # no least cost: every candidate is chained
        return 0.0

    beside = chained_options(default_planner, seqs[0], seqs, nothing)
    serial = chained_options(default_planner, seqs[0], seqs, nothing, parallel=False)
    assert [c.sequence for c in beside] == [c.sequence for c in serial] == seqs
    for a, b in zip(beside, serial):
        assert len(a.parts) == len(b.parts) and all(p.tobytes() == q.tobytes() for p, q in zip(a.parts, b.parts))
        assert a.contact_length == b.contact_length and a.verified == b.verified
    assert [c.contact_length for c in beside] == [c[1] for c in compared]
    assert all(0.05 < c.contact_length < 0.5 for c in beside)  # [m]: a spindle's way into its holder


def test_a_command_part_handing_over_to_a_state_without_its_contacts_keeps_to_its_surface_to_its_end(
        task, default_planner):
    """Where the next state does not hold every contact of this one (the head springing from
    one rebate edge to the next: 9-10 mm of compression), the via point into it is on the
    next state's surface only. A command part that follows its demonstration into the next
    segment of the same demonstration ends where the demonstration does, so every point of it, edges included, stays within 1.5 mm of its
    state's true C-surface; the spring is the edge between the parts."""
    from pbd.learn.evaluation import truth_task
    from pbd.plan.planner import command_part, hand_over_edges
    from pbd.plan.verify import ON_SURFACE, check_path, true_surface

    pl = default_planner
    followed = 0
    for demo, segs in pl.by_demo.items():
        truth = truth_task(task, pl.demos[demo])
        for a, b in zip(segs, segs[1:]):
            if "free" in (a.state, b.state) or a in pl.refused or b in pl.refused or pl.hands_over_on(a.state, b.state):
                continue
            start = pl.via_point(pl.ends(a)[0], a.state, None)
            goal = pl.via_point(pl.ends(b)[0], b.state, a.state)
            (own_end,) = hand_over_edges(pl, [a.state, b.state], [a, b])
            path, method, _ = command_part(pl, a.state, start, goal, a, (None, b.state), own_end)
            sprung = np.abs(true_surface(truth, a.state).phi(goal[None])).max() > 5e-3  # the spring's compression
            followed += bool(sprung and method == "demonstrated")
            assert check_path(path, task, None, true_surface(truth, a.state)).off <= ON_SURFACE, (demo, a.state)
    assert followed >= 2


@pytest.mark.parametrize("turn", [0.03, 0.045, 0.06])
def test_the_head_springing_from_a_turned_pose_goes_round_the_top_supports_corner(task, default_planner, turn):
    """demo1's head springs from top vertex 1 on its edge 2 into the top rebate (about 9 mm
    of compression). From a pose turned ``turn`` rad further on the compressed surface, the
    straight edge to where it lands cuts the top support by 1.4-3.1 mm; the command goes
    through the corner with the compression held (the pose first), within 0.5 mm of the
    model's and the true supports. From where it did spring the edge is free and kept."""
    from pbd.learn.evaluation import truth_task
    from pbd.plan.planner import _surface, spring_step
    from pbd.plan.verify import PENETRATION, check_path

    pl = default_planner
    segs = pl.by_demo["demo1"]
    (k,) = [k for k, (a, b) in enumerate(zip(segs, segs[1:]))
            if (a.state, b.state) == ("body.v0/bottom.e4+top.v1/head.e2", "body.v0/bottom.e4+head.v2/top.e2")]
    (landed,), _ = _surface(task, pl.model, segs[k + 1].state).project(pl.demos["demo1"].q[segs[k + 1].start][None])
    compressed = _surface(task, pl.model, segs[k].state)
    (sprung,), _ = compressed.project(landed[None])
    assert len(spring_step(pl, sprung, landed)) == 0
    (turned,), ok = compressed.project((landed + [0.0, 0.0, turn, 0.0])[None])
    assert ok and turned[3] - landed[3] > 8e-3  # [m] still compressed
    assert check_path(np.vstack([turned, landed]), task, pl.geometry).depth > PENETRATION
    corner = spring_step(pl, turned, landed)
    assert corner.shape == (1, 4)
    assert np.array_equal(corner[0], np.r_[landed[:3], turned[3]])
    path = np.vstack([turned, corner, landed])
    assert check_path(path, task, pl.geometry).depth <= PENETRATION
    assert check_path(path, task, truth_task(task, pl.demos["demo1"])).depth <= PENETRATION


@pytest.mark.parametrize("seed", [0, 1])
def test_the_deepest_contact_is_as_deep_as_the_clearance_module_finds_and_is_its_vertex_to_edge_distance(
        task, default_planner, seed):
    """Over 1000 configurations about the seat (1 cm, 0.2 rad, 4 mm of compression, 1 SD),
    the grown model geometry's deepest contact is as deep as pbd.task.clearance's independent
    max_penetration says (to round-off), and that depth is its own vertex's distance to its
    edge segment; where nothing penetrates, none is named."""
    from pbd.task.clearance import max_penetration

    pl = default_planner
    rng = np.random.default_rng(seed)
    x = np.array([0.555, 0.213, 0.0, 0.006]) + rng.normal(size=(1000, 4)) * [0.01, 0.01, 0.2, 0.004]
    found, deep = pl.deepest_contact(x)
    cat = pl._model_catalogue
    np.testing.assert_allclose(deep, max_penetration(cat.task, x), rtol=0, atol=1e-12)
    hit = found >= 0
    assert 0 < hit.sum() < len(x) and np.all(deep[~hit] == 0.0)
    assert np.array_equal(cat.segment_distances(x[hit])[np.arange(hit.sum()), found[hit]], deep[hit])
