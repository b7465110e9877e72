"""The demonstration simulator: quasi-static contact model, strategies, sensors, requirements.

The requirement checks run on both geometries in config/tasks/: the simulator must produce
valid demonstrations from config alone.
"""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from pbd.pipeline import default_demos_dir, QUIET, simulate
from pbd.io.demo import read_demo
from pbd.sim.checks import check_set
from pbd.sim.features import task_features
from pbd.sim.quasistatic import QuasiStaticContact
from pbd.sim.reproduction import compare_sets
from pbd.sim.sensors import SensorModel, operator_labels
from pbd.sim.simulator import SimulatorConfig, simulate_demo
from pbd.task.clearance import clearance
from pbd.task.contacts import assembled_formation, formation_label, parse_formation

from conftest import OFFSET_TASK_FILE, REFERENCE_TASK_FILE


@pytest.fixture(scope="module")
def reference_set():
    """Six simulated demonstrations (seed 0) of the reference geometry, as `pbd simulate --seed 0`
    makes them (the embedded task is a copy of the reference task file)."""
    return simulate(str(REFERENCE_TASK_FILE), 6, 0, SimulatorConfig(), jobs=2, progress=QUIET)


@pytest.fixture(scope="module", params=["reference", "offset"])
def demo_set(request, task, offset_task):
    """Six simulated demonstrations (seed 0) of each geometry, and the geometry."""
    if request.param == "reference":
        return task, request.getfixturevalue("reference_set")
    return offset_task, simulate(str(OFFSET_TASK_FILE), 6, 0, SimulatorConfig(), jobs=2, progress=QUIET)


# --- requirements -------------------------------------------------------------------------------


def test_truth_never_penetrates_and_ends_assembled(demo_set):
    geo, demos = demo_set
    res = check_set(geo, demos)
    for c in res.demos:
        assert c.max_penetration <= 2e-4, c
        assert c.ends_assembled, (c.name, c.states[-3:])


def test_truth_label_agrees_with_geometry(demo_set):
    """Truth states are the contacts the physics holds; recomputed from the configuration
    at 1 um they agree on >= 99 % of samples."""
    geo, demos = demo_set
    for c in check_set(geo, demos).demos:
        assert c.agreement >= 0.99, (c.name, c.agreement)
        # at the task's 0.1 mm tolerance, near-touching vertices count too: still mostly equal
        assert c.agreement_task_tol >= 0.85, (c.name, c.agreement_task_tol)


def test_truth_contacts_lie_on_their_surfaces(demo_set):
    geo, demos = demo_set
    for c in check_set(geo, demos).demos:
        assert c.max_phi <= 1e-6, (c.name, c.max_phi)


def test_strategies_cover_the_task(demo_set):
    geo, demos = demo_set
    res = check_set(geo, demos)
    assert len({d.meta["strategy"] for d in demos}) == 6
    assert len(res.surfaces) >= 12, res.surfaces
    assert len(res.states_visited_by(3)) >= 3, res.state_visits
    kinds = {p.type + "-" + p.part for s in res.surfaces for p in parse_formation(s, geo)}
    assert kinds == {"VE-body", "VE-head", "EV-body", "EV-head"}
    for d in demos:  # every demonstration carries deliberately injected suboptimal motion
        assert 0.02 < d.true_noise.mean() < 0.5, d.name


def test_operator_labels_are_late_or_early_but_right(demo_set):
    geo, demos = demo_set
    for d in demos:
        truth_runs = [s for i, s in enumerate(d.true_state) if i == 0 or d.true_state[i - 1] != s]
        label_runs = [s for i, s in enumerate(d.label) if i == 0 or d.label[i - 1] != s]
        # the operator's states are the true ones, in order (brief ones may be missed)
        it = iter(truth_runs)
        assert all(any(s == t for t in it) for s in label_runs)
        assert label_runs[-1] == truth_runs[-1]
        # change times are off by at most the configured 0.25 s
        change = [i for i in range(1, len(d.label)) if d.label[i] != d.label[i - 1]]
        for i in change:
            near = [j for j in range(len(d.true_state)) if d.true_state[j] == d.label[i]
                    and abs(d.t[j] - d.t[i]) <= 0.25 + 1e-9]
            assert near, (d.name, d.t[i], d.label[i])


def test_tracker_noise_levels(demo_set):
    geo, demos = demo_set
    err = np.concatenate([d.q - d.true_q for d in demos])
    std = err.std(axis=0)
    assert std[0] == pytest.approx(0.0005, rel=0.1) and std[1] == pytest.approx(0.0005, rel=0.1)
    assert std[2] == pytest.approx(np.deg2rad(0.1), rel=0.1)
    assert std[3] == pytest.approx(0.0003, rel=0.1)


def test_force_spikes_at_contact_changes(demo_set):
    geo, demos = demo_set
    d = demos[0]
    # the first contact of the base with the seat: a spike in the seat's vertical force
    first = next(i for i, s in enumerate(d.true_state) if s != "free" and "body" in s.split("/")[0])
    seat = geo.body.seat
    fz = d.wrench[f"f_{seat}_z"]
    before = np.abs(fz[max(0, first - 30):first - 2]).max()
    after = np.abs(fz[first:first + 6]).max()
    assert after > before + 1.0


