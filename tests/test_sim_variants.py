"""The simulator's named variants (pbd.sim.variants): the physics each one claims, their files
through pbd's own writer and reader, and that a seed makes the same set.

A few short demonstrations per variant, made once for the module in two processes.
"""

from __future__ import annotations

import math
import subprocess
import sys
from concurrent.futures import ProcessPoolExecutor
from dataclasses import FrozenInstanceError

import numpy as np
import pytest

from conftest import ROOT

from command import main
from pbd.io.demo import read_demo, write_demo
from pbd.learn.evaluation import truth_task
from pbd.sim.checks import seated_formation
from pbd.sim.features import task_features
from pbd.sim.strategies import TIPPED_START, base_corner
from pbd.sim.variants import MISPLACED, MU, VARIANTS, assemble, variant_demo, variant_set
from pbd.task.contacts import ContactCatalogue, assembled_formation, formation_label, parse_formation
from pbd.task.geometry import load_task, rotation

THREE_CONTACTS = "body.v0/bottom.e4+head.v2/top.e2+top.v4/head.e1"

#: (variant, demonstrations) made for the module, seed 0
MADE = {"friction": 1, "bias": 1, "pivot": 2, "tipped": 1, "rate100_drift": 2, "offset_narrow": 2,
        "cad_misplaced": 1, "outside": 2, "outside_offset": 1}


#: demonstrations made besides: (variant, seed, index)
EXTRA = [("outside", 1, 0), ("offset_narrow", 0, 2)]


def _make(args):
    return variant_demo(*args)


@pytest.fixture(scope="module")
def made():
    """Every demonstration of the module, one job each, in two processes."""
    work = [(name, 0, i) for name, n in MADE.items() for i in range(n)] + EXTRA
    with ProcessPoolExecutor(max_workers=2) as pool:
        return dict(zip(work, pool.map(_make, work)))


@pytest.fixture(scope="module")
def sets(made):
    return {name: assemble(name, 0, [made[(name, 0, i)] for i in range(n)]) for name, n in MADE.items()}


@pytest.fixture(scope="module")
def default_demo1(task):
    """The default's demo1 (seed 0, index 0, the default configuration), simulated here rather
    than read from the embedded file: what a variant adds is compared bit for bit, and the
    embedded file was made on another BLAS kernel, whose last bits differ (it agrees with this
    to within a micrometre: tests/test_simulator.py)."""
    from pbd.sim.simulator import simulate_demo

    return simulate_demo(task, 0, 0, name="demo1")


def _free(demo) -> np.ndarray:
    return np.array([s == "free" for s in demo.true_state])


# --- the registry ---------------------------------------------------------------------------


def test_the_registry_names_every_variant_as_a_frozen_description():
    assert set(MADE) <= set(VARIANTS)
    for name, v in VARIANTS.items():
        assert v.name == name and v.description
        with pytest.raises(FrozenInstanceError):
            v.n_demos = 1  # type: ignore[misc]
    out = subprocess.run([sys.executable, str(ROOT / "tools" / "make_variant.py"), "--list"], capture_output=True,
                         text=True, cwd=ROOT, env={"PYTHONPATH": str(ROOT), "PATH": "/usr/bin:/bin"}, check=True)
    assert all(line.split()[0] in VARIANTS for line in out.stdout.splitlines())
    assert len(out.stdout.splitlines()) == len(VARIANTS)


# --- friction -------------------------------------------------------------------------------


def test_friction_forces_lie_within_the_cone_and_oppose_the_slip(sets):
    vs = sets["friction"]
    mu, speed = vs.variant.config.friction, vs.variant.config.slip_speed
    assert mu == MU
    loads = [x for row in vs.traces[0].loads for x in row]
    assert len(loads) > 500
    ft = np.array([x.tangential for x in loads])
    fn = np.array([x.normal_force for x in loads])
    slip = np.array([x.slip for x in loads])
    assert np.all(fn >= 0) and np.all(np.abs(ft) <= mu * fn * (1 + 1e-12))
    assert np.all(ft * slip <= 0)
    sliding = np.abs(slip) > 2 * speed
    assert sliding.sum() > 50  # the base slides along the floor in the swing
    assert np.all(np.abs(ft[sliding]) >= np.tanh(2.0) * mu * fn[sliding] * (1 - 1e-12))


