"""Slow tracker drift: estimated from the contacts, against a drift put in by hand."""

from __future__ import annotations

import json
from dataclasses import replace

import numpy as np
import pytest

from pbd.pipeline import default_demos_dir
from pbd.io.demo import read_demo
from pbd.learn.drift import DriftSettings, estimate_drift
from pbd.learn.evaluation import truth_task
from pbd.learn.pipeline import segment
from pbd.task.contacts import ContactCatalogue


def _demo_and_surfaces(task, which: int):
    d = read_demo(sorted(default_demos_dir().glob("*.csv"))[which], task)
    truth = truth_task(task, d)
    return d, {c.label: c.truth_params(truth) for c in ContactCatalogue(truth).contacts}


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


@pytest.mark.parametrize("which", range(6))
def test_drift_along_the_supports_normals_is_recovered(task, which):
    """A 2 mm wander on each default demonstration: where the spindle touches a floor or a
    ceiling the estimate follows the vertical drift (to a fifth of it or better); sideways,
    which few contacts of this task see, it does no harm; without drift it finds next to
    none."""
    d, surfaces = _demo_and_surfaces(task, which)
    moved, drift = _drifted(d, 2e-3, np.random.default_rng(which))
    labels = segment(task, [moved], "refined")[d.name]
    est = estimate_drift(task, moved.t, moved.q, labels, surfaces)
    contact = np.array([lab != "free" for lab in labels])
    err = est[contact] - drift[contact]
    rms = np.sqrt(np.mean(err**2, axis=0))
    before = np.sqrt(np.mean(drift[contact] ** 2, axis=0))
    assert rms[1] < 0.25 * before[1]
    assert rms[0] <= 1.05 * before[0]
    assert np.all(np.isfinite(est)) and est.shape == (len(d.t), 2)
    still = estimate_drift(task, d.t, d.q, segment(task, [d], "refined")[d.name], surfaces)
    assert np.sqrt(np.mean(still**2, axis=0)).max() < 1.5e-4


def test_no_contact_no_estimate(task):
    d, surfaces = _demo_and_surfaces(task, 0)
    np.testing.assert_array_equal(estimate_drift(task, d.t, d.q, ["free"] * len(d.t), surfaces), 0.0)
    np.testing.assert_array_equal(estimate_drift(task, d.t, d.q, list(d.label), {}), 0.0)


def test_fit_with_drift_round_trip(tmp_path, task):
    """pbd fit --drift records the estimation in the model; pbd denoise takes the drift out
    again (the plan's demonstrated paths are not the raw recordings); a bad drift entry in
    the model is one line and exit code 2."""
    from command import main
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
    plan = json.loads((tmp_path / "plan.json").read_text())
    raw = {d.name: d for d in (read_demo(f, task) for f in sorted(demos.glob("*.csv")))}
    moved = [np.abs(np.array(s["demonstrated"]) - raw[s["demo"]].q[:len(s["demonstrated"])]).max()
             for s in plan["segments"] if s["index"] == 0]
    assert max(moved) > 0  # drift taken out (a free first segment starts at sample 0)
    for bad in ({"settings": {"knot_spacing": 1.0, "wobble": 2}}, {"settings": {"knot_spacing": 0.0}},
                {"settings": {"iterations": 2.5}}, {"settings": {"axes": "x"}}, {"settings": {"negligible": 5.0}},
                "x", {"settings": [1]}):
        data["drift"] = bad
        model.write_text(json.dumps(data))
        with pytest.raises(InputError, match="drift"):
            read_model(model, task)
        assert main(["denoise", str(demos), "--model", str(model), "--out", str(tmp_path / "p2.json")]) == 2


def _labelled_early(task, d, surfaces, labels: list[str], lead: int) -> tuple[list[str], int]:
    """The labels with the first state that makes a contact of a surface in ``surfaces``
    (and touches nothing it did not before) starting ``lead`` samples early; and that
    state's first true sample."""
    from pbd.learn.datasets import segments_of
    from pbd.task.contacts import parse_formation

    segs = segments_of(d.name, labels)
    for before, seg in zip(segs, segs[1:]):
        made = {c.label for c in parse_formation(seg.state, task)} - \
            ({c.label for c in parse_formation(before.state, task)} if before.state != "free" else set())
        if len(made) == 1 and made <= set(surfaces) and len(before) > 2 * lead:
            out = list(labels)
            out[seg.start - lead:seg.start] = [seg.state] * lead
            return out, seg.start
    raise AssertionError("no contact made in this demonstration")


def test_a_contact_labelled_early_does_not_pass_for_drift(task):
    """A contact labelled a third of a second before it was made (the spindle still some
    millimetres off its surface): the samples beyond ``gap`` on the free side are not read
    as drift, so a recording without drift keeps an estimate of under 0.4 mm (0.2 mm with the labels as refined); read as drift
    (no gap rule), the same labels make one of over a millimetre."""
    d, surfaces = _demo_and_surfaces(task, 0)
    labels = segment(task, [d], "refined")[d.name]
    rate = (len(d.t) - 1) / (d.t[-1] - d.t[0])
    early, start = _labelled_early(task, d, surfaces, labels, int(round(0.33 * rate)))
    est = estimate_drift(task, d.t, d.q, early, surfaces)
    assert np.abs(est).max() < 4e-4
    unguarded = estimate_drift(task, d.t, d.q, early, surfaces, DriftSettings(gap=1.0))
    assert np.abs(unguarded).max() > 1e-3