def test_embedded_default_is_what_seed_0_makes_to_within_a_micrometre(task, reference_set):
    """The committed default set is what `pbd simulate --seed 0` makes now, on this CPU and BLAS:
    every sample within 1 um / 1 urad / 1e-4 N (pbd.sim.reproduction), labels and states exact."""
    from pbd.task.geometry import default_task_path

    assert default_task_path().read_bytes() == REFERENCE_TASK_FILE.read_bytes()  # what `--task` defaults to
    stored = [read_demo(f, task) for f in sorted(default_demos_dir().glob("*.csv"))]
    assert len(stored) == 6
    fresh = reference_set
    agreement = compare_sets(fresh, stored)
    assert agreement.agrees, agreement.describe()
    assert agreement.samples == sum(len(d) for d in stored)


@pytest.mark.parametrize("seed", [1, 2])
def test_round_off_in_the_command_changes_no_sample_beyond_a_micrometre(task, seed):
    """demo1 of seed 0 snaps a head corner past a cap corner (a corner-on-corner touch with two
    valid answers) and ends seated on four contacts (a statically indeterminate force split):
    commands perturbed by 1e-12 of their size, far more than a BLAS kernel's rounding, give the
    same samples, forces, labels and states."""
    reference = simulate_demo(task, 0, 0)
    probed = simulate_demo(task, 0, 0, SimulatorConfig(round_off_probe=1e-12, probe_seed=seed))
    assert not np.array_equal(probed.true_q, reference.true_q)
    agreement = compare_sets([probed], [reference])
    assert agreement.agrees, agreement.describe()


def test_sets_that_differ_by_a_millimetre_are_told_apart(task):
    """The comparison itself: a 2 mm step at one sample, or one changed label, is a disagreement
    naming the demonstration and the sample."""
    a = simulate_demo(task, 3, 0)
    b = simulate_demo(task, 3, 0)
    assert compare_sets([a], [b]).agrees
    b.true_q[500, 1] += 0.002
    moved = compare_sets([a], [b])
    assert not moved.agrees and moved.off == 1 and (moved.length.demo, moved.length.sample) == (a.name, 500)
    assert moved.length.value == pytest.approx(0.002)
    b.true_q[500, 1] -= 0.002
    b.label[10] = "free" if b.label[10] != "free" else b.label[-1]
    relabelled = compare_sets([a], [b])
    assert not relabelled.agrees and "labels differ at 1 samples (first 10)" in relabelled.describe()


def test_deterministic_per_seed(task, reference_set):
    a = reference_set[2]  # seed 0, index 2, made in a worker process
    b = simulate_demo(task, 2, 0)
    c = simulate_demo(task, 2, 8)
    assert np.array_equal(a.q, b.q) and a.label == b.label
    assert not np.array_equal(a.q, c.q)


def test_other_rate_and_realistic_imperfections(task):
    cfg = SimulatorConfig(rate_hz=97.0, sensors=SensorModel(drift=0.002, outlier_rate=0.002))
    d = simulate_demo(task, 0, 3, cfg)
    assert np.allclose(np.diff(d.t), 1 / 97.0)
    assert d.true_state[-1] == formation_label(assembled_formation(task))
    err = np.linalg.norm(d.q[:, :2] - d.true_q[:, :2], axis=1)
    assert err.max() > 0.005  # outliers are there


# --- the quasi-static contact model ----------------------------------------------------------


def test_press_flat_on_floor_force_balance(task):
    """Pressing the upright, extended spindle down onto the seat floor by 3 mm: both base
    vertices touch and carry the grip force k * 3 mm between them."""
    qs = QuasiStaticContact(task)
    feat = task_features(task)
    y = feat.seat.centre
    z_floor = feat.seat.z_floor
    q0 = np.array([y, z_floor + 0.002, 0.0, 0.0])
    # keep the head clear of the top: use a configuration below the cap, only the base touches
    st_ = qs.project(q0, [y, z_floor - 0.003, 0.0, 0.0])
    labels = sorted(c.label for c in st_.contacts)
    assert labels == sorted(f"body.v{v}/{task.body.seat}.e{task.support(task.body.seat).rebate_floor}" for v in (0, 1))
    assert st_.q[1] == pytest.approx(z_floor, abs=1e-12)
    assert st_.forces.sum() == pytest.approx(qs.grip.translation * 0.003, rel=1e-9)


def test_equilibrium_kkt(task):
    """At the returned configuration the grip and spring forces balance the contact
    forces: K (q - q_cmd) = sum_i lambda_i grad phi_i, with lambda >= 0."""
    qs = QuasiStaticContact(task)
    feat = task_features(task)
    q_cmd = feat.q_assembled + np.array([0.001, -0.003, 0.02, 0.0])
    st_ = qs.project(feat.q_assembled, q_cmd)
    cmd = q_cmd.copy()
    cmd[3] = -qs.grip.preload
    grads = np.array([c.gradient(task, st_.q) for c in st_.contacts])
    lhs = qs.grip.stiffness * (st_.q - cmd)
    rhs = st_.forces @ grads
    assert np.all(st_.forces >= 0)
    np.testing.assert_allclose(lhs[:3], rhs[:3], atol=1e-6)


