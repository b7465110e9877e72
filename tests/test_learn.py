"""Learning the C-space: regression mathematics, joint vs independent fits, segmentation,
automatic labelling, the model file and `pbd fit`."""

from __future__ import annotations

import json
import logging
import subprocess
import sys
from dataclasses import replace

import numpy as np
import pytest
from conftest import quiet_learn
from hypothesis import given, settings
from hypothesis import strategies as st

from pbd.pipeline import default_demos_dir
from pbd.errors import InputError
from pbd.io.demo import read_demo
from pbd.learn.autolabel import auto_label_set, calibrate, move_support
from pbd.learn.datasets import SurfaceData, build_datasets
from pbd.learn.evaluation import parameter_errors
from pbd.learn.evidence import Evidence, estimate_friction
from pbd.learn.model import model_dict, read_model, write_model
from pbd.learn.pipeline import learn
from pbd.learn.regression import FitSettings, SurfaceModel, fit_surface
from pbd.learn.segmentation import align_states, boundary_errors, labelling_accuracy
from pbd.task.contacts import ContactCatalogue, parse_contact, parse_formation


@pytest.fixture(scope="module")
def demos(task):
    return [read_demo(f, task) for f in sorted(default_demos_dir().glob("*.csv"))]


@pytest.fixture(scope="module")
def learned(task, demos):
    return quiet_learn(task, demos)


def _x(params):
    return np.array([params["c"], params["d"], np.arctan2(params["f"], params["e"]), params["b"]])


# --- regression mathematics ------------------------------------------------------------------


@pytest.mark.parametrize("label", ["body.v0/bottom.e4", "head.v2/top.e2", "bottom.v6/body.e3", "top.v1/head.e2"])
def test_surface_model_matches_contact_phi_and_fd_jacobian(task, label):
    """The regression model with truth parameters is the contact's phi; its Jacobian with
    respect to (c, d, alpha, b) matches central differences."""
    c = parse_contact(label, task)
    model = SurfaceModel(c.type, c.part, task)
    rng = np.random.default_rng(1)
    q = np.column_stack([rng.uniform(0.45, 0.65, 50), rng.uniform(0.15, 0.4, 50), rng.uniform(-0.6, 0.6, 50),
                         rng.uniform(0, task.head.delta_max, 50)])
    x = _x(c.truth_params(task))
    np.testing.assert_allclose(model.residual(x, q), c.phi(task, q), atol=1e-12)
    jac = model.jacobian(x, q)
    h = 1e-6
    for j in range(4):
        dx = np.zeros(4)
        dx[j] = h
        fd = (model.residual(x + dx, q) - model.residual(x - dx, q)) / (2 * h)
        np.testing.assert_allclose(jac[:, j], fd, atol=1e-7)



@pytest.mark.parametrize("label", ["body.v0/bottom.e4", "head.v2/top.e2", "bottom.v6/body.e3", "top.v1/head.e2"])
def test_the_grid_guess_is_the_least_squares_line_at_every_angle_and_costs_its_squared_residuals(task, label):
    """At each grid angle the guess's (c, d, b) is what numpy's lstsq gives for the residual's
    columns built sample by sample, and its cost is the sum of the squared residuals
    [m^2] the model itself computes there (the grid works from one Gram matrix instead)."""
    c = parse_contact(label, task)
    model = SurfaceModel(c.type, c.part, task)
    rng = np.random.default_rng(7)
    q = _surface_samples(task, c, 300, rng) + rng.normal(size=(300, 4)) * np.array([3e-4, 3e-4, 1e-3, 1e-4])
    alphas = np.linspace(0.0, np.pi, 24, endpoint=False)
    x, cost = model.grid_guess(q, alphas)
    for k, a in enumerate(alphas):
        # the residual is affine in (c, d, b) at fixed alpha: its columns by unit steps from 0
        base = model.residual(np.array([0.0, 0.0, a, 0.0]), q)
        cols = np.column_stack([model.residual(np.array(e), q) - base
                                for e in ([1.0, 0.0, a, 0.0], [0.0, 1.0, a, 0.0], [0.0, 0.0, a, 1.0])])
        sol = np.linalg.lstsq(cols, -base, rcond=None)[0]
        direct = model.residual(np.array([sol[0], sol[1], a, sol[2]]), q)
        np.testing.assert_allclose(cost[k], direct @ direct, rtol=1e-6, atol=1e-12)
        own = model.residual(x[k], q)
        np.testing.assert_allclose(own @ own, direct @ direct, rtol=1e-6, atol=1e-12)
        assert x[k, 2] == a

