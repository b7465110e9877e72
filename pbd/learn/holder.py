"""One holder model: the supports as one rigid part placed against their CAD, the spindle's
body and head from their CAD, every edge with a small deviation, all fitted jointly from every
contact by maximum a posteriori (MAP) estimation.

Model (lengths in metres, angles in radians):

- Placement ``g = (ty, tz, a)``: a point ``x`` of the supports' CAD lies at
  ``c0 + R(a) (x - c0) + (ty, tz)`` in the task frame, ``c0`` the centroid of the supports' CAD
  vertices (so that a turn and a shift are nearly independent).
- Each edge ``k`` of a support (holder frame) or of the body or head (part frame) may deviate
  from its CAD line by a turn ``rk`` about its CAD midpoint and a shift ``sk`` along its outward
  normal.
- A vertex is the meet of its two edges' lines: the CAD vertex moved by the least-norm
  correction that puts it on both (so a vertex between nearly parallel edges stays finite).
- Every primitive C-surface follows from the features (task-geometry.md, the paper's five
  parameters): VE = part vertex (part frame) on the placed support line; EV = placed support
  vertex on the part's line (part frame). A support corner is the meet of its two edges.

Prior (:class:`pbd.task.geometry.CadUncertainty`, the task file's ``[cad]`` table): ``g ~ N(0, diag(sd^2))``;
per edge ``sk ~ N(0, feature_sd^2)`` and ``rk ~ N(0, (feature_sd / half-length)^2)`` (capped
at ``max_edge_turn``): a feature is where its CAD puts it to within ``feature_sd`` at its ends.

Likelihood: the signed distance ``phi(q_i)`` of sample i from its contact's C-surface is
``N(0, sigma^2 tau_c)``: ``sigma`` the residuals' RMS (tracker noise, as the data show it) and
``tau_c`` the integrated autocorrelation time of the residuals within one visit ``c`` of one
contact (Sokal's automatic window). Slow tracker drift makes neighbouring samples' errors alike,
so a visit of ``n`` samples carries ``n / tau_c`` samples' worth of information, not ``n``.

Estimation: scipy.optimize.least_squares on the whitened residuals
``[r_i / (sigma sqrt(tau_c)); theta_j / sd_j]`` from the CAD (``theta = 0``). A first robust
(soft-L1) pass finds samples that belong to no surface (a mislabelled stretch, a tracker
glitch): they are dropped, counted, and the fit is repeated with ``sigma`` and ``tau_c`` from
the inliers. Posterior covariance: the Laplace approximation, the inverse Gauss-Newton
information of the whitened system (always proper: the prior rows are the identity). A
surface's parameter covariance is ``M C M^T``, ``M = d(c, d, alpha, b) / d theta`` by central
differences of the feature map. Where the data determine a parameter they decide it; where they
do not (a base that pivots on the floor, a brief touch) it stays near the CAD with the prior's
uncertainty.

Sources: Chen & Zelinsky, "Programing by Demonstration: Coping with Suboptimal Teaching
Actions" (primitive C-surfaces and their parameters; its per-surface regression is kept as the
baseline, :func:`pbd.learn.regression.fit_independent`); A. D. Sokal, "Monte Carlo methods in
statistical mechanics" (1997), integrated autocorrelation time; C. M. Bishop, "Pattern
Recognition and Machine Learning" (2006), 4.4 (Laplace approximation).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from functools import cached_property

import numpy as np
from scipy.optimize import least_squares

from pbd.learn.datasets import segments_of
from pbd.learn.regression import FitSettings, SurfaceFit, SurfaceModel, inlier_mask
from pbd.task.contacts import FREE, PrimitiveContact, parse_formation
from pbd.task.geometry import PARTS, CadUncertainty, Polygon, TaskGeometry, rotation

log = logging.getLogger(__name__)

#: samples at each end of a visit left out of the fit (a boundary is uncertain by a sample or two)
TRIM = 2
#: Sokal's window: the autocorrelation is summed up to the first lag M >= WINDOW * tau(M)
WINDOW = 5.0
#: a visit shorter than this gives no autocorrelation estimate of its own (tau = 1)
MIN_VISIT = 8


@dataclass(frozen=True)
class Identification:
    """When a surface counts as identified: three posterior standard deviations of its vertex
    [m], of its normal [rad] and of its position where it was touched [m] within these."""

    vertex: float = 2e-3
    normal: float = float(np.deg2rad(1.0))
    position: float = 2e-3

    def judge(self, se: np.ndarray, position_se: float) -> tuple[bool, str]:
        """(identified, why not) from the standard errors of (c, d, alpha, b) and the position."""
        reasons = []
        if 3 * max(se[0], se[1]) > self.vertex:
            reasons.append(f"vertex uncertain (3 SD = {3e3 * max(se[0], se[1]):.1f} mm)")
        if 3 * se[2] > self.normal:
            reasons.append(f"normal uncertain (3 SD = {3 * np.rad2deg(se[2]):.2f} deg)")
        if not 3 * position_se <= self.position:
            reasons.append(f"position where touched uncertain (3 SD = {3e3 * position_se:.1f} mm)")
        return (not reasons), "; ".join(reasons) if reasons else "ok"


def _wrap(a: np.ndarray) -> np.ndarray:
    return (np.asarray(a) + np.pi) % (2 * np.pi) - np.pi


def contact_edges(contact: PrimitiveContact, task: TaskGeometry) -> list[tuple[str, int]]:
    """The edges (owner, index) whose lines make a primitive contact's C-surface: the edge
    touched, and the two edges that meet at the vertex touching it."""
    if contact.type == "VE":
        n = task.part_polygon(contact.part).n
        return [(contact.support, contact.edge), (contact.part, (contact.vertex - 1) % n), (contact.part, contact.vertex)]
    n = task.support(contact.support).polygon.n
    return [(contact.part, contact.edge), (contact.support, (contact.vertex - 1) % n),
            (contact.support, contact.vertex)]


class HolderModel:
    """The feature map: parameters theta -> every edge line, vertex and primitive C-surface.

    theta = (ty [m], tz [m], a [rad], then (turn [rad], shift [m]) per edge in ``edges``).
    """

    def __init__(self, task: TaskGeometry, contacts: list[PrimitiveContact], prior: CadUncertainty | None = None):
        self.task, self.contacts = task, list(contacts)
        self.prior = prior or task.cad
        self.edges: list[tuple[str, int]] = sorted({e for c in self.contacts for e in contact_edges(c, task)})
        self.slot = {e: 3 + 2 * i for i, e in enumerate(self.edges)}
        self.c0 = np.vstack([s.polygon.vertices for s in task.supports]).mean(axis=0)

    @property
    def n_params(self) -> int:
        return 3 + 2 * len(self.edges)

    def polygon(self, owner: str) -> Polygon:
        return self.task.part_polygon(owner) if owner in PARTS else self.task.support(owner).polygon

    @cached_property
    def sd(self) -> np.ndarray:
        """Prior standard deviations of theta [m or rad]."""
        out = np.empty(self.n_params)
        out[:3] = self.prior.placement_sd
        for (owner, k), i in self.slot.items():
            feature = self.prior.part_feature_sd if owner in PARTS else self.prior.feature_sd
            half = 0.5 * float(self.polygon(owner).edge_lengths[k])
            out[i], out[i + 1] = min(feature / half, self.prior.max_edge_turn), feature
        return out

    def lines(self, owner: str, theta: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Outward unit normals (n, 2) and offsets (n,) of an owner's edge lines, deviations
        applied, in the owner's own frame (the holder's CAD frame for a support)."""
        poly = self.polygon(owner)
        normals, offsets = poly.normals.copy(), poly.offsets.copy()
        mids = 0.5 * (poly.edge_starts + poly.edge_ends)
        for k in range(poly.n):
            i = self.slot.get((owner, k))
            if i is None:
                continue
            turn, shift = theta[i], theta[i + 1]
            n = rotation(turn) @ normals[k]
            normals[k], offsets[k] = n, float(n @ mids[k]) + shift
        return normals, offsets

    def vertices(self, owner: str, theta: np.ndarray) -> np.ndarray:
        """Vertices (n, 2) in the owner's frame: each the meet of its two edge lines (least-norm
        correction of the CAD vertex, so parallel neighbours stay finite)."""
        poly = self.polygon(owner)
        normals, offsets = self.lines(owner, theta)
        prev = np.roll(np.arange(poly.n), 1)
        a = np.stack([normals[prev], normals], axis=1)  # (n, 2, 2): rows are the two normals
        gap = np.stack([offsets[prev], offsets], axis=1) - np.einsum("nij,nj->ni", a, poly.vertices)
        return poly.vertices + np.einsum("nij,nj->ni", np.linalg.pinv(a, rcond=1e-6), gap)

    def place(self, theta: np.ndarray, points: np.ndarray) -> np.ndarray:
        """Holder-frame points (m, 2) into the task frame."""
        return self.c0 + (np.asarray(points) - self.c0) @ rotation(theta[2]).T + theta[:2]

    def placed_lines(self, owner: str, theta: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """A support's edge lines in the task frame: normals (n, 2) and offsets (n,)."""
        normals, offsets = self.lines(owner, theta)
        placed = normals @ rotation(theta[2]).T
        return placed, offsets - normals @ self.c0 + placed @ (self.c0 + theta[:2])

    def surfaces(self, theta: np.ndarray) -> np.ndarray:
        """(S, 4): (c, d, alpha, b) of every contact's C-surface [m, m, rad, m]."""
        cache: dict = {}

        def get(kind, owner):
            if (kind, owner) not in cache:
                if kind == "vertex":
                    v = self.vertices(owner, theta)
                    cache[kind, owner] = v if owner in PARTS else self.place(theta, v)
                else:
                    cache[kind, owner] = self.lines(owner, theta) if owner in PARTS else self.placed_lines(owner, theta)
            return cache[kind, owner]

        out = np.empty((len(self.contacts), 4))
        for j, c in enumerate(self.contacts):
            if c.type == "VE":
                vert = get("vertex", c.part)[c.vertex]
                normals, offsets = get("line", c.support)
            else:
                vert = get("vertex", c.support)[c.vertex]
                normals, offsets = get("line", c.part)
            n = normals[c.edge]
            out[j] = vert[0], vert[1], np.arctan2(n[1], n[0]), offsets[c.edge]
        return out

    def surface_jacobian(self, theta: np.ndarray, step: float = 1e-7) -> np.ndarray:
        """(S, 4, P): d(c, d, alpha, b) / d theta by central differences (alpha unwrapped)."""
        out = np.empty((len(self.contacts), 4, self.n_params))
        for j in range(self.n_params):
            h = step * max(self.sd[j] / self.sd[2], 1.0) if j >= 3 else step
            e = np.zeros(self.n_params)
            e[j] = h
            plus, minus = self.surfaces(theta + e), self.surfaces(theta - e)
            d = plus - minus
            d[:, 2] = _wrap(d[:, 2])
            out[:, :, j] = d / (2 * h)
        return out

    def geometry(self, theta: np.ndarray) -> TaskGeometry:
        """The task with the fitted polygons: supports placed, every edge deviated."""
        from dataclasses import replace

        supports = tuple(replace(s, polygon=Polygon(self.place(theta, self.vertices(s.name, theta))))
                         for s in self.task.supports)
        body = replace(self.task.body, polygon=Polygon(self.vertices("body", theta)))
        head = replace(self.task.head, polygon=Polygon(self.vertices("head", theta)))
        return replace(self.task, supports=supports, body=body, head=head)


@dataclass
class Visits:
    """The samples of every contact, stacked: configurations q (N, 4), the contact each belongs
    to (index into ``contacts``), and the visit (one segment of one demonstration for one
    contact) each belongs to, samples of a visit in time order."""

    contacts: list[PrimitiveContact]
    q: np.ndarray
    contact: np.ndarray
    visit: np.ndarray
    states: dict[str, list[str]]
    demos: dict[str, list[str]]

    @property
    def n_visits(self) -> int:
        return int(self.visit.max(initial=-1)) + 1


def collect_visits(task: TaskGeometry, demos: list, labels: dict[str, list[str]], trim: int = TRIM,
                   extra: list[PrimitiveContact] = ()) -> Visits:
    """Every contact's samples from the labelled segments (``trim`` samples dropped at each end
    of a segment), visit by visit; ``extra`` contacts are listed even without samples."""
    rows: list[tuple[PrimitiveContact, np.ndarray, str, str]] = []
    for d in demos:
        for seg in segments_of(d.name, labels[d.name]):
            if seg.state == FREE or seg.stop - seg.start <= 2 * trim:
                continue
            for c in sorted(parse_formation(seg.state, task)):
                rows.append((c, d.q[seg.start + trim:seg.stop - trim], seg.state, d.name))
    contacts = sorted({r[0] for r in rows} | set(extra))
    index = {c: i for i, c in enumerate(contacts)}
    states: dict[str, set] = {c.label: set() for c in contacts}
    names: dict[str, set] = {c.label: set() for c in contacts}
    for c, _, state, demo in rows:
        states[c.label].add(state)
        names[c.label].add(demo)
    q = np.vstack([r[1] for r in rows]) if rows else np.zeros((0, 4))
    contact = np.concatenate([np.full(len(r[1]), index[r[0]]) for r in rows]) if rows else np.zeros(0, int)
    visit = np.concatenate([np.full(len(r[1]), i) for i, r in enumerate(rows)]) if rows else np.zeros(0, int)
    return Visits(contacts, q, contact, visit, {k: sorted(v) for k, v in states.items()},
                  {k: sorted(v) for k, v in names.items()})


def autocorrelation_time(r: np.ndarray) -> float:
    """Integrated autocorrelation time [samples] of a residual series about zero (not about its
    mean: a common offset, such as tracker drift over a visit, is correlation), with Sokal's
    automatic window; 1 for white noise, up to len(r) for a constant."""
    n = len(r)
    if n < MIN_VISIT:
        return 1.0
    spec = np.fft.rfft(r, 2 * n)
    acf = np.fft.irfft(spec * np.conj(spec))[:n]
    if acf[0] <= 0:
        return 1.0
    rho = acf / acf[0]
    tau = 2 * np.cumsum(rho) - 1.0
    lags = np.arange(n)
    window = np.flatnonzero(lags >= WINDOW * tau)
    m = int(window[0]) if len(window) else n - 1
    return float(np.clip(tau[m], 1.0, n))


@dataclass
class HolderFit:
    """The fitted holder: parameters theta, their posterior covariance, the model, and per
    sample its weight and whether it was kept (an inlier)."""

    model: HolderModel
    theta: np.ndarray
    cov: np.ndarray
    sigma: float
    tau: np.ndarray  # per visit [samples]
    inliers: np.ndarray
    visits: Visits

    @property
    def placement(self) -> np.ndarray:
        """(ty [m], tz [m], a [rad]) of the holder against its CAD."""
        return self.theta[:3]

    @property
    def placement_sd(self) -> np.ndarray:
        return np.sqrt(np.diag(self.cov)[:3])

    def surface_cov(self, jac_map: np.ndarray) -> np.ndarray:
        """(S, 4, 4) covariance of every surface's (c, d, alpha, b)."""
        return np.einsum("sip,pq,sjq->sij", jac_map, self.cov, jac_map)

    def geometry(self) -> TaskGeometry:
        return self.model.geometry(self.theta)


class _Problem:
    """The whitened least-squares problem in z = theta / sd: data rows then prior rows."""

    def __init__(self, model: HolderModel, visits: Visits, keep: np.ndarray, weight: np.ndarray):
        self.model, self.v = model, visits
        self.sd = model.sd
        self.rows = [np.flatnonzero(keep & (visits.contact == j)) for j in range(len(model.contacts))]
        self.surf = [SurfaceModel(c.type, c.part, model.task) for c in model.contacts]
        self.weight = weight

    def data_residual(self, theta: np.ndarray) -> np.ndarray:
        """Signed distances [m] of every sample from its contact's surface (all samples)."""
        x = self.model.surfaces(theta)
        out = np.empty(len(self.v.q))
        for j, s in enumerate(self.surf):
            idx = np.flatnonzero(self.v.contact == j)
            out[idx] = s.residual(x[j], self.v.q[idx])
        return out

    def residual(self, z: np.ndarray) -> np.ndarray:
        theta = z * self.sd
        x = self.model.surfaces(theta)
        parts = [self.surf[j].residual(x[j], self.v.q[idx]) * self.weight[idx] for j, idx in enumerate(self.rows)]
        return np.concatenate(parts + [z])

    def jacobian(self, z: np.ndarray) -> np.ndarray:
        theta = z * self.sd
        x = self.model.surfaces(theta)
        jm = self.model.surface_jacobian(theta) * self.sd[None, None, :]
        blocks = [(self.surf[j].jacobian(x[j], self.v.q[idx]) * self.weight[idx, None]) @ jm[j]
                  for j, idx in enumerate(self.rows)]
        return np.vstack(blocks + [np.eye(len(z))])

    def solve(self, z0: np.ndarray, loss: str) -> np.ndarray:
        return least_squares(self.residual, z0, jac=self.jacobian, method="trf", loss=loss, f_scale=3.0,
                             x_scale=1.0).x


def _inliers(residual: np.ndarray, visits: Visits, settings: FitSettings) -> np.ndarray:
    keep = np.zeros(len(residual), dtype=bool)
    for j in range(len(visits.contacts)):
        idx = np.flatnonzero(visits.contact == j)
        if len(idx):
            keep[idx] = inlier_mask(residual[idx], settings)
    return keep


def _visit_tau(residual: np.ndarray, keep: np.ndarray, visits: Visits) -> np.ndarray:
    tau = np.ones(visits.n_visits)
    for i in range(visits.n_visits):
        r = residual[(visits.visit == i) & keep]
        tau[i] = autocorrelation_time(r)
    return tau


def fit_holder(task: TaskGeometry, demos: list, labels: dict[str, list[str]],
               contacts: list[PrimitiveContact] = (), settings: FitSettings | None = None,
               rounds: int = 2) -> HolderFit:
    """MAP fit of the holder model to every labelled contact sample (module header), with the
    task's ``cad`` uncertainty as the prior.

    contacts: further contacts whose surfaces are wanted (those without samples follow from
    the features the others determine, or from the CAD). First a robust pass with the tracker
    noise of ``settings`` (``noise`` [m]) as the scale; then ``rounds`` passes in which sigma,
    each visit's autocorrelation time and the inliers come from the previous pass's residuals."""
    cfg = settings or FitSettings()
    visits = collect_visits(task, demos, labels, extra=contacts)
    model = HolderModel(task, visits.contacts)
    keep = np.ones(len(visits.q), dtype=bool)
    weight = np.full(len(visits.q), 1.0 / cfg.noise)
    problem = _Problem(model, visits, keep, weight)
    z = problem.solve(np.zeros(model.n_params), "soft_l1")
    sigma, tau = cfg.noise, np.ones(visits.n_visits)
    for _ in range(rounds):
        r = problem.data_residual(z * model.sd)
        keep = _inliers(r, visits, cfg)
        sigma = max(float(np.sqrt(np.mean(r[keep] ** 2))) if keep.any() else cfg.noise, 1e-6)
        tau = _visit_tau(r, keep, visits)
        weight = 1.0 / (sigma * np.sqrt(tau[visits.visit]))
        problem = _Problem(model, visits, keep, weight)
        z = problem.solve(z, "linear")
    jz = problem.jacobian(z)
    cov_z = np.linalg.inv(jz.T @ jz)
    cov = cov_z * np.outer(model.sd, model.sd)
    theta = z * model.sd
    log.info("holder placement against its CAD: (%.2f, %.2f) mm, %.3f deg (1 SD %.2f, %.2f mm, %.3f deg); "
             "sigma %.3f mm, %d of %d samples kept", *(1e3 * theta[:2]), np.rad2deg(theta[2]),
             *(1e3 * np.sqrt(np.diag(cov)[:2])), np.rad2deg(np.sqrt(cov[2, 2])), 1e3 * sigma,
             int(keep.sum()), len(keep))
    return HolderFit(model, theta, cov, sigma, tau, keep, visits)


def surface_fits(fit: HolderFit, rule: Identification | None = None) -> dict[str, SurfaceFit]:
    """Every contact's C-surface from the holder fit, with its posterior standard errors, its
    position uncertainty where touched and whether it is identified (:class:`Identification`)."""
    rule = rule or Identification()
    model, v = fit.model, fit.visits
    x = model.surfaces(fit.theta)
    covs = fit.surface_cov(model.surface_jacobian(fit.theta))
    out = {}
    for j, c in enumerate(model.contacts):
        idx = np.flatnonzero(v.contact == j)
        kept = idx[fit.inliers[idx]]
        sm = SurfaceModel(c.type, c.part, model.task)
        q = v.q[kept]
        r = sm.residual(x[j], q)
        jac = sm.jacobian(x[j], q)
        # how well it is known where it was touched (never touched: not known there at all)
        pos = float(np.sqrt(np.max(np.einsum("ni,ij,nj->n", jac, covs[j], jac)))) if len(q) else float("inf")
        se = np.sqrt(np.clip(np.diag(covs[j]), 0.0, None))
        ok, reason = rule.judge(se, pos)
        sv = np.linalg.svd(jac / np.maximum(np.linalg.norm(jac, axis=0), 1e-300), compute_uv=False) \
            if len(q) >= 4 else np.array([1.0, 0.0])
        out[c.label] = SurfaceFit(
            c, x[j], se, float(np.sqrt(np.mean(r * r))) if len(r) else float("nan"), len(idx),
            v.states[c.label], v.demos[c.label], ok, reason,
            float(sv[0] / sv[-1]) if sv[-1] > 0 else float("inf"), method="holder",
            inliers=fit.inliers[idx], position_se=pos, extra={"cov": covs[j]})
    return dict(sorted(out.items()))