def test_seated_load_is_shared_by_the_least_norm_forces(task):
    """Seated (the head compressed, off its stops), four contacts bear a load that three
    directions determine: the split is the least-norm one (an independent SLSQP oracle),
    balances the grip and the head spring to 1e-6 N, and does not move when the command moves
    by round-off."""
    from scipy.optimize import minimize

    qs = QuasiStaticContact(task)
    feat = task_features(task)
    q_cmd = feat.q_assembled - np.array([0.0, 0.003, 0.0, 0.0])
    st_ = qs.project(feat.q_assembled, q_cmd)
    assert len(st_.contacts) == 4 and 0 < st_.q[3] < task.head.delta_max
    cmd = q_cmd.copy()
    cmd[3] = -qs.grip.preload
    grads = np.array([c.gradient(task, st_.q) for c in st_.contacts])
    load = qs.grip.stiffness * (st_.q - cmd)
    np.testing.assert_allclose(st_.forces @ grads, load, atol=1e-6)
    # the balance's independent rows: grads span fewer directions than there are contacts
    u, sv, _ = np.linalg.svd(grads.T)
    rows = u[:, sv > 1e-9 * sv[0]].T
    oracle = minimize(lambda lam: lam @ lam, np.full(4, 1.0), jac=lambda lam: 2 * lam, method="SLSQP",
                      bounds=[(0, None)] * 4,
                      constraints=[{"type": "eq", "fun": lambda lam: rows @ (lam @ grads - load)}],
                      options={"ftol": 1e-14, "maxiter": 500})
    assert oracle.success
    np.testing.assert_allclose(st_.forces, oracle.x, atol=1e-4)
    nudged = qs.project(feat.q_assembled, q_cmd * (1 + 1e-13))
    np.testing.assert_allclose(nudged.forces, st_.forces, atol=1e-6)


def test_rank_deficient_assembled_state(task):
    """Assembled, the four contacts constrain only three directions (theta twice)."""
    qs = QuasiStaticContact(task)
    feat = task_features(task)
    st_ = qs.project(feat.q_assembled, feat.q_assembled - np.array([0, 0.003, 0, 0]))
    grads = np.array([c.gradient(task, st_.q) for c in st_.contacts])
    assert np.linalg.matrix_rank(grads, tol=1e-9) == 3
    assert frozenset(st_.contacts) == assembled_formation(task)
    assert st_.q[3] == pytest.approx(feat.q_assembled[3], abs=1e-12)


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(moves=st.lists(st.tuples(st.floats(-0.004, 0.004), st.floats(-0.006, 0.002), st.floats(-0.05, 0.05)),
                      min_size=1, max_size=6))
def test_projection_never_penetrates(task, moves):
    """Random pushes from a base-in-seat configuration never end inside a support."""
    qs = QuasiStaticContact(task)
    feat = task_features(task)
    q = feat.q_assembled.copy()
    for dy, dz, dth in moves:
        cmd = q + np.array([dy, dz, dth, 0.0])
        st_ = qs.project(q, cmd)
        q = st_.q
        assert clearance(task, q).max_depth.max() <= 1e-9
        for c, force in zip(st_.contacts, st_.forces):
            # contacts bearing more than a micronewton lie on their surface; others touch within
            # 1 um (the least-norm split of an indeterminate set may give a contact that touches
            # within that gap a share of round-off size: 6e-7 N at 0.8 um was seen)
            assert abs(c.phi(task, q)) <= (1e-9 if force > 1e-6 else qs.touch)


def test_operator_labels_drop_brief_states():
    t = np.arange(100) / 100.0
    states = ["free"] * 40 + ["a"] * 2 + ["b"] * 58
    lab = operator_labels(t, states, SensorModel(label_shift=0.0), np.random.default_rng(0))
    assert "a" not in lab and lab[0] == "free" and lab[-1] == "b"


def test_forces_that_cannot_balance_the_grip_are_an_error_not_a_silent_answer(task):
    """contact_forces on a contact that does not push against the load (a base vertex on the
    floor while the hand lifts): no non-negative force balances it, and saying so beats
    reporting a wrong wrench."""
    from pbd.errors import SimulationError

    qs = QuasiStaticContact(task)
    feat = task_features(task)
    floor = qs.catalogue.index[next(c for c in qs.catalogue.contacts if c.label == f"body.v0/{task.body.seat}.e"
                                    f"{task.support(task.body.seat).rebate_floor}")]
    q = np.array([feat.seat.centre, feat.seat.z_floor, 0.0, 0.0])
    with pytest.raises(SimulationError, match="cannot balance the grip"):
        qs.contact_forces(q, q + np.array([0.0, 0.003, 0.0, 0.0]), np.array([floor]))
