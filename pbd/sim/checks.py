"""Checks of simulated demonstrations against the task's geometry (ground truth only).

These read the ``true_*`` columns and are for evaluating the simulator, never for making a
decision in the pipeline.
"""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass

import numpy as np

from pbd.io.demo import Demonstration
from pbd.task.clearance import clearance
from pbd.task.contacts import ContactCatalogue, assembled_formation, formation_label, parse_formation
from pbd.task.geometry import TaskGeometry

#: tolerance [m] for recomputing formations of exact (noise-free) truth configurations
TRUTH_TOLERANCE = 1e-6


@dataclass(frozen=True)
class DemoTruthCheck:
    """max_penetration [m]; ends_assembled: the last true state is the seated formation
    (:func:`seated_formation`); agreement: fraction of samples whose truth state equals the
    formation recomputed from the geometry at TRUTH_TOLERANCE, and at the task's contact
    tolerance (``agreement_task_tol``); max_phi [m]: largest |phi| of a truth-labelled contact."""

    name: str
    samples: int
    duration: float
    max_penetration: float
    ends_assembled: bool
    agreement: float
    agreement_task_tol: float
    max_phi: float
    noise_fraction: float
    states: tuple[str, ...]


@dataclass(frozen=True)
class SetTruthCheck:
    demos: tuple[DemoTruthCheck, ...]
    surfaces: tuple[str, ...]  # distinct primitive contacts visited
    state_visits: dict[str, int]  # formation -> number of demonstrations visiting it

    def states_visited_by(self, k: int) -> list[str]:
        return sorted(s for s, n in self.state_visits.items() if n >= k)


def _runs(states: list[str]) -> list[str]:
    out: list[str] = []
    for s in states:
        if not out or out[-1] != s:
            out.append(s)
    return out


def seated_formation(task: TaskGeometry) -> str:
    """The formation a demonstration ends in when seated: the assembled formation, or where the
    spindle cannot stand upright seated, the tilted three-contact one of
    :func:`pbd.sim.features.tilted_seat`."""
    from pbd.sim.features import task_features

    feat = task_features(task)
    if not feat.lean:
        return formation_label(assembled_formation(task))
    return ContactCatalogue(task).formation(feat.q_assembled, TRUTH_TOLERANCE)


def check_demo(task: TaskGeometry, demo: Demonstration, catalogue: ContactCatalogue | None = None) -> DemoTruthCheck:
    """Truth checks of one simulated demonstration (needs its true_q and true_state)."""
    if demo.true_q is None or demo.true_state is None:
        raise ValueError(f"{demo.name}: no ground truth to check")
    cat = catalogue or ContactCatalogue(task)
    q = demo.true_q
    pen = float(clearance(task, q).max_depth.max())
    exact = cat.formations(q, TRUTH_TOLERANCE)
    loose = cat.formations(q)
    truth = list(demo.true_state)
    agree = float(np.mean([a == b for a, b in zip(exact, truth)]))
    agree_loose = float(np.mean([a == b for a, b in zip(loose, truth)]))
    max_phi = 0.0
    for state in set(truth):
        rows = np.flatnonzero(np.array(truth, dtype=object) == state)
        for contact in parse_formation(state, task):
            max_phi = max(max_phi, float(np.max(np.abs(contact.phi(task, q[rows])))))
    assembled = seated_formation(task)
    noise = float(np.mean(demo.true_noise)) if demo.true_noise is not None else 0.0
    return DemoTruthCheck(demo.name, len(q), float(demo.t[-1] - demo.t[0]), pen, truth[-1] == assembled,
                          agree, agree_loose, max_phi, noise, tuple(_runs(truth)))


def check_set(task: TaskGeometry, demos: list[Demonstration]) -> SetTruthCheck:
    cat = ContactCatalogue(task)
    checks = tuple(check_demo(task, d, cat) for d in demos)
    surfaces: set[str] = set()
    visits: Counter = Counter()
    for c in checks:
        for s in set(c.states):
            visits[s] += 1
            surfaces |= {p.label for p in parse_formation(s, task)}
    return SetTruthCheck(checks, tuple(sorted(surfaces)), dict(visits))