def _surface_samples(task, contact, n, rng, theta_range=0.5):
    """Configurations exactly on a contact's C-surface (solve phi = 0 for one coordinate)."""
    q = np.column_stack([rng.uniform(0.5, 0.6, n), rng.uniform(0.2, 0.35, n),
                         rng.uniform(-theta_range, theta_range, n), rng.uniform(0, task.head.delta_max, n)])
    g = contact.gradient(task, q)
    for _ in range(20):  # Newton along the gradient: phi is a signed distance
        phi = contact.phi(task, q)
        g = contact.gradient(task, q)
        q = q - (phi / np.einsum("ij,ij->i", g, g))[:, None] * g
    return q


@settings(max_examples=15, deadline=None)
@given(seed=st.integers(0, 10_000), which=st.sampled_from(["body.v0/bottom.e4", "head.v3/top.e2",
                                                           "bottom.v6/body.e0", "top.v4/head.e1"]))
def test_fit_recovers_known_surface(task, seed, which):
    """Noisy points on a known surface with a good range of motion: the fit recovers it
    within a few standard errors and says it is identified."""
    rng = np.random.default_rng(seed)
    c = parse_contact(which, task)
    q = _surface_samples(task, c, 400, rng)
    assert np.max(np.abs(c.phi(task, q))) < 1e-10
    q_meas = q + rng.normal(size=q.shape) * np.array([2e-4, 2e-4, 1e-3, 1e-4])
    fit = fit_surface(SurfaceData(c, q_meas), task, FitSettings(noise=2e-4))
    v, a, b = parameter_errors(fit.x, c.truth_params(task))
    assert v < max(1e-3, 5 * max(fit.se[:2])) and a < max(np.deg2rad(0.5), 5 * fit.se[2])
    assert fit.rmse < 1.5 * 3e-4


def test_constant_orientation_is_flagged(task):
    """Sliding with no rotation cannot locate the vertex: flagged, not trusted."""
    rng = np.random.default_rng(3)
    c = parse_contact("body.v0/bottom.e6", task)
    q = _surface_samples(task, c, 300, rng, theta_range=1e-9)
    fit = fit_surface(SurfaceData(c, q + rng.normal(size=q.shape) * 3e-4), task)
    assert not fit.identified and "vertex" in fit.reason


def test_too_few_points_is_unidentified_with_warning(task, caplog):
    c = parse_contact("body.v0/bottom.e4", task)
    with caplog.at_level(logging.WARNING):
        fit = fit_surface(SurfaceData(c, np.zeros((3, 4))), task)
    assert not fit.identified and "only 3 points" in fit.reason
    assert "body.v0/bottom.e4" in caplog.text


# --- the default demonstrations -------------------------------------------------------------


def test_the_holder_model_beats_the_independent_fits_and_holds_most_surfaces_within_tolerance(learned):
    """One rigid holder with its CAD prior against the paper's per-surface regression: smaller
    median vertex error, better on the surfaces the independent fits leave unidentified, and
    at least 80 % of the surfaces with data within 2 mm / 1 degree / 2 mm of the truth."""
    from pbd.learn.report import within_tolerance

    ev = learned.evaluation["surfaces"]
    holder = np.array([e["vertex_error"] for e in ev.values()])
    indep = np.array([e["independent"]["vertex_error"] for e in ev.values()])
    assert np.median(holder) <= np.median(indep)
    poor = [k for k in ev if not learned.independent[k].identified and learned.fits[k].n_points >= 20]
    assert poor
    assert np.median([ev[k]["vertex_error"] for k in poor]) < np.median([ev[k]["independent"]["vertex_error"]
                                                                          for k in poor])
    touched = [k for k in ev if learned.fits[k].n_points]
    assert np.mean([within_tolerance(ev[k]) for k in touched]) >= 0.8


def test_the_identified_flag_agrees_with_the_errors(learned):
    """No identified surface beyond 5 mm / 2 degrees, and where a surface was touched its
    position error stays within four of the standard deviations the fit gives it (0.05 mm
    added for the truth's own rounding)."""
    ev = learned.evaluation["surfaces"]
    confident = [k for k, f in learned.fits.items() if f.identified]
    assert len(confident) >= 0.8 * len(ev)
    for k in confident:
        assert ev[k]["vertex_error"] <= 5e-3 and np.rad2deg(ev[k]["normal_error"]) <= 2.0, k
    for k, f in learned.fits.items():
        if ev[k]["position_error"] is not None:
            assert ev[k]["position_error"] <= 4 * f.position_se + 5e-5, k


def test_rmse_near_sensor_noise(learned):
    for k, f in learned.fits.items():
        if f.n_points >= 20:
            assert f.rmse <= 1.5 * 5e-4, (k, f.rmse)