def test_friction_is_all_that_the_friction_variant_adds_to_the_wrench(sets, default_demo1):
    """The same demonstration without friction is the embedded default's demo1: the difference of
    each support's wrench is the friction of its contacts, exactly, and the configuration is
    the same (the hand takes up the friction)."""
    vs = sets["friction"]
    d, trace, truth = vs.demos[0], vs.traces[0], vs.truth
    assert np.array_equal(d.true_q, default_demo1.true_q) and np.array_equal(d.q, default_demo1.q)
    for sup in truth.supports:
        expect = np.zeros((len(d.t), 3))
        for k, row in enumerate(trace.loads):
            for x in row:
                if x.contact.support == sup.name:
                    f = -x.tangential * x.tangent
                    arm = x.point - sup.sensor_origin
                    expect[k] += [f[0], f[1], arm[0] * f[1] - arm[1] * f[0]]
        got = np.column_stack([d.wrench[f"f_{sup.name}_y"] - default_demo1.wrench[f"f_{sup.name}_y"],
                               d.wrench[f"f_{sup.name}_z"] - default_demo1.wrench[f"f_{sup.name}_z"],
                               d.wrench[f"m_{sup.name}_x"] - default_demo1.wrench[f"m_{sup.name}_x"]])
        np.testing.assert_allclose(got, expect, atol=1e-9)
    # the base dragged along the seat floor drags the bottom support with it
    seat = truth.body.seat
    floor = [(k, x) for k, row in enumerate(trace.loads) for x in row
             if x.contact.part == "body" and x.contact.support == seat and abs(x.slip) > 2 * vs.variant.config.slip_speed]
    assert floor and all(np.sign(-x.tangential * x.tangent[0]) == np.sign(x.slip * x.tangent[0]) for _, x in floor)


# --- bias -----------------------------------------------------------------------------------


def test_sensor_bias_shows_as_a_nonzero_mean_wrench_in_free_space(sets, default_demo1):
    d = sets["bias"].demos[0]
    free = _free(d)
    assert free.sum() > 50
    for col, values in d.wrench.items():
        mean = abs(float(values[free].mean()))
        unbiased = abs(float(default_demo1.wrench[col][free].mean()))
        if col.startswith("f_"):
            assert mean > 0.3 and unbiased < 0.05, (col, mean, unbiased)
        else:
            assert mean > 0.03 and unbiased < 0.005, (col, mean, unbiased)
    # it is a bias and nothing else: the same demonstration without it is the default's demo1,
    # and the difference is an offset of 1-3 N (0.1-0.3 N*m) with a slow drift on it
    assert np.array_equal(d.q, default_demo1.q)
    for col, values in d.wrench.items():
        bias = values - default_demo1.wrench[col]
        size = 2.0 if col.startswith("f_") else 0.2
        assert 0.5 * size - 1e-12 <= abs(bias[0]) <= 1.5 * size + 1e-12
        assert np.abs(np.diff(bias)).max() < 0.1 * size  # slow: no step of a tenth of the offset


# --- teachers -------------------------------------------------------------------------------


def test_a_pivot_holds_the_base_corner_within_a_fraction_of_a_millimetre_while_theta_turns_tens_of_degrees(sets):
    vs = sets["pivot"]
    feat = task_features(vs.truth)
    seat = vs.truth.support(vs.truth.body.seat)
    for d, trace in zip(vs.demos, vs.traces):
        side = 1 if "right" in d.meta["strategy"] else -1
        corner = base_corner(feat, side)
        vi = int(np.flatnonzero(np.all(vs.truth.body.polygon.vertices == corner, axis=1))[0])
        (a, b), = [(a, b) for name, a, b in trace.phases if name == "pivot on the corner"]
        x = vs.truth.to_task(d.true_q[a:b], "body", corner[None, :])[:, 0, :]
        turned = np.rad2deg(np.ptp(d.true_q[a:b, 2]))
        assert turned >= 20.0, (d.name, turned)
        assert np.ptp(x, axis=0).max() <= 4e-4, (d.name, np.ptp(x, axis=0))
        on_floor = f"body.v{vi}/{seat.name}.e{seat.rebate_floor}"
        assert all(on_floor in s.split("+") for s in d.true_state[a:b])
        assert d.true_state[-1] == seated_formation(vs.truth)


