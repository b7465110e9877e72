"""Each demonstration's tracker drift fitted with the holder (pbd.learn.tracker_drift): the
random walk's knots and prior rows, the drift's part of the whitened Jacobian against finite
differences, and the fit on contact samples with a known drift: the walk it settles on, the
drift it finds, the placement within its stated uncertainty; and on samples that do not
drift, a walk that goes to nothing."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
from conftest import quiet_learn
from scipy.optimize import approx_fprime

from pbd.learn.holder import HolderModel, NoiseModel, _Problem, collect_visits, fit_holder
from pbd.learn.tracker_drift import DriftBasis, DriftPrior, position_gradient
from pbd.learn.regression import SurfaceModel

WALK = 4e-4  # [m / sqrt(s)] the synthetic drift's random walk


def _samples(demos, walk: float, seed: int):
    """The demonstrations' true configurations with 0.4 mm of white tracker noise and, per
    demonstration, a random walk of ``walk`` [m / sqrt(s)] in (y, z) from nothing at its start
    (smoothed over 0.1 s); the drift (N, 2) of each."""
    rng = np.random.default_rng(seed)
    out, drifts = [], []
    for d in demos:
        dt = np.diff(d.t, prepend=d.t[0])
        steps = rng.normal(size=(len(d.t), 2)) * walk * np.sqrt(dt)[:, None]
        drift = np.cumsum(steps, axis=0)
        k = max(int(0.1 * d.rate_hz), 1)
        drift = np.column_stack([np.convolve(drift[:, j], np.ones(k) / k, mode="same") for j in range(2)])
        q = d.true_q.copy()
        q[:, :2] += drift + rng.normal(scale=4e-4, size=(len(q), 2))
        out.append(SimpleNamespace(name=d.name, q=q, t=d.t))
        drifts.append(drift)
    return out, drifts


def test_the_walk_starts_from_nothing_and_its_knots_interpolate_linearly():
    t = np.array([2.0, 2.5, 3.0, 4.0, 0.5, 0.7])
    demo = np.array([0, 0, 0, 0, 1, 1])
    basis = DriftBasis(demo, t, ("a", "b"), DriftPrior(walk=1e-3, knot_spacing=1.0))
    assert basis.times["a"].tolist() == [2.0, 3.0, 4.0] and basis.times["b"].tolist() == [0.5]
    zo = np.array([[1.0, -1.0], [3.0, 0.0], [2.0, 2.0], [5.0, 5.0]]).ravel()
    off = basis.offsets(zo) / 1e-3
    assert np.allclose(off[:4], [[1, -1], [2, -0.5], [3, 0], [2, 2]])
    assert np.allclose(off[4:], [[5, 5], [5, 5]])  # one knot: a constant
    rows = basis.prior_rows
    # a's first knot walked from the recording's start (2 s), then 1 s steps; b's from 1 s (the floor)
    expect = np.array([[1 / np.sqrt(2), 0, 0, 0], [-1, 1, 0, 0], [0, -1, 1, 0], [0, 0, 0, 1]])
    assert np.allclose(rows, expect)
    pj = basis.prior_jacobian
    assert np.allclose(pj @ zo, basis.prior_residual(zo))


def test_a_contacts_distance_moves_with_the_offset_by_its_position_gradient(task, sim_learned):
    """d phi / d(y, z) of position_gradient against finite differences, for both contact types."""
    x = sim_learned.holder.model.surfaces(sim_learned.holder.theta)
    rng = np.random.default_rng(3)
    for j, c in enumerate(sim_learned.holder.model.contacts):
        sm = SurfaceModel(c.type, c.part, task)
        q = np.c_[rng.uniform(0.45, 0.6, 5), rng.uniform(0.25, 0.35, 5), rng.uniform(-0.5, 0.5, 5),
                  rng.uniform(0, 0.02, 5)]
        g = position_gradient(c.type, x[j], sm.jacobian(x[j], q))
        h = 1e-7
        for ax in range(2):
            dq = np.zeros(4)
            dq[ax] = h
            num = (sm.residual(x[j], q + dq) - sm.residual(x[j], q - dq)) / (2 * h)
            assert np.allclose(g[:, ax], num, atol=1e-7), (c.label, ax)


def test_the_whitened_jacobian_with_the_drift_matches_finite_differences(task, sim_demos, sim_learned):
    demos = sim_demos[:2]
    visits = collect_visits(task, demos, {d.name: sim_learned.labels[d.name] for d in demos})
    keep = np.ones(len(visits.q), dtype=bool)
    model = HolderModel(task, visits.contacts)
    noise = NoiseModel(5e-4, 3e-4, np.full(visits.n_series, 2.0))
    basis = DriftBasis(visits.demo, visits.t, visits.demo_names, DriftPrior(walk=5e-4))
    problem = _Problem(model, visits, keep, noise, basis)
    z = np.random.default_rng(1).normal(size=problem.n) * 0.5
    jac = problem.jacobian(z, exact=True)
    assert jac.shape == (len(problem.residual(z)), problem.n)
    rows = range(0, len(jac), 89)
    num = np.column_stack([approx_fprime(z, lambda v, i=i: problem.residual(v)[i], 1e-6) for i in rows]).T
    assert np.allclose(jac[::89], num, rtol=1e-4, atol=1e-4 * np.abs(jac).max())


def test_a_drifting_tracker_is_found_and_the_holder_placed_within_its_uncertainty(task, sim_demos):
    """A 0.4 mm / sqrt(s) random walk per demonstration (about 1 mm by the time the contacts
    begin): the walk comes out within a factor of two; the fitted drift follows the true one
    in z, which the seat's floor and the cap's ceiling see all along (what is left, about the
    offset common to every demonstration that the placement takes, is under a third of it);
    and the holder, which is where its CAD says, is placed there to within three of the
    placement's standard deviations."""
    noisy, drifts = _samples(sim_demos, WALK, seed=5)
    labels = {d.name: list(d.true_state) for d in sim_demos}
    fit = fit_holder(task, noisy, labels)
    assert 0.5 * WALK <= fit.drift.prior.walk <= 2 * WALK, fit.drift.prior.walk
    est, true = [], []
    for d, drift in zip(noisy, drifts):
        touching = np.array([s != "free" for s in labels[d.name]])
        est.append(fit.drift.at(d.name, (d.t - d.t[0])[touching]))
        true.append(drift[touching])
    est, true = np.vstack(est), np.vstack(true)
    left = (est - true) - (est - true).mean(axis=0)
    spread = true - true.mean(axis=0)
    assert np.sqrt(np.mean(left[:, 1] ** 2)) < np.sqrt(np.mean(spread[:, 1] ** 2)) / 3
    assert np.all(np.abs(fit.placement) <= 3 * fit.placement_sd), (fit.placement, fit.placement_sd)


