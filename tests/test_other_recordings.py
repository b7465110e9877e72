"""Learning and denoising on recordings unlike the embedded default: another sample rate
(97 Hz instead of 120 Hz) and rare tracker outliers, another seed. Nothing downstream of
the reader may depend on the simulator's own habits.

Slow tracker drift: with its estimation (`pbd fit --drift`) against without, on one drifting
set; what is left is in the README's limitations."""

from __future__ import annotations

import tempfile
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from conftest import quiet_learn

from pbd.pipeline import QUIET, simulate
from pbd.learn.autolabel import auto_label_set, mounted_wrong
from pbd.learn.evaluation import truth_task
from pbd.learn.model import read_model, write_model
from pbd.plan.planner import denoise
from pbd.sim.simulator import SimulatorConfig
from pbd.task.clearance import clearance


@pytest.fixture(scope="module")
def recordings():
    cfg = SimulatorConfig(rate_hz=97.0)
    cfg = replace(cfg, sensors=replace(cfg.sensors, outlier_rate=0.002))
    return simulate(None, 6, 7, cfg, 2, progress=QUIET)


@pytest.fixture(scope="module")
def learned(task, recordings):
    return quiet_learn(task, recordings)


def test_segmentation_at_another_rate_with_outliers(task, recordings, learned):
    seg = learned.evaluation["segmentation"]
    assert seg["within_2_samples"] >= 0.85 and seg["sample_accuracy"] >= 0.95
    labels, _ = auto_label_set(recordings, mounted_wrong(task, np.random.default_rng(3)))
    acc = np.mean(np.concatenate([np.array(labels[d.name]) == np.array(d.true_state) for d in recordings]))
    assert acc >= 0.93


def test_denoising_at_another_rate_with_outliers(task, recordings, learned):
    with tempfile.TemporaryDirectory() as tmp:
        model = read_model(write_model(learned, Path(tmp) / "m.json"), task)
    plan = denoise(task, model, recordings, learned.labels)
    truth = truth_task(task, recordings[0])
    pens = np.array([clearance(truth, s.derived).max_depth.max() for s in plan.segments])
    assert np.mean(pens <= 5e-4) >= 0.95
    assert clearance(truth, plan.command).max_depth.max() <= 6e-4
    lengths = [task.path_length(s.derived) / max(task.path_length(s.shown), 1e-12)
               for s in plan.segments if s.method == "roadmap"]
    assert np.median(lengths) < 1.0


@pytest.mark.slow
def test_drifting_tracker_with_and_without_the_drift_estimation(task):
    """A 2 mm random-walk drift, judged along every path at 0.5 mm spacing against the truth.
    The holder fit's noise model (an offset per contact and demonstration) keeps nearly every
    segment out of the true supports as recorded (the vertex-by-vertex planner of independent
    fits had half of them inside). Estimating the drift and taking it out (pbd fit --drift)
    keeps them free too (the README's limits say why it is not on by default); the command is
    within the 0.5 mm of the free criterion either way. With the drift taken out as without,
    the fit states its surfaces no better than the recordings showed them: the position error
    where touched is within 3 of its SD on all but one surface (the noise model of the
    compensated recordings alone saw no offsets and put 6 of 17 beyond, one at 7.4, and the
    planner, trusting those surfaces, had 46 of 51 segments free)."""
    from pbd.learn.drift import DriftSettings
    from pbd.learn.pipeline import learn
    from pbd.plan.verify import check_path

    cfg = SimulatorConfig()
    cfg = replace(cfg, sensors=replace(cfg.sensors, drift=0.002))
    demos = simulate(None, 6, 0, cfg, 2, progress=QUIET)
    truth = truth_task(task, demos[0])
    free, deep = [], []
    for drift in (None, DriftSettings()):
        res = learn(task, demos, "refined", drift=drift)
        ev = res.evaluation["surfaces"]
        ratio = [ev[k]["position_error"] / res.fits[k].position_se for k in ev
                 if res.fits[k].n_points and ev[k]["position_error"] is not None]
        assert len(ratio) >= 10 and sum(r > 3 for r in ratio) <= 1, sorted(ratio)
        with tempfile.TemporaryDirectory() as tmp:
            model = read_model(write_model(res, Path(tmp) / "m.json"), task)
        plan = denoise(task, model, demos, res.labels)
        free.append(np.mean([check_path(s.derived, task, truth).depth <= 5e-4 for s in plan.segments]))
        deep.append(check_path(plan.command, task, truth).depth)
    assert free[0] >= 0.9 and free[1] >= 0.95
    assert max(deep) <= 5e-4


def test_recordings_timed_in_seconds_since_1970_learn_exactly_what_they_learn_timed_from_zero(task):
    """A tracker that stamps its samples in Unix time (1.8e9 s, a resolution of 0.2 us left)
    describes the same demonstrations: the refined labels and every fitted surface are the
    same, bit for bit. (The sensor-bias estimate leaves out samples within 0.3 s of a label
    change; at 120 Hz, 36 samples are 0.3 s to the last bit, and before a tie margin the two
    time bases put some of them on different sides.)"""
    from pbd.io.demo import read_demo
    from pbd.pipeline import default_demos_dir

    demos = [read_demo(f, task) for f in sorted(default_demos_dir().glob("*.csv"))]
    unix = [replace(d, t=d.t + 1_797_500_000.123) for d in demos]
    assert any(np.any(np.diff(u.t) != np.diff(d.t)) for u, d in zip(unix, demos))  # the steps differ in their last bits
    a, b = quiet_learn(task, demos), quiet_learn(task, unix)
    assert a.labels == b.labels
    assert a.fits.keys() == b.fits.keys()
    for label, fit in a.fits.items():
        assert np.array_equal(fit.x, b.fits[label].x), label
