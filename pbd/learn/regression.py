"""Regression of primitive C-surfaces: one model per contact type, fitted by nonlinear least
squares with a unit-normal parameterisation.

Parameters of a surface, as in the paper: vertex ``(c, d)``, unit normal ``(e, f)`` written as
an angle ``alpha`` (``(e, f) = (cos alpha, sin alpha)``, so the normal stays a unit vector and
the residual stays a signed distance in metres), and offset ``b``:

- VE: ``phi = n . ((y, z) + R(theta) (p0 + (c, d))) - b`` (vertex in the part's frame, normal in
  the task frame);
- EV: ``phi = n . (R(theta)^T ((c, d) - (y, z)) - p0) - b`` (vertex in the task frame, normal in
  the part's frame);

``p0 = 0`` for the body and ``origin - delta * axis`` for the head, so the head types depend on
``delta``.

Initial guess: for a fixed ``alpha`` the residual is linear in ``(c, d, b)``, so a grid over
``alpha`` with a linear least-squares solve at each gives the global picture; the best few local
minima are refined (multi-start) with ``scipy.optimize.least_squares``, optionally with a robust
loss. Standard errors come from the Jacobian at the solution; a surface whose data leave a
parameter uncertain (too little range of motion, too few points) is flagged as not identified.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field

import numpy as np
from scipy.optimize import least_squares

from pbd.learn.datasets import SurfaceData
from pbd.task.contacts import PrimitiveContact
from pbd.task.geometry import TaskGeometry

log = logging.getLogger(__name__)

#: The fewest points [count] a C-surface (line) fit takes, whatever FitSettings.min_points
#: says: more than the fit's four parameters (c, d, alpha, b), since the Levenberg-Marquardt
#: refit needs at least as many residuals as parameters and one more leaves a residual to
#: judge the fit by.
FEWEST_FIT_POINTS = 5


@dataclass(frozen=True)
class FitSettings:
    """How surfaces are fitted and judged.

    noise: expected measurement noise, a distance [m] (scale of the robust loss)
    robust: use a soft-L1 loss (outliers) instead of plain least squares
    min_points: fewer points than this and the surface is not fitted
    max_vertex_se [m], max_angle_se [rad], max_offset_se [m]: a surface is identified when
    three standard errors stay within 2 mm, 1 degree and 2 mm
    grid: number of normal angles in the initial-guess grid; starts: local minima refined
    outlier: residuals beyond this many noise levels (or robust sigmas, if larger) are
    points that do not belong to the surface (a mislabelled sample, a tracker glitch): they
    are dropped before the final least-squares fit and counted
    """

    noise: float = 5e-4
    robust: bool = True
    min_points: int = 20
    max_vertex_se: float = 2e-3 / 3
    max_angle_se: float = np.deg2rad(1.0) / 3
    max_offset_se: float = 2e-3 / 3
    grid: int = 180
    starts: int = 3
    outlier: float = 4.0


@dataclass
class SurfaceFit:
    """A fitted primitive C-surface.

    x: (c, d, alpha, b); se: standard errors of (c, d, alpha, b) [m, m, rad, m];
    rmse: geometric RMS residual [m]; condition: condition number of the column-scaled
    Jacobian; identified: whether the data determine the surface (see FitSettings).
    """

    contact: PrimitiveContact
    x: np.ndarray
    se: np.ndarray
    rmse: float
    n_points: int
    states: list[str]
    demos: list[str]
    identified: bool
    reason: str
    condition: float
    method: str = "independent"
    inliers: np.ndarray | None = None
    position_se: float = float("inf")
    extra: dict = field(default_factory=dict)

    @property
    def n_outliers(self) -> int:
        return 0 if self.inliers is None else int(self.n_points - np.count_nonzero(self.inliers))

    @property
    def params(self) -> dict[str, float]:
        c, d, a, b = self.x
        return {"b": float(b), "c": float(c), "d": float(d), "e": float(np.cos(a)), "f": float(np.sin(a))}

    @property
    def vertex(self) -> np.ndarray:
        return self.x[:2]

    @property
    def normal(self) -> np.ndarray:
        return np.array([np.cos(self.x[2]), np.sin(self.x[2])])


# --- the surface models ---------------------------------------------------------------------------


class SurfaceModel:
    """Residual phi(q; x) and its Jacobian for one contact type and moving part."""

    def __init__(self, ctype: str, part: str, task: TaskGeometry):
        self.ctype, self.part = ctype, part
        self.origin, self.axis = task.head.origin, task.head.axis

    def _p0(self, q: np.ndarray) -> np.ndarray:
        if self.part == "head":
            return self.origin[None, :] - q[:, 3:4] * self.axis[None, :]
        return np.zeros((len(q), 2))

    def residual(self, x: np.ndarray, q: np.ndarray) -> np.ndarray:
        c, d, a, b = x
        n = np.array([np.cos(a), np.sin(a)])
        th = q[:, 2]
        cos, sin = np.cos(th), np.sin(th)
        p0 = self._p0(q)
        if self.ctype == "VE":
            pu, pv = p0[:, 0] + c, p0[:, 1] + d
            xy = np.stack([q[:, 0] + cos * pu - sin * pv, q[:, 1] + sin * pu + cos * pv], 1)
            return xy @ n - b
        dy, dz = c - q[:, 0], d - q[:, 1]
        local = np.stack([cos * dy + sin * dz, -sin * dy + cos * dz], 1) - p0
        return local @ n - b

    def jacobian(self, x: np.ndarray, q: np.ndarray) -> np.ndarray:
        """d residual / d (c, d, alpha, b), (N, 4)."""
        c, d, a, b = x
        n = np.array([np.cos(a), np.sin(a)])
        nperp = np.array([-np.sin(a), np.cos(a)])
        th = q[:, 2]
        cos, sin = np.cos(th), np.sin(th)
        p0 = self._p0(q)
        jac = np.empty((len(q), 4))
        jac[:, 3] = -1.0
        if self.ctype == "VE":
            pu, pv = p0[:, 0] + c, p0[:, 1] + d
            xy = np.stack([q[:, 0] + cos * pu - sin * pv, q[:, 1] + sin * pu + cos * pv], 1)
            jac[:, 0] = n[0] * cos + n[1] * sin  # n . R e_u
            jac[:, 1] = -n[0] * sin + n[1] * cos  # n . R e_v
            jac[:, 2] = xy @ nperp
            return jac
        dy, dz = c - q[:, 0], d - q[:, 1]
        local = np.stack([cos * dy + sin * dz, -sin * dy + cos * dz], 1) - p0
        jac[:, 0] = cos * n[0] - sin * n[1]  # (R n)_y
        jac[:, 1] = sin * n[0] + cos * n[1]  # (R n)_z
        jac[:, 2] = local @ nperp
        return jac

    def grid_guess(self, q: np.ndarray, alphas: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """For each normal angle, the linear least-squares (c, d, b) and its cost [m^2].

        At a fixed alpha the residual is ``cu c + cv d - b + known`` with columns that are
        linear in (cos alpha, sin alpha): ``cu = ca U1 + sa U2`` and so on for ``cv`` and
        ``known``, with per-sample terms U, V, K of the configurations alone. So every sum the
        normal equations need is a quadratic form in (cos alpha, sin alpha) of one 7 x 7 Gram
        matrix of those terms, built once: the grid costs O(N + G), not O(N G). K is
        centred (its mean goes into b), which keeps the cost's quadratic form free of
        cancellation.

        Returns (x (G, 4), cost (G,)).
        """
        th = q[:, 2]
        ct, st = np.cos(th), np.sin(th)
        p0 = self._p0(q)
        y, z = q[:, 0], q[:, 1]
        if self.ctype == "VE":
            # cu = cos(alpha - th), cv = sin(alpha - th), known = n.t + n.R p0
            u, v = np.stack([ct, st]), np.stack([-st, ct])
            k = np.stack([y + ct * p0[:, 0] - st * p0[:, 1], z + st * p0[:, 0] + ct * p0[:, 1]])
        else:
            # cu = cos(th + alpha), cv = sin(th + alpha), known = -(R n).t - n.p0
            u, v = np.stack([ct, -st]), np.stack([st, ct])
            k = np.stack([-(ct * y + st * z) - p0[:, 0], st * y - ct * z - p0[:, 1]])
        k_mean = k.mean(axis=1)
        terms = np.vstack([u, v, k - k_mean[:, None], np.ones(len(q))])  # (7, N)
        gram = terms @ terms.T
        cs = np.stack([np.cos(alphas), np.sin(alphas)])  # (2, G)

        def both(i: int, j: int) -> np.ndarray:  # per alpha: the sum of (cs . terms[i:i+2]) (cs . terms[j:j+2])
            return np.einsum("ag,ab,bg->g", cs, gram[i:i + 2, j:j + 2], cs)

        def one(i: int) -> np.ndarray:  # per alpha: the sum of cs . terms[i:i+2]
            return cs.T @ gram[i:i + 2, 6]

        suu, suv, svv, su, sv = both(0, 0), both(0, 2), both(2, 2), one(0), one(2)
        n = np.full(len(alphas), float(len(q)))
        # the normal equations of the columns (cu, cv, -1), (G, 3, 3) and (G, 3)
        ata = np.stack([np.stack([suu, suv, -su], -1), np.stack([suv, svv, -sv], -1),
                        np.stack([-su, -sv, n], -1)], 1)
        aty = np.stack([-both(0, 4), -both(2, 4), one(4)], -1)
        sol = np.einsum("gij,gj->gi", np.linalg.pinv(ata, rcond=1e-10), aty)
        # |A s + known|^2 = s.(A^T A) s - 2 s.aty + |known|^2
        cost = np.einsum("gi,gij,gj->g", sol, ata, sol) - 2 * np.einsum("gi,gi->g", sol, aty) + both(4, 4)
        x = np.column_stack([sol[:, 0], sol[:, 1], alphas, sol[:, 2] + cs.T @ k_mean])
        return x, np.maximum(cost, 0.0)


def nominal_normal(contact: PrimitiveContact, task: TaskGeometry) -> np.ndarray:
    """The nominal (CAD) edge normal, only used to orient a fitted normal (phi > 0 is free)."""
    par = contact.truth_params(task)
    return np.array([par["e"], par["f"]])


def _orient(x: np.ndarray, nominal: np.ndarray) -> np.ndarray:
    x = x.copy()
    x[2] = np.mod(x[2], 2 * np.pi)
    if np.array([np.cos(x[2]), np.sin(x[2])]) @ nominal < 0:
        x[2] = np.mod(x[2] + np.pi, 2 * np.pi)
        x[3] = -x[3]
    if x[2] > np.pi:
        x[2] -= 2 * np.pi
    return x


def condition_number(jac: np.ndarray) -> float:
    """Condition number of the column-scaled Jacobian (inf where it is singular)."""
    scale = np.linalg.norm(jac, axis=0)
    sv = np.linalg.svd(jac / np.where(scale > 0, scale, 1.0), compute_uv=False)
    return float(sv[0] / sv[-1]) if sv[-1] > 0 else np.inf


def position_uncertainty(jac: np.ndarray, cov: np.ndarray) -> float:
    """Largest standard error [m] of the surface's position (phi) over the data points: how
    well the surface is known where it was demonstrated."""
    return float(np.sqrt(np.max(np.einsum("ni,ij,nj->n", jac, cov, jac), initial=0.0)))


def statistics(model: SurfaceModel, x: np.ndarray, q: np.ndarray) -> tuple[float, np.ndarray, float, float]:
    """RMSE [m], standard errors of x, condition number of the column-scaled Jacobian, and
    the position uncertainty [m]."""
    r = model.residual(x, q)
    jac = model.jacobian(x, q)
    n, p = jac.shape
    dof = max(n - p, 1)
    s2 = float(r @ r) / dof
    cov = s2 * np.linalg.pinv(jac.T @ jac, rcond=1e-15)
    se = np.sqrt(np.clip(np.diag(cov), 0, None))
    return float(np.sqrt(np.mean(r * r))), se, condition_number(jac), position_uncertainty(jac, cov)


def inlier_mask(r: np.ndarray, settings: FitSettings) -> np.ndarray:
    """Points whose residual is within the outlier threshold."""
    mad = 1.4826 * float(np.median(np.abs(r - np.median(r))))
    return np.abs(r) <= settings.outlier * max(settings.noise, mad)


def judge(se: np.ndarray, n_points: int, settings: FitSettings) -> tuple[bool, str]:
    """Whether a surface is identified, and why not."""
    if n_points < settings.min_points:
        return False, f"only {n_points} points (< {settings.min_points})"
    reasons = []
    if max(se[0], se[1]) > settings.max_vertex_se:
        reasons.append(f"vertex uncertain (3 SE = {3e3 * max(se[0], se[1]):.1f} mm)")
    if se[2] > settings.max_angle_se:
        reasons.append(f"normal uncertain (3 SE = {3 * np.rad2deg(se[2]):.2f} deg)")
    if se[3] > settings.max_offset_se:
        reasons.append(f"offset uncertain (3 SE = {3e3 * se[3]:.1f} mm)")
    return (not reasons), "; ".join(reasons) if reasons else "ok"


def fewest_fit_points(settings: FitSettings) -> int:
    """The fewest points [count] a surface is fitted from (and refitted from, its outliers
    dropped): settings.min_points, never fewer than FEWEST_FIT_POINTS."""
    return max(settings.min_points, FEWEST_FIT_POINTS)


def fit_surface(data: SurfaceData, task: TaskGeometry, settings: FitSettings | None = None) -> SurfaceFit:
    """Fit one primitive C-surface to its points (independent fit)."""
    cfg = settings or FitSettings()
    c = data.contact
    model = SurfaceModel(c.type, c.part, task)
    nominal = nominal_normal(c, task)
    q = data.q
    if len(q) < fewest_fit_points(cfg):
        par = c.truth_params(task)  # the nominal (config) geometry, marked as not identified
        x = np.array([par["c"], par["d"], np.arctan2(par["f"], par["e"]), par["b"]])
        log.warning("surface %s: only %d points, not fitted (nominal kept, marked unidentified)", c.label, len(q))
        return SurfaceFit(c, x, np.full(4, np.inf), float("nan"), len(q), data.states, data.demos, False,
                          f"only {len(q)} points (< {cfg.min_points})", float("inf"))
    alphas = np.linspace(0.0, np.pi, cfg.grid, endpoint=False)
    xs, cost = model.grid_guess(q, alphas)
    # local minima on the circular grid (period pi: alpha and alpha + pi are the same line)
    left, right = np.roll(cost, 1), np.roll(cost, -1)
    minima = np.flatnonzero((cost <= left) & (cost <= right))
    starts = minima[np.argsort(cost[minima])][: cfg.starts] if len(minima) else [int(np.argmin(cost))]
    loss = "soft_l1" if cfg.robust else "linear"
    best = None
    for i in starts:
        sol = least_squares(model.residual, xs[i], jac=model.jacobian, args=(q,), loss=loss,
                            f_scale=2 * cfg.noise, method="trf", x_scale=np.array([0.01, 0.01, 0.1, 0.01]))
        if best is None or sol.cost < best.cost:
            best = sol
    keep = inlier_mask(model.residual(best.x, q), cfg)
    if keep.sum() >= fewest_fit_points(cfg) and not keep.all():
        best = least_squares(model.residual, best.x, jac=model.jacobian, args=(q[keep],), method="lm",
                             x_scale=np.array([0.01, 0.01, 0.1, 0.01]))
    x = _orient(best.x, nominal)
    rmse, se, cond, pos = statistics(model, x, q[keep])
    ok, reason = judge(se, int(keep.sum()), cfg)
    if not ok:
        log.info("surface %s (independent fit): not identified: %s", c.label, reason)
    return SurfaceFit(c, x, se, rmse, len(q), data.states, data.demos, ok, reason, cond, inliers=keep,
                      position_se=pos)


def fit_independent(datasets: dict[str, SurfaceData], task: TaskGeometry,
                    settings: FitSettings | None = None) -> dict[str, SurfaceFit]:
    return {label: fit_surface(sd, task, settings) for label, sd in datasets.items()}
