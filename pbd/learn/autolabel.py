"""Automatic labelling of contact formations, without the operator's labels.

Input: the demonstration's tracked configurations and support wrenches, and a nominal
geometry that may be off by millimetres and degrees (a CAD model of a holder mounted
slightly wrong). Never reads ``true_*``.

1. **Calibrate** each support's placement: while a support carries load, the spindle touches
   it, so its signed clearance to the (moved) support polygon is zero. A rigid correction
   (shift and turn about the support's centroid) is fitted to make it so, over all
   demonstrations (scipy.optimize.least_squares).
2. **Label** each sample: a support without load has no contact; a loaded one has the subset
   of its near contacts (under the calibrated geometry) that best explains its wrench
   (:mod:`pbd.learn.evidence`: friction cones, a least force per contact) with a small
   penalty per contact.
   A part edge flush on a support edge touches at both ends of their overlap however the
   load is shared (the force cannot tell): the other end is added when within ``flat``.
   The friction of the cones is learnt from a first labelling pass (:func:`auto_label_set`).
3. **Smooth**: states shorter than a few samples are merged into their neighbour (flicker).
"""

from __future__ import annotations

import itertools
import logging
from collections.abc import Callable
from dataclasses import dataclass, replace

import numpy as np
from scipy.optimize import least_squares, nnls

from pbd.io.demo import Demonstration
from pbd.learn.evidence import Evidence, EvidenceSettings, estimate_friction
from pbd.task.clearance import polygon_pair
from pbd.task.contacts import ContactCatalogue, formation_label
from pbd.task.geometry import PARTS, Polygon, TaskGeometry, rotation

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class AutoLabelSettings:
    """load: wrench size (noise units) above which a support is loaded; near [m]: how far a
    vertex may be from an edge to be a candidate contact; penalty: cost per contact in a
    formation; flat [m]: distance within which the other end of a part edge lying flush on a
    support edge counts as touching too; flush_angle [rad]: how far from antiparallel two
    edges may be to count as flush; flush_gap [m]: how much further from the line than the
    touching end the other end may be and still touch (None: the task's contact tolerance,
    its definition of touching); min_run: shortest state kept [samples]; calibration_samples: loaded samples
    used per support for calibration."""

    load: float = 8.0
    near: float = 2.0e-3
    penalty: float = 4.0
    flat: float = 0.9e-3
    flush_angle: float = np.deg2rad(3.0)
    flush_gap: float | None = None
    min_run: int = 6
    calibration_samples: int = 400
    evidence: EvidenceSettings = EvidenceSettings()


def move_support(task: TaskGeometry, name: str, shift: np.ndarray, angle: float) -> TaskGeometry:
    """The task with one support turned by angle [rad] about its centroid and shifted [m]."""
    sup = task.support(name)
    c = sup.polygon.centroid
    verts = (sup.polygon.vertices - c) @ rotation(angle).T + c + np.asarray(shift)
    moved = replace(sup, polygon=Polygon(verts))
    return replace(task, supports=tuple(moved if s.name == name else s for s in task.supports))


def mounted_wrong(task: TaskGeometry, rng: np.random.Generator, shift: float = 0.005,
                  angle: float = np.deg2rad(2.0)) -> TaskGeometry:
    """A nominal geometry as a slightly wrong CAD placement: each support shifted by up to
    ``shift`` [m] and turned by up to ``angle`` [rad] (for tests and evaluation)."""
    out = task
    for s in task.supports:
        d = rng.normal(size=2)
        d *= rng.uniform(0.5, 1.0) * shift / np.linalg.norm(d)
        out = move_support(out, s.name, d, rng.uniform(-1.0, 1.0) * angle)
    return out


def _spindle(task: TaskGeometry, q: np.ndarray) -> list[np.ndarray]:
    return [task.part_vertices(q, p) for p in PARTS]


