"""Denoising the demonstrations into one robot command (``pbd denoise``).

Every demonstrated segment is denoised on its C-surface (:mod:`pbd.plan.roadmap`), falling
back to the demonstrated path projected onto the surface where the surface is not usable or
the roadmap cannot connect its ends (``method`` says which). At the task level the best
sequence of states is chosen (:mod:`pbd.plan.taskgraph`) from ``free`` to the goal, the
formation the demonstrations end in (:func:`choose_goal`; the task file's assembled formation
is preferred where it is one of them), and the command chains one path per state of it,
planned on each state's roadmap from the arrival point to the departure point, even where
consecutive states were demonstrated in different demonstrations.

Every path is a polyline the robot follows edge by edge, so each is made to lie on its
C-surface along its edges, not only at its vertices: an edge that would cut a curved surface
is subdivided there and projected (:func:`pbd.plan.verify.onto_surface`, chord sag at most
0.05 mm), pushed out of the touched surfaces (:meth:`Planner.push_out`) and verified at points
at most 0.5 mm apart against the model's geometry (:meth:`Planner.refine`); a roadmap path
that still goes into a support gives way to the demonstrated one (``reason`` says so). What
is written to the plan file is what was verified.
"""

from __future__ import annotations

import json
import logging
import zlib
from dataclasses import dataclass, field
from functools import cached_property, partial
from pathlib import Path

import networkx as nx
import numpy as np
from scipy.spatial import cKDTree

from pbd.background import Background, Claims
from pbd.io.demo import Demonstration
from pbd.learn.datasets import Segment, segments_of
from pbd.learn.drift import usable_surface
from pbd.learn.model import CSpaceModel
from pbd.plan.csurface import CSurface
from pbd.plan.roadmap import LENGTH_RESOLUTION, Boundary, Roadmap, RoadmapSettings, build_roadmap
from pbd.plan.smoothing import jumps, smooth_track
from pbd.plan.taskgraph import best_sequence, candidate_sequences, transition_graph
from pbd.plan.standoff import grown_supports, stand_off
from pbd.plan.verify import PENETRATION, SPACING, PathCheck, check_path, densify_at, onto_surface
from pbd.task.clearance import max_penetration
from pbd.task.contacts import (
    ContactCatalogue,
    FREE,
    assembled_formation,
    formation_label,
    parse_contact,
    parse_formation,
)
from pbd.task.geometry import TaskGeometry
from pbd.task.planar import points_in_polygon

log = logging.getLogger(__name__)

FORMAT = "pbd-plan/1"


@dataclass(frozen=True)
class PlannerSettings:
    """usable_position [m]: a surface serves planning when three standard errors of its
    position where it was touched stay within this (2 mm: the bound the holder fit calls a
    surface's position identified by; a surface known to that is nearer the truth than a
    drifting tracker's recording of the same contact); min_points: and it has this many points;
    projection_reach [m]: how far (median over
    a segment, in the C-space metric) projecting demonstrated points onto a state's fitted
    surfaces may move them: further, and the fitted surfaces disagree with what was shown
    there (well-known primitives can still meet far from where they were touched), so the
    state is not planned on that surface; known_reach [m]: how far (C-space metric) from
    where a primitive surface was touched its equation is trusted to say that a path goes
    into the support; push_out_depth [m]: the deepest a path point may be inside such a
    surface and be pushed back onto it (deeper, the equation is not believed there);
    label_contradiction [m]: a segment whose points (smoothed) lie further than this, median,
    from the usable fitted surface of one of its labelled contacts (from one not usable,
    further than this beyond ``clearance_sigmas`` standard deviations of its position)
    contradicts its label (the contact was not there: a missed state, a wrong edge): it is
    refused, neither planned nor passed through at the task level; samples at either end of
    a segment that far from one of its contacts are not its state's (a label early or late,
    :meth:`Planner.span`); clearance_sigmas: where the model gives a surface's
    parameter covariance, how many standard deviations of its position (ModelSurface.position_sd)
    count as where it may be: a path keeps that far from a boundary surface wherever it exceeds
    ``clearance_above`` [m] (or follows the demonstration there), and a touched surface pushes a
    path out only where it is within ``usable_position`` (in place of ``known_reach``, which
    serves models without a covariance); the same number of standard errors sets how far a
    path stands off the fitted surfaces it moves on and the supports it passes
    (:mod:`pbd.plan.standoff`); sequences: how many demonstrated sequences of states to the
    goal (the least total state cost first) are chained into a command and compared by the
    command's own length from its first contact."""

    usable_position: float = 2e-3
    min_points: int = 20
    projection_reach: float = 3e-3
    known_reach: float = 1e-2
    push_out_depth: float = 3e-3
    label_contradiction: float = 3e-3
    clearance_sigmas: float = 3.0
    clearance_above: float = 1e-3
    sequences: int = 6
    roadmap: RoadmapSettings = RoadmapSettings()
    seed: int = 0


@dataclass
class PlanSegment:
    state: str
    demo: str
    index: int
    demonstrated: np.ndarray
    derived: np.ndarray
    method: str
    reason: str = ""
    start: int = 0  # samples [start, stop) of the demonstration
    stop: int = 0
    smoothed: np.ndarray | None = None  # the demonstrated path with the tracker noise taken out
    check: PathCheck | None = None  # ``derived`` verified along its length (Planner.refine)

    @property
    def shown(self) -> np.ndarray:
        """What the teacher did, as well as the recording tells: the smoothed path (the raw
        one where there is none)."""
        return self.demonstrated if self.smoothed is None else self.smoothed


@dataclass(frozen=True)
class RefusedSegment:
    """A demonstrated segment whose label the data contradict: not denoised."""

    state: str
    demo: str
    index: int
    start: int  # samples [start, stop) of the demonstration
    stop: int
    reason: str


@dataclass
class Plan:
    sequence: list[str]
    segments: list[PlanSegment]
    command: np.ndarray
    command_methods: list[str]
    info: dict = field(default_factory=dict)
    refused: list[RefusedSegment] = field(default_factory=list)
    goal: str = ""  # the formation the command ends in
    goal_source: str = ""  # why that one (one sentence)
    # the holder fit's geometry the command was verified against (Planner.geometry); None: the
    # task's nominal one (a model without a holder fit, or a plan read from its file)
    geometry: TaskGeometry | None = None


def _clearance(ms, task: TaskGeometry, sigmas: float, tolerance: float, q: np.ndarray) -> np.ndarray:
    """Distance [m] to keep from a model surface at q (N, 4): ``sigmas`` standard deviations
    of its position there where that exceeds ``tolerance`` [m], else 0."""
    need = sigmas * ms.position_sd(q, task)
    return np.where(need > tolerance, need, 0.0)


def _on_both(own: CSurface | None, one: CSurface) -> CSurface:
    """The surface on which a state's own contacts (None: not trusted) and one more hold."""
    return one if own is None else CSurface(own.task, own.contacts + one.contacts, own.params + one.params)


def _joined(*parts: str) -> str:
    """Reasons joined into one sentence, the empty ones left out."""
    return "; ".join(p for p in parts if p)


def _usable(model: CSpaceModel, label: str, cfg: PlannerSettings) -> bool:
    s = model.surfaces.get(label)
    return s is not None and usable_surface(s.n_points, s.position_se, cfg.min_points, cfg.usable_position)


def _formation_surface(task: TaskGeometry, state: str, params_of) -> CSurface:
    """A state's C-surface, each of its contacts' parameters from ``params_of(label)``."""
    contacts = tuple(sorted(parse_formation(state, task)))
    return CSurface(task, contacts, tuple(params_of(c.label) for c in contacts))


def _surface(task: TaskGeometry, model: CSpaceModel, state: str) -> CSurface:
    """A state's C-surface as fitted: where the model says its contacts are."""
    return _formation_surface(task, state, lambda label: model.surfaces[label].params)


