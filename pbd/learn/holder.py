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

Likelihood (:class:`NoiseModel`): the signed distances ``phi(q_i)`` of one series (one contact
in one demonstration, its visits in time order) from the surface are Gaussian with covariance
``sigma^2 tau_c I + s^2 1 1^T``: white noise ``sigma`` (the tracker's, as the residuals show
it), its integrated autocorrelation time ``tau_c`` (Sokal's automatic window), and an offset
common to the series with one sigma ``s`` (slow tracker drift, calibration; estimated from the
spread of the series' means, never below ``MIN_OFFSET_SD``, nor, once a drift estimate has been
taken out, below the spread the recordings showed before). Drift makes neighbouring samples'
errors alike, so ``n`` samples are not ``n`` samples' worth of information, and a feature that
one demonstration alone touched is known no better than that demonstration's offset. Besides,
each demonstration's slow tracker drift ``o(t)`` (y, z) is fitted with the holder, common to
every contact of the moment (:mod:`pbd.learn.tracker_drift`: a random walk whose size the data
decide): the seat's floor and the cap's ceiling touched at once see it with opposite signs,
which contact-by-contact offsets took for 1.45 mm of independent error per series on the
outside variant's seed 1 and so left the holder's y placement 2.6 mm off (one sigma 2.0);
with the drift fitted, 0.24 mm (1.35).

Estimation: scipy.optimize.least_squares on the residuals whitened series by series
(Sherman-Morrison: ``(r - gamma mean(r)) / (sigma sqrt(tau_c))``) and the prior rows
``theta_j / sd_j``, from the CAD (``theta = 0``). A first robust
(soft-L1) pass finds samples that belong to no surface (a mislabelled stretch, a tracker
glitch): they are dropped, counted, and the fit is repeated with ``sigma`` and ``tau_c`` from
the inliers. Then the drift's passes, each one Gauss-Newton step on the normal equations
(nearly linear in the drift's knots) that also re-estimates the drift's walk, the last
iterated to convergence (:func:`_with_drift`); a drift that comes out under
``DriftPrior.negligible`` leaves the fit without it. Posterior covariance: the Laplace approximation, the inverse Gauss-Newton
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
from dataclasses import dataclass, replace
from functools import cached_property

import numpy as np
from scipy.optimize import least_squares
from scipy.sparse import coo_matrix

from pbd.learn.datasets import segments_of
from pbd.learn.regression import (
    FitSettings,
    SurfaceFit,
    SurfaceModel,
    condition_number,
    inlier_mask,
    position_uncertainty,
)
from pbd.learn.tracker_drift import DriftBasis, DriftEstimate, DriftPrior, position_gradient
from pbd.task.contacts import FREE, PrimitiveContact, parse_formation
from pbd.task.geometry import PARTS, CadUncertainty, Polygon, TaskGeometry, rotation

log = logging.getLogger(__name__)

#: samples at each end of a visit left out of the fit (a boundary is uncertain by a sample or two)
TRIM = 2
#: Sokal's window: the autocorrelation is summed up to the first lag M >= WINDOW * tau(M)
WINDOW = 5.0
#: a series shorter than this gives no autocorrelation estimate of its own (tau = 1)
MIN_VISIT = 8
#: [m] the smallest one-sigma offset assumed common to one contact's samples in one
#: demonstration: a tracker's calibration and slow drift are never known better than this, and
#: where only one demonstration touched a feature its samples cannot show such an offset at all
MIN_OFFSET_SD = 2e-4
#: the feature map's Jacobian is reused while the parameters stay within this many prior sigmas
REUSE_MAP = 0.25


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

    # Every map below takes theta as (P,) or as a batch (..., P) and keeps the leading axes.

    def lines(self, owner: str, theta: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Outward unit normals (..., n, 2) and offsets (..., n) of an owner's edge lines,
        deviations applied, in the owner's own frame (the holder's CAD frame for a support)."""
        theta = np.asarray(theta, dtype=float)
        poly = self.polygon(owner)
        lead = theta.shape[:-1]
        turn, shift = np.zeros(lead + (poly.n,)), np.zeros(lead + (poly.n,))
        for k in range(poly.n):
            i = self.slot.get((owner, k))
            if i is not None:
                turn[..., k], shift[..., k] = theta[..., i], theta[..., i + 1]
        normals = np.einsum("...kij,kj->...ki", rotation(turn), poly.normals)
        mids = 0.5 * (poly.edge_starts + poly.edge_ends)
        return normals, np.einsum("...ki,ki->...k", normals, mids) + shift

    def vertices(self, owner: str, theta: np.ndarray) -> np.ndarray:
        """Vertices (..., n, 2) in the owner's frame: each the meet of its two edge lines
        (least-norm correction of the CAD vertex, so parallel neighbours stay finite)."""
        poly = self.polygon(owner)
        normals, offsets = self.lines(owner, theta)
        prev = np.roll(np.arange(poly.n), 1)
        a = np.stack([normals[..., prev, :], normals], axis=-2)  # (..., n, 2, 2): rows are the two normals
        gap = np.stack([offsets[..., prev], offsets], axis=-1) - np.einsum("...nij,nj->...ni", a, poly.vertices)
        return poly.vertices + np.einsum("...nij,...nj->...ni", np.linalg.pinv(a, rcond=1e-6), gap)

    def place(self, theta: np.ndarray, points: np.ndarray) -> np.ndarray:
        """Holder-frame points (..., m, 2) into the task frame."""
        theta = np.asarray(theta, dtype=float)
        rot = rotation(theta[..., 2])
        return self.c0 + np.einsum("...ij,...mj->...mi", rot, np.asarray(points) - self.c0) + theta[..., None, :2]

    def placed_lines(self, owner: str, theta: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """A support's edge lines in the task frame: normals (..., n, 2) and offsets (..., n)."""
        theta = np.asarray(theta, dtype=float)
        normals, offsets = self.lines(owner, theta)
        placed = np.einsum("...ij,...nj->...ni", rotation(theta[..., 2]), normals)
        return placed, offsets - normals @ self.c0 + np.einsum("...ni,...i->...n", placed, self.c0 + theta[..., :2])

    def surfaces(self, theta: np.ndarray) -> np.ndarray:
        """(..., S, 4): (c, d, alpha, b) of every contact's C-surface [m, m, rad, m]."""
        theta = np.asarray(theta, dtype=float)
        cache: dict = {}

        def get(kind, owner):
            if (kind, owner) not in cache:
                if kind == "vertex":
                    v = self.vertices(owner, theta)
                    cache[kind, owner] = v if owner in PARTS else self.place(theta, v)
                else:
                    cache[kind, owner] = self.lines(owner, theta) if owner in PARTS else self.placed_lines(owner, theta)
            return cache[kind, owner]

        out = np.empty(theta.shape[:-1] + (len(self.contacts), 4))
        for j, c in enumerate(self.contacts):
            if c.type == "VE":
                vert = get("vertex", c.part)[..., c.vertex, :]
                normals, offsets = get("line", c.support)
            else:
                vert = get("vertex", c.support)[..., c.vertex, :]
                normals, offsets = get("line", c.part)
            n = normals[..., c.edge, :]
            out[..., j, 0], out[..., j, 1] = vert[..., 0], vert[..., 1]
            out[..., j, 2], out[..., j, 3] = np.arctan2(n[..., 1], n[..., 0]), offsets[..., c.edge]
        return out

    def surface_jacobian(self, theta: np.ndarray, step: float = 1e-7) -> np.ndarray:
        """(S, 4, P): d(c, d, alpha, b) / d theta by central differences (alpha unwrapped),
        every perturbed parameter vector evaluated in one batch."""
        h = np.where(np.arange(self.n_params) >= 3, step * np.maximum(self.sd / self.sd[2], 1.0), step)
        e = np.diag(h)
        both = self.surfaces(np.concatenate([theta + e, theta - e]))
        d = both[:self.n_params] - both[self.n_params:]  # (P, S, 4)
        d[..., 2] = _wrap(d[..., 2])
        return np.moveaxis(d / (2 * h)[:, None, None], 0, -1)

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
    to (index into ``contacts``) and its series: one contact in one demonstration, all its
    visits, samples in time order; per sample its demonstration (index into ``demo_names``)
    and its time t [s] since that demonstration's recording began."""

    contacts: list[PrimitiveContact]
    q: np.ndarray
    contact: np.ndarray
    series: np.ndarray
    states: dict[str, list[str]]
    demos: dict[str, list[str]]
    demo: np.ndarray
    t: np.ndarray
    demo_names: tuple[str, ...]

    @property
    def n_series(self) -> int:
        return int(self.series.max(initial=-1)) + 1


def _since_start(t: np.ndarray, cut: slice) -> np.ndarray:
    """Times [s] of ``t[cut]`` since ``t[0]``, to the millisecond: the drift they time is slow,
    and a clock counted from 1970 leaves the last bits of a difference to chance."""
    return np.round((t[cut] - t[0]) * 1e3) / 1e3


def collect_visits(task: TaskGeometry, demos: list, labels: dict[str, list[str]], trim: int = TRIM,
                   extra: list[PrimitiveContact] = ()) -> Visits:
    """Every contact's samples from the labelled segments (``trim`` samples dropped at each end
    of a segment), visit by visit; ``extra`` contacts are listed even without samples."""
    rows: list[tuple[PrimitiveContact, np.ndarray, str, str, np.ndarray]] = []
    for d in demos:
        for seg in segments_of(d.name, labels[d.name]):
            if seg.state == FREE or seg.stop - seg.start <= 2 * trim:
                continue
            for c in sorted(parse_formation(seg.state, task)):
                cut = slice(seg.start + trim, seg.stop - trim)
                rows.append((c, d.q[cut], seg.state, d.name, _since_start(d.t, cut)))
    contacts = sorted({r[0] for r in rows} | set(extra))
    index = {c: i for i, c in enumerate(contacts)}
    states: dict[str, set] = {c.label: set() for c in contacts}
    names: dict[str, set] = {c.label: set() for c in contacts}
    for c, _, state, demo, _ in rows:
        states[c.label].add(state)
        names[c.label].add(demo)
    q = np.vstack([r[1] for r in rows]) if rows else np.zeros((0, 4))
    contact = np.concatenate([np.full(len(r[1]), index[r[0]]) for r in rows]) if rows else np.zeros(0, int)
    keys: dict[tuple[str, PrimitiveContact], int] = {}
    for c, _, _, demo, _ in rows:
        keys.setdefault((demo, c), len(keys))
    series = np.concatenate([np.full(len(r[1]), keys[r[3], r[0]]) for r in rows]) if rows else np.zeros(0, int)
    order = tuple(d.name for d in demos)
    demo = np.concatenate([np.full(len(r[1]), order.index(r[3])) for r in rows]) if rows else np.zeros(0, int)
    t = np.concatenate([r[4] for r in rows]) if rows else np.zeros(0)
    return Visits(contacts, q, contact, series, {k: sorted(v) for k, v in states.items()},
                  {k: sorted(v) for k, v in names.items()}, demo, t, order)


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
    sample its weight and whether it was kept (an inlier); the tracker drift fitted with it
    (None: fitted without)."""

    model: HolderModel
    theta: np.ndarray
    cov: np.ndarray
    noise: "NoiseModel"
    inliers: np.ndarray
    visits: Visits  # the samples with the tracker drift's estimate taken out
    drift: DriftEstimate | None = None

    @property
    def sigma(self) -> float:
        """White noise of the distances [m]."""
        return self.noise.sigma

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


@dataclass(frozen=True)
class NoiseModel:
    """What a sample's distance from its surface is made of, besides the model's error:

    sigma [m]: white noise (the tracker's, as the residuals show it);
    offset_sd [m]: one sigma of an offset common to one series (one contact in one
    demonstration: slow tracker drift, a calibration between sessions), which the series'
    own samples cannot average away;
    tau: per series, the integrated autocorrelation time [samples] of what is left.
    A series of n samples then has the covariance sigma^2 tau I + offset_sd^2 1 1^T.
    """

    sigma: float
    offset_sd: float
    tau: np.ndarray

    def whitening(self, counts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Per series, the scale w [1/m] and the shrink gamma of its mean such that
        ``w (r - gamma mean(r))`` has unit covariance (Sherman-Morrison)."""
        white = self.sigma ** 2 * self.tau
        n = np.maximum(counts, 1)
        gamma = 1.0 - np.sqrt(white / (white + n * self.offset_sd ** 2))
        return 1.0 / np.sqrt(white), gamma


class _Problem:
    """The whitened least-squares problem in z = (theta / sd, the drift's knots / its walk):
    the kept samples' distances (whitened by the noise model, series by series), then the
    prior rows (the identity on theta's part, :class:`DriftBasis`'s rows on the drift's)."""

    def __init__(self, model: HolderModel, visits: Visits, keep: np.ndarray, noise: NoiseModel,
                 drift: DriftBasis | None = None):
        self.model, self.v, self.drift, self.noise, self.keep = model, visits, drift, noise, keep
        self.sd = model.sd
        self.n_theta = model.n_params
        self.n = self.n_theta + (drift.n if drift is not None else 0)
        self.rows = [np.flatnonzero(keep & (visits.contact == j)) for j in range(len(model.contacts))]
        self.surf = [SurfaceModel(c.type, c.part, model.task) for c in model.contacts]
        self.order = np.concatenate(self.rows) if self.rows else np.zeros(0, int)
        self.series = visits.series[self.order]
        counts = np.bincount(self.series, minlength=visits.n_series)
        self.counts = np.maximum(counts, 1)
        self.w, self.gamma = noise.whitening(counts)
        self._jm: tuple[np.ndarray, np.ndarray] | None = None
        self.mean = coo_matrix((1.0 / self.counts[self.series], (self.series, np.arange(len(self.series)))),
                               shape=(visits.n_series, len(self.series))).tocsr()

    def corrected(self, z: np.ndarray) -> np.ndarray:
        """Every sample's configuration with its demonstration's drift (at z) taken out."""
        if self.drift is None:
            return self.v.q
        q = self.v.q.copy()
        q[:, :2] -= self.drift.offsets(z[self.n_theta:])
        return q

    def data_residual(self, z: np.ndarray) -> np.ndarray:
        """Signed distances [m] of every sample from its contact's surface (all samples)."""
        x = self.model.surfaces(z[:self.n_theta] * self.sd)
        q = self.corrected(z)
        out = np.empty(len(q))
        for j, s in enumerate(self.surf):
            idx = np.flatnonzero(self.v.contact == j)
            out[idx] = s.residual(x[j], q[idx])
        return out

    def _whiten(self, a: np.ndarray) -> np.ndarray:
        m = self.mean @ a
        g, w = self.gamma[self.series], self.w[self.series]
        if a.ndim == 1:
            return (a - g * m[self.series]) * w
        return (a - g[:, None] * m[self.series]) * w[:, None]

    def _prior(self, z: np.ndarray) -> np.ndarray:
        if self.drift is None:
            return z
        return np.concatenate([z[:self.n_theta], self.drift.prior_residual(z[self.n_theta:])])

    def residual(self, z: np.ndarray) -> np.ndarray:
        x = self.model.surfaces(z[:self.n_theta] * self.sd)
        q = self.corrected(z)
        raw = np.concatenate([self.surf[j].residual(x[j], q[idx]) for j, idx in enumerate(self.rows)])
        return np.concatenate([self._whiten(raw), self._prior(z)])

    def _map_jacobian(self, z: np.ndarray, exact: bool) -> np.ndarray:
        """d(surface parameters)/d(theta's z), computed afresh when exact or when z has moved
        more than REUSE_MAP (in prior sigmas) since it last was: the map is nearly linear over
        such a move, and an approximate Jacobian only slows the convergence, never moves the
        minimum."""
        zt = z[:self.n_theta]
        if exact or self._jm is None or np.max(np.abs(zt - self._jm[0])) > REUSE_MAP:
            self._jm = (zt.copy(), self.model.surface_jacobian(zt * self.sd) * self.sd[None, None, :])
        return self._jm[1]

    def jacobian(self, z: np.ndarray, exact: bool = False) -> np.ndarray:
        x = self.model.surfaces(z[:self.n_theta] * self.sd)
        q = self.corrected(z)
        jm = self._map_jacobian(z, exact)
        parts = [self.surf[j].jacobian(x[j], q[idx]) for j, idx in enumerate(self.rows)]
        raw = np.vstack([p @ jm[j] for j, p in enumerate(parts)])
        if self.drift is None:
            return np.vstack([self._whiten(raw), np.eye(len(z))])
        grad = np.vstack([position_gradient(self.surf[j].ctype, x[j], p) for j, p in enumerate(parts)])
        data = self._whiten(np.hstack([raw, self.drift.data_jacobian(self.order, grad)]))
        pj = self.drift.prior_jacobian
        prior = np.block([[np.eye(self.n_theta), np.zeros((self.n_theta, self.drift.n))],
                          [np.zeros((len(pj), self.n_theta)), pj]])
        return np.vstack([data, prior])

    def solve(self, z0: np.ndarray, loss: str) -> np.ndarray:
        """The minimiser from z0: Levenberg-Marquardt for the plain loss, a trust region with the
        robust one (each QR or SVD of the stacked Jacobian is the cost: a few per pass)."""
        if loss == "linear":
            return least_squares(self.residual, z0, jac=self.jacobian, method="lm", x_scale=1.0).x
        return least_squares(self.residual, z0, jac=self.jacobian, method="trf", loss=loss, f_scale=3.0,
                             x_scale=1.0, tr_solver="lsmr").x

    def minimise(self, z: np.ndarray, steps: int = 8, tolerance: float = 1e-4) -> np.ndarray:
        """The minimiser from z near it: Gauss-Newton steps until one moves no parameter by
        more than ``tolerance`` (z units: prior sigmas, the drift's walk times a square-root
        second), Levenberg-Marquardt (:meth:`solve`) from where
        they got to if ``steps`` do not get there."""
        for _ in range(steps):
            new, _ = self.step(z)
            moved = float(np.max(np.abs(new - z), initial=0.0))
            z = new
            if moved <= tolerance:
                return z
        log.debug("holder fit: Gauss-Newton still moving after %d steps, Levenberg-Marquardt from there", steps)
        return self.solve(z, "linear")

    def step(self, z: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """One Gauss-Newton step from z, and the Laplace covariance at z (both with the feature
        map's Jacobian as :meth:`jacobian` reuses it: near the minimum it moves too little
        for the difference to show)."""
        jz = self.jacobian(z)
        cov = np.linalg.inv(jz.T @ jz)
        return z - cov @ (jz.T @ self.residual(z)), cov

    def posterior(self, z: np.ndarray) -> np.ndarray:
        """The Laplace approximation's covariance of z (the inverse Gauss-Newton information)."""
        jz = self.jacobian(z, exact=True)
        return np.linalg.inv(jz.T @ jz)


def _inliers(residual: np.ndarray, visits: Visits, settings: FitSettings) -> np.ndarray:
    keep = np.zeros(len(residual), dtype=bool)
    for j in range(len(visits.contacts)):
        idx = np.flatnonzero(visits.contact == j)
        if len(idx):
            keep[idx] = inlier_mask(residual[idx], settings)
    return keep


def noise_model(residual: np.ndarray, keep: np.ndarray, visits: Visits, floor: float) -> NoiseModel:
    """The noise model the residuals [m] of the kept samples show: series means, the white
    part about them (pooled), each series' autocorrelation time, and the spread of the means
    beyond what the white part explains (method of moments, one mean per touched contact taken
    as absorbed by the fit), never below ``floor`` [m]."""
    ser = visits.series[keep]
    r = residual[keep]
    n = np.bincount(ser, minlength=visits.n_series)
    m = np.bincount(ser, r, minlength=visits.n_series) / np.maximum(n, 1)
    e = r - m[ser]
    sigma = max(float(np.sqrt(np.sum(e * e) / max(len(e) - np.count_nonzero(n), 1))), 1e-6)
    tau = np.array([autocorrelation_time(e[ser == i]) for i in range(visits.n_series)])
    used = n > 0
    excess = m[used] ** 2 - sigma ** 2 * tau[used] / n[used]
    dof = max(np.count_nonzero(used) - len(np.unique(visits.contact[keep])), 1)
    offset = float(np.sqrt(max(np.sum(excess) / dof, 0.0)))
    return NoiseModel(sigma, max(offset, floor), tau)


def fit_holder(task: TaskGeometry, demos: list, labels: dict[str, list[str]],
               contacts: list[PrimitiveContact] = (), settings: FitSettings | None = None,
               rounds: int = 2, offset_floor: float = 0.0, drift: DriftPrior | None = DriftPrior()) -> HolderFit:
    """MAP fit of the holder model to every labelled contact sample (module header), with the
    task's ``cad`` uncertainty as the prior.

    contacts: further contacts whose surfaces are wanted (those without samples follow from
    the features the others determine, or from the CAD). First a robust pass with the tracker
    noise of ``settings`` (``noise`` [m]) as the scale; then ``rounds`` passes in which the noise
    model (:func:`noise_model`) and the inliers come from the previous pass's residuals, its
    series offsets never below ``offset_floor`` [m] nor ``MIN_OFFSET_SD`` (recordings whose drift
    an estimate has taken out show no offsets, yet are known no better than that estimate:
    pbd.learn.pipeline.learn gives the offsets the recordings showed before).
    drift: then each demonstration's tracker drift is fitted with the holder
    (:mod:`pbd.learn.tracker_drift`), its walk re-estimated after each pass until it settles
    (at most ``drift.passes`` passes, :func:`_with_drift`); a drift under ``drift.negligible``
    [m] rms over the contact samples is not told from the tracker's noise, and the fit is the
    one without it. None: the recordings are taken as they are."""
    cfg = settings or FitSettings()
    visits = collect_visits(task, demos, labels, extra=contacts)
    model = HolderModel(task, visits.contacts)
    keep = np.ones(len(visits.q), dtype=bool)
    noise = NoiseModel(cfg.noise, MIN_OFFSET_SD, np.ones(visits.n_series))
    floor = max(MIN_OFFSET_SD, offset_floor)
    problem = _Problem(model, visits, keep, noise)
    z = problem.solve(np.zeros(model.n_params), "soft_l1")
    for _ in range(rounds):
        r = problem.data_residual(z)
        keep = _inliers(r, visits, cfg)
        noise = noise_model(r, keep, visits, floor)
        problem = _Problem(model, visits, keep, noise)
        z = problem.solve(z, "linear")
    if drift is not None:
        basis = DriftBasis(visits.demo, visits.t, visits.demo_names, drift)
        drifting, zd = _with_drift(_Problem(model, visits, keep, noise, basis), np.r_[z, np.zeros(basis.n)],
                                   cfg, floor)
        rms = drifting.drift.estimate(zd[model.n_params:]).rms
        if rms >= drift.negligible:
            problem, z = drifting, drifting.minimise(zd)
        else:
            log.info("tracker drift at the contacts %.3f mm rms (a walk of %.3f mm/sqrt(s)), under %.2f mm: "
                     "fitted without it", 1e3 * rms, 1e3 * drifting.drift.prior.walk, 1e3 * drift.negligible)
    n = model.n_params
    cov = problem.posterior(z)[:n, :n] * np.outer(model.sd, model.sd)
    theta = z[:n] * model.sd
    noise, keep = problem.noise, problem.keep
    log.info("holder placement against its CAD: (%.2f, %.2f) mm, %.3f deg (1 SD %.2f, %.2f mm, %.3f deg); "
             "white noise %.3f mm, series offsets %.3f mm, %d of %d samples kept", *(1e3 * theta[:2]),
             np.rad2deg(theta[2]), *(1e3 * np.sqrt(np.diag(cov)[:2])), np.rad2deg(np.sqrt(cov[2, 2])),
             1e3 * noise.sigma, 1e3 * noise.offset_sd, int(keep.sum()), len(keep))
    if problem.drift is None:
        return HolderFit(model, theta, cov, noise, keep, visits)
    est = problem.drift.estimate(z[n:])
    log.info("tracker drift at the contacts: rms %.2f mm, largest %.2f mm (a random walk of %.3f mm/sqrt(s))",
             1e3 * est.rms, 1e3 * est.largest, 1e3 * est.prior.walk)
    return HolderFit(model, theta, cov, noise, keep, replace(visits, q=problem.corrected(z)), est)


def _with_drift(problem: _Problem, z: np.ndarray, cfg: FitSettings, floor: float) -> tuple[_Problem, np.ndarray]:
    """The drift's passes, from the fit without it (``z`` with the drift's knots at
    nothing): per pass the inliers and the noise model from the residuals, one Gauss-Newton
    step (:meth:`_Problem.step`) and the drift's walk re-estimated from the step's posterior
    (DriftBasis.updated), until the walk settles or the drift comes out under half of
    ``negligible`` (at least two passes, so that the noise model is that of residuals with
    the drift taken out). Returns the problem under the
    settled walk and where the passes got to (its minimiser: :meth:`_Problem.minimise`). The
    problem is nearly linear in the knots, so one step per pass finds them."""
    n, v, basis = problem.n_theta, problem.v, problem.drift
    for k in range(max(basis.prior.passes, 2)):
        r = problem.data_residual(z)
        keep = _inliers(r, v, cfg)
        noise = noise_model(r, keep, v, floor)
        problem = _Problem(problem.model, v, keep, noise, basis)
        z, cov = problem.step(z)
        new = basis.updated(z[n:], cov[n:, n:])
        z = np.r_[z[:n], z[n:] * (basis.prior.walk / new.walk)]
        settled = basis.prior.settled(new)
        basis = basis.with_prior(new)
        problem = _Problem(problem.model, v, keep, noise, basis)
        if k >= 1 and (settled or basis.estimate(z[n:]).rms < basis.prior.negligible / 2):
            break
    return problem, z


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
        pos = position_uncertainty(jac, covs[j]) if len(q) else float("inf")
        se = np.sqrt(np.clip(np.diag(covs[j]), 0.0, None))
        ok, reason = rule.judge(se, pos)
        out[c.label] = SurfaceFit(
            c, x[j], se, float(np.sqrt(np.mean(r * r))) if len(r) else float("nan"), len(idx),
            v.states[c.label], v.demos[c.label], ok, reason,
            condition_number(jac) if len(q) >= 4 else float("inf"), method="holder",
            inliers=fit.inliers[idx], position_se=pos, extra={"cov": covs[j]})
    return dict(sorted(out.items()))