def calibrate(task: TaskGeometry, demos: list[Demonstration], settings: AutoLabelSettings | None = None,
              rng: np.random.Generator | None = None) -> TaskGeometry:
    """Correct each support's placement so that the spindle touches it whenever it is loaded."""
    cfg = settings or AutoLabelSettings()
    rng = rng or np.random.default_rng(0)
    out = task
    for sup in task.supports:
        qs = []
        for d in demos:
            ev = Evidence(task, d, cfg.evidence)
            w = ev.scaled_wrench(sup.name)
            loaded = np.linalg.norm(w, axis=1) > cfg.load
            qs.append(d.q[loaded])
        q = np.concatenate(qs) if qs else np.zeros((0, 4))
        if len(q) < 10:
            log.warning("support %s: too few loaded samples (%d) to calibrate its placement", sup.name, len(q))
            continue
        if len(q) > cfg.calibration_samples:
            q = q[np.sort(rng.choice(len(q), cfg.calibration_samples, replace=False))]
        parts = _spindle(task, q)
        base = sup.polygon.vertices
        c = sup.polygon.centroid

        def residual(p, base=base, c=c, parts=parts):
            verts = (base - c) @ rotation(p[2]).T + c + p[:2]
            gaps = []
            for pv in parts:
                ov, dist, depth = polygon_pair(pv, verts)
                gaps.append(np.where(ov, -depth, dist))
            # the nearer part touches; a weak prior keeps unobserved directions at the nominal
            return np.r_[np.min(gaps, axis=0), 0.02 * p[:2] / 0.005, 0.02 * p[2] / np.deg2rad(2.0) * 0.005]

        sol = least_squares(residual, np.zeros(3), loss="soft_l1", f_scale=1e-3, diff_step=1e-4,
                            x_scale=np.array([1e-3, 1e-3, 1e-2]))
        log.info("support %s: placement corrected by (%.2f, %.2f) mm, %.2f deg", sup.name, 1e3 * sol.x[0],
                 1e3 * sol.x[1], np.rad2deg(sol.x[2]))
        out = move_support(out, sup.name, sol.x[:2], sol.x[2])
    return out


def _smooth(labels: list[str], min_run: int) -> list[str]:
    out = list(labels)
    changed = True
    while changed:
        changed = False
        runs = []
        start = 0
        for k in range(1, len(out) + 1):
            if k == len(out) or out[k] != out[start]:
                runs.append((start, k))
                start = k
        for i, (a, b) in enumerate(runs):
            if b - a < min_run and len(runs) > 1:
                fill = out[runs[i - 1][0]] if i > 0 else out[runs[i + 1][0]]
                out[a:b] = [fill] * (b - a)
                changed = True
                break
    return out


def _edge_pairs(task: TaskGeometry, c) -> set[tuple[int, int]]:
    """(part edge, support edge) pairs whose flush contact the contact c can be an end of:
    a vertex ends its two incident edges."""
    if c.type == "VE":
        n = len(task.part_polygon(c.part).vertices)
        return {((c.vertex - 1) % n, c.edge), (c.vertex, c.edge)}
    m = len(task.support(c.support).polygon.vertices)
    return {(c.edge, (c.vertex - 1) % m), (c.edge, c.vertex)}


def _flush(task: TaskGeometry, a, b, theta: float, angle: float) -> bool:
    """Whether contacts a and b can be the two ends of one part edge lying on one support
    edge at orientation theta [rad]: same part and support, a common edge pair, and the two
    edges antiparallel to within ``angle`` [rad]."""
    if a.part != b.part or a.support != b.support:
        return False
    common = _edge_pairs(task, a) & _edge_pairs(task, b)
    for pe, se in common:
        m = rotation(theta) @ task.part_polygon(a.part).normals[pe]
        n = task.support(a.support).polygon.normals[se]
        if float(m @ n) <= -np.cos(angle):
            return True
    return False


