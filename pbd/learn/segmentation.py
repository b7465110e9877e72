"""Segmentation of demonstrations into contact-state visits.

Two ways, neither reading a ``true_*`` column:

- **from the operator's labels** (:func:`refine_labels`): the annotated formations are right
  but their change times are coarse (off by a fraction of a second); each change is moved to
  where the force signal (and, more weakly, the nominal geometry) shows it, by aligning
  the samples to the labelled sequence of formations at least total cost.
- **automatically** (:mod:`pbd.learn.autolabel`), from a nominal geometry and the force signal.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from pbd.io.demo import Demonstration
from pbd.learn.datasets import segments_of
from pbd.learn.evidence import Evidence, EvidenceSettings
from pbd.task.contacts import parse_formation
from pbd.task.geometry import TaskGeometry


@dataclass(frozen=True)
class RefineSettings:
    """window [s]: how far from the coarse time a change may be (the operator's error plus a
    margin); impact_weight: reward per noise unit of wrench jump for entering a state whose
    new contacts strike a support there."""

    window: float = 0.35
    impact_weight: float = 8.0
    evidence: EvidenceSettings = EvidenceSettings()


def align_states(cost: np.ndarray, enter: np.ndarray | None = None) -> np.ndarray:
    """Monotone alignment of samples to an ordered list of states.

    cost: (N, M) cost of state i at sample k (inf where not allowed); enter: (N, M) extra
    cost of entering state i at sample k (e.g. a reward where an impact is seen). Returns
    the state index of each sample, non-decreasing by steps of one, starting at 0 and
    ending at M-1, with the least total cost (dynamic programming).
    """
    n, m = cost.shape
    enter = np.zeros((n, m)) if enter is None else enter
    acc = np.full(m, np.inf)
    acc[0] = cost[0, 0]
    back = np.zeros((n, m), dtype=bool)  # True: came from the previous state
    move = np.empty(m)
    for k in range(1, n):
        move[0] = np.inf  # state 0 has no previous state
        move[1:] = acc[:-1]
        move += enter[k]
        back[k] = move < acc
        acc = np.minimum(acc, move) + cost[k]
    path = np.empty(n, dtype=int)
    i = m - 1
    for k in range(n - 1, -1, -1):
        path[k] = i
        if k > 0 and back[k, i]:
            i -= 1
    return path


def refine_labels(demo: Demonstration, task: TaskGeometry, settings: RefineSettings | None = None,
                  evidence: Evidence | None = None) -> list[str]:
    """Per-sample labels with every change moved to where the evidence puts it.

    The operator's sequence of formations is kept; each change may move by up to
    ``window`` seconds. Samples are aligned to the sequence by least total cost
    (:class:`pbd.learn.evidence.Evidence`: the support wrenches must be what the formation's
    contacts can exert, and its contacts should touch under the nominal geometry).
    """
    cfg = settings or RefineSettings()
    if demo.label is None:
        raise ValueError(f"{demo.name}: no label column to refine")
    labels = list(demo.label)
    n = len(labels)
    segs = segments_of(demo.name, labels)
    if len(segs) < 2 or any(not lab for lab in labels):
        return labels
    ev = evidence or Evidence(task, demo, cfg.evidence)
    win = int(round(cfg.window * demo.rate_hz))
    m = len(segs)
    cost = np.full((n, m), np.inf)
    enter = np.zeros((n, m))
    for i, sg in enumerate(segs):
        lo = 0 if i == 0 else max(0, sg.start - win)
        hi = n if i == m - 1 else min(n, sg.stop + win)
        cost[lo:hi, i] = ev.cost(sg.state, lo, hi)
        if i > 0:
            # a contact that forms strikes its support: reward entering the state at a jump
            added = parse_formation(sg.state, task) - parse_formation(segs[i - 1].state, task)
            supports = {c.support for c in added}
            if supports:
                enter[:, i] = -cfg.impact_weight * np.max([ev.jump(s) for s in supports], axis=0)
    path = align_states(cost, enter)
    return [segs[i].state for i in path]


def boundary_errors(labels: list[str], truth: list[str]) -> np.ndarray:
    """For each change A -> B in ``labels`` at sample k, its distance in samples to the true
    transition (evaluation only): to the nearest true change out of A or into B. A brief
    state the operator did not mark (truth A -> X -> B, labelled A -> B) makes the true
    transition span a few samples; either end of it counts.
    """
    into: dict[str, list[int]] = {}
    out_of: dict[str, list[int]] = {}
    for k in range(1, len(truth)):
        if truth[k] != truth[k - 1]:
            into.setdefault(truth[k], []).append(k)
            out_of.setdefault(truth[k - 1], []).append(k)
    errs = []
    for k in range(1, len(labels)):
        if labels[k] != labels[k - 1] and labels[k] and labels[k - 1]:
            cands = into.get(labels[k], []) + out_of.get(labels[k - 1], [])
            errs.append(min((abs(k - j) for j in cands), default=len(labels)))
    return np.array(errs, dtype=int)


def labelling_accuracy(labels: list[str], truth: list[str]) -> float:
    """Fraction of samples whose label equals the true formation (evaluation only)."""
    return float(np.mean([a == b for a, b in zip(labels, truth)]))