def test_a_tracker_that_does_not_drift_leaves_the_fit_as_without_the_drift(task, sim_demos):
    """White noise alone: the drift is fitted, comes out negligible, and the holder fit is the
    fit without it, bit for bit."""
    noisy, _ = _samples(sim_demos, 0.0, seed=6)
    labels = {d.name: list(d.true_state) for d in sim_demos}
    with_drift = fit_holder(task, noisy, labels)
    without = fit_holder(task, noisy, labels, drift=None)
    # a drift that small is not told from the noise: the fit is the one without it, exactly
    assert with_drift.drift is None
    assert np.array_equal(with_drift.theta, without.theta) and np.array_equal(with_drift.cov, without.cov)


def test_the_walk_estimate_of_a_tracker_that_does_not_drift_stays_under_a_tenth_of_a_millimetre(task, sim_demos):
    """Its passes alone (pbd.learn.holder._with_drift): the walk comes out under 0.1 mm / sqrt(s)
    and the drift it gives under the negligible 0.25 mm rms."""
    from pbd.learn.holder import _with_drift
    from pbd.learn.regression import FitSettings

    noisy, _ = _samples(sim_demos, 0.0, seed=6)
    labels = {d.name: list(d.true_state) for d in sim_demos}
    visits = collect_visits(task, noisy, labels)
    model = HolderModel(task, visits.contacts)
    keep = np.ones(len(visits.q), dtype=bool)
    noise = NoiseModel(4e-4, 2e-4, np.ones(visits.n_series))
    basis = DriftBasis(visits.demo, visits.t, visits.demo_names, DriftPrior())
    problem, z = _with_drift(_Problem(model, visits, keep, noise, basis), np.zeros(model.n_params + basis.n),
                             FitSettings(), 2e-4)
    est = problem.drift.estimate(z[model.n_params:])
    assert est.prior.walk < 1e-4 and est.rms < DriftPrior().negligible


def test_the_model_file_carries_the_fitted_drift(tmp_path):
    import json

    from pbd.learn.model import write_model
    from pbd.sim.variants import variant_set

    vs = variant_set("outside", 0, jobs=2)
    res = quiet_learn(vs.task, vs.demos)
    data = json.loads(write_model(res, tmp_path / "m.json").read_text())
    drift = data["holder"]["tracker_drift"]
    assert 1e-4 < drift["walk"] < 1e-3 and drift["rms"] >= DriftPrior().negligible
    assert sorted(drift["demos"]) == sorted(d.name for d in vs.demos)
    for knots in drift["demos"].values():
        assert len(knots["t"]) == len(knots["y"]) == len(knots["z"]) >= 2
        assert np.all(np.diff(knots["t"]) > 0) and np.all(np.abs(knots["y"] + knots["z"]) < 5e-3)


def test_on_the_outside_variant_the_fitted_drift_places_the_holder_where_contact_offsets_could_not():
    """The outside variant's seed 1 (0.75 mm rms of random-walk drift, four demonstrations, the
    CAD 2 mm / 1.5 mm / 0.8 deg off): fitted contact by contact, the floor's and the ceiling's
    offsets of one moment count as independent errors and the holder's y placement comes out
    2.6 mm off (1.3 of its SDs); with the drift fitted, within 1 mm, and every placement
    error within three of its SDs."""
    from pbd.learn.evaluation import rigid_placement
    from pbd.learn.pipeline import confident_labels
    from pbd.sim.variants import variant_set

    vs = variant_set("outside", 1, jobs=2)
    learned = quiet_learn(vs.task, vs.demos)
    evidence = confident_labels(vs.demos, learned.labels)
    contacts = list(learned.holder.model.contacts)
    fits = {k: fit_holder(vs.task, vs.demos, evidence, contacts, drift=d)
            for k, d in (("drift", DriftPrior()), ("none", None))}
    cad = np.vstack([s.polygon.vertices for s in vs.task.supports])
    true = np.vstack([s.polygon.vertices for s in vs.truth.supports])
    err = {k: f.placement - rigid_placement(cad, true, f.model.c0) for k, f in fits.items()}
    assert abs(err["none"][0]) > 2e-3
    assert abs(err["drift"][0]) < 1e-3
    assert np.all(np.abs(err["drift"]) <= 3 * fits["drift"].placement_sd), (err["drift"], fits["drift"].placement_sd)