def test_refined_labels_beat_operator_labels(demos, learned):
    errs = np.concatenate([boundary_errors(learned.labels[d.name], d.true_state) for d in demos])
    raw = np.concatenate([boundary_errors(d.label, d.true_state) for d in demos])
    assert np.mean(errs <= 2) >= 0.9 and np.mean(raw <= 2) < 0.3
    acc = np.mean([labelling_accuracy(learned.labels[d.name], d.true_state) for d in demos])
    assert acc >= 0.95


def _with_friction(task, demo, mu):
    """The demonstration with Coulomb friction at the bottom support: wherever a single
    contact touches it (by the truth), a tangential force of mu times the normal force."""
    ev = Evidence(task, demo)
    fy, fz = demo.wrench["f_bottom_y"].copy(), demo.wrench["f_bottom_z"].copy()
    for k, state in enumerate(demo.true_state):
        mine = [c for c in parse_formation(state, task) if c.support == "bottom"] if state else []
        if len(mine) == 1:
            n, _ = ev.normal_and_point(mine[0], np.array([k]))
            fn = fy[k] * n[0, 0] + fz[k] * n[0, 1]
            sign = 1.0 if k % 200 < 100 else -1.0  # sliding one way, then the other
            fy[k] += sign * mu * fn * -n[0, 1]
            fz[k] += sign * mu * fn * n[0, 0]
    return replace(demo, wrench={**demo.wrench, "f_bottom_y": fy, "f_bottom_z": fz})


def test_friction_estimated_from_single_contacts(task, demos):
    """Frictionless recordings (our simulator) give about zero; recordings with friction
    give its coefficient, from the coarse operator labels."""
    labels = {d.name: list(d.label) for d in demos}
    assert estimate_friction(task, demos, labels, guard=0.35) < 0.01
    rough = [_with_friction(task, d, 0.3) for d in demos]
    assert estimate_friction(task, rough, labels, guard=0.35) == pytest.approx(0.3, abs=0.03)
    assert estimate_friction(task, demos[:1], {"demo1": [""] * len(demos[0].q)}) is None


def test_learning_never_reads_truth(task, demos):
    """Removing every true_* column and the truth geometry changes nothing learned."""
    blind = [replace(d, true_q=None, true_state=None, true_noise=None, truth_geometry=None) for d in demos[:3]]
    logging.disable(logging.WARNING)
    try:
        a = learn(task, demos[:3], "refined")
        b = learn(task, blind, "refined")
    finally:
        logging.disable(logging.NOTSET)
    assert a.labels == b.labels
    for k in a.fits:
        np.testing.assert_array_equal(a.fits[k].x, b.fits[k].x)
    assert b.evaluation == {}


def test_align_states_dynamic_programme():
    cost = np.array([[0, 9, np.inf], [0, 9, 9], [5, 0, 9], [5, 0, 9], [np.inf, 5, 0]], float)
    assert align_states(cost).tolist() == [0, 0, 1, 1, 2]


def test_calibration_recovers_a_wrongly_mounted_holder(task, demos):
    """Shifted by 5 mm and turned 1.5 degrees: the rebate, where the spindle touches, comes
    back to within a millimetre."""
    wrong = move_support(task, "bottom", np.array([0.004, -0.003]), np.deg2rad(1.5))
    fixed = calibrate(wrong, demos)
    rebate = [3, 4, 5, 6]  # the rebate's corners: what the demonstrations touch

    def err(geo):
        return np.linalg.norm(geo.support("bottom").polygon.vertices[rebate]
                              - task.support("bottom").polygon.vertices[rebate], axis=1).max()

    assert err(wrong) > 2.5e-3 and err(fixed) < 1e-3


def test_auto_labels_without_operator(task, demos):
    """From a holder mounted 4 mm and 1.5 degrees off, without the operator's labels."""
    wrong = move_support(move_support(task, "bottom", np.array([0.003, -0.002]), np.deg2rad(1.5)),
                         "top", np.array([-0.002, 0.003]), np.deg2rad(-1.0))
    labels, _ = auto_label_set(demos, wrong)
    acc = np.mean(np.concatenate([np.array(labels[d.name]) == np.array(d.true_state) for d in demos]))
    assert acc >= 0.95


def test_flush_edges_touch_at_both_ends(task):
    """The body's base on the rebate floor: its two vertices are the ends of one flush pair
    when upright, not when tilted by more than the angle; the head's top under the top face
    with the rebate's corner on it is a flush pair of a vertex-edge and an edge-vertex contact."""
    from pbd.learn.autolabel import _flush

    v0, v1 = parse_contact("body.v0/bottom.e4", task), parse_contact("body.v1/bottom.e4", task)
    assert _flush(task, v0, v1, 0.0, np.deg2rad(3.0)) and not _flush(task, v0, v1, np.deg2rad(5.0), np.deg2rad(3.0))
    a, b = parse_contact("head.v3/top.e0", task), parse_contact("top.v1/head.e2", task)
    assert _flush(task, a, b, 0.0, np.deg2rad(3.0))
    assert not _flush(task, v0, parse_contact("bottom.v3/body.e1", task), 0.0, np.deg2rad(3.0))