def test_a_tipped_teacher_starts_past_horizontal_and_ends_seated(sets):
    for name in ("tipped", "outside"):
        d = sets[name].demos[0]
        assert TIPPED_START[0] <= abs(d.true_q[0, 2]) <= TIPPED_START[1], d.true_q[0]
        assert abs(d.q[0, 2]) > np.pi / 2 and abs(d.true_q[0, 2]) > np.pi / 2
        assert d.true_q[:, 2].min() < 0.1 < 1.5 < d.true_q[:, 2].max()  # it is tipped up, through 90 degrees
        assert d.true_state[-1] == formation_label(assembled_formation(sets[name].truth))


# --- tracker ----------------------------------------------------------------------------------


def test_the_outside_tracker_records_100_hz_with_its_noise_drift_and_outliers(sets):
    demos = sets["rate100_drift"].demos
    for d in demos:
        assert d.rate_hz == 100.0 and np.allclose(np.diff(d.t), 0.01)
    err = np.concatenate([d.q[:, :2] - d.true_q[:, :2] for d in demos])
    gross = np.linalg.norm(err, axis=1) > 0.004
    assert 1 <= gross.sum() <= 0.006 * len(err), gross.sum()
    for d in demos:
        e = d.q[:, :2] - d.true_q[:, :2]
        keep = np.linalg.norm(e, axis=1) <= 0.004
        slow = np.column_stack([np.convolve(e[:, j], np.ones(101) / 101, mode="same") for j in range(2)])[keep]
        fast = (e[keep] - slow)[60:-60]
        drift_rms = float(np.sqrt(np.mean(slow[60:-60] ** 2)))
        assert 0.4e-3 < drift_rms < 1.1e-3, drift_rms
        assert fast.std() == pytest.approx(0.0004, rel=0.15)


# --- holders --------------------------------------------------------------------------------


@pytest.mark.parametrize("name", ["offset_narrow", "outside_offset"])
def test_the_offset_narrow_demonstrations_truly_end_seated_tilted_on_three_contacts(sets, name):
    vs = sets[name]
    truth = vs.truth
    assert seated_formation(truth) == THREE_CONTACTS
    cat = ContactCatalogue(truth)
    for d, trace in zip(vs.demos, vs.traces):
        last = d.true_q[-1]
        assert d.true_state[-1] == THREE_CONTACTS, (d.name, d.meta["strategy"], d.true_state[-1])
        assert cat.formation(last, 1e-6) == THREE_CONTACTS  # recomputed from the geometry
        assert np.rad2deg(last[2]) > 1.0  # tilted, the head towards the cap on the left
        assert len(trace.contacts[-1]) == 3 and np.all(trace.forces[-1] > 0.05)  # all three bear load
        for c in parse_formation(THREE_CONTACTS, truth):
            assert abs(float(c.phi(truth, last))) <= 1e-9
        held = int(round(0.3 * d.rate_hz))
        assert set(d.true_state[-held:]) == {THREE_CONTACTS}


def test_the_misplaced_cad_differs_from_the_truth_by_exactly_the_stated_placement(sets, tmp_path):
    vs = sets["cad_misplaced"]
    cad, truth = vs.task, vs.truth
    seat = truth.support(truth.body.seat).polygon
    k = truth.support(truth.body.seat).rebate_floor
    pivot = 0.5 * (seat.vertices[k] + seat.vertices[(k + 1) % seat.n])
    assert MISPLACED.shift == (0.002, -0.0015) and MISPLACED.angle == pytest.approx(math.radians(0.8))
    r = rotation(math.radians(0.8))
    for s_cad, s_true in zip(cad.supports, truth.supports):
        expect = (s_true.polygon.vertices - pivot) @ r.T + pivot + np.array([0.002, -0.0015])
        np.testing.assert_allclose(s_cad.polygon.vertices, expect, rtol=0, atol=1e-15)
        np.testing.assert_allclose(s_cad.sensor_origin, (s_true.sensor_origin - pivot) @ r.T + pivot
                                   + np.array([0.002, -0.0015]), rtol=0, atol=1e-15)
    for part in ("body", "head"):
        assert np.array_equal(cad.part_polygon(part).vertices, truth.part_polygon(part).vertices)
    # the CAD file as the user gives it is that task; the demonstrations hold the real holder
    (tmp_path / "task.toml").write_text(vs.task_toml)
    given = load_task(tmp_path / "task.toml")
    for a, b in zip(given.supports, cad.supports):
        assert np.array_equal(a.polygon.vertices, b.polygon.vertices)
    real = truth_task(cad, vs.demos[0])
    for a, b in zip(real.supports, truth.supports):
        assert np.array_equal(a.polygon.vertices, b.polygon.vertices)


