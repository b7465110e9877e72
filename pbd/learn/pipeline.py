"""Learning a C-space model from demonstrations: segmentation, data sets, regression.

:func:`learn` is what ``pbd fit`` runs. Ground truth, where the demonstrations carry it, is
used only by :func:`evaluate` to report errors, never by :func:`learn`.
"""

from __future__ import annotations

import logging
import sys
from dataclasses import dataclass, field, replace
from typing import TYPE_CHECKING, Callable

import numpy as np

from pbd.background import Background
from pbd.errors import InputError
from pbd.io.demo import Demonstration
from pbd.learn.bias import without_sensor_bias
from pbd.learn.datasets import DataSets, build_datasets
from pbd.learn.drift import DriftSettings, compensate, usable_surface
from pbd.learn.evaluation import parameter_errors, rigid_placement, truth_task
from pbd.learn.evidence import estimate_friction
from pbd.learn.segmentation import (
    RefineSettings,
    boundary_errors,
    labelling_accuracy,
    refine_labels,
)
from pbd.task.geometry import TaskGeometry

if TYPE_CHECKING:  # the fitting modules import scipy.optimize: only learning loads them (import_fitting)
    from pbd.learn.holder import HolderFit
    from pbd.learn.regression import FitSettings, SurfaceFit

log = logging.getLogger(__name__)

SEGMENTATIONS = ("refined", "labels", "auto")


@dataclass
class LearnResult:
    """labels: demo -> per-sample formation labels used; fits: the reported fits (from the holder
    model by default); independent: the per-surface fits, the paper's baseline, for comparison;
    holder: the holder fit (placement against the CAD, posterior), None for independent fits."""

    task: TaskGeometry
    segmentation: str
    labels: dict[str, list[str]]
    datasets: DataSets
    independent: dict[str, SurfaceFit]
    fits: dict[str, SurfaceFit]
    method: str
    evaluation: dict = field(default_factory=dict)
    drift: DriftSettings | None = None  # tracker drift taken out (None: not estimated)
    offsets: dict[str, np.ndarray] = field(default_factory=dict)  # demo -> (N, 2) drift [m]
    holder: HolderFit | None = None


def segment(task: TaskGeometry, demos: list[Demonstration], mode: str,
            progress: Callable[[str], None] | None = None) -> dict[str, list[str]]:
    """Per-sample formation labels of each demonstration.

    mode: "refined" (operator labels, changes moved to the force signal, the force sensors'
    bias taken out first: :mod:`pbd.learn.bias`), "labels" (operator labels as they are) or
    "auto" (no labels: nominal geometry and force).
    """
    if mode not in SEGMENTATIONS:
        raise InputError(f"segmentation must be one of {', '.join(SEGMENTATIONS)}, got {mode!r}")
    if mode == "auto":
        from pbd.learn.autolabel import auto_label_set

        # the holder's placement and the friction, from all demonstrations at once
        return auto_label_set(demos, task, progress=progress)[0]
    for d in demos:
        if d.label is None or not any(d.label):
            raise InputError(f"{d.name}: no 'label' column: use --segmentation auto")
    if mode == "labels":
        if progress:
            for d in demos:
                progress(f"segmented {d.name} (operator labels as given)")
        return {d.name: list(d.label) for d in demos}
    refine = RefineSettings()
    operator = {d.name: list(d.label) for d in demos}
    # the force sensors' bias, from where the labels say a support carries nothing
    demos = without_sensor_bias(task, demos, operator)
    # how much tangential force the contacts carry, from the operator's labels away from
    # their (coarse) change times; where they cannot tell, the default friction guess stands
    mu = estimate_friction(task, demos, operator, guard=refine.window)
    if mu is not None:
        refine = replace(refine, evidence=replace(refine.evidence, friction=mu))
    out = {}
    for d in demos:
        out[d.name] = refine_labels(d, task, refine)
        if progress:
            progress(f"segmented {d.name}")
    return out