# --- the model file and the command -----------------------------------------------------------


def test_model_round_trip(tmp_path, task, learned):
    path = write_model(learned, tmp_path / "model.json")
    data = json.loads(path.read_text())
    assert data["format"] == "pbd-model/1"
    ids = {s["id"] for s in data["surfaces"]}
    for s in data["states"]:
        assert set(s["primitive_set"]) <= ids
    back = read_model(path, task)
    for label, f in learned.fits.items():
        for k, v in f.params.items():
            assert back.surface(label).params[k] == pytest.approx(v, abs=1e-15)
        assert back.surface(label).identified == f.identified
    assert model_dict(learned)["surfaces"][0]["id"] == "c1"


def test_read_model_rejects_bad_files(tmp_path, task, learned):
    path = write_model(learned, tmp_path / "model.json")
    data = json.loads(path.read_text())
    data["surfaces"][0]["params"]["e"] = 2.0
    path.write_text(json.dumps(data))
    with pytest.raises(InputError, match="unit vector"):
        read_model(path, task)
    data["format"] = "other/1"
    path.write_text(json.dumps(data))
    with pytest.raises(InputError, match="format"):
        read_model(path, task)


def _one_primitive_state(data: dict) -> dict:
    return next(st for st in data["states"] if len(st["primitive_set"]) == 1)


def _surface_of_another_contact(data: dict) -> str:
    mine = set(_one_primitive_state(data)["primitive_set"])
    return next(s["id"] for s in data["surfaces"] if s["id"] not in mine)


@pytest.mark.parametrize("mutate, message", [
    (lambda d: d["surfaces"][1].update(id=d["surfaces"][0]["id"]), r"surfaces\[1\]: id 'c1' is that of an earlier"),
    (lambda d: d["surfaces"][1].update(contact=d["surfaces"][0]["contact"]), r"surfaces\[1\]: contact .* earlier"),
    (lambda d: d["surfaces"][0].update(type={"VE": "EV", "EV": "VE"}[d["surfaces"][0]["type"]]),
     r"surfaces\[0\]: type .* does not agree with contact"),
    (lambda d: d["surfaces"][0].update(contact="body.v0/bottom.e4+body.v1/bottom.e4"), "one primitive contact"),
    (lambda d: d["states"][0].update(primitive_set=["c999"]), r"states\[0\]: primitive_set names 'c999', which is no"),
    (lambda d: _one_primitive_state(d).update(primitive_set=[_surface_of_another_contact(d)]),
     "which is not a contact of"),
    (lambda d: d["states"][0].update(label="body.v9/bottom.e4"), r"states\[0\]: .*no vertex 9"),
])
def test_a_model_whose_surfaces_and_states_do_not_agree_is_refused_with_where_and_why(tmp_path, task, learned,
                                                                                     mutate, message):
    """Other tools read a model's states by their surfaces' ids: every id names one surface,
    every surface one primitive contact of its own type and part, and a state's primitive set
    only contacts of that state."""
    path = write_model(learned, tmp_path / "model.json")
    data = json.loads(path.read_text())
    mutate(data)
    path.write_text(json.dumps(data))
    with pytest.raises(InputError, match=message):
        read_model(path, task)


def test_pbd_fit_command(tmp_path):
    out = tmp_path / "model.json"
    res = subprocess.run([sys.executable, "-m", "pbd.cli", "fit", str(default_demos_dir()), "--out", str(out)],
                         capture_output=True, text=True, timeout=120)
    assert res.returncode == 0, res.stderr
    assert out.exists() and out.with_suffix(".md").exists()
    assert "| id | contact |" in out.with_suffix(".md").read_text()
    assert "segmentation (refined)" in res.stdout


def test_pbd_fit_bad_input(tmp_path):
    (tmp_path / "x.csv").write_text("t,y\n0,1\n")
    res = subprocess.run([sys.executable, "-m", "pbd.cli", "fit", str(tmp_path / "x.csv"), "--out",
                          str(tmp_path / "m.json")], capture_output=True, text=True, timeout=60)
    assert res.returncode == 2 and "x" in res.stderr and "Traceback" not in res.stderr


def test_catalogue_labels_of_fits_exist(task, learned):
    labels = set(ContactCatalogue(task).labels)
    assert set(learned.fits) <= labels
    assert build_datasets(task, [], {}).surfaces == {}
