"""The holder model (pbd.learn.holder): its feature map against the task's own C-surfaces, its
Jacobian against finite differences, its noise model's whitening, and the MAP fit recovering a
holder mounted off its CAD from contact samples, with uncertainties that cover the errors."""

from __future__ import annotations

import json
from dataclasses import replace
from types import SimpleNamespace

import numpy as np
import pytest
from conftest import quiet_learn
from scipy.optimize import approx_fprime

from pbd.pipeline import demo_set
from pbd.errors import ConfigError
from pbd.learn.holder import (
    HolderModel,
    NoiseModel,
    _Problem,
    autocorrelation_time,
    collect_visits,
    fit_holder,
    surface_fits,
)
from pbd.learn.evaluation import rigid_placement
from pbd.learn.model import ModelFormatError, read_model, write_model
from pbd.task.contacts import ContactCatalogue
from pbd.task.geometry import Polygon, geometry_from_dict

PLACEMENT = np.array([0.002, -0.0015, np.deg2rad(0.8)])  # how the real holder sits against its CAD


@pytest.fixture(scope="module")
def demos(task):
    return demo_set(task, 0)


@pytest.fixture(scope="module")
def learned(task, demos):
    return quiet_learn(task, demos)


def _wrapped(d: np.ndarray) -> np.ndarray:
    d = np.array(d, dtype=float)
    d[..., 2] = (d[..., 2] + np.pi) % (2 * np.pi) - np.pi
    return d


def _moved(task, model: HolderModel, g: np.ndarray):
    """The task with its supports placed by g about the model's reference point."""
    sup = tuple(replace(s, polygon=Polygon(model.place(np.r_[g, np.zeros(model.n_params - 3)], s.polygon.vertices)))
                for s in task.supports)
    return replace(task, supports=sup)


def test_the_feature_map_at_the_cad_gives_every_contact_its_own_c_surface(task):
    contacts = list(ContactCatalogue(task).contacts)
    model = HolderModel(task, contacts)
    x = model.surfaces(np.zeros(model.n_params))
    for j, c in enumerate(contacts):
        p = c.truth_params(task)
        assert np.allclose(_wrapped(x[j] - [p["c"], p["d"], np.arctan2(p["f"], p["e"]), p["b"]]), 0, atol=1e-12), c


def test_a_placed_holder_is_the_cad_turned_and_shifted_and_its_corners_meet_its_edges(task):
    contacts = list(ContactCatalogue(task).contacts)
    model = HolderModel(task, contacts)
    theta = np.r_[PLACEMENT, np.zeros(model.n_params - 3)]
    moved = _moved(task, model, PLACEMENT)
    x = model.surfaces(theta)
    for j, c in enumerate(contacts):
        p = c.truth_params(moved)
        assert np.allclose(_wrapped(x[j] - [p["c"], p["d"], np.arctan2(p["f"], p["e"]), p["b"]]), 0, atol=1e-12), c
    # a deviated edge moves the corners at its ends onto its new line
    rng = np.random.default_rng(4)
    theta = theta + rng.normal(size=model.n_params) * model.sd * np.r_[0, 0, 0, np.ones(model.n_params - 3)]
    for s in task.supports:
        normals, offsets = model.placed_lines(s.name, theta)
        verts = model.place(theta, model.vertices(s.name, theta))
        n = s.polygon.n
        assert np.allclose(np.einsum("ki,ki->k", normals, verts), offsets, atol=1e-12)
        assert np.allclose(np.einsum("ki,ki->k", normals, np.roll(verts, -1, axis=0)), offsets, atol=1e-12)
        assert len(verts) == n


def test_the_whitened_jacobian_matches_finite_differences(task, demos, learned):
    model = HolderModel(task, list(learned.holder.model.contacts))
    visits = collect_visits(task, demos[:2], {d.name: learned.labels[d.name] for d in demos[:2]})
    keep = np.ones(len(visits.q), dtype=bool)
    model = HolderModel(task, visits.contacts)
    noise = NoiseModel(5e-4, 3e-4, np.full(visits.n_series, 2.0))
    problem = _Problem(model, visits, keep, noise)
    z = np.random.default_rng(1).normal(size=model.n_params) * 0.5
    jac = problem.jacobian(z, exact=True)
    num = np.column_stack([approx_fprime(z, lambda v, i=i: problem.residual(v)[i], 1e-6)
                           for i in range(0, len(jac), 97)]).T
    assert np.allclose(jac[::97], num, rtol=1e-4, atol=1e-4 * np.abs(jac).max())


def test_the_noise_model_whitens_a_series_with_a_common_offset():
    """w (I - gamma 1 1^T / n) has unit covariance under sigma^2 tau I + s^2 1 1^T."""
    for n, sigma, tau, s in ((7, 5e-4, 1.0, 2e-4), (50, 3e-4, 4.0, 8e-4), (1, 5e-4, 1.0, 1e-3)):
        w, gamma = NoiseModel(sigma, s, np.array([tau])).whitening(np.array([n]))
        op = w[0] * (np.eye(n) - gamma[0] * np.ones((n, n)) / n)
        cov = sigma ** 2 * tau * np.eye(n) + s ** 2 * np.ones((n, n))
        assert np.allclose(op @ cov @ op.T, np.eye(n), atol=1e-10)


def test_the_autocorrelation_time_of_white_noise_is_one_and_of_an_offset_is_the_series_length():
    rng = np.random.default_rng(0)
    assert 0.7 <= autocorrelation_time(rng.normal(size=4000)) <= 1.4
    assert autocorrelation_time(np.full(200, 3e-4)) >= 100
    phi = 0.8  # AR(1): tau = (1 + phi) / (1 - phi) = 9
    e = rng.normal(size=20000)
    x = np.zeros_like(e)
    for i in range(1, len(e)):
        x[i] = phi * x[i - 1] + e[i]
    assert 6.5 <= autocorrelation_time(x) <= 12.0