def _best_subset(ev: Evidence, cat: ContactCatalogue, dist_k: np.ndarray, phi_k: np.ndarray, cones: dict,
                 cols_s: np.ndarray, w_k: np.ndarray, k: int, row: int, cfg: AutoLabelSettings) -> tuple:
    """The contacts of one loaded support at sample k: the least-cost subset of its near
    contacts (force fit, geometry, a price per contact), completed for flush edges.

    dist_k, phi_k: every catalogue contact's distance and signed distance [m] at k; cones:
    contact index -> its friction-cone wrenches (loaded samples, 2, 3) in noise units, of
    which ``row`` is sample k's."""
    near = cols_s[dist_k[cols_s] <= cfg.near]
    if len(near) == 0:
        near = cols_s[np.argsort(dist_k[cols_s])[:1]]
    near = near[np.argsort(dist_k[near])[:5]]
    gap = ev.task.contact_tolerance if cfg.flush_gap is None else cfg.flush_gap
    best_cost, best = np.inf, ()
    for r in range(1, len(near) + 1):
        for subset in itertools.combinations(near, r):
            cols = np.concatenate([cones[i][row] for i in subset])
            base = ev.cfg.min_force * 0.5 * (cols[0::2] + cols[1::2]).sum(axis=0)
            _, res = nnls(cols.T, w_k - base)
            geom = sum(min((dist_k[i] / ev.cfg.geometry_sigma) ** 2, ev.cfg.geometry_cap) for i in subset)
            picked = list(subset)
            # a part edge lying flush on a support edge touches at both ends of their overlap
            # (part vertices on the support edge, support vertices on the part edge), however
            # the load is shared between them (the force cannot tell): complete such pairs.
            # The other end's gap is taken relative to the touching end's: the tracker's
            # position noise, common to both, cancels; what is left is the tilt
            for i in near:
                if i in picked or dist_k[i] > cfg.flat:
                    continue
                if any(abs(phi_k[i] - phi_k[o]) <= gap
                       and _flush(ev.task, cat.contacts[i], cat.contacts[o], ev.q[k, 2], cfg.flush_angle)
                       for o in picked):
                    picked.append(i)
            cost = res * res + geom + cfg.penalty * r
            if cost < best_cost:
                best_cost, best = cost, tuple(sorted(cat.contacts[i] for i in picked))
    return best


def auto_labels(demo: Demonstration, task: TaskGeometry, settings: AutoLabelSettings | None = None,
                calibrated: TaskGeometry | None = None) -> list[str]:
    """Per-sample formation labels from the nominal geometry and the force signal."""
    cfg = settings or AutoLabelSettings()
    geo = calibrated if calibrated is not None else calibrate(task, [demo], cfg)
    ev = Evidence(geo, demo, cfg.evidence)
    cat = ContactCatalogue(geo)
    dist = cat.segment_distances(demo.q)  # (N, n_contacts)
    sup_of = np.array([c.support for c in cat.contacts])
    chosen: list[list] = [[] for _ in range(len(demo.q))]
    for s in geo.supports:
        w = ev.scaled_wrench(s.name)
        ks = np.flatnonzero(np.linalg.norm(w, axis=1) > cfg.load)
        if not len(ks):
            continue
        cols_s = np.flatnonzero(sup_of == s.name)
        scale = ev.scale.get(s.name, np.ones(3))
        # each candidate's cone wrenches and signed distance at every loaded sample, at once
        cand = np.unique(np.concatenate([np.flatnonzero(row[cols_s] <= max(cfg.near, cfg.flat)) for row in dist[ks]]
                                        + [np.argsort(row[cols_s])[:1] for row in dist[ks]]))
        cand = cols_s[cand]
        cones = {i: ev._unit_wrenches(cat.contacts[i], ks)[0] / scale for i in cand}
        phi = {i: cat.contacts[i].phi(geo, demo.q[ks]) for i in cand}
        for row, k in enumerate(ks):
            phi_k = np.zeros(len(cat.contacts))
            for i in cand:
                phi_k[i] = phi[i][row]
            chosen[k] += _best_subset(ev, cat, dist[k], phi_k, cones, cols_s, w[k], k, row, cfg)
    return _smooth([formation_label(c) for c in chosen], cfg.min_run)


def auto_label_set(demos: list[Demonstration], task: TaskGeometry, settings: AutoLabelSettings | None = None,
                   progress: Callable[[str], None] | None = None) -> tuple[dict[str, list[str]], TaskGeometry]:
    """Calibrate once on all demonstrations, then label each; returns (labels, calibrated task).

    Friction is learnt on the way: a first pass labels with the settings' friction, the
    single-contact stretches of that pass show how much tangential force the contacts
    carry (:func:`pbd.learn.evidence.estimate_friction`), and a second pass labels with it.
    """
    cfg = settings or AutoLabelSettings()
    geo = calibrate(task, demos, cfg)
    labels = {d.name: auto_labels(d, task, cfg, calibrated=geo) for d in demos}
    mu = estimate_friction(geo, demos, labels, guard=cfg.min_run / max(min(d.rate_hz for d in demos), 1e-9))
    if mu is not None and mu != cfg.evidence.friction:
        cfg = replace(cfg, evidence=replace(cfg.evidence, friction=mu))
        labels = {d.name: auto_labels(d, task, cfg, calibrated=geo) for d in demos}
    if progress:
        for d in demos:
            progress(f"segmented {d.name}")
    return labels, geo