def learn(task: TaskGeometry, demos: list[Demonstration], segmentation: str = "refined", joint: bool = True,
          settings: FitSettings | None = None, progress: Callable[[str], None] | None = None,
          drift: DriftSettings | None = None, labels: dict[str, list[str]] | None = None) -> LearnResult:
    """Segment, collect data sets and fit every primitive C-surface the demonstrations touch.

    joint: fit one holder model (:mod:`pbd.learn.holder`: the supports as one rigid part placed
    against the task's CAD, every feature with a small deviation, MAP with the task's ``cad``
    prior); else each surface alone (the paper's regression). The independent fits are made
    either way, as the baseline.
    drift: also estimate each demonstration's slow tracker drift from its contacts
    (:mod:`pbd.learn.drift`) and fit again without it, ``drift.rounds`` times, the holder fit's
    offset per contact and demonstration never below what the recordings showed before (the
    estimate's error is not known better; None: the recordings are taken as they are).
    labels: the segmentation made already (:func:`segment` in this mode; pbd.pipeline.fit
    makes it on the other core while this process loads the fitting modules), None: made
    here."""
    if not demos:
        raise InputError("no demonstrations to learn from")
    names = [d.name for d in demos]
    if len(set(names)) != len(names):
        raise InputError(f"two demonstrations share a name: {sorted(n for n in names if names.count(n) > 1)[0]}")
    if labels is None:
        # the segmentation (numpy alone) on the other core while this one loads the fitting
        # modules, where there is that to overlap (a fresh process: not a notebook, a test or
        # a tool that has fitted before); its progress messages are passed on when it is done
        with Background(segment_saying, task, demos, segmentation, parallel=not fitting_loaded()) as seg:
            import_fitting()
            labels, said = seg.result()
        for msg in said if progress else ():
            progress(msg)
    elif sorted(labels) != sorted(names):
        raise InputError(f"labels given for {sorted(labels)}, demonstrations {sorted(names)}")
    else:
        import_fitting()
    evidence = confident_labels(demos, labels) if segmentation == "refined" else labels
    ds, indep, holder, fits = _fit(task, demos, labels, evidence, joint, settings, progress)
    offsets: dict[str, np.ndarray] = {}
    # the series offsets the recordings showed: what an estimate of their drift leaves is not known better
    shown = holder.noise.offset_sd if holder is not None else 0.0
    for _ in range(drift.rounds if drift is not None else 0):
        # the drift of the original recordings against the latest fits, then fit again
        surfaces = {label: f.params for label, f in fits.items() if usable_surface(f.n_points, f.position_se)}
        fixed, offsets = compensate(task, demos, labels, surfaces, drift)
        ds, indep, holder, fits = _fit(task, fixed, labels, evidence, joint, settings, None, shown)
        if progress:
            largest = max((float(np.abs(o).max(initial=0.0)) for o in offsets.values()), default=0.0)
            progress(f"tracker drift taken out (largest {1e3 * largest:.2f} mm), fitted again")
    for f in fits.values():
        if not f.identified:
            log.info("surface %s is not identified (%s): later stages use the demonstrated path there",
                     f.contact.label, f.reason)
    res = LearnResult(task, segmentation, labels, ds, indep, fits, "holder" if joint else "independent",
                      drift=drift, offsets=offsets, holder=holder)
    res.evaluation = evaluate(res, demos)
    return res


def segment_saying(task: TaskGeometry, demos: list[Demonstration], mode: str) -> tuple[dict[str, list[str]], list[str]]:
    """:func:`segment`, and the progress messages it gave, in order."""
    said: list[str] = []
    return segment(task, demos, mode, said.append), said


def fitting_loaded() -> bool:
    """Whether the fitting modules (:func:`import_fitting`) are loaded already."""
    return "pbd.learn.holder" in sys.modules and "pbd.learn.regression" in sys.modules


def import_fitting() -> None:
    """Load the fitting modules (holder, regression: scipy.optimize, about 0.3 s)."""
    import pbd.learn.holder  # noqa: F401
    import pbd.learn.regression  # noqa: F401


def confident_labels(demos: list[Demonstration], labels: dict[str, list[str]]) -> dict[str, list[str]]:
    """The refined labels where the operator's agree with them, '' (no state) elsewhere: a
    sample whose state the operator and the force signal disagree on is evidence for neither
    surface. On the outside variant's seed 2 the holder fit from all refined labels turned the
    holder 2.45 deg from the truth (residual scale 0.89 mm); from the agreeing ones 0.21 deg
    (0.50 mm), with 88 % of the samples kept; elsewhere it changes the placement by less
    than its standard deviation."""
    by_name = {d.name: d for d in demos}
    return {name: [r if r == o else "" for r, o in zip(lab, by_name[name].label)] for name, lab in labels.items()}