def test_outside_is_everything_at_once(sets):
    vs = sets["outside"]
    cfg = vs.variant.config
    assert vs.variant.cad == MISPLACED and cfg.friction == MU and cfg.rate_hz == 100.0
    assert cfg.sensors.position_noise == 0.0004 and cfg.sensors.drift_rms == 0.00075
    assert cfg.sensors.outlier_rate == 0.002 and cfg.sensors.force_bias > 0 and cfg.sensors.spike_gain > 0
    assert VARIANTS["outside"].n_demos == 4 and VARIANTS["outside_offset"].n_demos == 4
    styles = [d.meta["strategy"] for d in vs.demos]
    assert styles == ["tipped-pivot-left", "base-first-left"]
    assert any(abs(x.tangential) > 0.1 for row in vs.traces[0].loads for x in row)
    d = vs.demos[1]
    assert abs(float(d.wrench[f"f_{vs.truth.body.seat}_z"][_free(d)].mean())) > 0.3
    assert not np.allclose(vs.task.supports[0].polygon.vertices, vs.truth.supports[0].polygon.vertices)
    assert sets["outside_offset"].truth.name != vs.truth.name


# --- files and seeds ------------------------------------------------------------------------


def test_every_variants_files_round_trip_through_pbds_writer_and_reader(sets, tmp_path):
    for name, vs in sets.items():
        out = tmp_path / name
        out.mkdir()
        (out / "task.toml").write_text(vs.task_toml)
        task = load_task(out / "task.toml")
        for d in vs.demos:
            write_demo(d, out)
            back = read_demo(out / f"{d.name}.csv", task)
            assert np.array_equal(back.t, d.t) and np.array_equal(back.q, d.q)
            assert np.array_equal(back.true_q, d.true_q) and np.array_equal(back.true_noise, d.true_noise)
            assert back.label == d.label and back.true_state == d.true_state
            assert sorted(back.wrench) == sorted(d.wrench)
            assert all(np.array_equal(back.wrench[c], d.wrench[c]) for c in d.wrench)
            assert back.truth_geometry == d.truth_geometry and back.meta["variant"] == name
            assert back.rate_hz == d.rate_hz and back.seed == 0
    assert main(["validate", str(tmp_path / "outside_offset"), "--task",
                 str(tmp_path / "outside_offset" / "task.toml")]) == 0


def test_a_variant_set_is_the_same_for_the_same_seed_and_another_for_another(sets, made):
    again = variant_set("outside", 0, 1)  # the whole set-maker, in this process
    a, b = sets["outside"].demos[0], again.demos[0]
    assert np.array_equal(a.q, b.q) and np.array_equal(a.true_q, b.true_q) and a.label == b.label
    assert all(np.array_equal(a.wrench[c], b.wrench[c]) for c in a.wrench)
    assert again.task_toml == sets["outside"].task_toml and again.demos[0].meta == a.meta
    other = made[("outside", 1, 0)][0]
    assert not np.array_equal(other.true_q[: len(a)], a.true_q[: len(other)])


def test_the_offset_narrow_holder_seats_its_third_teacher_too(sets, made):
    """The head-first teacher (the third) swings the head under the face beside the cap: it
    slides in as the hand leans the spindle in, and ends on the three contacts too."""
    d = made[("offset_narrow", 0, 2)][0]
    assert d.meta["strategy"].startswith("head-first")
    assert d.true_state[-1] == THREE_CONTACTS