@pytest.mark.parametrize("seed", [1, 2, 3])
def test_a_holder_mounted_off_its_cad_is_found_within_its_stated_uncertainty(task, demos, seed):
    """The CAD as given is the real holder moved by 2 mm, -1.5 mm and 0.8 degrees; the samples
    are the demonstrations' true configurations in their true states, with white tracker noise
    of 0.5 mm and a 0.5 mm offset per demonstration. The fitted placement is the truth to within
    three of its standard deviations, and each of those is below 1 mm / 0.3 degrees."""
    rng = np.random.default_rng(seed)
    probe = HolderModel(task, [])
    cad = _moved(task, probe, -PLACEMENT)  # so that the real holder (the task) is the CAD placed by +PLACEMENT
    noisy = []
    for d in demos:
        q = d.true_q.copy()
        q[:, :2] += rng.normal(scale=5e-4, size=(len(q), 2)) + rng.normal(scale=5e-4, size=2)
        noisy.append(SimpleNamespace(name=d.name, q=q, t=d.t))
    labels = {d.name: list(d.true_state) for d in demos}
    fit = fit_holder(cad, noisy, labels)
    # the placement of the real holder against the CAD, about the fit's own reference point
    expected = rigid_placement(np.vstack([s.polygon.vertices for s in cad.supports]),
                               np.vstack([s.polygon.vertices for s in task.supports]), fit.model.c0)
    assert expected[2] == pytest.approx(PLACEMENT[2], abs=1e-12)
    err = fit.placement - expected
    assert np.all(np.abs(err) <= 3 * fit.placement_sd + np.r_[5e-5, 5e-5, 1e-5]), (err, fit.placement_sd)
    assert np.all(fit.placement_sd[:2] < 1e-3) and np.rad2deg(fit.placement_sd[2]) < 0.3
    fits = surface_fits(fit)
    touched = [f for f in fits.values() if f.n_points]
    assert touched and all(np.isfinite(f.position_se) for f in touched)


def test_the_model_file_keeps_the_holder_and_each_surfaces_covariance(tmp_path, task, learned):
    path = write_model(learned, tmp_path / "m.json")
    back = read_model(path, task)
    geo = back.geometry(task)
    fitted = learned.holder.geometry()
    for s in task.supports:
        assert np.allclose(geo.support(s.name).polygon.vertices, fitted.support(s.name).polygon.vertices, atol=1e-15)
    for label, f in learned.fits.items():
        assert np.allclose(back.surface(label).cov, f.extra["cov"], rtol=1e-15, atol=0)
        sd = back.surface(label).position_sd(learned.datasets.surfaces[label].q[:50], task)
        assert np.all(np.isfinite(sd)) and np.all(sd > 0)
    data = json.loads(path.read_text())
    data["surfaces"][0]["cov"] = [[1.0, 2.0, 0, 0], [0, 1.0, 0, 0], [0, 0, 1.0, 0], [0, 0, 0, 1.0]]
    path.write_text(json.dumps(data))
    with pytest.raises(ModelFormatError, match=r"surfaces\[0\]: cov must be a finite symmetric"):
        read_model(path, task)


def test_a_model_whose_holder_fit_lacks_a_support_of_the_task_is_refused_in_one_line(tmp_path, task, learned):
    """A holder fit that leaves a support out does not put that support where its CAD is: the
    planner would check paths against a holder nobody fitted. The reader names the file, the
    field and both lists of supports, and pbd denoise stops there with exit code 2."""
    import subprocess
    import sys

    path = write_model(learned, tmp_path / "m.json")
    data = json.loads(path.read_text())
    data["holder"]["geometry"]["supports"] = [s for s in data["holder"]["geometry"]["supports"] if s["name"] != "top"]
    path.write_text(json.dumps(data))
    with pytest.raises(ModelFormatError, match=r"holder\.geometry: its supports are \['bottom'\], the task's "
                                                r"\['bottom', 'top'\]"):
        read_model(path, task)
    from pbd.pipeline import default_demos_dir

    run = subprocess.run([sys.executable, "-m", "pbd.cli", "denoise", str(default_demos_dir()), "--model", str(path),
                          "--out", str(tmp_path / "p.json")], capture_output=True, text=True, timeout=120)
    assert run.returncode == 2, run.stderr
    lines = run.stderr.strip().splitlines()
    assert len(lines) == 1 and str(path) in lines[0] and "its supports are ['bottom']" in lines[0], run.stderr
    assert not (tmp_path / "p.json").exists()


def test_the_cad_table_of_a_task_file_is_read_and_checked(task):
    import tomllib

    from pbd.task.geometry import default_task_path

    data = tomllib.loads(default_task_path().read_text())
    assert task.cad.placement_sd == pytest.approx((0.005, 0.005, np.deg2rad(2.0)))
    data["cad"] = {"placement_sd": [0.003, 0.004, 1.0], "feature_sd": 0.0007}
    got = geometry_from_dict(data, "t.toml").cad
    assert got.placement_sd == pytest.approx((0.003, 0.004, np.deg2rad(1.0))) and got.feature_sd == 0.0007
    for bad, words in (({"placement_sd": [0.003, 0.004]}, "cad.placement_sd"),
                       ({"feature_sd": -1.0}, "cad.feature_sd: expected a positive number"),
                       ({"placement": 1}, "[cad] has unknown key(s) placement")):
        data["cad"] = bad
        with pytest.raises(ConfigError) as err:
            geometry_from_dict(data, "t.toml")
        assert words in str(err.value)