def _fit(task: TaskGeometry, demos: list[Demonstration], labels: dict[str, list[str]],
         evidence: dict[str, list[str]], joint: bool, settings: FitSettings | None,
         progress: Callable[[str], None] | None, offset_floor: float = 0.0
         ) -> tuple[DataSets, dict[str, SurfaceFit], HolderFit | None, dict[str, SurfaceFit]]:
    """Data sets, independent fits (from ``labels``), the holder fit (None unless joint; from
    the samples ``evidence`` labels; its series offsets at least ``offset_floor`` [m] and the
    holder fit's own ``MIN_OFFSET_SD``, :func:`pbd.learn.holder.fit_holder`) and the reported
    fits."""
    from pbd.learn.holder import fit_holder, surface_fits
    from pbd.learn.regression import fit_independent

    ds = build_datasets(task, demos, labels)
    # the baseline's independent fits on the other core while this one fits the holder model
    # (which wants the same contacts: those of the data sets, in their order)
    with Background(fit_independent, ds.surfaces, task, settings, parallel=joint) as baseline:
        holder = fit_holder(task, demos, evidence, [sd.contact for sd in ds.surfaces.values()], settings,
                            offset_floor=offset_floor) if joint else None
        indep = baseline.result()
    if progress:
        progress(f"fitted {len(indep)} surfaces independently (the paper's baseline)")
    if holder is None:
        return ds, indep, None, indep
    fits = {label: f for label, f in surface_fits(holder).items() if label in indep}
    if progress:
        g, sd = holder.placement, holder.placement_sd
        progress(f"holder model fitted: placed ({1e3 * g[0]:+.2f} +- {1e3 * sd[0]:.2f}, {1e3 * g[1]:+.2f} +- "
                 f"{1e3 * sd[1]:.2f}) mm, {np.rad2deg(g[2]):+.3f} +- {np.rad2deg(sd[2]):.3f} deg against the CAD")
    return ds, indep, holder, fits


def evaluate(res: LearnResult, demos: list[Demonstration]) -> dict:
    """Errors against ground truth, where the demonstrations carry it (else empty)."""
    truth_demos = [d for d in demos if d.true_state is not None]
    out: dict = {}
    if truth_demos:
        errs = np.concatenate([boundary_errors(res.labels[d.name], d.true_state) for d in truth_demos])
        raw = [d for d in truth_demos if d.label is not None and any(d.label)]
        out["segmentation"] = {
            "mode": res.segmentation,
            "boundaries": int(len(errs)),
            "within_2_samples": float(np.mean(errs <= 2)) if len(errs) else float("nan"),
            "median_error_samples": float(np.median(errs)) if len(errs) else float("nan"),
            "sample_accuracy": float(np.mean(np.concatenate(
                [np.array(res.labels[d.name]) == np.array(d.true_state) for d in truth_demos]))),
            "operator_sample_accuracy": float(np.mean([labelling_accuracy(d.label, d.true_state) for d in raw]))
            if raw else float("nan"),
        }
    geo = next((truth_task(res.task, d) for d in demos if d.truth_geometry), None)
    if geo is not None:
        surf = {}
        for label, f in res.fits.items():
            truth = f.contact.truth_params(geo)
            v, a, b = parameter_errors(f.x, truth)
            vi, ai, bi = parameter_errors(res.independent[label].x, truth)
            surf[label] = {"truth": truth, "vertex_error": v, "normal_error": a, "offset_error": b,
                           "position_error": position_error(res, label, geo),
                           "independent": {"vertex_error": vi, "normal_error": ai, "offset_error": bi}}
        out["surfaces"] = surf
        if res.holder is not None:
            cad = np.vstack([s.polygon.vertices for s in res.task.supports])
            true = np.vstack([geo.support(s.name).polygon.vertices for s in res.task.supports])
            g = rigid_placement(cad, true, res.holder.model.c0)
            out["placement"] = {"true": g.tolist(), "error": (res.holder.placement - g).tolist(),
                                "sd": res.holder.placement_sd.tolist()}
    return out


def position_error(res: LearnResult, label: str, geo: TaskGeometry) -> float | None:
    """Largest difference [m] between the fitted and the true surface's phi over the
    configurations where the surface was touched (its data), None where there are none."""
    from pbd.task.contacts import surface_phi

    sd = res.datasets.surfaces.get(label)
    if sd is None or not len(sd.q):
        return None
    f = res.fits[label]
    c = f.contact
    fitted = surface_phi(c.type, c.part, f.params, sd.q, res.task)
    true = surface_phi(c.type, c.part, c.truth_params(geo), sd.q, geo)
    return float(np.max(np.abs(fitted - true)))
