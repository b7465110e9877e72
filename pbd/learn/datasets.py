"""Data sets for regression: the points of every visited formation and of every primitive
C-surface (the union over the formations whose primitive set contains it).

Input is a per-sample formation labelling of each demonstration (from the operator's labels
refined by the force signal, or from automatic labelling); ``true_*`` columns are never read.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from pbd.errors import LabelError
from pbd.io.demo import Demonstration
from pbd.task.contacts import FREE, PrimitiveContact, parse_formation
from pbd.task.geometry import TaskGeometry


@dataclass(frozen=True)
class Segment:
    """One visit of a contact state: samples [start, stop) of demonstration ``demo``."""

    demo: str
    state: str
    start: int
    stop: int

    def __len__(self) -> int:
        return self.stop - self.start


def segments_of(demo_name: str, labels: list[str]) -> list[Segment]:
    """Runs of equal labels; unlabelled ('') runs are not segments."""
    out = []
    start = 0
    for k in range(1, len(labels) + 1):
        if k == len(labels) or labels[k] != labels[start]:
            if labels[start]:
                out.append(Segment(demo_name, labels[start], start, k))
            start = k
    return out


@dataclass
class SurfaceData:
    """Points (measured configurations (N, 4)) on one primitive C-surface, with where they came from."""

    contact: PrimitiveContact
    q: np.ndarray
    states: list[str] = field(default_factory=list)
    demos: list[str] = field(default_factory=list)

    @property
    def n_points(self) -> int:
        return len(self.q)


@dataclass
class DataSets:
    """formations: label -> (points (N, 4), visits, demos); surfaces: label -> SurfaceData."""

    formations: dict[str, tuple[np.ndarray, int, list[str]]]
    surfaces: dict[str, SurfaceData]
    segments: list[Segment]


def build_datasets(task: TaskGeometry, demos: list[Demonstration], labels: dict[str, list[str]],
                   trim: int = 2) -> DataSets:
    """Collect points per formation and per primitive surface.

    labels: demo name -> per-sample formation labels. ``trim`` samples are dropped at both ends
    of each segment: boundaries are uncertain by a sample or two, and a point on the wrong side
    of a boundary is a gross error for regression.
    """
    form_pts: dict[str, list[np.ndarray]] = {}
    form_visits: dict[str, int] = {}
    form_demos: dict[str, set[str]] = {}
    segments: list[Segment] = []
    for demo in demos:
        lab = labels[demo.name]
        for seg in segments_of(demo.name, lab):
            segments.append(seg)
            form_visits[seg.state] = form_visits.get(seg.state, 0) + 1
            form_demos.setdefault(seg.state, set()).add(demo.name)
            lo, hi = seg.start + trim, seg.stop - trim
            if hi > lo:
                form_pts.setdefault(seg.state, []).append(demo.q[lo:hi])
    formations = {}
    for state, visits in form_visits.items():
        pts = np.concatenate(form_pts[state]) if state in form_pts else np.zeros((0, 4))
        formations[state] = (pts, visits, sorted(form_demos[state]))
    surfaces: dict[str, SurfaceData] = {}
    for state, (pts, _, names) in formations.items():
        if state == FREE:
            continue
        try:
            prims = sorted(parse_formation(state, task))
        except LabelError:
            continue
        for c in prims:
            sd = surfaces.setdefault(c.label, SurfaceData(c, np.zeros((0, 4))))
            sd.q = np.concatenate([sd.q, pts])
            sd.states.append(state)
            sd.demos = sorted(set(sd.demos) | set(names))
    for sd in surfaces.values():
        sd.states.sort()
    return DataSets(formations, dict(sorted(surfaces.items())), segments)