class Planner:
    """Roadmaps of every visited state, built once, and planning on them."""

    def __init__(self, task: TaskGeometry, model: CSpaceModel, demos: list[Demonstration],
                 labels: dict[str, list[str]], settings: PlannerSettings | None = None):
        self.task, self.model = task, model
        self.cfg = settings or PlannerSettings()
        if model.drift is not None:
            # the model was fitted without the tracker's drift (pbd fit --drift): estimate it
            # again against the model's usable surfaces and plan on the recordings without it
            from pbd.learn.drift import compensate

            surfaces = {k: s.params for k, s in model.surfaces.items() if _usable(model, k, self.cfg)}
            demos, _ = compensate(task, demos, labels, surfaces, model.drift)
        self.demos = {d.name: d for d in demos}
        self.segments: list[Segment] = [s for d in demos for s in segments_of(d.name, labels[d.name])]
        self._smoothed: dict[str, np.ndarray] = {}
        self._delta_jumps: dict[str, np.ndarray] = {}  # see span
        self._spans: dict[Segment, tuple[int, int]] = {}  # see span
        self._label_distances: dict[Segment, list[tuple[str, np.ndarray, float]]] = {}  # see label_distances
        self.refused: dict[Segment, str] = {}
        for seg in self.segments:
            why = self.contradiction(seg)
            if why:
                self.refused[seg] = why
                log.warning("%s samples %d-%d, labelled %s: %s; segment not planned", seg.demo, seg.start,
                            seg.stop, seg.state, why)
        self.planned = [s for s in self.segments if s not in self.refused]
        self.graph = transition_graph(self.segments, self.refused)
        self.rmse = {k: float(s.rmse) for k, s in model.surfaces.items() if s.rmse is not None}
        self.roadmaps: dict[str, Roadmap | None] = {}
        self.reasons: dict[str, str] = {}
        self.consistency: dict[str, tuple[bool, str]] = {}
        self._planning_params: dict[str, dict] = {}
        self.command_parts: dict[tuple, tuple[np.ndarray, str, str]] = {}  # see command_part
        self._boundary_chains: dict[str, list[np.ndarray]] = {}  # see boundary_chains
        self._usable_parts: dict[str, CSurface | None] = {}  # see usable_part

    @cached_property
    def by_demo(self) -> dict[str, list[Segment]]:
        """Every demonstration's segments (refused ones included), in order."""
        out: dict[str, list[Segment]] = {}
        for seg in self.segments:
            out.setdefault(seg.demo, []).append(seg)
        return out

    def points(self, seg: Segment) -> np.ndarray:
        """The recorded configurations of a segment where it is in its state (:meth:`span`)."""
        a, b = self.span(seg)
        return self.demos[seg.demo].q[a:b]

    def span(self, seg: Segment) -> tuple[int, int]:
        """Samples [a, b) of a segment that are in its state: the longest stretch without a
        jump of the head's compression delta (:func:`pbd.plan.smoothing.jumps`), less the
        samples at its ends that lie further from a labelled contact than the data allow
        (:meth:`_label_ends`). The head springs in or out only where a head contact is made or
        lost, so a jump inside a labelled segment is a label early or late: the samples across
        it belong to the neighbouring state (on the default's seed 1, two samples of demo2 #7
        had the head sprung out, 9.4 mm off the labelled contact's surface)."""
        if seg not in self._spans:
            self._spans[seg] = self._label_ends(seg)
        return self._spans[seg]

    def _unjumped(self, seg: Segment) -> tuple[int, int]:
        """The longest stretch [a, b) of a segment's samples without a jump of delta."""
        if seg.demo not in self._delta_jumps:
            self._delta_jumps[seg.demo] = np.flatnonzero(jumps(self.demos[seg.demo].q)[:, 3]) + 1
        cut = self._delta_jumps[seg.demo]
        cut = cut[(cut > seg.start) & (cut < seg.stop)]
        if not len(cut):
            return seg.start, seg.stop
        edges = np.r_[seg.start, cut, seg.stop]
        k = int(np.argmax(np.diff(edges)))
        return int(edges[k]), int(edges[k + 1])

    def _label_ends(self, seg: Segment) -> tuple[int, int]:
        """The segment's stretch without a jump of delta (:meth:`_unjumped`) less its first and
        last samples (smoothed) that lie further from one of its labelled contacts than
        :meth:`label_tolerance` allows (:meth:`label_distances`): a label given early or late,
        those samples not yet (or no longer) in the state. Where every sample but one is that
        far the stretch is kept whole (the label is wrong throughout: :meth:`contradiction`)."""
        a, b = self._unjumped(seg)
        if seg.state == FREE or b - a < 2:
            return a, b
        far = np.zeros(b - a, dtype=bool)
        for _, away, allowed in self.label_distances(seg):
            far |= away > allowed
        near = np.flatnonzero(~far)
        if len(near) < 2:
            return a, b
        return a + int(near[0]), a + int(near[-1]) + 1

    def label_distances(self, seg: Segment) -> list[tuple[str, np.ndarray, float]]:
        """Per labelled contact of a segment that can be judged (:meth:`label_tolerance`), in
        label order: its label, the distance [m] of each sample (smoothed, over the stretch
        without a jump of delta, :meth:`_unjumped`) from its fitted surface, and the distance
        allowed. Once per segment: :meth:`contradiction` judges the median, :meth:`span` the
        ends."""
        if seg not in self._label_distances:
            a, b = self._unjumped(seg)
            sm = self._track(seg.demo)[a:b]
            out = []
            for c in sorted(parse_formation(seg.state, self.task)):
                allowed = self.label_tolerance(c.label, sm)
                if allowed is not None:
                    one = CSurface(self.task, (c,), (self.model.surfaces[c.label].params,))
                    out.append((c.label, np.abs(one.phi(sm)[:, 0]), allowed))
            self._label_distances[seg] = out
        return self._label_distances[seg]

    def label_tolerance(self, label: str, pts: np.ndarray) -> float | None:
        """How far [m] points pts (N, 4) said to hold a primitive contact may lie from its
        fitted surface before the data contradict that: ``label_contradiction`` for a usable
        surface, plus ``clearance_sigmas`` standard deviations of its position there (median)
        for one the model gives a covariance for; None for a contact that cannot be judged (no
        fitted surface, or neither)."""
        ms = self.model.surfaces.get(label)
        if ms is None:
            return None
        if _usable(self.model, label, self.cfg):
            return self.cfg.label_contradiction
        if ms.cov is None:
            return None
        known = self.cfg.clearance_sigmas * float(np.median(ms.position_sd(pts, self.task)))
        return self.cfg.label_contradiction + known

    def planning_params(self, label: str) -> dict:
        """The parameters (b, c, d, e, f) paths are planned on for a primitive contact: its
        fitted surface stood off to its free side by what its uncertainty asks (:func:`stand_off`,
        ``clearance_sigmas`` standard errors); the evidence tests (:meth:`contradiction`,
        :meth:`consistent_state`) use the fit as it is."""
        if label not in self._planning_params:
            # phi = ... - b: the offset b grows by the stand-off
            p = dict(self.model.surfaces[label].params)
            p["b"] = float(p["b"]) + self.contact_stand_off(label)
            self._planning_params[label] = p
        return self._planning_params[label]

    def surface(self, state: str) -> CSurface:
        """A state's C-surface as paths are planned on it (:meth:`planning_params`)."""
        return _formation_surface(self.task, state, self.planning_params)

    def smoothed(self, seg: Segment) -> np.ndarray:
        """A segment's configurations with the tracker noise taken out (smoothed over the
        whole demonstration, so that a short segment and its ends are as good as any)."""
        a, b = self.span(seg)
        return self._track(seg.demo)[a:b]

    def _track(self, demo: str) -> np.ndarray:
        """A demonstration's configurations, smoothed (:func:`pbd.plan.smoothing.smooth_track`)."""
        if demo not in self._smoothed:
            self._smoothed[demo] = smooth_track(self.demos[demo].q, keep_ends=False)
        return self._smoothed[demo]

    def ends(self, seg: Segment) -> tuple[np.ndarray, np.ndarray]:
        """First and last configuration of a segment, smoothed (:meth:`smoothed`)."""
        sm = self.smoothed(seg)
        return sm[0], sm[-1]

    def contradiction(self, seg: Segment) -> str:
        """Why the data contradict a segment's label ('' if they do not): one of its labelled
        contacts is further from where the segment was (median over its samples without a jump
        of delta, its label's ends not trimmed) than :meth:`label_tolerance` allows:
        ``label_contradiction`` beyond how far its fitted surface may be from the truth there
        (nothing for a usable surface, ``clearance_sigmas`` standard deviations of its position
        for one the model gives a covariance for: known to millimetres, not to be planned on,
        but enough to refute a label ten millimetres away). A contact whose surface has
        neither cannot be judged and is taken as labelled."""
        if seg.state == FREE:
            return ""
        for label, distances, allowed in self.label_distances(seg):  # its ends not trimmed
            away = float(np.median(distances))
            if away > allowed:
                known = allowed - self.cfg.label_contradiction
                sigmas = self.cfg.clearance_sigmas
                where = f", whose position is known to {1e3 * known:.1f} mm there ({sigmas:g} sigma)" if known else ""
                return (f"contact {label} is {1e3 * away:.1f} mm (median) from its fitted surface{where} "
                        f"(more than {1e3 * allowed:.1f} mm): the label contradicts the data")
        return ""

    def usable_state(self, state: str) -> tuple[bool, str]:
        bad = [c.label for c in sorted(parse_formation(state, self.task)) if not _usable(self.model, c.label, self.cfg)]
        if bad:
            return False, f"surface not usable for planning: {', '.join(bad)}"
        return True, ""

    def projection_move(self, surf: CSurface, pts: np.ndarray) -> float:
        """Median distance [m] (C-space metric) that projecting points onto a surface moves
        those that converge; inf if none does."""
        x, ok = surf.project(pts)
        moved = self.task.distance(x, pts)
        return float(np.median(moved[ok])) if ok.any() else np.inf

    def demonstrated_points(self, state: str) -> np.ndarray:
        """The recorded configurations (M, 4) of every segment of ``state`` in the transition
        graph, each within its span (:meth:`points`), stacked."""
        return np.vstack([self.points(sg) for sg in self.graph.nodes[state]["segments"]])

    def consistent_state(self, state: str) -> tuple[bool, str]:
        """Whether the state's fitted surfaces pass where it was demonstrated (within
        ``projection_reach``), over all its demonstrated segments."""
        if state in self.consistency:
            return self.consistency[state]
        if state not in self.graph.nodes:
            return False, "not demonstrated"
        moved = self.projection_move(_surface(self.task, self.model, state), self.demonstrated_points(state))
        out = (True, "")
        if moved > self.cfg.projection_reach:
            out = (False, f"its fitted surfaces meet {1e3 * moved:.1f} mm (median) from where it was "
                          f"demonstrated (more than {1e3 * self.cfg.projection_reach:.1f} mm)")
        self.consistency[state] = out
        return out

    def trusted(self, state: str) -> bool:
        """A contact state whose fitted surfaces serve planning: usable and consistent with
        where it was demonstrated (free space is not a surface)."""
        return state != FREE and self.usable_state(state)[0] and self.consistent_state(state)[0]

    def usable_part(self, state: str) -> CSurface | None:
        """The C-surface of a state's usable contacts alone, as paths are planned on them
        (:meth:`planning_params`), where it has some and that surface passes where the state
        was demonstrated (within ``projection_reach``, median, as :meth:`consistent_state`
        asks of the whole); else None. A demonstration followed on a state that is not trusted
        is put onto it: its drift off a floor the data place is taken out even where another of
        its contacts is not known well enough to plan on."""
        if state not in self._usable_parts:
            part = None
            if state != FREE and state in self.graph.nodes:
                usable = tuple(sorted(c for c in parse_formation(state, self.task)
                                      if _usable(self.model, c.label, self.cfg)))
                if usable:
                    surf = CSurface(self.task, usable, tuple(self.planning_params(c.label) for c in usable))
                    if self.projection_move(surf, self.demonstrated_points(state)) <= self.cfg.projection_reach:
                        part = surf
            self._usable_parts[state] = part
        return self._usable_parts[state]

    def boundary_chains(self, state: str) -> list[np.ndarray]:
        """Each demonstrated segment of ``state`` projected onto its surface, the points whose
        projection converged, where at least two did: the state as a boundary of the states
        with fewer contacts (their roadmaps' likely-free points are drawn next to it). Made
        once per state, with one projection of all its segments' points (each point's
        projection is its own, so the same as segment by segment)."""
        if state not in self._boundary_chains:
            segs = self.graph.nodes[state]["segments"]
            pts = [self.points(seg) for seg in segs]
            x, conv = self.surface(state).project(np.vstack(pts))
            cut = np.cumsum([len(p) for p in pts])[:-1]
            self._boundary_chains[state] = [xs[cs] for xs, cs in zip(np.split(x, cut), np.split(conv, cut))
                                            if cs.sum() >= 2]
        return self._boundary_chains[state]

    def roadmap(self, state: str) -> Roadmap | None:
        if state in self.roadmaps:
            return self.roadmaps[state]
        rm = None
        ok, why = self.usable_state(state)
        if ok:
            ok, why = self.consistent_state(state)
        if ok:
            prims = parse_formation(state, self.task)
            boundaries = []
            for other in self.graph.nodes:
                if other == state:
                    continue
                oprims = parse_formation(other, self.task)
                if prims < oprims and self.usable_state(other)[0]:
                    clean = self.boundary_chains(other)
                    if clean:
                        boundaries.append(Boundary(other, self.surface(other), clean))
            # smoothed over each whole demonstration, as the fallback and the via points are
            interior = [self.smoothed(s) for s in self.graph.nodes[state]["segments"]]
            try:
                # one random stream per state: the same plan whatever order states are visited in
                rng = np.random.default_rng([self.cfg.seed, zlib.crc32(state.encode())])
                rm = build_roadmap(self.task, self.surface(state), interior, boundaries,
                                   self.rmse, self.cfg.roadmap, rng, smoothed=True, clearance=self.clearances)
                if not boundaries:
                    why = "no boundary C-surface demonstrated: no likely-free region"
                elif rm.info["n_free"] == 0:
                    why = "no likely-free point inside the bounded region"
            except ValueError as exc:
                rm, why = None, str(exc)
        self.roadmaps[state] = rm
        self.reasons[state] = why
        return rm

    @cached_property
    def touched_surfaces(self) -> list[tuple[CSurface, tuple[float, float], cKDTree]]:
        """Every usable primitive surface of the model alone, with the stretch of its edge
        the demonstrations touched (along-edge coordinate [m]; 1st to 99th percentile, so
        that a few samples labelled across a corner do not carry it onto the neighbouring
        edge's free side) and a k-d tree of the configurations where they touched it (C-space
        metric): where a support is known to be."""
        out = []
        for label, ms in self.model.surfaces.items():
            if not _usable(self.model, label, self.cfg):
                continue
            c = parse_contact(label, self.task)
            pts = [self.points(sg) for sg in self.planned
                   if sg.state != FREE and c in parse_formation(sg.state, self.task)]
            if not pts:
                continue
            one = CSurface(self.task, (c,), (self.planning_params(label),))
            pts = np.vstack(pts)
            lo, hi = np.percentile(one.along(pts)[:, 0], [1.0, 99.0])
            out.append((one, (float(lo), float(hi)),
                        cKDTree(pts * self.task.metric_weights)))
        return out

    @cached_property
    def clearances(self) -> dict[str, object]:
        """For every surface whose parameter covariance the model gives, the distance [m] a
        path is to keep from it at configurations q (N, 4): ``clearance_sigmas`` standard
        deviations of its position there where that exceeds ``clearance_above``, else 0."""
        out = {}
        for label, ms in self.model.surfaces.items():
            if ms.cov is not None:
                out[label] = partial(_clearance, ms, self.task, self.cfg.clearance_sigmas, self.cfg.clearance_above)
        return out

    def known_at(self, label: str, q: np.ndarray, tree: cKDTree) -> np.ndarray:
        """Whether a touched surface's equation is known well enough at q (N, 4) to say a path
        is inside it: its position within ``usable_position`` (``clearance_sigmas`` standard
        deviations) where the model gives its covariance, else within ``known_reach`` (C-space
        metric) of where it was touched."""
        ms = self.model.surfaces[label]
        if ms.cov is not None:
            return self.cfg.clearance_sigmas * ms.position_sd(q, self.task) <= self.cfg.usable_position
        near = tree.query(q * self.task.metric_weights, distance_upper_bound=self.cfg.known_reach)[0]
        return np.isfinite(near)

    @cached_property
    def uncertain_surfaces(self) -> list[tuple[CSurface, tuple[float, float]]]:
        """Every surface with a covariance that the planned segments touched, alone, with the
        touched stretch of its edge (as :attr:`touched_surfaces`), usable or not: the ones a
        path must keep its distance from where their position is not known."""
        out = []
        for label in self.clearances:
            c = parse_contact(label, self.task)
            pts = [self.points(sg) for sg in self.planned
                   if sg.state != FREE and c in parse_formation(sg.state, self.task)]
            if not pts:
                continue
            one = CSurface(self.task, (c,), (self.model.surfaces[label].params,))
            lo, hi = np.percentile(one.along(np.vstack(pts))[:, 0], [1.0, 99.0])
            out.append((one, (float(lo), float(hi))))
        return out

    def approach(self, state: str, x: np.ndarray, exempt: frozenset = frozenset()) -> tuple[float, str, float]:
        """How much closer [m] the path x (N, 4), checked every ``SPACING``, comes to an
        uncertain surface than the clearance it needs there (:attr:`clearances`; within the
        touched stretch of its edge, on its free side or less than ``push_out_depth`` inside),
        which surface and the clearance [m] needed: (0, '', 0) if none. The state's own
        contacts and ``exempt`` ones (those the neighbouring states make: the path is meant
        to reach them) are not counted."""
        own = set(parse_formation(state, self.task)) if state != FREE else set()
        pts = densify_at(x, self.task, SPACING)[0]
        worst = (0.0, "", 0.0)
        for one, (lo, hi) in self.uncertain_surfaces:
            c = one.contacts[0]
            if c in own or c in exempt:
                continue
            phi = one.phi(pts)[:, 0]
            u = one.along(pts)[:, 0]
            near = np.flatnonzero((phi > -self.cfg.push_out_depth) & (u >= lo) & (u <= hi))
            if not len(near):
                continue
            need = self.clearances[c.label](pts[near])  # the costly test, only where it counts
            short = np.where(need > 0, need - phi[near], 0.0)
            k = int(np.argmax(short))
            if short[k] > worst[0]:
                worst = (float(short[k]), c.label, float(need[k]))
        return worst

    def push_out(self, state: str, x: np.ndarray) -> np.ndarray:
        """x (N, 4) with every point that is shallowly inside a touched surface (by more than
        a tenth of a millimetre, less than ``push_out_depth``, within the touched stretch
        of its edge and where its equation is known there, :meth:`known_at`, since a fitted
        equation is only known near its data) projected back onto it, and onto the surface
        the state's paths keep to (:meth:`own_surface`): the teacher's noise or a path's
        shortcut must not take the robot through a support the demonstrations showed."""
        x = np.array(x, dtype=float)
        own = set(parse_formation(state, self.task)) if state != FREE else set()
        surf = self.own_surface(state)
        for _ in range(2):  # a push out of one surface can go into another
            moved = False
            for one, (lo, hi), tree in self.touched_surfaces:
                if one.contacts[0] in own:
                    continue
                phi = one.phi(x)[:, 0]
                u = one.along(x)[:, 0]
                inside = (phi < -1e-4) & (phi > -self.cfg.push_out_depth) & (u >= lo) & (u <= hi)
                if inside.any():
                    inside[np.flatnonzero(inside)[~self.known_at(one.contacts[0].label, x[inside], tree)]] = False
                if not inside.any():
                    continue
                target = _on_both(surf, one)
                y, ok = target.project(x[inside])
                ok &= self.task.distance(y, x[inside]) <= 2 * self.cfg.push_out_depth  # a push, not a jump
                x[np.flatnonzero(inside)[ok]] = y[ok]
                moved = moved or bool(ok.any())
            if not moved:
                break
        return x

    @cached_property
    def untouched_stand_off(self) -> float:
        """Distance [m] a path keeps from a support edge of the model's fitted geometry that no
        demonstration touched (:func:`pbd.plan.standoff.stand_off` of the CAD's feature
        tolerance: its position is known no better than that)."""
        return stand_off(self.task.cad.feature_sd, self.cfg.clearance_sigmas)

    @cached_property
    def _model_catalogue(self) -> ContactCatalogue | None:
        """Every primitive contact of the model's fitted geometry with the supports grown by
        :attr:`untouched_stand_off` (None without a holder fit): a path is pushed out of these."""
        geo = self.model.geometry(self.task)
        return None if geo is None else ContactCatalogue(grown_supports(geo, self.untouched_stand_off))

    def contact_stand_off(self, label: str) -> float:
        """Distance [m] a path keeps from a primitive contact of the model's geometry: that of
        its fitted surface where the model has one (:meth:`planning_params`), else
        :attr:`untouched_stand_off`."""
        ms = self.model.surfaces.get(label)
        return self.untouched_stand_off if ms is None else stand_off(ms.position_se, self.cfg.clearance_sigmas)

    @cached_property
    def _slack(self) -> np.ndarray:
        """Per contact of the grown model geometry, how far [m] a point may be inside it and
        still be as far from the fitted support as that contact's stand-off."""
        return np.array([self.untouched_stand_off - self.contact_stand_off(c.label)
                         for c in self._model_catalogue.contacts])

    def stand_off_params(self, c) -> dict:
        """The surface a path is pushed onto out of a primitive contact ``c`` of the grown
        model geometry (:attr:`_model_catalogue`): the fitted one, stood off, where the model
        has it, else the grown geometry's own."""
        if c.label in self.model.surfaces:
            return self.planning_params(c.label)
        return c.truth_params(self._model_catalogue.task)

    @cached_property
    def _vertex_groups(self) -> dict[tuple[str, str, str, int], list[int]]:
        """The model catalogue's contacts by the vertex they press and the polygon it goes into:
        (type, vertex owner, other polygon's owner, vertex) -> catalogue columns."""
        groups: dict[tuple[str, str, str, int], list[int]] = {}
        for j, c in enumerate(self._model_catalogue.contacts):
            key = (c.part, c.support, c.vertex) if c.type == "VE" else (c.support, c.part, c.vertex)
            groups.setdefault((c.type,) + key, []).append(j)
        return groups

    @cached_property
    def _group_columns(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, list, np.ndarray]:
        """:attr:`_vertex_groups` as arrays, in its order: the catalogue columns group after
        group, where each group starts among them, each one's group, and per group the
        (type, vertex owner, other polygon's owner) of its inside test and its vertex."""
        groups = list(self._vertex_groups.items())
        sizes = [len(cols) for _, cols in groups]
        order = np.concatenate([np.asarray(cols, dtype=int) for _, cols in groups])
        starts = np.cumsum([0] + sizes[:-1])
        return (order, starts, np.repeat(np.arange(len(groups)), sizes), [key[:3] for key, _ in groups],
                np.array([key[3] for key, _ in groups], dtype=int))

    def deepest_contact(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Per point of x (N, 4), the primitive contact of the grown model geometry
        (:attr:`_model_catalogue`) that goes deepest into a solid (a vertex inside the other
        polygon, on the edge nearest it: catalogue index, -1 where nothing penetrates) and its
        depth [m]. Every vertex group at once: per group the nearest edge (the first of equals)
        and, over the groups, the first of the deepest."""
        cat = self._model_catalogue
        geo = cat.task
        order, starts, group, keys, vertices = self._group_columns
        dist = cat.segment_distances(x)[:, order]  # (N, C), group after group
        inside_of: dict[tuple[str, str, str], np.ndarray] = {}  # every vertex of an owner against a polygon, once
        for ctype, owner, other in dict.fromkeys(keys):
            if ctype == "VE":
                pts = geo.part_vertices(x, owner)
                inside_of[ctype, owner, other] = points_in_polygon(pts, geo.support(other).polygon.vertices)
            else:
                local = geo.to_part(x, other, geo.support(owner).polygon.vertices)
                inside_of[ctype, owner, other] = points_in_polygon(local, geo.part_polygon(other).vertices)
        inside = np.column_stack([inside_of[k][:, v] for k, v in zip(keys, vertices)])  # (N, G)
        # a vertex inside a polygon is as deep as its distance to the polygon's nearest edge
        near = np.minimum.reduceat(dist, starts, axis=1)  # (N, G)
        column = np.arange(dist.shape[1])
        first = np.minimum.reduceat(np.where(dist == near[:, group], column, dist.shape[1]), starts, axis=1)
        d = np.where(inside, near, 0.0)
        g = np.argmax(d, axis=1)
        rows = np.arange(len(x))
        deep = d[rows, g]
        found = deep > 0
        return np.where(found, order[first[rows, g]], -1), np.where(found, deep, 0.0)

    def push_out_of_model(self, state: str, x: np.ndarray, depth: float = 1e-4) -> np.ndarray:
        """x (N, 4) with every point that comes nearer a support of the model's fitted geometry
        (the holder fit knows every edge, touched or not) than its stand-off
        (:meth:`contact_stand_off`) by more than ``depth`` [m], but goes less than
        ``push_out_depth`` into it, projected onto the stood-off surface of the contact that
        goes deepest (:meth:`stand_off_params`), with the surface the state's paths keep to
        (:meth:`own_surface`; onto that surface alone where the two do not meet there; a
        projection that moves a point further than twice ``push_out_depth`` is not taken);
        twice, since a push out of one solid can go into another. A model without a holder fit
        leaves x as it is (its nominal geometry is not known to be where the supports are)."""
        x = np.array(x, dtype=float)
        if self._model_catalogue is None:
            return x
        cat = self._model_catalogue
        grown = self.untouched_stand_off
        own = self.own_surface(state)
        for _ in range(2):
            near = np.flatnonzero(max_penetration(cat.task, x) > depth)  # cheap: vertex depths only
            if not len(near):
                break
            found, deep = self.deepest_contact(x[near])
            slack = np.where(found >= 0, self._slack[found], 0.0)
            keep = (deep > slack + depth) & (deep < self.cfg.push_out_depth + grown)
            todo = near[keep]
            which = np.full(len(x), -1)
            which[todo] = found[keep]
            if not len(todo):
                break
            for j in np.unique(which[todo]):
                c = cat.contacts[j]
                if own is not None and c in own.contacts:
                    continue
                one = CSurface(self.task, (c,), (self.stand_off_params(c),))
                target = _on_both(own, one)
                idx = todo[which[todo] == j]
                y, ok = target.project(x[idx])
                if target is not one and not ok.all():
                    # not on the state's surfaces here (a via point the projection could not place):
                    # out of the solid comes first
                    y1, ok1 = one.project(x[idx])
                    y, ok = np.where(ok[:, None], y, y1), ok | ok1
                ok &= self.task.distance(y, x[idx]) <= 2 * self.cfg.push_out_depth  # a push, not a jump
                x[idx[ok]] = y[ok]
        return x

    @cached_property
    def geometry(self) -> TaskGeometry:
        """The geometry paths are verified against: the model's own where it carries one (the
        holder fit's polygons, :meth:`CSpaceModel.geometry`), else the task's nominal one."""
        return self.model.geometry(self.task) or self.task

    def own_surface(self, state: str) -> CSurface | None:
        """The surface paths on ``state`` keep to: its fitted C-surface where it is trusted
        (:meth:`trusted`), else that of its usable contacts alone (:meth:`usable_part`), else
        None."""
        return self.surface(state) if self.trusted(state) else self.usable_part(state)

    def refine(self, state: str, path: np.ndarray, onto: bool = True) -> tuple[np.ndarray, PathCheck]:
        """A path made to lie on its state's C-surface along every edge and kept out of the
        supports, and its verification.

        Every edge whose chord sags from the (trusted) surface is subdivided onto it
        (:func:`pbd.plan.verify.onto_surface`), the result pushed out of the touched
        surfaces it goes into (:meth:`push_out`; that moves vertices, so the two alternate
        until nothing moves, at most three times); then it is checked at points at most
        ``SPACING`` apart against :attr:`geometry`, and where an edge still goes deeper than
        ``PENETRATION`` its checked points become vertices, projected and pushed out again
        (twice at most). Returns the path and its :class:`PathCheck` (penetration of
        :attr:`geometry`, distance off the fitted surface). ``onto`` False: the path is only
        pushed out and checked, not put onto the state's surface; where the result still goes
        deeper than ``PENETRATION`` into :attr:`geometry` and deeper than the path as given (a
        segment labelled early or late: a push out of one support into another), the path is
        returned as given, unpushed."""
        surf = self.own_surface(state) if onto else None
        x = np.array(path, dtype=float)
        for _ in range(3):
            if surf is not None:
                x = onto_surface(x, surf, self.task)
            y = self.push_out(state, x)
            moved = not np.array_equal(x, y)
            x = y
            if not moved:
                break
        if surf is not None and moved:
            x = onto_surface(x, surf, self.task)
        x = self.push_out_of_model(state, x)
        check = check_path(x, self.task, self.geometry, surf, SPACING)
        for _ in range(2):
            if check.depth <= PENETRATION:
                break
            x = self._open_up(state, x, surf)
            check = check_path(x, self.task, self.geometry, surf, SPACING)
        if surf is None and check.depth > PENETRATION:
            given = np.array(path, dtype=float)
            before = check_path(given, self.task, self.geometry, None, SPACING)
            if before.depth < check.depth:
                return given, before
        return x, check

    def _open_up(self, state: str, x: np.ndarray, surf: CSurface | None) -> np.ndarray:
        """x with the edges that go deeper than ``PENETRATION`` into :attr:`geometry` replaced
        by their checked points (``SPACING`` apart), projected onto the state's surface and
        pushed out of the touched surfaces (:meth:`push_out`)."""
        pts, where = densify_at(x, self.task, SPACING)
        edge = np.minimum(np.floor(where).astype(int), len(x) - 2)
        bad = np.unique(edge[max_penetration(self.geometry, pts) > PENETRATION])
        vertex = where == np.round(where)
        keep = vertex | np.isin(edge, bad)
        y = pts[keep]
        inner = ~vertex[keep]
        if surf is not None and inner.any():
            on, ok = surf.project(y[inner])
            y[np.flatnonzero(inner)[ok]] = on[ok]
        return self.push_out_of_model(state, self.push_out(state, y))

    def judge(self, state: str, x: np.ndarray, check: PathCheck, exempt: frozenset) -> tuple[float, float, str]:
        """What is wrong with a refined path: its penetration of :attr:`geometry` beyond
        ``PENETRATION`` [m], how much closer [m] than the clearance it needs it comes to an
        uncertain surface (:meth:`approach`; below a tenth of a millimetre counts as none),
        and both in words ('' if nothing)."""
        said = []
        deep = max(check.depth - PENETRATION, 0.0)
        if deep > 0:
            said.append(f"goes {1e3 * check.depth:.2f} mm into the supports along its length "
                        f"(edge {check.depth_at:.2f}; model geometry)")
        short, label, need = self.approach(state, x, exempt)
        short = short if short > 1e-4 else 0.0
        if short > 0:
            said.append(f"comes within {1e3 * (need - short):.2f} mm of {label}, whose position is known only to "
                        f"{1e3 * need:.1f} mm ({self.cfg.clearance_sigmas:g} sigma) there")
        return deep, short, " and ".join(said)

    def finish(self, state: str, path: np.ndarray, method: str, reason: str, demonstrated: np.ndarray,
               neighbours: tuple[str | None, ...] = ()) -> tuple[np.ndarray, str, str, PathCheck]:
        """A planned path (from :meth:`plan_on`, its ends the via points) refined onto its
        surface and verified (:meth:`refine`). A roadmap path that still goes deeper than
        ``PENETRATION`` into :attr:`geometry` gives way to the demonstrated path between the
        same ends (refined the same way) where that goes less deep; one that comes nearer an
        uncertain surface than it may (:meth:`judge`; the contacts of the ``neighbours``
        states, which the path is to make at its ends, excepted) gives way to it unless that
        goes deeper: what the teacher showed there is evidence, a roadmap's shortcut near a
        surface the data do not place is not. A demonstrated path that, put onto its surfaces,
        goes deeper than ``push_out_depth`` is taken as recorded where that goes less deep
        (:meth:`_as_recorded`). ``reason`` says which and why. Returns (path, method, reason,
        check)."""
        exempt = frozenset().union(*(parse_formation(n, self.task) for n in neighbours if n and n != FREE))
        x, check = self.refine(state, path)
        deep, short, said = self.judge(state, x, check, exempt)
        if method != "roadmap" and check.depth > self.cfg.push_out_depth:
            return self._as_recorded(state, path, demonstrated, reason, x, check)
        if not said or method != "roadmap":
            return x, method, _joined(reason, said), check
        demo = self.fallback(state, demonstrated)
        demo = np.vstack([path[0], demo[1:-1], path[-1]]) if len(demo) > 2 else np.vstack([path[0], path[-1]])
        y, alt = self.refine(state, demo)
        if alt.depth > self.cfg.push_out_depth:
            y, _, _, alt = self._as_recorded(state, demo, demonstrated, "", y, alt)
        alt_deep, _, alt_said = self.judge(state, y, alt, exempt)
        if alt_deep < deep or (short > 0 and alt_deep <= deep):
            tail = f" (which itself {alt_said}, as demonstrated)" if alt_said else ""
            return y, "demonstrated", _joined(reason, f"the roadmap's path {said}: follows the demonstrated "
                                                      f"path{tail}"), alt
        return x, method, _joined(reason, f"the roadmap's path {said}; the demonstrated path goes deeper "
                                          f"({alt_said})"), check

    def _as_recorded(self, state: str, path: np.ndarray, demonstrated: np.ndarray, reason: str, x: np.ndarray,
                     check: PathCheck) -> tuple[np.ndarray, str, str, PathCheck]:
        """A demonstrated path that, put onto its state's surface, goes deeper than
        ``push_out_depth`` into :attr:`geometry` (part of the segment was not in that state: its
        label early or late, and the projection drags it through a support): the path as
        recorded (``demonstrated``, smoothed) between the same ends as ``path``, only pushed out
        of the supports, where that goes less deep. Returns (path, method, reason, check) as
        :meth:`finish` does."""
        inner = demonstrated[1:-1] if len(demonstrated) > 2 else np.zeros((0, 4))
        y, alt = self.refine(state, np.vstack([path[0], inner, path[-1]]), onto=False)
        if alt.depth >= check.depth:
            return x, "demonstrated", _joined(reason, f"goes {1e3 * check.depth:.2f} mm into the supports along "
                                                      f"its length (edge {check.depth_at:.2f}; model geometry)"), check
        return y, "demonstrated", _joined(reason, f"put onto its surfaces it went {1e3 * check.depth:.2f} mm into the "
                                                  f"supports: as recorded (smoothed), not projected"), alt

    def fallback(self, state: str, smooth: np.ndarray) -> np.ndarray:
        """The demonstrated path, its tracker noise smoothed out (:meth:`smoothed`: projecting
        onto the surface does not remove the noise along it, which can reach into a support
        the demonstration never touched), projected onto its C-surface; where that is not
        trusted, onto the surface of the state's usable contacts (:meth:`usable_part`), and as
        it is where there is none. Its callers push it back out of any touched surface it
        crosses (:meth:`push_out`) once its via points are in place."""
        surf = self.own_surface(state)
        if surf is None:
            return smooth
        x, ok = surf.project(smooth)
        return np.where(ok[:, None], x, smooth)

    def plan_on(self, state: str, start: np.ndarray, goal: np.ndarray, demonstrated: np.ndarray) -> tuple[np.ndarray, str, str]:
        """Path on a state's C-surface from start to goal: (path, method, reason).
        demonstrated: the segment's smoothed configurations, the fallback."""
        rm = self.roadmap(state)
        # without likely-free points the roadmap is still its interior chains joined where
        # demonstrations of the state come close (or one comes back near itself): a path may
        # cross from one to another, or cut a loop short
        if rm is not None and (rm.info["n_free"] > 0 or rm.info["n_joins"] > 0):
            surf = rm.surface
            (s, g), ok = surf.project(np.vstack([start, goal]))
            path = rm.shortest(s, g) if ok.all() else None
            if path is not None:
                return path, "roadmap", ""
            reason = "the roadmap does not connect the arrival and departure points"
        else:
            reason = self.reasons.get(state, "")
        return self.fallback(state, demonstrated), "demonstrated", reason

    def via_target(self, state: str, neighbour: str | None) -> str | None:
        """The formation whose (trusted) C-surface :meth:`via_point` puts a segment's end on
        where ``state`` meets ``neighbour``: the neighbour where it has every contact of
        ``state`` and more, else ``state``; None where the one tried is not trusted."""
        targets = [state]
        if neighbour is not None and parse_formation(state, self.task) < parse_formation(neighbour, self.task):
            targets.insert(0, neighbour)
        return next((t for t in targets if self.trusted(t)), None)

    def hands_over_on(self, state: str, after: str) -> bool:
        """Whether the via point where ``state`` gives way to ``after`` (:meth:`via_point` of
        ``after``'s first configuration) lies on ``state``'s C-surface: it is put on a
        formation with every contact of ``state``. Where not (a contact made as another is
        lost, the head springing from one edge to the next, or ``state`` not trusted), that
        point belongs to ``after`` and the edge into it to neither state."""
        target = self.via_target(after, state)
        return target is not None and parse_formation(state, self.task) <= parse_formation(target, self.task)

    def via_point(self, p: np.ndarray, state: str, neighbour: str | None) -> np.ndarray:
        """A segment's end, projected onto its surface and, where the neighbouring state is
        one of its boundaries, onto that boundary as well (where the contact changes); where
        neither is trusted, onto the surface of the state's usable contacts
        (:meth:`usable_part`), and as it is where there is none."""
        target = self.via_target(state, neighbour)
        if target is None:
            part = self.usable_part(state)
            if part is None:
                return p
            x, ok = part.project(p)
            return x[0] if ok[0] else p
        # no per-point reach test: the last sample of a state can already be across a fast
        # change (the head springing out), and belongs on this state's surface all the same
        x, ok = self.surface(target).project(p)
        return x[0] if ok[0] else p

    def denoise_all(self, parallel: bool = True) -> list[PlanSegment]:
        """Every planned segment denoised (:meth:`denoise_segment`), in the demonstrations'
        order. This process and a forked child (:class:`pbd.background.Background`;
        ``parallel`` False: all here) take the states in turn, heaviest first
        (:func:`heaviest_first`, :class:`pbd.background.Claims`), each the next one as it is
        free; the child sends back its segments and the roadmaps it built (:meth:`adopt`). A
        state's segments and roadmap depend on that state alone, so the plan is the same
        whoever planned which, bit for bit; a state no process finished (a child that failed)
        is planned here."""
        jobs = self.planning_jobs()
        by_state: dict[str, list] = {}
        for job in jobs:
            by_state.setdefault(job[2].state, []).append(job)
        groups = [by_state[st] for st in heaviest_first(jobs, lambda job: len(job[2]))]
        claims = Claims(shared=parallel)
        with Background(self._denoise_claimed, groups, claims, parallel=parallel) as other:
            done = self._denoise_claimed(groups, claims)[0]
            found, built = other.result()
        self.adopt(built)
        done.update(found)
        rest = [job for job in jobs if (job[0], job[1]) not in done]
        if rest:
            done.update(self._denoise_states(rest)[0])
        return [done[(demo, i)] for demo, i, _ in jobs]

    def _denoise_claimed(self, groups: list[list[tuple[str, int, Segment]]], claims: Claims
                         ) -> tuple[dict[tuple[str, int], PlanSegment], dict[str, tuple]]:
        """The groups of jobs (one state's each) this process claims (``claims``), one at a
        time until none is left, their segments denoised (:meth:`_denoise_states`)."""
        done: dict[tuple[str, int], PlanSegment] = {}
        built: dict[str, tuple] = {}
        while (k := claims.take()) < len(groups):
            found, made = self._denoise_states(groups[k])
            done.update(found)
            built.update(made)
        return done, built

    def planning_jobs(self) -> list[tuple[str, int, Segment]]:
        """(demonstration, index, segment) of every segment that is planned, in order."""
        return [(demo, i, seg) for demo, segs in self.by_demo.items() for i, seg in enumerate(segs)
                if seg not in self.refused]

    def _denoise_states(self, jobs: list[tuple[str, int, Segment]]
                        ) -> tuple[dict[tuple[str, int], PlanSegment], dict[str, tuple]]:
        """The jobs' segments denoised, by (demonstration, index), and what was built on the
        way for their states (:meth:`built`)."""
        done = {(demo, i): self.denoise_segment(demo, i) for demo, i, _ in jobs}
        return done, self.built({seg.state for _, _, seg in jobs})

    def built(self, states: set[str]) -> dict[str, tuple]:
        """Per state, what planning on it built and another process can take over
        (:meth:`adopt`): (roadmap, the reason it has none or is limited, consistency)."""
        return {st: (self.roadmaps[st], self.reasons[st], self.consistency.get(st))
                for st in states if st in self.roadmaps}

    def adopt(self, built: dict[str, tuple]) -> None:
        """Take over roadmaps built elsewhere (:meth:`built`) for states not yet built here."""
        for st, (rm, why, consistent) in built.items():
            if st not in self.roadmaps:
                self.roadmaps[st], self.reasons[st] = rm, why
                if consistent is not None:
                    self.consistency.setdefault(st, consistent)

    def denoise_segment(self, demo: str, i: int) -> PlanSegment:
        """One demonstrated segment denoised: its ends made via points (:meth:`via_point`,
        on the neighbouring state's surface where the contact changes), planned between
        them (:meth:`plan_on`), refined and verified (:meth:`finish`)."""
        segs = self.by_demo[demo]
        seg = segs[i]
        # a refused neighbour's label is not believed: no contact to meet there
        prev = segs[i - 1].state if i > 0 and segs[i - 1] not in self.refused else None
        nxt = segs[i + 1].state if i + 1 < len(segs) and segs[i + 1] not in self.refused else None
        first, last = self.ends(seg)
        start = self.via_point(first, seg.state, prev)
        goal = self.via_point(last, seg.state, nxt)
        path, method, reason = self.plan_on(seg.state, start, goal, self.smoothed(seg))
        if method != "roadmap":
            path = np.vstack([start, path[1:-1], goal]) if len(path) > 2 else np.vstack([start, goal])
        path, method, reason, check = self.finish(seg.state, path, method, reason, self.smoothed(seg),
                                                  (prev, nxt))
        return PlanSegment(seg.state, demo, i, self.points(seg), path, method, reason, seg.start, seg.stop,
                           self.smoothed(seg), check)


def heaviest_first(jobs: list, weight) -> list[str]:
    """The states of the jobs (each with its segment third), heaviest first: by the total
    ``weight(job)`` (e.g. samples) of their jobs, ties by name."""
    load: dict[str, float] = {}
    for job in jobs:
        load[job[2].state] = load.get(job[2].state, 0.0) + weight(job)
    return sorted(load, key=lambda st: (-load[st], st))


def denoise(task: TaskGeometry, model: CSpaceModel, demos: list[Demonstration], labels: dict[str, list[str]],
            settings: PlannerSettings | None = None) -> Plan:
    """Denoise every segment, choose the best state sequence and chain the robot command.

    If the model was fitted without the tracker's drift (``pbd fit --drift``), the planner
    takes it out of the recordings first (:class:`Planner`)."""
    pl = Planner(task, model, demos, labels, settings)
    segs = pl.denoise_all()
    lengths: dict[str, list[float]] = {}
    for s in segs:
        lengths.setdefault(s.state, []).append(task.path_length(s.derived))

    def cost(st: str) -> float:
        return min(lengths.get(st, [np.inf]))

    goal, source, best = choose_goal(pl, cost)
    options = chained_options(pl, best, candidate_sequences(pl.graph, goal, cost, pl.cfg.sequences), cost)
    # the command that passes its own check, shortest from its first contact (the way there
    # through free space starts wherever the robot is); equal ones in the order of their
    # states' costs
    cmd = min(options, key=lambda c: (c.verified.depth > PENETRATION, _resolved(c.contact_length)))
    if cmd.sequence != best:
        log.info("command: %s, %.1f mm from first contact (the states' least costs chose %s)",
                 " -> ".join(cmd.sequence), 1e3 * cmd.contact_length, " -> ".join(best))
    if cmd.verified.depth > PENETRATION:
        log.warning("the command goes %.2f mm into the supports (model geometry) at its edge %.2f",
                    1e3 * cmd.verified.depth, cmd.verified.depth_at)
    seq, parts = cmd.sequence, cmd.parts
    info = {"roadmaps": {st: (rm.info if rm is not None else None) for st, rm in pl.roadmaps.items()},
            "reasons": pl.reasons, "parts": parts, "part_reasons": cmd.reasons, "verified": cmd.verified,
            "goal": f"goal {goal} ({source})", "uncertainty": used_uncertainty(task, model, seq, parts),
            "sequences_compared": [(c.sequence, c.contact_length, c.verified.depth) for c in options]}
    by_demo = pl.by_demo
    index = {sg: i for segs_ in by_demo.values() for i, sg in enumerate(segs_)}
    refused = [RefusedSegment(sg.state, sg.demo, index[sg], sg.start, sg.stop, why) for sg, why in pl.refused.items()]
    fitted = None if pl.geometry is task else pl.geometry
    return Plan(seq, segs, np.vstack(parts), cmd.methods, info, refused, goal, source, fitted)


def chained_options(pl: Planner, best: list[str], candidates: list[list[str]], cost,
                    parallel: bool = True) -> list[Command]:
    """The commands worth comparing: along ``best`` first, then along each other candidate
    sequence (in their order) whose states' least derived lengths (``cost``, [m]) sum to less
    than the shortest command so far: they are what a command along it would cost if it could
    use each state's shortest segment, so one that cannot beat the shortest so far even so is
    not chained. The first other candidate is chained in a forked child
    (:class:`pbd.background.Background`; ``parallel`` False: here, when it passes) beside
    ``best`` and kept only if it passes that test: chaining depends on the planner and the
    sequence alone, so the commands are the same either way, bit for bit."""
    others = [seq for seq in candidates if seq != best]
    with Background(chain_command, pl, (others or [best])[0], parallel=parallel and bool(others)) as ahead:
        options = [chain_command(pl, best)]
        for k, seq in enumerate(others):
            if _contact_cost(seq, cost) < min(c.contact_length for c in options):
                options.append(ahead.result() if k == 0 else chain_command(pl, seq))
    return options


def first_contact(sequence: list[str]) -> int:
    """Index of a sequence's first contact state (its length if it has none)."""
    return next((k for k, st in enumerate(sequence) if st != FREE), len(sequence))


def _contact_cost(seq: list[str], cost) -> float:
    """The sum [m] of ``cost`` over a sequence's states from its first contact state on."""
    return float(sum(cost(st) for st in seq[first_contact(seq):]))


def _resolved(length: float) -> float:
    """A length [m] at the roadmap's resolution, so that ways equal to round-off tie."""
    return round(length / LENGTH_RESOLUTION) * LENGTH_RESOLUTION


@dataclass
class Command:
    """The robot's path along one sequence of states: per state, the demonstrated segment it
    follows, its path, how that was made and why; and its check along its whole length
    against the planner's geometry."""

    sequence: list[str]
    used: list[Segment]
    parts: list[np.ndarray]
    methods: list[str]
    reasons: list[str]
    verified: PathCheck
    contact_length: float  # [m, C-space metric] from the first contact state to the end


def followed_segments(pl: Planner, seq: list[str]) -> list[Segment]:
    """Which demonstrated segment of each state of ``seq`` the command follows: the
    transitions are taken from one demonstration for as long as it follows the sequence (so
    that a state the roadmap cannot cross is crossed as that demonstration did), from another
    where not."""
    chosen: list[tuple[str, int]] = []
    for a, b in zip(seq[:-1], seq[1:]):
        examples = pl.graph.edges[a, b]["examples"]
        pick = examples[0]
        if chosen:
            same = [e for e in examples if (e[0], e[1]) == chosen[-1]]
            pick = same[0] if same else pick
        if not chosen:
            chosen.append((pick[0], pick[1]))
        elif (pick[0], pick[1]) != chosen[-1]:
            log.debug("command: %s is reached from a different demonstration (%s) than it was left", b, pick[0])
        chosen.append((pick[0], pick[2]))
    return [pl.by_demo[d][j] for d, j in chosen]


def command_part(pl: Planner, state: str, start: np.ndarray, goal: np.ndarray, used: Segment,
                 around: tuple[str | None, str | None], own_end: bool = False) -> tuple[np.ndarray, str, str]:
    """The command's path on one state between two via points (:meth:`Planner.plan_on`,
    refined and verified by :meth:`Planner.finish`), the demonstrated segment ``used`` its
    fallback, ``around`` the states before and after: (path, method, reason). ``own_end``: a
    path that follows the demonstration ends where ``used`` does, not at ``goal`` (see
    :func:`hand_over_edges`); the edge into ``goal`` is then the hand-over between the parts,
    as after a roadmap's path, which ends on its surface. Kept per planner, since candidate
    sequences share states between the same via points."""
    key = (state, start.tobytes(), goal.tobytes(), used, around, own_end)
    if key not in pl.command_parts:
        path, method, reason = pl.plan_on(state, start, goal, pl.smoothed(used))
        if method != "roadmap":
            path = np.vstack([start, path[1:-1], path[-1] if own_end else goal])
        path, method, reason, _ = pl.finish(state, path, method, reason, pl.smoothed(used), around)
        if method != "roadmap":
            log.debug("state %s: command follows %s's demonstrated path (%s)", state, used.demo, reason)
        pl.command_parts[key] = (path, method, reason)
    return pl.command_parts[key]


def hand_over_edges(pl: Planner, seq: list[str], used: list[Segment]) -> list[bool]:
    """Per change of state along ``seq``: whether the demonstration's own step is the edge
    between the parts. That is so where the followed segments (``used``) are one
    demonstration's consecutive segments and the via point into the next state is not on
    this state's surface (:meth:`Planner.hands_over_on`: the head springing from one rebate
    edge to the next, 9-10 mm of compression in one sample): the sample before the step is
    this state's, the one after the next's, and a path that follows the demonstration ends
    at the former."""
    return [a.demo == b.demo and a.stop == b.start and not pl.hands_over_on(s, t)
            for s, t, a, b in zip(seq, seq[1:], used, used[1:])]


def spring_step(pl: Planner, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """The corner (0 or 1 configurations, (k, 4)) to go through from one part's end ``a`` to
    the next part's start ``b`` where the straight edge between them goes deeper than
    ``PENETRATION`` [m] into the planner's geometry: the head's compression ``delta`` [m]
    changing together with the pose (y, z [m], theta [rad]) can cut a support's corner where
    it springs from one rebate edge to the next. Of the pose first (the compression held) and
    the compression first, the shallower, where it is shallower than the edge; none where the
    edge is within ``PENETRATION`` or neither corner helps."""
    def depth(path: np.ndarray) -> float:
        return check_path(path, pl.task, pl.geometry, None, SPACING).depth

    straight = depth(np.vstack([a, b]))
    if not straight > PENETRATION:
        return np.zeros((0, 4))
    corners = [np.r_[b[:3], a[3]], np.r_[a[:3], b[3]]]
    deep = [depth(np.vstack([a, c, b])) for c in corners]
    k = int(np.argmin(deep))
    return corners[k][None] if deep[k] < straight else np.zeros((0, 4))


def chain_command(pl: Planner, seq: list[str]) -> Command:
    """The command along a sequence of states: via points where the followed segments
    (:func:`followed_segments`) change state and, last, where the demonstrations end in the
    goal (:func:`assembled_end`), each state's path between them planned
    (:meth:`Planner.plan_on`) and refined and verified (:meth:`Planner.finish`), and the
    whole checked against the planner's geometry at ``SPACING``."""
    used = followed_segments(pl, seq)
    ends = [pl.via_point(pl.ends(used[0])[0], seq[0], None)]
    for k in range(len(seq) - 1):
        ends.append(pl.via_point(pl.ends(used[k + 1])[0], seq[k + 1], seq[k]))
    ends.append(pl.via_point(assembled_end(pl, seq[-1], used[-1]), seq[-1], None))
    parts, methods, reasons = [], [], []
    own_end = hand_over_edges(pl, seq, used) + [False]
    for k, state in enumerate(seq):
        around = (seq[k - 1] if k > 0 else None, seq[k + 1] if k + 1 < len(seq) else None)
        path, method, reason = command_part(pl, state, ends[k], ends[k + 1], used[k], around, own_end[k])
        parts.append(path)
        methods.append(method)
        reasons.append(reason)
    for k in range(len(parts) - 1):
        parts[k] = np.vstack([parts[k], spring_step(pl, parts[k][-1], parts[k + 1][0])])
    verified = check_path(np.vstack(parts), pl.task, pl.geometry, None, SPACING)
    length = float(pl.task.path_length(np.vstack(parts[first_contact(seq):])))  # the edges between parts too
    return Command(list(seq), used, parts, methods, reasons, verified, length)


def used_uncertainty(task: TaskGeometry, model: CSpaceModel, sequence: list[str], parts: list[np.ndarray]
                     ) -> dict[str, float]:
    """How well each surface the command moves on is known over the stretch it uses it: per
    primitive contact, three standard deviations [m] of its position (ModelSurface.position_sd),
    the largest over the command's points in the states that contain it (inf where the model
    gives no uncertainty)."""
    out: dict[str, float] = {}
    for state, part in zip(sequence, parts):
        if state == FREE:
            continue
        for c in sorted(parse_formation(state, task)):
            ms = model.surfaces.get(c.label)
            sd = float(np.max(ms.position_sd(part, task))) if ms is not None else float("inf")
            out[c.label] = max(out.get(c.label, 0.0), 3 * sd)
    return out


def final_formations(pl: Planner) -> dict[str, list[str]]:
    """The contact state each demonstration ends in, formation -> the demonstrations: the
    last segment of each, unless that segment is refused (what happened there is not known)
    or free space (the demonstration let go)."""
    out: dict[str, list[str]] = {}
    for demo, seg in sorted(last_segments(pl).items()):
        if seg in pl.refused or seg.state == FREE:
            log.info("%s ends in %s (%s): not taken as a goal", demo, seg.state,
                     "refused" if seg in pl.refused else "no contact")
            continue
        out.setdefault(seg.state, []).append(demo)
    return out


def last_segments(pl: Planner) -> dict[str, Segment]:
    """Each demonstration's last segment, demonstration -> segment."""
    last: dict[str, Segment] = {}
    for seg in pl.segments:
        if seg.demo not in last or seg.start > last[seg.demo].start:
            last[seg.demo] = seg
    return last


def assembled_end(pl: Planner, goal: str, used: Segment) -> np.ndarray:
    """Where the command ends in the goal formation (y, z [m], theta [rad], delta [m]): the
    per-coordinate median of where the demonstrations that end in it end (their last smoothed
    configuration), so that the assembled pose is what the teachers agreed on, not one
    reading; the end of ``used``, the goal's followed segment, when no demonstration ends in
    the goal (a refused or let-go ending)."""
    ends = [pl.ends(seg)[1] for seg in last_segments(pl).values() if seg.state == goal and seg not in pl.refused]
    return np.median(np.vstack(ends), axis=0) if ends else pl.ends(used)[1]


def _hint(task: TaskGeometry) -> str | None:
    """The task file's assembled formation, if it names one."""
    from pbd.errors import LabelError

    try:
        return formation_label(assembled_formation(task))
    except LabelError:
        return None


def choose_goal(pl: Planner, cost) -> tuple[str, str, list[str]]:
    """The goal, why it was chosen (one sentence), and the best sequence to it.

    The assembled state is what the demonstrations end in (:func:`final_formations`). A final
    formation from which a demonstrated sequence goes on to another final one (and not back)
    is a stop on the way, not assembled. The task file's assembled formation is preferred if
    it is among them and reachable; otherwise the sequence ends in whichever of them is the
    cheapest to reach (:func:`pbd.plan.taskgraph.best_sequence`). Raises NoSequenceError when
    none is reachable (naming the goals tried)."""
    from pbd.plan.taskgraph import NoSequenceError

    finals = final_formations(pl)
    n_demos = len({sg.demo for sg in pl.segments})
    ends_in = {g: f"{len(d)} of {n_demos} demonstrations end in it" for g, d in finals.items()}
    graph = pl.graph

    def goes_on(a: str, b: str) -> bool:
        return nx.has_path(graph, a, b) and not nx.has_path(graph, b, a)

    goals = [g for g in finals if g in graph and not any(goes_on(g, h) for h in finals if h != g and h in graph)]
    passed = sorted(set(finals) - set(goals))
    if passed:
        log.info("final formation(s) %s: demonstrations go on from there to another final one, not a goal",
                 ", ".join(passed))
    hint = _hint(pl.task)
    if hint in goals:
        try:
            return hint, f"the task file's assembled formation; {ends_in[hint]}", best_sequence(graph, hint, cost)
        except NoSequenceError:
            log.warning("the task file's assembled formation %s is not reached by any demonstrated sequence", hint)
            goals.remove(hint)
    if not goals:
        raise NoSequenceError(FREE, " or ".join(sorted(finals)) if finals else (hint or "<no final formation>"))
    seq = best_sequence(graph, goals, cost)
    goal = seq[-1]
    why = (f"{ends_in[goal]}" + (f"; the cheapest to reach of {len(goals)} final formations" if len(goals) > 1 else "")
           + ("; the task file's assembled formation is not where any demonstration ends" if hint is not None
              and hint not in finals else ""))
    return goal, why, seq


def goal_line(plan: Plan) -> str:
    """One line for ``pbd denoise``'s summary: the goal and why it was chosen."""
    return plan.info.get("goal") or f"goal {plan.sequence[-1]}"


def _verified(check: PathCheck | None) -> dict | None:
    """A path's verification as JSON-ready data (depths and distances in metres)."""
    if check is None:
        return None
    return {"spacing": check.spacing, "points": check.points, "max_penetration": check.depth,
            "max_penetration_at": check.depth_at, "max_off_surface": check.off, "max_off_surface_at": check.off_at}


def plan_dict(plan: Plan) -> dict:
    """The plan as pbd-plan/1 data. Besides the required fields: ``goal`` and ``goal_source``
    (which formation the command ends in and why), each segment's and the command's
    ``verified`` (the path as written, checked along its whole length against the model's
    geometry: deepest penetration and distance off the fitted surface [m], and where, as edge
    index + fraction), and ``command_uncertainty``: per surface the command moves on, three
    standard deviations [m] of its position over the stretch the command uses it (null where
    the model gives none); ``sequences_compared``: the sequences of states a command was chained
    along (the first is the least total state cost's), each with the command's length from its
    first contact [m, C-space metric] and its deepest penetration of the model's geometry [m]:
    the command is the one within ``PENETRATION`` that is shortest; ``command_via_points``: where
    the command's states meet (its first point, each state's first, and its last), in order;
    ``holder_geometry``, where the model has a holder fit: the fitted polygons the command was
    verified against (shaped as a sidecar's ``truth.geometry``, formats.md), which the robot side
    presses the spindle into and checks clearance against in place of the task's CAD."""
    from pbd.io.demo import truth_geometry

    parts = plan.info.get("parts", [])
    via = [p[0].tolist() for p in parts] + ([parts[-1][-1].tolist()] if parts else [])
    return {
        "format": FORMAT,
        "sequence": plan.sequence,
        "goal": plan.goal or plan.sequence[-1],
        "goal_source": plan.goal_source,
        "segments": [{"state": s.state, "demo": s.demo, "index": s.index, "demonstrated": s.demonstrated.tolist(),
                      "derived": s.derived.tolist(), "method": s.method, "reason": s.reason,
                      "verified": _verified(s.check)} for s in plan.segments],
        "command": plan.command.tolist(),
        "command_methods": plan.command_methods,
        "command_via_points": via,
        "command_reasons": plan.info.get("part_reasons", []),
        "command_verified": _verified(plan.info.get("verified")),
        "command_uncertainty": {k: (v if np.isfinite(v) else None) for k, v in plan.info.get("uncertainty", {}).items()},
        "sequences_compared": [{"sequence": list(q), "contact_length": float(n), "depth": float(d)}
                               for q, n, d in plan.info.get("sequences_compared", [])],
        "refused": [{"state": r.state, "demo": r.demo, "index": r.index, "start": r.start, "stop": r.stop,
                     "reason": r.reason} for r in plan.refused],
        **({"holder_geometry": truth_geometry(plan.geometry)} if plan.geometry is not None else {}),
    }


def write_plan(plan: Plan, path: str | Path) -> Path:
    """Write the plan atomically (pbd.io.atomic: a failed write leaves the previous file)."""
    from pbd.io.atomic import write_text

    return write_text(path, json.dumps(plan_dict(plan), allow_nan=False))


def settings_from_toml(path: str | Path) -> PlannerSettings:
    """Planner settings from a TOML file's ``[denoise]`` table (the paper's rules by default).

    Keys: ``seed``, ``usable_position`` [m], ``min_points``, ``projection_reach`` [m], ``known_reach`` [m],
    ``push_out_depth`` [m], ``label_contradiction`` [m], ``clearance_sigmas``, ``clearance_above`` [m],
    ``sequences`` and, in
    ``[denoise.roadmap]``, every field of RoadmapSettings (``samples``, ``md_factor``,
    ``eps_factor``, ``mcd_l_factor``, ``mcd_d`` [m], ``extent_margin`` [m], ``line_checks``,
    ``neighbours``). An unknown key is an error, not ignored.
    """
    import tomllib
    from dataclasses import fields, replace

    from pbd.errors import ConfigError

    path = Path(path)
    try:
        data = tomllib.loads(path.read_text()).get("denoise", {})
    except FileNotFoundError:
        raise ConfigError(f"{path}: config file not found") from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{path}: not valid TOML ({exc})") from None
    road = data.pop("roadmap", {})
    top = {f.name for f in fields(PlannerSettings)} - {"roadmap"}
    rfields = {f.name for f in fields(RoadmapSettings)}
    for table, allowed, where in ((data, top, "[denoise]"), (road, rfields, "[denoise.roadmap]")):
        unknown = sorted(set(table) - allowed)
        if unknown:
            raise ConfigError(f"{path}: {where} has unknown key(s) {', '.join(unknown)} "
                              f"(known: {', '.join(sorted(allowed))})")
        for k, v in table.items():
            if isinstance(v, bool) or not isinstance(v, (int, float)) or v < 0:
                raise ConfigError(f"{path}: {where} {k} must be a non-negative number, got {v!r}")
    try:
        return replace(PlannerSettings(), roadmap=replace(RoadmapSettings(), **road), **data)
    except TypeError as exc:
        raise ConfigError(f"{path}: {exc}") from None


def read_plan(path: str | Path, task: TaskGeometry | None = None) -> dict:
    """Read a pbd-plan/1 file for the robot side: the sidecar fields as written, with
    ``command`` checked (a list of at least two finite [y, z, theta, delta]) and turned into an
    (n, 4) array; ``verified``: the command's own check as written (:func:`_verified`) as
    (deepest penetration [m], where: edge index + fraction), None where the file does not give
    both as numbers; given the task, also ``geometry``: the task with the plan's fitted holder
    polygons (``holder_geometry``, :func:`plan_dict`), None where the plan has none. A bad file
    raises PlanFormatError naming the file and what is wrong."""
    from pbd.errors import PlanFormatError

    from pbd.io.jsonio import read_json

    path = Path(path)
    data = read_json(path, lambda reason, line=None: PlanFormatError(path, reason, line), "plan file")
    if not isinstance(data, dict) or data.get("format") != FORMAT:
        found = data.get("format") if isinstance(data, dict) else None
        raise PlanFormatError(path, f"format is {found!r}, expected {FORMAT!r}")
    command = data.get("command")
    if not isinstance(command, list) or len(command) < 2:
        raise PlanFormatError(path, "'command' must list at least two C-space points")
    for i, p in enumerate(command):
        ok = isinstance(p, list) and len(p) == 4 and all(
            isinstance(v, (int, float)) and not isinstance(v, bool) and np.isfinite(v) for v in p)
        if not ok:
            raise PlanFormatError(path, f"command[{i}] must be four finite numbers [y, z, theta, delta], got {p!r}")
    if not isinstance(data.get("goal", ""), str):
        raise PlanFormatError(path, f"'goal' must be a formation's label, got {data['goal']!r}")
    sequence = data.get("sequence", [])
    if not isinstance(sequence, list) or not all(isinstance(st, str) for st in sequence):
        raise PlanFormatError(path, "'sequence' must list contact states by their labels")
    data["command"] = np.asarray(command, dtype=float)
    data["verified"] = _verified_read(data.get("command_verified"))
    if task is not None:
        data["geometry"] = _holder_geometry(data.get("holder_geometry"), task, path)
    return data


def _verified_read(checked) -> tuple[float, float] | None:
    """(deepest penetration [m], where) of a path's verification as :func:`_verified` writes
    it; None unless both are numbers."""
    keys = ("max_penetration", "max_penetration_at")
    if not isinstance(checked, dict) or not all(
            isinstance(checked.get(k), (int, float)) and not isinstance(checked.get(k), bool) for k in keys):
        return None
    return float(checked[keys[0]]), float(checked[keys[1]])


def _holder_geometry(geo, task: TaskGeometry, path: Path) -> TaskGeometry | None:
    """The task with a plan's ``holder_geometry`` polygons (None for none): every support of the
    task, by name, and the body and head, each a polygon of finite points."""
    from pbd.errors import ConfigError, PlanFormatError
    from pbd.learn.evaluation import with_polygons

    if geo is None:
        return None
    try:
        return with_polygons(task, geo)
    except (ConfigError, KeyError, TypeError, ValueError) as exc:
        raise PlanFormatError(path, f"holder_geometry: {exc}") from None


def plan_goal(plan) -> str | None:
    """The formation a plan ends in (a Plan or read_plan's dict): its goal, else the last state
    of its sequence (a plan written before goals were chosen); None if it names neither."""
    if isinstance(plan, dict):
        goal, sequence = plan.get("goal"), plan.get("sequence") or []
    else:
        goal, sequence = plan.goal, plan.sequence
    return goal or (sequence[-1] if sequence else None)
