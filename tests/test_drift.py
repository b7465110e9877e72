"""Slow tracker drift: estimated from the contacts, against a drift put in by hand."""

from __future__ import annotations

import json
from dataclasses import replace

import numpy as np
import pytest

from pbd.cli import default_demos_dir
from pbd.io.demo import read_demo
from pbd.learn.drift import DriftSettings, estimate_drift
from pbd.learn.evaluation import truth_task
from pbd.learn.pipeline import segment
from pbd.task.contacts import ContactCatalogue


@pytest.fixture(scope="module")
def demo_and_surfaces(task):
    d = read_demo(sorted(default_demos_dir().glob("*.csv"))[0], task)
    truth = truth_task(task, d)
    surfaces = {c.label: c.truth_params(truth) for c in ContactCatalogue(truth).contacts}
    return d, surfaces


def _drifted(d, amplitude: float, rng: np.random.Generator):
    """The demonstration as a drifting tracker would have recorded it: a slow wander of
    ``amplitude`` [m] in y and z on top of the tracker's white noise."""
    t = d.t - d.t[0]
    span = t[-1]
    phase = rng.uniform(0, 2 * np.pi, 2)
    drift = amplitude * np.column_stack([np.sin(2 * np.pi * t / (1.3 * span) + phase[0]),
                                         np.sin(2 * np.pi * t / (0.9 * span) + phase[1])])
    q = d.q.copy()
    q[:, :2] += drift
    return replace(d, q=q), drift


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_drift_along_the_supports_normals_is_recovered(task, demo_and_surfaces, seed):
    """A 2 mm wander: where the spindle touches a floor or a ceiling, the estimate follows
    the vertical drift to a fraction of it; sideways (which few contacts of this task see)
    it does no harm."""
    d, surfaces = demo_and_surfaces
    moved, drift = _drifted(d, 2e-3, np.random.default_rng(seed))
    labels = segment(task, [moved], "refined")[d.name]
    est = estimate_drift(task, moved.t, moved.q, labels, surfaces)
    contact = np.array([lab != "free" for lab in labels])
    err = est[contact] - drift[contact]
    rms = np.sqrt(np.mean(err**2, axis=0))
    before = np.sqrt(np.mean(drift[contact] ** 2, axis=0))
    assert rms[1] < 0.15 * before[1]
    assert rms[0] <= 1.05 * before[0]
    assert np.all(np.isfinite(est)) and est.shape == (len(d.t), 2)


def test_no_drift_is_estimated_as_next_to_none(task, demo_and_surfaces):
    d, surfaces = demo_and_surfaces
    labels = segment(task, [d], "refined")[d.name]
    est = estimate_drift(task, d.t, d.q, labels, surfaces)
    assert np.sqrt(np.mean(est**2, axis=0)).max() < 2e-4


def test_no_contact_no_estimate(task, demo_and_surfaces):
    d, surfaces = demo_and_surfaces
    np.testing.assert_array_equal(estimate_drift(task, d.t, d.q, ["free"] * len(d.t), surfaces), 0.0)
    np.testing.assert_array_equal(estimate_drift(task, d.t, d.q, list(d.label), {}), 0.0)


def test_fit_with_drift_round_trip(tmp_path, task):
    """pbd fit --drift records the estimation in the model; pbd denoise takes the same drift
    out (its report says so per demonstration in the log); a bad drift entry is one line."""
    from pbd.cli import main
    from pbd.errors import InputError
    from pbd.learn.model import read_model

    demos = tmp_path / "demos"
    demos.mkdir()
    for f in sorted(default_demos_dir().glob("*.csv"))[:3]:
        for src in (f, f.with_suffix(".json")):
            (demos / src.name).write_bytes(src.read_bytes())
    model = tmp_path / "model.json"
    assert main(["fit", str(demos), "--out", str(model), "--drift"]) == 0
    data = json.loads(model.read_text())
    assert data["drift"]["settings"]["knot_spacing"] == DriftSettings().knot_spacing
    assert set(data["drift"]["largest_mm"]) == {"demo1", "demo2", "demo3"}
    assert read_model(model, task).drift == DriftSettings()
    assert main(["denoise", str(demos), "--model", str(model), "--out", str(tmp_path / "plan.json")]) == 0
    data["drift"] = {"settings": {"knot_spacing": 1.0, "wobble": 2}}
    model.write_text(json.dumps(data))
    with pytest.raises(InputError, match="drift"):
        read_model(model, task)
